"""The packaged character lists (calligrax/characters): the wide training set and the held-out set."""

from __future__ import annotations

import collections
import importlib.util
from pathlib import Path

import pytest

from calligrax import resources
from calligrax.eval.config import DEFAULT_CHARACTERS
from calligrax.task import glyphs

HERE = Path(__file__).resolve().parents[1] / "experiments" / "characters"


def read_list(name: str) -> str:
    text = (resources.CHARACTER_DIR / name).read_text(encoding="utf-8")
    assert text.endswith("\n") and "\n" not in text[:-1] and " " not in text
    assert text[:-1] == resources.character_list(name.removesuffix(".txt"))
    return text[:-1]


def script(char: str) -> str:
    if "\u3041" <= char <= "\u309f":
        return "hiragana"
    if "\u30a0" <= char <= "\u30ff":
        return "katakana"
    assert "\u4e00" <= char <= "\u9fff", char
    return "kanji"


def test_the_lists_are_disjoint_sized_and_in_kanjivg():
    wide, heldout = read_list("wide.txt"), read_list("heldout.txt")
    assert len(wide) >= 100 and len(heldout) == 20
    assert len(set(wide)) == len(wide) and len(set(heldout)) == len(heldout)
    assert not set(wide) & set(heldout)
    assert set(DEFAULT_CHARACTERS) <= set(wide)  # the default characters, to compare on
    strokes = {c: glyphs.load_glyph(c).num_strokes for c in wide + heldout}
    for chars in (wide, heldout):
        kinds = collections.Counter(script(c) for c in chars)
        assert set(kinds) == {"hiragana", "katakana", "kanji"}
        counts = {strokes[c] for c in chars if script(c) == "kanji"}
        assert max(counts) == 12 and min(counts) <= 2
        assert min(strokes[c] for c in chars) == 1
    # Even over the stroke counts: every count of 2 to 12 has 7 or 8 wide kanji.
    per_count = collections.Counter(strokes[c] for c in wide if script(c) == "kanji")
    assert all(7 <= per_count[k] <= 8 for k in range(2, 13)), per_count


def load_chooser(name: str = "choose"):
    spec = importlib.util.spec_from_file_location(name, HERE / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_the_lists_are_what_choose_py_draws():
    choose = load_chooser()
    assert choose.choose() == (read_list("wide.txt"), read_list("heldout.txt"))
    # Every stroke type of the pool's kanji is in the wide set.
    pool = set().union(*(choose.stroke_types(c) for c in choose.pools()["kanji"]))
    assert pool == set().union(*(choose.stroke_types(c) for c in read_list("wide.txt")))


def _report(counts: dict[str, tuple[int, int]], n: int = 4) -> dict:
    """A report.json with these (nominal, perturbed) completions of n episodes a character."""

    def summary(k: int, total: int) -> dict:
        return {"n": total, "completion_rate": k / total, "completion_ci95": [0.0, 1.0]}

    per = {
        c: {"strokes": 1, "nominal": {"summary": summary(a, n)},
            "perturbed": {"summary": summary(b, n)}}
        for c, (a, b) in counts.items()
    }  # fmt: skip
    total = n * len(counts)
    return {
        "per_character": per,
        "summary": {
            "nominal": summary(sum(a for a, _ in counts.values()), total),
            "perturbed": summary(sum(b for _, b in counts.values()), total),
        },
    }


def test_compare_puts_the_reports_side_by_side():
    compare = load_chooser("compare")
    text = compare.table(
        [("wide", _report({"の": (3, 1), "花": (0, 0)})), ("five", _report({"の": (1, 0)}))]
    )
    lines = text.splitlines()
    assert lines[2] == "| の | 1 | 3/4 | 1/4 | 1/4 | 0/4 |"
    assert lines[3] == "| 花 | 1 | 0/4 | 0/4 |  |  |"  # not in the second report
    assert lines[4].startswith("| all | | 3/8 0.38 [0.00, 1.00] | 1/8 0.12")
    assert lines[5] == "| characters completed on most nominal seeds | | 1/2 |  | 0/1 |  |"
