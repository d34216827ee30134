"""The scene benchmark's plan and bookkeeping: held-out seeds, identical frames for every method,
confusions summed over rooms, the results section replaced in place."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from scfusion_ti.bench.scene import update_results
from scfusion_ti.bench.scene_plan import (
    METHODS,
    PROTOCOLS_BY_KEY,
    load_confusions,
    plan_jobs,
    save_confusions,
    total_confusions,
)
from scfusion_ti.evaluation.scene import SceneConfusions, scene_scores


def test_every_method_runs_on_the_same_frames_with_sync_completion(tmp_path: Path) -> None:
    jobs = plan_jobs(PROTOCOLS_BY_KEY["skip"], [3, 4])
    assert len(jobs) == 2 * len(METHODS)
    for job in jobs:
        arguments = job.run_arguments(job.folder(tmp_path), checkpoint=None)
        assert arguments[:2] == ["run", f"sim:{job.seed}"] and "--sync-completion" in arguments
        # The frames a run sees depend on the protocol only, never on the method.
        frames = arguments[arguments.index("--sim-frames") + 1], arguments[arguments.index("--every") + 1]
        assert frames == ("full", "200")
    flags = {job.method.key: job.run_arguments(tmp_path, None) for job in jobs if job.seed == 3}
    assert "--no-completion" in flags["mapping"] and "naive" in flags["naive"] and "--no-crf" in flags["ours_no_crf"]
    assert "grid" in flags["ours_grid"] and "--crf" in flags["ours"] and "--crf" in flags["ours_grid"]
    assert not {"--no-crf", "--no-completion"} & set(flags["ours"])
    assert len({job.folder(tmp_path) for job in jobs}) == len(jobs)
    # A sensitivity setting reaches every method's run alike.
    for job in jobs:
        arguments = job.run_arguments(tmp_path, None, ("crf.weight=1",))
        assert arguments[-2:] == ["--set", "crf.weight=1"]


def test_training_seeds_are_refused() -> None:
    with pytest.raises(AssertionError):
        plan_jobs(PROTOCOLS_BY_KEY["stream"], [1000])


def _confusions(rng: np.random.Generator) -> SceneConfusions:
    return SceneConfusions(rng.integers(0, 50, (12, 12)), rng.integers(0, 50, (12, 12)),
                           rng.integers(0, 50, (2, 2)), rng.integers(0, 50, (2, 2)))


def test_rooms_add_up_as_summed_confusions(tmp_path: Path, rng: np.random.Generator) -> None:
    parts = [_confusions(rng) for _ in range(3)]
    save_confusions(tmp_path / "c.npz", parts[0])
    assert all(np.array_equal(a, b) for a, b in zip(load_confusions(tmp_path / "c.npz").as_tuple(), parts[0].as_tuple()))
    total = total_confusions(parts)
    np.testing.assert_array_equal(total.filled, parts[0].filled + parts[1].filled + parts[2].filled)
    scores = scene_scores(total)
    wall = total.filled[3, 3] / (total.filled[3].sum() + total.filled[:, 3].sum() - total.filled[3, 3])
    assert scores["filled"]["IoU"]["Wall"] == pytest.approx(wall)


def test_results_section_is_replaced_not_duplicated(tmp_path: Path) -> None:
    results = tmp_path / "RESULTS.md"
    results.write_text("# Results\n\nintro\n")
    update_results(results, "skip", "first table\n")
    update_results(results, "stream", "stream table\n")
    update_results(results, "skip", "second table\n")
    text = results.read_text()
    assert text.startswith("# Results\n\nintro\n")
    assert "second table" in text and "first table" not in text and text.count("benchmark:skip:begin") == 1
    assert "stream table" in text


def test_the_lattice_schedule_is_a_method_on_request_only(tmp_path: Path) -> None:
    from scfusion_ti.cli_support import resolve_config
    from scfusion_ti.bench.scene_plan import METHODS_BY_KEY

    assert "ours_lattice" not in {method.key for method in METHODS}  # not in the default table
    lattice = METHODS_BY_KEY["ours_lattice"]
    (job,) = plan_jobs(PROTOCOLS_BY_KEY["live"], [3], (lattice,))
    arguments = job.run_arguments(tmp_path, None)
    assert "--rate" in arguments and "lattice" in arguments
    overrides = [arguments[n + 1] for n, flag in enumerate(arguments) if flag == "--set"]
    submap = resolve_config(None, overrides).submap
    assert (submap.priority, submap.min_allocated) == ("volume", 0.05)
