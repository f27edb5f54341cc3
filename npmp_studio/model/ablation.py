"""The paper's comparison (Fig. 5) on our library: variants of the training configuration, each
trained (resumably) and evaluated by one-shot imitation in physics, train vs held-out.

    python -m npmp_studio.model.ablation --steps 3000 [--variants base lfpc beta_0.01 ...] [--base-config C.json]

Each variant is one change of the base configuration (the CPU preset, or ``--base-config``: a
data set made without mirror images needs a base with ``"mirror": false``).

Writes ``<root>/ablation.json`` and ``docs/ablation.svg`` and prints the markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from npmp_studio.atomic import write_json
from npmp_studio.model.config import CPU_PRESET, TrainConfig

VARIANTS: dict[str, dict] = {
    "base": {},
    "beta_0.001": {"beta": 0.001},
    "beta_0.01": {"beta": 0.01},
    "beta_1": {"beta": 1.0},
    "latent_20": {"latent_size": 20},
    "alpha_0": {"alpha": 0.0},
    "lfpc": {"objective": "lfpc"},
    "no_mirror": {"mirror": False},
}
"""The base is the CPU preset with the paper's beta 0.1, latent 60, alpha 0.95, BC, and the
mirrored rollouts."""


def variant_config(name: str, base: TrainConfig, steps: int) -> TrainConfig:
    changes = dict(VARIANTS[name])
    model_changes = {k: changes.pop(k) for k in ("latent_size", "alpha") if k in changes}
    return dataclasses.replace(base, model=dataclasses.replace(base.model, **model_changes), steps=steps, **changes)


SPLITS = ("trained_on", "held_out")


def paired_with_base(records: list[dict], base_records: list[dict], trained_clips: list[str]) -> dict:
    """Per clip against the base, on the clips both were trained on and that have an expert: how
    many a variant imitates better / worse (relative return), and the median difference. The
    medians of two variants can sit within the spread between clips; the pairs say whether one
    is better on most clips."""
    base = {r["clip"]: r["relative_return"] for r in base_records if r["relative_return"] is not None}
    trained = set(trained_clips)
    differences = [r["relative_return"] - base[r["clip"]] for r in records
                   if r["clip"] in trained and r["clip"] in base and r["relative_return"] is not None]
    return {"clips": len(differences), "better": sum(d > 0 for d in differences), "worse": sum(d < 0 for d in differences),
            "median_difference": float(np.median(differences)) if differences else None}


def markdown_table(rows: list[dict]) -> str:
    lines = ["| variant | steps | train s | trained-on clips: norm. length / norm. return / rel. return | "
             "held out: norm. length / norm. return / rel. return | against the base, trained-on clips: better / worse "
             "(median rel. return difference) |", "|---|---|---|---|---|---|"]
    fmt = lambda v: "—" if v is None else f"{v:.2f}"  # noqa: E731
    for r in rows:
        cells = []
        for split in SPLITS:
            s = r[split]
            cells.append(f"{fmt(s['median_normalized_length'])} / {fmt(s['median_normalized_return'])} / "
                         f"{fmt(s['median_relative_return'])} ({s['clips']} clips, {s['clips_with_expert']} with an expert)")
        pairs = r.get("against_base")
        paired = "—" if not pairs or pairs["median_difference"] is None else (
            f"{pairs['better']} / {pairs['worse']} of {pairs['clips']} ({pairs['median_difference']:+.3f})")
        lines.append(f"| {r['variant']} | {r['steps']} | {r['train_time_s']:.0f} | {cells[0]} | {cells[1]} | {paired} |")
    return "\n".join(lines)


def report(root: Path, names: list[str], figure: Path) -> list[dict]:
    """Table rows and the figure from the runs' saved evaluations."""
    from npmp_studio.figures import grouped_bars_svg
    from npmp_studio.model.imitation import summarise
    from npmp_studio.model.train import load_model

    base_eval = root / "base" / "eval.json"
    base_records = json.loads(base_eval.read_text())["clips"] if base_eval.is_file() else None
    rows = []
    for name in names:
        if not (root / name / "eval.json").is_file():
            continue
        _, _, meta = load_model(root / name / "model.pt")
        records = json.loads((root / name / "eval.json").read_text())["clips"]
        row = {"variant": name, "steps": meta["steps"], "train_time_s": meta["train_time_s"], **summarise(records, meta["clips"])}
        if base_records is not None and name != "base":
            row["against_base"] = paired_with_base(records, base_records, meta["clips"])
        rows.append(row)
    write_json(root / "ablation.json", rows)
    series = {"trained-on clips": [r["trained_on"]["median_normalized_return"] for r in rows],
              "held out": [r["held_out"]["median_normalized_return"] for r in rows]}
    figure.write_text(grouped_bars_svg([r["variant"] for r in rows], series, "One-shot imitation: median normalised return", y_max=1.0))
    return rows


def main(argv: list[str] | None = None) -> int:
    import torch

    from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES, DEFAULT_REFERENCES_WORK, REPO_ROOT
    from npmp_studio.model.imitation import evaluate_library
    from npmp_studio.model.train import load_model, train

    parser = argparse.ArgumentParser(description="Train and evaluate the paper's ablations")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--dataset", type=Path, default=DEFAULT_REFERENCES_WORK.parent / "datasets")
    parser.add_argument("--root", type=Path, default=DEFAULT_REFERENCES_WORK.parent / "ablation")
    parser.add_argument("--figure", type=Path, default=REPO_ROOT / "docs" / "ablation.svg")
    parser.add_argument("--base-config", type=Path, default=None,
                        help="the base configuration the variants change (a TrainConfig JSON, e.g. a run's "
                             "config.json; default: the CPU preset); its steps are replaced by --steps")
    parser.add_argument("--report-only", action="store_true", help="tabulate the runs already evaluated")
    args = parser.parse_args(argv)
    try:
        base = TrainConfig.load(args.base_config) if args.base_config else CPU_PRESET
    except (OSError, ValueError, TypeError) as error:
        parser.error(f"--base-config {args.base_config}: {error}")
    torch.set_num_threads(int(os.environ.get("NPMP_THREADS", "2")))
    if not args.report_only:
        for name in args.variants:
            config = variant_config(name, base, args.steps)
            run_dir = args.root / name
            train(config, args.dataset, run_dir, progress=False)
            model, _, meta = load_model(run_dir / "model.pt")
            result = evaluate_library(model, DEFAULT_REFERENCES, DEFAULT_EXPERTS_SUMMARY, progress=False, trained_clips=meta["clips"])
            (run_dir / "eval.json").write_text(json.dumps(result, indent=1))
            print(f"{name}: {result['summary']}", flush=True)
    print(markdown_table(report(args.root, args.variants, args.figure)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
