"""`calligrax VERB [ARGS]` (the installed command, or `python -m calligrax`): one command per verb.

Each verb's command line is the module `python -m calligrax.VERB` runs: `calligrax/VERB.py`
(expert, demos, write) or `calligrax/VERB/__main__.py` (train, eval, data), whose `main(argv)`
parses the arguments (program name `calligrax VERB`) and calls the library; `calligrax VERB`
runs the same `main` with the rest of the arguments.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence

from calligrax import cli, demos, expert, write
from calligrax.data import __main__ as data_cli
from calligrax.errors import ConfigError
from calligrax.eval import __main__ as eval_cli
from calligrax.train import __main__ as train_cli

VERBS: dict[str, tuple[Callable[[Sequence[str] | None], int], str]] = {
    "train": (train_cli.main, "train the policy (generates missing demonstrations first)"),
    "eval": (eval_cli.main, "closed-loop evaluation of a checkpoint or of the expert"),
    "write": (write.main, "the learned policy writes one character to a PNG"),
    "expert": (expert.main, "the scripted expert writes one character to a PNG"),
    "demos": (demos.main, "record expert demonstrations to MCAP"),
    "data": (data_cli.main, "check demonstrations or draw their contact sheet"),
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
