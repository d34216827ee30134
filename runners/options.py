"""Options shared by several subcommands, and their parsing helpers (typer's side only: what they turn
into is built by scfusion_ti.cli_support). A command module imports this one and the library, never
another command module (runners/cli.py, which registers the commands, excepted)."""

from __future__ import annotations

import functools
import inspect
import json
import math
from dataclasses import dataclass, fields
from enum import Enum
from pathlib import Path
from typing import Any, Callable, Optional, TypeVar, get_type_hints

import typer

from scfusion_ti.cli_support import odometry_overrides, reader_options
from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import ReaderOptions
from sim_sensor.recording_spec import check_scan_path
from sim_sensor.sensors import DEFAULT_SENSOR, SENSORS, SensorModel, sensor_model
from sim_sensor.source import sim_seed

ConfigFile = typer.Option(None, "--config", help="YAML config file (see `scfusion config dump`).")
SetOverrides = typer.Option(
    None, "--set", help="Override one value, e.g. --set submap.tau_t=60 (repeatable)."
)

# --- where independent tasks run (gen-data's rooms, accuracy's runs; scfusion_ti.executors) -----
ExecutorKind = typer.Option(
    "local", "--executor", help="local (processes on this machine) or ray (one Ray task per room or run; "
    "needs the ray extra). The outputs are the same either way."
)
RayAddress = typer.Option(
    None, "--ray-address", help="With --executor ray: join this running cluster (HEAD:6379, as `ray start --head` "
    "prints, or auto for one started on this machine); default: start a Ray instance here with --workers CPUs."
)

# --- reading a recorded sequence (inspect, run: all of them, as ReaderFlags; others --up, --every) ---
UpAxis = typer.Option(
    None,
    "--up",
    help="World up axis: x, y, z, -x, -y, -z or auto (minus the first camera's y axis, snapped). "
    "Default: z for ScanNet and sim:, auto for TUM and Redwood.",
)
Every = typer.Option(1, "--every", help="Use every K-th frame.")
Frames = typer.Option(None, "--frames", help="Use at most N frames (after --every).")
Intrinsics = typer.Option(
    None, "--intrinsics", help="Depth intrinsics 'fx,fy,cx,cy', overriding the format's (e.g. 525,525,319.5,239.5)."
)
Trajectory = typer.Option(
    None, "--trajectory", help="Redwood: the .log to use (default trajectory.log, else the only .log)."
)
DepthScale = typer.Option(
    None, "--depth-scale", help="Raw depth units per metre, overriding the format's (ScanNet and Redwood 1000, "
    "TUM 5000; 1 for depth stored in metres)."
)
FormatName = typer.Option(
    None, "--format", help="Read SOURCE as this format instead of detecting it: scannet, tum, redwood, 7scenes, "
    "replica, sens (a ScanNet .sens file, or a folder holding one) or rosbag (.bag, .db3, .mcap, a ROS 2 bag folder)."
)

# --- poses from the depth, rosbag topics (run, inspect) ------------------------------------------
Odometry = typer.Option(
    None, "--odometry", help="Estimate the camera poses from the depth frames: depth-icp (projective "
    "point-to-plane ICP) or kiss-icp (the odometry extra), for recordings without poses; the recorded "
    "poses, if any, then only place the first frame (odometry.method; none: the recording's poses)."
)
DepthTopic = typer.Option(None, "--depth-topic", help="rosbag: the depth image topic (16UC1 or 32FC1; default: "
                          "detected).")
CameraInfoTopic = typer.Option(None, "--camera-info-topic", help="rosbag: the CameraInfo topic of the depth "
                               "camera (default: the depth topic's camera_info).")
PoseTopic = typer.Option(None, "--pose-topic", help="rosbag: a PoseStamped or Odometry topic with the camera's "
                         "poses, or tf (/tf and /tf_static); default: detected, none without such topics.")


@dataclass(frozen=True)
class ReaderFlags:
    """The reader options of `scfusion run` and `scfusion inspect` as given (--up ... --pose-topic, in
    the order their --help lists them; a command takes them with `with_reader_options`)."""

    up: Optional[str] = None
    every: int = 1
    frames: Optional[int] = None
    intrinsics: Optional[str] = None
    trajectory: Optional[Path] = None
    depth_scale: Optional[float] = None
    format_name: Optional[str] = None
    odometry: Optional[str] = None
    depth_topic: Optional[str] = None
    camera_info_topic: Optional[str] = None
    pose_topic: Optional[str] = None

    def odometry_overrides(self) -> list[str]:
        """--odometry as the config assignment it stands for (scfusion_ti.cli_support)."""
        return odometry_overrides(self.odometry)

    def reader_options(self, *, poses: bool, colour: bool = False, start_after: Optional[int] = None) -> ReaderOptions:
        """The ReaderOptions of these flags (scfusion_ti.cli_support.reader_options)."""
        topics = {"depth_topic": self.depth_topic, "camera_info_topic": self.camera_info_topic,
                  "pose_topic": self.pose_topic}
        return reader_options(self.up, self.every, self.frames, self.intrinsics, self.trajectory, self.depth_scale,
                              start_after=start_after, format_name=self.format_name, colour=colour, poses=poses,
                              topics=topics)


_READER_OPTIONS = {
    "up": UpAxis, "every": Every, "frames": Frames, "intrinsics": Intrinsics, "trajectory": Trajectory,
    "depth_scale": DepthScale, "format_name": FormatName, "odometry": Odometry, "depth_topic": DepthTopic,
    "camera_info_topic": CameraInfoTopic, "pose_topic": PoseTopic,
}
_READER_HINTS = get_type_hints(ReaderFlags)
_READER_PARAMETERS = [inspect.Parameter(field.name, inspect.Parameter.POSITIONAL_OR_KEYWORD,
                                        default=_READER_OPTIONS[field.name], annotation=_READER_HINTS[field.name])
                      for field in fields(ReaderFlags)]

Command = TypeVar("Command", bound=Callable[..., Any])


def with_reader_options(command: Command) -> Command:
    """The command as typer sees it with its ReaderFlags parameter (the one whose default is a
    ReaderFlags) spelled out as the reader options, in that parameter's place (so --help lists them
    there); typer's values reach the command as one ReaderFlags. Declared once here for every command
    that reads a sequence this way."""
    signature = inspect.signature(command)
    (grouped,) = [parameter.name for parameter in signature.parameters.values()
                  if isinstance(parameter.default, ReaderFlags)]
    parameters = [new for parameter in signature.parameters.values()
                  for new in (_READER_PARAMETERS if parameter.name == grouped else [parameter])]

    @functools.wraps(command)
    def spelled_out(*args: Any, **kwargs: Any) -> Any:
        given = {name: kwargs.pop(name) for name in _READER_OPTIONS if name in kwargs}
        return command(*args, **{grouped: ReaderFlags(**given)}, **kwargs)

    spelled_out.__signature__ = signature.replace(parameters=parameters)  # type: ignore[attr-defined]
    # typer resolves the command's own (string) annotations with these, in the command's module.
    annotations = {name: hint for name, hint in command.__annotations__.items() if name != grouped}
    spelled_out.__annotations__ = {**annotations, **_READER_HINTS}
    return spelled_out  # type: ignore[return-value]


# --- sim:SEED recordings (sim; run and profile take --sensor, --camera-speed and --path; speed frontend
# the last two; speed odometry --path) ---------------------------------------------------------------
# --path's help, after "the scan path".
PATH_CHOICES = "walk (hand-held, round the room; default) or spin (turning on the spot, 6 s a turn)."
# --sensor's help, after "the depth sensor".
SENSOR_CHOICES = (f"model, with its default resolution, intrinsics and noise: {', '.join(SENSORS)} "
                  f"(default {DEFAULT_SENSOR}; the models and their sources: sim_sensor/sensors.py).")

SimSensor = typer.Option(None, "--sensor", help="sim:SEED only: the depth sensor " + SENSOR_CHOICES)
CameraSpeed = typer.Option(
    None, "--camera-speed", help="sim:SEED only: the camera this many times faster along the same path, still at "
    "30 Hz (e.g. 2: twice the distance between frames); rendered once into the cache."
)
ScanPath = typer.Option(None, "--path", help="sim:SEED only: the scan path: " + PATH_CHOICES)


def check_camera_speed(speed: float) -> float:
    """--camera-speed K: a finite factor > 0, or a one-line UserError."""
    if not (math.isfinite(speed) and speed > 0):
        raise UserError(f"--camera-speed: expected a factor > 0, e.g. 1.5 (got {speed:g})")
    return float(speed)


def check_path_option(name: str) -> str:
    """--path NAME: a scan path of sim_sensor.recording_spec.SCAN_PATHS, or a one-line UserError naming them."""
    try:
        return check_scan_path(name)
    except UserError as error:
        raise UserError(f"--path: {error}") from None


def check_sensor_option(name: str) -> SensorModel:
    """--sensor NAME: the sensor model, or a one-line UserError naming the known ones."""
    try:
        return sensor_model(name)
    except UserError as error:
        raise UserError(f"--sensor: {error}") from None


def check_generator(generator: str) -> None:
    """--generator NAME (sim, speed sim): a room generator, or a one-line UserError naming them."""
    from sim_sensor.scene import GENERATORS  # trimesh and scipy load only here (no renderer)

    if generator not in GENERATORS:
        raise UserError(f"--generator must be one of {', '.join(GENERATORS)} (got {generator!r})")


def parse_sim_sensor(name: Optional[str], source: str) -> dict[str, str]:
    """--sensor: the sim: recording's sensor model, as open_source's scheme options ({} when not given)."""
    if name is None:
        return {}
    if sim_seed(source) is None:
        raise UserError("--sensor applies to sim: sources only")
    check_sensor_option(name)
    return {"sensor": name}


def parse_camera_speed(speed: Optional[float], source: str) -> dict[str, float]:
    """--camera-speed: the sim: recording's camera that many times faster along the same walk, as
    open_source's scheme options ({} when not given)."""
    if speed is None:
        return {}
    if sim_seed(source) is None:
        raise UserError("--camera-speed applies to sim: sources only (a recording's speed is its own)")
    speed = check_camera_speed(speed)
    return {} if speed == 1.0 else {"speed": speed}


def parse_scan_path(name: Optional[str], source: str) -> dict[str, str]:
    """--path: the sim: recording's scan path, as open_source's scheme options ({} when not given
    or the default walk, so that the walk's recording is asked for as before)."""
    if name is None:
        return {}
    if sim_seed(source) is None:
        raise UserError("--path applies to sim: sources only (a recording's path is its own)")
    return {} if check_path_option(name) == "walk" else {"path": name}


# --- the back-end's flags (run; profile takes --crf and --checkpoint) -----------------------------
class Fusion(str, Enum):
    gated = "gated"
    naive = "naive"


class Covering(str, Enum):
    frustum = "frustum"
    grid = "grid"
    lattice = "lattice"


CRFSwitch = typer.Option(
    None, "--crf/--no-crf", help="Regularise completed sub-maps with the dense CRF, or not (default: crf.enabled, off: "
    "on 30 Hz streams it lowers the mean IoU, see docs/RESULTS.md; it helps on sparse, skip-frame input)."
)
CheckpointOption = typer.Option(
    None, "--checkpoint", help="Completion weights (default: network.checkpoint, else the shipped weights)."
)


@dataclass(frozen=True)
class BackendFlags:
    """The back-end flags of `scfusion run` (and `scfusion profile`)."""

    no_completion: bool = False
    crf: Optional[bool] = None  # None: the config's crf.enabled
    sync_completion: bool = False
    fusion: Optional[Fusion] = None
    covering: Optional[Covering] = None
    checkpoint: Optional[Path] = None

    def overrides(self) -> list[str]:
        more = ["pipeline.completion=false"] if self.no_completion else []
        more += [f"crf.enabled={str(self.crf).lower()}"] if self.crf is not None else []
        more += ["pipeline.sync_completion=true"] if self.sync_completion else []
        more += [f"fusion.mode={self.fusion.value}"] if self.fusion is not None else []
        more += [f"submap.covering={self.covering.value}"] if self.covering is not None else []
        if self.checkpoint is not None:
            if not self.checkpoint.is_file():
                raise UserError(f"{self.checkpoint}: --checkpoint file not found")
            more.append(f"network.checkpoint={json.dumps(str(self.checkpoint.resolve()))}")
        return more
