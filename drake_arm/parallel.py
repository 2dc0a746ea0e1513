"""Independent pieces of work (closed-loop runs, figures) in forked worker processes.

:func:`run_in_workers` runs ``tasks[i](stop)`` for every i in up to ``jobs``
processes forked from this one, so the tasks are closures over what this
process holds (scenarios, results) and only their return values travel back
(pickled). Each task is deterministic on its own, so the values are the same
as :func:`run_serially`'s, in the same order, bit for bit; which worker ran
which task and when does not enter them.

Ctrl-C reaches every process of the terminal's process group: a worker's
handler sets the shared stop flag (``stop.requested`` in every task, so a run
ends at its next check and no worker starts another task), the
parent's :class:`~drake_arm.interrupts.CatchInterrupt` does the same, the
parent waits for the workers and the caller then stops (the CLI: exit status
130). A second Ctrl-C stops the parent at once and terminates the workers. A
task that raises ends its worker; the parent re-raises it as a RuntimeError
naming the task (a worker that dies without a word is one too).

Forking needs a POSIX system; elsewhere, and for ``jobs`` = 1, the tasks run
in this process (:func:`run_serially`).
"""

from __future__ import annotations

import multiprocessing
import queue as queue_module
import signal
import traceback
from collections.abc import Callable, Sequence

from drake_arm.interrupts import CatchInterrupt, StopRequest


class _SharedStop(StopRequest):
    """A StopRequest that every process forked from its maker sees."""

    def __init__(self, event):
        super().__init__()
        self._shared = event

    @property
    def requested(self) -> bool:
        return self._shared.is_set()

    def request(self) -> None:
        self._shared.set()


def can_fork() -> bool:
    """True where worker processes can be forked (POSIX)."""
    return "fork" in multiprocessing.get_all_start_methods()


def run_serially(tasks: Sequence[Callable], stop: StopRequest | None = None, on_value=None):
    """``[task(stop) for task in tasks]``, calling ``on_value(i, value)`` after each; stops
    after the task during which ``stop`` was requested."""
    stop = StopRequest() if stop is None else stop
    values = []
    for i, task in enumerate(tasks):
        values.append(task(stop))
        if on_value is not None:
            on_value(i, values[-1])
        if stop.requested:
            break
    return values


def _worker(tasks, counter, lock, results, stop: _SharedStop) -> None:
    def handle(signum, frame):
        if stop.requested:  # the second Ctrl-C: now
            raise KeyboardInterrupt
        stop.request()

    signal.signal(signal.SIGINT, handle)
    try:
        _work(tasks, counter, lock, results, stop)
    except KeyboardInterrupt:  # the second Ctrl-C between tasks: the parent says so
        pass
    finally:
        results.close()
        results.join_thread()  # every value handed over before the process ends


def _work(tasks, counter, lock, results, stop: _SharedStop) -> None:
    while not stop.requested:
        with lock:
            index = counter.value
            counter.value += 1
        if index >= len(tasks):
            break
        try:
            value = tasks[index](stop)
        except BaseException as error:  # noqa: BLE001 - reported to the parent
            text = "".join(traceback.format_exception_only(type(error), error)).strip()
            results.put((index, False, text))
            break
        results.put((index, True, value))


def run_in_workers(
    tasks: Sequence[Callable], jobs: int, *, names: Sequence[str] | None = None, on_value=None
) -> list:
    """``[task(stop) for task in tasks]`` computed in up to ``jobs`` forked processes, in
    order; ``on_value(i, value)`` is called in this process as each arrives. Raises
    KeyboardInterrupt after a Ctrl-C (every worker stopped first), RuntimeError if a task
    raised or a worker died. ``names`` name the tasks in those errors."""
    jobs = min(int(jobs), len(tasks))
    if jobs <= 1 or not can_fork():
        with CatchInterrupt() as stop:
            values = run_serially(tasks, stop, on_value)
            if stop.requested:
                raise KeyboardInterrupt
        return values
    names = [f"task {i + 1}" for i in range(len(tasks))] if names is None else list(names)
    context = multiprocessing.get_context("fork")
    stop = _SharedStop(context.Event())
    counter, lock = context.Value("i", 0, lock=False), context.Lock()
    results = context.Queue()
    workers = [
        context.Process(target=_worker, args=(tasks, counter, lock, results, stop), daemon=True)
        for _ in range(jobs)
    ]
    values: dict[int, object] = {}
    failure = None
    try:
        with CatchInterrupt() as parent_stop:
            for worker in workers:
                worker.start()
            while len(values) < len(tasks):
                if parent_stop.requested:
                    stop.request()
                try:
                    index, ok, value = results.get(timeout=0.05)
                except queue_module.Empty:
                    if not any(worker.is_alive() for worker in workers):
                        try:  # anything put just before the last one ended
                            index, ok, value = results.get(timeout=0.5)
                        except queue_module.Empty:
                            break
                    else:
                        continue
                if ok:
                    values[index] = value
                    if on_value is not None:
                        on_value(index, value)
                elif failure is None:
                    failure = f"{names[index]} failed in a worker process: {value}"
                    stop.request()  # no new tasks; the others end theirs
            for worker in workers:
                worker.join()
            # Ctrl-C here, or in a worker only (a signal sent to it alone).
            interrupted = parent_stop.requested or (stop.requested and failure is None)
    finally:
        for worker in workers:
            if worker.is_alive():
                worker.terminate()
                worker.join()
        results.close()
    if interrupted:
        raise KeyboardInterrupt
    if failure is not None:
        raise RuntimeError(failure)
    missing = [names[i] for i in range(len(tasks)) if i not in values]
    if missing:
        codes = ", ".join(str(worker.exitcode) for worker in workers)
        raise RuntimeError(
            f"{', '.join(missing)}: a worker process ended without a result (exit codes {codes})"
        )
    return [values[i] for i in range(len(tasks))]
