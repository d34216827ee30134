"""`scfusion eval-scene RUN_DIR [GT]`: scene-level scores of a run against its room's ground truth."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
import yaml

from scfusion_ti.errors import UserError
from scfusion_ti.run.folder import require_complete_run


def eval_scene(
    run_dir: Path = typer.Argument(..., help="A run folder (holds map.npz and config.yaml)."),
    ground_truth: Optional[Path] = typer.Argument(
        None, help="gt_voxels.npz in the recorded world frame (default: RUN_DIR/gt_voxels.npz)."
    ),
    scannet_gt: Optional[Path] = typer.Option(
        None, "--scannet-gt", help="A ScanNet labelled mesh (SCAN_vh_clean_2.labels.ply, NYU40 ids per vertex) as "
        "ground truth, voxelized at the run's voxel size (surfaces only: read the -s columns)."
    ),
    out: Optional[Path] = typer.Option(
        None, "--out", help="Write JSON here (default RUN_DIR/scene_eval.json, plus scene_eval.md)."
    ),
) -> None:
    """Per-class IoU, precision and recall (-s surfaces, -f filled) and geometric IoU of a run.

    Examples:

      scfusion eval-scene runs/latest

      scfusion eval-scene runs/room3 /data/room3/gt_voxels.npz --out room3.json

      scfusion eval-scene runs/scene0000 --scannet-gt scans/scene0000_00/scene0000_00_vh_clean_2.labels.ply
    """
    from scfusion_ti.evaluation.scene import (
        load_ground_truth,
        load_map_prediction,
        scene_confusions,
        scene_scores,
        table2_markdown,
    )

    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: run folder not found")
    require_complete_run(run_dir)
    if scannet_gt is not None and ground_truth is not None:
        raise UserError("give either GROUND_TRUTH (gt_voxels.npz) or --scannet-gt, not both")
    prediction = load_map_prediction(run_dir / "map.npz", fusion_mode=_fusion_mode(run_dir))
    if scannet_gt is not None:
        from scfusion_ti.evaluation.scannet_mesh import scannet_ground_truth

        truth = scannet_ground_truth(scannet_gt, prediction.voxel_size)
    else:
        truth = load_ground_truth(ground_truth or run_dir / "gt_voxels.npz")
    scores = scene_scores(scene_confusions(truth, prediction))
    table = table2_markdown({run_dir.name: scores})
    json_path = out or run_dir / "scene_eval.json"
    json_path.write_text(json.dumps(scores, indent=2))
    json_path.with_suffix(".md").write_text(table + "\n")
    typer.echo(table)
    typer.echo(f"wrote {json_path} and {json_path.with_suffix('.md')}", err=True)


def _fusion_mode(run_dir: Path) -> str:
    """The run's fusion mode from its config.yaml (gated when the file says nothing)."""
    path = run_dir / "config.yaml"
    if not path.is_file():
        return "gated"
    try:
        config = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as error:
        raise UserError(f"{path}: not valid YAML ({str(error).splitlines()[0]})") from None
    mode = (config.get("fusion") or {}).get("mode", "gated")
    if mode not in ("gated", "naive"):
        raise UserError(f"{path}: unknown fusion.mode '{mode}'")
    return mode


def register(app: typer.Typer) -> None:
    app.command("eval-scene")(eval_scene)
