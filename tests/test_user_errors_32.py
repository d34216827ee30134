"""Issue 32, items 6 and 8: a user's mistake is one line, never a traceback, and nothing stray follows
it: a text file or random bytes as a checkpoint (without torch's advice to load with
weights_only=False), an --out name over 255 bytes or a path over 4096, eval-scene on a truncated
map.npz, a full disk while a .npz is written (no "Exception ignored in: ZipFile.__del__"), and
names that are not UTF-8 shown as \\xNN in resume errors."""

from __future__ import annotations

import gc
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from scfusion_ti.errors import UserError

REPO_ROOT = Path(__file__).resolve().parents[1]


def _one_line(error: BaseException) -> str:
    text = str(error)
    assert text and "\n" not in text, text
    return text


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "runners.cli", *args], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=300, env={**os.environ, "COLUMNS": "200"})


def _the_error_line(done: subprocess.CompletedProcess) -> str:
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), done.stderr
    return lines[0]


# --- checkpoints -------------------------------------------------------------------------------

class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


@pytest.mark.parametrize("content", [
    b"just some notes\nabout a network\n",  # IndexError or KeyError from torch's unpickler, before
    b"n",
    np.random.default_rng(3).bytes(4096),  # torch's UnpicklingError with its weights_only=False advice
    pickle.dumps(_Evil()),  # refused, as before, and without the advice or torch's protocol warning
    pickle.dumps(_Evil(), protocol=2),
    b"",
], ids=["text", "one letter", "random bytes", "pickle with code", "pickle protocol 2", "empty"])
def test_a_file_that_is_no_checkpoint_is_one_line_without_torch_s_advice(tmp_path: Path, content: bytes) -> None:
    import warnings

    from scfusion_ti.completion.checkpoint import load_checkpoint

    path = tmp_path / "weights.pt"
    path.write_bytes(content)
    with warnings.catch_warnings(record=True) as warned, pytest.raises(UserError) as caught:
        warnings.simplefilter("always")
        load_checkpoint(path)
    text = _one_line(caught.value)
    assert text.startswith(f"{path}: not a readable checkpoint (") and "weights_only" not in text
    assert "trust" not in text and "add_safe_globals" not in text
    assert [str(w.message) for w in warned] == []


@pytest.mark.slow
def test_a_text_file_as_checkpoint_through_the_command_line(tmp_path: Path) -> None:
    notes = tmp_path / "notes.txt"
    notes.write_text("these are not weights\n")
    line = _the_error_line(_cli("eval-submaps", str(notes), str(tmp_path / "data")))
    assert "not a readable checkpoint" in line


# --- long names --------------------------------------------------------------------------------

def test_an_out_name_over_255_bytes_is_one_line(tmp_path: Path) -> None:
    from scfusion_ti.run.folder import prepare_run_folder

    with pytest.raises(UserError) as caught:
        prepare_run_folder(tmp_path / ("n" * 300), overwrite=False)
    text = _one_line(caught.value)
    assert text.startswith("--out: the name 'nnnn") and "300 bytes" in text and "255" in text
    with pytest.raises(UserError, match="--out: the name .* is 256 bytes"):
        prepare_run_folder(tmp_path / ("é" * 128), overwrite=False)  # bytes, not characters
    assert prepare_run_folder(tmp_path / ("n" * 255), overwrite=False)[1]


def test_an_out_path_over_4096_bytes_is_one_line(tmp_path: Path) -> None:
    from scfusion_ti.run.folder import prepare_run_folder

    deep = tmp_path.joinpath(*(["d" * 200] * 21))
    with pytest.raises(UserError) as caught:
        prepare_run_folder(deep, overwrite=False)
    assert _one_line(caught.value).startswith("--out: the path is ") and "4096" in str(caught.value)
    assert not (tmp_path / ("d" * 200)).exists()


@pytest.mark.slow
def test_a_long_out_through_the_command_line(tmp_path: Path) -> None:
    from test_run_command import write_room_sequence

    room = write_room_sequence(tmp_path / "scan", frames=2)
    line = _the_error_line(_cli("run", str(room), "--no-completion", "--out", str(tmp_path / ("x" * 300))))
    assert "--out: the name" in line


# --- eval-scene on a damaged map.npz --------------------------------------------------------------

def _run_folder(folder: Path) -> Path:
    from scfusion_ti.mapping.export import write_map_npz

    folder.mkdir()
    shape = (16, 16, 16)
    write_map_npz(folder / "map.npz", {
        "state": np.full(shape, 2, np.uint8), "label": np.ones(shape, np.uint8), "observed": np.ones(shape, bool),
        "completion_stamp": np.full(shape, -1, np.int32), "naive_label": np.zeros(shape, np.uint8),
        "origin": np.zeros(3), "voxel_size": np.float64(0.05), "world_to_map": np.eye(4),
    })
    np.savez(folder / "gt_voxels.npz", label=np.ones(shape, np.uint8), origin=np.zeros(3), voxel_size=0.05)
    (folder / "config.yaml").write_text("fusion:\n  mode: gated\n")
    (folder / "run.json").write_text(json.dumps({"format": "scfusion-run", "status": "complete"}))
    return folder


@pytest.mark.parametrize("damage", ["truncated", "cut to its first bytes", "garbage"])
def test_eval_scene_on_a_damaged_map_npz_is_one_line(tmp_path: Path, damage: str) -> None:
    from scfusion_ti.evaluation.scene import load_map_prediction

    run = _run_folder(tmp_path / "run")
    path = run / "map.npz"
    assert load_map_prediction(path).occupied.all()  # intact, it loads
    data = path.read_bytes()
    path.write_bytes({"truncated": data[: len(data) // 2], "cut to its first bytes": data[:40],
                      "garbage": b"\x00" * 100}[damage])
    with pytest.raises(UserError) as caught:
        load_map_prediction(path)
    assert _one_line(caught.value).startswith(f"{path}: not a readable .npz")


def test_eval_scene_on_a_truncated_map_npz_through_the_command_line(tmp_path: Path) -> None:
    run = _run_folder(tmp_path / "run")
    data = (run / "map.npz").read_bytes()
    (run / "map.npz").write_bytes(data[: len(data) // 2])
    line = _the_error_line(_cli("eval-scene", str(run)))
    assert "map.npz: not a readable .npz, truncated or damaged" in line


def test_saved_confusions_that_are_damaged_are_a_user_error(tmp_path: Path) -> None:
    from scfusion_ti.bench.scene_plan import load_confusions

    path = tmp_path / "scene_confusions.npz"
    path.write_bytes(b"PK\x03\x04 not really")
    with pytest.raises(UserError, match="not a readable .npz"):
        load_confusions(path)


# --- a full disk -------------------------------------------------------------------------------

@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs Linux's /dev/full")
def test_a_full_disk_while_writing_a_npz_leaves_nothing_stray(monkeypatch: pytest.MonkeyPatch) -> None:
    from scfusion_ti.mapping.export import write_map_npz, write_npz

    stray = []
    monkeypatch.setattr(sys, "unraisablehook", lambda unraisable: stray.append(unraisable))
    arrays = {"a": np.arange(300_000, dtype=np.float64), "b": np.ones(10)}
    for write in (write_map_npz, lambda path, values: write_npz(path, values, compress=False)):
        with pytest.raises(OSError) as caught:
            write("/dev/full", arrays)  # every write fails: No space left on device
        assert "No space left on device" in str(caught.value)
        del caught
        gc.collect()
    assert stray == [], [str(item.exc_value) for item in stray]


def test_write_npz_writes_what_numpy_reads(tmp_path: Path) -> None:
    from scfusion_ti.mapping.export import write_npz

    arrays = {"state": np.arange(24, dtype=np.uint8).reshape(2, 3, 4), "format": np.array("scfusion-map-state"),
              "voxel_size": np.float64(0.05)}
    for compress in (True, False):
        path = tmp_path / f"x{compress}"  # no .npz suffix added
        write_npz(path, arrays, compress=compress)
        with np.load(path) as stored:
            assert sorted(stored.files) == sorted(arrays)
            for key, value in arrays.items():
                np.testing.assert_array_equal(stored[key], value)


# --- names that are not UTF-8 ------------------------------------------------------------------

def test_resume_errors_show_bytes_that_are_not_utf8_as_escapes(tmp_path: Path) -> None:
    from scfusion_ti.run.resume import read_resume_point

    missing = Path(os.fsdecode(os.fsencode(tmp_path) + b"/run\xff"))
    with pytest.raises(UserError) as caught:
        read_resume_point(missing)
    text = _one_line(caught.value)
    assert "run\\xff: --resume folder not found" in text and "\udcff" not in text
    missing.mkdir()
    with pytest.raises(UserError) as caught:
        read_resume_point(missing)
    assert "run\\xff: incomplete run folder" in str(caught.value) and "\udcff" not in str(caught.value)


def test_the_command_line_prints_any_error_s_raw_bytes_as_escapes(monkeypatch: pytest.MonkeyPatch,
                                                                  capsys: pytest.CaptureFixture) -> None:
    import runners.cli as cli

    def failing() -> None:
        raise UserError("/data/run\udcff: something is wrong")

    monkeypatch.setattr(cli, "app", failing)
    with pytest.raises(SystemExit) as stopped:
        cli.main()
    assert stopped.value.code == 2
    assert capsys.readouterr().err == "error: /data/run\\xff: something is wrong\n"


def test_printable_never_fails() -> None:
    from scfusion_ti.text import printable

    assert printable("plain é") == "plain é"
    assert printable("a\udcffb") == "a\\xffb"
    assert printable("a\ud800b\udcfe") == "a\\ud800b\\xfe"  # a surrogate no file name holds, beside a byte


def test_a_cached_room_round_trips_through_the_closing_writer(tmp_path: Path) -> None:
    from scfusion_ti.completion.shards import SubmapBatch
    from scfusion_ti.datagen.room import RoomSubmaps
    from scfusion_ti.datagen.room_cache import RoomCache

    rng = np.random.default_rng(1)
    batch = SubmapBatch(rng.random((2, 8, 8, 8)).astype(np.float16), rng.integers(0, 2, (2, 8, 8, 8), np.uint8),
                        rng.integers(0, 12, (2, 8, 8, 8), np.uint8), np.array([5, 5]), rng.random((2, 3)))
    room = RoomSubmaps(5, batch, np.zeros((2, 3), np.int32), 7, 9, 11, {"fuse": 1.5}, None)
    cache = RoomCache(tmp_path, {"any": "identity"})
    cache.save(room)
    loaded = cache.load(5)
    assert (loaded.fused_frames, loaded.candidates, loaded.examined, loaded.seconds) == (7, 9, 11, {"fuse": 1.5})
    for key in ("occupancy", "unknown", "target", "room_seed", "origin"):
        np.testing.assert_array_equal(getattr(loaded.batch, key), getattr(batch, key))
