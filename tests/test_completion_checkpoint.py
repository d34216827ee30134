"""Checkpoints round trip with their record; what does not fit is a one-line UserError; Completer I/O."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from scfusion_ti.completion.checkpoint import load_checkpoint, save_checkpoint
from scfusion_ti.completion.network import CompletionNet
from scfusion_ti.completion.predictor import Completer
from scfusion_ti.completion.synthetic import blocky_submaps
from scfusion_ti.config import Config, config_to_dict
from scfusion_ti.errors import UserError
from scfusion_ti.labels import NAMES


def _net(variant: str = "gated", width: float = 0.25, seed: int = 0) -> CompletionNet:
    torch.manual_seed(seed)
    return CompletionNet(variant, width).eval()


def _save(path: Path, net: CompletionNet, **kwargs) -> None:
    save_checkpoint(path, net, config=config_to_dict(Config()), data_sha256="ab" * 32, step=42, **kwargs)


def test_round_trip_keeps_weights_and_record(tmp_path: Path) -> None:
    net = _net("full", 0.25)
    _save(tmp_path / "c.pt", net, train_options={"crop": 32})
    loaded = load_checkpoint(tmp_path / "c.pt", variant="full", width=0.25)
    info = loaded.info
    assert (info.variant, info.width, info.step, info.dtype) == ("full", 0.25, 42, "float32")
    assert info.classes == NAMES and info.data_sha256 == "ab" * 32
    assert info.config == config_to_dict(Config()) and info.train_options == {"crop": 32}
    for name, tensor in net.state_dict().items():
        assert torch.equal(loaded.network.state_dict()[name], tensor)
    assert loaded.training is None


@pytest.mark.slow
def test_half_precision_storage_is_smaller_and_predicts_alike(tmp_path: Path) -> None:
    net = _net("gated", 0.5)
    _save(tmp_path / "full.pt", net)
    _save(tmp_path / "half.pt", net, half=True)
    assert (tmp_path / "half.pt").stat().st_size < 0.6 * (tmp_path / "full.pt").stat().st_size
    half = load_checkpoint(tmp_path / "half.pt")
    assert half.info.dtype == "float16"
    assert all(t.dtype == torch.float32 for t in half.network.state_dict().values())
    submap = blocky_submaps(1, 32, seed=5).network_input(0)
    a = Completer(net).complete(submap, with_softmax=True)
    b = Completer(half.network).complete(submap, with_softmax=True)
    assert np.abs(a.softmax - b.softmax).max() < 2e-2
    assert (a.labels == b.labels).mean() > 0.99


def _error(path: Path, **kwargs) -> str:
    with pytest.raises(UserError) as caught:
        load_checkpoint(path, **kwargs)
    text = str(caught.value)
    assert str(path) in text and "\n" not in text
    return text


def test_what_does_not_fit_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "c.pt"
    assert "not found" in _error(path)
    _save(path, _net("gated", 0.25))
    assert "variant 'gated', 'base' was asked for" in _error(path, variant="base")
    assert "width 0.25, 0.5 was asked for" in _error(path, width=0.5)

    document = torch.load(path, weights_only=True)
    torch.save({**document, "classes": list(NAMES[:-1])}, path)
    assert "trained for classes" in _error(path)
    torch.save({k: v for k, v in document.items() if k not in ("data_sha256", "step")}, path)
    assert "lacks data_sha256, step" in _error(path)
    torch.save({**document, "width": 0.5}, path)  # record and weights disagree
    assert "expected" in _error(path)
    torch.save({**document, "generator": {k: v for k, v in list(document["generator"].items())[1:]}}, path)
    assert "do not fit" in _error(path)
    torch.save({"something": 1}, path)
    assert "not a scfusion completion checkpoint" in _error(path)
    path.write_bytes(b"\x00garbage" * 10)
    assert "not a readable checkpoint" in _error(path)
    _save(path, _net("gated", 0.25))
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # truncated
    assert "not a readable checkpoint" in _error(path)


@pytest.mark.slow
def test_completer_returns_labels_confidence_and_softmax() -> None:
    net = _net("gated", 0.25)
    submap = blocky_submaps(1, 32, seed=2).network_input(0)
    result = Completer(net).complete(submap, with_softmax=True)
    assert result.labels.shape == (32, 32, 32) and result.labels.dtype == np.uint8
    assert result.confidence.dtype == np.float32 and result.softmax.shape == (12, 32, 32, 32)
    np.testing.assert_allclose(result.softmax.sum(axis=0), 1.0, atol=1e-5)
    np.testing.assert_array_equal(result.labels, result.softmax.argmax(axis=0))
    np.testing.assert_array_equal(result.confidence, result.softmax.max(axis=0))
    assert Completer(net).complete(submap).softmax is None


def test_base_completer_ignores_the_mask_and_contracts_are_checked() -> None:
    completer = Completer(_net("base", 0.25))
    submap = blocky_submaps(1, 16, seed=1).network_input(0)
    other_mask = submap.copy()
    other_mask[1] = 1 - other_mask[1]
    np.testing.assert_array_equal(completer.complete(submap).labels, completer.complete(other_mask).labels)
    with pytest.raises(ValueError, match="float32"):
        completer.complete(submap.astype(np.float64))
    with pytest.raises(ValueError, match=r"\(2, X, Y, Z\)"):
        completer.complete(submap[:1])
    with pytest.raises(ValueError, match="even"):
        completer.complete(np.zeros((2, 16, 16, 15), np.float32))
    with pytest.raises(ValueError, match="0 and 1"):
        completer.complete(np.full((2, 16, 16, 16), 0.5, np.float32))
    broken = submap.copy()
    broken[0, 3, 3, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        completer.complete(broken)


def test_load_completer_follows_the_config(tmp_path: Path) -> None:
    from scfusion_ti.completion.predictor import load_completer
    from scfusion_ti.config import NetworkConfig

    _save(tmp_path / "c.pt", _net("gated", 0.25))
    completer = load_completer(NetworkConfig(variant="gated", width=0.25, checkpoint=str(tmp_path / "c.pt")))
    assert (completer.variant, completer.width, completer.info.step) == ("gated", 0.25, 42)
    with pytest.raises(UserError, match="width 0.25, 0.5 was asked for"):
        load_completer(NetworkConfig(variant="gated", width=0.5, checkpoint=str(tmp_path / "c.pt")))
    with pytest.raises(UserError, match="not found"):
        load_completer(NetworkConfig(variant="gated", width=0.25, checkpoint=str(tmp_path / "absent.pt")))


def _weight_bytes_in_file(path: Path) -> tuple[int, int]:
    """(offset, size) of the largest tensor's bytes inside the checkpoint's zip archive (stored)."""
    import zipfile

    with zipfile.ZipFile(path) as archive:
        entry = max((e for e in archive.infolist() if "/data/" in e.filename), key=lambda e: e.file_size)
        assert entry.compress_type == zipfile.ZIP_STORED
    with open(path, "rb") as raw:
        raw.seek(entry.header_offset + 26)
        name_length, extra_length = np.frombuffer(raw.read(4), "<u2")
    return entry.header_offset + 30 + int(name_length) + int(extra_length), entry.file_size


def test_flipped_bytes_inside_the_weights_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "c.pt"
    _save(path, _net("gated", 0.25))
    offset, size = _weight_bytes_in_file(path)
    damaged = bytearray(path.read_bytes())
    for position in range(offset + size // 4, offset + size // 4 + 400):
        damaged[position] ^= 0xFF
    path.write_bytes(bytes(damaged))
    # The archive still reads (torch checks no CRC): only the recorded SHA-256 finds the damage.
    assert torch.load(path, weights_only=True)["step"] == 42
    assert "do not match their recorded SHA-256" in _error(path)


def test_a_checkpoint_without_a_checksum_loads_with_a_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "c.pt"
    net = _net("gated", 0.25)
    _save(path, net)
    document = torch.load(path, weights_only=True)
    torch.save({k: v for k, v in document.items() if k != "weights_sha256"}, path)
    with caplog.at_level("WARNING", logger="scfusion"):
        loaded = load_checkpoint(path)
    assert "no weights checksum" in caplog.text
    assert all(torch.equal(loaded.network.state_dict()[n], t) for n, t in net.state_dict().items())
