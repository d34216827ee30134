"""Stopping a run cleanly on SIGINT (Ctrl-C), SIGTERM (`timeout`, systemd, schedulers) and SIGHUP
(a closed terminal): the first such signal ends the frame loop, the outputs are written complete,
and the run exits 128 + the signal's number (130, 143, 129).

A run defers signals throughout (`deferred`): they are only recorded, and the run checks for one at
safe points (`stop_requested` between frames and between queued sub-maps, `raise_if_stopped`
between set-up steps). An exception raised from a handler at an arbitrary point could leave
native code in a bad state or cut a file short: one raised while Taichi or torch was busy once
aborted the process ("terminate called without an active exception")."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class RunStopped(KeyboardInterrupt):
    """A stop signal arrived; a KeyboardInterrupt, so every place that handles Ctrl-C handles it."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def stop_exit_code(signum: int) -> int:
    """The shell's status for a process stopped by `signum`."""
    return 128 + int(signum)


class StopSignals:
    """Which stop signal came first (None: none), and a window in which signals do not interrupt."""

    def __init__(self) -> None:
        self.first: int | None = None
        self._deferring = 0  # depth of nested `deferred` blocks

    def note_interrupt(self, error: BaseException) -> None:
        """Record a KeyboardInterrupt that did not come through the handler (one raised in code)."""
        if self.first is None:
            self.first = getattr(error, "signum", signal.SIGINT)

    @property
    def stop_requested(self) -> bool:
        return self.first is not None

    def raise_if_stopped(self) -> None:
        """Raise RunStopped at a safe point if a stop signal arrived while deferred."""
        if self.first is not None:
            raise RunStopped(self.first)

    @property
    def name(self) -> str | None:
        return None if self.first is None else signal.Signals(self.first).name

    def _handle(self, signum: int, _frame: object) -> None:
        if self.first is None:
            self.first = signum
        if not self._deferring:
            raise RunStopped(signum)

    @contextmanager
    def deferred(self) -> Iterator[None]:
        """Signals arriving inside are recorded only (the run then exits with the first one's code)."""
        self._deferring += 1
        try:
            yield
        finally:
            self._deferring -= 1


@contextmanager
def stop_signals() -> Iterator[StopSignals]:
    """Install the handlers for the block (main thread only; elsewhere the handlers stay as they
    are and only KeyboardInterrupts raised in code are recorded)."""
    state = StopSignals()
    if threading.current_thread() is not threading.main_thread():
        yield state
        return
    previous = {signum: signal.signal(signum, state._handle) for signum in STOP_SIGNALS}
    try:
        yield state
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
