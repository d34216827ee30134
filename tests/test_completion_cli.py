"""`scfusion train` and `scfusion eval-submaps` end to end on tiny synthetic shard folders."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from runners.cli import app
from scfusion_ti.completion.checkpoint import load_checkpoint
from scfusion_ti.completion.synthetic import write_synthetic_dataset
from scfusion_ti.errors import UserError

# The paper's arch (its variants and discriminator are what most of these tests exercise); the default is plan2d.
TINY = ["--width", "0.25", "--crop", "16", "--batch-size", "2", "--accumulation", "2", "--threads", "1", "--arch", "scfusion"]


pytestmark = pytest.mark.usefixtures("restore_torch_threads")


@pytest.fixture(scope="module")
def data16(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("data16")
    write_synthetic_dataset(folder, {"train": 6, "val": 2, "test": 3}, size=16, seed=1)
    return folder


def _invoke(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


def _ok(*args: str) -> None:
    result = _invoke(*args)
    assert result.exit_code == 0, f"{result.output}\n{result.exception!r}"


def _rows(run: Path) -> list[dict[str, str]]:
    with open(run / "train_log.csv", newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.mark.slow
def test_train_then_eval_submaps(data16: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    _ok("train", data16, "--out", run, "--variant", "gated", "--steps", "3", "--val-every", "2", *TINY)
    rows = _rows(run)
    assert [r["step"] for r in rows] == ["1", "2", "3"]
    assert rows[0]["val_miou"] == "" and rows[1]["val_miou"] != "" and rows[2]["val_miou"] != ""
    assert all(float(r["nll"]) > 0 for r in rows) and rows[0]["gan_generator"] == ""
    assert (run / "training_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    best = load_checkpoint(run / "best.pt", variant="gated", width=0.25)
    assert best.info.dtype == "float16" and best.training is None and best.info.step in (2, 3)
    last = load_checkpoint(run / "last.pt")
    assert last.info.step == 3 and last.training is not None and last.info.train_options["crop"] == 16
    assert best.info.config["network"]["variant"] == "gated"

    _ok("eval-submaps", run / "best.pt", data16, "--out", run, "--threads", "1")
    result = json.loads((run / "submap_eval.json").read_text())
    confusion = {region: np.array(m) for region, m in result["confusion"].items()}
    np.testing.assert_array_equal(confusion["all"], confusion["observed"] + confusion["unknown"])
    assert confusion["all"].sum() == 3 * 16**3 and result["submaps"] == 3
    # The reported mean IoU, recomputed by brute force from the reported matrix.
    matrix = confusion["all"]
    ious = [matrix[c, c] / (matrix[c].sum() + matrix[:, c].sum() - matrix[c, c])
            for c in range(1, 12) if matrix[c].sum() > 0]
    assert result["regions"]["all"]["mean_iou"] == pytest.approx(np.mean(ious))
    table = result["regions"]["unknown"]["table"]
    assert list(table) == ["IoU", "Precision", "Recall"] and list(table["IoU"])[-1] == "Mean"
    occupied_truth, occupied_pred = matrix[1:].sum(), matrix[:, 1:].sum()
    assert 0 <= result["geometric_unknown"]["IoU"] <= 1 and occupied_truth > 0 and occupied_pred >= 0
    markdown = (run / "submap_eval.md").read_text()
    assert "| Metric | Ceiling | Floor |" in markdown and "Unknown voxels" in markdown


@pytest.mark.slow
def test_resume_continues_as_one_uninterrupted_run(data16: Path, tmp_path: Path) -> None:
    split, whole = tmp_path / "split", tmp_path / "whole"
    common = ["--variant", "gated", "--val-every", "2", "--seed", "4", *TINY]
    _ok("train", data16, "--out", split, "--steps", "2", *common)
    with open(split / "train_log.csv", "a") as log:  # a sitting killed after logging step 3
        log.write("3,99.0,9.0,9.0,,,\n")
    # Validation settings may change between sittings; they do not change what is trained.
    _ok("train", data16, "--out", split, "--steps", "4", "--resume", "--threads", "1", "--val-every", "1")
    _ok("train", data16, "--out", whole, "--steps", "4", *common)
    assert [r["step"] for r in _rows(split)] == ["1", "2", "3", "4"]
    assert _rows(split)[2]["val_miou"] != "" and _rows(whole)[2]["val_miou"] == ""
    assert float(_rows(split)[3]["wall_s"]) >= float(_rows(split)[1]["wall_s"])
    a, b = load_checkpoint(split / "last.pt"), load_checkpoint(whole / "last.pt")
    assert a.info.step == b.info.step == 4
    for name, tensor in b.network.state_dict().items():
        torch.testing.assert_close(a.network.state_dict()[name], tensor, atol=1e-6, rtol=1e-5)
    for (ra, rb) in zip(_rows(split), _rows(whole)):
        assert float(ra["nll"]) == pytest.approx(float(rb["nll"]), rel=1e-4)


def test_full_variant_trains_its_discriminator(tmp_path: Path) -> None:
    data = tmp_path / "data32"
    write_synthetic_dataset(data, {"train": 2, "val": 1, "test": 1}, size=32, seed=2)
    run = tmp_path / "full"
    _ok("train", data, "--out", run, "--arch", "scfusion", "--variant", "full", "--width", "0.125", "--crop", "24", "--steps", "2",
        "--batch-size", "1", "--accumulation", "2", "--threads", "1")
    rows = _rows(run)
    assert all(r["gan_generator"] and r["gan_discriminator"] for r in rows)
    last = load_checkpoint(run / "last.pt", variant="full")
    assert "discriminator" in last.training["trainer"]


@pytest.mark.slow
def test_user_mistakes_are_one_line_errors(data16: Path, tmp_path: Path) -> None:
    def error(*args: str) -> str:
        result = _invoke(*args)
        assert isinstance(result.exception, UserError), result.output
        return str(result.exception)

    run = tmp_path / "run"
    assert "nothing to resume" in error("train", data16, "--out", run, "--steps", "1", "--resume")
    assert "needs at least 24" in error("train", data16, "--out", run, "--arch", "scfusion", "--variant", "full", "--crop", "16",
                                        "--steps", "1")
    assert "give a budget" in error("train", data16, "--out", run, "--variant", "gated")
    assert "data folder not found" in error("train", tmp_path / "absent", "--out", run, "--steps", "1")
    assert "exceed the sub-maps' side 16" in error("train", data16, "--out", run, "--variant", "gated",
                                                    "--crop", "32", "--steps", "1")
    _ok("train", data16, "--out", run, "--variant", "gated", "--steps", "1", *TINY)
    assert "already holds a training run" in error("train", data16, "--out", run, "--steps", "1")
    other = tmp_path / "other"
    write_synthetic_dataset(other, {"train": 2, "val": 1, "test": 1}, size=16, seed=9)
    assert "manifest SHA-256 differs" in error("train", other, "--out", run, "--steps", "2", "--resume")
    assert "differs from the resumed run's" in error("train", data16, "--out", run, "--steps", "2", "--resume",
                                                     "--crop", "8")
    assert "no split 'dev'" in error("eval-submaps", run / "best.pt", data16, "--split", "dev")
    (tmp_path / "broken.pt").write_bytes(b"not a checkpoint")
    # Through the real console entry point: exit status 2 and one line on stderr, no traceback.
    done = subprocess.run([sys.executable, "-m", "runners.cli", "eval-submaps", str(tmp_path / "broken.pt"),
                           str(data16)], capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 2
    assert done.stderr.strip().count("\n") == 0 and "not a readable checkpoint" in done.stderr


def test_train_defaults_to_the_shipped_networks_arch(data16: Path, tmp_path: Path) -> None:
    _ok("train", data16, "--out", tmp_path / "default", "--steps", "1", *TINY[:-2])  # TINY less its --arch
    info = load_checkpoint(tmp_path / "default" / "last.pt").info
    assert (info.arch, info.width, info.arch_options) == ("plan2d", 0.25, {"height": 16})


def test_init_widens_a_narrower_light_checkpoint(data16: Path, tmp_path: Path) -> None:
    from scfusion_ti.completion.train import _Run

    first = tmp_path / "narrow"
    _ok("train", data16, "--out", first, "--steps", "1", *TINY, "--arch", "unet3d")
    narrow = load_checkpoint(first / "last.pt").network
    (tmp_path / "wide").mkdir()
    run = _Run(data16, tmp_path / "wide", {"arch": "unet3d", "width": 0.5, "crop": 16, "init": str(first / "last.pt")},
               {}, False)
    wide = run.trainer.generator.eval()
    assert wide.width == 0.5 and wide.stem[0].out_channels == 2 * narrow.stem[0].out_channels
    x = torch.rand(1, 2, 16, 16, 16, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        assert torch.allclose(wide.logits(x), narrow.logits(x), atol=1e-4)
    result = _invoke("train", data16, "--steps", "1", "--out", tmp_path / "n", "--init", first / "last.pt",
                     "--width", "0.125", *TINY[2:], "--arch", "unet3d")
    assert isinstance(result.exception, UserError) and "only a light arch's narrower checkpoint" in str(result.exception)


def test_a_run_from_before_balanced_sampling_resumes_uniform(tmp_path: Path) -> None:
    from scfusion_ti.completion.train import TrainOptions, _resumed_options

    saved = {"options": {"variant": "gated", "width": 0.25, "crop": 16}}  # no "balance" key
    assert _resumed_options(saved, {}, tmp_path).balance == 0.0
    assert TrainOptions().balance == 0.5


def test_init_starts_the_generator_from_a_checkpoint(data16: Path, tmp_path: Path) -> None:
    from scfusion_ti.completion.train import _Run

    first = tmp_path / "first"
    _ok("train", data16, "--out", first, "--steps", "2", *TINY)
    start = load_checkpoint(first / "last.pt").network.state_dict()
    (tmp_path / "second").mkdir()
    run = _Run(data16, tmp_path / "second", {"arch": "scfusion", "width": 0.25, "crop": 16, "init": str(first / "last.pt")},
               {}, False)
    for name, tensor in run.trainer.generator.state_dict().items():
        assert torch.equal(tensor, start[name]), name
    assert run.trainer.generator_optimiser.state_dict()["state"] == {}  # the optimiser starts fresh

    def error(*args: object) -> str:
        result = _invoke("train", data16, "--steps", "1", "--crop", "16", "--arch", "scfusion", *args)
        assert isinstance(result.exception, UserError), result.output
        return str(result.exception)

    # The paper's arch cannot be widened (light.widen handles the light archs' layers only).
    assert "width 0.25, --width 0.5 was asked for" in error("--out", tmp_path / "w", "--init", first / "last.pt",
                                                           "--width", "0.5")
    assert "--init checkpoint not found" in error("--out", tmp_path / "m", "--init", tmp_path / "none.pt")
    assert "cannot start a 'base' run" in error("--out", tmp_path / "b", "--init", first / "last.pt", "--width", "0.25",
                                               "--variant", "base")
