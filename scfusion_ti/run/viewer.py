"""A live view of a run in rerun (`scfusion run --viewer rerun`, `--rerun-save FILE.rrd`; the `rerun`
extra). `RerunViewer` is a `RunObserver` (observer.py): the map owner hands it each frame and each
fused sub-map, it copies what it logs (a depth image decimated 4x, the pose, the box's occupied
voxels) into a bounded queue and returns; a thread of its own turns them into rerun calls, so the
logging never runs on the frame's critical path. When the queue is full (the logging thread is
behind), the newest message is dropped and counted rather than making the owner wait.

What it logs, on the "frame" timeline (each frame's sequence index):
- `world/camera`: the camera-to-world pose (Transform3D) and its pinhole (static, for the
  decimated image); `world/camera/depth`: the decimated depth (metres);
- `world/submaps/I_J_K`: each fused sub-map's occupied voxel centres in the world frame, labelled
  (class ids with the `world` annotation context: names and colours of scfusion_ti.labels); a box
  completed again replaces its points;
- `latency/front_end_ms`: the front-end milliseconds of the frame.
"""

from __future__ import annotations

import logging
import queue
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scfusion_ti.errors import missing_extra
from scfusion_ti.labels import COLORS, NAMES

log = logging.getLogger("scfusion")

DECIMATION = 4  # the logged depth image is every 4th pixel each way (640x480 -> 160x120)
QUEUE_SIZE = 256  # messages waiting for the logging thread
VIEW_UP = {"z": "RIGHT_HAND_Z_UP", "-z": "RIGHT_HAND_Z_DOWN", "y": "RIGHT_HAND_Y_UP", "-y": "RIGHT_HAND_Y_DOWN"}


@dataclass(frozen=True)
class _Frame:
    index: int
    pose: np.ndarray
    depth: np.ndarray
    front_end_ms: float


@dataclass(frozen=True)
class _Submap:
    index: int  # the frame it was fused after
    anchor: tuple[int, int, int]
    points: np.ndarray  # (N, 3) world frame
    labels: np.ndarray  # (N,) uint8


def submap_points(anchor: tuple[int, int, int], labels: np.ndarray, origin: np.ndarray, voxel_size: float,
                  map_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The world-frame centres (float32) and classes of a sub-map's labelled voxels; voxel (i, j, k)
    of the box is map voxel anchor + (i, j, k)."""
    cells = np.argwhere(labels > 0)
    centres = origin + (cells + np.asarray(anchor) + 0.5) * voxel_size
    world = centres @ map_to_world[:3, :3].T + map_to_world[:3, 3]
    return world.astype(np.float32), labels[tuple(cells.T)].astype(np.uint8)


def import_rerun():
    try:
        import rerun  # optional: the rerun extra (--viewer rerun, --rerun-save)
    except ImportError as missing:
        raise missing_extra("the viewer", "rerun-sdk", "rerun", missing) from None
    return rerun


class RerunViewer:
    """save: an .rrd file to write; spawn: start the rerun viewer and stream to it. `world_to_map`,
    `origin` and `voxel_size` are the map's (for the sub-maps' world positions), `intrinsics` and
    `image_size` (width, height) the camera's, `up_axis` the recording's world up (the view's)."""

    def __init__(self, save: Path | None, spawn: bool, world_to_map: np.ndarray, origin: np.ndarray,
                 voxel_size: float, intrinsics: np.ndarray, image_size: tuple[int, int] | None,
                 up_axis: str) -> None:
        self.rr = import_rerun()
        self.stream = self.rr.RecordingStream("scfusion-ti")
        if save is not None:
            self.stream.save(str(save))
        if spawn:
            self.stream.spawn()
        self.map_to_world = np.linalg.inv(np.asarray(world_to_map, np.float64))
        self.origin = np.asarray(origin, np.float64)
        self.voxel_size = float(voxel_size)
        self.dropped = 0
        self._last_frame = 0
        self._queue: queue.Queue = queue.Queue(maxsize=QUEUE_SIZE)
        self._log_static(np.asarray(intrinsics, np.float64), image_size, up_axis)
        self._thread = threading.Thread(target=self._serve, name="rerun-viewer", daemon=True)
        self._thread.start()

    # --- RunObserver: the owner's side, returns at once ---------------------------------------
    def on_frame(self, index: int, pose: np.ndarray, depth: np.ndarray, front_end_ms: float, integrated: bool) -> None:
        self._last_frame = index
        self._offer(_Frame(index, np.array(pose, np.float64), depth[::DECIMATION, ::DECIMATION].copy(), front_end_ms))

    def on_submap(self, anchor: tuple[int, int, int], labels: np.ndarray) -> None:
        points, classes = submap_points(anchor, labels, self.origin, self.voxel_size, self.map_to_world)
        self._offer(_Submap(self._last_frame, tuple(int(a) for a in anchor), points, classes))

    def _offer(self, message: _Frame | _Submap) -> None:
        try:
            self._queue.put_nowait(message)
        except queue.Full:
            self.dropped += 1

    def close(self) -> None:
        """Log what is queued, then flush and close the stream."""
        self._queue.put(None)
        self._thread.join()
        self.stream.flush()
        if self.dropped:
            log.warning("viewer: %d messages dropped (the logging thread fell behind)", self.dropped)

    # --- the logging thread ---------------------------------------------------------------------
    def _log_static(self, intrinsics: np.ndarray, image_size: tuple[int, int] | None, up_axis: str) -> None:
        rr, stream = self.rr, self.stream
        classes = [rr.AnnotationInfo(id=i, label=NAMES[i], color=tuple(int(c) for c in COLORS[i]))
                   for i in range(1, len(NAMES))]
        stream.log("world", rr.AnnotationContext(classes), static=True)
        if up_axis in VIEW_UP:
            stream.log("world", getattr(rr.ViewCoordinates, VIEW_UP[up_axis]), static=True)
        if image_size is not None:
            scaled = intrinsics.copy()
            scaled[:2] /= DECIMATION
            width, height = (-(-side // DECIMATION) for side in image_size)
            stream.log("world/camera", rr.Pinhole(image_from_camera=scaled, resolution=[width, height]), static=True)

    def _serve(self) -> None:
        while (message := self._queue.get()) is not None:
            try:
                self._log(message)
            except Exception as error:  # noqa: BLE001 - the viewer must never stop the run
                log.warning("viewer: logging failed (%s); the run goes on", error)

    def _log(self, message: _Frame | _Submap) -> None:
        rr, stream = self.rr, self.stream
        stream.set_time("frame", sequence=message.index)
        if isinstance(message, _Frame):
            stream.log("world/camera", rr.Transform3D(translation=message.pose[:3, 3], mat3x3=message.pose[:3, :3]))
            stream.log("world/camera/depth", rr.DepthImage(message.depth, meter=1.0))
            stream.log("latency/front_end_ms", rr.Scalars([message.front_end_ms]))
        else:
            name = "_".join(str(a) for a in message.anchor)
            stream.log(f"world/submaps/{name}", rr.Points3D(message.points, class_ids=message.labels,
                                                             radii=self.voxel_size / 2))
