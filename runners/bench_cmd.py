"""`scfusion bench ...`: speed benchmarks that print ratios against a reference measured in the same run."""

from __future__ import annotations

import typer

bench_app = typer.Typer(help="Speed benchmarks (not tests).", no_args_is_help=True)


def register(app: typer.Typer) -> None:
    from runners import bench_backend, bench_completion, bench_frontend

    for module in (bench_backend, bench_frontend, bench_completion):
        module.register(bench_app)
    app.add_typer(bench_app, name="bench")
