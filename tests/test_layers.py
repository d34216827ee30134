"""The layers' import rules, read from the source (no import runs): a lower layer never imports a
higher one. Layers, low to high: scfusion_ti.sensor < sim_sensor < the rest of scfusion_ti < runners."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import ReaderOptions
from scfusion_ti.sensor.registry import SCHEMES, open_source, register_scheme

ROOT = Path(__file__).resolve().parents[1]


def _imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def _imports_under(folder: str) -> dict[Path, set[str]]:
    return {path: _imported_modules(path) for path in sorted((ROOT / folder).rglob("*.py"))}


def _offenders(folder: str, forbidden: tuple[str, ...]) -> list[str]:
    return [f"{path.relative_to(ROOT)} imports {name}"
            for path, names in _imports_under(folder).items()
            for name in sorted(names) if name.split(".")[0] in forbidden or name in forbidden]


def test_the_package_never_imports_the_command_line() -> None:
    assert _offenders("scfusion_ti", ("runners",)) == []
    assert _offenders("sim_sensor", ("runners",)) == []


def test_the_sensor_layer_never_imports_the_simulator() -> None:
    assert _offenders("scfusion_ti/sensor", ("sim_sensor",)) == []


def test_the_simulator_uses_only_the_layers_below_the_map() -> None:
    allowed = ("scfusion_ti", "scfusion_ti.errors", "scfusion_ti.geometry", "scfusion_ti.labels", "scfusion_ti.config",
               "scfusion_ti.limits")  # limits: the resource caps config checks, a leaf beside errors
    offenders = [f"{path.relative_to(ROOT)} imports {name}"
                 for path, names in _imports_under("sim_sensor").items() for name in sorted(names)
                 if name.startswith("scfusion_ti") and name not in allowed and not name.startswith("scfusion_ti.sensor")]
    assert offenders == []


def test_importing_the_sensor_registry_loads_no_simulator() -> None:
    code = ("import sys, scfusion_ti.sensor.registry; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'sim_sensor'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"


def test_an_unregistered_scheme_is_a_one_line_error(tmp_path: Path) -> None:
    with pytest.raises(UserError, match=r"^nosuch:3: unknown source scheme 'nosuch:'"):
        open_source("nosuch:3")


def test_a_registered_scheme_gets_its_source_and_options() -> None:
    seen = []

    def opener(source, options, **scheme_options):
        seen.append((source, options, scheme_options))
        return "a reader"

    register_scheme("fake_test", opener)
    try:
        register_scheme("fake_test", opener)  # the same opener again: fine
        with pytest.raises(ValueError, match="already registered"):
            register_scheme("fake_test", lambda *a, **k: None)
        assert open_source("fake_test:x", ReaderOptions(every=3), frames=7) == "a reader"
        assert seen == [("fake_test:x", ReaderOptions(every=3), {"frames": 7})]
    finally:
        SCHEMES.pop("fake_test")
