"""The experiments' scripts are no package: they import each other from their folder, which
these tests put on sys.path as running a script does (and this folder, for study_helpers)."""

from __future__ import annotations

import sys
from pathlib import Path

EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"
sys.path[:0] = [str(EXPERIMENTS), str(Path(__file__).parent)]
