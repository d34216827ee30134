"""Which network a run gets: a checkpoint's own architecture is used unless the config asks for
another one explicitly, `scfusion run` records what ran; and the worker thread can lower its own
priority."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from scfusion_ti.completion.checkpoint import save_checkpoint
from scfusion_ti.completion.network import CompletionNet
from scfusion_ti.completion.predictor import SHIPPED_CHECKPOINT, load_completer
from scfusion_ti.config import Config, NetworkConfig, config_to_dict, load_config
from scfusion_ti.errors import UserError
from scfusion_ti.labels import NAMES
from scfusion_ti.run.session import load_network


@pytest.fixture(scope="module")
def gated_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "gated_025.pt"
    save_checkpoint(path, CompletionNet("gated", 0.25), config=config_to_dict(Config()), data_sha256="cd" * 32, step=7)
    return path


def test_the_network_defaults_defer_to_the_checkpoint() -> None:
    assert (NetworkConfig().variant, NetworkConfig().width) == (None, None)


def test_the_shipped_weights_are_the_documented_network() -> None:
    """docs/RESULTS.md "A network sized for this CPU": plan2d, width 1.0, step 4000 of the third stage
    (48 x 48 crops, after the first run's 5,000 steps and the second cosine's 10,000), fp16, trained on
    the data of manifest 01d95ca2843b."""
    assert SHIPPED_CHECKPOINT.is_file() and SHIPPED_CHECKPOINT.stat().st_size < 10 * 2**20
    completer = load_completer(NetworkConfig())
    assert (completer.arch, completer.variant, completer.width) == ("plan2d", "gated", 1.0)
    assert completer.info.arch_options == {"height": 64}
    assert completer.info.dtype == "float16" and completer.info.step == 4000
    assert completer.info.train_options["crop"] == 48 and completer.info.train_options["lr"] == 5e-4
    assert completer.info.data_sha256.startswith("01d95ca2843b")
    assert completer.info.classes == tuple(NAMES)


def test_the_paper_arch_weights_it_replaced_still_load() -> None:
    """The weights shipped until 2026-12-24 (no arch key: the paper's arch), gated, width 0.375."""
    old = SHIPPED_CHECKPOINT.with_name("completion_scfusion.pt")
    completer = load_completer(NetworkConfig(checkpoint=str(old)))
    assert (completer.arch, completer.variant, completer.width) == ("scfusion", "gated", 0.375)
    assert completer.info.step == 1000 and completer.info.data_sha256.startswith("9b836cbc2129")


def test_defaults_take_the_checkpoints_own_architecture(gated_checkpoint: Path) -> None:
    completer = load_completer(NetworkConfig(checkpoint=str(gated_checkpoint)))
    assert (completer.variant, completer.width, completer.info.step) == ("gated", 0.25, 7)


@pytest.mark.parametrize(("given", "says"), [({"width": 0.5}, "width 0.25, 0.5 was asked for"),
                                             ({"variant": "base"}, "variant 'gated', 'base' was asked for")])
def test_an_explicit_architecture_must_match(gated_checkpoint: Path, given: dict, says: str) -> None:
    with pytest.raises(UserError, match=says):
        load_completer(NetworkConfig(checkpoint=str(gated_checkpoint), **given))


def test_the_run_records_the_network_that_ran(gated_checkpoint: Path) -> None:
    config = load_config(overrides=[f"network.checkpoint={gated_checkpoint}"])
    completer, recorded, description = load_network(config)
    assert (recorded.network.variant, recorded.network.width) == ("gated", 0.25)
    assert "gated, width 0.25, step 7" in description and completer is not None
    assert load_network(load_config(overrides=["pipeline.completion=false"]))[0] is None


def test_the_worker_lowers_only_its_own_threads_priority() -> None:
    import os
    import threading

    from scfusion_ti.backend.worker import lower_this_threads_priority

    main_before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    seen = {}

    def lower() -> None:
        seen["lowered"] = lower_this_threads_priority(5)
        seen["nice"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    thread = threading.Thread(target=lower)
    thread.start()
    thread.join()
    assert seen["lowered"] and seen["nice"] == min(19, main_before + 5)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main_before
    assert not lower_this_threads_priority(0)
