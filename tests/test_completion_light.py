"""The CPU-sized completion networks (completion/light.py): contracts, cost, folding, checkpoints,
and that they can learn."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from scfusion_ti.completion.checkpoint import load_checkpoint, save_checkpoint
from scfusion_ti.completion.layers import set_fast_inference
from scfusion_ti.completion.light import (
    LIGHT_ARCHS,
    PlanUNet2D,
    UNet3DLite,
    depth_to_space3d,
    fold_batch_norms,
    space_to_depth3d,
    widen,
)
from scfusion_ti.completion.network import ARCHS, build_network
from scfusion_ti.completion.predictor import Completer, load_completer
from scfusion_ti.completion.synthetic import blocky_submaps
from scfusion_ti.completion.train import TrainOptions
from scfusion_ti.completion.trainer import Trainer
from scfusion_ti.config import NetworkConfig
from scfusion_ti.errors import UserError
from scfusion_ti.evaluation.metrics import confusion_matrix, mean_iou
from scfusion_ti.labels import NUM_CLASSES

MAX_GFLOP_PER_BOX = 5.0  # the CPU-network issue's bound per 64^3 box


@pytest.fixture
def one_thread() -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def small(arch: str, side: int = 16) -> torch.nn.Module:
    torch.manual_seed(0)
    return build_network(arch, "gated", 0.5, **({"height": side} if arch == "plan2d" else {}))


def _randomise_norms(network: torch.nn.Module) -> None:
    generator = torch.Generator().manual_seed(1)
    for module in network.modules():
        if isinstance(module, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
            n = module.num_features
            module.running_mean.copy_(torch.randn(n, generator=generator) * 0.3)
            module.running_var.copy_(torch.rand(n, generator=generator) + 0.5)
            module.weight.data.copy_(torch.rand(n, generator=generator) + 0.5)
            module.bias.data.copy_(torch.randn(n, generator=generator) * 0.1)


def test_registry_names_every_arch() -> None:
    assert set(ARCHS) == {"scfusion", *LIGHT_ARCHS} == {"scfusion", "unet3d", "plan2d"}


@pytest.mark.parametrize("arch", sorted(LIGHT_ARCHS))
def test_softmax_out_of_the_input_size(arch: str) -> None:
    net = small(arch).eval()
    x = torch.from_numpy(np.stack([blocky_submaps(1, 16, seed=s).network_input(0) for s in (0, 1)]))
    with torch.no_grad():
        out = net(x)
    assert out.shape == (2, NUM_CLASSES, 16, 16, 16)
    assert torch.allclose(out.sum(dim=1), torch.ones(2, 16, 16, 16), atol=1e-5)
    assert (out >= 0).all()


@pytest.mark.parametrize("arch", sorted(LIGHT_ARCHS))
def test_at_most_five_gflop_per_64_box(arch: str) -> None:
    net = build_network(arch).eval()  # the arch's default width, as trained
    counter = FlopCounterMode(display=False)
    with counter:
        net(torch.zeros(1, 2, 64, 64, 64))
    gflop = counter.get_total_flops() / 1e9
    assert 0.5 < gflop <= MAX_GFLOP_PER_BOX, f"{arch}: {gflop:.2f} GFLOP per box"


def test_space_to_depth_against_a_loop() -> None:
    x = torch.arange(2 * 4 * 6 * 2, dtype=torch.float32).reshape(1, 2, 4, 6, 2)
    y = space_to_depth3d(x)
    assert y.shape == (1, 16, 2, 3, 1)
    for c in range(2):
        for a in range(2):
            for b in range(2):
                for d in range(2):
                    channel = c * 8 + a * 4 + b * 2 + d
                    for i in range(2):
                        for j in range(3):
                            assert y[0, channel, i, j, 0] == x[0, c, 2 * i + a, 2 * j + b, d]
    assert torch.equal(depth_to_space3d(y), x)


@pytest.mark.parametrize("arch", sorted(LIGHT_ARCHS))
def test_folded_norms_compute_the_eval_network(arch: str, one_thread: None) -> None:
    net = small(arch).eval()
    _randomise_norms(net)
    x = torch.from_numpy(blocky_submaps(1, 16, seed=2).network_input(0))[None]
    folded = fold_batch_norms(copy.deepcopy(net))
    with torch.no_grad():
        assert torch.allclose(folded(x), net(x), atol=1e-5)
    assert not any(isinstance(m, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)) for m in folded.modules())


@pytest.mark.parametrize("arch", sorted(LIGHT_ARCHS))
def test_fast_inference_path_equals_the_plain_modules(arch: str, one_thread: None) -> None:
    net = small(arch).eval()
    _randomise_norms(net)
    x = torch.from_numpy(blocky_submaps(1, 16, seed=4).network_input(0))[None]
    with torch.inference_mode():
        fast = net(x)
        set_fast_inference(False)
        try:
            plain = net(x)
        finally:
            set_fast_inference(True)
    assert torch.allclose(fast, plain, atol=1e-5)


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ValueError, match="multiple of 8"):
        UNet3DLite(0.5)(torch.zeros(1, 2, 12, 16, 16))
    with pytest.raises(ValueError, match="height 16"):
        PlanUNet2D(0.5, height=16)(torch.zeros(1, 2, 16, 32, 16))
    with pytest.raises(ValueError, match="input"):
        UNet3DLite(0.5)(torch.zeros(1, 1, 16, 16, 16))
    with pytest.raises(ValueError, match="variant 'gated'"):
        build_network("unet3d", "base")
    with pytest.raises(ValueError, match="unknown network arch"):
        build_network("resnet")


@pytest.mark.parametrize("arch", sorted(LIGHT_ARCHS))
def test_checkpoint_records_and_restores_the_arch(arch: str, tmp_path: Path, one_thread: None) -> None:
    net = small(arch).eval()
    _randomise_norms(net)
    path = tmp_path / "light.pt"
    save_checkpoint(path, net, config={}, data_sha256="ab" * 32, step=3)
    loaded = load_checkpoint(path)
    assert (loaded.info.arch, loaded.info.width) == (arch, 0.5)
    assert type(loaded.network) is type(net)
    assert loaded.network.arch_options == net.arch_options
    x = np.ascontiguousarray(blocky_submaps(1, 16, seed=5).network_input(0))
    assert np.array_equal(Completer(loaded.network).complete(x).labels, Completer(net).complete(x).labels)
    other = "plan2d" if arch == "unet3d" else "unet3d"
    with pytest.raises(UserError, match=f"arch '{arch}', '{other}' was asked for"):
        load_checkpoint(path, arch=other)
    with pytest.raises(UserError, match="arch"):
        load_completer(NetworkConfig(checkpoint=str(path), arch=other))


def test_checkpoints_without_an_arch_are_the_papers(tmp_path: Path) -> None:
    net = build_network("scfusion", "gated", 0.125)
    path = tmp_path / "old.pt"
    save_checkpoint(path, net, config={}, data_sha256="cd" * 32, step=1)
    document = torch.load(path, weights_only=True)
    del document["arch"], document["arch_options"]  # as written before archs existed
    torch.save(document, path)
    loaded = load_checkpoint(path)
    assert loaded.info.arch == "scfusion" and type(loaded.network).__name__ == "CompletionNet"


def test_train_options_resolve_the_arch_width_and_schedule() -> None:
    assert TrainOptions().arch == "plan2d" and TrainOptions().width == 1.0  # the shipped network's arch
    assert TrainOptions(arch="scfusion").width == 0.375
    assert TrainOptions(arch="unet3d").width == 1.0
    with pytest.raises(UserError, match="--arch"):
        TrainOptions(arch="unet3d", variant="full")
    with pytest.raises(UserError, match="--arch: unknown"):
        TrainOptions(arch="resnet")
    schedule = TrainOptions(arch="plan2d", lr=2e-3, cosine_steps=100)
    assert schedule.learning_rate(0) == pytest.approx(2e-3)
    assert schedule.learning_rate(50) == pytest.approx(1e-3)
    assert schedule.learning_rate(100) == pytest.approx(0.0, abs=1e-12)
    assert schedule.learning_rate(150) == pytest.approx(0.0, abs=1e-12)
    assert TrainOptions(lr=2e-3).learning_rate(10_000) == 2e-3


@pytest.mark.parametrize("arch", sorted(LIGHT_ARCHS))
@pytest.mark.slow
def test_light_network_memorises_two_submaps(arch: str, one_thread: None) -> None:
    data = blocky_submaps(2, 16, seed=3)
    inputs = np.stack([data.network_input(i) for i in range(2)])
    target = data.target.astype(np.int64)
    options = {"height": 16} if arch == "plan2d" else {}  # plan2d's shape holds the boxes' height
    trainer = Trainer("gated", 0.5, lr=3e-3, betas=(0.9, 0.999), seed=0, arch=arch, arch_options=options)
    first = trainer.step([(inputs, target)])
    # The thin classes come last: at 80-120 steps the NLL is low but some are still wrong (mean IoU
    # 0.47-0.67); by 160 steps both archs hold them (>= 0.97), 200 leaves a margin.
    for _ in range(199):
        last = trainer.step([(inputs, target)])
    completer = Completer(trainer.generator)
    confusion = sum(confusion_matrix(target[i], completer.complete(inputs[i]).labels) for i in range(2))
    assert last.nll < 0.2 * first.nll
    assert mean_iou(confusion) >= 0.9, f"{arch}: mean IoU {mean_iou(confusion):.3f}"


@pytest.mark.parametrize("arch", sorted(LIGHT_ARCHS))
def test_a_widened_network_computes_what_the_narrow_one_computes(arch: str, one_thread: None) -> None:
    narrow = small(arch)
    _randomise_norms(narrow)
    wide = widen(narrow, 0.8, seed=3)
    assert wide.width == 0.8 and sum(p.numel() for p in wide.parameters()) > 2 * sum(
        p.numel() for p in narrow.parameters())
    x = torch.from_numpy(np.stack([blocky_submaps(1, 16, seed=s).network_input(0) for s in (5, 6)]))
    for train_mode in (False, True):  # running statistics, and the batch's own statistics
        narrow.train(train_mode)
        wide.train(train_mode)
        with torch.no_grad():
            assert torch.allclose(wide.logits(x), narrow.logits(x), atol=1e-4), f"train mode {train_mode}"


def test_the_copies_of_a_widened_channel_part_in_training(one_thread: None) -> None:
    # Each copy's incoming weights start equal to its original's; only unequal shares in the layers
    # that read them make their gradients differ (Adam's step ignores a common scale).
    wide = widen(small("plan2d"), 0.8, seed=3)
    stem = wide.stem[0].weight  # out channels 24 -> 38 at width 0.5 -> 0.8
    old = 24
    copies = [(j, i) for j in range(old, stem.shape[0]) for i in range(old) if torch.equal(stem[j], stem[i])]
    assert len(copies) == stem.shape[0] - old  # every new channel is a copy of one old channel
    optimiser = torch.optim.Adam(wide.parameters(), lr=1e-3)
    x = torch.from_numpy(np.stack([blocky_submaps(1, 16, seed=s).network_input(0) for s in (5, 6)]))
    target = torch.from_numpy(np.stack([blocky_submaps(1, 16, seed=s).target[0] for s in (5, 6)]).astype(np.int64))
    for _ in range(3):  # Adam's first step is lr * sign(gradient): equal for many copies whatever the shares
        optimiser.zero_grad()
        torch.nn.functional.cross_entropy(wide.logits(x), target).backward()
        optimiser.step()
    assert all(not torch.allclose(stem[j], stem[i], atol=1e-6) for j, i in copies)


def test_widen_refuses_to_narrow() -> None:
    with pytest.raises(ValueError, match="widen makes networks wider"):
        widen(small("unet3d"), 0.25)


def test_a_loaded_light_checkpoint_runs_folded_and_labels_as_the_trained_network(tmp_path: Path,
                                                                                 one_thread: None) -> None:
    net = small("unet3d").eval()
    path = tmp_path / "net.pt"
    save_checkpoint(path, net, config={}, data_sha256="", step=1)
    completer = Completer.from_checkpoint(path)
    norms = [m for m in completer.network.modules() if isinstance(m, torch.nn.BatchNorm3d)]
    assert norms == []  # folded into the convolutions
    x = blocky_submaps(1, 16, seed=4).network_input(0)
    with torch.no_grad():
        expected = net(torch.from_numpy(x)[None])[0].numpy()
    assert np.abs(completer.complete(x, with_softmax=True).softmax - expected).max() < 1e-4


def test_bench_completion_prints_the_arch_table_with_counted_flops() -> None:
    from typer.testing import CliRunner

    from runners.cli import app
    from scfusion_ti.bench.completion import archs_to_time

    result = CliRunner().invoke(app, ["speed", "completion", "--archs", "--size", "16", "--repeats", "1",
                                      "--warmup", "0", "--threads", "1"])
    assert result.exit_code == 0, f"{result.output}\n{result.exception!r}"
    rows = [line.split("|")[1:-1] for line in result.output.splitlines() if line.startswith("| ")]
    rows = [r for r in rows if r[0].strip() in ARCHS]
    assert [r[0].strip() for r in rows] == list(ARCHS)  # the paper's arch first: the reference
    assert rows[0][-1].strip() == "1.00 x"
    counted = {}
    for arch in ARCHS:
        counter = FlopCounterMode(display=False)
        net = build_network(arch, "gated", None, **({"height": 16} if arch == "plan2d" else {}))
        with counter:
            net(torch.zeros(1, 2, 16, 16, 16))
        counted[arch] = counter.get_total_flops() / 1e9
    for row in rows:
        assert float(row[2]) == pytest.approx(counted[row[0].strip()], abs=0.006)
    assert result.output.count("not judged at this size") == len(ARCHS) - 1
    with pytest.raises(UserError, match="unknown arch 'bogus'"):
        archs_to_time(["bogus"])
    for bad in ("plan2d:wide", "plan2d:0", "plan2d:9"):
        with pytest.raises(UserError, match="the width must be a number"):
            archs_to_time([bad])


def test_bench_completion_times_an_arch_at_a_given_width() -> None:
    from typer.testing import CliRunner

    from runners.cli import app

    result = CliRunner().invoke(app, ["speed", "completion", "--arch", "plan2d", "--arch", "plan2d:1.4", "--size", "16",
                                      "--repeats", "1", "--warmup", "0", "--threads", "1"])
    assert result.exit_code == 0, f"{result.output}\n{result.exception!r}"
    rows = [line.split("|")[1:-1] for line in result.output.splitlines() if line.startswith("| plan2d")]
    assert [(r[1].strip(), int(r[3].replace(",", ""))) for r in rows] == [
        (str(w), sum(p.numel() for p in fold_batch_norms(build_network("plan2d", "gated", float(w), height=16).eval())
                     .parameters()))
        for w in (1, 1.4)]
