"""Test helpers that record what a predictor was asked."""

from model.hoi import Motion
from model.predictor import Predictor


def record_window_pasts(pred: Predictor) -> list[Motion]:
    """The past of every window ``pred`` forecasts from now on, in order (its ``window`` is
    wrapped; the forecasts are unchanged)."""
    pasts: list[Motion] = []
    window = pred.window

    def spy(past, points, **kw):
        pasts.append(past)
        return window(past, points, **kw)

    pred.window = spy  # type: ignore[method-assign]
    return pasts
