"""Shared CLI plumbing: one-line errors and non-zero exits, never tracebacks for user mistakes."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from calligrax import _platform
from calligrax.errors import CalligraxError


class ArgumentParser(argparse.ArgumentParser):
    """argparse that reports a wrong flag in one line and exits 2."""

    def error(self, message: str) -> None:  # noqa: D102
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def add_overrides(parser: argparse.ArgumentParser, help_set: str) -> None:
    """Adds the config overrides every command takes: repeatable `--set FIELD=VALUE` and
    positional `FIELD=VALUE` (parse with `parse_intermixed_args` to allow them among flags)."""
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help=help_set)
    parser.add_argument("overrides", nargs="*", metavar="FIELD=VALUE", help="as --set")


def add_rules(parser) -> None:
    """Adds the repeatable `--rules FIELD=VALUE|none|default` of the commands that run a learned
    policy (`rules_overrides` turns its values into config overrides)."""
    parser.add_argument(
        "--rules",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="rules.FIELD=VALUE: a planner rule over the checkpoint's (PlannerRules), e.g. "
        "--rules max_turn_deg=5 or press_step=none; `--rules none` (rules=none) switches every "
        "rule off (the learned policy alone), `--rules default` (rules=default) the defaults",
    )


def rules_overrides(values: Sequence[str]) -> list[str]:
    """`--rules` values as config overrides: `rules=none|default`, else `rules.FIELD=VALUE`."""
    return [f"rules={r}" if r in ("none", "default") else f"rules.{r}" for r in values]


def run_main(
    main: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None = None
) -> None:
    """Runs `main`, turning a `CalligraxError` into one line on stderr and exit code 1, and
    Ctrl-C into "interrupted" and exit code 130, SIGTERM into "terminated" and 143
    (`_platform.exit_interrupted`), once what was half-written is cleaned up."""
    _platform.take_interrupts()
    try:
        code = main(argv)
    except CalligraxError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt as err:
        _platform.exit_interrupted(isinstance(err, _platform.Terminated))
    sys.exit(code or 0)
