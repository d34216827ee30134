"""The Python API (README "Python API"). Two ways in, the same system behind both:

- a reader: open a sequence, make a reconstruction, feed it the reader's frames;
- numpy: `DepthReconstruction(config, intrinsics, width, height)`, then
  `integrate(depth, intrinsics, camera_to_world)` with your own arrays.

Out come numpy arrays (`export()`: map.npz's; `occupied_voxels()`, `mesh()`: world frame), a
trimesh or Open3D mesh, and mesh files. `import scfusion_ti` gives these names without loading
Taichi or torch; they load on first use.

    from scfusion_ti import load_config, open_sequence, reconstruction, write_mesh

    sequence = open_sequence("sim:0", sim_frames=20)            # or a recorded folder / .sens file
    config = load_config(overrides=["pipeline.completion=false"])
    with reconstruction(config, sequence) as system:
        for frame in sequence:
            system.integrate(frame)
        system.finish()
        arrays = system.export()                                 # map.npz's arrays (docs/FORMATS.md)
    write_mesh(arrays, "room.ply")                               # in the recording's world frame

A closed system (the end of its `with` block, or `close()`) refuses every further call with a
`SystemClosedError`: its map went back to the process's pool, where the next system takes it. Its
counters (`frames_integrated`, ...) stay readable.

An application layer (DESIGN.md section 8): it may import the simulator, whose `sim:` scheme it
registers, and it owns the one Taichi start-up of a process that is not the CLI. `start_system` is
the one place here that builds a system, for both ways in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from scfusion_ti.backend.stats import CompletionStatus
from scfusion_ti.config import Config, load_config
from scfusion_ti.errors import SystemClosedError, UserError, missing_extra
from scfusion_ti.geometry import (
    UP_CHOICES,
    auto_up_axis,
    intrinsics_matrix,
    intrinsics_problem,
    pose_problem,
    world_to_map_for_up,
)
from scfusion_ti.map_states import STATE_OCCUPIED
from scfusion_ti.sensor.base import ReaderOptions, SequenceReader
from scfusion_ti.sensor.frame import Frame
from scfusion_ti.sensor.registry import open_source
from sim_sensor.source import register, sim_seed

if TYPE_CHECKING:
    import trimesh

    from scfusion_ti.backend.worker import Completes
    from scfusion_ti.pipeline import FrameReport, SCFusion

NOMINAL_RATE_HZ = 30.0  # gives the numpy API's frames timestamps, as readers of formats without them do
EXACT_FLOAT32_INTEGERS = 2**24  # integer depth up to this converts to float32 exactly


def open_sequence(
    source: str | Path,
    *,
    every: int = 1,
    frames: int | None = None,
    up: str | None = None,
    intrinsics: tuple[float, float, float, float] | None = None,
    depth_scale: float | None = None,
    format: str | None = None,
    colour: bool = False,
    sim_frames: int | None = 60,
) -> SequenceReader:
    """A reader of a recorded sequence (ScanNet export or .sens, TUM, Redwood, 7-Scenes, Replica:
    detected, or `format`) or of `sim:SEED` (a simulated room of `sim_frames` frames at 30 Hz,
    rendered once into the cache; None: a full scan). The keywords are `scfusion run`'s flags.
    colour: frames also carry their RGB image (`Frame.colour`) where the format has registered
    colour, for a config with output.colour = rgb.
    Iterate it for `Frame`s; a bad frame is skipped (`reader.skipped`), a source that cannot be read
    at all raises `UserError`."""
    register()
    options = ReaderOptions(up=up, every=every, frames=frames, intrinsics=intrinsics, depth_scale=depth_scale,
                            format=format, colour=colour)
    if sim_seed(source) is not None:
        return open_source(str(source), options, frames=sim_frames)
    return open_source(Path(source), options)


def reconstruction(config: Config, sequence: SequenceReader, completer: Completes | None = None) -> SCFusion:
    """An `SCFusion` for this sequence: Taichi started (config.pipeline.arch and taichi_threads), the
    map placed around the sequence's first usable camera, and, with completion on, the network of
    config.network loaded (or `completer`) and its worker started. Use it as a context manager, or
    call `close()`, so that the worker stops and the map's memory goes back to the pool."""
    first_pose = sequence.first_valid_pose()
    if first_pose is None:
        raise UserError(f"{sequence.root}: no frame with a usable pose among {len(sequence)} selected")
    return start_system(config, sequence.world_to_map, first_pose, sequence.floor_height, completer)


def prepare_system(config: Config, completer: Completes | None = None) -> Completes | None:
    """What a system needs before its map is placed, each step a one-line error where it fails: the
    map's size checked against this machine, the network of config.network loaded (completion on and
    no `completer` handed in), Taichi started. Returns the completer (None: mapping only)."""
    # Taichi, torch and the map load here and below, not at the top: `import scfusion_ti` and its
    # public names load neither (module docstring).
    from scfusion_ti import runtime
    from scfusion_ti.mapping.occupancy_map import check_map_fits

    check_map_fits(config.map)
    if not config.pipeline.completion:
        completer = None
    elif completer is None:
        from scfusion_ti.completion.predictor import load_completer

        completer = load_completer(config.network, device=config.pipeline.device)
    runtime.init_taichi(config.pipeline.arch, config.pipeline.taichi_threads)
    return completer


def start_system(config: Config, world_to_map: np.ndarray, first_pose: np.ndarray, floor_height: float | None,
                 completer: Completes | None = None) -> SCFusion:
    """The one place the API builds a system (`reconstruction` and `DepthReconstruction`):
    `prepare_system`, then an `SCFusion` whose map is placed around `first_pose` (camera-to-world)
    in the map frame of `world_to_map`; floor_height: map-frame (None: estimated from the map)."""
    from scfusion_ti.pipeline import SCFusion

    completer = prepare_system(config, completer)
    return SCFusion.around_first_camera(config, world_to_map, first_pose, floor_height, completer)


def write_mesh(arrays: dict[str, np.ndarray], path: str | Path, frame: str = "world", colour: str = "class") -> Path:
    """The occupied surface of exported map arrays (`SCFusion.export()`) as a mesh file, in the
    recording's world frame (or "map", y up), coloured by class or ("rgb", for a map that
    integrated colour: output.colour = rgb) by the recording's fused RGB; returns the path. By the
    suffix: .ply (a `label` per vertex, a comment naming the frame), .obj (vertex colours) or .glb
    (vertex colours, the label as `_label`; glTF viewers take y as up: frame="map")."""
    from scfusion_ti.mapping.mesh import COLOUR_CHOICES, write_map_mesh

    if colour not in COLOUR_CHOICES:
        raise ValueError(f"colour must be one of {', '.join(COLOUR_CHOICES)} (got {colour!r})")
    write_map_mesh(path, arrays, frame, colour)
    return Path(path)


# --- the numpy way in ----------------------------------------------------------------------------


@dataclass(frozen=True)
class OccupiedVoxels:
    """The occupied voxels of a map, one row each, in the world frame of the poses given.

    centres: (N, 3) float64 metres; labels: (N,) uint8 class ids (scfusion_ti.labels; 0: none yet);
    confidences: (N,) float32 in [0, 1], the label's fused weight over its maximum
    (fusion.label_weight_max; 0 where unlabelled); occupancy: (N,) float32 probability;
    observed: (N,) bool, seen by depth (False: filled in by completion only)."""

    centres: np.ndarray
    labels: np.ndarray
    confidences: np.ndarray
    occupancy: np.ndarray
    observed: np.ndarray

    def __len__(self) -> int:
        return len(self.labels)


@dataclass(frozen=True)
class LabelledMesh:
    """The occupied surface (the faces between occupied and observed-empty voxels, mapping/mesh.py)
    in the world frame of the poses given: vertices (V, 3) float64 metres, faces (F, 3) int32 vertex
    indices, labels (V,) uint8 class ids, colours (V, 3) uint8 (class colours, grey where unlabelled)."""

    vertices: np.ndarray
    faces: np.ndarray
    labels: np.ndarray
    colours: np.ndarray


class DepthReconstruction:
    """The system fed with numpy arrays, as Open3D's VoxelBlockGrid or vdbfusion's VDBVolume are:

        system = DepthReconstruction(load_config(), (fx, fy, cx, cy), 640, 480)
        system.integrate(depth, None, camera_to_world)   # None: the intrinsics it was made with
        voxels = system.occupied_voxels()                # world frame: centres, labels, confidences
        system.close()                                   # or use it as a context manager

    config: the configuration (None: the defaults, completion on); intrinsics: (fx, fy, cx, cy) or a
    3x3 pinhole matrix of the depth camera (OpenCV: x right, y down, z forward); width, height: the
    depth images' size. depth_scale: raw units per metre of integer depth (1000: millimetres). up:
    the world's up axis ("x", "-y", "z", ...) or "auto": minus the first camera's y axis, snapped to
    a world axis. floor_height: the floor's height along that axis, metres (None: estimated from the
    map). completer: what completes sub-maps instead of config.network's network (a thread worker).

    Made, it has checked the map's size, loaded the network and started Taichi; the map is placed
    around the first integrated camera (as `reconstruction` places it around a sequence's first),
    so the same frames give the same map arrays either way."""

    def __init__(
        self,
        config: Config | None,
        intrinsics: Any,
        width: int,
        height: int,
        *,
        depth_scale: float = 1000.0,
        up: str = "auto",
        floor_height: float | None = None,
        completer: Completes | None = None,
    ) -> None:
        if config is None:
            config = load_config()
        self.config = config
        self.intrinsics = _camera_matrix(intrinsics)
        self.width, self.height = _image_size(width, height)
        scale = _number(depth_scale)
        if scale is None or scale <= 0:
            raise UserError(f"depth_scale: raw depth units per metre, a positive number (got {_short(depth_scale)})")
        self.depth_scale = scale
        if up not in UP_CHOICES:
            raise UserError(f"up: unknown axis {up!r} (expected one of {', '.join(UP_CHOICES)})")
        self.up = up
        floor = None if floor_height is None else _number(floor_height)
        if floor_height is not None and floor is None:
            raise UserError(f"floor_height: a number of metres or None (got {_short(floor_height)})")
        self.floor_height = floor
        self._completer = prepare_system(config, completer)
        self._system: SCFusion | None = None  # made at the first usable frame, around its camera
        self._calls = 0
        self._closed = False

    # --- frames in ------------------------------------------------------------------------------
    def integrate(self, depth: np.ndarray, intrinsics: Any, camera_to_world: np.ndarray) -> FrameReport:
        """Fuse one depth image taken from `camera_to_world` (4x4, OpenCV camera axes) with
        `intrinsics` ((fx, fy, cx, cy), 3x3, or None: the system's). depth: (height, width), uint16
        (or another integer type) raw units of depth_scale per metre, or float metres; 0, NaN and
        values outside input.depth_min..depth_max are holes. A depth, camera or pose that cannot be
        used is a one-line `UserError`, and the map is left as it was. Returns what the frame did
        (`FrameReport`: integrated, or empty with the reason)."""
        self._check_open("integrate")
        depth_m = _depth_in_metres(depth, self.depth_scale, (self.height, self.width))
        camera = self.intrinsics if intrinsics is None else _camera_matrix(intrinsics)
        pose = _rigid_pose(camera_to_world)
        index = self._calls
        frame = Frame(index, index / NOMINAL_RATE_HZ, depth_m, camera, pose, source="integrate()")
        if self._system is None:
            axis = auto_up_axis(pose) if self.up == "auto" else self.up
            self._system = start_system(self.config, world_to_map_for_up(axis), pose, self.floor_height,
                                        self._completer)
        self._calls += 1
        return self._system.integrate(frame)

    def finish(self) -> None:
        """Complete the sub-maps still queued or in flight (completion on); nothing to do otherwise."""
        self._check_open("finish")
        if self._system is not None:
            self._system.finish()

    # --- arrays out -----------------------------------------------------------------------------
    def export(self) -> dict[str, np.ndarray]:
        """The map.npz arrays (docs/FORMATS.md): a dense crop of the map, in the map frame (y up),
        with `origin`, `voxel_size` and `world_to_map` to place it. A `UserError` before any frame
        (the map is placed around the first camera)."""
        return self._scfusion("export").export()

    def occupied_voxels(self) -> OccupiedVoxels:
        """Every occupied voxel's centre (world frame), label and confidence (`OccupiedVoxels`);
        none before the first frame."""
        self._check_open("occupied_voxels")
        if self._system is None:
            return OccupiedVoxels(np.zeros((0, 3)), np.zeros(0, np.uint8), np.zeros(0, np.float32),
                                  np.zeros(0, np.float32), np.zeros(0, bool))
        from scfusion_ti.mapping.mesh import in_frame

        arrays = self._system.export()
        cells = tuple(np.argwhere(arrays["state"] == STATE_OCCUPIED).T)
        centres = arrays["origin"] + (np.stack(cells, axis=1) + 0.5) * float(arrays["voxel_size"])
        weight_max = float(self.config.fusion.label_weight_max)
        confidences = np.clip(arrays["label_weight"][cells] / weight_max, 0.0, 1.0).astype(np.float32)
        return OccupiedVoxels(
            in_frame(centres, arrays["world_to_map"], "world"), arrays["label"][cells].astype(np.uint8),
            confidences, arrays["occupancy"][cells].astype(np.float32), arrays["observed"][cells].astype(bool),
        )

    def mesh(self) -> LabelledMesh:
        """The labelled surface mesh in the world frame (`LabelledMesh`), as `write_mesh` writes it;
        empty before the first frame."""
        self._check_open("mesh")
        if self._system is None:
            return LabelledMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, np.uint8),
                                np.zeros((0, 3), np.uint8))
        from scfusion_ti.mapping.mesh import map_mesh

        surface = map_mesh(self._system.export(), "world")
        return LabelledMesh(surface.vertices, surface.faces, surface.labels, surface.colors)

    def to_trimesh(self) -> trimesh.Trimesh:
        """`mesh()` as a `trimesh.Trimesh` (not processed: vertices and faces as they are): vertex
        colours, and the labels in `vertex_attributes["label"]`."""
        self._check_open("to_trimesh")
        from scfusion_ti.mapping.mesh import SurfaceMesh, surface_trimesh

        mesh = self.mesh()
        return surface_trimesh(SurfaceMesh(mesh.vertices, mesh.faces, mesh.labels, mesh.colours), "world")

    def to_open3d(self) -> Any:
        """`mesh()` as an `open3d.geometry.TriangleMesh` with vertex colours (in 0..1); its labels are
        `mesh().labels`, in the same vertex order. Needs open3d (the `bench` extra)."""
        self._check_open("to_open3d")
        try:
            import open3d  # optional: the bench extra
        except ImportError as missing:
            raise missing_extra("DepthReconstruction.to_open3d", "open3d", "bench", missing) from None
        mesh = self.mesh()
        result = open3d.geometry.TriangleMesh(open3d.utility.Vector3dVector(mesh.vertices),
                                              open3d.utility.Vector3iVector(mesh.faces.astype(np.int32)))
        result.vertex_colors = open3d.utility.Vector3dVector(mesh.colours.astype(np.float64) / 255.0)
        return result

    def write_mesh(self, path: str | Path, frame: str = "world") -> Path:
        """`write_mesh` of this map: .ply, .obj or .glb by the suffix; returns the path."""
        return write_mesh(self._scfusion("write_mesh").export(), path, frame)

    # --- counters and lifetime ------------------------------------------------------------------
    @property
    def scfusion(self) -> SCFusion | None:
        """The `SCFusion` behind it (None before the first frame): timer, back-end stats, ..."""
        return self._system

    @property
    def frames_integrated(self) -> int:
        return 0 if self._system is None else self._system.frames_integrated

    @property
    def frames_empty(self) -> int:
        return 0 if self._system is None else self._system.frames_empty

    @property
    def frames_rejected(self) -> int:
        return 0 if self._system is None else self._system.frames_rejected

    @property
    def completion_status(self) -> Any:
        """`SCFusion.completion_status` (backend/stats.py, `CompletionStatus`): `.failure` says in one
        line why completion is not working, None while it works; readable after `close()` too."""
        if self._system is not None:
            return self._system.completion_status
        return CompletionStatus(enabled=self.config.pipeline.completion)

    def _scfusion(self, what: str) -> SCFusion:
        self._check_open(what)
        if self._system is None:
            raise UserError(f"DepthReconstruction.{what}: no frame integrated yet (the map is placed around the "
                            "first camera)")
        return self._system

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise SystemClosedError(f"DepthReconstruction.{what}: this system was closed (its map went back to the "
                                    "pool and may be another system's now); make a new one")

    def __enter__(self) -> DepthReconstruction:
        self._check_open("__enter__")
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the completion worker and give the map back to the pool; every later call raises
        `SystemClosedError` (the frame counters stay readable); a second `close` does nothing."""
        if self._closed:
            return
        self._closed = True
        self._completer = None
        if self._system is not None:
            self._system.close()


def _short(value: Any) -> str:
    """A value's repr on one line, cut to 80 characters (for error messages)."""
    text = " ".join(repr(value).split())
    return text if len(text) <= 80 else text[:77] + "..."


def _number(value: Any) -> float | None:
    """A finite real number as a float; None for anything else (bool, text, NaN, inf, ...)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        return None
    number = float(value)
    return number if math.isfinite(number) else None


def _image_size(width: Any, height: Any) -> tuple[int, int]:
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
            raise UserError(f"{name}: the depth image's size in pixels must be a positive integer (got {value!r})")
    return int(width), int(height)


def _camera_matrix(intrinsics: Any) -> np.ndarray:
    """A 3x3 float64 pinhole matrix from (fx, fy, cx, cy) or 3x3, or a one-line UserError."""
    try:
        values = np.array(intrinsics, dtype=np.float64)
    except (TypeError, ValueError):
        message = f"intrinsics: expected (fx, fy, cx, cy) or a 3x3 matrix of numbers (got {_short(intrinsics)})"
        raise UserError(message) from None
    if values.shape == (4,):
        values = intrinsics_matrix(*values)
    elif values.shape != (3, 3):
        raise UserError(f"intrinsics: expected (fx, fy, cx, cy) or a 3x3 matrix (got shape {values.shape})")
    problem = intrinsics_problem(values)
    if problem is not None:
        raise UserError(f"intrinsics: {problem}")
    if values[0, 1] != 0 or values[1, 0] != 0 or not np.array_equal(values[2], [0.0, 0.0, 1.0]):
        raise UserError("intrinsics: expected a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got "
                        + np.array2string(values, separator=", ").replace("\n", ""))
    return values


def _rigid_pose(camera_to_world: Any) -> np.ndarray:
    """A 4x4 float64 rigid camera-to-world transform, or a one-line UserError saying what is wrong."""
    try:
        pose = np.array(camera_to_world, dtype=np.float64)
    except (TypeError, ValueError):
        raise UserError(f"camera_to_world: expected a 4x4 matrix of numbers (got {_short(camera_to_world)})") from None
    problem = pose_problem(pose)
    if problem is not None:
        raise UserError(f"camera_to_world: {problem}")
    return pose


def _depth_in_metres(depth: Any, depth_scale: float, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 metres from float metres or integer raw units (`depth_scale` per metre), or a
    one-line UserError: another shape, a type that is not depth, integers that are negative or too
    large to convert exactly. uint16 converts as the readers convert it (sensor/base.py)."""
    try:
        array = np.asarray(depth)
    except (TypeError, ValueError):  # ragged nested lists
        raise UserError(f"depth: expected an (H, W) array (got {type(depth).__name__} that is not one)") from None
    if array.shape != shape:
        raise UserError(f"depth: shape {array.shape}, the system was made for {shape[1]}x{shape[0]} images, "
                        f"shape {shape}")
    kind = array.dtype
    if kind == np.float32:
        return np.ascontiguousarray(array)
    if np.issubdtype(kind, np.floating):
        return np.ascontiguousarray(array, dtype=np.float32)
    raw_units = f"pass uint16 raw units ({depth_scale:g} per metre, depth_scale) or float metres"
    if kind == np.bool_ or not np.issubdtype(kind, np.integer):
        raise UserError(f"depth: dtype {kind} is not depth: {raw_units}")
    if kind.itemsize == 1:
        raise UserError(f"depth: dtype {kind} holds at most 255 raw units (an image for display?): {raw_units}")
    if kind != np.uint16 and array.size:
        low, high = int(array.min()), int(array.max())
        if low < 0:
            raise UserError(f"depth: {kind} with negative values (down to {low}): raw depth is unsigned; {raw_units}")
        if high > EXACT_FLOAT32_INTEGERS:
            raise UserError(f"depth: {kind} values up to {high} do not convert to float32 exactly; {raw_units}")
    return array.astype(np.float32) / np.float32(depth_scale)
