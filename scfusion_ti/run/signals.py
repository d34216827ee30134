"""Stopping a run cleanly on SIGINT (Ctrl-C), SIGTERM (`timeout`, systemd, schedulers) and SIGHUP
(a closed terminal): the first such signal ends the frame loop as Ctrl-C always did, the outputs
are written complete, and the run exits 128 + the signal's number (130, 143, 129). While the
outputs are written, signals are recorded but do not interrupt, so no file is cut short."""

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
        self._deferring = False

    def note_interrupt(self, error: BaseException) -> None:
        """Record a KeyboardInterrupt that did not come through the handler (one raised in code)."""
        if self.first is None:
            self.first = getattr(error, "signum", signal.SIGINT)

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
        self._deferring = True
        try:
            yield
        finally:
            self._deferring = False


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
