"""`scfusion sweep`'s pieces: variant lines, the validation-room guard, and the completer cache that
lets every CRF variant reuse the network's answers."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from runners.cli import app
from scfusion_ti.errors import UserError
from scfusion_ti.bench.sweep import CachingCompleter, parse_variants


def test_variant_lines_parse_with_comments_and_a_base_variant():
    variants = parse_variants([
        "# a comment", "", "base:", "strong: crf.weight=3 crf.unlabelled_nodes=true  # trailing", "off: crf.enabled=false",
    ])
    assert [v.name for v in variants] == ["base", "strong", "off"]
    assert variants[0].overrides == ()
    assert variants[1].overrides == ("crf.weight=3", "crf.unlabelled_nodes=true")


@pytest.mark.parametrize("lines, message", [
    (["no colon here"], "expected 'NAME: section.key=value"),
    (["a: map.voxel_size=0.1"], "outside crf, fusion"),
    (["a: crf.weight=1", "a: crf.weight=2"], "distinct names"),
    (["a: crf.weight=-1"], "crf.weight"),
    (["a b: crf.weight=1"], "a name of letters"),
    ([], "at least one"),
])
def test_bad_variant_lines_are_one_line_errors(lines, message):
    with pytest.raises(UserError, match=message):
        parse_variants(lines)


class CountingCompleter:
    def __init__(self) -> None:
        self.calls = 0

    def complete(self, submap: np.ndarray, with_softmax: bool = False):
        self.calls += 1
        return (float(submap.sum()), with_softmax)


def test_the_cache_answers_a_repeated_input_without_the_network():
    inner = CountingCompleter()
    cache = CachingCompleter(inner)
    first, second = np.zeros((2, 4, 4, 4), np.float32), np.ones((2, 4, 4, 4), np.float32)
    assert cache.complete(first) == (0.0, True)  # always asks for the softmax: some variant may need it
    assert cache.complete(second.copy()) == (128.0, True)
    assert cache.complete(first.copy()) == (0.0, True)
    assert (inner.calls, cache.hits, cache.misses) == (2, 1, 2)


def test_reported_and_training_rooms_are_refused(tmp_path):
    variants = tmp_path / "v.txt"
    variants.write_text("base:\n")
    for first, rooms in ((0, 5), (15, 10), (995, 10)):
        result = CliRunner().invoke(app, ["sweep", "--variants", str(variants), "--out", str(tmp_path / "o"),
                                          "--first-seed", str(first), "--rooms", str(rooms)])
        assert result.exit_code != 0 and "validation rooms must lie in 20..999" in str(result.exception)


def test_variants_that_set_crf_options_with_the_crf_off_are_named():
    from scfusion_ti.bench.sweep import crf_options_left_off

    variants = parse_variants(["off: crf.enabled=false", "forgot: crf.weight=3", "on: crf.enabled=true crf.weight=3",
                               "fusion_only: fusion.mode=gated"])
    assert crf_options_left_off(variants, []) == ["forgot"]
    assert crf_options_left_off(variants, ["crf.enabled=true"]) == []  # the base settings turn it on


def test_the_sweep_refuses_crf_variants_that_leave_the_crf_off(tmp_path):
    variants = tmp_path / "variants.txt"
    variants.write_text("no_crf: crf.enabled=false\nforgot: crf.weight=3\n")
    result = CliRunner().invoke(app, ["sweep", "--variants", str(variants), "--out", str(tmp_path / "out"),
                                      "--first-seed", "900", "--rooms", "1"])
    assert result.exit_code != 0
    assert "forgot set CRF options but leave the CRF off" in str(result.exception)
