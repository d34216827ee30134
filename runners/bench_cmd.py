"""`scfusion bench ...`: speed benchmarks that print ratios against a reference measured in the same run,
and `bench drift`: mapping accuracy under pose drift."""

from __future__ import annotations

import typer

bench_app = typer.Typer(help="Speed benchmarks, and mapping accuracy under pose drift (not tests).",
                        no_args_is_help=True)


def register(app: typer.Typer) -> None:
    from runners import bench_backend, bench_blocks, bench_completion, bench_drift, bench_frontend

    for module in (bench_backend, bench_frontend, bench_completion, bench_blocks, bench_drift):
        module.register(bench_app)
    app.add_typer(bench_app, name="bench")
