"""The library's quality table (docs/RESULTS.md) from an import report.

``python -m npmp_studio.clips.quality assets/library_report.json`` prints it as Markdown.
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

MEAN_ERROR_BAR_CM = 3.0
PENETRATION_BAR_CM = 1.0


def _source_rows(report: dict) -> dict[str, list[dict]]:
    rows: dict[str, list[dict]] = defaultdict(list)
    for record in report["clips"]:
        if not record.get("mirrored"):
            rows[record["source"]].append(record)
    return rows


def quality_markdown(report: dict) -> str:
    """Per source clip (its snippets pooled, frame-weighted) and a summary."""
    lines = [
        "| source | format | category | split | snippets | frames | mean kp err (cm) | max kp err (cm) "
        "| max penetration (cm) | foot skate (cm/s) | clamped frames | joints most at limit |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    passing, total, failures = 0, 0, []
    for source, records in sorted(_source_rows(report).items()):
        frames = np.array([r["frames"] for r in records], dtype=float)
        mean_error = float(np.average([r["mean_keypoint_error_cm"] for r in records], weights=frames))
        max_error = max(r["max_keypoint_error_cm"] for r in records)
        penetration = max(r["max_foot_penetration_cm"] for r in records)
        skate = float(np.average([r["foot_skate_cm_per_s"] for r in records], weights=frames))
        clamped = sum(r["clamped_frames"] for r in records)
        at_limit = records[0].get("notes", {}).get("joints_most_at_limit", {})
        limit_text = ", ".join(f"{k} {v:.0%}" for k, v in at_limit.items())
        ok = mean_error <= MEAN_ERROR_BAR_CM and penetration <= PENETRATION_BAR_CM
        passing += ok
        total += 1
        if not ok:
            failures.append(source)
        lines.append(
            f"| {source} | {records[0]['format']} | {records[0]['category']} | {records[0]['split']} | {len(records)} "
            f"| {int(frames.sum())} | {mean_error:.2f} | {max_error:.1f} | {penetration:.2f} | {skate:.1f} "
            f"| {clamped} | {limit_text} |"
        )
    errors = report.get("errors", [])
    summary = [
        f"- Source files imported: {total}; failed: {len(errors)}"
        + ("".join(f"\n  - {e['file']}: {e['error']}" for e in errors)),
        f"- Meeting both bars (mean keypoint error <= {MEAN_ERROR_BAR_CM} cm and max penetration <= "
        f"{PENETRATION_BAR_CM} cm): {passing}/{total} = {passing / max(total, 1):.0%}",
        f"- Not meeting them: {', '.join(failures) if failures else 'none'}",
        f"- Library clips (snippets): {len(report['clips'])}; held out: "
        f"{sum(r['split'] == 'held_out' for r in report['clips'])}",
    ]
    return "\n".join(summary) + "\n\n" + "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    path = Path(argv[0]) if argv else Path("assets/library_report.json")
    print(quality_markdown(json.loads(path.read_text())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
