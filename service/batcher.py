"""Runs the diffusion steps of concurrent requests through one network call.

Each window a request samples becomes a job: the reverse process as a coroutine
(``model.diffusion.sampling.reverse_process``) plus the encoder output of its condition. One
worker thread owns the network: at each tick it takes the waiting jobs' x_t (up to
``max_rows`` sample rows, rotating so every job progresses), runs ``decode`` once on their
concatenation, and sends each job its slice of x0. A new job joins at the next tick; when the
worker is idle it waits up to ``max_wait_s`` for company before the first step. A cancelled
job, or one past its deadline, leaves at the next step.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any

import torch

from model.correction import CorrectionHook, correct_many
from model.diffusion import sampling
from model.diffusion.schedule import Schedule
from model.nets.denoiser import InteractionDenoiser
from service import metrics
from service.errors import Cancelled, DeadlineExceeded

log = logging.getLogger(__name__)


@dataclass(eq=False)  # jobs are compared by identity (their fields hold tensors)
class _Job:
    condition: Any
    steps: Generator[sampling.Step, torch.Tensor, sampling.SampleOutput]
    hook: sampling.X0Hook | None
    rows: int
    cancel: threading.Event | None
    deadline: float | None
    enqueued: float = field(default_factory=time.monotonic)
    memory: torch.Tensor | None = None
    pending: sampling.Step | None = None
    hook_steps: list[int] = field(default_factory=list)
    done: threading.Event = field(default_factory=threading.Event)
    result: sampling.SampleOutput | None = None
    error: BaseException | None = None

    def finish(self, result: sampling.SampleOutput | None = None,
               error: BaseException | None = None) -> None:
        self.result, self.error = result, error
        self.done.set()


class Batcher:
    def __init__(self, net: InteractionDenoiser, max_rows: int, max_wait_s: float) -> None:
        self.net, self.max_rows, self.max_wait_s = net, max_rows, max_wait_s
        self._incoming: queue.SimpleQueue[_Job] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="batcher", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def sampler(self, cancel: threading.Event | None = None,
                deadline: float | None = None) -> sampling.Sampler:
        """A function with ``sampling.sample``'s signature that runs through this batcher."""

        def run(denoiser, schedule: Schedule, condition, shape, generator=None, *,
                x0_hook=None, ddim=False, cache_encoder=True,
                on_step: Callable[[int], None] | None = None,
                temperature: float = 1.0) -> sampling.SampleOutput:
            assert denoiser is self.net, "the batcher serves one network"
            steps = sampling.reverse_process(schedule, shape, generator, ddim=ddim,
                                             on_step=on_step, temperature=temperature)
            job = _Job(condition, steps, x0_hook, shape[0], cancel, deadline)
            self._incoming.put(job)
            job.done.wait()
            if job.error is not None:
                raise job.error
            assert job.result is not None
            return job.result

        return run

    # The worker thread.

    def _start(self, job: _Job, active: list[_Job]) -> None:
        metrics.QUEUE_WAIT.observe(time.monotonic() - job.enqueued)
        try:
            with torch.no_grad():
                job.memory = self.net.encode(job.condition)
                job.pending = next(job.steps)
            active.append(job)
        except BaseException as e:  # noqa: BLE001 - handed to the waiting request
            job.finish(error=e)

    def _expired(self, job: _Job, now: float) -> BaseException | None:
        if job.cancel is not None and job.cancel.is_set():
            return Cancelled("cancelled by the client")
        if job.deadline is not None and now > job.deadline:
            return DeadlineExceeded("the deadline passed before the forecast was done")
        return None

    def _loop(self) -> None:
        active: list[_Job] = []
        while not self._stop.is_set():
            try:
                self._round(active)
            except BaseException as e:  # noqa: BLE001 - never let the worker die silently
                log.exception("batcher round failed; failing its jobs")
                for job in active:
                    job.finish(error=e)
                active.clear()

    def _round(self, active: list[_Job]) -> None:
        """Admit new jobs, drop expired ones, run one step for a batch of the rest."""
        if not active:
            try:
                self._start(self._incoming.get(timeout=0.1), active)
            except queue.Empty:
                return
            until = time.monotonic() + self.max_wait_s
            while time.monotonic() < until:
                try:
                    self._start(self._incoming.get(timeout=max(0.0, until - time.monotonic())),
                                active)
                except queue.Empty:
                    break
        while True:
            try:
                self._start(self._incoming.get_nowait(), active)
            except queue.Empty:
                break
        now = time.monotonic()
        for job in list(active):
            err = self._expired(job, now)
            if err is not None:
                active.remove(job)
                job.finish(error=err)
        if not active:
            return
        chosen: list[_Job] = []
        rows = 0
        for job in active:
            if chosen and rows + job.rows > self.max_rows:
                continue
            chosen.append(job)
            rows += job.rows
        self._tick(chosen, rows)
        for job in chosen:  # rotate so that jobs left out this tick go first next time
            if job in active:
                active.remove(job)
                if not job.done.is_set():
                    active.append(job)

    def _tick(self, jobs: list[_Job], rows: int) -> None:
        t0 = time.perf_counter()
        try:
            pending = [j.pending for j in jobs]
            memory = [j.memory for j in jobs]
            assert all(p is not None for p in pending) and all(m is not None for m in memory)
            with torch.no_grad():
                x = torch.cat([p[0] for p in pending if p is not None])
                t = torch.cat([p[1] for p in pending if p is not None])
                mem = torch.cat([m for m in memory if m is not None])
                x0 = self.net.decode(x, t, mem)
        except BaseException as e:  # noqa: BLE001
            log.exception("batched network call failed")
            for j in jobs:
                j.finish(error=e)
            return
        metrics.BATCH_ROWS.observe(rows)
        metrics.STEPS.inc(len(jobs))
        metrics.STEP_SECONDS.inc(time.perf_counter() - t0)
        parts = list(torch.split(x0, [j.rows for j in jobs]))
        try:
            with torch.no_grad():
                parts = self._apply_hooks(jobs, parts)
        except BaseException as e:  # noqa: BLE001 - e.g. the correction failed
            log.exception("correction failed")
            for j in jobs:
                j.finish(error=e)
            return
        for j, part in zip(jobs, parts, strict=True):
            try:
                with torch.no_grad():
                    j.pending = j.steps.send(part)
            except StopIteration as done:
                done.value.hook_steps = j.hook_steps
                j.finish(result=done.value)
            except BaseException as e:  # noqa: BLE001
                j.finish(error=e)

    def _apply_hooks(self, jobs: list[_Job], parts: list[torch.Tensor]) -> list[torch.Tensor]:
        """Each job's x0 hook; interaction corrections of all jobs in one batched call."""
        infos = []
        for j in jobs:
            assert j.pending is not None
            infos.append(j.pending[2])
        out = list(parts)
        batched: list[int] = []
        calls: list[tuple[CorrectionHook, torch.Tensor, sampling.StepInfo]] = []
        for k, j in enumerate(jobs):
            if isinstance(j.hook, CorrectionHook):
                batched.append(k)
                calls.append((j.hook, parts[k], infos[k]))
            elif j.hook is not None:
                out[k] = j.hook(parts[k], infos[k])
        if calls:
            for k, new in zip(batched, correct_many(calls), strict=True):
                out[k] = new
        for k, j in enumerate(jobs):
            if out[k] is not parts[k]:
                j.hook_steps.append(infos[k].t)
        return out
