"""`scfusion config dump`: the defaults (or a resolved config) as YAML."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from runners.options import ConfigFile, SetOverrides
from scfusion_ti.cli_support import resolve_config
from scfusion_ti.config import config_to_yaml

config_app = typer.Typer(help="Show the configuration.", no_args_is_help=True)


@config_app.command("dump")
def dump(
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Write to this file instead of stdout."),
    config_file: Optional[Path] = ConfigFile,
    overrides: Optional[list[str]] = SetOverrides,
) -> None:
    """Write the configuration as YAML: the defaults, or a file with --set applied.

    Example: scfusion config dump --set map.voxel_size=0.04 > my.yaml
    """
    text = config_to_yaml(resolve_config(config_file, overrides))
    if out is None:
        typer.echo(text, nl=False)
    else:
        out.write_text(text)
        typer.echo(f"wrote {out}", err=True)


def register(app: typer.Typer) -> None:
    app.add_typer(config_app, name="config")
