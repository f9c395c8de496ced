"""The service's one torch thread: it runs the diffusion steps of concurrent requests through
shared network calls, and every other tensor operation a request needs.

Why one thread. torch runs its CPU kernels on an OpenMP thread team, and libgomp gives each
thread that starts parallel work a team of its own. Once the process holds more OpenMP
threads than there are cores (two threads that have run torch, on two cores), libgomp stops
spin-waiting between parallel regions and every region pays for waking its team: the same
forecast took 4x as long (``docs/profile.md``). So no request thread runs torch: each window
of a forecast arrives here as a window coroutine (``model.predictor.Window``), and other
tensor work (a request's past, its consensus) as a function for ``call``.

The worker: a new window is prepared (the coroutine's first step) and becomes a sampling job;
at each tick the waiting jobs (up to ``max_rows`` sample rows, rotating so every job
progresses) take one step together (``model.diffusion.sampling.step``: one network call, the
hooks batched); a job whose process ends is sent back into its window, which returns the
result to the waiting request. When idle, the worker waits up to ``max_wait_s`` for company
before the first step. A cancelled window, or one past its deadline, leaves at the next step.
Functions given to ``call_many`` (each finished window's frames and diagnostics) that are
waiting at the same moment run as one call over all their items: the windows of concurrent
requests, which finish at the same step, are measured together.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import torch

from model.diffusion import sampling
from model.predictor import Runner, Window, WindowResult, finish_window
from service import metrics, tracing
from service.errors import Cancelled, DeadlineExceeded, NotReady

log = logging.getLogger(__name__)
T = TypeVar("T")
A = TypeVar("A")


@dataclass(eq=False)  # compared by identity (its job holds tensors)
class _Task:
    """A window to forecast, or (``fn``) a function to run on the torch thread."""

    window: Window | None = None
    fn: Callable[[], Any] | None = None
    many: tuple[Callable[[list[Any]], list[Any]], Any] | None = None  # ``call_many``'s
    cancel: threading.Event | None = None
    deadline: float | None = None
    enqueued: float = field(default_factory=time.monotonic)
    enqueued_ns: int = field(default_factory=time.time_ns)  # wall clock, for a span's start
    trace: Any = None  # the forecast's tracing context (service/tracing.py), or None
    job: sampling.Job | None = None
    done: threading.Event = field(default_factory=threading.Event)
    result: Any = None
    error: BaseException | None = None

    def finish(self, result: Any = None, error: BaseException | None = None) -> None:
        self.result, self.error = result, error
        self.done.set()


class Batcher:
    """``thread=True``: the batcher runs on a thread of its own. False: the caller runs it
    with ``serve`` on a thread of its choosing (the service's main thread: see above)."""

    def __init__(self, net: sampling.Denoiser, max_rows: int, max_wait_s: float, *,
                 thread: bool = True) -> None:
        self.net, self.max_rows, self.max_wait_s = net, max_rows, max_wait_s
        self._incoming: queue.SimpleQueue[_Task] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._stopped = threading.Event()
        self._owner: threading.Thread | None = None
        self._waiting: list[_Task] = []  # ``call_many`` tasks admitted, not yet run
        if thread:
            threading.Thread(target=self.serve, name="torch", daemon=True).start()

    def serve(self) -> None:
        """Run the worker on the calling thread until ``close``."""
        self._owner = threading.current_thread()
        try:
            self._loop()
        finally:
            self._stopped.set()

    def close(self) -> None:
        self._stop.set()
        if self._owner is not None and self._owner is not threading.current_thread():
            self._stopped.wait(timeout=5)
        while True:  # nothing waits forever on a closed batcher
            try:
                self._incoming.get_nowait().finish(error=NotReady("the service is stopping"))
            except queue.Empty:
                return

    def runner(self, cancel: threading.Event | None = None,
               deadline: float | None = None, trace: Any = None) -> Runner:
        """A runner (``model.predictor.Runner``) that forecasts windows on this thread,
        sharing its network calls with other requests; ``trace``: the forecast's tracing
        context."""
        def run(window: Window) -> WindowResult:
            return self._submit(_Task(window=window, cancel=cancel, deadline=deadline,
                                      trace=trace))
        return run

    def call(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` on the torch thread (between steps) and return its result."""
        if threading.current_thread() is self._owner:
            return fn()
        return self._submit(_Task(fn=fn))

    def call_many(self, fn: Callable[[list[A]], list[T]], item: A) -> T:
        """``fn([item])[0]``, run on the torch thread together with every other item for
        the same ``fn`` (the same function object) waiting by then: ``fn`` takes the items
        and returns one result per item, in their order, each caller getting its own. Should
        the batched call fail, each item is run again alone, so that only the callers whose
        item fails get the error."""
        if threading.current_thread() is self._owner:
            return fn([item])[0]
        return self._submit(_Task(many=(fn, item)))

    def _submit(self, task: _Task) -> Any:
        if self._stop.is_set():
            raise NotReady("the service is stopping")
        self._incoming.put(task)
        task.done.wait()
        if task.error is not None:
            raise task.error
        return task.result

    # The worker thread.

    def _start(self, task: _Task, active: list[_Task]) -> None:
        if task.many is not None:
            self._waiting.append(task)  # run with the others for its function (_run_many)
            return
        try:
            with torch.no_grad():
                if task.fn is not None:
                    task.finish(result=task.fn())
                    return
                metrics.QUEUE_WAIT.observe(time.monotonic() - task.enqueued)
                tracing.queue_wait(task.trace, task.enqueued_ns)
                assert task.window is not None
                task.job = next(task.window)
            active.append(task)
        except BaseException as e:  # noqa: BLE001 - handed to the waiting request
            task.finish(error=e)

    def _run_many(self) -> None:
        """Run the waiting ``call_many`` tasks, one call per function."""
        groups: dict[int, list[_Task]] = {}
        for task in self._waiting:
            assert task.many is not None
            groups.setdefault(id(task.many[0]), []).append(task)
        self._waiting = []
        for tasks in groups.values():
            if not self._run_together(tasks):
                log.warning("a batched call over %d items failed; running each alone",
                            len(tasks))
                for task in tasks:
                    self._run_together([task])

    def _run_together(self, tasks: list[_Task]) -> bool:
        """Run the tasks' function once over their items and hand out the results; False,
        finishing none, if that fails for several tasks (one task gets the error)."""
        fn = tasks[0].many[0]  # type: ignore[index]
        try:
            with torch.no_grad():
                results = fn([t.many[1] for t in tasks])  # type: ignore[index]
            if len(results) != len(tasks):
                raise RuntimeError(f"{fn!r} gave {len(results)} results for {len(tasks)} items")
        except BaseException as e:  # noqa: BLE001 - handed to the waiting request
            if len(tasks) > 1:
                return False
            tasks[0].finish(error=e)
            return True
        for task, result in zip(tasks, results, strict=True):
            task.finish(result=result)
        return True

    def _expired(self, task: _Task, now: float) -> BaseException | None:
        if task.cancel is not None and task.cancel.is_set():
            return Cancelled("cancelled by the client")
        if task.deadline is not None and now > task.deadline:
            return DeadlineExceeded("the deadline passed before the forecast was done")
        return None

    def _loop(self) -> None:
        active: list[_Task] = []
        while not self._stop.is_set():
            try:
                self._round(active)
            except BaseException as e:  # noqa: BLE001 - never let the worker die silently
                log.exception("batcher round failed; failing its windows")
                for task in active + self._waiting:
                    task.finish(error=e)
                active.clear()
                self._waiting.clear()
        for task in active + self._waiting:
            task.finish(error=NotReady("the service is stopping"))

    def _round(self, active: list[_Task]) -> None:
        """Admit new tasks, drop expired windows, run one step for a batch of the rest."""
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
        self._run_many()
        now = time.monotonic()
        for task in list(active):
            err = self._expired(task, now)
            if err is not None:
                active.remove(task)
                task.finish(error=err)
        if not active:
            return
        chosen: list[_Task] = []
        rows = 0
        for task in active:
            assert task.job is not None
            if chosen and rows + task.job.rows > self.max_rows:
                continue
            chosen.append(task)
            rows += task.job.rows
        self._tick(chosen, rows)
        for task in chosen:  # rotate so that windows left out this tick go first next time
            if task in active:
                active.remove(task)
                if not task.done.is_set():
                    active.append(task)

    def _tick(self, tasks: list[_Task], rows: int) -> None:
        t0 = time.perf_counter()
        jobs = [t.job for t in tasks if t.job is not None]
        try:
            with torch.no_grad(), tracing.step_span([t.trace for t in tasks], rows):
                sampling.step(self.net, jobs)
        except BaseException as e:  # noqa: BLE001 - e.g. the network or the correction
            log.exception("batched step failed")
            for t in tasks:
                t.finish(error=e)
            return
        metrics.BATCH_ROWS.observe(rows)
        metrics.STEPS.inc(len(tasks))
        metrics.STEP_SECONDS.inc(time.perf_counter() - t0)
        for t in tasks:
            if t.job is None or t.job.result is None:
                continue
            assert t.window is not None
            try:
                with torch.no_grad():
                    t.finish(result=finish_window(t.window, t.job.result))
            except BaseException as e:  # noqa: BLE001
                t.finish(error=e)
