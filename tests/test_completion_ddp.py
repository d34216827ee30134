"""Training on two processes (torchrun, gloo on localhost) equals training on one.

One torchrun launch, with this file as its worker script (`_worker`), trains on two ranks: the
Trainer alone (the full variant: generator and discriminator, 5 steps) and `scfusion train` (gated:
a fresh run of 3 steps, then --resume to 5, then a batch that does not split). The tests repeat
the same training in this process and compare.

Tolerances: Adam divides each gradient element by its running RMS, so the rounding of near-zero
gradient elements (the two ranks add the micro-batches' gradients in another order) grows into
weight differences of up to about 0.2 lr over 5 steps. The comparisons use the `authors` preset
(lr 1e-4); with lr 1e-3 the weights differ by up to 2e-4 after 5 steps, as they do in one process
when only the order of the additions changes. Crops are whole sub-maps: a smaller crop can be
all unknown, a constant input, whose instance norms amplify rounding by 1 / sqrt(eps) (about 300),
so that one or two processes differ by up to 1e-2 in the loss after two steps.
"""

from __future__ import annotations

import csv
import math
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
import torch

from scfusion_ti.completion.checkpoint import load_checkpoint
from scfusion_ti.completion.crops import CropSampler
from scfusion_ti.completion.distributed import SINGLE, Group, group_from_env, join_group, share
from scfusion_ti.completion.synthetic import blocky_submaps, write_synthetic_dataset
from scfusion_ti.completion.trainer import OPTIMISER_PRESETS, Trainer
from scfusion_ti.errors import UserError

pytestmark = pytest.mark.slow  # every case here is a long end-to-end run (make test-fast skips them)

REPO = Path(__file__).resolve().parents[1]
STEPS, POISONED = 5, 2  # POISONED: a step whose gradients one rank makes infinite
LR, BETAS = OPTIMISER_PRESETS["authors"]
FULL_SIDE, FULL_MICRO_BATCHES = 24, 2  # the discriminator needs 24^3; one micro-batch per rank
# Four micro-batches over two ranks: each accumulates two before the sum.
# The paper's arch: its instance norms keep no running statistics. A batch-norm arch (plan2d, the default) trains the
# same weights on two ranks, but rank 0's running statistics see only its own micro-batches (docs/TRAINING.md).
CLI = ["--arch", "scfusion", "--variant", "gated", "--width", "0.125", "--crop", "16", "--batch-size", "1", "--accumulation", "4",
       "--optimiser", "authors", "--precision", "fp32", "--val-every", "0", "--threads", "1"]
TOL = 1e-4


def _train_steps(group: Group) -> dict[str, Any]:
    """STEPS Trainer steps of the full variant, each on this rank's share of the step's one-crop
    micro-batches."""
    sampler = CropSampler(blocky_submaps(4, FULL_SIDE, seed=1), FULL_SIDE, seed=0)
    trainer = Trainer("full", 0.125, LR, BETAS, seed=0, precision="fp32", group=group)
    mine = share(FULL_MICRO_BATCHES, group)
    losses, applied, first_grads = [], [], {}
    for step in range(STEPS):
        batches = [sampler.sample(1) for _ in range(FULL_MICRO_BATCHES)]
        hook = None
        if step == POISONED and group.rank == group.world_size - 1:  # only the last rank's gradients
            hook = next(trainer.generator.parameters()).register_hook(lambda grad: grad * math.inf)
        result = trainer.step([batches[i] for i in mine])
        if hook is not None:
            hook.remove()
        losses.append([result.loss, result.nll, result.gan_generator, result.gan_discriminator])
        applied.append(result.applied)
        if step == 0:  # from the same weights on both sides (later steps' gradients amplify rounding)
            first_grads = {f"{key}.{name}": p.grad.clone() for key, net in _networks(trainer).items()
                           for name, p in net.named_parameters()}
    state = {f"{key}.{name}": tensor.clone() for key, net in _networks(trainer).items()
             for name, tensor in net.state_dict().items()}
    return {"losses": np.array(losses), "applied": applied, "state": state, "grads": first_grads}


def _networks(trainer: Trainer) -> dict[str, torch.nn.Module]:
    return dict(zip(("generator", "discriminator"), trainer.networks()))


def _train_cli(data: Path, out: Path, *extra: str) -> None:
    from runners.cli import app

    app(["train", str(data), "--out", str(out), *CLI, *extra], prog_name="scfusion", standalone_mode=False)


def _worker(root: Path) -> None:
    """One rank of the torchrun launch."""
    torch.set_num_threads(1)
    group = join_group()
    results = _train_steps(group)
    if group.is_main:
        torch.save(results, root / "trainer.pt")
    _train_cli(root / "data", root / "two", "--steps", "3")
    _train_cli(root / "data", root / "two", "--steps", "5", "--resume")
    try:
        _train_cli(root / "data", root / "uneven", "--steps", "1", "--accumulation", "3")
    except UserError as error:
        if group.is_main:
            (root / "uneven_error.txt").write_text(str(error))


@pytest.fixture(scope="module")
def launched(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The torchrun launch's folder and its stderr."""
    root = tmp_path_factory.mktemp("ddp")
    write_synthetic_dataset(root / "data", {"train": 6, "val": 2, "test": 1}, size=16, seed=1)
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
               __file__, str(root)]
    launch = subprocess.Popen(command, cwd=REPO, env={**env, "OMP_NUM_THREADS": "1"}, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _, stderr = launch.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        os.killpg(launch.pid, signal.SIGKILL)  # the agent and both ranks: no orphan keeps waiting
        _, stderr = launch.communicate()
        pytest.fail(f"torchrun did not finish in 240 s:\n{stderr[-4000:]}")
    assert launch.returncode == 0, stderr[-4000:]
    return root, stderr


@pytest.fixture
def one_thread(restore_torch_threads: None) -> None:
    torch.set_num_threads(1)  # as the ranks run: the same kernels, and light on a shared machine


def test_two_processes_step_as_one(launched: tuple[Path, str], one_thread: None) -> None:
    two = torch.load(launched[0] / "trainer.pt", weights_only=False)
    one = _train_steps(SINGLE)
    # The poisoned step is dropped on every rank though only one rank's gradients were infinite.
    assert one["applied"] == two["applied"] == [step != POISONED for step in range(STEPS)]
    np.testing.assert_allclose(two["losses"], one["losses"], rtol=0, atol=TOL)
    assert np.isfinite(one["losses"]).all() and np.ptp(one["losses"], axis=0).min() > 10 * TOL
    assert one["state"].keys() == two["state"].keys() and any("discriminator" in key for key in one["state"])
    for key, tensor in one["state"].items():  # weights, and spectral norm's power-iteration vectors
        torch.testing.assert_close(two["state"][key], tensor, rtol=0, atol=TOL, msg=_named(key))
    # Adam hides a constant factor on the gradients: compare them too (the first step's sums).
    assert one["grads"].keys() == two["grads"].keys()
    for key, grad in one["grads"].items():
        torch.testing.assert_close(two["grads"][key], grad, rtol=1e-4, atol=1e-6 * grad.abs().max().item(),
                                   msg=_named(key))


def _named(key: str) -> Callable[[str], str]:
    return lambda text: f"{key}: {text}"


def _log(run: Path) -> list[dict[str, str]]:
    with open(run / "train_log.csv", newline="") as handle:
        return list(csv.DictReader(handle))


def test_torchrun_train_resumes_and_only_rank_0_writes(launched: tuple[Path, str], tmp_path: Path,
                                                      one_thread: None) -> None:
    root, stderr = launched
    _train_cli(root / "data", tmp_path / "one", "--steps", "5")  # one process, one sitting
    one, two = _log(tmp_path / "one"), _log(root / "two")
    assert [row["step"] for row in two] == ["1", "2", "3", "4", "5"]  # one writer: no duplicated rows
    for a, b in zip(one, two):
        assert float(b["nll"]) == pytest.approx(float(a["nll"]), abs=TOL)
    assert float(two[-1]["val_miou"]) == pytest.approx(float(one[-1]["val_miou"]), abs=1e-3)
    assert sorted(p.name for p in (root / "two").iterdir()) == ["best.pt", "last.pt", "train_log.csv",
                                                               "training_curve.png"]
    assert stderr.count("step 3: best val mean IoU") == 1 and stderr.count("step 5: best val mean IoU") == 1
    last_one, last_two = load_checkpoint(tmp_path / "one" / "last.pt"), load_checkpoint(root / "two" / "last.pt")
    assert last_two.info.step == 5 and last_two.training["sampler_rng"] == last_one.training["sampler_rng"]
    for key, tensor in last_one.network.state_dict().items():
        torch.testing.assert_close(last_two.network.state_dict()[key], tensor, rtol=0, atol=TOL, msg=_named(key))
    assert "--accumulation 3" in (root / "uneven_error.txt").read_text()
    assert "2 processes" in (root / "uneven_error.txt").read_text()


def test_share_gives_each_rank_a_disjoint_slice_of_the_step() -> None:
    for world in (1, 2, 4):
        slices = [share(8, Group(rank, world)) for rank in range(world)]
        assert [i for s in slices for i in s] == list(range(8))  # disjoint, contiguous, in rank order
        assert {len(s) for s in slices} == {8 // world}
    assert share(3, SINGLE) == range(3)
    with pytest.raises(UserError, match=r"--accumulation 6: .* 4 processes \(give a multiple of 4\)"):
        share(6, Group(1, 4))
    with pytest.raises(UserError):
        share(0, SINGLE)


def test_the_group_comes_from_torchruns_environment() -> None:
    assert group_from_env({}) is SINGLE and group_from_env({"WORLD_SIZE": "1", "RANK": "0"}) is SINGLE
    group = group_from_env({"WORLD_SIZE": "4", "RANK": "3", "LOCAL_RANK": "1"})
    assert group == Group(3, 4, 1) and not group.is_main and group.active
    for bad in ({"WORLD_SIZE": "2"}, {"WORLD_SIZE": "2", "RANK": "2"}, {"WORLD_SIZE": "two", "RANK": "0"},
                {"WORLD_SIZE": "0"}):
        with pytest.raises(UserError):
            group_from_env(bad)
    with pytest.raises(UserError, match="MASTER_ADDR, MASTER_PORT unset: launch with torchrun"):
        join_group({"WORLD_SIZE": "2", "RANK": "0"})


if __name__ == "__main__":
    _worker(Path(sys.argv[1]))
