"""Checkpoints: the generator's weights with what is needed to trust them.

A checkpoint records its architecture (arch, variant, width and the arch's options; checkpoints
from before `arch` existed are the paper's `scfusion` arch), the class list, the config it was trained
with, the SHA-256 of the training data's manifest and the training step. Weights may be stored as
float16 (half the size; they are widened to float32 on load). `weights_sha256` is the SHA-256 of
the generator's weights as stored (names, dtypes, shapes and bytes, in name order), checked on
load, so a file damaged inside its weights is refused instead of silently changing the labels
(checkpoints saved before it was added load with a warning). A training checkpoint also carries
`training`: discriminator, optimisers, RNG states and the loop's bookkeeping, for resuming.
Anything that does not fit is a UserError naming the file and the problem.
"""

from __future__ import annotations

import hashlib
import logging
import os
import pickle
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from torch import nn

from scfusion_ti.completion.network import ARCHS, PAPER_ARCH, VARIANTS, build_network, check_arch
from scfusion_ti.errors import UserError
from scfusion_ti.labels import NAMES

log = logging.getLogger("scfusion")

FORMAT = "scfusion-completion"
VERSION = 1
_REQUIRED = ("format", "version", "variant", "width", "classes", "config", "data_sha256", "step", "generator")


@dataclass(frozen=True)
class CheckpointInfo:
    variant: str
    width: float
    classes: tuple[str, ...]
    config: dict[str, Any]
    data_sha256: str
    step: int
    dtype: str = "float32"
    train_options: dict[str, Any] = field(default_factory=dict)
    arch: str = PAPER_ARCH
    arch_options: dict[str, int] = field(default_factory=dict)


@dataclass
class LoadedCheckpoint:
    network: nn.Module  # network.build_network's: CompletionNet or a light arch
    info: CheckpointInfo
    training: dict[str, Any] | None = field(default=None, repr=False)


def save_checkpoint(path: Path | str, network: nn.Module, *, config: dict[str, Any], data_sha256: str,
                    step: int, half: bool = False, train_options: dict[str, Any] | None = None,
                    training: dict[str, Any] | None = None) -> None:
    """Write atomically (a temporary file, then rename), so an interrupted save never leaves a
    truncated checkpoint where a good one was."""
    dtype = torch.float16 if half else torch.float32
    weights = {name: (tensor.detach().to(dtype) if tensor.is_floating_point() else tensor.detach()).cpu()
               for name, tensor in network.state_dict().items()}
    document: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "arch": network.arch,
        "arch_options": dict(network.arch_options),
        "variant": network.variant,
        "width": float(network.width),
        "classes": list(NAMES),
        "config": config,
        "data_sha256": str(data_sha256),
        "step": int(step),
        "dtype": "float16" if half else "float32",
        "train_options": dict(train_options or {}),
        "generator": weights,
        "weights_sha256": weights_sha256(weights),
    }
    if training is not None:
        document["training"] = training
    path = Path(path)
    temporary = path.with_name(path.name + ".tmp")
    torch.save(document, temporary)
    os.replace(temporary, path)


def weights_sha256(weights: dict[str, torch.Tensor]) -> str:
    """SHA-256 over each tensor's name, dtype, shape and bytes, in name order."""
    digest = hashlib.sha256()
    for name in sorted(weights):
        tensor = weights[name].detach().cpu().contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def _check_weights(path: Path, weights: dict[str, Any], recorded: Any) -> None:
    if recorded is None:
        log.warning("%s: no weights checksum (saved before checkpoints had one): not verified", path)
        return
    if weights_sha256(weights) != recorded:
        raise UserError(f"{path}: the weights do not match their recorded SHA-256 (the file is damaged or was "
                        "edited); use an intact copy or train again")


# Lines of torch's weights-only error that advise rather than explain.
_TORCH_ADVICE = ("weights_only", "Weights only load failed", "Check the documentation", "Please file an issue")


def _load_failure(error: Exception) -> str:
    """Why torch.load failed, in one line, without torch's advice to load with weights_only=False
    (which would run whatever code the file holds)."""
    text = str(error).strip()
    if isinstance(error, pickle.UnpicklingError) and "Weights only load failed" in text:
        # torch wraps the unpickler's reason in that advice: keep the reason only.
        reasons = []
        for line in text.splitlines():
            line = line.partition("WeightsUnpickler error:")[2] if "WeightsUnpickler error:" in line else line
            if line.strip() and not any(advice in line for advice in _TORCH_ADVICE):
                reasons.append(line.strip())
        reason = reasons[0] if reasons else ""
        if "GLOBAL" in reason:  # e.g. "Unsupported global: GLOBAL os.system was not an allowed global by default."
            reason = reason.split(" by default")[0].rstrip(".") + "; a checkpoint holds weights only"
        text = reason if reason and "weights_only" not in reason else "not a file of weights"
    if not isinstance(error, (RuntimeError, pickle.UnpicklingError, zipfile.BadZipFile, EOFError, OSError,
                              ValueError)):
        text = "not a torch file"  # the unpickler's own words (KeyError 544502645, ...) say nothing more
    if not text and isinstance(error, EOFError):
        text = "the file ends early"
    return text.splitlines()[0] if text else type(error).__name__


def _read(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise UserError(f"{path}: checkpoint not found")
    try:
        with warnings.catch_warnings():  # its warning on a pickle of another protocol precedes the error
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            document = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - whatever torch's unpickler meets in a file that is not a checkpoint
        # (a text file: IndexError "pop from empty list"; random bytes: UnpicklingError, ...)
        raise UserError(f"{path}: not a readable checkpoint ({_load_failure(error)})") from None
    if not isinstance(document, dict) or document.get("format") != FORMAT:
        raise UserError(f"{path}: not a scfusion completion checkpoint")
    missing = [key for key in _REQUIRED if key not in document]
    if missing:
        raise UserError(f"{path}: checkpoint lacks {', '.join(missing)}")
    if document["version"] != VERSION:
        raise UserError(f"{path}: checkpoint version {document['version']}, this code reads {VERSION}")
    return document


def load_checkpoint(path: Path | str, variant: str | None = None, width: float | None = None,
                    arch: str | None = None) -> LoadedCheckpoint:
    """The network (float32, eval mode) and its record; `arch` / `variant` / `width`, when given, must match."""
    path = Path(path)
    document = _read(path)
    info = CheckpointInfo(
        variant=str(document["variant"]), width=float(document["width"]),
        classes=tuple(document["classes"]), config=dict(document["config"]),
        data_sha256=str(document["data_sha256"]), step=int(document["step"]),
        dtype=str(document.get("dtype", "float32")),
        train_options=dict(document.get("train_options") or {}),
        arch=str(document.get("arch", PAPER_ARCH)),
        arch_options=dict(document.get("arch_options") or {}),
    )
    if info.classes != NAMES:
        raise UserError(f"{path}: trained for classes {list(info.classes)}, this code uses {list(NAMES)}")
    if info.variant not in VARIANTS:
        raise UserError(f"{path}: unknown variant '{info.variant}'")
    if info.arch not in ARCHS:
        raise UserError(f"{path}: unknown network arch '{info.arch}' (this code has {', '.join(ARCHS)})")
    if arch is not None and info.arch != arch:
        raise UserError(f"{path}: the checkpoint is arch '{info.arch}', '{arch}' was asked for")
    if variant is not None and info.variant != variant:
        raise UserError(f"{path}: the checkpoint is variant '{info.variant}', '{variant}' was asked for")
    if width is not None and abs(info.width - float(width)) > 1e-9:
        raise UserError(f"{path}: the checkpoint has width {info.width:g}, {float(width):g} was asked for")
    if not (0 < info.width <= 4):
        raise UserError(f"{path}: implausible width {info.width}")
    try:
        check_arch(info.arch, info.variant)
        network = build_network(info.arch, info.variant, info.width, **info.arch_options)
    except (ValueError, TypeError) as error:
        raise UserError(f"{path}: cannot build its network ({error})") from None
    weights = document["generator"]
    if not isinstance(weights, dict):
        raise UserError(f"{path}: the generator's weights are not a state dict")
    expected = network.state_dict()
    if any(not isinstance(tensor, torch.Tensor) for tensor in weights.values()):
        raise UserError(f"{path}: the generator's weights are not all tensors")
    missing = sorted(set(expected) - set(weights))
    unexpected = sorted(set(weights) - set(expected))
    if missing or unexpected:
        detail = f"missing {missing[:3]}" if missing else f"unexpected {unexpected[:3]}"
        raise UserError(f"{path}: weights do not fit a '{info.arch}' '{info.variant}' network of width "
                        f"{info.width:g} ({detail})")
    for name, tensor in expected.items():
        if not isinstance(weights[name], torch.Tensor) or weights[name].shape != tensor.shape:
            got = getattr(weights[name], "shape", type(weights[name]).__name__)
            raise UserError(f"{path}: weight '{name}' is {tuple(got) if isinstance(got, torch.Size) else got}, "
                            f"expected {tuple(tensor.shape)}")
    _check_weights(path, weights, document.get("weights_sha256"))
    network.load_state_dict({name: weights[name].to(expected[name].dtype) for name in expected})
    network.eval()
    training = document.get("training")
    return LoadedCheckpoint(network, info, training if isinstance(training, dict) else None)
