"""Where a run writes: exactly `--out DIR`, or a new timestamped folder under `runs/` with a
`runs/latest` link to it; and how, so that nothing is lost whatever happens (docs/FORMATS.md):

- a lock: one run at a time writes into a folder (`RunFolderLock`, an advisory `flock`);
- staged outputs: a run writes every file into a hidden staging folder inside the run folder and
  moves them into place only once all are written (`StagedOutputs`), so a previous run's outputs
  stay whole until the new ones replace them and no file under a final name is ever cut short;
- a marker: `run.json` is moved in last and says the run's status; a folder without it is
  incomplete (`require_complete_run`).
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
from datetime import datetime
from pathlib import Path
from typing import Any

from scfusion_ti.errors import UserError
from scfusion_ti.text import printable

MARKER = "run.json"  # written last: the run's status, counts and outputs
MARKER_FORMAT = "scfusion-run"
# Everything a run writes; --overwrite replaces exactly these, nothing else in the folder.
RUN_OUTPUTS = (
    "map.npz", "map_state.npz", "mesh.ply", "points.ply", "config.yaml", "timings.json", "summary.md",
    "gt_voxels.npz", "views.png", "latency.png", "stream.csv", MARKER,
)
LATEST_LINK = "latest"
LOCK_FILE = ".scfusion.lock"
STAGING_PREFIX = ".staging-"


def prepare_run_folder(out: Path | None, overwrite: bool, runs_root: Path = Path("runs")) -> tuple[Path, bool]:
    """The folder to write into and whether this call created it. An existing `out` holding anything
    but our own hidden files is refused unless `overwrite`; nothing is removed here (the new outputs
    replace the old ones when they are complete, `StagedOutputs.commit`)."""
    if out is None:
        return new_timestamped_folder(runs_root), True
    out = Path(out)
    check_path_length(out, "--out")
    # `created` is what this call's own mkdir did: two runs racing for a new --out cannot both
    # believe they created it (and so both think it theirs to remove, discard_failed_run).
    try:
        out.mkdir(parents=True)
        created = True
    except FileExistsError:
        created = False
    except OSError as error:
        raise UserError(f"{printable(out)}: cannot create the folder ({error.strerror})") from None
    try:
        if not out.is_dir():
            raise UserError(f"{printable(out)}: exists and is not a folder")
        if not created and not overwrite and any(not _ours(path.name) for path in out.iterdir()):
            raise UserError(f"{printable(out)}: folder is not empty; pass --overwrite to replace the run outputs in it")
    except OSError as error:
        raise UserError(f"{printable(out)}: cannot read the folder ({error.strerror})") from None
    return out, created


# Linux's limits (NAME_MAX, PATH_MAX); a file system may allow less, which pathconf says.
NAME_MAX_BYTES = 255
PATH_MAX_BYTES = 4096


def check_path_length(path: Path, flag: str) -> None:
    """A one-line UserError naming `flag` if a name in `path` or the whole path is longer than the
    system takes (instead of an OSError 'File name too long' from the first call that uses it)."""
    try:
        name_max = os.pathconf(_existing_ancestor(path), "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = NAME_MAX_BYTES
    for part in Path(path).parts:
        size = len(os.fsencode(part))
        if size > name_max:
            shown = printable(part)
            raise UserError(f"{flag}: the name '{shown[:40]}...' is {size} bytes, longer than the {name_max} a file "
                            "name may have here")
    size = len(os.fsencode(os.path.abspath(path)))
    if size >= PATH_MAX_BYTES:
        raise UserError(f"{flag}: the path is {size} bytes long, the system takes paths under {PATH_MAX_BYTES} bytes")


def _existing_ancestor(path: Path) -> Path:
    for candidate in (Path(os.path.abspath(path)), *Path(os.path.abspath(path)).parents):
        try:
            if candidate.is_dir():
                return candidate
        except OSError:
            continue
    return Path("/")


def _ours(name: str) -> bool:
    return name == LOCK_FILE or name.startswith(STAGING_PREFIX)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


class RunFolderLock:
    """An exclusive advisory lock (flock) on `folder/.scfusion.lock` while a run writes into the
    folder; a second run is refused with a one-line error. The kernel drops the lock when the
    process ends, however it ends, so a killed run never leaves the folder locked."""

    def __init__(self, folder: Path) -> None:
        self.path = Path(folder) / LOCK_FILE
        self._fd: int | None = None

    def __enter__(self) -> "RunFolderLock":
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as error:
            raise UserError(f"{printable(self.path.parent)}: cannot write into the run folder ({error.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            if error.errno in (errno.EWOULDBLOCK, errno.EACCES):
                raise UserError(f"{printable(self.path.parent)}: another scfusion run (pid {holder}) is writing into "
                                "this folder; wait for it or choose another --out") from None
            raise
        if not _still_linked(fd, self.path):
            # The folder was removed (a run that created it and failed, discard_failed_run) between
            # our open and our lock: the lock guards nothing; say so rather than write nowhere.
            os.close(fd)
            raise UserError(f"{printable(self.path.parent)}: the run folder was removed while this run started; "
                            "run it again")
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing drops the lock; the file stays (removing it would race)
            self._fd = None


def _still_linked(fd: int, path: Path) -> bool:
    """Whether the open lock file `fd` is still the file at `path` (not unlinked or replaced)."""
    try:
        opened, linked = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (opened.st_dev, opened.st_ino) == (linked.st_dev, linked.st_ino)


def _lock_if_free(folder: Path) -> int | None:
    """The folder's lock taken without waiting, as an open descriptor (close it to release), or None
    if another run holds it (or the folder cannot be locked)."""
    path = Path(folder) / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    if not _still_linked(fd, path):
        os.close(fd)
        return None
    return fd


class StagedOutputs:
    """A hidden staging folder inside the run folder for the run's files, and their move into place.
    Made up front, so an unwritable folder is found before the first frame; leftovers of killed
    runs (their staging folders) are removed then. Hold the folder's `RunFolderLock` around it."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        for leftover in self.folder.glob(f"{STAGING_PREFIX}*"):
            _remove(leftover)
        self.staging = self.folder / f"{STAGING_PREFIX}{os.getpid()}"
        try:
            self.staging.mkdir()
            (self.staging / ".probe").write_bytes(b"")
            (self.staging / ".probe").unlink()
        except OSError as error:
            _remove(self.staging)
            raise UserError(f"{printable(self.folder)}: cannot write into the run folder ({error.strerror})") from None

    def commit(self, marker: dict[str, Any]) -> None:
        """Move the staged files into the run folder, replacing the previous run's (each move an
        atomic rename), then write `run.json` with `marker` last. The previous marker goes first, so
        a folder caught between the two runs' files is marked incomplete, never mistaken for either."""
        staged = sorted(path.name for path in self.staging.iterdir())
        (self.folder / MARKER).unlink(missing_ok=True)
        for name in staged:
            os.replace(self.staging / name, self.folder / name)
        for name in RUN_OUTPUTS:
            if name not in staged and name != MARKER:
                _remove(self.folder / name)
        document = {"format": MARKER_FORMAT, **marker, "outputs": [*staged, MARKER]}
        temporary = self.staging / MARKER
        temporary.write_text(json.dumps(document, indent=2) + "\n")
        os.replace(temporary, self.folder / MARKER)
        self.staging.rmdir()

    def discard(self) -> None:
        """Remove what was staged; the run folder keeps the previous run's outputs untouched."""
        _remove(self.staging)


def check_room_for_outputs(folder: Path, expected_bytes: int) -> None:
    """A UserError with the numbers if the folder's file system has less free space than the run's
    outputs are expected to take (found before the first frame, not after the whole run)."""
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return  # no answer (an exotic file system): the writing itself will say if it fails
    if free < expected_bytes:
        raise UserError(f"{printable(folder)}: not enough free disk space for the run outputs (about {_megabytes(expected_bytes)} "
                        f"expected, {_megabytes(free)} free); free some space or choose another --out")


def _megabytes(count: int) -> str:
    return f"{count / 1e6:.1f} MB"


def require_complete_run(folder: Path) -> dict[str, Any]:
    """The run.json of a run folder; a UserError if the run never finished writing it."""
    path = Path(folder) / MARKER
    try:
        document = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{printable(folder)}: incomplete run folder (no {MARKER}: the run was killed, failed, or is "
                        "still writing); run it again") from None
    except (OSError, ValueError) as error:
        raise UserError(f"{printable(path)}: unreadable run marker ({error})") from None
    if not isinstance(document, dict) or document.get("format") != MARKER_FORMAT:
        raise UserError(f"{printable(path)}: not a run marker (format {MARKER_FORMAT!r} expected)")
    return document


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
            raise UserError(f"{printable(folder)}: cannot create the run folder ({error.strerror})") from None
        point_latest_at(folder)
        return folder
    raise UserError(f"{printable(runs_root)}: too many runs started in the second {stamp}")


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
    """After a run that could not start: remove the folder if this run created it and left nothing
    in it but its lock and staging folder. Call it after leaving the run's RunFolderLock: it takes
    the folder's lock itself and removes nothing unless it gets it, so a run refused by the lock
    never touches the holder's folder, its staging folder included (issue 32)."""
    if not created or not folder.is_dir():
        return
    fd = _lock_if_free(folder)
    if fd is None:
        return  # another run holds the folder: it is that run's, whatever this one created
    try:
        if all(_ours(path.name) for path in folder.iterdir()):
            shutil.rmtree(folder)
            link = folder.parent / LATEST_LINK
            if link.is_symlink() and os.readlink(link) == folder.name:
                link.unlink()
    except OSError:
        pass  # cleaning up after a run that failed anyway: the failure is what gets reported
    finally:
        if fd is not None:
            os.close(fd)


def _make_folder(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UserError(f"{printable(folder)}: cannot create the folder ({error.strerror})") from None
