"""Learning curves of reuse runs as markdown: ``python -m npmp_studio.reuse.report RUN_DIR...``
(each a ``train-reuse`` output folder with ``curve.json`` and ``policy.pt``)."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def curve_markdown(run_dirs: list[Path]) -> str:
    lines = ["| run | steps | return | episode (s) | task metric |", "|---|---|---|---|---|"]
    for run in run_dirs:
        curve_path = run / "curve.json"
        if not curve_path.is_file():
            raise FileNotFoundError(f"{curve_path}: no learning curve (is {run} a train-reuse folder?)")
        for row in json.loads(curve_path.read_text()):
            if "success_rate" in row:
                attempted = row.get("targets_attempted")
                if attempted is None:  # curves written before the count was recorded
                    tail = f", success rate {row['success_rate']:.0%}"
                else:
                    tail = f", {row['success_rate']:.0%} of {attempted} attempted" if attempted else ", none attempted"
                metric = f"targets reached {row['reached_per_episode']:.1f} per episode{tail}"
            else:
                metric = f"mean abs speed error {row['mean_abs_speed_error_mps']:.2f} m/s"
            lines.append(f"| {run.name} | {row['steps']} | {row['return']:.1f} | {row['episode_s']:.2f} | {metric} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        print("usage: python -m npmp_studio.reuse.report RUN_DIR...", file=sys.stderr)
        return 2
    try:
        print(curve_markdown([Path(a) for a in argv]))
    except FileNotFoundError as error:
        print(error, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
