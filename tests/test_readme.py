"""The README and docs/ stay true to the code without running anything heavy: every ```python block
compiles (tests/test_python_api.py runs the README's two), every ```sh command starts with a tool we
ship or name (`scfusion SUB` a subcommand that exists, by its current name, with options it has; `make X`
a Makefile target), and every relative link, with its #anchor, leads to a file and heading that exist."""

from __future__ import annotations

import re
import shlex
from functools import cache
from pathlib import Path
from typing import Any

import pytest
import typer

REPO_ROOT = Path(__file__).resolve().parents[1]
README = REPO_ROOT / "README.md"
DOCS = sorted((REPO_ROOT / "docs").glob("*.md"))
PAGES = [README, *DOCS]
README_LIMIT = 8000  # characters: a page a newcomer reads in a few minutes (issue 31)

# The first word of a shell command in the docs: our entry points, and the tools they tell you to run.
ENTRY_POINTS = {"scfusion", ".venv/bin/scfusion"}
TORCHRUN = {"torchrun", ".venv/bin/torchrun"}
TOOLS = {
    "make",
    "pip",
    ".venv/bin/pip",
    ".venv/bin/python",
    "python",
    "bash",
    "ray",
    "rerun",
    "git",
    "cd",
    "export",
    "tee",
    "./.ci/run",
    *TORCHRUN,
}


def _id(path: Path) -> str:
    return str(path.relative_to(REPO_ROOT))


def code_blocks(path: Path, language: str) -> list[str]:
    return re.findall(rf"^```{language}\n(.*?)^```", path.read_text(), re.DOTALL | re.MULTILINE)


SEPARATORS = {";", "&&", "||", "|", "&", "(", ")"}
# A loop's or a condition's header is no command; the keyword that opens a body is dropped from it.
HEADERS = {"for", "while", "until", "if", "elif", "case", "done", "fi", "esac"}
OPENERS = {"do", "then", "else"}


def shell_commands(block: str) -> list[list[str]]:
    """The simple commands of a ```sh block as words: continuation lines joined, comments dropped,
    lists and pipelines split (`a && b`, `for x in ...; do a; done`), leading VAR=value dropped."""
    commands = []
    for line in block.replace("\\\n", " ").splitlines():
        line = re.sub(r"\s\d*[<>]{1,2}(&\d+|\s*[^\s;&|]+)", " ", line)  # redirections: > file, 2>&1
        lexer = shlex.shlex(line, posix=True, punctuation_chars=";&|()")
        lexer.whitespace_split, lexer.commenters = True, "#"
        command: list[str] = []
        for word in [*lexer, ";"]:
            if word not in SEPARATORS:
                command.append(word)
                continue
            while command and (command[0] in OPENERS or re.fullmatch(r"[A-Za-z_]\w*=\S*", command[0])):
                command.pop(0)
            if command and command[0] not in HEADERS:
                commands.append(command)
            command = []
    return commands


@cache
def cli() -> Any:
    """The `scfusion` command tree (typer's own click objects: a group has `commands`)."""
    from runners.cli import app

    return typer.main.get_command(app)


def option_names(command: Any) -> set[str]:
    names = {"--help"}
    for parameter in command.params:
        names.update(parameter.opts)
        names.update(parameter.secondary_opts)
    return names


def check_scfusion(words: list[str]) -> None:
    """`scfusion [GROUP] SUB ARGS...`: the subcommand exists and every option is one of its own."""
    command = cli()
    rest = list(words)
    while hasattr(command, "commands") and rest and not rest[0].startswith("-"):
        name = rest.pop(0)
        assert name in command.commands, f"`scfusion ... {name}`: no such subcommand in {sorted(command.commands)}"
        command = command.commands[name]
        assert not command.hidden, f"`scfusion ... {name}`: an old name, hidden from --help; the docs use the new one"
    assert not hasattr(command, "commands"), f"`scfusion {' '.join(words)}` names no subcommand"
    known = option_names(command)
    for word in rest:
        if word.startswith("--"):
            option = word.split("=", 1)[0]
            assert option in known, f"`{command.name}` has no option {option} (its own: {sorted(known)})"


def make_targets() -> set[str]:
    return set(re.findall(r"^([A-Za-z][\w-]*):", (REPO_ROOT / "Makefile").read_text(), re.MULTILINE))


def check_command(words: list[str]) -> None:
    first = words[0]
    assert first in ENTRY_POINTS | TOOLS, f"`{' '.join(words)}`: {first} is not a tool the docs may name"
    if first in ENTRY_POINTS:
        check_scfusion(words[1:])
    elif first in TORCHRUN:
        assert "-m" in words and words[words.index("-m") + 1] == "runners.cli", "torchrun runs -m runners.cli"
        check_scfusion(words[words.index("-m") + 2 :])
    elif first == "make":
        missing = {word for word in words[1:] if not word.startswith("-") and "=" not in word} - make_targets()
        assert not missing, f"`make`: no target {sorted(missing)}"


@pytest.mark.parametrize("path", PAGES, ids=_id)
def test_python_examples_compile(path: Path) -> None:
    blocks = code_blocks(path, "python")
    # Every ```python fence is found (an unclosed one would hide its example from this check).
    assert len(blocks) == path.read_text().count("```python\n")
    for number, block in enumerate(blocks):
        code = compile(block, f"{_id(path)}, python block {number + 1}", "exec")
        assert code.co_filename.endswith(f"python block {number + 1}")


@pytest.mark.parametrize("path", PAGES, ids=_id)
def test_shell_examples_name_existing_tools_subcommands_and_options(path: Path) -> None:
    for block in code_blocks(path, "sh"):
        for words in shell_commands(block):
            check_command(words)


def test_the_checks_catch_a_wrong_example() -> None:
    with pytest.raises(AssertionError, match="no such subcommand"):
        check_command(["scfusion", "runn", "sim:0"])
    with pytest.raises(AssertionError, match="no option --rat"):
        check_command([".venv/bin/scfusion", "run", "sim:0", "--rat", "30"])
    with pytest.raises(AssertionError, match="no such subcommand"):
        check_command(["scfusion", "speed", "frontends"])
    with pytest.raises(AssertionError, match="an old name"):
        check_command(["scfusion", "bench", "frontend"])
    with pytest.raises(AssertionError, match="not a tool"):
        check_command(["scfusionn", "run"])
    with pytest.raises(AssertionError, match="no target"):
        check_command(["make", "tests"])
    check_command(["scfusion", "run", "sim:0", "--crf", "--no-crf", "--set", "a.b=1", "--out=runs/x"])
    check_command(["make", "test-fast"])
    loop = "for r in 0 1; do CI=true .venv/bin/scfusion eval-scene runs/x$r; done && make lint | tee log  # note"
    assert shell_commands("scfusion config dump > my.yaml 2>&1") == [["scfusion", "config", "dump"]]
    assert shell_commands(loop) == [[".venv/bin/scfusion", "eval-scene", "runs/x$r"], ["make", "lint"], ["tee", "log"]]


def github_anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but - and _ dropped, spaces to -."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.DOTALL | re.MULTILINE)
    return {github_anchor(title) for title in re.findall(r"^#{1,6} (.+)$", text, re.MULTILINE)}


def relative_links(path: Path) -> list[str]:
    text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.DOTALL | re.MULTILINE)
    text = re.sub(r"`[^`\n]*`", "", text)  # code spans are not links
    targets = re.findall(r"\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)", text)
    return [target for target in targets if not re.match(r"[a-z][a-z0-9+.-]*:", target)]


@pytest.mark.parametrize("path", PAGES, ids=_id)
def test_relative_links_lead_to_files_and_headings(path: Path) -> None:
    for target in relative_links(path):
        file_part, _, anchor = target.partition("#")
        linked = (path.parent / file_part).resolve() if file_part else path
        assert linked.exists(), f"{_id(path)}: link ({target}) leads to no file"
        if anchor and linked.suffix == ".md":
            assert anchor in anchors(linked), f"{_id(path)}: link ({target}): no heading #{anchor} in {linked.name}"


def test_the_readme_is_a_page_and_starts_with_the_two_commands() -> None:
    text = README.read_text()
    assert len(text) <= README_LIMIT, (
        f"README.md is {len(text)} characters (at most {README_LIMIT}): move detail to docs/"
    )
    assert code_blocks(README, r"\w*")[0] == "make demo\nmake test\n"
    assert relative_links(README), "the README links to docs/"
