"""The `scfusion` console script. Each subcommand lives in its own module and registers here."""

from __future__ import annotations

import logging
import os
import sys

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # before anything imports pyrender

import typer

from runners import (
    bench_backend,
    bench_blocks,
    bench_completion,
    bench_drift,
    bench_frontend,
    bench_odometry,
    bench_sim,
    benchmark_cmd,
    config_cmd,
    eval_scene_cmd,
    eval_submaps_cmd,
    gen_data_cmd,
    inspect_cmd,
    profile_cmd,
    run_cmd,
    sim_cmd,
    sweep_cmd,
    train_cmd,
)
from scfusion_ti import __version__
from scfusion_ti.errors import UserError
from scfusion_ti.run.signals import (
    RunStopped,
    hold_process_signals,
    process_signals,
    release_process_signals,
    stop_exit_code,
)
from scfusion_ti.text import printable

# Commands that act on stop signals at safe points of their own (scfusion_ti/run/signals.py); the
# others get the handlers they had before the `scfusion` command held them (Python's: Ctrl-C is a
# KeyboardInterrupt where it lands, SIGTERM and SIGHUP end the process).
HOLDS_STOP_SIGNALS = ("run",)
# Commands renamed so that a newcomer tells them apart: the old names still work, hidden, for a release,
# and say so in one line on stderr.
RENAMED = {"bench": "speed", "benchmark": "accuracy"}

app = typer.Typer(
    name="scfusion",
    help=(
        "Real-time incremental 3D reconstruction with semantic scene completion.\n\n"
        "Examples:\n\n"
        "  scfusion inspect ../shared/data/redwood_livingroom_5frames\n\n"
        "  scfusion config dump > my.yaml\n\n"
        "  scfusion run sim:0 --out runs/room0 --set submap.tau_t=60\n\n"
        "  scfusion profile sim:0 --rate 30\n\n"
        "  scfusion accuracy --rooms 20 --out runs/benchmark --workers 2\n\n"
        "  scfusion speed frontend sim:0 --frames 150"
    ),
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
speed_app = typer.Typer(
    help="Speed benchmarks against references measured in the same run, and mapping accuracy under pose drift "
    "and with odometry (not tests; the scene benchmark is `scfusion accuracy`).",
    no_args_is_help=True,
)


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"scfusion-ti {__version__}")
        raise typer.Exit()


def stopped_while_starting(stop: RunStopped) -> int:
    """One line for a stop signal that arrived before a command did anything; its exit status."""
    typer.echo(f"stopped ({stop}) while starting; nothing written", err=True)
    return stop_exit_code(stop.signum)


@app.callback()
def _root(
    ctx: typer.Context,
    version: bool = typer.Option(
        False, "--version", callback=_version_callback, is_eager=True, help="Print the version and exit."
    ),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Debug logging."),
) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(levelname)s: %(message)s",
        stream=sys.stderr,
    )
    # PyOpenGL announces at INFO that its optional accelerator is missing; nothing a user can act on.
    logging.getLogger("OpenGL").setLevel(logging.WARNING)
    if ctx.invoked_subcommand in RENAMED:
        old, new = ctx.invoked_subcommand, RENAMED[ctx.invoked_subcommand]
        typer.echo(f"note: `scfusion {old}` is now `scfusion {new}`; the old name goes in a later release", err=True)
    try:
        if ctx.invoked_subcommand not in HOLDS_STOP_SIGNALS:
            release_process_signals()
        elif (held := process_signals()) is not None:
            held.raise_if_stopped()
    except RunStopped as stop:
        raise typer.Exit(stopped_while_starting(stop)) from None


def _register() -> None:
    # Explicit, in pipeline order; each module adds its own commands (the speed benchmarks to their group).
    for module in (
        config_cmd, inspect_cmd, run_cmd, profile_cmd, sim_cmd, gen_data_cmd, train_cmd, eval_submaps_cmd,
        eval_scene_cmd, benchmark_cmd, sweep_cmd,
    ):
        module.register(app)
    for module in (bench_sim, bench_backend, bench_frontend, bench_completion, bench_blocks, bench_drift, bench_odometry):
        module.register(speed_app)
    app.add_typer(speed_app, name="speed")
    # The old names (RENAMED), hidden from --help.
    app.add_typer(speed_app, name="bench", hidden=True)
    app.command("benchmark", hidden=True)(benchmark_cmd.accuracy)


_register()


def main() -> None:
    """Run the CLI; a user's mistake is one line on stderr and exit status 2, never a traceback.
    A stop signal is honoured from the process's first instruction (runners/__init__.py holds
    them): one that arrived while starting exits 128 + its number with one line, nothing written;
    one that arrives after `scfusion run`'s outputs are written still gives that status."""
    signals = hold_process_signals()  # held since runners/__init__.py in the `scfusion` command
    # A path that is not UTF-8 (scfusion_ti/text.py) is printed with escapes, not a UnicodeEncodeError.
    for stream in (sys.stdout, sys.stderr):
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")
    try:
        signals.raise_if_stopped()  # a signal during the imports
        try:
            app()
        except SystemExit as done:
            # A signal the run recorded after its last check (its outputs were complete by then).
            held = process_signals()
            if done.code in (0, None) and held is not None and held.first is not None:
                sys.exit(stop_exit_code(held.first))
            raise
    except RunStopped as stop:
        sys.exit(stopped_while_starting(stop))
    except UserError as error:
        # A name that is not UTF-8 shows as \xNN, as documented (docs/FORMATS.md), not as \udcNN.
        typer.echo(f"error: {printable(str(error))}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
