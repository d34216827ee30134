"""Inference engines (scfusion_ti/completion/engines.py): every installed engine agrees with torch on
crops of the fixed held-out sub-maps, an engine that is missing or fails says why in one line, the
config names an engine or `auto`, and `scfusion speed completion` prints its table. No timings."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import get_args

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from runners.cli import app
from scfusion_ti.completion import engines
from scfusion_ti.completion.predictor import Completer, load_completer
from scfusion_ti.config import EngineName, NetworkConfig, load_config
from scfusion_ti.errors import ConfigError, UserError

SIZE = 16
PAPER_WEIGHTS = Path(__file__).resolve().parents[1] / "scfusion_ti" / "weights" / "completion_scfusion.pt"


pytestmark = pytest.mark.usefixtures("restore_torch_threads")


@pytest.fixture(scope="module")
def network():
    torch.set_num_threads(2)
    # The paper-arch weights: the engines are checked on the network with the most layer kinds, at
    # SIZE (the shipped plan2d network is built for 64-voxel-high boxes).
    return load_completer(NetworkConfig(engine="torch", checkpoint=str(PAPER_WEIGHTS))).network


@pytest.fixture(scope="module")
def held_out(network) -> tuple[list[np.ndarray], list[np.ndarray]]:
    inputs = engines.held_out_inputs(SIZE, network.in_channels)[:3]
    return inputs, engines.reference_softmaxes(network, inputs)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("engine_cache")


def _engine_params() -> list:
    # torch-compile compiles for tens of seconds; ONNX Runtime and OpenVINO export and load the network (10 s each)
    slow = {"torch-compile", "onnxruntime", "openvino"}
    return [pytest.param(name, marks=pytest.mark.slow) if name in slow else name for name in engines.ENGINES]


def test_the_registry_and_the_config_list_the_same_engines() -> None:
    assert set(engines.ENGINES) | {engines.AUTO} == set(get_args(EngineName))
    assert NetworkConfig().engine == "auto" and engines.REFERENCE in engines.ENGINES


def test_the_held_out_crops_are_fixed_and_not_degenerate() -> None:
    first, again = engines.held_out_inputs(SIZE), engines.held_out_inputs(SIZE)
    assert len(first) == 6 and all(a.shape == (2, SIZE, SIZE, SIZE) and a.dtype == np.float32 for a in first)
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    assert all(float(a[0].std()) > 0.2 for a in first)  # no constant (all-unknown) crop
    assert [a.shape for a in engines.held_out_inputs(64)] == [(2, 64, 64, 64)] * 6


@pytest.mark.parametrize("name", _engine_params())
def test_each_installed_engine_agrees_with_torch(name: str, network, held_out, cache_dir: Path) -> None:
    missing = engines.ENGINES[name].missing()
    if missing is not None:
        pytest.skip(missing)
    try:
        engine = engines.build(name, network, threads=2, cache_dir=cache_dir)
    except engines.EngineUnavailable as error:
        assert name == "torch-int8-dynamic" and "not applicable" in str(error), str(error)
        return
    inputs, references = held_out
    result = engines.agreement(engine, inputs, references)
    assert result.accepted, f"{name}: {result}"
    assert result.voxels == 3 * SIZE**3 and result.verdict() == "accepted"


def test_dynamic_int8_quantisation_is_reported_not_applicable(network) -> None:
    with pytest.raises(engines.EngineUnavailable) as caught:
        engines.build("torch-int8-dynamic", network)
    message = str(caught.value)
    assert "not applicable" in message and "Linear" in message and "\n" not in message


def test_the_verdict_applies_both_thresholds() -> None:
    assert engines.Agreement(1e-3, 0.999, 10, 1).accepted
    assert not engines.Agreement(1.1e-3, 1.0, 10, 1).accepted
    assert not engines.Agreement(0.0, 0.998, 10, 1).accepted
    verdict = engines.Agreement(2e-3, 0.5, 10, 1).verdict()
    assert verdict == "rejected: max diff 2.0e-03 > 0.001, argmax 50.000 % < 99.9 %"


def test_an_engine_that_is_not_installed_says_so_in_one_line(network, monkeypatch: pytest.MonkeyPatch) -> None:
    absent = dataclasses.replace(engines.ENGINES["onnxruntime"], packages=("no_such_module_scfusion",))
    monkeypatch.setitem(engines.ENGINES, "onnxruntime", absent)
    with pytest.raises(UserError) as caught:
        engines.build("onnxruntime", network)
    message = str(caught.value)
    assert "onnxruntime: not installed (no_such_module_scfusion missing)" in message and "\n" not in message
    assert "onnxruntime" not in engines.installed_engines()
    # auto skips what is not installed
    monkeypatch.setattr(engines, "AUTO_PREFERENCE", ("onnxruntime", "torch"))
    assert engines.resolve("auto") == "torch"


def test_an_engine_that_fails_to_build_says_why_in_one_line(network, monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(net, **_):
        raise RuntimeError("converter exploded\n  File 'x.py', line 1\ntraceback text")

    monkeypatch.setitem(engines.ENGINES, "onnxruntime", engines.EngineSpec("onnxruntime", "broken", broken))
    with pytest.raises(engines.EngineUnavailable) as caught:
        engines.build("onnxruntime", network)
    assert str(caught.value) == "onnxruntime: RuntimeError: converter exploded"
    # picked by auto, it leaves torch in its place
    monkeypatch.setattr(engines, "AUTO_PREFERENCE", ("onnxruntime", "torch"))
    assert engines.build("auto", network).name == "torch"


def test_auto_falls_back_to_torch_when_its_engine_fails_on_first_use(network, held_out,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    class FailsToExport:
        name = "onnxruntime"

        def __call__(self, x):
            raise engines.EngineUnavailable("ONNX export failed (simulated)")

    monkeypatch.setitem(engines.ENGINES, "onnxruntime",
                        engines.EngineSpec("onnxruntime", "fails on first use", lambda net, **_: FailsToExport()))
    monkeypatch.setattr(engines, "AUTO_PREFERENCE", ("onnxruntime", "torch"))
    engine = engines.build("auto", network)
    assert engine.name == "onnxruntime"
    inputs, references = held_out
    np.testing.assert_array_equal(engine(inputs[0][None]), references[0])
    assert engine.name == "torch"
    with pytest.raises(engines.EngineUnavailable, match="simulated"):  # asked for by name, it fails
        engines.build("onnxruntime", network)(inputs[0][None])


def test_an_unknown_engine_is_a_one_line_config_error() -> None:
    with pytest.raises(ConfigError) as caught:
        load_config(overrides=["network.engine=bogus"])
    message = str(caught.value)
    assert "network.engine" in message and "bogus" in message and "\n" not in message
    assert load_config(overrides=["network.engine=torch"]).network.engine == "torch"
    with pytest.raises(UserError, match="unknown engine 'bogus'"):
        engines.resolve("bogus")


def test_auto_resolves_to_an_installed_engine() -> None:
    chosen = engines.resolve("auto")
    assert chosen in engines.installed_engines() and chosen in engines.AUTO_PREFERENCE + (engines.REFERENCE,)
    assert load_completer(NetworkConfig()).engine_name == chosen


def test_a_completer_on_another_engine_gives_torchs_labels(network, held_out, cache_dir: Path) -> None:
    name = "onnxruntime" if engines.ENGINES["onnxruntime"].missing() is None else "torch-plain"
    other = Completer(network, engine=engines.build(name, network, cache_dir=cache_dir))
    reference = Completer(network)
    assert (other.engine_name, reference.engine_name) == (name, "torch")
    submap = held_out[0][1]
    ours, theirs = other.complete(submap, with_softmax=True), reference.complete(submap, with_softmax=True)
    np.testing.assert_array_equal(ours.labels, theirs.labels)
    np.testing.assert_allclose(ours.confidence, theirs.confidence, atol=engines.MAX_SOFTMAX_DIFF)
    assert ours.softmax.shape == (12, SIZE, SIZE, SIZE) and ours.softmax.dtype == np.float32


def test_engines_with_their_own_threads_take_the_callers_torch_threads(network, held_out, cache_dir: Path) -> None:
    if engines.ENGINES["onnxruntime"].missing() is not None:
        pytest.skip("onnxruntime is not installed")
    engine = engines.build("onnxruntime", network, cache_dir=cache_dir)
    torch.set_num_threads(1)
    engine(held_out[0][0][None])
    assert [threads for _, threads in engine._runners] == [1]
    pinned = engines.build("onnxruntime", network, threads=2, cache_dir=cache_dir)
    pinned(held_out[0][0][None])
    assert [threads for _, threads in pinned._runners] == [2]


def test_bench_completion_prints_the_engine_table() -> None:
    result = CliRunner().invoke(app, ["speed", "completion", "--size", "64", "--repeats", "1", "--warmup", "0",
                                      "--threads", "1", "--engine", "torch-plain", "--engine", "torch-int8-dynamic"])
    assert result.exit_code == 0, f"{result.output}\n{result.exception!r}"
    rows = [line for line in result.output.splitlines() if line.startswith("| ")]
    assert rows[0].startswith("| engine | median ms") and len(rows) == 4  # header, torch, torch-plain, int8
    assert rows[1].startswith("| torch | ") and "| 1.00 |" in rows[1] and rows[1].endswith("| accepted |")
    assert rows[2].startswith("| torch-plain | ") and rows[2].endswith("| accepted |")
    assert "not applicable" in rows[3]
    assert "fastest accepted engine: " in result.output and "not judged" in result.output


def test_bench_completion_refuses_an_unknown_engine() -> None:
    result = CliRunner().invoke(app, ["speed", "completion", "--engine", "bogus"])
    assert isinstance(result.exception, UserError) and "unknown engine 'bogus'" in str(result.exception)


def test_an_engine_the_benchmark_rejected_warns_when_asked_for(network, monkeypatch: pytest.MonkeyPatch,
                                                                caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setitem(engines.REJECTED, "torch-plain", "simulated: max diff 2e-3")
    with caplog.at_level("WARNING", logger=engines.__name__):
        assert engines.build("torch-plain", network).name == "torch-plain"
    assert "torch-plain was not accepted: simulated" in caplog.text
    assert not set(engines.REJECTED) & set(engines.AUTO_PREFERENCE)
