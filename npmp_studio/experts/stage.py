"""Experts over a references library: MPC, feedback gains, noise evaluation; resumable.

Two cached stages per clip, each written atomically so a killed run resumes where it stopped:

- ``<work_dir>/<clip>.npz``: the iLQR MPC run from the clip start (what it executed: states,
  controls; the slow part, minutes per clip);
- ``<work_dir>/feedback/<clip>.npz``: the TVLQR gains along that run and 20 rollouts per noise
  level of the feedback policy and of the open-loop controls, keyed by the feedback settings (a
  change refits the gains without rerunning the MPC).

- ``<work_dir>/candidates/<mpc key>/``: the same two stages under other MPC settings
  (``ExpertConfig.candidates``), run for a clip whose expert fell in a noisy rollout;
- ``<work_dir>/selection/<clip>.json``: which settings the clip keeps. Every working run is
  evaluated on selection seeds (not the reported ones, so the reported numbers of the kept run
  are not the maximum of noisy estimates) and the run that falls least is kept.

``assets/experts.json`` gets one record per clip done (``{clip, category, normalized_length,
mean_reward, noise: {"0.05": {fall_rate, mean_reward}, "0.1": ...}, open_loop: {...}, working}``,
the kept run's; a clip that tried other settings also has ``mpc_settings`` and ``selection``);
each nominal (states float32, controls float16) goes to ``assets/experts/<clip>.npz`` for the later
stages. The gains (4 MB a clip) stay in the work folder, read by :func:`load_expert`.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from npmp_studio.atomic import save_npz, write_json
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.experts.feedback import FeedbackConfig, FeedbackPolicy, evaluate, linearise, lqr_gains, sanitise_jacobians
from npmp_studio.experts.ilqr import ILQRConfig
from npmp_studio.experts.mpc import run_expert
from npmp_studio.humanoid import load_humanoid
from npmp_studio.parallel import run_jobs

NOISE_LEVELS = (0.05, 0.1)
FEEDBACK_VERSION = 2
"""Bumped when the feedback law or its evaluation changes (2: contact-straddling Jacobians
replaced); cached feedback of another version is refitted."""


SELECTION_SEED = 1000
"""First seed of the selection rollouts (the reported ones use seeds 0..rollouts-1)."""

DEFAULT_CANDIDATES = (ILQRConfig(body_positions=0.0), ILQRConfig(body_positions=30.0))
"""No single weight of the body-position term suits every clip: round 2's MPC (no term) kept
cmu_007_01 upright in every noisy rollout where round 3's (weight 10) fell in 35%, while the
term fixed five other clips (docs/RESULTS.md). So each falling clip tries these as well."""


@dataclass(frozen=True)
class ExpertConfig:
    mpc: ILQRConfig = field(default_factory=ILQRConfig)
    feedback: FeedbackConfig = field(default_factory=FeedbackConfig)
    rollouts: int = 20
    max_steps: int | None = None
    """Stop the MPC after this many steps (small runs for tests); None: the whole clip."""
    candidates: tuple[ILQRConfig, ...] = DEFAULT_CANDIDATES
    """Other MPC settings tried for a clip (see ``candidates_only_if_falling``); the clip keeps
    the run whose expert falls least on the selection seeds. Empty: the main settings only."""
    candidates_only_if_falling: bool = True
    """Try the candidates only for clips whose main expert fell in a reported noisy rollout
    (False: for every clip)."""
    selection_margin_falls: int = 3
    """A candidate replaces the main run only if it fell in at least this many fewer of the
    selection rollouts (both noise levels together). One fall in 40 is sampling noise (the
    binomial spread at a 15% fall rate is ~2 falls); the first selection without a margin kept
    deepmimic_stealthy_walk's round-2 run for one fall fewer, at a much lower tracking reward
    (0.58 against 0.82)."""
    selection_survival_regime: float | None = 0.9
    """Where every competing run falls in at least this share of the selection rollouts at the
    highest noise level, they are ranked by the mean share of the clip their selection rollouts
    survive (both levels), not by falls: there the falls tie within a rollout or two, and a run
    that holds the body up longer gives the datasets more of the clip (as ``TuningConfig.
    survival_regime`` ranks laws, and ``bench/mpc_horizon.py`` nominals). None: by falls only."""
    selection_margin_survival: float = 0.03
    """In that regime a candidate replaces the main run only if it survives at least this much
    longer (a share of the clip, the mean over both levels), about the largest standard error of
    that mean over 20 rollouts a level measured on four always-falling clips' shipped laws
    (0.007-0.032; docs/RESULTS.md, "A survival rule for the experts that always fall")."""
    selection_rollouts: int | None = None
    """Selection rollouts per noise level for each run (None: ``rollouts``). The walks' stray
    falls of 0.5-3% want hundreds to tell runs apart (docs/RESULTS.md)."""
    selection_seed: int = SELECTION_SEED
    """First selection seed. Seeds an earlier choice was made on favour what it chose; a new
    choice among runs that an earlier one picked from wants seeds of its own."""

    def for_candidate(self, mpc: ILQRConfig) -> ExpertConfig:
        """This configuration with ``mpc`` as its main MPC settings and no candidates."""
        return replace(self, mpc=mpc, candidates=())

    def mpc_key(self) -> str:
        text = json.dumps({"mpc": asdict(self.mpc), "max_steps": self.max_steps}, sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()[:12]

    def feedback_key(self) -> str:
        feedback = asdict(self.feedback)
        if not self.feedback.clearance:  # the clearance cost off: the key the caches fitted before it have
            for name in ("clearance", "clearance_height", "clearance_velocity", "clearance_single_support"):
                del feedback[name]
        if not self.feedback.stance:  # likewise the stance cost
            del feedback["stance"]
        if not self.feedback.balance:  # and the balance cost
            del feedback["balance"]
        text = json.dumps({"version": FEEDBACK_VERSION, "mpc": self.mpc_key(), "feedback": feedback,
                           "rollouts": self.rollouts}, sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()[:12]


def atomic_savez(path: Path, **arrays) -> None:
    save_npz(path, compressed=True, **arrays)


def mpc_for_clip(library_path: str | Path, name: str, config: ExpertConfig) -> dict:
    """The MPC run of one clip: its record (no noise yet), executed states and controls."""
    library = ClipLibrary(library_path)
    reference = library.load(name)
    extras = library.extras(name)
    run = run_expert(reference, extras["ctrl"].astype(float), extras["act0"].astype(float), config.mpc, max_steps=config.max_steps)
    record = {
        "clip": name,
        "category": reference.info.category,
        "normalized_length": round(run.normalized_length, 4),
        "mean_reward": round(float(np.mean(run.rewards)), 4),
        "mpc_wall_s": round(run.wall_s, 1),
    }
    survived = max(run.survived_steps, 1)
    return {"record": record, "states": run.states[: survived + 1], "controls": run.controls[:survived]}


def feedback_for_clip(library_path: str | Path, name: str, mpc_record: dict, states: np.ndarray, controls: np.ndarray,
                      config: ExpertConfig) -> dict:
    """TVLQR gains along the MPC run and the noise evaluation against open loop."""
    reference = ClipLibrary(library_path).load(name)
    body = load_humanoid()
    a, b, replaced = sanitise_jacobians(*linearise(body, states[:-1], controls))
    gains = lqr_gains(body, a, b, config.feedback, states)
    policy = FeedbackPolicy(states[:-1], controls, gains)
    record = {key: mpc_record[key] for key in ("clip", "category", "normalized_length", "mean_reward", "mpc_wall_s")}
    record["noise"], record["open_loop"] = {}, {}
    for noise in NOISE_LEVELS:
        closed = evaluate(reference, policy, controls, states[0], noise, config.rollouts)
        opened = evaluate(reference, policy, controls, states[0], noise, config.rollouts, feedback=False)
        record["noise"][str(noise)] = {"fall_rate": closed.fall_rate, "mean_reward": round(closed.mean_reward, 4)}
        record["open_loop"][str(noise)] = {"fall_rate": opened.fall_rate, "mean_reward": round(opened.mean_reward, 4)}
    # An expert whose MPC did not reach the clip's end is kept and marked: its nominal is
    # truncated and the datasets stage skips it.
    record["working"] = record["normalized_length"] >= 1.0
    record["jacobian_steps_replaced"] = replaced
    return {"record": record, "gains": gains}


REFERENCE_TOLERANCE = 1e-5
"""A cached expert is of the current reference when every frame value agrees to this: the
library stores frames rounded to 1e-6, and writing it again moves them by up to 1e-6."""


def reference_frames(library_path: str | Path, name: str) -> np.ndarray:
    """The reference an expert tracks, as its caches record it: a cached expert of a clip whose
    reference has changed since is stale, whatever its settings."""
    return np.ascontiguousarray(ClipLibrary(library_path).load(name).qpos, dtype=np.float32)


def _mpc_job(job) -> str:
    library_path, name, cache, config = job
    result = mpc_for_clip(library_path, name, config)
    atomic_savez(Path(cache), record=json.dumps(result["record"]), key=config.mpc_key(), states=result["states"],
                 controls=result["controls"], reference_qpos=reference_frames(library_path, name))
    return name


def _feedback_job(job) -> str:
    library_path, name, mpc_cache, cache, config = job
    with np.load(mpc_cache) as mpc:
        mpc_record, states, controls = json.loads(str(mpc["record"])), mpc["states"], mpc["controls"]
    result = feedback_for_clip(library_path, name, mpc_record, states, controls, config)
    atomic_savez(Path(cache), record=json.dumps(result["record"]), key=config.feedback_key(), gains=result["gains"].astype(np.float32),
                 reference_qpos=reference_frames(library_path, name))
    return name


def _cache_current(path: Path, key: str, reference: np.ndarray | None = None) -> bool:
    """Cached under ``key`` and, where it records one, for the ``reference`` frames (files
    written before references were recorded carry none and are taken as they are)."""
    if not path.is_file():
        return False
    try:
        with np.load(path) as cached:
            if reference is not None and "reference_qpos" in cached:
                stored = cached["reference_qpos"]
                if stored.shape != reference.shape or not np.allclose(stored, reference, rtol=0.0, atol=REFERENCE_TOLERANCE):
                    return False
            return "key" in cached and str(cached["key"]) == key
    except (OSError, ValueError):
        return False  # a file cut short by a kill: redo it


def _run_stages(library_path, names, run_dir: Path, config: ExpertConfig, workers, progress, ray_address, label=""):
    """MPC then feedback for ``names`` in ``run_dir``; returns the clips whose MPC is current
    there (this run's and earlier ones of the same settings)."""
    feedback_dir = run_dir / "feedback"
    feedback_dir.mkdir(parents=True, exist_ok=True)
    mpc_key = config.mpc_key()
    in_library = set(ClipLibrary(library_path).names())
    cached = {p.stem for p in run_dir.glob("*.npz")} & in_library
    references = {n: reference_frames(library_path, n) for n in cached | set(names)}
    mpc_jobs = [(str(library_path), n, str(run_dir / f"{n}.npz"), config) for n in names
                if not _cache_current(run_dir / f"{n}.npz", mpc_key, references[n])]
    run_jobs(_mpc_job, mpc_jobs, workers=workers, desc=f"experts: MPC{label}", progress=progress, ray_address=ray_address)
    redone = {job[1] for job in mpc_jobs}  # their gains and noise rollouts are of the old run
    key = config.feedback_key()
    done = sorted(n for n in references if _cache_current(run_dir / f"{n}.npz", mpc_key, references[n]))
    feedback_jobs = [(str(library_path), n, str(run_dir / f"{n}.npz"), str(feedback_dir / f"{n}.npz"), config)
                     for n in done if n in redone or not _cache_current(feedback_dir / f"{n}.npz", key, references[n])]
    run_jobs(_feedback_job, feedback_jobs, workers=workers, desc=f"experts: feedback and noise{label}", progress=progress,
             ray_address=ray_address)
    return done


def _record(run_dir: Path, name: str) -> dict:
    with np.load(run_dir / "feedback" / f"{name}.npz") as fitted:
        return json.loads(str(fitted["record"]))


def _needs_candidates(record: dict) -> bool:
    return not record["working"] or any(level["fall_rate"] > 0 for level in record["noise"].values())


MAIN_RUN = "main"
"""The id of the work folder's own run (a candidate's id is its MPC key)."""


def _run_dir(work_dir: Path, run_id: str) -> Path:
    return work_dir if run_id == MAIN_RUN else work_dir / "candidates" / run_id


def _selection_job(job) -> str:
    """Evaluate every working run of one clip on the selection seeds; keep the one that falls
    least (the main run unless a candidate falls clearly less)."""
    library_path, name, runs, work_dir, key, margins, seed = job
    reference = ClipLibrary(library_path).load(name)
    scores = {}
    for run_id, mpc_settings, rollouts in runs:
        policy = load_expert_run(_run_dir(Path(work_dir), run_id), name).policy
        falls = {}
        for noise in NOISE_LEVELS:
            result = evaluate(reference, policy, policy.controls, policy.states[0], noise, rollouts, seed=seed)
            falls[str(noise)] = {"fall_rate": result.fall_rate, "mean_reward": round(result.mean_reward, 4),
                                 "survival": round(result.normalized_length, 4)}
        scores[run_id] = {"mpc": mpc_settings, "selection": falls}
    chosen, ranked_by = choose_run(scores, runs[0][2], *margins)
    _atomic_json(Path(work_dir) / "selection" / f"{name}.json",
                 {"key": key, "chosen": chosen, "ranked_by": ranked_by, "runs": scores, "seed": seed, "rollouts": runs[0][2],
                  "margin_falls": margins[0], "survival_regime": margins[1], "margin_survival": margins[2]})
    return name


def choose_run(scores: dict, rollouts: int, margin_falls: int, survival_regime: float | None = None,
               margin_survival: float = 0.0) -> tuple[str, str]:
    """The run a clip keeps, from each run's selection numbers per noise level (``scores[run]
    ["selection"][level]``: fall_rate, mean_reward, survival), and how they were ranked.

    By falls: the fewest over both noise levels, then the higher reward at the lower noise; the
    main settings unless a candidate falls clearly less (``margin_falls`` fewer falls). Where
    every run falls in ``survival_regime`` or more of the rollouts at the highest noise level: the
    longest mean survival over both levels, the main settings unless a candidate survives
    ``margin_survival`` longer."""
    top = str(NOISE_LEVELS[-1])
    by_survival = (survival_regime is not None and all("survival" in v["selection"][top] for v in scores.values())
                   and min(v["selection"][top]["fall_rate"] for v in scores.values()) >= survival_regime)
    if by_survival:
        survival = {r: float(np.mean([level["survival"] for level in v["selection"].values()])) for r, v in scores.items()}
        best = max(scores, key=lambda r: survival[r])
        keep_main = MAIN_RUN in scores and survival[best] < survival[MAIN_RUN] + margin_survival
        return (MAIN_RUN if keep_main else best), "survival"
    falls = {r: round(sum(v["fall_rate"] * rollouts for v in scores[r]["selection"].values())) for r in scores}
    best = min(scores, key=lambda r: (falls[r], -scores[r]["selection"][str(NOISE_LEVELS[0])]["mean_reward"]))
    keep_main = MAIN_RUN in scores and falls[best] > falls[MAIN_RUN] - margin_falls
    return (MAIN_RUN if keep_main else best), "falls"


def _atomic_json(path: Path, value) -> None:
    write_json(path, value)


def build_experts(
    library_path: str | Path,
    summary_path: str | Path,
    nominal_dir: str | Path,
    *,
    work_dir: str | Path,
    names: list[str],
    config: ExpertConfig = ExpertConfig(),
    workers: int = 1,
    progress: bool = True,
    ray_address: str | None = None,
    replace_kept: bool = False,
) -> list[dict]:
    """Experts for ``names`` (stages already in ``work_dir`` are reused); writes their records
    and nominals, and those of clips an earlier run of ``work_dir`` did that the summary lacks.
    The other records already in ``summary_path`` (e.g. the shipped experts, made in a work
    folder of another machine, or tuned since) are kept as they are, unless their clip left
    the library.
    ``ray_address``: run the clips as tasks on a Ray cluster instead of local worker processes.
    ``replace_kept``: also rewrite clips whose shipped expert was kept over this work folder's
    run (records marked ``remeasured``); without it such a clip among ``names`` is an error."""
    if not replace_kept:
        _check_kept_over_runs(summary_path, names)
    work_dir = Path(work_dir)
    main = config.for_candidate(config.mpc)
    done = _run_stages(library_path, names, work_dir, main, workers, progress, ray_address)
    requested = set(names)
    # Clips of this run that fall (or all of them) try the other MPC settings.
    trying = [n for n in done if n in requested and config.candidates
              and (not config.candidates_only_if_falling or _needs_candidates(_record(work_dir, n)))]
    candidate_runs = []
    for mpc in config.candidates:
        candidate = config.for_candidate(mpc)
        run_dir = _run_dir(work_dir, candidate.mpc_key())
        candidate_runs.append((run_dir, candidate))
        if trying:
            _run_stages(library_path, trying, run_dir, candidate, workers, progress, ray_address,
                        label=f" (candidate {candidate.mpc_key()})")
    selection_jobs = []
    selection_rollouts = config.selection_rollouts or config.rollouts
    for name in trying:
        # Only runs that reached the clip's end compete (a truncated nominal falls in no rollout).
        runs, fitted = [], []
        if _record(work_dir, name)["working"]:
            runs.append((MAIN_RUN, asdict(main.mpc), selection_rollouts))
            fitted.append(main.feedback_key())
        for run_dir, candidate in candidate_runs:
            if _cache_current(run_dir / "feedback" / f"{name}.npz", candidate.feedback_key()) \
                    and _record(run_dir, name)["working"]:
                runs.append((candidate.mpc_key(), asdict(candidate.mpc), selection_rollouts))
                fitted.append(candidate.feedback_key())
        if not runs:
            continue  # no working run: the main record is reported, marked not working
        # (the defaults' key is that of the work folders made before the selection's seeds and
        # rollouts were settings, so their choices stand)
        # (the survival regime joined the key when it came in: choices made without it are made again)
        survival = [] if config.selection_survival_regime is None else [["survival", config.selection_survival_regime,
                                                                          config.selection_margin_survival]]
        key = hashlib.sha1(json.dumps([r[0] for r in runs] + fitted + [selection_rollouts, config.selection_seed, config.selection_margin_falls]
                                      + survival).encode()).hexdigest()[:12]
        if _selection_key(work_dir / "selection" / f"{name}.json") != key:
            margins = (config.selection_margin_falls, config.selection_survival_regime, config.selection_margin_survival)
            selection_jobs.append((str(library_path), name, runs, str(work_dir), key, margins, config.selection_seed))
    for name in requested.intersection(done).difference(trying):
        # A clip that no longer falls (its settings changed) keeps its main run.
        (work_dir / "selection" / f"{name}.json").unlink(missing_ok=True)
    run_jobs(_selection_job, selection_jobs, workers=workers, desc="experts: choosing among settings", progress=progress,
             ray_address=ray_address)
    # Rewritten: this run's clips, and clips an earlier run of this work folder did that the
    # summary lacks (a killed run). A clip of an earlier run that the summary has keeps its
    # record and nominal: they may have been tuned since (``experts.tuning`` writes its
    # weights into both), and rewriting them from the work folder would drop that.
    records = _kept_records(summary_path, library_path, requested.intersection(done))
    in_summary = {record["clip"] for record in records}
    for name in done:
        if name not in requested and name in in_summary:
            continue
        run_dir, selection = _chosen_run(work_dir, name)
        record = _record(run_dir, name)
        if selection is not None:
            # Which MPC settings the clip kept, and what each competing run did on the
            # selection seeds (the record's own numbers are the kept run's reported seeds).
            record["mpc_settings"] = selection["runs"][selection["chosen"]]["mpc"]
            record["selection"] = {"kept": selection["chosen"], "seed": selection["seed"],
                                   "ranked_by": selection.get("ranked_by", "falls"), "runs": selection["runs"]}
        records.append(record)
        with np.load(run_dir / f"{name}.npz") as mpc:
            atomic_savez(Path(nominal_dir) / f"{name}.npz", states=mpc["states"].astype(np.float32),
                         controls=mpc["controls"].astype(np.float16))
    records.sort(key=lambda r: r["clip"])
    _atomic_json(Path(summary_path), records)
    return records


def _summary_records(summary_path: str | Path) -> list[dict]:
    """The records of an experts summary ([] when there is none yet)."""
    path = Path(summary_path)
    if not path.is_file():
        return []
    try:
        existing = json.loads(path.read_text())
    except ValueError as error:
        raise RuntimeError(f"{path}: not an experts summary ({error}); move it away to start a new one") from error
    if not isinstance(existing, list) or not all(isinstance(r, dict) and "clip" in r for r in existing):
        raise RuntimeError(f"{path}: not an experts summary (a list of records with a 'clip'); move it away to start a new one")
    return existing


def _kept_records(summary_path: str | Path, library_path: str | Path, done: set[str]) -> list[dict]:
    """The records of ``summary_path`` that a new summary keeps: clips not in ``done`` (the
    clips being rewritten) and still in the library. (Whether such a clip's reference changed since its expert was made
    is not known here: the summary records no reference; rerun its expert if it did.)"""
    in_library = set(ClipLibrary(library_path).names())
    return [record for record in _summary_records(summary_path) if record["clip"] not in done and record["clip"] in in_library]


def kept_over_work_runs(summary_path: str | Path, names: list[str]) -> list[str]:
    """The clips of ``names`` whose expert in the summary was kept, on purpose, over a newer run
    of the work folder (``experts.audit --remeasure`` marks such a record ``remeasured``)."""
    requested = set(names)
    return sorted(r["clip"] for r in _summary_records(summary_path) if r["clip"] in requested and "remeasured" in r)


def _check_kept_over_runs(summary_path: str | Path, names: list[str]) -> None:
    """Refuses to rewrite a kept expert: rewriting it would put the work folder's rejected run
    in its place without a word."""
    kept = kept_over_work_runs(summary_path, names)
    if kept:
        raise RuntimeError(
            f"{summary_path}: the experts of {', '.join(kept)} were kept over the work folder's newer runs "
            f"(their records are marked 'remeasured'); rebuilding would replace them with those runs. "
            f"Leave them out (--clip), or pass --replace-kept to replace them")


def _selection_key(path: Path) -> str | None:
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text()).get("key")
    except (OSError, ValueError):
        return None  # cut short by a kill: choose again


def _chosen_run(work_dir: Path, name: str) -> tuple[Path, dict | None]:
    """The folder of the run ``name`` keeps (the work folder itself unless a selection chose a
    candidate's) and that selection."""
    path = work_dir / "selection" / f"{name}.json"
    if not path.is_file():
        return work_dir, None
    try:
        selection = json.loads(path.read_text())
    except ValueError as error:
        raise RuntimeError(f"{path}: not a selection record ({error}); delete it to choose again") from error
    return _run_dir(work_dir, selection["chosen"]), selection


@dataclass(frozen=True)
class Expert:
    """One clip's expert as the datasets need it: ``mu_E(s, t) = a*_t - K_t (s - s*_t)``."""

    clip: str
    record: dict
    policy: FeedbackPolicy

    @property
    def steps(self) -> int:
        return len(self.policy.controls)


def expert_run_dir(work_dir: str | Path, name: str) -> Path:
    """The folder of the run ``name``'s expert comes from: the work folder, or the candidate's
    whose MPC settings the clip kept (its ``<clip>.npz`` and ``feedback/<clip>.npz``)."""
    return _chosen_run(Path(work_dir), name)[0]


def load_expert(work_dir: str | Path, name: str) -> Expert:
    """The fitted expert of ``name`` from an experts work folder (see :func:`build_experts`):
    the run of the MPC settings the clip keeps."""
    run_dir, _ = _chosen_run(Path(work_dir), name)
    return load_expert_run(run_dir, name)


def load_expert_run(run_dir: str | Path, name: str) -> Expert:
    """The expert of ``name`` from one run folder (the work folder or a candidate's)."""
    run_dir = Path(run_dir)
    mpc_path, feedback_path = run_dir / f"{name}.npz", run_dir / "feedback" / f"{name}.npz"
    for path in (mpc_path, feedback_path):
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no expert for clip {name!r} (run `npmp-studio experts --clip {name}` first)")
    with np.load(mpc_path) as mpc, np.load(feedback_path) as fitted:
        states, controls = mpc["states"].astype(float), mpc["controls"].astype(float)
        gains, record = fitted["gains"].astype(float), json.loads(str(fitted["record"]))
    return Expert(name, record, FeedbackPolicy(states[:-1], controls, gains))
