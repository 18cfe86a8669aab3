"""The training config: JSON round trip, typed overrides, named configs, removed fields."""

from __future__ import annotations

import dataclasses
import json

import pytest

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax import resources
from calligrax.errors import ConfigError
from calligrax.policy.config import ModelConfig
from calligrax.policy.rules import PlannerRules
from calligrax.train.config import (
    ADDED_FIELDS,
    TrainConfig,
    apply_overrides,
    available_configs,
    config_from_dict,
    config_to_dict,
    parse_override,
    resolve_config,
)

# ------------------------------------------------------------------------------------- config


def test_config_round_trip_through_json():
    cfg = resolve_config(["full"], ["model.window=4", "augment.pose=false", "name=x"])
    d = json.loads(json.dumps(config_to_dict(cfg)))
    assert config_from_dict(d) == cfg
    assert cfg.model.window == 4 and cfg.augment.pose is False and cfg.name == "x"
    assert cfg.model.channels == (32, 64, 128, 256)


def test_overrides_parse_with_the_field_type():
    cfg = apply_overrides(
        TrainConfig(),
        "model.latent_dim=32",
        "model.channels=4,8",
        "model.glyph_channels=[2, 4, 8]",
        "optim.lr=2e-4",
        "model.bidirectional=0",
        "data.characters=永",
    )
    assert cfg.model.latent_dim == 32 and cfg.model.channels == (4, 8)
    assert cfg.model.glyph_channels == (2, 4, 8)
    assert cfg.optim.lr == 2e-4 and cfg.model.bidirectional is False
    assert cfg.data.characters == "永"
    assert TrainConfig().model.latent_dim == ModelConfig().latent_dim  # untouched


RULES_ADDED_OFF = dict(
    lift_at_end=None,
    lead_on=None,
    approach=None,
    lift_until_turn=False,
    approach_glide=False,
    press_near_start=False,
)
"""The default's rules for a stroke's end, a stalled pen and the approach, off: plain cloning's,
and an older run's without the rules section (ADDED_FIELDS)."""


def test_the_rules_section_switches_rules_off_and_round_trips():
    cfg = resolve_config(
        ["plain"], ["rules.rise_before_press=none", "rules.max_turn_deg=5", "rules.press=false"]
    )
    assert cfg.rules == PlannerRules(
        lift_above_press=0.003, max_turn_deg=5.0, press=False, **RULES_ADDED_OFF
    )
    # The default (DAgger) recipe writes without the two lift floors, lifts at a stroke's end
    # (held to the next turn), leads a stalled pen on and approaches a due stroke (gliding in,
    # and from a press begun away from its start); plain cloning keeps the floors and writes
    # without the others.
    assert TrainConfig().rules == PlannerRules() and PlannerRules().lift_at_end == 20
    assert PlannerRules().lead_on == 10 and PlannerRules().approach == 15
    assert PlannerRules().approach_glide and PlannerRules().lift_until_turn
    assert PlannerRules().press_near_start
    assert PlannerRules().rise_before_press is None and PlannerRules().lift_above_press is None
    assert resolve_config(["plain"]).rules == PlannerRules(
        rise_before_press=0.006, lift_above_press=0.003, **RULES_ADDED_OFF
    )
    # The lift at a stroke's end and the lead need a policy that tracks the progress: refused
    # at once.
    with pytest.raises(ConfigError, match=r"lift_at_end=20 .* set rules\.lift_at_end=none"):
        resolve_config([], ["model.glimpse_ahead=0"])
    with pytest.raises(ConfigError, match=r"approach=15 .* set rules\.approach=none"):
        resolve_config([], ["model.glimpse_ahead=0", "rules.lift_at_end=none"])
    with pytest.raises(ConfigError, match=r"lead_on=10 .* set rules\.lead_on=none"):
        resolve_config(
            [], ["model.glimpse_ahead=0", "rules.lift_at_end=none", "rules.approach=none"]
        )
    off = ["rules.lift_at_end=none", "rules.lead_on=none", "rules.approach=none"]
    assert resolve_config([], ["model.glimpse_ahead=0", *off])
    d = json.loads(json.dumps(config_to_dict(cfg)))
    assert d["rules"]["rise_before_press"] is None
    assert config_from_dict(d) == cfg
    # An older run's config, without the section, loads with every rule at its default but
    # the ones added since (ADDED_FIELDS): those at what the run wrote with.
    del d["rules"]
    assert config_from_dict(d).rules == PlannerRules(**RULES_ADDED_OFF)
    with pytest.raises(ConfigError, match=r"rules\.max_turn_deg='abc': expected a number or none"):
        apply_overrides(TrainConfig(), "rules.max_turn_deg=abc")
    with pytest.raises(ConfigError, match=r"rules\.press='none': expected true or false"):
        apply_overrides(TrainConfig(), "rules.press=none")
    with pytest.raises(ConfigError, match=r"max_turn_deg=-1.0: must be a finite number >= 0"):
        apply_overrides(TrainConfig(), "rules.max_turn_deg=-1")


def test_bad_overrides_name_the_field():
    base = TrainConfig()
    with pytest.raises(ConfigError, match=r"'model\.latnt_dim'.*latent_dim"):
        apply_overrides(base, "model.latnt_dim=3")
    with pytest.raises(ConfigError, match=r"'stepz'.*steps"):
        apply_overrides(base, "stepz=3")
    with pytest.raises(ConfigError, match=r"model\.latent_dim='abc': expected an int"):
        apply_overrides(base, "model.latent_dim=abc")
    with pytest.raises(ConfigError, match=r"augment\.pose='maybe': expected true or false"):
        apply_overrides(base, "augment.pose=maybe")
    with pytest.raises(ConfigError, match=r"model is a section"):
        apply_overrides(base, "model=3")
    with pytest.raises(ConfigError, match=r"encoder='vit'.*fpn"):
        apply_overrides(base, "model.encoder=vit")
    with pytest.raises(ConfigError, match="expected FIELD=VALUE"):
        parse_override("steps")
    with pytest.raises(ConfigError, match=r"unknown config 'nope'.*ablation_no_vae.*default.*full"):
        resolve_config(["nope"])


def test_integers_too_large_for_their_type_are_refused_by_field_and_range():
    base = TrainConfig()
    for override in ("seed=99999999999999999999", "steps=2147483648", "model.channels=8,1e99",
                     "model.channels=8,99999999999", "dagger.episodes=-2147483649"):  # fmt: skip
        field = override.split("=")[0]
        with pytest.raises(ConfigError, match=rf"{field}.*out of range|expected"):
            apply_overrides(base, override)
    with pytest.raises(ConfigError, match=r"seed=99999999999999999999: out of range; an int "
                       r"field takes \[-2147483648, 2147483647\]"):  # fmt: skip
        apply_overrides(base, "seed=99999999999999999999")
    with pytest.raises(ConfigError, match=r"steps=4294967296: out of range"):
        config_from_dict({"steps": 2**32})  # a config file or a checkpoint's config
    assert apply_overrides(base, "seed=2147483647").seed == 2**31 - 1


def test_named_configs_are_the_paper_ablations():
    names = set(available_configs())
    assert {"default", "full", "ablation_uni_lstm", "ablation_no_vae", "ablation_resnet",
            "ablation_no_image_aug", "ablation_no_pose_aug"} <= names  # fmt: skip
    default = resolve_config(["default"])
    assert dataclasses.replace(default, name="x") == dataclasses.replace(TrainConfig(), name="x")
    # One default: TrainConfig's model is ModelConfig(); the paper's model is a named config.
    assert default.model == ModelConfig()
    assert resolve_config(["paper"]).model == dataclasses.replace(
        ModelConfig(), window=8, glimpse=False, stroke_guide=False, glimpse_ahead=0.0
    )
    # The GPU recipe: full's model and its steps on the default's DAgger rounds, by name.
    full_cfg = resolve_config(["full"])
    assert full_cfg.dagger == TrainConfig().dagger and full_cfg.rules == TrainConfig().rules
    assert full_cfg.dagger.rounds == 3 and full_cfg.steps == 26000
    # Plain cloning: no rounds, 5600 steps; the configs that are plain cloning build on it.
    plain = resolve_config(["plain"])
    assert plain.dagger.rounds == 0 and plain.steps == 5600
    for name in ("wide", "dart", "paper", "wide_gpu"):
        cfg = resolve_config([name])
        assert cfg.dagger.rounds == 0 and cfg.rules == plain.rules, name
    assert resolve_config(["wide_gpu"]).model == full_cfg.model
    full = full_cfg.model
    assert full.channels == (32, 64, 128, 256) and full.blocks_per_stage == 2
    assert full.glimpse and full.stroke_guide and full.glimpse_ahead == 12.0
    expect = {
        "ablation_uni_lstm": ("model", "bidirectional", False),
        "ablation_no_vae": ("model", "variational", False),
        "ablation_resnet": ("model", "encoder", "resnet"),
        "ablation_no_image_aug": ("augment", "image", False),
        "ablation_no_pose_aug": ("augment", "pose", False),
    }
    for name, (section, field, value) in expect.items():
        cfg = resolve_config([name])
        assert getattr(getattr(cfg, section), field) == value, name
        assert cfg.name == name
        # Nothing else differs from the default but the ablated section (and the name).
        for other in ("data", "model", "loss", "augment", "optim"):
            if other != section and not (name == "ablation_no_vae" and other == "loss"):
                assert getattr(cfg, other) == getattr(default, other), (name, other)
    assert resolve_config(["ablation_no_vae"]).loss.kl == 0.0
    stacked = resolve_config(["full", "ablation_uni_lstm"])
    assert stacked.name == "full+ablation_uni_lstm" and not stacked.model.bidirectional
    assert stacked.model.lstm_hidden == full.lstm_hidden


def test_removed_fields_load_at_their_off_value():
    saved = config_to_dict(TrainConfig())
    old = {**saved, "model": {**saved["model"], "stroke_start": False, "stroke_time": "turn",
                              "time_skip": False, "compression_input": False,
                              "residual_pose": True},
           "data": {**saved["data"], "target": "command"},
           "augment": {**saved["augment"], "pose_drift_along": 1.0},
           "dagger": {**saved["dagger"], "label_step": 0.012, "beta": 0.0}}  # fmt: skip
    assert config_from_dict(old) == TrainConfig()


@pytest.mark.parametrize(
    ("field", "value", "anchor"),
    [
        ("model.time_skip", True, "removed-time-skip"),
        ("model.compression_input", True, "removed-compression-input"),
        ("model.residual_pose", False, "removed-absolute-pose"),
        ("data.target", "measured", "removed-measured-target"),
        ("dagger.beta", 0.5, "removed-dagger-beta"),
    ],
)
def test_a_removed_field_at_another_value_is_refused_in_one_line(field, value, anchor):
    section, name = field.split(".")
    saved = config_to_dict(TrainConfig())
    with pytest.raises(ConfigError) as err:
        config_from_dict({**saved, section: {**saved[section], name: value}})
    message = str(err.value)
    assert "\n" not in message and message.startswith(f"config field {field}={value!r} was removed")
    assert f"docs/decisions.md#{anchor}" in message


def test_a_runs_config_file_with_removed_fields_loads_at_their_off_value(tmp_path):
    # `--config runs/<run>/config.json` of a run from before the removals (merged, not loaded).
    saved = config_to_dict(TrainConfig())
    path = tmp_path / "config.json"
    path.write_text(json.dumps({**saved, "model": {**saved["model"], "time_skip": False}}))
    assert resolve_config([str(path)]) == TrainConfig()  # its "name" is the default's
    assert resolve_config([], ["model.time_skip=false"]) == TrainConfig()  # the CLI's string
    assert resolve_config([], ["model.residual_pose=true"]) == TrainConfig()
    with pytest.raises(ConfigError) as err:
        resolve_config([], ["model.time_skip=true"])
    assert str(err.value).count("\n") == 0 and "docs/decisions.md#removed-time-skip" in str(
        err.value
    )


def test_the_wide_configs_train_on_the_wide_list():
    wide = resources.character_list("wide")
    cfg = resolve_config(["wide"])
    assert cfg.name == "wide" and cfg.data.characters == wide
    assert cfg.data.demos == "data/demos_wide" and cfg.data.per_character == 3
    assert cfg.data.val_per_character == 1  # two training demonstrations a character
    assert cfg.model == ModelConfig() and cfg.steps == 2 * resolve_config(["plain"]).steps
    gpu = resolve_config(["wide_gpu"])
    assert gpu.data.characters == wide and gpu.data.demos == cfg.data.demos
    assert gpu.model == resolve_config(["full"]).model and gpu.data.per_character == 10
    assert gpu.steps == 20000 and gpu.dagger.rounds == 0  # plain: rounds over 120 unmeasured
    # The list is read from its file (one source): "@NAME" in a config or an override.
    assert apply_overrides(TrainConfig(), "data.characters=@heldout").data.characters == (
        resources.character_list("heldout")
    )
    with pytest.raises(ConfigError, match=r"data.characters='@nope': no character list 'nope'"):
        apply_overrides(TrainConfig(), "data.characters=@nope")


def test_named_configs_build_on_others_by_name_and_removed_ones_say_what_replaced_them(
    tmp_path,
):
    a = tmp_path / "a.json"
    a.write_text(json.dumps({"base": "plain", "steps": 100, "seed": 3}))
    b = tmp_path / "b.json"
    b.write_text(json.dumps({"base": [str(a)], "seed": 4}))
    cfg = resolve_config([str(b)])
    assert (cfg.steps, cfg.seed, cfg.dagger.rounds) == (100, 4, 0)  # later wins, bases first
    loop = tmp_path / "loop.json"
    loop.write_text(json.dumps({"base": str(loop)}))
    with pytest.raises(ConfigError, match="builds on itself"):
        resolve_config([str(loop)])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"base": 3}))
    with pytest.raises(ConfigError, match='"base" must be a config name or a list'):
        resolve_config([str(bad)])
    with pytest.raises(ConfigError, match="'dagger' was removed: DAgger is the default recipe"):
        resolve_config(["dagger"])
    with pytest.raises(ConfigError, match="'general' was removed: its rules are the default's"):
        resolve_config(["general"])


def test_a_config_saved_before_an_added_field_loads_with_what_it_meant(tmp_path):
    saved = config_to_dict(TrainConfig())
    for path, (meant, _) in ADDED_FIELDS.items():
        section, name = path.split(".")
        assert saved[section][name] != meant  # the default moved on
        old = {**saved, section: {k: v for k, v in saved[section].items() if k != name}}
        assert getattr(getattr(config_from_dict(old), section), name) == meant
        assert getattr(getattr(config_from_dict(saved), section), name) == saved[section][name]
        run_config = tmp_path / "config.json"  # `--config runs/<run>/config.json`
        run_config.write_text(json.dumps({**old, "parallel": {}}))
        assert getattr(getattr(resolve_config([str(run_config)]), section), name) == meant
        # A named config's overrides are not a saved config: the new default stays.
        assert getattr(getattr(resolve_config(["default"]), section), name) == saved[section][name]
