"""The layers' import rules, read from the source (no import runs): the layer table of
docs/DESIGN.md section 8 ("Module map") as data. Every module of scfusion_ti/, sim_sensor/ and
runners/ is covered by a row of it, and imports at module level (its body, `if` and `try` blocks
included, `if TYPE_CHECKING:` too) only from its own layer or lower ones, save the EXCEPTIONS below;
an import inside a function never goes up either. The sensor registry's rules (it never loads the
simulator; schemes register) are tested here too."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from scfusion_ti.errors import UserError
from scfusion_ti.sensor.base import ReaderOptions
from scfusion_ti.sensor.registry import SCHEMES, open_source, register_scheme

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "docs" / "DESIGN.md"
PACKAGES = ("scfusion_ti", "sim_sensor", "runners")

# Module-level imports of a higher layer that the table's notes allow: (importer, imported) -> why.
EXCEPTIONS: dict[tuple[str, str], str] = {}


@dataclass(frozen=True)
class Row:
    layer: int
    path: str  # a file ("scfusion_ti/pipeline.py") or a folder ("scfusion_ti/sensor/"), from the root


def table_rows(text: str) -> list[Row]:
    """The rows of section 8's table: the layer's number and every backticked path of the module
    cell; a name without a folder ("`timing.py`") is in the folder of the path before it."""
    section = re.search(r"^## 8\. Module map\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert section is not None, "DESIGN.md has no section '## 8. Module map'"
    rows = []
    for line in section.group(1).splitlines():
        cells = [cell.strip() for cell in re.split(r"(?<!\\)\|", line.strip())[1:-1]]
        if len(cells) < 2 or not re.match(r"\d+\b", cells[0]):
            continue  # not a table line, the header or the separator
        layer, folder = int(cells[0].split()[0]), ""
        for path in re.findall(r"`([^`]+)`", cells[1]):
            if "/" not in path:
                path = folder + path
            folder = path if path.endswith("/") else path.rsplit("/", 1)[0] + "/"
            rows.append(Row(layer, path))
    return rows


def module_files() -> dict[str, Path]:
    """Dotted module name -> file, for every module of PACKAGES (a package is its __init__.py)."""
    modules = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def layer_of(path: Path, rows: list[Row]) -> Row | None:
    """The most specific row covering the file: its own path, else the deepest folder above it."""
    relative = path.relative_to(ROOT).as_posix()
    covering = [row for row in rows if row.path == relative or (row.path.endswith("/") and relative.startswith(row.path))]
    return max(covering, key=lambda row: (not row.path.endswith("/"), len(row.path)), default=None)


def module_level_imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """The modules of PACKAGES that `path` imports in its body, `if`/`try` blocks included: each
    import resolved to the deepest module it names, with the packages above it (their __init__ runs too)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    parts = path.relative_to(ROOT).with_suffix("").parts
    package = parts[:-1]  # what a relative import starts from (a package's __init__: the package)
    names: set[str] = set()
    for node in _module_level(tree.body):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                above = package[: len(package) - node.level + 1]
                base = ".".join([*above, base] if base else above)
            names.update(f"{base}.{alias.name}" for alias in node.names)
            names.add(base)
    found: set[str] = set()
    for name in names:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        while name:
            found.add(name)
            name = name.rpartition(".")[0]
    return found


def _module_level(body: list[ast.stmt]):
    for node in body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, ast.If):
            yield from _module_level(node.body)
            yield from _module_level(node.orelse)
        elif isinstance(node, ast.Try):
            for block in (node.body, node.orelse, node.finalbody, *(handler.body for handler in node.handlers)):
                yield from _module_level(block)


def all_imports(path: Path) -> set[str]:
    """Every module named by an absolute import anywhere in the file, functions included."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def upward_imports(text: str, modules: dict[str, Path]) -> list[str]:
    """What the table's layering forbids: module-level imports of a higher layer (not EXCEPTIONS)."""
    rows = table_rows(text)
    layers = {name: layer_of(path, rows) for name, path in modules.items()}
    found = []
    for name, path in modules.items():
        row = layers[name]
        assert row is not None, f"{path.relative_to(ROOT)} is not covered by a row of DESIGN.md section 8"
        for target in sorted(module_level_imports(path, modules)):
            target_row = layers[target]
            if target != name and target_row is not None and target_row.layer > row.layer \
                    and (name, target) not in EXCEPTIONS:
                found.append(f"{name} (layer {row.layer}, {row.path}) imports {target} "
                             f"(layer {target_row.layer}, {target_row.path})")
    return found


def test_the_table_names_only_modules_that_exist() -> None:
    rows = table_rows(DESIGN.read_text())
    assert len({row.layer for row in rows}) >= 5, "the layer table was not read"
    assert [row.path for row in rows if not (ROOT / row.path).exists()] == []


def test_every_module_is_in_a_row_of_the_layer_table() -> None:
    rows = table_rows(DESIGN.read_text())
    uncovered = [str(path.relative_to(ROOT)) for path in module_files().values() if layer_of(path, rows) is None]
    assert uncovered == []


def test_module_level_imports_go_only_to_the_same_layer_or_lower() -> None:
    assert upward_imports(DESIGN.read_text(), module_files()) == []


def test_imports_inside_functions_never_go_up_either() -> None:
    """They may defer a heavy or optional dependency (section 8), never reach a higher layer."""
    rows, modules = table_rows(DESIGN.read_text()), module_files()
    layers = {name: layer_of(path, rows) for name, path in modules.items()}
    found = []
    for name, path in modules.items():
        for target in sorted(all_imports(path)):
            while target and target not in modules:
                target = target.rpartition(".")[0]
            importer, imported = layers[name], layers.get(target)
            if target and target != name and importer is not None and imported is not None \
                    and imported.layer > importer.layer and (name, target) not in EXCEPTIONS:
                found.append(f"{name} (layer {importer.layer}) imports {target} (layer {imported.layer})")
    assert found == []


def test_the_exceptions_are_still_needed() -> None:
    modules = module_files()
    for (importer, imported), why in EXCEPTIONS.items():
        assert why and imported in module_level_imports(modules[importer], modules), (importer, imported)


def test_an_upward_import_is_found(tmp_path: Path) -> None:
    """The check itself: a table that puts the map below the errors it imports fails it."""
    text = DESIGN.read_text().replace("| 0 base | `scfusion_ti/errors.py` |", "| 9 base | `scfusion_ti/errors.py` |")
    assert text != DESIGN.read_text()
    found = upward_imports(text, module_files())
    assert any(line.startswith("scfusion_ti.mapping.occupancy_map ") and "imports scfusion_ti.errors" in line
               for line in found)


def _offenders(folder: str, forbidden: tuple[str, ...]) -> list[str]:
    """Imports anywhere in the folder's files (functions too) of a forbidden package or module."""
    return [f"{path.relative_to(ROOT)} imports {name}"
            for path in sorted((ROOT / folder).rglob("*.py")) for name in sorted(all_imports(path))
            if name.split(".")[0] in forbidden or name in forbidden]


def test_the_package_never_imports_the_command_line() -> None:
    assert _offenders("scfusion_ti", ("runners",)) == []
    assert _offenders("sim_sensor", ("runners",)) == []


def test_the_sensor_layer_never_imports_the_simulator() -> None:
    assert _offenders("scfusion_ti/sensor", ("sim_sensor",)) == []


def test_only_the_applications_that_say_so_import_the_simulator() -> None:
    """DESIGN.md section 8's notes: datagen/, bench/ and api.py (which registers `sim:`)."""
    allowed = ("scfusion_ti/datagen/", "scfusion_ti/bench/", "scfusion_ti/api.py")
    assert [line for line in _offenders("scfusion_ti", ("sim_sensor",)) if not line.startswith(allowed)] == []


def test_the_simulator_uses_only_the_layers_below_the_map() -> None:
    allowed = ("scfusion_ti", "scfusion_ti.errors", "scfusion_ti.geometry", "scfusion_ti.labels", "scfusion_ti.config",
               "scfusion_ti.limits")  # limits: the resource caps config checks, a leaf beside errors
    offenders = [f"{path.relative_to(ROOT)} imports {name}"
                 for path in sorted((ROOT / "sim_sensor").rglob("*.py")) for name in sorted(all_imports(path))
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
