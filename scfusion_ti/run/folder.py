"""Where a run writes: exactly `--out DIR`, or a new timestamped folder under `runs/` with a
`runs/latest` link to it."""

from __future__ import annotations

import os
import shutil
from datetime import datetime
from pathlib import Path

from scfusion_ti.errors import UserError

# Everything a run writes; --overwrite removes exactly these, nothing else in the folder.
RUN_OUTPUTS = (
    "map.npz", "map_state.npz", "mesh.ply", "points.ply", "config.yaml", "timings.json", "summary.md",
    "gt_voxels.npz", "views.png", "latency.png",
)
LATEST_LINK = "latest"


def prepare_run_folder(out: Path | None, overwrite: bool, runs_root: Path = Path("runs")) -> tuple[Path, bool]:
    """The folder to write into and whether this call created it. An existing non-empty `out` is
    refused unless `overwrite`, which removes the previous run's outputs from it."""
    if out is None:
        return new_timestamped_folder(runs_root), True
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a folder")
    created = not out.exists()
    if not created and any(out.iterdir()):
        if not overwrite:
            raise UserError(f"{out}: folder is not empty; pass --overwrite to replace the run outputs in it")
        remove_run_outputs(out)
    _make_folder(out)
    return out, created


def remove_run_outputs(folder: Path) -> None:
    for name in RUN_OUTPUTS:
        path = folder / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


def new_timestamped_folder(runs_root: Path, now: datetime | None = None) -> Path:
    """runs/YYYYmmdd-HHMMSS (with -2, -3, ... if taken), and runs/latest pointing at it."""
    stamp = (now or datetime.now()).strftime("%Y%m%d-%H%M%S")
    _make_folder(runs_root)
    for attempt in range(1, 1000):
        folder = runs_root / (stamp if attempt == 1 else f"{stamp}-{attempt}")
        try:
            folder.mkdir()
        except FileExistsError:
            continue
        except OSError as error:
            raise UserError(f"{folder}: cannot create the run folder ({error.strerror})") from None
        point_latest_at(folder)
        return folder
    raise UserError(f"{runs_root}: too many runs started in the second {stamp}")


def point_latest_at(folder: Path) -> None:
    """runs/latest -> folder, replaced atomically (a relative link, so the runs folder can move)."""
    link = folder.parent / LATEST_LINK
    if link.exists() and not link.is_symlink():
        return  # someone's own file or folder called `latest`: leave it alone
    staging = folder.parent / f".{LATEST_LINK}.{os.getpid()}"
    staging.unlink(missing_ok=True)
    staging.symlink_to(folder.name, target_is_directory=True)
    os.replace(staging, link)


def discard_failed_run(folder: Path, created: bool) -> None:
    """After a run that could not start: remove the folder if this run created it and left it empty."""
    if created and folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()
        link = folder.parent / LATEST_LINK
        if link.is_symlink() and os.readlink(link) == folder.name:
            link.unlink()


def _make_folder(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UserError(f"{folder}: cannot create the folder ({error.strerror})") from None
