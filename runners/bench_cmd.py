"""`scfusion bench ...`: speed benchmarks that print ratios against a reference measured in the same run."""

from __future__ import annotations

import typer

bench_app = typer.Typer(help="Speed benchmarks (not tests).", no_args_is_help=True)


def register(app: typer.Typer) -> None:
    # Each benchmark module adds its commands to bench_app.
    from runners import bench_backend; bench_backend.register(bench_app)  # noqa: E702
    app.add_typer(bench_app, name="bench")
