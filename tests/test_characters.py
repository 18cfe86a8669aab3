"""The character lists of experiments/characters: the wide training set and the held-out set."""

from __future__ import annotations

import collections
import importlib.util
from pathlib import Path

import pytest

from calligrax.eval.config import DEFAULT_CHARACTERS
from calligrax.task import glyphs

HERE = Path(__file__).resolve().parents[1] / "experiments" / "characters"


def read_list(name: str) -> str:
    text = (HERE / name).read_text(encoding="utf-8")
    assert text.endswith("\n") and "\n" not in text[:-1] and " " not in text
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


def load_chooser():
    spec = importlib.util.spec_from_file_location("choose", HERE / "choose.py")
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
