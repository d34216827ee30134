"""Options shared by several subcommands."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from scfusion_ti.config import Config, load_config

ConfigFile = typer.Option(None, "--config", help="YAML config file (see `scfusion config dump`).")
SetOverrides = typer.Option(
    None, "--set", help="Override one value, e.g. --set submap.tau_t=60 (repeatable)."
)


def resolve_config(config_file: Optional[Path], overrides: Optional[list[str]], *more: str) -> Config:
    """The defaults, then the file, then each --set, then the subcommand's own flags (`more`)."""
    return load_config(config_file, [*(overrides or []), *more])
