"""The experts' table for docs/RESULTS.md: ``python -m npmp_studio.experts.quality assets/experts.json``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

LOCOMOTION = ("walk", "run")


def settings_kept(record: dict) -> str:
    """Which MPC run the clip kept: "main" (the stage's settings, no other settings tried) or
    the body-position weight of the kept run, with every tried run's selection-seed falls."""
    nominal = record.get("nominal")
    if nominal is not None:  # a nominal from a probe's MPC run replaced the stage's
        changed = ", ".join(f"{key} {value:g}" for key, value in nominal["mpc"].items() if key != "horizon")
        return f"{nominal['source']}: {changed or 'the stage settings'}, horizon {nominal['mpc']['horizon']}"
    selection = record.get("selection")
    if selection is None:
        return "main"
    tried = ", ".join(
        f"{run['mpc']['body_positions']:g}: {run['selection']['0.05']['fall_rate']:.0%} / {run['selection']['0.1']['fall_rate']:.0%}"
        for run in selection["runs"].values()
    )
    return f"body positions {record['mpc_settings']['body_positions']:g} (selection-seed falls at 0.05 / 0.1, per weight: {tried})"


def weights_kept(record: dict) -> str:
    """The feedback law's LQR weights the clip keeps (``npmp_studio.experts.tuning``) and, where
    they are not the default, the default law's falls on the same reported seeds."""
    feedback = record.get("feedback")
    if feedback is None:
        return "default (not tuned)"
    # Where every candidate fell nearly always, the tuning ranked them by the time survived.
    by_survival = feedback.get("ranked_by") == "survival"
    if feedback["kept"] == "default":
        return "default (by time survived)" if by_survival else "default"
    base = feedback["default_noise"]
    how = "by time survived; " if by_survival else ""
    return f"{feedback['kept']} ({how}{base['0.05']['fall_rate']:.0%} / {base['0.1']['fall_rate']:.0%})"


def quality_markdown(records: list[dict]) -> str:
    lines = [
        "| clip | category | normalised length (MPC, no noise) | mean comic reward | fall rate / reward, noise 0.05: expert vs open loop "
        "| noise 0.1: expert vs open loop | MPC wall s | MPC settings kept | LQR weights kept (default's falls at 0.05 / 0.1) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(records, key=lambda r: r["clip"]):
        n, o = r["noise"], r["open_loop"]
        lines.append(
            f"| {r['clip']} | {r['category']} | {r['normalized_length']:.2f} | {r['mean_reward']:.3f} "
            f"| {n['0.05']['fall_rate']:.0%} / {n['0.05']['mean_reward']:.2f} vs {o['0.05']['fall_rate']:.0%} / {o['0.05']['mean_reward']:.2f} "
            f"| {n['0.1']['fall_rate']:.0%} / {n['0.1']['mean_reward']:.2f} vs {o['0.1']['fall_rate']:.0%} / {o['0.1']['mean_reward']:.2f} "
            f"| {r['mpc_wall_s']:.0f} | {settings_kept(r)} | {weights_kept(r)} |"
        )
    loco = [r for r in records if r["category"] in LOCOMOTION]
    whole = sum(r["normalized_length"] >= 1.0 for r in loco)
    robust_05 = sum(r["normalized_length"] >= 1.0 and r["noise"]["0.05"]["fall_rate"] == 0.0 for r in loco)
    robust_10 = sum(r["normalized_length"] >= 1.0 and r["noise"]["0.1"]["fall_rate"] == 0.0 for r in loco)
    mean_fall = lambda key, level: sum(r[key][level]["fall_rate"] for r in loco) / max(len(loco), 1)  # noqa: E731
    summary = [
        f"- Locomotion experts so far: {len(loco)}; MPC survives the whole episode: {whole}/{len(loco)}; the feedback "
        f"policy never falls in 20 rollouts at noise 0.05: {robust_05}/{len(loco)}, at 0.1: {robust_10}/{len(loco)}.",
        f"- Mean fall rate, expert vs open loop: noise 0.05 {mean_fall('noise', '0.05'):.0%} vs {mean_fall('open_loop', '0.05'):.0%}; "
        f"noise 0.1 {mean_fall('noise', '0.1'):.0%} vs {mean_fall('open_loop', '0.1'):.0%}.",
    ]
    summary.append(category_summary(records))
    return "\n".join(summary) + "\n\n" + "\n".join(lines) + "\n"


def category_summary(records: list[dict]) -> str:
    """One line: per category, experts that track the whole clip, and those that never fall in
    the 20 rollouts at noise 0.05 / 0.1, with the mean fall rates of the experts that track the
    whole clip (a truncated run's law falls in no rollout, or in all, over a few steps: noise of
    no meaning for the category)."""
    categories = sorted({r["category"] for r in records})
    parts = []
    for category in categories:
        chosen = [r for r in records if r["category"] == category]
        tracking = [r for r in chosen if r["normalized_length"] >= 1.0]
        robust = [sum(r["noise"][level]["fall_rate"] == 0.0 for r in tracking) for level in ("0.05", "0.1")]
        if tracking:
            falls = [sum(r["noise"][level]["fall_rate"] for r in tracking) / len(tracking) for level in ("0.05", "0.1")]
            mean = f"mean falls {falls[0]:.0%} / {falls[1]:.0%}"
        else:
            mean = "no expert tracks a whole clip"
        parts.append(f"{category} {len(chosen)} (whole clip {len(tracking)}, never falls {robust[0]} / {robust[1]}, {mean})")
    return f"- All {len(records)} experts by category (noise 0.05 / 0.1): " + "; ".join(parts) + "."


def load_summary(parser: argparse.ArgumentParser, path: Path, required: tuple[str, ...] = ("clip",)) -> list[dict]:
    """An experts summary's records, or the parser's error naming ``path`` and what is wrong."""
    if not path.is_file():
        parser.error(f"{path}: no such file (an experts summary from `npmp-studio experts`)")
    try:
        records = json.loads(path.read_text())
    except ValueError as error:
        parser.error(f"{path}: not JSON ({error})")
    if not isinstance(records, list) or not all(isinstance(r, dict) and set(required) <= r.keys() for r in records):
        parser.error(f"{path}: not an experts summary (a list of records with {', '.join(repr(k) for k in required)})")
    return records


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="The experts' table for docs/RESULTS.md.")
    parser.add_argument("summary", nargs="?", type=Path, default=Path("assets/experts.json"),
                        help="an experts summary (default: assets/experts.json)")
    records = load_summary(parser, parser.parse_args(argv).summary)
    print(quality_markdown(records))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
