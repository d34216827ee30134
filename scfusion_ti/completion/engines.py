"""Inference engines for the completion network: each turns a loaded `CompletionNet` into a callable
`(1, C, X, Y, Z) float32 -> (12, X, Y, Z) float32 softmax` (numpy out, numpy or a CPU tensor in).

The registry (`ENGINES`) is explicit; `network.engine` in the config names one of them, or `auto`.

- `torch`: the eager fast path (channels-last oneDNN convolutions, in-place ops, the chunked head;
  layers.py, chunked_head.py). The reference every other engine is checked against, and the fallback.
- `torch-plain`: the plain module forward (fast path off), NCDHW; `torch-plain-channels-last`: the
  same on a channels-last input. For comparison only.
- `torch-compile`: `torch.compile` (inductor, with freezing, so oneDNN convolutions get prepacked
  weights) of the plain module forward; compiled on the first call per input size (tens of seconds
  on 2 cores), with the thread count in effect then.
- `torch-int8-dynamic`: `torch.ao` dynamic quantisation. It converts nn.Linear / LSTM / GRU layers
  only; this network has none (its layers are Conv3d and ConvTranspose3d), so it would run the fp32
  network unchanged: the engine says so (not applicable) instead of timing a copy of `torch`.
- `onnxruntime`, `openvino`: the plain forward exported to ONNX (torch.onnx, dynamo exporter) once per
  network and input size, cached on disk (`cache_dir`, default ~/.cache/scfusion_ti/engines), run by
  ONNX Runtime / OpenVINO's CPU plugin with as many threads as the caller's torch threads.
  ONNX Runtime gets instance norm as mean / variance reductions staged axis by axis: its fused
  InstanceNormalization sums 32^3-64^3 voxels naively in float32 and drifts from torch by up to
  2e-3 in the softmax on the held-out sub-maps (1.2e-5 staged). OpenVINO gets the fused op
  (its own reductions, staged or not, are worse).

Acceptance (`agreement`): an engine is accepted where, on the fixed held-out sub-maps
(`held_out_inputs`: tests/data/heldout_submaps.npz, six 64^3 sub-maps of test-split rooms 1013, 1027,
1037, 1040, 1042, 1062 that training never saw), max |softmax - torch's softmax| <= 1e-3 and the
argmax agrees with torch's on >= 99.9 % of the voxels. `scfusion speed completion` measures both
and the speed of every installed engine in one run.

`auto` takes the first installed engine of `AUTO_PREFERENCE`, the order the benchmark established
(see its comment); no measurement happens at start-up. An engine asked for by name runs even if the
benchmark rejected it (`REJECTED`: a logged warning says why), for experiments. An engine picked by `auto` that fails to
export or load falls back to `torch` with a one-line warning.

Threads: engines with their own thread pools (ONNX Runtime, OpenVINO) build them on the first call
per input size, in the calling thread (the completion worker, after it has set torch's threads and
its nice value, which new threads inherit), with `threads` or, when None, torch.get_num_threads()
of that thread. No Taichi here: this runs on the completion worker thread.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import importlib.util
import io
import logging
import os
import tempfile
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Protocol, Sequence, get_args

import numpy as np
import torch
from torch import nn

from scfusion_ti.completion.layers import CHANNELS_LAST, NORM_EPS, set_fast_inference
from scfusion_ti.completion.network import CompletionNet
from scfusion_ti.completion.shards import read_shard
from scfusion_ti.config import EngineName
from scfusion_ti.errors import UserError

log = logging.getLogger(__name__)

AUTO = "auto"
REFERENCE = "torch"
# Acceptance thresholds against the torch reference on the held-out sub-maps.
MAX_SOFTMAX_DIFF = 1e-3
MIN_ARGMAX_AGREEMENT = 0.999
# `auto`: the first installed engine of this order. From `scfusion speed completion --threads 2`
# (2026-12-17, the 2-core VM under load, shipped weights, 64^3, median ms and ratio to torch in the
# same run): torch 937 (1.00); torch-compile 978 (1.04; 0.8 in an exploratory run) after 25-50 s of
# compiling in every process, and it needs a C++ compiler at run time; onnxruntime 1605 (1.71);
# openvino 574 (0.61) but rejected (max |softmax diff| 2.0e-3); torch-plain 2336 (2.49). So auto is
# the eager torch fast path: the fastest accepted engine, with no start-up cost.
AUTO_PREFERENCE: tuple[str, ...] = ("torch",)
# Engines the benchmark rejected (same run): asked for by name they still run, with this warning.
REJECTED: dict[str, str] = {
    "openvino": "max |softmax diff| 2.0e-3 > 1e-3 against torch on the held-out 64^3 sub-maps (argmax 99.9999 %)",
}
HELD_OUT_SUBMAPS = Path(__file__).resolve().parents[2] / "tests" / "data" / "heldout_submaps.npz"
_EXPORT_FORMAT = 1  # bump when the exported graph changes, so that cached files are not reused
_ONNX_OPSET = 20


class EngineUnavailable(UserError):
    """An engine that is not installed, not applicable, or failed to export / load: one line, why."""


class Engine(Protocol):
    name: str

    def __call__(self, x: np.ndarray | torch.Tensor) -> np.ndarray: ...


@dataclass(frozen=True)
class EngineSpec:
    name: str
    summary: str
    build: Callable[..., Engine]
    packages: tuple[str, ...] = ()  # import names it needs beyond torch

    def missing(self) -> str | None:
        """None when installed, else the one-line reason."""
        absent = [p for p in self.packages if importlib.util.find_spec(p) is None]
        if absent:
            return (f"{self.name}: not installed ({', '.join(absent)} missing): "
                    "pip install -c constraints.txt -e '.[engines]' (make does)")
        return None


# --- helpers --------------------------------------------------------------------------------------
def _as_array(x: np.ndarray | torch.Tensor) -> np.ndarray:
    array = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    if array.dtype != np.float32 or array.ndim != 5 or array.shape[0] != 1:
        raise ValueError(f"engine input must be float32 (1, C, X, Y, Z), got {array.dtype} {array.shape}")
    return np.ascontiguousarray(array)


def _as_tensor(x: np.ndarray | torch.Tensor) -> torch.Tensor:
    return x if isinstance(x, torch.Tensor) else torch.from_numpy(_as_array(x))


def _threads(requested: int | None) -> int:
    return int(requested) if requested and requested > 0 else max(1, torch.get_num_threads())


def one_line(error: BaseException) -> str:
    lines = [line.strip() for line in str(error).strip().splitlines() if line.strip()]
    return f"{type(error).__name__}: {lines[0] if lines else ''}".rstrip(": ")[:300]


@contextlib.contextmanager
def _plain_modules() -> Iterator[None]:
    """The plain module forward (fast path off) for tracing and compiling; the fast path is back after."""
    set_fast_inference(False)
    try:
        yield
    finally:
        set_fast_inference(True)


def _frozen_copy(network: CompletionNet) -> CompletionNet:
    clone = copy.deepcopy(network).cpu().float().eval()
    clone.requires_grad_(False)
    return clone


# --- torch eager ----------------------------------------------------------------------------------
class TorchEngine:
    """The network's own forward: the fast path (`plain=False`) or the plain modules."""

    def __init__(self, network: CompletionNet, name: str = REFERENCE, plain: bool = False,
                 channels_last: bool = False) -> None:
        self.name = name
        self.network = network
        self.plain = plain
        self.channels_last = channels_last

    def __call__(self, x: np.ndarray | torch.Tensor) -> np.ndarray:
        device = next(self.network.parameters()).device
        tensor = _as_tensor(x).to(device)
        if self.channels_last:
            tensor = tensor.contiguous(memory_format=CHANNELS_LAST)
        with contextlib.ExitStack() as stack:
            if self.plain:
                stack.enter_context(_plain_modules())
            stack.enter_context(torch.inference_mode())
            out = self.network(tensor)[0]
        return out.cpu().contiguous().numpy()


def _build_torch(network: CompletionNet, **_: object) -> Engine:
    return TorchEngine(network)


def _build_torch_plain(network: CompletionNet, **_: object) -> Engine:
    return TorchEngine(network, "torch-plain", plain=True)


def _build_torch_plain_cl(network: CompletionNet, **_: object) -> Engine:
    return TorchEngine(network, "torch-plain-channels-last", plain=True, channels_last=True)


# --- torch.compile --------------------------------------------------------------------------------
class CompiledEngine:
    name = "torch-compile"

    def __init__(self, network: CompletionNet) -> None:
        self.network = _frozen_copy(network)
        with warnings.catch_warnings():  # importing dynamo warns about torch.jit, which is not ours
            warnings.simplefilter("ignore", DeprecationWarning)
            self._compiled = torch.compile(self.network, dynamic=False)
        self._shapes: set[tuple[int, ...]] = set()

    def __call__(self, x: np.ndarray | torch.Tensor) -> np.ndarray:
        import torch._inductor.config as inductor_config  # the compiler's config loads torch's compiler

        tensor = _as_tensor(x).cpu()
        try:
            with _plain_modules(), inductor_config.patch(freezing=True), torch.inference_mode(), \
                    warnings.catch_warnings():
                warnings.simplefilter("ignore")
                out = self._compiled(tensor)[0]
        except Exception as error:  # noqa: BLE001 - a compiler failure is one line, never a traceback
            if tuple(tensor.shape) in self._shapes:
                raise
            raise EngineUnavailable(f"{self.name}: compilation failed ({one_line(error)})") from None
        self._shapes.add(tuple(tensor.shape))
        return out.contiguous().numpy()


def _build_torch_compile(network: CompletionNet, **_: object) -> Engine:
    return CompiledEngine(network)


# --- torch.ao dynamic int8 ------------------------------------------------------------------------
def _build_int8_dynamic(network: CompletionNet, **_: object) -> Engine:
    try:
        from torch.ao.quantization import quantize_dynamic  # not in every torch build
    except ImportError as error:
        raise EngineUnavailable(f"torch-int8-dynamic: torch.ao.quantization is missing ({error})") from None
    clone = _frozen_copy(network)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        quantized = quantize_dynamic(clone, dtype=torch.qint8)  # default set: Linear, LSTM, GRU, RNN cells
    before = [type(m) for m in clone.modules()]
    after = [type(m) for m in quantized.modules()]
    if before == after:
        kinds = sorted({type(m).__name__ for m in clone.modules() if isinstance(m, (nn.Conv3d, nn.ConvTranspose3d))})
        raise EngineUnavailable(
            "torch-int8-dynamic: not applicable: torch.ao dynamic quantisation converts Linear/LSTM/GRU layers "
            f"only and this network has none ({' and '.join(kinds)} only), so it would run unchanged in fp32"
        )
    return TorchEngine(quantized, "torch-int8-dynamic", plain=True)


# --- ONNX export (onnxruntime, openvino) ----------------------------------------------------------
class _ExportInstanceNorm(nn.Module):
    """Affine-free instance norm written out for export: `staged` computes the mean and variance
    one axis at a time (short float32 sums), where a single reduction over all voxels drifts."""

    def __init__(self, eps: float, staged: bool) -> None:
        super().__init__()
        self.eps = eps
        self.staged = staged

    @staticmethod
    def _mean(x: torch.Tensor) -> torch.Tensor:
        return x.mean(dim=4, keepdim=True).mean(dim=3, keepdim=True).mean(dim=2, keepdim=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.staged:
            return torch.nn.functional.instance_norm(x, eps=self.eps)
        centred = x - self._mean(x)
        return centred / torch.sqrt(self._mean(centred * centred) + self.eps)


def _export_network(network: CompletionNet, staged_norm: bool) -> CompletionNet:
    clone = _frozen_copy(network)
    for module in list(clone.modules()):
        for attribute, child in list(module.named_children()):
            if isinstance(child, nn.InstanceNorm3d):
                if child.affine or child.track_running_stats:
                    raise EngineUnavailable("export: only affine-free instance norm is supported")
                setattr(module, attribute, _ExportInstanceNorm(float(child.eps), staged_norm))
    return clone


def default_cache_dir() -> Path:
    """`$SCFUSION_CACHE/engines`, or `~/.cache/scfusion_ti/engines` (beside the simulator's cache)."""
    base = os.environ.get("SCFUSION_CACHE")
    return Path(base) / "engines" if base else Path.home() / ".cache" / "scfusion_ti" / "engines"


def _network_key(network: CompletionNet, shape: tuple[int, ...], staged_norm: bool) -> str:
    digest = hashlib.sha256()
    for key, value in network.state_dict().items():
        digest.update(key.encode())
        digest.update(value.detach().cpu().float().contiguous().numpy().tobytes())
    digest.update(repr((network.arch, network.arch_options, network.variant, network.width, shape, staged_norm, _EXPORT_FORMAT, _ONNX_OPSET,
                        torch.__version__, NORM_EPS)).encode())
    return digest.hexdigest()[:20]


_export_lock = threading.Lock()


def export_onnx(network: CompletionNet, shape: tuple[int, ...], staged_norm: bool,
                cache_dir: Path | None = None) -> Path:
    """The network's plain forward as an ONNX file for inputs of `shape` (cached by weights and shape)."""
    missing = [p for p in ("onnx", "onnxscript") if importlib.util.find_spec(p) is None]
    if missing:
        raise EngineUnavailable(f"ONNX export: not installed ({', '.join(missing)} missing): "
                                "pip install -c constraints.txt -e '.[engines]' (make does)")
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    name = f"completion-{'staged' if staged_norm else 'fused'}-{'x'.join(map(str, shape))}-" \
           f"{_network_key(network, shape, staged_norm)}.onnx"
    with _export_lock:
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError:
            folder = Path(tempfile.gettempdir()) / f"scfusion-ti-engines-{os.getuid()}"
            folder.mkdir(parents=True, exist_ok=True)
        path = folder / name
        if path.is_file():
            return path
        model = _export_network(network, staged_norm)
        example = torch.zeros(shape, dtype=torch.float32)
        temporary = folder / f".{name}.{os.getpid()}.tmp"
        # The exporter and onnxscript's optimiser log every pass at INFO: errors only, while exporting.
        quiet = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "onnxscript", "onnx_ir")]
        levels = [logger.level for logger in quiet]
        for logger in quiet:
            logger.setLevel(logging.ERROR)
        try:
            with _plain_modules(), torch.no_grad(), warnings.catch_warnings(), \
                    contextlib.redirect_stdout(io.StringIO()):
                warnings.simplefilter("ignore")
                torch.onnx.export(model, (example,), str(temporary), dynamo=True, external_data=False,
                                  input_names=["submap"], output_names=["softmax"], opset_version=_ONNX_OPSET,
                                  optimize=True, verbose=False)
            os.replace(temporary, path)
        except Exception as error:  # noqa: BLE001 - an exporter failure is one line, never a traceback
            raise EngineUnavailable(f"ONNX export failed ({one_line(error)})") from None
        finally:
            for logger, level in zip(quiet, levels):
                logger.setLevel(level)
            temporary.unlink(missing_ok=True)
    return path


class _PerShape:
    """An engine that prepares one runner per (input shape, thread count), lazily, in the calling thread."""

    name = ""
    staged_norm = True

    def __init__(self, network: CompletionNet, threads: int | None = None, cache_dir: Path | None = None) -> None:
        self.network = _frozen_copy(network)
        self.threads = threads
        self.cache_dir = cache_dir
        self._runners: dict[tuple[tuple[int, ...], int], Callable[[np.ndarray], np.ndarray]] = {}

    def prepare(self, shape: tuple[int, ...]) -> None:
        """Export and load for inputs of `shape` now (else on the first call); EngineUnavailable if it fails."""
        self._runner(tuple(shape))

    def _runner(self, shape: tuple[int, ...]) -> Callable[[np.ndarray], np.ndarray]:
        key = (shape, _threads(self.threads))
        runner = self._runners.get(key)
        if runner is None:
            path = export_onnx(self.network, shape, self.staged_norm, self.cache_dir)
            try:
                runner = self._load(path, key[1])
            except EngineUnavailable:
                raise
            except Exception as error:  # noqa: BLE001
                raise EngineUnavailable(f"{self.name}: could not load the exported network ({one_line(error)})") \
                    from None
            self._runners[key] = runner
        return runner

    def _load(self, path: Path, threads: int) -> Callable[[np.ndarray], np.ndarray]:
        raise NotImplementedError

    def __call__(self, x: np.ndarray | torch.Tensor) -> np.ndarray:
        array = _as_array(x)
        return self._runner(tuple(array.shape))(array)[0]


class OnnxRuntimeEngine(_PerShape):
    name = "onnxruntime"
    staged_norm = True

    def _load(self, path: Path, threads: int) -> Callable[[np.ndarray], np.ndarray]:
        import onnxruntime as ort  # optional: the engines extra

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.log_severity_level = 3  # errors only
        # No busy-waiting between ops: the worker shares the cores with the front-end.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        input_name = session.get_inputs()[0].name

        def run(array: np.ndarray) -> np.ndarray:
            return session.run(None, {input_name: array})[0]

        return run


class OpenVinoEngine(_PerShape):
    name = "openvino"
    staged_norm = False

    def _load(self, path: Path, threads: int) -> Callable[[np.ndarray], np.ndarray]:
        import openvino as ov  # optional: the engines extra

        core = ov.Core()
        compiled = core.compile_model(core.read_model(str(path)), "CPU", {
            "INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
            "INFERENCE_PRECISION_HINT": "f32",  # never bf16/fp16, where the CPU has them
        })
        request = compiled.create_infer_request()
        output = compiled.output(0)

        def run(array: np.ndarray) -> np.ndarray:
            # The request reuses its output buffer: copy before the next call overwrites it.
            return np.array(request.infer({0: array})[output], dtype=np.float32, copy=True)

        return run


def _build_onnxruntime(network: CompletionNet, threads: int | None = None, cache_dir: Path | None = None,
                       **_: object) -> Engine:
    return OnnxRuntimeEngine(network, threads, cache_dir)


def _build_openvino(network: CompletionNet, threads: int | None = None, cache_dir: Path | None = None,
                    **_: object) -> Engine:
    return OpenVinoEngine(network, threads, cache_dir)


ENGINES: dict[str, EngineSpec] = {spec.name: spec for spec in (
    EngineSpec("torch", "eager fast path (channels-last oneDNN, in-place, chunked head): the reference", _build_torch),
    EngineSpec("torch-plain", "eager plain modules (fast path off), NCDHW", _build_torch_plain),
    EngineSpec("torch-plain-channels-last", "eager plain modules on a channels-last input", _build_torch_plain_cl),
    EngineSpec("torch-compile", "torch.compile (inductor, freezing) of the plain modules", _build_torch_compile),
    EngineSpec("torch-int8-dynamic", "torch.ao dynamic int8 quantisation", _build_int8_dynamic),
    EngineSpec("onnxruntime", "ONNX Runtime CPU, staged instance norm", _build_onnxruntime,
               ("onnxruntime", "onnx", "onnxscript")),
    EngineSpec("openvino", "OpenVINO CPU, f32", _build_openvino, ("openvino", "onnx", "onnxscript")),
)}
assert set(ENGINES) | {AUTO} == set(get_args(EngineName)), "config.EngineName and ENGINES disagree"


def installed_engines() -> list[str]:
    """Registered engines whose packages are importable (in registry order)."""
    return [name for name, spec in ENGINES.items() if spec.missing() is None]


def resolve(name: str) -> str:
    """An engine name: `auto` becomes the first installed engine of AUTO_PREFERENCE (else torch)."""
    if name == AUTO:
        return next((n for n in AUTO_PREFERENCE if ENGINES[n].missing() is None), REFERENCE)
    if name not in ENGINES:
        raise EngineUnavailable(f"unknown engine '{name}' (expected {AUTO} or one of {', '.join(ENGINES)})")
    return name


class _FallBack:
    """What `auto` builds: its engine until that fails to prepare, then torch (one warning)."""

    def __init__(self, primary: Engine, network: CompletionNet) -> None:
        self.primary: Engine | None = primary
        self.fallback = TorchEngine(network)
        self.name = primary.name

    def __call__(self, x: np.ndarray | torch.Tensor) -> np.ndarray:
        if self.primary is not None:
            try:
                return self.primary(x)
            except EngineUnavailable as error:
                log.warning("%s; completion falls back to torch", error)
                self.primary, self.name = None, REFERENCE
        return self.fallback(x)


def build(name: str, network: CompletionNet, threads: int | None = None, cache_dir: Path | None = None) -> Engine:
    """The engine `name` (or `auto`) for `network`; EngineUnavailable (one line) if it cannot be had.
    threads: intra-op threads of engines with their own pools; None: the calling thread's torch count."""
    chosen = resolve(name)
    spec = ENGINES[chosen]
    missing = spec.missing()
    if missing is not None:
        raise EngineUnavailable(missing)
    try:
        engine = spec.build(network, threads=threads, cache_dir=cache_dir)
    except EngineUnavailable:
        if name != AUTO:
            raise
        log.warning("engine %s is unavailable; completion uses torch", chosen)
        return TorchEngine(network)
    except Exception as error:  # noqa: BLE001 - one line, never a traceback
        if name != AUTO:
            raise EngineUnavailable(f"{chosen}: {one_line(error)}") from None
        return TorchEngine(network)
    if name == AUTO and chosen != REFERENCE:
        return _FallBack(engine, network)
    if chosen in REJECTED:
        log.warning("engine %s was not accepted: %s", chosen, REJECTED[chosen])
    return engine


# --- agreement with the torch reference -----------------------------------------------------------
@dataclass(frozen=True)
class Agreement:
    max_abs_diff: float  # max |softmax - reference softmax| over every class and voxel
    argmax_agreement: float  # fraction of voxels whose argmax equals the reference's
    voxels: int
    submaps: int

    @property
    def accepted(self) -> bool:
        return self.max_abs_diff <= MAX_SOFTMAX_DIFF and self.argmax_agreement >= MIN_ARGMAX_AGREEMENT

    def verdict(self) -> str:
        if self.accepted:
            return "accepted"
        reasons = []
        if not self.max_abs_diff <= MAX_SOFTMAX_DIFF:
            reasons.append(f"max diff {self.max_abs_diff:.1e} > {MAX_SOFTMAX_DIFF:g}")
        if not self.argmax_agreement >= MIN_ARGMAX_AGREEMENT:
            reasons.append(f"argmax {100 * self.argmax_agreement:.3f} % < {100 * MIN_ARGMAX_AGREEMENT:g} %")
        return "rejected: " + ", ".join(reasons)


def held_out_inputs(size: int = 64, in_channels: int = 2, path: Path | str = HELD_OUT_SUBMAPS) -> list[np.ndarray]:
    """The fixed held-out sub-maps as network inputs (in_channels, size, size, size) float32.

    Six 64^3 sub-maps (tests/data/heldout_submaps.npz: the first sub-map of each of the first six
    test-split rooms, seeds 1013, 1027, 1037, 1040, 1042, 1062). A smaller `size` takes, of each, the
    crop with the most varied occupancy (largest standard deviation; the first such crop on a grid of
    step size / 2): a crop of constant input (all unknown, say) is a degenerate case where instance
    norm divides rounding noise by sqrt(eps) and no two float32 implementations agree, torch's own
    fast and plain paths included. A larger `size` pads with unknown space (occupancy 0, unknown 1)."""
    if size < 2 or size % 2:
        raise ValueError(f"size must be even and >= 2 (got {size})")
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: the held-out sub-maps are missing (they ship with the repository's tests)")
    batch = read_shard(path)
    inputs = []
    for index in range(len(batch)):
        full = batch.network_input(index)
        side = full.shape[1]
        if size <= side:
            starts = range(0, side - size + 1, max(1, size // 2))
            corners = [(i, j, k) for i in starts for j in starts for k in starts]
            i, j, k = max(corners, key=lambda c: (float(full[0, c[0]:c[0] + size, c[1]:c[1] + size,
                                                               c[2]:c[2] + size].std()), [-v for v in c]))
            crop = full[:, i:i + size, j:j + size, k:k + size]
        else:
            pad = size - side
            crop = np.pad(full, ((0, 0), (0, pad), (0, pad), (0, pad)))
            crop[1, side:, :, :] = 1.0
            crop[1, :, side:, :] = 1.0
            crop[1, :, :, side:] = 1.0
        inputs.append(np.ascontiguousarray(crop[:in_channels], dtype=np.float32))
    return inputs


def reference_softmaxes(network: CompletionNet, inputs: Sequence[np.ndarray]) -> list[np.ndarray]:
    """torch's (the reference engine's) softmax of each input."""
    engine = TorchEngine(network)
    return [engine(x[None]) for x in inputs]


def agreement(engine: Engine, inputs: Sequence[np.ndarray], references: Sequence[np.ndarray]) -> Agreement:
    """The engine's softmax on `inputs` ((C, X, Y, Z) each) against the reference softmaxes."""
    if len(inputs) != len(references) or not inputs:
        raise ValueError("agreement needs one reference per input, and at least one input")
    worst, agreeing, voxels = 0.0, 0, 0
    for x, reference in zip(inputs, references):
        out = np.asarray(engine(x[None]))
        if out.shape != reference.shape:
            raise ValueError(f"{engine.name}: softmax shape {out.shape}, expected {reference.shape}")
        difference = np.abs(out.astype(np.float64) - reference)
        worst = max(worst, float(np.nanmax(difference)) if np.isfinite(difference).all() else float("inf"))
        agreeing += int((out.argmax(axis=0) == reference.argmax(axis=0)).sum())
        voxels += int(np.prod(reference.shape[1:]))
    return Agreement(worst, agreeing / voxels, voxels, len(inputs))


def check_agreement(engine: Engine, network: CompletionNet, inputs: Sequence[np.ndarray]) -> Agreement:
    """Run `engine` and the torch reference on `inputs`; the numbers and the verdict."""
    return agreement(engine, inputs, reference_softmaxes(network, inputs))
