"""Do the shipped expert records still describe their nominals on today's references?

    python -m npmp_studio.experts.audit [--summary assets/experts.json] [--references assets/references.h5] [--nominals assets/experts]
    OPENBLAS_NUM_THREADS=1 python -m npmp_studio.experts.audit --laws --json OUT.json [--shard K/N]   # minutes: the noisy rollouts too

A record's ``normalized_length`` and ``mean_reward`` are those of the MPC run whose executed
states are the clip's shipped nominal, scored against the reference as it was when the run was
made. The summary stores no version of that reference, so a reference changed afterwards (a
polish, a repair) leaves records, relative returns and the datasets' experts silently stale.
This module scores each nominal's stored states against the reference as it is now (no
simulation: the walker is placed on each stored state; only the last step, which has no frame
to be placed at, is stepped from the one before) and names every record that no longer agrees.

``--laws`` also runs each working expert's law as the app and the datasets use it (fitted
along the shipped nominal, float16 controls and float32 states, with its stored LQR weights)
on the record's reported seeds, closed and open loop, and compares the fall rates and mean
rewards with the record's, which were measured on the stage's float64 run.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from npmp_studio.clips.library import ClipLibrary
from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.experts.nominal import load_nominal, nominal_path
from npmp_studio.experts.quality import load_summary
from npmp_studio.sim.env import TrackingEnv
from npmp_studio.sim.reference import ReferenceFeatures

REWARD_TOLERANCE = 5e-4
"""Records round the mean reward to 1e-4 and nominals store float32 states; on the shipped
library every working record agrees to < 1e-4 (docs/RESULTS.md), a changed reference by far more."""


@dataclass(frozen=True)
class NominalScore:
    rewards: np.ndarray
    """(S,) the comic reward after each of the nominal's steps, against the reference."""
    termination_errors: np.ndarray
    clip_steps: int
    """The clip's control steps (an episode's length)."""

    @property
    def normalized_length(self) -> float:
        """Nominal steps / the clip's control steps."""
        return len(self.rewards) / self.clip_steps

    @property
    def mean_reward(self) -> float:
        return float(np.mean(self.rewards)) if len(self.rewards) else 0.0


@dataclass(frozen=True)
class RecordCheck:
    clip: str
    recorded_reward: float
    rescored_reward: float
    recorded_length: float
    rescored_length: float
    max_termination_error: float
    problem: str
    """Empty when the record agrees with its nominal on today's reference."""


def score_nominal(reference: ReferenceTrajectory, states: np.ndarray, controls: np.ndarray) -> NominalScore:
    """The rewards the nominal ``states`` ((S + 1, nq + nv + nu)) earn against ``reference``,
    as the MPC run that executed them scored them (reward after each step, at the next frame)."""
    env = TrackingEnv(ReferenceFeatures.from_trajectory(reference))
    nq, nv = env.model.nq, env.model.nv
    steps = min(len(controls), env.last_step)
    rewards, errors = [], []
    for t in range(1, steps + 1):
        if t < env.last_step:
            state = states[t].astype(float)
            env.place(state[:nq], state[nq:nq + nv], state[nq + nv:], t, controls[t - 1].astype(float))
            terms = env.reward_terms()
        else:  # the clip's last frame has no step to be placed at: step there from the one before
            state = states[t - 1].astype(float)
            previous = controls[t - 2] if t >= 2 else controls[t - 1]
            env.place(state[:nq], state[nq:nq + nv], state[nq + nv:], t - 1, previous.astype(float))
            terms = env.step(controls[t - 1].astype(float)).terms
        rewards.append(terms.reward)
        errors.append(terms.termination_error)
    return NominalScore(np.array(rewards), np.array(errors), env.last_step)


def check_record(record: dict, reference: ReferenceTrajectory, states: np.ndarray, controls: np.ndarray) -> RecordCheck:
    """Compare one record with its nominal scored on ``reference``. A working record must agree
    in length and mean reward; a truncated run (not working) in length only, since its record's
    mean also counts the reward of the step that terminated, which the nominal does not keep."""
    score = score_nominal(reference, states, controls)
    problems = []
    if abs(score.normalized_length - record["normalized_length"]) > 1.0 / score.clip_steps:
        problems.append(f"normalised length {record['normalized_length']:.4f} recorded, the nominal covers {score.normalized_length:.4f}")
    if record.get("working", record["normalized_length"] >= 1.0):
        if abs(score.mean_reward - record["mean_reward"]) > REWARD_TOLERANCE:
            problems.append(f"mean reward {record['mean_reward']:.4f} recorded, {score.mean_reward:.4f} on today's reference")
        if score.termination_errors.size and score.termination_errors.max() > 0.3:
            problems.append(f"the nominal passes dm_control's termination threshold (error {score.termination_errors.max():.3f} > 0.3)")
    if record.get("category") not in (None, reference.info.category):
        problems.append(f"category {record['category']!r} recorded, the library says {reference.info.category!r}")
    return RecordCheck(record["clip"], record["mean_reward"], score.mean_reward, record["normalized_length"],
                       score.normalized_length, float(score.termination_errors.max(initial=0.0)), "; ".join(problems))


def audit(records: list[dict], references_path: Path, nominal_dir: Path) -> list[RecordCheck]:
    """Every record checked; a record whose clip is not in the library or has no nominal file is
    a problem of its own (named), not skipped."""
    library = ClipLibrary(references_path)
    names = set(library.names())
    checks = []
    for record in records:
        clip = record["clip"]
        if clip not in names:
            checks.append(RecordCheck(clip, record["mean_reward"], float("nan"), record["normalized_length"], float("nan"),
                                      float("nan"), f"not a clip of {references_path}"))
            continue
        if not nominal_path(nominal_dir, clip).is_file():
            checks.append(RecordCheck(clip, record["mean_reward"], float("nan"), record["normalized_length"], float("nan"),
                                      float("nan"), f"no nominal {nominal_path(nominal_dir, clip)}"))
            continue
        states, controls = load_nominal(nominal_dir, clip)
        checks.append(check_record(record, library.load(clip), states, controls))
    return checks


def law_check(record: dict, reference: ReferenceTrajectory, nominal_dir: Path, work_dir: Path, rollouts: int = 20) -> dict:
    """The shipped law's noise numbers on the reported seeds (0..rollouts-1) beside the record's."""
    from npmp_studio.experts.feedback import evaluate
    from npmp_studio.experts.nominal import find_expert
    from npmp_studio.experts.stage import NOISE_LEVELS

    expert, _ = find_expert(record["clip"], work_dir=work_dir, nominal_dir=nominal_dir)
    states, controls = load_nominal(nominal_dir, record["clip"])
    result = {"clip": record["clip"]}
    for noise in map(str, NOISE_LEVELS):
        closed = evaluate(reference, expert.policy, controls, states[0], float(noise), rollouts)
        opened = evaluate(reference, expert.policy, controls, states[0], float(noise), rollouts, feedback=False)
        result[noise] = {"fall_rate": [record["noise"][noise]["fall_rate"], closed.fall_rate],
                         "mean_reward": [record["noise"][noise]["mean_reward"], round(closed.mean_reward, 4)],
                         "open_loop_fall_rate": [record["open_loop"][noise]["fall_rate"], opened.fall_rate],
                         "open_loop_mean_reward": [record["open_loop"][noise]["mean_reward"], round(opened.mean_reward, 4)]}
    levels = [result[noise] for noise in map(str, NOISE_LEVELS)]
    falls = [abs(a - b) * rollouts for level in levels for a, b in (level["fall_rate"], level["open_loop_fall_rate"])]
    rewards = max(abs(a - b) for a, b in (level["mean_reward"] for level in levels))
    result["agreement"] = ("identical" if max(falls) < 0.5 and rewards <= REWARD_TOLERANCE
                           else "same falls" if max(falls) < 0.5 else f"falls differ by up to {round(max(falls))} of {rollouts}")
    return result


def remeasured_record(record: dict, reference: ReferenceTrajectory, nominal_dir: Path, work_dir: Path, reason: str) -> dict:
    """``record`` measured again, its nominal and law as they are, against ``reference`` (e.g. the
    clip's reference after a polish moved it by a few millimetres): length and mean reward of the
    nominal, the law's and open loop's noise numbers on the reported seeds. The numbers it had
    are kept under ``remeasured.before``; the rest of the record (tuning, selection) is of the
    reference it was made on, which ``reason`` says."""
    states, controls = load_nominal(nominal_dir, record["clip"])
    score = score_nominal(reference, states, controls)
    law = law_check(record, reference, nominal_dir, work_dir)
    levels = [key for key in record["noise"]]
    new = dict(record)
    new["normalized_length"] = round(score.normalized_length, 4)
    new["mean_reward"] = round(score.mean_reward, 4)
    new["noise"] = {level: {"fall_rate": law[level]["fall_rate"][1], "mean_reward": law[level]["mean_reward"][1]} for level in levels}
    new["open_loop"] = {level: {"fall_rate": law[level]["open_loop_fall_rate"][1],
                                "mean_reward": law[level]["open_loop_mean_reward"][1]} for level in levels}
    new["working"] = bool(score.normalized_length >= 1.0 and score.termination_errors.max(initial=0.0) <= 0.3)
    new["remeasured"] = {"reason": reason, "before": {key: record[key] for key in
                                                      ("normalized_length", "mean_reward", "noise", "open_loop", "working")
                                                      if key in record}}
    return new


def main(argv: list[str] | None = None) -> int:
    from npmp_studio.facade import DEFAULT_EXPERT_NOMINALS, DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES

    parser = argparse.ArgumentParser(description="Check that the expert records agree with their nominals on today's references.")
    parser.add_argument("--summary", type=Path, default=DEFAULT_EXPERTS_SUMMARY)
    parser.add_argument("--references", type=Path, default=DEFAULT_REFERENCES)
    parser.add_argument("--nominals", type=Path, default=DEFAULT_EXPERT_NOMINALS)
    parser.add_argument("--laws", action="store_true", help="also run each working law on its record's reported seeds (minutes)")
    parser.add_argument("--json", type=Path, help="with --laws: write each clip's law check here (resumable)")
    parser.add_argument("--shard", default="0/1", help="with --laws: K/N, every N-th working record from the K-th")
    parser.add_argument("--remeasure", nargs="+", metavar="CLIP",
                        help="rewrite these clips' records in --summary, measured again on --references (nominals kept)")
    parser.add_argument("--reason", default="", help="with --remeasure: why (kept in each record)")
    args = parser.parse_args(argv)
    try:
        shard, shards = (int(part) for part in args.shard.split("/"))
        if not 0 <= shard < shards:
            raise ValueError
    except ValueError:
        parser.error(f"--shard {args.shard!r}: expected K/N with 0 <= K < N, e.g. 0/2")
    records = load_summary(parser, args.summary, ("clip", "mean_reward", "normalized_length"))
    if not args.references.is_file():
        parser.error(f"{args.references}: no such file (a references library)")
    if not args.nominals.is_dir():
        parser.error(f"{args.nominals}: no such folder (the experts' nominals)")
    if args.remeasure:
        unknown = sorted(set(args.remeasure) - {r["clip"] for r in records})
        if unknown:
            parser.error(f"--remeasure: no record in {args.summary} for {', '.join(unknown)}")
        if not args.reason:
            parser.error("--remeasure needs --reason (what changed the references)")
        records = _remeasure(records, args)
    checks = audit(records, args.references, args.nominals)
    stale = [c for c in checks if c.problem]
    working = {r["clip"] for r in records if r.get("working", r["normalized_length"] >= 1.0)}
    worst = max((abs(c.rescored_reward - c.recorded_reward) for c in checks if not c.problem and c.clip in working), default=0.0)
    print(f"{len(checks) - len(stale)} of {len(checks)} records agree with their nominals on {args.references} "
          f"(largest mean-reward difference of a working one {worst:.5f})")
    for check in stale:
        print(f"  {check.clip}: {check.problem}")
    if args.laws:
        _check_laws(records, args, shard, shards)
    return 1 if stale else 0


def _remeasure(records: list[dict], args) -> list[dict]:
    from npmp_studio.atomic import write_json
    from npmp_studio.facade import REPO_ROOT

    library = ClipLibrary(args.references)
    chosen = set(args.remeasure)
    updated = [remeasured_record(r, library.load(r["clip"]), args.nominals, REPO_ROOT / "runs" / "experts", args.reason)
               if r["clip"] in chosen else r for r in records]
    write_json(args.summary, updated)  # atomically: a temporary file renamed
    for record in updated:
        if record["clip"] in chosen:
            before = record["remeasured"]["before"]
            print(f"  remeasured {record['clip']}: mean reward {before['mean_reward']:.4f} -> {record['mean_reward']:.4f}, falls "
                  + ", ".join(f"{level} {before['noise'][level]['fall_rate']:.2f} -> {record['noise'][level]['fall_rate']:.2f}"
                              for level in record["noise"]) + ("" if record["working"] else "; NOT WORKING"))
    return updated


def _check_laws(records: list[dict], args, shard: int, shards: int) -> None:
    from npmp_studio.atomic import write_json as write_json_atomic
    from npmp_studio.facade import REPO_ROOT

    done = json.loads(args.json.read_text()) if args.json is not None and args.json.is_file() else {}
    library = ClipLibrary(args.references)
    working = [r for r in records if r.get("working", r["normalized_length"] >= 1.0)][shard::shards]
    for record in working:
        if record["clip"] not in done:
            done[record["clip"]] = law_check(record, library.load(record["clip"]), args.nominals, REPO_ROOT / "runs" / "experts")
            if args.json is not None:
                write_json_atomic(args.json, done)
        print(f"  law {record['clip']}: {done[record['clip']]['agreement']}", flush=True)
    counts: dict[str, int] = {}
    for clip in (r["clip"] for r in working):
        kind = done[clip]["agreement"].split(" by ")[0]
        counts[kind] = counts.get(kind, 0) + 1
    print(f"laws of {len(working)} working records on their reported seeds: "
          + ", ".join(f"{kind} {count}" for kind, count in sorted(counts.items())))


if __name__ == "__main__":
    raise SystemExit(main())
