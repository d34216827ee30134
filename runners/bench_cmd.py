"""`scfusion bench ...`: speed benchmarks that print ratios against a reference measured in the same run,
`bench drift`: mapping accuracy under pose drift, and `bench odometry`: poses from the depth against true ones."""

from __future__ import annotations

import typer

bench_app = typer.Typer(help="Speed benchmarks, and mapping accuracy under pose drift and with odometry (not tests).",
                        no_args_is_help=True)


def register(app: typer.Typer) -> None:
    from runners import bench_backend, bench_blocks, bench_completion, bench_drift, bench_frontend, bench_odometry

    for module in (bench_backend, bench_frontend, bench_completion, bench_blocks, bench_drift, bench_odometry):
        module.register(bench_app)
    app.add_typer(bench_app, name="bench")
