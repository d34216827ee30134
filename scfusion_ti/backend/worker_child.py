"""The completion worker process's own entry point.

`backend/worker_process.py` starts each worker with `subprocess` as a fresh interpreter running
`main()` here (`python -c "...; from scfusion_ti.backend.worker_child import main; main()" JOBS_FD
OUTCOMES_FD PARENT_PID DEATH_SIGNAL`), never through `multiprocessing`: spawn and forkserver prepare a
child by importing the caller's `__main__` again, so a plain script without
`if __name__ == "__main__":` re-ran itself in every worker and each one died in its bootstrapping
phase ("An attempt has been made to start a new process before the current process has finished
its bootstrapping phase"), every box lost. Here nothing of the caller runs: a script, a notebook,
a pytest test or an interactive shell start workers alike. And no fork: the owner's Taichi, oneDNN
and CUDA threads are never copied half-alive.

The child imports only the standard library until the owner's first message has arrived: the
owner's `sys.path` (so that a completer's recipe, or a test's fake, unpickles as it was pickled)
and the pickled setup. Then `worker_serve.serve_child` (torch and the job code) answers jobs until the
owner says stop or closes the pipe.

Dying with the owner (DESIGN.md section 1): the child ignores SIGINT and SIGHUP (the terminal
sends them to the whole process group; the owner decides how a run stops), and exits within a
fraction of a second when the owner's process is gone, even in the middle of a job: on Linux the
kernel sends it SIGKILL when the owner dies (prctl PR_SET_PDEATHSIG; asked for only when the
owner's main thread started it, since the kernel ties the signal to the starting thread), and a
watchdog thread checks its parent process id every `PARENT_CHECK_S` everywhere.

What crosses the pipes, and how, is `framing.py` (standard library only too).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

from scfusion_ti.backend.framing import ChannelClosed, read_message

PARENT_CHECK_S = 0.2  # the watchdog's period: the child outlives a SIGKILLed owner by at most about this
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent_pid: int, death_signal: bool) -> None:
    """Exit as soon as the process `parent_pid` is gone (module docstring)."""
    if death_signal and sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(ctypes.c_int(_PR_SET_PDEATHSIG), ctypes.c_ulong(int(signal.SIGKILL)), ctypes.c_ulong(0),
                       ctypes.c_ulong(0), ctypes.c_ulong(0))
        except (OSError, AttributeError):
            pass  # the watchdog below still ends it
    if os.getppid() != parent_pid:  # the owner died before the signal was asked for
        os._exit(0)
    threading.Thread(target=_watch_parent, args=(parent_pid,), name="parent-watchdog", daemon=True).start()


def _watch_parent(parent_pid: int) -> None:
    while True:
        time.sleep(PARENT_CHECK_S)
        if os.getppid() != parent_pid:  # re-parented: the owner's process is gone
            os._exit(0)


def main(argv: list[str] | None = None) -> None:
    """The child's main (argv: JOBS_FD OUTCOMES_FD PARENT_PID DEATH_SIGNAL)."""
    args = sys.argv[1:] if argv is None else argv
    jobs_fd, outcomes_fd, parent_pid, death_signal = (int(value) for value in args[:4])
    for signum in (signal.SIGINT, getattr(signal, "SIGHUP", None)):
        if signum is not None:
            signal.signal(signum, signal.SIG_IGN)
    die_with_parent(parent_pid, bool(death_signal))  # first: the setup below may take seconds
    jobs = os.fdopen(jobs_fd, "rb")
    outcomes = os.fdopen(outcomes_fd, "wb")
    try:
        setup = read_message(jobs)  # plain values only: {"sys_path": [...], "payload": bytes}
    except ChannelClosed:
        return
    owners = [str(entry) for entry in setup["sys_path"]]
    sys.path[:] = owners + [entry for entry in sys.path if entry not in owners]  # the owner's first
    # Only now, with the owner's sys.path: the child stays standard-library-only until set up.
    from scfusion_ti.backend.worker_serve import serve_child

    serve_child(jobs, outcomes, setup["payload"])


if __name__ == "__main__":
    main()
