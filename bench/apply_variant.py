"""Turn ``bench/risk_gains.py`` measurements of a feedback-law change into the tuning's format,
so ``python -m npmp_studio.experts.tuning --apply`` ships it, under the rule the clearance cost
was shipped by (docs/RESULTS.md, "Swing-foot clearance"): each clip keeps the changed law if it
fell less on the selection seeds (a tie keeps the shipped law), and the choice is written only if
the chosen laws' mean fall rate on the fresh seeds is lower than the shipped laws' at both noise
levels.

    python bench/apply_variant.py OUT.json SUFFIX MEASURED.json [MEASURED.json ...]
    python bench/apply_variant.py --per-clip [--name NAME] OUT.json SUFFIX MEASURED.json   # one clip, the nominal rule
    python -m npmp_studio.experts.tuning --apply OUT.json

``--name NAME`` (with ``--per-clip``) names the kept law outright, for a change that makes the
shipped law another candidate (e.g. ``--set position=1 ... stance=100``: default_risk_stance).

``--per-clip`` is for a change measured on a clip or two that already fall in few rollouts (a
mean over clips says little there): a clip keeps the change if it fell less on the selection
seeds and no more on the fresh seeds at either noise level, the rule ``bench/mpc_horizon.py``
ships a new nominal by.

``SUFFIX`` names the kept law (``<shipped kept>_<SUFFIX>``). It checks first that each
measurement's shipped law has the weights the shipped nominal carries, and warns where its falls
on the reported seeds differ from the record's.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

from npmp_studio.clips.build import write_json_atomic
from npmp_studio.experts.feedback import FeedbackConfig
from npmp_studio.experts.nominal import nominal_weights
from npmp_studio.experts.stage import NOISE_LEVELS, SELECTION_SEED
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY

NOMINAL_DIR = DEFAULT_EXPERTS_SUMMARY.parent / "experts"


def choose(measured: list[dict], records: dict[str, dict], suffix: str, per_clip: bool = False,
           name: str | None = None) -> tuple[list[dict], dict]:
    """The tuning-format results of the clips that keep the change, and the fresh-seed means."""
    kept, means = [], {"shipped": {}, "chosen": {}}
    for level in map(str, NOISE_LEVELS):
        means["shipped"][level] = means["chosen"][level] = 0.0
    for result in measured:
        clip, record = result["clip"], records[result["clip"]]
        shipped_weights = dataclasses.asdict(nominal_weights(NOMINAL_DIR, clip) or FeedbackConfig())
        if result["weights"] != shipped_weights:
            raise ValueError(f"{clip}: measured with the weights {result['weights']}, the shipped nominal carries {shipped_weights}")
        for level in map(str, NOISE_LEVELS):
            if result["shipped"][level]["fall_rate"] != record["noise"][level]["fall_rate"]:
                # the same law: the physics differs a little between MuJoCo releases, and a clip that falls
                # in most rollouts may lose or gain one
                print(f"warning: {clip}: the shipped law fell {result['shipped'][level]['fall_rate']} at {level} here, "
                      f"the record says {record['noise'][level]['fall_rate']}", file=sys.stderr)
        better = result["variant"]["selection_0.1"] < result["shipped"]["selection_0.1"]
        if per_clip:
            better = better and all(result["variant"][level]["fresh_fall_rate"] <= result["shipped"][level]["fresh_fall_rate"]
                                    for level in map(str, NOISE_LEVELS))
        chosen = result["variant" if better else "shipped"]
        for level in map(str, NOISE_LEVELS):
            means["shipped"][level] += result["shipped"][level]["fresh_fall_rate"] / len(measured)
            means["chosen"][level] += chosen[level]["fresh_fall_rate"] / len(measured)
        if not better:
            continue
        feedback = record.get("feedback", {})
        kept_name = name or f"{feedback.get('kept', 'default')}_{suffix}"
        weights = dataclasses.asdict(dataclasses.replace(FeedbackConfig(**result["weights"]), **result["changes"]))
        selection = dict(feedback.get("selection_fall_rates", {}))
        selection[kept_name] = result["variant"]["selection_0.1"]
        reported = {"default": feedback.get("default_noise", record["noise"]),
                    kept_name: {level: {key: result["variant"][level][key] for key in ("fall_rate", "mean_reward")}
                                for level in map(str, NOISE_LEVELS)}}
        fresh = {law: {level: result[key][level]["fresh_fall_rate"] for level in map(str, NOISE_LEVELS)}
                 for law, key in (("shipped", "shipped"), (kept_name, "variant"))}
        kept.append({"clip": clip, "kept": kept_name, "weights": weights, "selection": selection, "selection_seed": SELECTION_SEED,
                     "selection_noise": 0.1, "reported": reported,
                     # both laws on the same seeds (the selection's more than the tuning's 20 with --selection-rollouts)
                     "variant_selection": {"rollouts": result.get("selection_rollouts", 20), "shipped": result["shipped"]["selection_0.1"],
                                           kept_name: result["variant"]["selection_0.1"]},
                     "variant_fresh": {"seed": result["fresh_seed"], "rollouts": result.get("fresh_rollouts", 40), **fresh}})
    return kept, means


def main(argv: list[str]) -> int:
    per_clip = argv[:1] == ["--per-clip"]
    argv = argv[1:] if per_clip else argv
    name = None
    if per_clip and argv[:1] == ["--name"] and len(argv) > 1:
        name, argv = argv[1], argv[2:]
    if len(argv) < 3:
        print(__doc__, file=sys.stderr)
        return 2
    out, suffix = Path(argv[0]), argv[1]
    measured = [result for path in argv[2:] for result in json.loads(Path(path).read_text())]
    records = {record["clip"]: record for record in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text())}
    if name is not None and (len(measured) != 1 or name == "default"):
        print(f"--name names one clip's changed law (not 'default'); got {name!r} for {len(measured)} measurements", file=sys.stderr)
        return 2
    kept, means = choose(measured, records, suffix, per_clip, name)
    lower = all(means["chosen"][level] < means["shipped"][level] for level in means["chosen"])
    if per_clip:
        lower = bool(kept)  # each kept clip passed the rule itself
    print(f"{len(kept)} of {len(measured)} clips keep the change; fresh-seed mean falls shipped -> chosen: "
          + ", ".join(f"{level}: {means['shipped'][level]:.3f} -> {means['chosen'][level]:.3f}" for level in means["chosen"]))
    if not lower:
        print("no clip passed the rule: nothing written" if per_clip else "not lower at both noise levels: nothing written")
        return 1
    write_json_atomic(out, kept)
    print(f"wrote {out}: " + ", ".join(f"{r['clip']} ({r['kept']})" for r in kept))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
