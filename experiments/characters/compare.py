"""Completion per character of several evaluations side by side, as a Markdown table.

    python experiments/characters/compare.py NAME=REPORT_DIR [NAME=REPORT_DIR ...]

Each REPORT_DIR is an `eval --out` folder (its report.json). Rows are the characters of the
first report, in its order; per report, nominal and perturbed completed/episodes, then the
report's pooled rate with its 95 % Wilson interval, and how many characters completed on
more than half of their nominal seeds.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _load(arg: str) -> tuple[str, dict]:
    name, _, folder = arg.partition("=")
    if not folder:
        raise SystemExit(f"error: {arg!r}: give NAME=REPORT_DIR")
    path = Path(folder) / "report.json"
    if not path.is_file():
        raise SystemExit(f"error: {path} does not exist: give an `eval --out` folder")
    return name, json.loads(path.read_text())


def _count(entry: dict, condition: str) -> str:
    s = entry[condition]["summary"]
    return f"{round(s['completion_rate'] * s['n'])}/{s['n']}"


def table(reports: list[tuple[str, dict]]) -> str:
    """The Markdown table of `reports` ((name, report.json) pairs)."""
    head = "| character | strokes | " + " | ".join(
        f"{n} nominal | {n} perturbed" for n, _ in reports
    )
    lines = [head + " |", "| --- | ---: |" + " ---: | ---: |" * len(reports)]
    first = reports[0][1]["per_character"]
    for char, entry in first.items():
        cells = []
        for _, r in reports:
            e = r["per_character"].get(char)
            cells += [_count(e, "nominal"), _count(e, "perturbed")] if e else ["", ""]
        lines.append(f"| {char} | {entry['strokes']} | " + " | ".join(cells) + " |")
    pooled, most = [], []
    for _, r in reports:
        for cond in ("nominal", "perturbed"):
            s = r["summary"][cond]
            lo, hi = s["completion_ci95"]
            k = round(s["completion_rate"] * s["n"])
            pooled.append(f"{k}/{s['n']} {s['completion_rate']:.2f} [{lo:.2f}, {hi:.2f}]")
        half = sum(
            e["nominal"]["summary"]["completion_rate"] > 0.5 for e in r["per_character"].values()
        )
        most += [f"{half}/{len(r['per_character'])}", ""]
    lines.append("| all | | " + " | ".join(pooled) + " |")
    lines.append("| characters completed on most nominal seeds | | " + " | ".join(most) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("reports", nargs="+", metavar="NAME=REPORT_DIR")
    print(table([_load(a) for a in parser.parse_args().reports]))


if __name__ == "__main__":
    main()
