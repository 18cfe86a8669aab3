"""Helpers of the experiments' tests: a script as a module, hand-made evaluation reports."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"


def load_script(relative: str, name: str):
    """The script `experiments/<relative>` imported as the module `name`."""
    spec = importlib.util.spec_from_file_location(name, EXPERIMENTS / relative)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def fake_report(chars: str, nominal, perturbed, seeds: int | None = None, path: str = "") -> dict:
    """A report.json (the fields the studies read) of `chars` whose episodes complete as
    `nominal` and `perturbed` say: one bool per episode, character by character, as many
    per character; `seeds` evaluation seeds (default that many)."""
    n = len(nominal) // len(chars)
    per_char = {
        c: {
            cond: {"episodes": [{"completion": bool(x)} for x in flags[i * n : (i + 1) * n]]}
            for cond, flags in (("nominal", nominal), ("perturbed", perturbed))
        }
        for i, c in enumerate(chars)
    }
    return {
        "characters": chars,
        "seeds": list(range(n if seeds is None else seeds)),
        "source": {"path": path},
        "per_character": per_char,
    }
