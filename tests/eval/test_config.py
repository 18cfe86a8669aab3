"""Evaluation's config through the one parser: `FIELD=VALUE` on `EvalConfig`, the rules over the
checkpoint's, the command line's flags as shorthands of those, and its one-line errors."""

from __future__ import annotations

import dataclasses

import pytest
from helpers import save_fake_checkpoint, tiny_policy_config

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax import cli
from calligrax.errors import CheckpointError, ConfigError
from calligrax.eval import __main__ as eval_cli
from calligrax.eval.checkpoints import eval_config
from calligrax.eval.config import EvalConfig
from calligrax.policy.rules import PlannerRules
from calligrax.task import glyphs, metrics


def _cfg(*argv: str) -> EvalConfig:
    """The `EvalConfig` the command line `argv` evaluates with (no checkpoint read)."""
    return eval_config(eval_cli.overrides(eval_cli.build_parser().parse_intermixed_args(argv)))


def test_every_eval_config_field_is_set_by_the_one_parser():
    cfg = eval_config(
        ["seeds=8", "first_seed=2", "lighting_scale=0.5", "factors=light_direction,sheet_xy",
         "batch=32", "max_steps=none", "video=false", "score.max_stray=0.2", "box.size=0.08",
         "box.center_xy=0.4,0.01", "rules.max_turn_deg=5"]
    )  # fmt: skip
    assert cfg == EvalConfig(
        seeds=8,
        first_seed=2,
        lighting_scale=0.5,
        factors=("light_direction", "sheet_xy"),
        batch=32,
        video=False,
        score=dataclasses.replace(metrics.ScoreConfig(), max_stray=0.2),
        box=glyphs.WritingBox((0.4, 0.01), 0.08),
        rules=dataclasses.replace(PlannerRules(), max_turn_deg=5.0),
    )
    assert eval_config([]) == EvalConfig() and EvalConfig().rules is None


def test_the_flags_are_shorthands_of_their_overrides():
    flags = ["--seeds", "8", "--first-seed", "2", "--lighting-scale", "0.5", "--pose-scale", "2",
             "--factor", "light_direction", "--factor", "sheet_xy", "--batch", "32",
             "--max-steps", "40", "--no-video", "--rules", "max_turn_deg=5",
             "--rules", "press_step=none"]  # fmt: skip
    fields = ["seeds=8", "first_seed=2", "lighting_scale=0.5", "pose_scale=2",
              "factors=light_direction,sheet_xy", "batch=32", "max_steps=40", "video=false",
              "rules.max_turn_deg=5", "rules.press_step=none"]  # fmt: skip
    expect = EvalConfig(
        seeds=8, first_seed=2, lighting_scale=0.5, pose_scale=2.0,
        factors=("light_direction", "sheet_xy"), batch=32, max_steps=40, video=False,
        rules=dataclasses.replace(PlannerRules(), max_turn_deg=5.0, press_step=None),
    )  # fmt: skip
    assert _cfg(*flags) == expect
    assert _cfg(*fields) == expect
    assert _cfg(*(a for f in fields for a in ("--set", f))) == expect
    # Overrides before and after the flags; --set and the positional ones after the shorthands.
    assert _cfg("seeds=8", "--no-video", "--seeds", "3", "max_steps=40") == dataclasses.replace(
        EvalConfig(), seeds=8, video=False, max_steps=40
    )


@pytest.mark.parametrize(
    ("flags", "fields", "rules"),
    [
        (["--rules", "none"], ["rules=none"], PlannerRules.none()),
        (["--rules", "default"], ["rules=default"], PlannerRules()),
        (
            ["--rules", "none", "--rules", "safety_box=on"],
            ["rules=none", "rules.safety_box=on"],
            dataclasses.replace(PlannerRules.none(), safety_box=True),
        ),
    ],
)
def test_rules_none_is_the_preset_either_way(flags, fields, rules):
    assert _cfg(*flags) == _cfg(*fields) == EvalConfig(rules=rules)


def test_rules_overrides_start_from_the_checkpoints_rules(tmp_path):
    own = PlannerRules(
        max_turn_deg=5.0, lift_above_press=0.003, lift_at_end=None, lead_on=None, approach=None
    )
    save_fake_checkpoint(tmp_path / "run", dataclasses.replace(tiny_policy_config(), rules=own))
    run = tmp_path / "run"
    assert eval_config(["seeds=2"], run).rules is None  # the checkpoint's own, when loaded
    assert eval_config(["rules.press_step=none"], run).rules == dataclasses.replace(
        own, press_step=None
    )
    assert eval_config(["rules=none"], run).rules == PlannerRules.none()
    assert eval_config(["rules=default"], run).rules == PlannerRules()
    # Without a checkpoint, over the defaults; a bad override fails before any is read.
    assert eval_config(["rules.press_step=none"]).rules.max_turn_deg == 3.3
    with pytest.raises(ConfigError, match=r"rules\.press='maybe': expected true or false"):
        eval_config(["rules.press=maybe"], tmp_path / "missing")
    with pytest.raises(CheckpointError, match="does not exist"):
        eval_config(["rules.press=false"], tmp_path / "missing")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["sedes=3"], "unknown config field 'sedes'; valid fields: seeds, first_seed, "),
        (["--rules", "turn=3"], "unknown config field 'rules.turn'; valid fields of rules: "
         "press, press_step, "),
        (["--seeds", "abc"], "seeds='abc': expected an int"),
        (["rules.press=maybe"], "rules.press='maybe': expected true or false"),
        (["rules=all"], "rules='all': rules is a section; give one of its presets (default, "
         "none), or its fields"),
        (["--factor", "nope"], "unknown perturbation factor(s) ['nope']: choose among "),
        (["seeds"], "override 'seeds': expected FIELD=VALUE"),
        (["--seeds", "0"], "EvalConfig.seeds=0: must be an integer >= 1"),
        (["--expert", "--rules", "none"], "rules.* (--rules) are the learned policy's planner "
         "rules: drop them with --expert"),
        (["--expert", "rules.max_turn_deg=5"], "rules.* (--rules) are the learned policy's"),
    ],
)  # fmt: skip
def test_a_bad_override_is_one_line_and_exit_1(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.run_main(eval_cli.main, [*argv, "--no-progress"])
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert err.startswith(f"error: {message}") and err.count("\n") == 1, err
    assert "Traceback" not in err
