"""Networks served as frozen TorchScript graphs: the steps the sampler repeats cost less on
the CPU without Python's call overhead per module (``bench/cpu_trials.py``)."""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch
from torch import nn


def frozen_trace(module: nn.Module, example: tuple[torch.Tensor, ...]
                 ) -> Callable[..., torch.Tensor]:
    """``module`` (trained, put in eval mode here) traced on ``example`` and frozen: its
    weights become constants of the graph. Batch sizes other than the example's work (only
    shape checks are traced as constants). torch 2.13 marks ``torch.jit`` deprecated (it
    still works); callers keep an eager way (the service's ``INTERDIFF_TORCHSCRIPT``)."""
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.freeze(torch.jit.trace(module.eval(), example))
