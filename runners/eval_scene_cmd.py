"""`scfusion eval-scene RUN_DIR [GT]`: scene-level scores of a run against its room's ground truth."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np
import typer
import yaml

from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.scannet_mesh import scannet_ground_truth
from scfusion_ti.evaluation.scene import (
    MapPrediction,
    VoxelGrid,
    load_ground_truth,
    load_map_prediction,
    sample_on_grid,
    scene_confusions,
    scene_scores,
    table2_markdown,
)
from scfusion_ti.evaluation.trust import object_trust, outside_room, trust_markdown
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
    room: Optional[str] = typer.Option(
        None, "--room", help="The simulated room the run scanned, for the label-trust numbers: sim:SEED or a "
        "recording folder with the simulator's room.json (default: the run's source, when it is one)."
    ),
) -> None:
    """Per-class IoU, precision and recall (-s surfaces, -f filled) and geometric IoU of a run.

    For a simulated room (the run's source, or --room) also label trust: per furniture object the
    share of its occupied voxels that carry its majority label, and the share of occupied voxels
    more than 15 cm beyond the room's walls, floor and ceiling (JSON key "trust").

    Examples:

      scfusion eval-scene runs/latest

      scfusion eval-scene runs/room3 /data/room3/gt_voxels.npz --out room3.json

      scfusion eval-scene runs/scene0000 --scannet-gt scans/scene0000_00/scene0000_00_vh_clean_2.labels.ply
    """
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: run folder not found")
    marker = require_complete_run(run_dir)
    if scannet_gt is not None and ground_truth is not None:
        raise UserError("give either GROUND_TRUTH (gt_voxels.npz) or --scannet-gt, not both")
    if scannet_gt is not None and room is not None:
        raise UserError("--room needs the simulator's gt_voxels.npz, not --scannet-gt")
    fusion_mode = _fusion_mode(run_dir)
    prediction = load_map_prediction(run_dir / "map.npz", fusion_mode=fusion_mode)
    if scannet_gt is not None:
        truth = scannet_ground_truth(scannet_gt, prediction.voxel_size)
    else:
        truth = load_ground_truth(ground_truth or run_dir / "gt_voxels.npz")
    scores = scene_scores(scene_confusions(truth, prediction))
    table = table2_markdown({run_dir.name: scores})
    if scannet_gt is None:
        trust = _label_trust(room, marker.get("source"), run_dir, truth, prediction, fusion_mode)
        if trust is not None:
            scores["trust"], trust_table = trust
            table += "\n\n" + trust_table
    json_path = out or run_dir / "scene_eval.json"
    json_path.write_text(json.dumps(scores, indent=2))
    json_path.with_suffix(".md").write_text(table + "\n")
    typer.echo(table)
    typer.echo(f"wrote {json_path} and {json_path.with_suffix('.md')}", err=True)


def _label_trust(room: Optional[str], source: object, run_dir: Path, truth: VoxelGrid,
                 prediction: MapPrediction, fusion_mode: str) -> Optional[tuple[dict, str]]:
    """(JSON, markdown) of the label-trust metrics when the run's room is a simulated one (--room, else
    the run's source); None when it is not. The rebuilt room must voxelize exactly to the ground truth
    (a UserError with --room, else a note and no trust numbers)."""
    named = room if room is not None else source
    if not isinstance(named, str) or not named:
        return None
    from sim_sensor.room_truth import room_truth, scene_of_source  # trimesh and scipy load only here

    found = scene_of_source(named)
    if found is None:
        if room is not None:
            raise UserError(f"--room {room}: neither sim:SEED nor a folder with the simulator's room.json")
        return None
    scene, name = found
    room_gt = room_truth(scene, truth.voxel_size, name)
    if (room_gt.objects.label.shape != truth.label.shape or not np.allclose(room_gt.origin, truth.origin)
            or not np.array_equal(room_gt.objects.label, truth.label)):
        message = f"{name}: the rebuilt room does not voxelize to the run's ground truth"
        if room is not None:
            raise UserError(message)
        typer.echo(f"no label-trust numbers: {message}", err=True)
        return None
    sampled = sample_on_grid(prediction, truth)
    objects = object_trust(room_gt.objects.instance, room_gt.objects.classes, sampled["label"], sampled["occupied"])
    # The voxels depth made occupied: completion never changes a depth-observed voxel's occupancy
    # (DESIGN.md section 5.5); a naive run's prediction replaces occupancy, so read the depth map's.
    depth = prediction if fusion_mode == "gated" else load_map_prediction(run_dir / "map.npz", "gated")
    outside = outside_room(prediction.occupied, prediction.origin, prediction.voxel_size, prediction.world_to_map,
                           room_gt.shell, mapping_occupied=depth.occupied & depth.observed)
    document = {"room": name, "objects": objects.as_dict(), "outside_room": outside.as_dict()}
    return document, trust_markdown(objects, outside)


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
