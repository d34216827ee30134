"""Stopping a run cleanly on SIGINT (Ctrl-C), SIGTERM (`timeout`, systemd, schedulers) and SIGHUP
(a closed terminal): the first such signal ends the frame loop, the outputs are written complete,
and the run exits 128 + the signal's number (130, 143, 129).

A run defers signals throughout (`deferred`): they are only recorded, and the run checks for one at
safe points (`stop_requested` between frames and between queued sub-maps, `raise_if_stopped`
between set-up steps). An exception raised from a handler at an arbitrary point could leave
native code in a bad state or cut a file short: one raised while Taichi or torch was busy once
aborted the process ("terminate called without an active exception").

From the first instruction to the last (the `scfusion` command): `runners/__init__.py` calls
`hold_if_scfusion_command()` before anything heavy is imported, so a stop signal during start-up is
recorded too, never raised inside an import (Taichi imports torch under a bare `except:`, which
swallowed a Ctrl-C there: the run went on and exited 0; elsewhere it was a KeyboardInterrupt
traceback). The process's `StopSignals` is then the one every later step sees (`process_signals`,
`stop_signals`); `runners/cli.py` acts on a signal recorded while starting, and a command that
does not stop at safe points of its own gets the previous handlers back (`release_process_signals`).
`interruptible` opens a window where a signal raises at once, for long steps that are safe to cut
short anywhere (rendering a simulated recording into its cache); the signal is recorded first, so
one whose exception some library swallows is still acted on at the next safe point."""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
# The `scfusion` command: the console script, or `python -m runners.cli`.
COMMAND_NAMES = ("scfusion", "scfusion.exe")
COMMAND_MODULE = "runners.cli"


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
    def interruptible(self) -> Iterator[None]:
        """Inside, a stop signal raises RunStopped at once, even within `deferred` blocks: for a
        long step that is safe to cut short anywhere (it writes nothing, or nothing but a temporary
        folder it cleans up). A signal recorded before raises on entry."""
        saved, self._deferring = self._deferring, 0
        try:
            self.raise_if_stopped()
            yield
        finally:
            self._deferring = saved


@contextmanager
def stop_signals() -> Iterator[StopSignals]:
    """Install the handlers for the block (main thread only; elsewhere the handlers stay as they
    are and only KeyboardInterrupts raised in code are recorded). In the `scfusion` command, whose
    handlers are installed from its start (`hold_if_scfusion_command`), the block gets the
    process's StopSignals, with whatever it has recorded already, and leaves the handlers in place."""
    if threading.current_thread() is not threading.main_thread():
        yield StopSignals()
        return
    if _process is not None:
        yield _process
        return
    state = StopSignals()
    previous = {signum: signal.signal(signum, state._handle) for signum in STOP_SIGNALS}
    try:
        yield state
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


# --- the `scfusion` command's handlers, from its first instruction ------------------------------
_process: StopSignals | None = None  # installed by hold_process_signals, until released
_previous: dict[int, signal._HANDLER] = {}  # the handlers it replaced (no `typing` import: see hold_if_scfusion_command)


def is_scfusion_command(argv: list[str] | None = None, orig_argv: list[str] | None = None) -> bool:
    """Whether this process is the `scfusion` command: its console script, or `python -m
    runners.cli` (not a test, a worker process or a program that imports the runners)."""
    argv = sys.argv if argv is None else argv
    orig_argv = list(getattr(sys, "orig_argv", [])) if orig_argv is None else orig_argv
    if argv and os.path.basename(argv[0]) in COMMAND_NAMES:
        return True
    options = iter(orig_argv[1:])  # the interpreter's own options, up to -m, -c or a script
    for option in options:
        if option == "-m":
            return next(options, None) == COMMAND_MODULE
        if option.startswith("-m"):
            return option[2:] == COMMAND_MODULE
        if option in ("-X", "-W"):  # an option with a value of its own
            next(options, None)
        elif option == "-c" or not option.startswith("-"):  # a command string, or a script
            return False
    return False


def hold_if_scfusion_command() -> StopSignals | None:
    """In the `scfusion` command's main thread: `hold_process_signals()`; elsewhere nothing.

    What runs before this call (the scfusion_ti and scfusion_ti.run packages, this module) imports
    nothing heavy (no `typing`, no `pathlib`): a signal that arrives before it is the interpreter's
    (Python's default: a KeyboardInterrupt, exit 130), so that window is kept short (about 7 ms of
    ours after the interpreter's own start-up, docs/RESULTS.md "Reliability")."""
    if not is_scfusion_command() or threading.current_thread() is not threading.main_thread():
        return None
    return hold_process_signals()


def hold_process_signals() -> StopSignals:
    """Record SIGINT, SIGTERM and SIGHUP from now on in the process's StopSignals, deferred (never
    raised where they arrive; see the module docstring); idempotent, main thread only. A SIGHUP
    that is ignored (nohup) stays ignored."""
    global _process
    if _process is not None:
        return _process
    state = StopSignals()
    state._deferring = 1  # the hold: released by release_process_signals, or at exit
    for signum in STOP_SIGNALS:
        if signum == signal.SIGHUP and signal.getsignal(signum) is signal.SIG_IGN:
            continue
        _previous[signum] = signal.signal(signum, state._handle)
    _process = state
    return state


def process_signals() -> StopSignals | None:
    """The process's StopSignals while held (the `scfusion` command), else None."""
    return _process


def release_process_signals() -> None:
    """Put the handlers the hold replaced back (a command that handles Ctrl-C its own way); a
    signal recorded until then raises RunStopped here."""
    global _process
    state, _process = _process, None
    if state is None:
        return
    for signum, handler in _previous.items():
        signal.signal(signum, handler)
    _previous.clear()
    state.raise_if_stopped()
