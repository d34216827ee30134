"""The README's Python API example runs as it stands (a fresh process, a temporary folder), and
`import scfusion_ti` gives the public names without starting Taichi or torch."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import trimesh

REPO_ROOT = Path(__file__).resolve().parents[1]


def python_script(script: str) -> subprocess.CompletedProcess:
    """`python -c script` in a fresh process at the repository root; it must exit 0."""
    done = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def readme_python_example() -> str:
    readme = (REPO_ROOT / "README.md").read_text()
    section = readme[readme.index("## Python API"):]
    match = re.search(r"```python\n(.*?)```", section, re.DOTALL)
    assert match is not None, "README's Python API section has no ```python block"
    return match.group(1)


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
