"""The one typed configuration: every constant of DESIGN.md sections 2, 4 and 5.

Loaded from YAML (`--config FILE`) and overridden with `--set section.key=value`.
Every error names the offending key, e.g. ``config: map.voxel_size: must be > 0 (got -0.05)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, get_args

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator

from scfusion_ti import limits
from scfusion_ti.errors import ConfigError


def _takes_numbers(annotation: Any) -> bool:
    if annotation in (int, float):
        return True
    return any(_takes_numbers(argument) for argument in get_args(annotation))


class _Section(BaseModel):
    # No NaN or infinity in any number (a NaN passes `gt=0`).
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_boolean_for_a_number(cls, value: Any, info: ValidationInfo) -> Any:
        # YAML reads `true` as a bool, which pydantic would take as 1 (or 1.0).
        if info.field_name is None:  # a field validator always has its field's name
            return value
        annotation = cls.model_fields[info.field_name].annotation
        if annotation is bool or bool in get_args(annotation) or not _takes_numbers(annotation):
            return value
        values = value if isinstance(value, (list, tuple)) else [value]
        if any(isinstance(item, bool) for item in values):
            raise ValueError("expected a number, not true/false")
        return value


class MapConfig(_Section):
    """The sparse occupancy map and its placement (DESIGN.md sections 2 and 4)."""

    voxel_size: float = Field(0.05, gt=0, description="metres")
    block_size: int = Field(8, gt=0, le=limits.MAX_BLOCK_SIZE, description="voxels per block side")
    extent: tuple[float, float, float] = Field(
        (25.6, 6.4, 25.6), description="map extent in metres along map x, y (up), z"
    )
    below_camera: float = Field(
        3.2, ge=0, description="the extent starts this far below the first camera (map y)"
    )
    floor_height: float | None = Field(
        None,
        description="map-frame floor height; null: 0 for ScanNet and the simulator, estimated otherwise",
    )

    @model_validator(mode="after")
    def _check_extent(self) -> "MapConfig":
        for axis, length in zip("xyz", self.extent):
            if length <= 0:
                raise ValueError(f"extent.{axis} must be > 0 (got {length})")
        if self.below_camera > self.extent[1]:
            raise ValueError(
                f"below_camera ({self.below_camera}) must not exceed the extent's height ({self.extent[1]})"
            )
        return self

    @property
    def block_metres(self) -> float:
        return self.voxel_size * self.block_size

    @property
    def grid_blocks(self) -> tuple[int, int, int]:
        """Number of blocks along each map axis (the extent rounded up to whole blocks)."""
        return tuple(max(1, int(round(e / self.block_metres + 0.4999))) for e in self.extent)  # type: ignore[return-value]


class InputConfig(_Section):
    """Input processing: which depth values count as measurements."""

    depth_min: float = Field(0.1, ge=0, description="closer depth becomes a hole (m)")
    depth_max: float = Field(5.0, gt=0, description="farther depth becomes a hole (m)")

    @model_validator(mode="after")
    def _check_range(self) -> "InputConfig":
        if self.depth_min >= self.depth_max:
            raise ValueError(f"depth_min ({self.depth_min}) must be below depth_max ({self.depth_max})")
        return self


class SensorModelConfig(_Section):
    """The quadratic B-spline occupancy update (DESIGN.md section 4)."""

    mu: float = Field(0.15, gt=0, description="truncation band; rays allocate up to d + mu (m)")
    ray_start: float = Field(0.1, ge=0, description="rays allocate blocks from this distance (m)")
    allocation_stride: int = Field(
        2, ge=1, description="every k-th pixel in u and v allocates its surface band, d - mu to d + mu"
    )
    free_space_stride: int = Field(
        8, ge=1, description="every k-th pixel allocates the free space before d - mu (at least allocation_stride)"
    )
    sigma_min_voxels: float = Field(0.4, gt=0, description="sigma clamp, lower, in voxels")
    sigma_max_voxels: float = Field(0.7, gt=0, description="sigma clamp, upper, in voxels")
    p_min: float = Field(0.03, gt=0, lt=0.5, description="probability clamp, lower")
    p_max: float = Field(0.97, gt=0.5, lt=1, description="probability clamp, upper")
    weight_increment: float = Field(2.0, gt=0, description="depth weight added per observation")
    weight_max: float = Field(100.0, gt=0, description="depth weight cap")
    log_odds_min: float = Field(-100.0, lt=0, description="log-odds clamp, lower (ours)")
    log_odds_max: float = Field(100.0, gt=0, description="log-odds clamp, upper (ours)")
    observed_weight: float = Field(2.0, gt=0, description="depth weight from which a voxel counts as observed")

    @model_validator(mode="after")
    def _check_sigma(self) -> "SensorModelConfig":
        if self.sigma_min_voxels > self.sigma_max_voxels:
            raise ValueError("sigma_min_voxels must not exceed sigma_max_voxels")
        if self.weight_max > 255:
            raise ValueError(f"weight_max must fit the map's uint8 depth weight (got {self.weight_max})")
        for name in ("weight_increment", "weight_max"):
            if not float(getattr(self, name)).is_integer():
                raise ValueError(f"{name} must be a whole number for the uint8 depth weight (got {getattr(self, name)})")
        return self


class ColourConfig(_Section):
    """Colour from the recording's RGB images (with output.colour = rgb): a running mean per voxel."""

    surface_band_voxels: float = Field(
        1.0, gt=0, description="voxels whose centre lies within this many voxel sizes of the measured depth along "
        "its pixel take that view's colour",
    )
    max_weight: int = Field(
        64, ge=1, le=1_000_000, description="views a voxel's mean counts at most: later views keep a share of "
        "1/max_weight, so changing light is followed",
    )


class SubmapConfig(_Section):
    """Sub-map covering, staleness and the completion queue (DESIGN.md section 5)."""

    size: int = Field(64, gt=0, le=limits.MAX_SUBMAP_SIZE, description="sub-map side in voxels")
    floor_margin: int = Field(
        2, ge=0, description="sub-maps start this many voxels below the floor, so they hold the floor itself (ours)"
    )
    frustum_near: float = Field(0.01, ge=0, description="m")
    frustum_far: float = Field(5.0, gt=0, description="m")
    covering: Literal["frustum", "grid", "lattice"] = Field(
        "frustum", description="frustum: boxes from the view's min corner (paper); grid: a global grid of size "
        "voxels; lattice: a global grid of size - lattice_overlap voxels, so neighbouring boxes overlap",
    )
    lattice_overlap: int = Field(16, ge=0, description="voxels shared by neighbouring lattice boxes (x and z)")
    tau_s: float = Field(0.3, ge=0, le=1, description="stale fraction from which a sub-map is due")
    tau_t: int = Field(30, ge=0, description="frames after which a completed voxel is stale again")
    queue_size: int = Field(8, ge=1, le=limits.MAX_DUE_QUEUE, description="due sub-maps waiting for completion")
    priority: Literal["fraction", "volume"] = Field(
        "fraction", description="which due box the worker takes first: the most stale fraction of its allocated "
        "voxels (paper), or the most stale voxels (volume)",
    )
    min_allocated: float = Field(
        0.0, ge=0, le=1, description="a box is due only if this share of its voxels is allocated (observed by depth)",
    )

    @model_validator(mode="after")
    def _check_overlap(self) -> "SubmapConfig":
        # Only the lattice rule uses it: small test boxes with another rule keep the default.
        if self.covering == "lattice" and self.lattice_overlap >= self.size:
            raise ValueError(f"lattice_overlap ({self.lattice_overlap}) must be below size ({self.size})")
        return self


class FusionConfig(_Section):
    """State-gated sub-map fusion (paper section 3.2.3)."""

    mode: Literal["gated", "naive"] = "gated"
    completion_probability: float = Field(0.51, gt=0.5, lt=1, description="p of a predicted-occupied voxel")
    completion_weight: float = Field(1.0, gt=0, description="depth weight given to a completed unknown voxel")
    label_weight_max: float = Field(10.0, gt=0, description="W_max")
    border_voxels: int = Field(
        16, ge=0, description="ours: a prediction's label confidence ramps down over this many voxels towards the "
        "box's four side faces (x and z), where the network saw less context; chosen on validation rooms "
        "900..909 (docs/RESULTS.md); 0: off, the paper's uniform confidence",
    )
    border_weight: float = Field(
        0.02, gt=0, le=1, description="the confidence factor at a side face, when border_voxels > 0"
    )


class CRFConfig(_Section):
    """Dense CRF regularisation (paper section 3.2.4; unary and write-back: crf.py's docstring).

    Off by default: on validation rooms it helps on skip-frame input but costs accuracy on 30 Hz
    streams, whatever we tried (docs/RESULTS.md, "CRF selection"). Its defaults, for when it is on,
    were chosen on skip-frame validation rooms 900..939: the network's softmax and the map's
    confidence per completion in the unary, unlabelled occupied voxels as nodes, kernel weight 0.1,
    the bounded write-back. DESIGN.md section 5's CRF is
    `confidence_unit: null, network_weight: 0, unlabelled_nodes: false, write_back: scale, weight: 3`."""

    enabled: bool = Field(
        False, description="off by default: on 30 Hz streams no setting tried beat the map without it (docs/RESULTS.md)"
    )
    p_min: float = Field(0.1, gt=0, lt=1)
    unary_max: float = Field(0.999, gt=0, lt=1)
    sigma: float = Field(2.0, gt=0, description="Gaussian kernel, voxels")
    weight: float = Field(0.1, ge=0, description="Potts weight of the Gaussian kernel (DESIGN.md: 3)")
    iterations: int = Field(5, ge=0)
    truncate: float = Field(3.0, gt=0, description="kernel truncation in sigmas")
    confidence_unit: float | None = Field(
        1.0, gt=0,
        description="the map's unary is p = W / this, clamped to [p_min, unary_max]; 1: the largest weight one "
        "completion gives; null: fusion.label_weight_max (DESIGN.md)",
    )
    network_weight: float = Field(
        1.0, ge=0,
        description="weight of the network's log-softmax (renormalised over the 11 classes) in the unary of the "
        "box just completed; 0: the map's fused label and weight only",
    )
    unlabelled_nodes: bool = Field(
        True, description="occupied voxels without a label are CRF nodes too, with a uniform map unary"
    )
    unlabelled_max_empty: float = Field(
        1.0, gt=0, le=1,
        description="with unlabelled_nodes and the network's softmax: only unlabelled voxels whose softmax of empty "
        "is below this are nodes; 1: all",
    )
    write_back: Literal["scale", "bounded"] = Field(
        "bounded",
        description="scale: W = Q(label) x write_back_scale (DESIGN.md); bounded: a kept label keeps its weight, a "
        "changed one gets min(W, Q x confidence unit), never more than before",
    )
    relabel_margin: float = Field(
        0.0, ge=0, lt=1, description="bounded write-back: relabel a labelled node only where Q(new) - Q(old) >= this"
    )
    write_back_scale: float | None = Field(
        None, gt=0, description="written W = Q(label) x this; null: fusion.label_weight_max (ours), 2: the authors' code"
    )


# Completion inference engines (scfusion_ti/completion/engines.py, which checks it lists its registry).
EngineName = Literal[
    "auto", "torch", "torch-plain", "torch-plain-channels-last", "torch-compile", "torch-int8-dynamic",
    "onnxruntime", "openvino",
]


class NetworkConfig(_Section):
    """The completion network."""

    arch: Literal["scfusion", "unet3d", "plan2d"] | None = Field(
        None, description="null: a checkpoint's own architecture; scfusion (the paper's encoder), unet3d or plan2d "
        "(CPU-sized, completion/light.py); a value must match the checkpoint's",
    )
    variant: Literal["base", "gated", "full"] | None = Field(
        None, description="null: a checkpoint's own variant (training: gated); a value must match the checkpoint's"
    )
    width: float | None = Field(
        None, gt=0, le=4,
        description="channel multiplier; null: a checkpoint's own (training: 0.375 for scfusion, 1 for the others)",
    )
    checkpoint: str | None = Field(None, description="null: the shipped weights")
    engine: EngineName = Field(
        "auto", description="inference engine: auto (the fastest engine accepted against torch on the held-out "
        "sub-maps, if installed: completion/engines.py, `scfusion speed completion`) or one by name",
    )


class PipelineConfig(_Section):
    """What runs, and how the stages share the machine."""

    completion: bool = True
    sync_completion: bool = False
    arch: Literal["cpu", "cuda"] = "cpu"
    taichi_threads: int = Field(
        0, ge=0, description="0: all cores (the completion worker runs niced, so the front-end preempts it)"
    )
    torch_threads: int = Field(1, ge=0, description="the completion worker's; 0: torch's default")
    device: Literal["cpu", "cuda"] = Field(
        "cpu", description="the completion worker's torch device, for the network and the CRF (cuda: a CUDA build of "
        "torch and a GPU; the network's engine must be torch)",
    )
    worker: Literal["auto", "process", "thread"] = Field(
        "auto", description="where the completion worker runs: process (its own interpreter, so that the "
        "owner's Taichi launches, which hold Python's lock, do not stall it), thread, or auto: a process when "
        "the network comes from the config, a thread for a completer handed in by code",
    )
    worker_processes: int = Field(
        2, ge=1, le=16, description="worker processes side by side, each with pipeline.torch_threads threads: "
        "live, up to this many due boxes (not overlapping by more than half) are completed at once; synchronous "
        "runs use one at a time; a thread worker is one",
    )
    input_queue_size: int = Field(
        4, ge=1, le=limits.MAX_INPUT_QUEUE_FRAMES, description="frames buffered by sensor playback"
    )
    worker_niceness: int = Field(
        19, ge=0, le=19, description="the completion worker's nice increment (Linux): under CPU "
        "contention the front-end wins; 0: same priority",
    )
    worker_sched_idle: bool = Field(
        True, description="worker processes in Linux's SCHED_IDLE class as well as niced: they run only on CPU "
        "time the front-end leaves idle, so they do not delay its frames (not a thread worker: a starved thread "
        "could hold Python's lock)",
    )
    cover_every: int = Field(
        3, ge=1,
        description="asynchronous completion covers the view and measures staleness on every k-th frame "
        "(synchronous: every frame)",
    )

    @field_validator("taichi_threads", "torch_threads")
    @classmethod
    def _at_most_the_cpus(cls, value: int, info: ValidationInfo) -> int:
        # More threads than cores never runs faster; 100,000 exhaust the machine's process limit.
        cap = limits.parallel_cap()
        if value > cap:
            zero = ("0: all cores; scfusion run's --threads sets it" if info.field_name == "taichi_threads"
                    else "0: torch's default")
            raise ValueError(f"must be at most {cap}, the CPUs of this machine ({zero})")
        return value


class OutputConfig(_Section):
    """What a run folder's files look like (docs/FORMATS.md)."""

    frame: Literal["world", "map"] = Field(
        "world", description="mesh.ply and points.ply coordinates: the recording's world frame, or the y-up map "
        "frame (map.npz is always in the map frame, with its world_to_map)",
    )
    colour: Literal["class", "rgb"] = Field(
        "class", description="mesh.ply and points.ply vertex colours: the class palette, or the recording's RGB "
        "fused per voxel (class colours where no RGB was seen); rgb reads and fuses the colour images",
    )


class StreamConfig(_Section):
    """Imperfect sensor streams (scfusion_ti/sensor/perturb.py): pose drift and noise, timestamp jitter,
    bursts and upstream drops, all drawn from `seed` so a run replays exactly. Every perturbation is
    off (0) by default; with any on, the run folder gets stream.csv (docs/FORMATS.md)."""

    seed: int = Field(0, ge=0, description="seeds every perturbation (the same seed and settings: the same stream)")
    pose_drift_m: float = Field(
        0.0, ge=0, description="camera position random walk, m per sqrt(s) along each world axis"
    )
    pose_drift_deg: float = Field(
        0.0, ge=0, description="camera orientation random walk, deg per sqrt(s) about each world axis"
    )
    pose_noise_m: float = Field(0.0, ge=0, description="white position noise per frame, m (std per world axis)")
    pose_noise_deg: float = Field(0.0, ge=0, description="white orientation noise per frame, deg (std per world axis)")
    jitter_ms: float = Field(
        0.0, ge=0, description="live playback: each frame is emitted N(0, jitter_ms) off its slot n / rate, in order"
    )
    burst_every_s: float = Field(
        0.0, ge=0, description="live playback: every this many seconds the sensor holds burst_frames frames and "
        "emits them together (a USB stall); 0: no bursts",
    )
    burst_frames: int = Field(0, ge=0, description="frames held per burst (with burst_every_s)")
    drop_probability: float = Field(
        0.0, ge=0, lt=1, description="each frame starts a run of drop_run_frames frames lost before the playback "
        "with this probability (counted as upstream_dropped, never received)",
    )
    drop_run_frames: int = Field(1, ge=1, description="frames lost per upstream drop")

    @model_validator(mode="after")
    def _check_bursts(self) -> "StreamConfig":
        if (self.burst_every_s > 0) != (self.burst_frames > 0):
            raise ValueError(
                f"burst_every_s ({self.burst_every_s:g}) and burst_frames ({self.burst_frames}) go together: "
                "set both above 0, or both to 0"
            )
        return self

    @property
    def perturbs_poses(self) -> bool:
        return any(value > 0 for value in (self.pose_drift_m, self.pose_drift_deg, self.pose_noise_m,
                                           self.pose_noise_deg))

    @property
    def perturbs_timing(self) -> bool:
        """Jitter or bursts: what only live playback (rate > 0) applies."""
        return self.jitter_ms > 0 or self.burst_every_s > 0

    @property
    def enabled(self) -> bool:
        """Whether any perturbation is on."""
        return self.perturbs_poses or self.perturbs_timing or self.drop_probability > 0


class OdometryConfig(_Section):
    """Poses estimated from the depth frames themselves (scfusion_ti/sensor/odometry.py), for recordings
    without poses: `scfusion run --odometry depth-icp` sets `method`. depth-icp (sensor/depth_icp.py)
    aligns each depth image to a keyframe's by projective point-to-plane ICP; KISS-ICP (the odometry
    extra) registers each frame's point cloud, back-projected from its depth, to a local voxel map
    (the settings below other than min_depth and max_depth are KISS-ICP's). The first frame's pose
    is the recording's where it has one (the map then lies in the recording's world), else the
    identity (the world is the first camera's frame)."""

    method: Literal["none", "depth-icp", "kiss-icp"] = Field(
        "none", description="none: the recording's poses; depth-icp (projective point-to-plane ICP against "
        "keyframes) or kiss-icp: estimate them (the recorded poses, if any, are not used beyond the first frame's)",
    )
    voxel_size: float = Field(
        0.08, gt=0.005, le=1.0, description="KISS-ICP's local map voxel, m (its source points are 1.5 times "
        "coarser, its map points half)",
    )
    pixel_stride: int = Field(3, ge=1, le=16, description="KISS-ICP back-projects every k-th pixel of each row and column")
    min_depth: float = Field(0.1, ge=0, description="nearer depth is not registered (m)")
    max_depth: float = Field(6.0, gt=0, le=100, description="farther depth is not registered (m)")
    initial_threshold: float = Field(
        0.2, gt=0, description="KISS-ICP's first correspondence distance scale, m (adapted as it runs)"
    )
    min_motion: float = Field(
        0.01, gt=0, description="KISS-ICP adapts its threshold from frames that moved at least this far (m)"
    )
    threads: int = Field(1, ge=0, description="KISS-ICP's threads; 0: all cores")

    @field_validator("threads")
    @classmethod
    def _at_most_the_cpus(cls, value: int) -> int:
        cap = limits.parallel_cap()
        if value > cap:
            raise ValueError(f"must be at most {cap}, the CPUs of this machine (0: all cores)")
        return value

    @model_validator(mode="after")
    def _check_depths(self) -> "OdometryConfig":
        if self.min_depth >= self.max_depth:
            raise ValueError(f"min_depth ({self.min_depth:g}) must be below max_depth ({self.max_depth:g})")
        return self


class Config(_Section):
    map: MapConfig = MapConfig()
    input: InputConfig = InputConfig()
    sensor_model: SensorModelConfig = SensorModelConfig()
    colour: ColourConfig = ColourConfig()
    submap: SubmapConfig = SubmapConfig()
    fusion: FusionConfig = FusionConfig()
    crf: CRFConfig = CRFConfig()
    network: NetworkConfig = NetworkConfig()
    pipeline: PipelineConfig = PipelineConfig()
    output: OutputConfig = OutputConfig()
    stream: StreamConfig = StreamConfig()
    odometry: OdometryConfig = OdometryConfig()

    @model_validator(mode="after")
    def _check_cross_section(self) -> "Config":
        if self.submap.size % self.map.block_size != 0:
            raise ValueError(
                f"submap.size ({self.submap.size}) must be a multiple of map.block_size ({self.map.block_size})"
            )
        weight = self.fusion.completion_weight
        if not (float(weight).is_integer() and weight < self.sensor_model.observed_weight):
            # A completed voxel gets this uint8 depth weight and must not count as observed by depth.
            raise ValueError(
                f"fusion.completion_weight ({weight}) must be a whole number below "
                f"sensor_model.observed_weight ({self.sensor_model.observed_weight})"
            )
        return self

    @property
    def submap_metres(self) -> float:
        return self.submap.size * self.map.voxel_size


def _format_validation_error(error: ValidationError) -> str:
    first = error.errors()[0]
    key = ".".join(str(part) for part in first["loc"])
    message = first["msg"].removeprefix("Value error, ")
    if first["type"] == "extra_forbidden":
        return f"config: unknown key '{key}'"
    got = first.get("input")
    shown = "" if isinstance(got, dict) else f" (got {got!r})"
    if not key:
        return f"config: {message}"
    return f"config: {key}: {message}{shown}"


def config_from_dict(data: dict[str, Any]) -> Config:
    try:
        return Config.model_validate(data)
    except ValidationError as error:
        raise ConfigError(_format_validation_error(error)) from None


def config_to_dict(config: Config) -> dict[str, Any]:
    return config.model_dump(mode="json")


def config_to_yaml(config: Config) -> str:
    return yaml.safe_dump(config_to_dict(config), sort_keys=False)


def _read_yaml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML ({str(error).splitlines()[0]})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of sections at the top level")
    return data


def apply_override(data: dict[str, Any], assignment: str) -> None:
    """Apply one ``section.key=value`` to a config dict; the value is parsed as YAML."""
    if "=" not in assignment:
        raise ConfigError(f"config: --set expects section.key=value (got '{assignment}')")
    dotted, raw_value = assignment.split("=", 1)
    parts = [part for part in dotted.strip().split(".") if part]
    if len(parts) < 2:
        raise ConfigError(f"config: --set expects section.key=value (got '{assignment}')")
    try:
        value = yaml.safe_load(raw_value) if raw_value.strip() else None
    except yaml.YAMLError:
        value = raw_value
    node = data
    schema: type[BaseModel] = Config
    for depth, part in enumerate(parts[:-1]):
        field = schema.model_fields.get(part)
        if field is None or not isinstance(field.annotation, type) or not issubclass(field.annotation, BaseModel):
            raise ConfigError(f"config: unknown key '{'.'.join(parts[: depth + 1])}'")
        schema = field.annotation
        node = node.setdefault(part, {})
    if parts[-1] not in schema.model_fields:
        raise ConfigError(f"config: unknown key '{dotted.strip()}'")
    node[parts[-1]] = value


def load_config(path: Path | str | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """The defaults, updated by the YAML file (if any), then by each ``section.key=value``."""
    data: dict[str, Any] = config_to_dict(Config())
    if path is not None:
        _merge(data, _read_yaml(Path(path)), prefix="")
    for assignment in overrides:
        apply_override(data, assignment)
    return config_from_dict(data)


def _merge(base: dict[str, Any], update: dict[str, Any], prefix: str) -> None:
    for key, value in update.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _merge(base[key], value, prefix=f"{dotted}.")
        else:
            if key not in base:
                raise ConfigError(f"config: unknown key '{dotted}'")
            base[key] = value


def replace(config: Config, **sections: dict[str, Any]) -> Config:
    """A copy of ``config`` with some keys of some sections changed, validated again."""
    data = config_to_dict(config)
    for section, values in sections.items():
        for key, value in values.items():
            apply_override_value(data, section, key, value)
    return config_from_dict(data)


def apply_override_value(data: dict[str, Any], section: str, key: str, value: Any) -> None:
    if section not in data or not isinstance(data[section], dict) or key not in data[section]:
        raise ConfigError(f"config: unknown key '{section}.{key}'")
    data[section][key] = value
