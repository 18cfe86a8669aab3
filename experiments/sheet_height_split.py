"""Perturbed completion of an evaluation split by how high each seed's sheet sat.

    python experiments/sheet_height_split.py runs/<run>/eval-<stamp>/report.json [--edge 0.25]

Reads a `calligrax.eval` report.json and prints, per character, the perturbed completion rate
over the seeds whose sheet height offset was above +edge mm, within +-edge mm and below -edge
mm (the split of docs/decisions.md#compliant-pen), with the number of seeds in each bin.
"""

from __future__ import annotations

import argparse
import json
import sys


def split(report: dict, edge_mm: float) -> list[str]:
    """The markdown table: a row per height bin, a column per character."""
    chars = report["characters"]
    per = report["per_character"]
    bins = (
        (f"higher than +{edge_mm:g} mm", lambda z: z > edge_mm),
        (f"within ±{edge_mm:g} mm", lambda z: -edge_mm <= z <= edge_mm),
        (f"lower than −{edge_mm:g} mm", lambda z: z < -edge_mm),
    )
    lines = [
        "| sheet height offset | seeds | " + " | ".join(chars) + " |",
        "| --- | ---: |" + " ---: |" * len(chars),
    ]
    for label, inside in bins:
        seeds = {
            e["seed"]
            for e in per[chars[0]]["perturbed"]["episodes"]
            if inside(e["paper_offset_mm"][2])
        }
        cells = []
        for c in chars:
            eps = [e for e in per[c]["perturbed"]["episodes"] if e["seed"] in seeds]
            rate = sum(bool(e["completion"]) for e in eps) / len(eps) if eps else float("nan")
            cells.append(f"{rate:.2f}")
        lines.append(f"| {label} | {len(seeds)} | " + " | ".join(cells) + " |")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("report", help="a calligrax.eval report.json")
    parser.add_argument("--edge", type=float, default=0.25, help="half width of the middle bin, mm")
    args = parser.parse_args()
    try:
        with open(args.report, encoding="utf-8") as f:
            report = json.load(f)
    except (OSError, ValueError) as err:
        print(f"error: {args.report}: {err}", file=sys.stderr)
        return 1
    print("\n".join(split(report, args.edge)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
