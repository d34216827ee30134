"""The README's Python API example runs as it stands (a fresh process, a temporary folder), and
`import scfusion_ti` gives the public names without starting Taichi or torch."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

REPO_ROOT = Path(__file__).resolve().parents[1]


def python_script(script: str) -> subprocess.CompletedProcess:
    """`python -c script` in a fresh process at the repository root; it must exit 0."""
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def readme_python_examples() -> list[str]:
    """The ```python blocks of the README's Python API section, in order: the reader's, then numpy's."""
    readme = (REPO_ROOT / "README.md").read_text()
    section = readme[readme.index("## Python API"):]
    section = section[:section.index("\n## ", 1)]
    examples = re.findall(r"```python\n(.*?)```", section, re.DOTALL)
    assert len(examples) == 2, f"README's Python API section has {len(examples)} ```python blocks, expected 2"
    return examples


def readme_python_example() -> str:
    return readme_python_examples()[0]


def test_the_readme_example_runs_and_writes_a_world_frame_mesh(tmp_path: Path) -> None:
    (tmp_path / "example.py").write_text(readme_python_example())
    done = subprocess.run([sys.executable, "example.py"], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    frames, occupied = re.search(r"(\d+) frames, (\d+) occupied voxels", done.stdout).groups()
    assert int(frames) == 20 and int(occupied) > 1000
    mesh = trimesh.load(tmp_path / "room0.ply", process=False)
    assert len(mesh.faces) > 1000
    assert b"world frame" in (tmp_path / "room0.ply").read_bytes()[:500]
    # The simulator's world is z up with the floor at 0: the mesh stands on it, not on its side.
    heights = mesh.vertices[:, 2]
    assert -0.1 < heights.min() < 0.1 and 1.0 < heights.max() < 3.6
    labels = mesh.metadata["_ply_raw"]["vertex"]["data"]["label"]
    assert labels.dtype == np.uint8


@pytest.mark.slow
def test_the_readme_numpy_example_runs_as_a_plain_script_with_completion_and_labels_voxels(tmp_path: Path) -> None:
    example = readme_python_examples()[1]
    assert "pipeline.completion=false" not in example and "__main__" not in example  # as a user runs it
    (tmp_path / "numpy_example.py").write_text(example)
    done = subprocess.run([sys.executable, "numpy_example.py"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    labelled, occupied = re.search(r"(\d+) labelled voxels of (\d+) occupied", done.stdout).groups()
    assert int(occupied) > 1000 and int(labelled) > 0, done.stderr[-3000:]
    mesh = trimesh.load(tmp_path / "room0.obj", force="mesh", process=False)
    assert len(mesh.faces) > 1000
    heights = mesh.vertices[:, 2]  # the simulator's world: z up, the floor at 0
    assert -0.1 < heights.min() < 0.1 and 1.0 < heights.max() < 3.6


def test_import_gives_the_public_names_lazily() -> None:
    script = (
        "import sys, scfusion_ti\n"
        "assert 'taichi' not in sys.modules and 'torch' not in sys.modules\n"
        "from scfusion_ti import Config, Frame, SCFusion, UserError, load_config, open_sequence, reconstruction, write_mesh\n"
        "assert 'torch' not in sys.modules\n"
        "assert load_config().map.voxel_size == Config().map.voxel_size\n"
        "print(sorted(scfusion_ti.__all__))\n"
    )
    done = python_script(script)
    assert "open_sequence" in done.stdout and "__version__" in done.stdout


def test_without_the_sim_extra_the_simulator_says_what_to_install() -> None:
    script = (
        "import sys\n"
        "sys.modules['pyrender'] = None  # as if the sim extra were not installed\n"
        "from scfusion_ti.errors import UserError\n"
        "try:\n"
        "    import sim_sensor.camera\n"
        "except UserError as error:\n"
        "    print(error)\n"
    )
    done = python_script(script)
    assert "pyrender" in done.stdout and "[sim]" in done.stdout and done.stdout.count("\n") == 1
