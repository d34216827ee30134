"""`scfusion eval-submaps CKPT DATA`: sub-map metrics of a checkpoint (paper tables 1 and 4)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from tqdm import tqdm

from scfusion_ti.completion.shards import iter_split, load_split, read_manifest
from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.metrics import markdown_table
from scfusion_ti.limits import check_threads

_TITLES = {
    "all": "All voxels",
    "observed": "Observed voxels (input mask 0)",
    "unknown": "Unknown voxels (input mask 1)",
}


def eval_submaps(
    checkpoint: Path = typer.Argument(..., help="A completion checkpoint (.pt)."),
    data: Path = typer.Argument(..., help="A `scfusion gen-data` folder."),
    split: str = typer.Option("test", "--split", help="train | val | test."),
    out: Optional[Path] = typer.Option(None, "--out", help="Also write submap_eval.md and submap_eval.json here."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Evaluate only the split's first N sub-maps."),
    threads: int = typer.Option(0, "--threads", help="torch threads (0: torch's default)."),
) -> None:
    """Sub-map metrics of a checkpoint: the paper's tables 1 and 4, on all, observed and unknown voxels.

    Per-class IoU, precision and recall come from one confusion matrix over the whole split; the
    mean is over the non-empty classes present. Also: class-agnostic geometric IoU on unknown voxels.

    Example: scfusion eval-submaps runs/train_full/best.pt data/submaps --out runs/train_full
    """
    check_threads(threads, "--threads", zero_means="torch's default")  # before torch loads (seconds)
    # torch loads only for this command, not for `scfusion --help`
    import torch

    from scfusion_ti.completion.evaluate import report, split_confusions
    from scfusion_ti.completion.predictor import Completer

    if threads:
        torch.set_num_threads(threads)
    completer = Completer.from_checkpoint(checkpoint)
    manifest = read_manifest(data)
    if split not in manifest.splits:
        raise UserError(f"{data}: no split '{split}' (has {', '.join(manifest.splits)})")
    if limit is not None:
        limited = load_split(manifest, split, limit=limit)
        batches, total = [limited], len(limited)
    else:
        batches, total = iter_split(manifest, split), manifest.counts.get(split)
    with tqdm(total=total, desc=f"eval {split}", unit="sub-map", dynamic_ncols=True) as bar:
        confusions = split_confusions(completer, batches, on_submap=lambda: bar.update(1))
    if confusions["all"].sum() == 0:
        raise UserError(f"{data}: the {split} split holds no sub-maps")
    result = report(confusions)
    info = completer.info
    result.update(
        checkpoint=str(checkpoint), variant=info.variant, width=info.width, step=info.step,
        trained_on_sha256=info.data_sha256, data=str(data), data_sha256=manifest.sha256, split=split,
        submaps=int(confusions["all"].sum() // manifest.submap_size**3),
    )
    text = _markdown(result)
    typer.echo(text)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "submap_eval.md").write_text(text + "\n")
        (out / "submap_eval.json").write_text(json.dumps(result, indent=2) + "\n")
        typer.echo(f"wrote {out / 'submap_eval.md'} and {out / 'submap_eval.json'}", err=True)


def _markdown(result: dict) -> str:
    lines = [
        f"Sub-map evaluation of `{result['checkpoint']}` ({result['variant']}, width {result['width']:g}, "
        f"step {result['step']}) on the {result['split']} split of `{result['data']}` "
        f"({result['submaps']} sub-maps, data {result['data_sha256'][:12]}).",
    ]
    for region, title in _TITLES.items():
        lines += ["", f"### {title}", "", markdown_table(result["regions"][region]["table"])]
    geometric = result["geometric_unknown"]
    cells = " | ".join("-" if geometric[k] is None else f"{geometric[k]:.3f}" for k in ("IoU", "Precision", "Recall"))
    lines += ["", "### Geometric completion (occupied = label != 0) on unknown voxels", "",
              "| IoU | Precision | Recall |", "|---|---|---|", f"| {cells} |"]
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    app.command("eval-submaps")(eval_submaps)
