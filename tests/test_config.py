"""The one config parser (`calligrax.config`) on a tree it does not know: types, None, nested
and optional sections, presets, removed fields, and one-line errors that say what is valid."""

from __future__ import annotations

import dataclasses
import json

import pytest

from calligrax import config
from calligrax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Knobs:
    on: bool = True
    size: int = 3
    scale: float | None = 0.5
    names: tuple[str, ...] = ("a", "b")
    xy: tuple[float, float] = (0.0, 1.0)

    @classmethod
    def presets(cls) -> dict[str, Knobs]:
        return {"default": cls(), "quiet": cls(on=False, scale=None)}


@dataclasses.dataclass(frozen=True)
class Inner:
    depth: int = 2


@dataclasses.dataclass(frozen=True)
class Tree:
    knobs: Knobs = Knobs()
    extra: Knobs | None = None
    inner: Inner = Inner()
    label: str = "x"


def test_values_are_coerced_to_their_field_type():
    cfg = config.apply_overrides(
        Tree(),
        "knobs.on=off",
        "knobs.size=7",
        "knobs.scale=none",
        "knobs.names=c, d,e",
        "knobs.xy=[2, 3.5]",
        "inner.depth=-4",
        "label=a=b",  # everything after the first "=" is the value
    )
    assert cfg == Tree(Knobs(False, 7, None, ("c", "d", "e"), (2.0, 3.5)), None, Inner(-4), "a=b")
    assert isinstance(cfg.knobs.xy[0], float)
    for text, value in (("true", True), ("1", True), ("yes", True), ("On", True), ("no", False)):
        assert config.apply_overrides(Tree(), f"knobs.on={text}").knobs.on is value
    for text in ("none", "off", "null", "None"):
        assert config.apply_overrides(Tree(), f"knobs.scale={text}").knobs.scale is None
    assert config.apply_overrides(Tree(), "knobs.scale=2").knobs.scale == 2.0
    # Dicts apply as the strings do, and the JSON form round-trips, None and sections too.
    assert config.apply_overrides(Tree(), {"knobs": {"size": 7}}).knobs.size == 7
    for cfg in (Tree(), config.apply_overrides(Tree(), "extra=quiet", "knobs.scale=none")):
        d = json.loads(json.dumps(config.to_dict(cfg)))
        assert config.from_dict(d, Tree) == cfg
    assert config.to_dict(Tree())["knobs"]["names"] == ["a", "b"]


def test_sections_take_presets_and_optional_ones_none():
    assert config.apply_overrides(Tree(), "knobs=quiet").knobs == Knobs.presets()["quiet"]
    # Later overrides apply on top of a preset, in order.
    cfg = config.apply_overrides(Tree(), "knobs=quiet", "knobs.size=9", "knobs.on=true")
    assert cfg.knobs == Knobs(True, 9, None)
    assert config.apply_overrides(cfg, "knobs=default").knobs == Knobs()
    # An optional section set field by field starts from its defaults; JSON null unsets it.
    cfg = config.apply_overrides(Tree(), "extra.size=5")
    assert cfg.extra == Knobs(size=5)
    assert config.apply_overrides(cfg, {"extra": None}).extra is None
    assert config.from_dict({"extra": "quiet"}, Tree).extra == Knobs.presets()["quiet"]
    with pytest.raises(
        ConfigError,
        match=r"^knobs='loud': knobs is a section; give one of its presets \(default, quiet\), "
        r"or its fields, e.g. knobs\.on=\.\.\.; fields: on, size, scale, names, xy$",
    ):
        config.apply_overrides(Tree(), "knobs=loud")
    with pytest.raises(ConfigError, match=r"^inner='3': inner is a section; give its fields, e"):
        config.apply_overrides(Tree(), "inner=3")
    with pytest.raises(ConfigError, match=r"inner is a section"):
        config.apply_overrides(Tree(), {"inner": None})  # not optional


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("knobs.sise=3", r"unknown config field 'knobs\.sise'; valid fields of knobs: on, size, "
         r"scale, names, xy$"),
        ("lable=3", r"unknown config field 'lable'; valid fields: knobs, extra, inner, label$"),
        ("inner.depth.x=3", r"inner\.depth is not a section"),
        ("knobs.size=abc", r"knobs\.size='abc': expected an int$"),
        ("knobs.size=1.5", r"knobs\.size='1\.5': expected an int$"),
        ("knobs.size=3000000000", r"knobs\.size=3000000000: out of range; an int field takes "
         r"\[-2147483648, 2147483647\]$"),
        ("knobs.on=maybe", r"knobs\.on='maybe': expected true or false$"),
        ("knobs.on=none", r"knobs\.on='none': expected true or false$"),
        ("knobs.scale=abc", r"knobs\.scale='abc': expected a number or none \(off\)$"),
        ("knobs.scale=inf", r"knobs\.scale='inf': expected a number or none \(off\)$"),
        ("knobs.xy=1,2,3", r"knobs\.xy='1,2,3': expected 2 numbers, e\.g\. 0\.4,0$"),
        ("knobs.xy=1,b", r"knobs\.xy\[1\]='b': expected a number$"),
        ("label", r"override 'label': expected FIELD=VALUE, e\.g\. rules\.press=false$"),
        ("knobs..on=1", r"override 'knobs\.\.on=1': bad field name 'knobs\.\.on'$"),
    ],
)  # fmt: skip
def test_a_bad_override_is_one_line_naming_the_field_and_what_is_valid(override, message):
    with pytest.raises(ConfigError, match=message) as err:
        config.apply_overrides(Tree(), override)
    assert "\n" not in str(err.value)


def test_a_json_value_of_the_wrong_type_is_refused():
    for d, message in (
        ({"knobs": {"size": 1.5}}, r"knobs\.size=1\.5: expected an int"),
        ({"knobs": {"on": 1}}, r"knobs\.on=1: expected true or false"),
        ({"knobs": {"names": "a"}}, None),  # a string is a one-name list, as on the CLI
        ({"knobs": 3}, r"knobs: expected a JSON object of fields, got 3"),
        ({"label": 3}, r"label=3: expected a string"),
    ):
        if message is None:
            assert config.from_dict(d, Tree).knobs.names == ("a",)
        else:
            with pytest.raises(ConfigError, match=message):
                config.from_dict(d, Tree)


def test_a_removed_field_loads_at_its_off_value_only():
    removed = {"knobs.old": (False, "removed-old")}
    assert config.apply_overrides(Tree(), "knobs.old=false", removed=removed) == Tree()
    assert config.from_dict({"knobs": {"old": False}}, Tree, removed=removed) == Tree()
    with pytest.raises(
        ConfigError,
        match=r"^config field knobs\.old='true' was removed \(docs/decisions\.md#removed-old\); "
        r"only its off value False still loads$",
    ):
        config.apply_overrides(Tree(), "knobs.old=true", removed=removed)
    with pytest.raises(ConfigError, match=r"unknown config field 'knobs\.old'"):
        config.apply_overrides(Tree(), "knobs.old=false")  # not removed from this tree


def test_overridden_names_the_top_level_fields():
    assert config.overridden(["knobs.size=3", "label=y", {"extra": None}]) == {
        "knobs", "label", "extra"
    }  # fmt: skip
    assert config.parse_override(" knobs.xy = 1,2") == {"knobs": {"xy": " 1,2"}}
