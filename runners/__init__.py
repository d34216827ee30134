"""Command-line entry points: `scfusion` and its subcommands."""
