"""`scfusion speed blocks`: the blocks' FLOP and parameter counts against hand computations, the
space-to-depth index mapping on a hand example and its inverse, batch-norm folding against the unfolded
convolution + batch norm in eval mode, the settings' checks, the reference row's ratios, and the command
end to end on tiny sizes (its table, its JSON, a bad block as a one-line error). No timings are judged."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from runners.cli import app
from scfusion_ti.bench import blocks as bb
from scfusion_ti.errors import UserError

REPO_ROOT = Path(__file__).resolve().parents[1]
S, C = 8, 4  # tiny: every block builds and runs in milliseconds


def _flops(name: str, size: int = S, channels: int = C) -> int:
    torch.manual_seed(0)
    return bb.forward_flops(bb.build_block(name, size, channels))


def _parameters(name: str, size: int = S, channels: int = C) -> int:
    return bb.count_parameters(bb.build_block(name, size, channels).module)


# ---- counts against hand computations (FlopCounterMode: 2 FLOPs per multiply-add, bias not counted) ---------


@pytest.mark.slow
def test_dense3_flops_are_two_per_multiply_add_of_the_hand_count() -> None:
    macs = C * C * 27 * S ** 3  # every output voxel and channel: C inputs x 27 taps
    assert _flops("dense3") == 2 * macs == 442_368
    assert _flops("dense3", 4, 2) == 2 * (2 * 2 * 27 * 4 ** 3)
    assert _parameters("dense3") == C * C * 27


def test_ddr_1d_is_nine_27ths_of_dense3() -> None:
    assert _flops("ddr-1d") == 2 * 3 * (C * C * 3 * S ** 3) == _flops("dense3") * 9 // 27
    assert _parameters("ddr-1d") == 3 * C * C * 3


def test_other_blocks_flops_and_parameters_by_hand() -> None:
    half = S // 2
    # depthwise: one input channel per output, 27 taps; pointwise: C x C at every voxel
    assert _flops("dw3-pw1") == 2 * (C * 27 * S ** 3 + C * C * S ** 3)
    assert _parameters("dw3-pw1") == C * 27 + C * C
    # the floor plan: 2S input channels, 3x3 at S^2
    assert _flops("plan2d-stem") == 2 * (2 * S * C * 9 * S ** 2)
    assert _flops("plan2d-conv3") == 2 * (C * C * 9 * S ** 2)
    # space-to-depth: 16 channels at (S/2)^3 into a 3^3 convolution to C
    assert _flops("s2d-stem") == 2 * (16 * C * 27 * half ** 3)
    assert _parameters("s2d-stem") == 16 * C * 27
    # k2 s2 transposed: every input voxel feeds 8 outputs with C x C weights
    assert _flops("convT-up") == 2 * (C * C * 8 * half ** 3) == 2 * C * C * S ** 3
    # nearest upsampling costs no FLOPs; the convolution runs at S^3
    assert _flops("nearest-up-conv3") == _flops("dense3")
    # norms add no convolution FLOPs; their affine parameters (2C) or the folded bias (C) do add parameters
    for name in ("conv3-instnorm", "conv3-groupnorm", "conv3-bn-train", "conv3-bn-folded"):
        assert _flops(name) == _flops("dense3"), name
    assert _parameters("conv3-instnorm") == C * C * 27
    assert _parameters("conv3-groupnorm") == _parameters("conv3-bn-train") == C * C * 27 + 2 * C
    assert _parameters("conv3-bn-folded") == C * C * 27 + C


@pytest.mark.parametrize("name", list(bb.BLOCKS))
def test_every_block_gives_its_described_output(name: str) -> None:
    block = bb.build_block(name, S, C)
    x = block.input(2, torch.Generator().manual_seed(0))
    with torch.no_grad():
        y = block.module(x)
    side = S // 2 if name == "s2d-stem" else S  # s2d-stem's S is its input's side
    expected = (2, C, side, side) if name.startswith("plan2d") else (2, C, side, side, side)
    assert tuple(y.shape) == expected and torch.isfinite(y).all()


def test_group_count() -> None:
    assert [bb.group_count(c) for c in (1, 4, 6, 8, 12, 16, 64)] == [1, 4, 6, 8, 6, 8, 8]


# ---- space to depth ---------------------------------------------------------------------------------


def test_space_to_depth_matches_the_documented_mapping_on_a_hand_example() -> None:
    # two channels of a 4^3 grid; value = 100 * channel + 16 x + 4 y + z
    x = torch.arange(2 * 64, dtype=torch.float32).reshape(1, 2, 4, 4, 4)
    x = x + 36 * torch.arange(2).reshape(1, 2, 1, 1, 1)  # channel 1 starts at 100
    y = bb.space_to_depth(x)
    assert tuple(y.shape) == (1, 16, 2, 2, 2)
    # channel c*8 + a*4 + b*2 + d at (i, j, k) is input channel c at (2i + a, 2j + b, 2k + d)
    assert y[0, 5, 1, 0, 1] == 16 * 3 + 4 * 0 + 3  # c 0, (a, b, d) = (1, 0, 1): input (3, 0, 3)
    assert y[0, 8 + 6, 0, 1, 1] == 100 + 16 * 1 + 4 * 3 + 2  # c 1, (1, 1, 0): input (1, 3, 2)
    assert y[0, 0, 0, 0, 0] == 0 and y[0, 15, 1, 1, 1] == 100 + 63
    for c in range(2):
        for a in range(2):
            for b in range(2):
                for d in range(2):
                    assert torch.equal(y[0, c * 8 + a * 4 + b * 2 + d], x[0, c, a::2, b::2, d::2])


def test_depth_to_space_inverts_space_to_depth() -> None:
    x = torch.randn(2, 3, 6, 4, 8, generator=torch.Generator().manual_seed(1))
    assert torch.equal(bb.depth_to_space(bb.space_to_depth(x)), x)
    z = torch.randn(2, 24, 3, 2, 4, generator=torch.Generator().manual_seed(2))
    assert torch.equal(bb.space_to_depth(bb.depth_to_space(z)), z)


# ---- batch-norm folding -------------------------------------------------------------------------------


@pytest.mark.parametrize(("bias", "affine"), [(False, True), (True, True), (True, False)])
def test_folded_batch_norm_matches_the_convolution_and_batch_norm_in_eval_mode(bias: bool, affine: bool) -> None:
    torch.manual_seed(3)
    conv = torch.nn.Conv3d(3, 5, 3, padding=1, bias=bias)
    norm = torch.nn.BatchNorm3d(5, affine=affine, eps=1e-3)
    with torch.no_grad():  # statistics and affine parameters far from the identity
        norm.running_mean.copy_(torch.randn(5))
        norm.running_var.copy_(torch.rand(5) * 3 + 0.1)
        if affine:
            norm.weight.copy_(torch.randn(5))
            norm.bias.copy_(torch.randn(5))
    norm.eval()
    folded = bb.fold_batch_norm(conv, norm)
    x = torch.randn(2, 3, 6, 6, 6)
    with torch.no_grad():
        expected = norm(conv(x))
        got = folded(x)
    assert folded.bias is not None and tuple(folded.weight.shape) == tuple(conv.weight.shape)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    with torch.enable_grad():  # the autograd path (F.conv3d) computes the same
        torch.testing.assert_close(folded(x).detach(), expected, rtol=1e-5, atol=1e-5)


# ---- settings -------------------------------------------------------------------------------------------


def _settings(**changes):
    settings = dict(sizes=None, channels=None, batch=1, train_batch=2, threads=2, repeats=5, warmup=1, blocks=None)
    settings.update(changes)
    return bb.check_settings(**settings)


def test_check_settings_defaults_and_overrides() -> None:
    assert _settings() == [(64, 16), (32, 16), (16, 32), (8, 64)]
    assert _settings(sizes=[16, 8, 16]) == [(16, 32), (8, 64)]
    assert _settings(sizes=[4, 12], channels=3, warmup=0, blocks=["ddr-1d"]) == [(4, 3), (12, 3)]


@pytest.mark.parametrize(("changes", "words"), [
    ({"threads": 0}, "--threads"), ({"repeats": 0}, "--repeats"), ({"warmup": -1}, "--warmup"),
    ({"batch": 0}, "--batch"), ({"train_batch": 0}, "--train-batch"), ({"channels": 0}, "--channels"),
    ({"blocks": ["ddr-1d", "bogus"]}, "unknown block 'bogus'"), ({"sizes": [5]}, "--size"),
    ({"sizes": [2], "channels": 4}, "--size"), ({"sizes": [12]}, "no default channel count"),
])
def test_check_settings_refuses_bad_values(changes: dict, words: str) -> None:
    with pytest.raises(UserError) as caught:
        _settings(**changes)
    assert words in str(caught.value) and "\n" not in str(caught.value)


def test_blocks_to_time_puts_the_reference_first_in_the_table_order() -> None:
    assert bb.blocks_to_time(None) == list(bb.BLOCKS)
    assert bb.blocks_to_time(["convT-up", "ddr-1d", "convT-up"]) == ["dense3", "ddr-1d", "convT-up"]
    assert bb.blocks_to_time(["dense3"]) == ["dense3"]


# ---- timing and the command ----------------------------------------------------------------------------


def test_the_reference_rows_ratios_are_one() -> None:
    rows = list(bb.time_blocks(["dense3", "ddr-1d", "s2d-stem"], [(4, 2), (6, 3)], batch=1, train_batch=2,
                               repeats=1, warmup=0))
    assert [(r.block, r.size, r.channels) for r in rows] == [
        ("dense3", 4, 2), ("ddr-1d", 4, 2), ("s2d-stem", 4, 2), ("dense3", 6, 3), ("ddr-1d", 6, 3), ("s2d-stem", 6, 3)]
    for row in rows:
        assert row.forward_ms > 0 and row.train_ms > 0
        assert row.forward_min_ms <= row.forward_ms and row.train_min_ms <= row.train_ms
    for reference in (rows[0], rows[3]):
        assert reference.forward_ratio == 1.0 and reference.train_ratio == 1.0
    assert rows[1].forward_ratio == pytest.approx(rows[1].forward_ms / rows[0].forward_ms)
    assert rows[4].train_ratio == pytest.approx(rows[4].train_ms / rows[3].train_ms)
    assert rows[0].flops == 2 * 2 * 2 * 27 * 4 ** 3 and rows[0].as_dict()["flops"] == rows[0].flops
    assert rows[0].gflops_per_s(2) == pytest.approx(2 * rows[0].flops / (rows[0].forward_ms * 1e6))


def _table(output: str) -> list[list[str]]:
    return [[cell.strip() for cell in line.strip("|").split("|")] for line in output.splitlines()
            if line.startswith("| ")]


def test_bench_blocks_prints_every_block(restore_torch_threads: None, tmp_path: Path) -> None:
    out = tmp_path / "blocks.json"
    result = CliRunner().invoke(app, ["speed", "blocks", "--size", "4", "--channels", "2", "--repeats", "1",
                                      "--warmup", "0", "--threads", "1", "--json", str(out)])
    assert result.exit_code == 0, f"{result.output}\n{result.exception!r}"
    first = result.output.splitlines()[0]
    assert f"torch {torch.__version__}" in first and "1 thread(s)" in first and "oneDNN" in first
    header, *rows = _table(result.output)
    assert header[0] == "block" and "fwd ms (batch 1)" in header
    assert result.output.splitlines()[2] == "|---|---|---|---|---|---|---|---|---|---|"
    assert [row[0] for row in rows] == list(bb.BLOCKS)
    assert all(row[1:3] == ["4", "2"] and len(row) == len(header) for row in rows)
    assert rows[0][-2:] == ["1.00", "1.00"]
    document = json.loads(out.read_text())
    assert [row["block"] for row in document["rows"]] == list(bb.BLOCKS)
    assert document["threads"] == 1 and document["train_batch"] == 2 and document["rows"][0]["forward_ratio"] == 1.0


def test_bench_blocks_times_the_requested_blocks_at_every_size(restore_torch_threads: None) -> None:
    result = CliRunner().invoke(app, ["speed", "blocks", "--size", "4", "--size", "6", "--channels", "3",
                                      "--block", "conv3-bn-folded", "--block", "ddr-1d", "--repeats", "1",
                                      "--warmup", "0", "--threads", "1", "--batch", "2", "--train-batch", "1",
                                      "--channels-last"])
    assert result.exit_code == 0, f"{result.output}\n{result.exception!r}"
    header, *rows = _table(result.output)
    assert "fwd ms (batch 2)" in header and "channels-last" in result.output.splitlines()[0]
    assert [(row[0], row[1]) for row in rows] == [("dense3", "4"), ("ddr-1d", "4"), ("conv3-bn-folded", "4"),
                                                  ("dense3", "6"), ("ddr-1d", "6"), ("conv3-bn-folded", "6")]
    assert rows[0][4] == f"{3 * 3 * 27:,}"  # parameters of dense3 at C = 3


def test_an_unknown_block_is_a_one_line_error() -> None:
    result = CliRunner().invoke(app, ["speed", "blocks", "--block", "bogus"])
    assert result.exit_code != 0
    assert isinstance(result.exception, UserError) and "unknown block 'bogus'" in str(result.exception)
    # the console script: exit status 2, one line on stderr, no traceback
    done = subprocess.run([sys.executable, "-m", "runners.cli", "speed", "blocks", "--block", "bogus"],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.startswith("error: speed blocks: unknown block 'bogus'") and done.stderr.count("\n") == 1


def test_a_missing_json_folder_is_a_one_line_error(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["speed", "blocks", "--size", "8", "--json", str(tmp_path / "no" / "x.json")])
    assert isinstance(result.exception, UserError) and "--json folder" in str(result.exception)
