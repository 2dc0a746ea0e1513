"""Ctrl-C that stops a run cleanly: between integration steps, never inside a solver.

Python's default SIGINT handler raises KeyboardInterrupt wherever the
interpreter happens to be: inside a CasADi/IPOPT callback it becomes a solver
failure and the run goes on; inside Drake it becomes a failed simulation. So
:class:`CatchInterrupt` replaces the handler, for its ``with`` block, by one
that only sets :attr:`StopRequest.requested`; :func:`~drake_arm.diagram.SimulateClosedLoop`
checks it after every chunk of samples (at every integration step once the arm has
left its bounds) and ends the run there, and
the caller then stops (the CLI: exit status 130, no outputs written). A second
Ctrl-C raises KeyboardInterrupt at once, for a run that does not reach those
checks. Outside the main thread (where Python allows no signal handlers) it
does nothing.
"""

from __future__ import annotations

import signal
import threading


class StopRequest:
    """Whether a stop was asked for (by Ctrl-C, or by :meth:`request`)."""

    def __init__(self):
        self._event = threading.Event()

    @property
    def requested(self) -> bool:
        return self._event.is_set()

    def request(self) -> None:
        self._event.set()


class CatchInterrupt:
    """``with CatchInterrupt() as stop:``: Ctrl-C sets ``stop.requested`` (module docstring)."""

    def __init__(self):
        self.stop = StopRequest()
        self._previous = None

    def _handle(self, signum, frame):
        if self.stop.requested:  # the second Ctrl-C: now
            raise KeyboardInterrupt
        self.stop.request()

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self.stop

    def __exit__(self, kind, value, traceback) -> bool:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False
