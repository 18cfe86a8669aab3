"""`calligrax VERB [ARGS]` (the installed command, or `python -m calligrax`): one command per verb.

Each verb runs the `main()` of `python -m calligrax.VERB` with the rest of the arguments.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence

from calligrax import cli
from calligrax.data import commands, generate
from calligrax.errors import ConfigError
from calligrax.eval import __main__ as eval_cli
from calligrax.eval import write
from calligrax.train import __main__ as train_cli
from calligrax.world import cell

VERBS: dict[str, tuple[Callable[[Sequence[str] | None], int], str]] = {
    "train": (train_cli.main, "train the policy (generates missing demonstrations first)"),
    "eval": (eval_cli.main, "closed-loop evaluation of a checkpoint or of the expert"),
    "write": (write.main, "the learned policy writes one character to a PNG"),
    "expert": (cell.main, "the scripted expert writes one character to a PNG"),
    "demos": (generate.main, "record expert demonstrations to MCAP"),
    "data": (commands.main, "check demonstrations or draw their contact sheet"),
}
"""verb -> (its `main`, one line of help)."""


def usage() -> str:
    """The help text: the verbs, one line each."""
    lines = [f"  {verb:<8}{text}" for verb, (_, text) in VERBS.items()]
    return "\n".join(
        ["usage: calligrax VERB [ARGS]  (calligrax VERB --help for its options)", "", *lines]
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the verb `argv[0]` with the other arguments; returns its exit code."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(usage(), file=sys.stdout if args else sys.stderr)
        return 0 if args else 2
    verb, *rest = args
    if verb not in VERBS:
        raise ConfigError(f"unknown verb {verb!r}: expected one of {', '.join(VERBS)}")
    return VERBS[verb][0](rest)


def run() -> None:
    """The console script `calligrax`: `main` with one-line errors (`cli.run_main`)."""
    cli.run_main(main)


if __name__ == "__main__":
    run()
