"""``npmp-studio``: the command line, a thin layer over :class:`npmp_studio.facade.Studio`."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

from npmp_studio.errors import NpmpStudioError
from npmp_studio.facade import DEFAULT_EXPERT_NOMINALS, DEFAULT_EXPERTS_SUMMARY, DEFAULT_MODEL, DEFAULT_LIBRARY, DEFAULT_REFERENCES, DEFAULT_REFERENCES_WORK, LibraryBuildConfig, Studio


def import_clips(
    files: Annotated[tuple[Path, ...], tyro.conf.Positional],
    /,
    out: Path = DEFAULT_LIBRARY,
    report: Path | None = None,
    bone_map: Path | None = None,
    cmu_index: Path | None = None,
    mirror: bool = False,
    no_snippets: bool = False,
) -> int:
    """Import motion files (BVH, AMC, DeepMimic, dm_control HDF5) into a clip library.

    Args:
        files: Motion files; the format of each is detected from its content.
        out: Library to create or append to (written atomically).
        report: Where to write the JSON report {"clips": [...], "errors": [...]}.
        bone_map: JSON object of keypoint -> bone name for a BVH rig no preset knows.
        cmu_index: CMU index CSV with trial descriptions (default: the shared one, if present).
        mirror: Also store a left/right mirrored copy of each clip.
        no_snippets: Keep clips longer than 6 s whole instead of cutting 2-6 s snippets.
    """
    if not files:
        print("npmp-studio import: give at least one motion file", file=sys.stderr)
        return 2
    studio = Studio(out)
    result = studio.import_files(
        list(files), bone_map=bone_map, cmu_index=cmu_index, snippets=not no_snippets, mirror=mirror, report_path=report
    )
    print(f"imported {len(result.clips)} clips into {out}; {len(result.errors)} files failed")
    for error in result.errors:
        print(f"  error: {error['error']}", file=sys.stderr)
    return 1 if result.errors else 0


def build_library(
    data_dir: Path = LibraryBuildConfig.data_dir,
    out: Path = LibraryBuildConfig.out,
    report: Path = LibraryBuildConfig.report,
    mirror: bool = LibraryBuildConfig.mirror,
) -> int:
    """Build the shipped library from every clip in the shared data folder.

    Args:
        data_dir: Folder holding cmu_bvh_iclone/, amc/ and deepmimic/.
        out: Library file to write (replaced only when complete).
        report: JSON report of every clip's retarget quality.
        mirror: Also store mirrored copies.
    """
    _, result = Studio.build_library(LibraryBuildConfig(data_dir=data_dir, out=out, report=report, mirror=mirror))
    print(f"built {out}: {len(result.clips)} clips, {len(result.errors)} files failed; report in {report}")
    for error in result.errors:
        print(f"  error: {error['error']}", file=sys.stderr)
    return 1 if result.errors else 0


def references(
    library: Path = DEFAULT_LIBRARY,
    out: Path = DEFAULT_REFERENCES,
    report: Path = DEFAULT_REFERENCES.with_name("references_report.json"),
    work_dir: Path = DEFAULT_REFERENCES_WORK,
    clip: tuple[str, ...] = (),
    workers: int = 1,
    time_scale: tuple[float, ...] = (1.0,),
    floating_support: float | None = None,
    planted_feet: bool = False,
    held_on_floor: bool = False,
    polish_from_closest: bool = False,
    minimax_torque_only: bool = False,
    minimax_force: float | None = None,
    smoothed_restarts: int = 0,
    smoothed_height_frames: int = 3,
    polish_max_miss: float = 2.0,
    retry: bool = True,
    polish: bool = True,
    minimax_rounds: int = 0,
    keypoint_polish: bool = False,
    first_from: Path | None = None,
    merge: bool = False,
) -> int:
    """Make every reference physically consistent: contact labels, stance/flight repair,
    dynamics-aware optimisation, and the feed-forward nominal for the experts.

    Args:
        library: Clip library to read (dm_control mocap layout).
        out: Library of physically consistent references to write (atomically, at the end).
        report: JSON report, per clip, before and after.
        work_dir: Per-clip results; a killed run resumes from here.
        clip: Only these clips (default: all).
        workers: Worker processes.
        time_scale: Slow-downs to try, in order, on a clip that misses the force or torque
            target at its own speed, e.g. ``1 1.2 1.4`` (1: off). A slowed clip is longer, so
            experts made on the unslowed reference no longer match it: use another --out.
        floating_support: Metres: in an unsupported run too long to be a flight, take the lowest
            foot as the support where its sole is within this of the floor (e.g. ``0.2``; off by
            default). Changes those clips' references, so experts made before no longer match:
            use another --out.
        planted_feet: Inside a labelled flight, take a foot (or hand) that stays still (under
            0.2 m/s) within 10 cm of the floor as stance: a walk whose planted foot the retarget
            left a few centimetres up is then not made ballistic (off by default; changes those
            clips' references, as above).
        held_on_floor: In every fit, keep the sole points that push within 2 cm of the floor
            (the measurement counts force only from points within 3 cm): without it a fit can
            lift a take-off toe 3-4 cm and go on pushing with it (off by default; changes those
            clips' references, as above).
        polish_from_closest: Polish a clip whose closest try (first or retry) is within twice
            the targets, from the kept try and then from that one (minimax rounds from that
            one): a retry that comes close but misses is not kept, and without this its clip
            was polished only if the first try was within twice the targets (off by default;
            changes those clips' references, as above).
        minimax_torque_only: The minimax rounds weigh up only the torque rows of the frames over
            the limit, not their root and sole-point rows too (use with --held-on-floor, which
            keeps the pushing points down; off by default, changes those clips' references).
        minimax_force: Newtons (e.g. ``60``): the minimax rounds also weigh up the root-wrench rows
            of the frames whose residual force is over this, round by round: for near misses that
            miss on force with their joints under the limit (off by default, changes those clips'
            references).
        smoothed_restarts: On a clip within twice the targets that still misses after the
            polishes: up to this many polishes from the closest fit so far with its root height
            smoothed (a moving average) over its supported frames, the minimax rounds then from
            the closest (a local fit stops a landing within one frame; 0: off, changes those
            clips' references, as above).
        smoothed_height_frames: The width (odd, frames) of the smoothed restarts' root-height
            average (3 by default); a wider one spreads a landing's stop over more frames.
        polish_max_miss: Only clips whose closest try misses the targets by at most this factor
            (the larger of force / 50 N and worst joint / 120%) get the polishes, smoothed restarts
            and minimax rounds (2 by default; e.g. ``4`` lets the force rounds try a clip at 150 N
            with its joints under the limit; changes those clips' references).
        retry: On a clip that misses the force or torque target, optimise again with flights
            held ballistic inside the fit and a wider damping range, and keep that if it meets
            both targets (``--no-retry``: the first optimisation only).
        polish: On a clip still within twice the targets after that, optimise again from the
            kept result asking each joint to stay at 90% (then 80%) of its limit, and keep that
            if it meets both targets (``--no-polish``: off).
        minimax_rounds: After the polish, on a clip still within twice the targets: this many
            rounds of a polish aimed at the worst frame (each raises the weight of the frames
            and joints still over 110% of their limit tenfold); 0: off.
        keypoint_polish: On a clip that meets the force and torque targets but whose keypoint
            error against the mocap rose by more than 1 cm: optimise again from the kept result
            with the keypoints weighed up 4x, then 16x (then both with the sole points weighed
            up alike), and keep the first that meets all three with no more than half its
            labelled stance part-frames floating over 1 cm
            (off by default: it changes those clips' references, so experts made before no longer
            match them). With --minimax-rounds N, a fit that misses on torque only also gets N
            minimax rounds with its keypoint weight.
        first_from: A references library an earlier run wrote (e.g. assets/references.h5):
            each clip's first try is its stored reference, measured again, and only the clips
            that miss the targets are optimised again; the others stay exactly as stored, so
            the experts made on them still match.
        merge: Write the clips made (--clip) into OUT in place of their namesakes, keeping OUT's
            other clips and REPORT's other entries (e.g. one clip made again with
            --floating-support in the shipped library).
    """
    from npmp_studio.facade import build_references
    from npmp_studio.references.contacts import PLANTED_SPEED_M_S, ContactConfig
    from npmp_studio.references.stage import HELD_HEIGHT_M, KEYPOINT_POLISH, POLISH_OPTIMISE, RETRY_OPTIMISE, ReferenceConfig

    if workers < 1:
        print("npmp-studio references: --workers must be at least 1", file=sys.stderr)
        return 2
    if minimax_rounds < 0:
        print(f"npmp-studio references: --minimax-rounds must be 0 or more, got {minimax_rounds}", file=sys.stderr)
        return 2
    if smoothed_restarts < 0:
        print(f"npmp-studio references: --smoothed-restarts must be 0 or more, got {smoothed_restarts}", file=sys.stderr)
        return 2
    if minimax_force is not None and not (minimax_force > 0):
        print(f"npmp-studio references: --minimax-force must be a force in newtons > 0, got {minimax_force}", file=sys.stderr)
        return 2
    if smoothed_height_frames < 1 or smoothed_height_frames % 2 == 0:
        print(f"npmp-studio references: --smoothed-height-frames must be a positive odd number, got {smoothed_height_frames}",
              file=sys.stderr)
        return 2
    if not (polish_max_miss >= 1.0 and polish_max_miss < float("inf")):
        print(f"npmp-studio references: --polish-max-miss must be a factor of the targets >= 1, got {polish_max_miss}",
              file=sys.stderr)
        return 2
    if floating_support is not None and not (0.0 < floating_support < 1.0):
        print(f"npmp-studio references: --floating-support must be a height in metres in (0, 1), got {floating_support}",
              file=sys.stderr)
        return 2
    try:
        config = ReferenceConfig(time_scales=time_scale, retry_optimise=RETRY_OPTIMISE if retry else (),
                                 polish_optimise=POLISH_OPTIMISE if polish else (), minimax_rounds=minimax_rounds,
                                 keypoint_polish=KEYPOINT_POLISH if keypoint_polish else (),
                                 held_height_m=HELD_HEIGHT_M if held_on_floor else None,
                                 polish_from_closest=polish_from_closest, minimax_torque_rows_only=minimax_torque_only,
                                 minimax_force_over_n=minimax_force,
                                 smoothed_restarts=smoothed_restarts, smoothed_height_frames=smoothed_height_frames,
                                 polish_max_miss=polish_max_miss,
                                 contacts=ContactConfig(floating_support_m=floating_support,
                                                        planted_speed_m_s=PLANTED_SPEED_M_S if planted_feet else None))
    except ValueError as error:
        print(f"npmp-studio references: --time-scale: {error}", file=sys.stderr)
        return 2
    try:
        reports = build_references(library, out, work_dir=work_dir, report=report, names=list(clip) or None,
                                   workers=workers, config=config, first_from=first_from, merge=merge)
    except ValueError as error:
        print(f"npmp-studio references: {error}", file=sys.stderr)
        return 2
    print(f"wrote {out}: {len(reports)} clips; report in {report}")
    return 0


def experts(
    library: Path = DEFAULT_REFERENCES,
    category: tuple[str, ...] = ("walk", "run"),
    clip: tuple[str, ...] = (),
    workers: int = 1,
    work_dir: Path = DEFAULT_REFERENCES_WORK.parent / "experts",
    ray: str | None = None,
    candidates: bool = True,
    replace_kept: bool = False,
    selection_rollouts: int = 20,
    selection_seed: int = 1000,
) -> int:
    """Tracking experts (iLQR MPC, TVLQR feedback, noise evaluation) for clips of the
    references library; resumable; writes assets/experts.json and assets/experts/<clip>.npz.
    A clip whose expert falls in a noisy rollout also tries other MPC settings and keeps the
    run that falls least on separate selection seeds.

    Args:
        library: References library (from ``npmp-studio references``).
        category: Clip categories to cover (ignored when --clip is given).
        clip: Only these clips.
        workers: Worker processes.
        work_dir: Per-clip results; a killed run resumes from here.
        ray: Run the clips on the Ray cluster at this address (``auto``, ``ray://HOST:10001``,
            or ``local``); the work folder must be on a file system the cluster shares.
        candidates: Try other MPC settings for falling clips (``--no-candidates``: the main
            settings only).
        replace_kept: Also rebuild clips whose shipped expert was kept over a newer run of the
            work folder (their records marked ``remeasured`` by ``experts.audit``); without it,
            asking for such a clip is an error.
        selection_rollouts: Rollouts per noise level on which the MPC settings of a falling clip
            are compared (stray falls of 1-3% want hundreds).
        selection_seed: First seed of those rollouts (seeds no earlier choice was made on).
    """
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.experts.stage import ExpertConfig, build_experts, kept_over_work_runs

    if workers < 1:
        print("npmp-studio experts: --workers must be at least 1", file=sys.stderr)
        return 2
    if selection_rollouts < 1 or selection_seed < 0:
        print(f"npmp-studio experts: --selection-rollouts must be at least 1 and --selection-seed not negative, "
              f"got {selection_rollouts} and {selection_seed}", file=sys.stderr)
        return 2
    infos = ClipLibrary(library).infos()
    names = list(clip) or [info.name for info in infos if info.category in category]
    unknown = sorted(set(clip) - {info.name for info in infos})
    if unknown:
        print(f"npmp-studio experts: {library} has no clips {unknown}", file=sys.stderr)
        return 2
    assets = DEFAULT_REFERENCES.parent
    try:
        if not clip and not replace_kept:
            # A run over categories leaves the kept experts alone; asked for by name they are an error.
            kept = kept_over_work_runs(assets / "experts.json", names)
            if kept:
                print(f"npmp-studio experts: leaving {', '.join(kept)} as shipped (kept over newer runs; --replace-kept rebuilds them)")
                names = [name for name in names if name not in kept]
        config = ExpertConfig(selection_rollouts=selection_rollouts, selection_seed=selection_seed)
        if not candidates:
            config = dataclasses.replace(config, candidates=())
        records = build_experts(library, assets / "experts.json", assets / "experts", work_dir=work_dir, names=names,
                                config=config, workers=workers, ray_address=ray, replace_kept=replace_kept)
    except RuntimeError as error:
        print(f"npmp-studio experts: {error}", file=sys.stderr)
        return 2
    print(f"{len(records)} experts in {assets / 'experts.json'}")
    return 0


def rollouts(
    library: Path = DEFAULT_REFERENCES,
    clip: tuple[str, ...] = (),
    experts_dir: Path = DEFAULT_REFERENCES_WORK.parent / "experts",
    out: Path = DEFAULT_REFERENCES_WORK.parent / "datasets",
    rollouts: int = 100,
    noise: float = 0.1,
    perturbations: int = 8,
    seed: int = 0,
    workers: int = 1,
    mirror: bool = True,
    nominals: Path | None = DEFAULT_EXPERT_NOMINALS,
    experts_summary: Path = DEFAULT_EXPERTS_SUMMARY,
) -> int:
    """Expert datasets: noisy rollouts for behavioural cloning (and their left/right mirror) and
    LFPC data (nominal, Jacobians, perturbed copies), one HDF5 file per expert and kind under
    OUT; resumable.

    Args:
        library: References library the experts were made on.
        clip: Only these clips (default: every working expert).
        experts_dir: The experts' work folder (``npmp-studio experts``).
        out: Where bc/<clip>.h5 and lfpc/<clip>.h5 go.
        rollouts: Noisy rollouts per expert (half from the clip start, half from random steps).
        noise: Action noise std of the rollouts.
        perturbations: Perturbed copies of each nominal for LFPC.
        seed: Base seed.
        workers: Worker processes.
        mirror: Also write bc_mirrored/<clip>.h5, the rollouts mirrored left/right in physics
            (``--no-mirror``: not).
        nominals: Shipped expert nominals: a clip without a run in EXPERTS_DIR uses its nominal
            here, with the gains fitted along it (cached in EXPERTS_DIR/fitted_gains); ``None``: only
            the work folder's experts.
        experts_summary: The shipped experts' records (whether each is working) for those clips.
    """
    from npmp_studio.datasets.bc import RolloutConfig
    from npmp_studio.datasets.lfpc import LFPCConfig
    from npmp_studio.datasets.stage import DatasetConfig, build_datasets

    problems = [m for ok, m in ((rollouts >= 1, "--rollouts must be at least 1"), (noise >= 0, "--noise must be >= 0"),
                                (perturbations >= 1, "--perturbations must be at least 1"), (workers >= 1, "--workers must be at least 1")) if not ok]
    if problems:
        print(f"npmp-studio rollouts: {'; '.join(problems)}", file=sys.stderr)
        return 2
    config = DatasetConfig(RolloutConfig(rollouts=rollouts, noise_std=noise, seed=seed), LFPCConfig(perturbations=perturbations, seed=seed),
                           mirror=mirror)
    try:
        done, broken = build_datasets(library, experts_dir, out, names=list(clip) or None, config=config, workers=workers,
                                      nominal_dir=nominals, experts_summary=experts_summary)
    except (FileNotFoundError, ValueError) as error:
        print(f"npmp-studio rollouts: {error}", file=sys.stderr)
        return 2
    print(f"datasets for {len(done)} experts in {out}" + (f"; skipped (expert did not finish its clip): {broken}" if broken else ""))
    return 0


def dagger(
    model: Path = DEFAULT_MODEL,
    library: Path = DEFAULT_REFERENCES,
    clip: tuple[str, ...] = (),
    experts_dir: Path = DEFAULT_REFERENCES_WORK.parent / "experts",
    dataset: Path = DEFAULT_REFERENCES_WORK.parent / "datasets",
    rollouts: int = 20,
    noise: float = 0.05,
    expert_mix: float = 0.0,
    seed: int = 0,
    workers: int = 1,
    nominals: Path | None = DEFAULT_EXPERT_NOMINALS,
    experts_summary: Path = DEFAULT_EXPERTS_SUMMARY,
    aggregate: bool = False,
) -> int:
    """DAgger data: MODEL's own one-shot runs on each clip, every visited state labelled by the
    clip's expert (its feedback law), written to DATASET/dagger/<clip>.h5 for ``train --dagger``.

    Args:
        model: The model whose runs are labelled.
        library: References library the experts were made on.
        clip: Only these clips (default: every clip with BC data in DATASET).
        experts_dir: The experts' work folder (``npmp-studio experts``).
        dataset: Folder written by ``npmp-studio rollouts``.
        rollouts: Closed-loop runs per clip (half from the clip start, half from random steps).
        noise: Action noise std on the model's actions.
        expert_mix: DAgger's beta: the runs execute beta x the expert's law + (1 - beta) x the
            model's action (0: the model alone).
        seed: Base seed.
        workers: Worker processes (one clip each at a time).
        nominals: Shipped expert nominals for clips without a run in EXPERTS_DIR (``None``: none).
        experts_summary: The shipped experts' records for those clips.
        aggregate: Add the new rows to the earlier iterations' in DATASET/dagger (DAgger's
            aggregated data) instead of replacing them.
    """
    from npmp_studio.model.dagger import DaggerConfig, build_dagger

    try:
        if rollouts < 1 or noise < 0 or workers < 1:
            raise ValueError("--rollouts and --workers must be at least 1 and --noise >= 0")
        if not 0.0 <= expert_mix <= 1.0:
            raise ValueError(f"--expert-mix must be in [0, 1], got {expert_mix}")
        if not model.is_file():
            raise FileNotFoundError(f"{model}: no such model")
        done = build_dagger(model, library, experts_dir, dataset, names=list(clip) or None,
                            config=DaggerConfig(rollouts=rollouts, noise_std=noise, expert_mix=expert_mix, seed=seed),
                            nominal_dir=nominals, experts_summary=experts_summary, workers=workers,
                            aggregate=aggregate)
    except (ValueError, FileNotFoundError) as error:
        print(f"npmp-studio dagger: {error}", file=sys.stderr)
        return 2
    from npmp_studio.model.dagger import iteration_summary

    made = iteration_summary(dataset, done, rollouts)
    print(f"wrote {dataset / 'dagger'}: {made['clips']} clips; this iteration {made['runs']} runs, {made['states']:,} states, "
          f"{made['fell']:.0%} of runs fell; {made['rows']:,} rows in all ({made['iterations']} iteration(s))")
    return 0


def train(
    config: Path | None = None,
    preset: Literal["auto", "paper", "cpu"] = "auto",
    dataset: Path = DEFAULT_REFERENCES_WORK.parent / "datasets",
    run_dir: Path = DEFAULT_REFERENCES_WORK.parent / "train" / "default",
    objective: Literal["bc", "lfpc"] | None = None,
    beta: float | None = None,
    latent_size: int | None = None,
    alpha: float | None = None,
    steps: int | None = None,
    seed: int | None = None,
    clip: tuple[str, ...] = (),
    mirror: bool | None = None,
    dagger: bool | None = None,
    dagger_fraction: float | None = None,
    balance_clips: bool | None = None,
    learning_rate: float | None = None,
    final_learning_rate: float | None = None,
    encoder_input: Literal["rollout", "clip"] | None = None,
    frozen_decoder: bool | None = None,
    lfpc_weight: float | None = None,
    drop_before_fall: int | None = None,
    dagger_drop_before_fall: int | None = None,
    library: Path = DEFAULT_REFERENCES,
    init_from: Path | None = None,
) -> int:
    """Train the NPMP offline on the expert datasets (resumes a killed run in RUN_DIR).

    Args:
        config: JSON training configuration (``TrainConfig`` fields; ``config.json`` of a run).
        preset: Base settings when no --config: the paper's, or the CPU ones measured on 2 cores
            (batch 64, width 512); ``auto``: the paper's on CUDA, else the CPU ones.
        dataset: Folder written by ``npmp-studio rollouts``.
        run_dir: Checkpoints, model.pt, TensorBoard logs.
        objective: bc (noisy rollouts) or lfpc (nominal + Jacobians).
        beta: KL weight.
        latent_size: Latent dimension.
        alpha: AR(1) prior coefficient.
        steps: Gradient steps.
        seed: Seed of sampling and initialisation.
        clip: Train on these clips only (default: the training split).
        mirror: Also train on the mirrored rollouts (bc_mirrored/; default: the config's).
        dagger: Also train on a model's own runs labelled by the experts (dagger/, from
            ``npmp-studio dagger``; default: the config's).
        dagger_fraction: With --dagger, the share of each batch drawn from the DAgger rows, in
            [0, 1) (default: the config's; none: in proportion to the rows).
        balance_clips: Draw each subsequence's clip uniformly, then a window in it (default:
            the config's; off: uniformly over all windows).
        learning_rate: Adam's learning rate (default: the config's).
        final_learning_rate: Anneal the learning rate along a half cosine to this at the last
            step (default: the config's; none: constant).
        encoder_input: What the encoder is trained on: the rollouts' logged reference features
            (rollout) or the clip's frames on themselves, as one-shot imitation feeds it (clip;
            default: the config's).
        frozen_decoder: Train the encoder alone, the decoder's weights kept (from --init-from;
            default: the config's).
        lfpc_weight: With --objective bc, add this times the LFPC loss on the experts' perturbed
            nominals to every step (default: the config's; 0: BC alone).
        drop_before_fall: Leave out the last N steps of every expert rollout that ended in a
            fall (default: the config's; 0: every step).
        dagger_drop_before_fall: The same for the DAgger runs that ended in a fall (their last
            steps are labelled by an expert law that cannot save them either; default: the
            config's; 0: every step).
        library: References library of the training clips (read with --encoder-input clip).
        init_from: Start a new run from this model's weights (e.g. the shipped model, to go on
            training it with DAgger data); --steps then counts the new run's steps. A --config
            with wider hidden layers (same depths) starts from this model's function, widened.
    """
    import dataclasses

    import torch

    from npmp_studio.model.config import TrainConfig
    from npmp_studio.model.config import preset as named_preset
    from npmp_studio.model.train import train as run_training

    try:
        if config is not None:
            if not config.is_file():
                raise ValueError(f"{config}: no such configuration file")
            base = TrainConfig.load(config)
        else:
            base = named_preset(("paper" if torch.cuda.is_available() else "cpu") if preset == "auto" else preset)
        model = base.model
        if latent_size is not None:
            model = dataclasses.replace(model, latent_size=latent_size)
        if alpha is not None:
            model = dataclasses.replace(model, alpha=alpha)
        overrides = {k: v for k, v in {"objective": objective, "beta": beta, "steps": steps, "seed": seed,
                                       "mirror": mirror, "dagger": dagger, "dagger_fraction": dagger_fraction,
                                       "balance_clips": balance_clips, "learning_rate": learning_rate,
                                       "final_learning_rate": final_learning_rate, "encoder_input": encoder_input, "frozen_decoder": frozen_decoder,
                                       "lfpc_weight": lfpc_weight, "drop_before_fall": drop_before_fall,
                                       "dagger_drop_before_fall": dagger_drop_before_fall}.items() if v is not None}
        if clip:
            overrides["clips"] = tuple(clip)
        settings = dataclasses.replace(base, model=model, **overrides)
        problems = [m for ok, m in ((settings.steps >= 1, "--steps must be at least 1"), (settings.beta >= 0, "--beta must be >= 0"),
                                    (settings.model.latent_size >= 1, "--latent-size must be at least 1"),
                                    (0 <= settings.model.alpha < 1, "--alpha must be in [0, 1)"),
                                    (settings.learning_rate > 0, "--learning-rate must be > 0"),
                                    (settings.lfpc_weight >= 0 and (settings.lfpc_weight == 0 or settings.objective == "bc"),
                                     "--lfpc-weight must be >= 0, and is for --objective bc"),
                                    (settings.drop_before_fall >= 0, "--drop-before-fall must be >= 0"),
                                    (settings.dagger_drop_before_fall >= 0, "--dagger-drop-before-fall must be >= 0"),
                                    (settings.final_learning_rate is None or 0 < settings.final_learning_rate <= settings.learning_rate,
                                     "--final-learning-rate must be in (0, --learning-rate]")) if not ok]
        if problems:
            raise ValueError("; ".join(problems))
        meta = run_training(settings, dataset, run_dir, init_from=init_from, library=library)
    except (ValueError, FileNotFoundError) as error:
        print(f"npmp-studio train: {error}", file=sys.stderr)
        return 2
    print(f"trained {meta['steps']} steps in {meta['train_time_s']:.0f} s: {run_dir / 'model.pt'}")
    return 0


def evaluate(
    model: Path = DEFAULT_MODEL,
    library: Path = DEFAULT_REFERENCES,
    experts: Path = DEFAULT_EXPERTS_SUMMARY,
    json_out: Annotated[Path | None, tyro.conf.arg(name="json")] = None,
    clip: tuple[str, ...] = (),
) -> int:
    """One-shot imitation in physics: encode each clip's reference, run the decoder closed loop
    with those latents, score against the clip's expert where there is one.

    Args:
        model: A trained model (``model.pt`` of a run, or the shipped one).
        library: Clips to imitate (any library, e.g. your own imported BVH).
        experts: Expert summaries for the relative return (clips without an expert get null).
        json_out: Write {"clips": [...], "summary": {...}} here (atomically).
        clip: Only these clips.
    """
    from npmp_studio.atomic import write_json
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.model.imitation import evaluate_library
    from npmp_studio.model.train import load_model

    try:
        npmp, _, meta = load_model(model)
        if not library.is_file():
            raise FileNotFoundError(f"{library}: no such library")
        if experts != DEFAULT_EXPERTS_SUMMARY and not experts.is_file():
            # The default may be absent (a library of the user's own clips); a named one may not.
            raise FileNotFoundError(f"{experts}: no such experts summary")
        known = {info.name for info in ClipLibrary(library).infos()}
        unknown = sorted(set(clip) - known)
        if unknown:
            raise ValueError(f"{library} has no clips {unknown}")
        result = evaluate_library(npmp, library, experts, list(clip) or None, trained_clips=meta.get("clips"))
    except (ValueError, FileNotFoundError, OSError) as error:
        print(f"npmp-studio eval: {error}", file=sys.stderr)
        return 2
    for split, numbers in result["summary"].items():
        print(f"{split}: " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in numbers.items()))
    if json_out is not None:
        write_json(json_out, result)
    return 0


def _write_json(path: Path, payload) -> None:
    from npmp_studio.atomic import write_json

    write_json(path, payload)


def _session(model: Path, library: Path):
    from npmp_studio.analysis.session import LatentSession

    return LatentSession(model, library, DEFAULT_EXPERTS_SUMMARY, DEFAULT_EXPERTS_SUMMARY.parent / "experts")


def optimize_latents(
    clip: str,
    model: Path = DEFAULT_MODEL,
    library: Path = DEFAULT_REFERENCES,
    json_out: Annotated[Path | None, tyro.conf.arg(name="json")] = None,
    latents_out: Path | None = None,
    iterations: int = 60,
    prior_weight: float = 1e-3,
    relabel_rounds: int | None = None,
    relabel_mix: float | None = None,
    search_rounds: int | None = None,
    wide_search_rounds: int | None = None,
) -> int:
    """Latent optimisation (paper eq. 10) of one clip: fit the latents to the expert's actions
    along its states (the reference's without an expert), then run both in physics.

    Args:
        clip: Clip to optimise.
        model: Trained model.
        library: Library holding the clip.
        json_out: Write {clip, before, after, seconds} here.
        latents_out: Save the optimised (and the one-shot) latents here (.npz) for replay.
        iterations: Adam iterations.
        prior_weight: Weight of the AR(1) prior's negative log-density.
        relabel_rounds: Rounds of relabelling the decoder's own states with the expert's
            feedback law after the fit (0: eq. 10 alone; default: OptimiseConfig's).
        relabel_mix: Share of the expert's action in the first round's labelling run, in [0, 1]
            (DAgger's beta; it shrinks each round; 0: the decoder alone; default: OptimiseConfig's).
        search_rounds: Rounds of the search in physics after the fit (0: none; default:
            OptimiseConfig's).
        wide_search_rounds: Rounds of a second search, perturbing from further back before
            the fall, run only while the best run still falls (0: none; default: OptimiseConfig's).
    """

    from npmp_studio.analysis.optimise import OptimiseConfig

    try:
        rounds = OptimiseConfig.relabel_rounds if relabel_rounds is None else relabel_rounds
        mix = OptimiseConfig.relabel_mix if relabel_mix is None else relabel_mix
        search = OptimiseConfig.search_rounds if search_rounds is None else search_rounds
        wide = OptimiseConfig.wide_search_rounds if wide_search_rounds is None else wide_search_rounds
        if iterations < 1 or prior_weight < 0 or rounds < 0 or search < 0 or wide < 0:
            raise ValueError("--iterations must be >= 1, --prior-weight >= 0, --relabel-rounds >= 0, --search-rounds >= 0 "
                             "and --wide-search-rounds >= 0")
        if not 0.0 <= mix <= 1.0:
            raise ValueError(f"--relabel-mix must be in [0, 1], got {mix}")
        config = OptimiseConfig(iterations=iterations, prior_weight=prior_weight, relabel_rounds=rounds, relabel_mix=mix,
                                search_rounds=search, wide_search_rounds=wide)
        result = _session(model, library).optimise(clip, config)
    except (ValueError, FileNotFoundError, OSError) as error:
        print(f"npmp-studio optimize-latents: {error}", file=sys.stderr)
        return 2
    latents, initial = result.pop("latents"), result.pop("initial_latents")
    print(f"{clip}: relative return {result['before']['relative_return']} -> {result['after']['relative_return']}, "
          f"normalised length {result['before']['normalized_length']} -> {result['after']['normalized_length']} ({result['seconds']} s)")
    if json_out is not None:
        _write_json(json_out, result)
    if latents_out is not None:
        from npmp_studio.experts.stage import atomic_savez

        atomic_savez(latents_out, clip=clip, latents=latents, initial_latents=initial)
    return 0


def splice_latents(
    segments: Annotated[tuple[str, ...], tyro.conf.Positional],
    /,
    model: Path = DEFAULT_MODEL,
    library: Path = DEFAULT_REFERENCES,
    window: int = 0,
    json_out: Annotated[Path | None, tyro.conf.arg(name="json")] = None,
) -> int:
    """Splice latent segments CLIP:START-END (control steps) and run them in physics.

    Args:
        segments: Two or more segments, e.g. cmu_007_08:0-60 deepmimic_run:20-90.
        model: Trained model.
        library: Library holding the clips.
        window: Transition steps between segments (linear interpolation of the latents).
        json_out: Write {stayed_up, survived_steps, total_steps, segments: [...]} here.
    """
    try:
        result = _session(model, library).splice(list(segments), window)
    except (ValueError, FileNotFoundError, OSError) as error:
        print(f"npmp-studio splice: {error}", file=sys.stderr)
        return 2
    print(f"stayed up: {result.stayed_up}; {result.survived_steps}/{result.total_steps} steps")
    if json_out is not None:
        _write_json(json_out, result.as_dict())
    return 0


def fit_pca(model: Path = DEFAULT_MODEL, library: Path = DEFAULT_REFERENCES) -> int:
    """Fit the PCA of the library's one-shot latent trajectories and save it beside the model.

    Args:
        model: Trained model (the projection goes to <model>.pca.json).
        library: Library whose clips' latents are projected.
    """
    from npmp_studio.analysis.pca import fit_projection
    from npmp_studio.analysis.session import projection_path

    try:
        session = _session(model, library)
        projection = fit_projection({name: session.latents(name) for name in session.clip_names()}, model_id=session.model_id)
    except (ValueError, FileNotFoundError, OSError) as error:
        print(f"npmp-studio pca: {error}", file=sys.stderr)
        return 2
    projection.save(projection_path(model))
    print(f"explained variance of 3 components: {[round(float(v), 3) for v in projection.explained_variance_ratio]} "
          f"-> {projection_path(model)}")
    return 0


def single_skill(
    clip: tuple[str, ...],
    library: Path = DEFAULT_REFERENCES,
    experts_dir: Path = DEFAULT_REFERENCES_WORK.parent / "experts",
    json_out: Annotated[Path | None, tyro.conf.arg(name="json")] = None,
    figure: Path | None = None,
    bc_rollouts: tuple[int, ...] = (100, 200, 500, 1000),
    steps: int = 3000,
    eval_rollouts: int = 20,
) -> int:
    """Single-skill transfer (paper Fig. 3): LFPC from one nominal vs BC from N noisy rollouts,
    each a time-indexed student, against the expert and the open-loop nominal, in physics at
    action noise 0, 0.05, 0.1.

    Args:
        clip: Clips with a fitted expert (``npmp-studio experts``).
        library: References library the experts were made on.
        experts_dir: The experts' work folder.
        json_out: Write {"clips": [...]} (per clip, per policy, per noise: fall rate, return, relative return).
        figure: Write a grouped bar chart (SVG) of the relative return.
        bc_rollouts: Rollout counts of the BC students.
        steps: Training steps per student.
        eval_rollouts: Rollouts per policy and noise level.
    """
    import dataclasses

    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.experts.stage import load_expert
    from npmp_studio.validation.single_skill import SingleSkillConfig, single_skill_study, studies_figure

    try:
        if not clip:
            raise ValueError("give at least one --clip")
        if steps < 1 or eval_rollouts < 1 or any(n < 1 for n in bc_rollouts):
            raise ValueError("--steps, --eval-rollouts and --bc-rollouts must be >= 1")
        library_handle = ClipLibrary(library)
        experts = [load_expert(experts_dir, name) for name in clip]
        config = dataclasses.replace(SingleSkillConfig(), bc_rollouts=tuple(bc_rollouts), steps=steps, eval_rollouts=eval_rollouts)
        studies = [single_skill_study(library_handle.load(e.clip), e, config, progress=lambda m, c=e.clip: print(f"{c}: {m}", flush=True))
                   for e in experts]
    except (ValueError, FileNotFoundError, OSError) as error:
        print(f"npmp-studio single-skill: {error}", file=sys.stderr)
        return 2
    for study in studies:
        print(f"\n{study['clip']} ({study['steps']} steps): relative return / fall rate at noise {', '.join(map(str, config.noise_levels))}")
        for row in study["rows"]:
            cells = "  ".join(f"{row[str(n)]['relative_return']:.2f}/{row[str(n)]['fall_rate']:.0%}" for n in config.noise_levels)
            print(f"  {row['policy']:28s} {cells}   data {row['data_seconds']:.1f} s")
    if json_out is not None:
        _write_json(json_out, {"clips": studies})
    if figure is not None:
        figure.parent.mkdir(parents=True, exist_ok=True)
        figure.write_text(studies_figure(studies))
    return 0


def train_reuse(
    task: Literal["go_to_target", "speed"] = "go_to_target",
    action_space: Literal["latent", "raw"] = "latent",
    steps: int = 100_000,
    seed: int = 0,
    model: Path = DEFAULT_MODEL,
    library: Path = DEFAULT_REFERENCES,
    out: Path | None = None,
    eval_every: int = 5_000,
    eval_episodes: int = 5,
    episode_s: float = 10.0,
) -> int:
    """Train a high-level policy (SAC) on a reuse task, acting through the frozen NPMP decoder
    (latent actions) or on joint controls (the raw baseline); paper Sec. 3.3.

    Args:
        task: go_to_target (sparse: be near a target that then jumps) or speed (a changing
            forward-speed target).
        action_space: latent: the policy's action is the NPMP latent z_t; raw: joint controls.
        steps: Environment steps (one gradient step each after the first 2000).
        seed: Seed of SAC and of the episodes.
        model: The NPMP whose decoder is frozen (its proprio statistics normalise both baselines).
        library: References library with the start clips (the model's training clips).
        out: Output folder (policy.pt, curve.json, tb/); default runs/reuse/TASK_ACTIONSPACE_sSEED.
        eval_every: Steps between deterministic evaluations (the learning curve).
        eval_episodes: Episodes per evaluation.
        episode_s: Episode length in seconds.
    """
    import dataclasses

    from npmp_studio.reuse.env import ReuseEnvConfig
    from npmp_studio.reuse.train import ReuseTrainConfig, train_reuse as run_reuse

    out = out or DEFAULT_REFERENCES_WORK.parent / "reuse" / f"{task}_{action_space}_s{seed}"
    try:
        problems = [m for ok, m in ((steps >= 1, "--steps must be at least 1"), (eval_every >= 1, "--eval-every must be at least 1"),
                                    (eval_episodes >= 1, "--eval-episodes must be at least 1"), (episode_s > 0, "--episode-s must be > 0"))
                    if not ok]
        if problems:
            raise ValueError("; ".join(problems))
        for path in (model, library):
            if not Path(path).is_file():
                raise FileNotFoundError(f"{path}: no such file")
        config = ReuseTrainConfig(env=dataclasses.replace(ReuseEnvConfig(), task=task, action_space=action_space, episode_s=episode_s),
                                  steps=steps, seed=seed, model=str(model), library=str(library),
                                  eval_every=eval_every, eval_episodes=eval_episodes)
        meta = run_reuse(config, out)
    except (ValueError, FileNotFoundError) as error:
        print(f"npmp-studio train-reuse: {error}", file=sys.stderr)
        return 2
    print(f"trained {meta['steps']} steps in {meta['train_time_s']:.0f} s: {Path(out) / 'policy.pt'}; final {meta['final']}")
    return 0


def app(library: Path | None = None, model: Path = DEFAULT_MODEL, host: str = "127.0.0.1", port: int = 8080) -> int:
    """Start the web app (viser): the NPMP-driven humanoid, latent space, optimisation, splicing.

    Args:
        library: Clip library; default: the references library with a model, else assets/library.h5.
        model: Trained NPMP; without the file, the app browses the library only.
        host: Interface to bind; 127.0.0.1 unless you mean to share it.
        port: Port of http://HOST:PORT.
    """
    from npmp_studio.app.viewer import run_app

    try:
        run_app(library=library, model=model, host=host, port=port)
    except (FileNotFoundError, ValueError) as error:  # a missing or wrong --model / --library
        print(f"npmp-studio app: {error}", file=sys.stderr)
        return 2
    return 0


COMMANDS = {
    "import": import_clips,
    "build-library": build_library,
    "references": references,
    "experts": experts,
    "rollouts": rollouts,
    "dagger": dagger,
    "train": train,
    "eval": evaluate,
    "optimize-latents": optimize_latents,
    "splice": splice_latents,
    "pca": fit_pca,
    "single-skill": single_skill,
    "train-reuse": train_reuse,
    "app": app,
}


def main(argv: list[str] | None = None) -> int:
    try:
        return int(tyro.extras.subcommand_cli_from_dict(COMMANDS, args=argv) or 0)
    except NpmpStudioError as error:
        print(f"npmp-studio: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
