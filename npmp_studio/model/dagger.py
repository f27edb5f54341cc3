"""DAgger data for the NPMP: the model's own one-shot imitations, labelled by the experts.

Behavioural cloning trains the decoder on states near the experts' (their noisy rollouts); in
one-shot imitation the decoder drives the body itself, drifts into states it never saw and
falls. DAgger (Ross et al. 2011) closes the gap: run the current model closed loop, label every
state it visits with what the expert's feedback law ``mu_E(s, t) = a*_t - K_t (s - s*_t)``
would do there, and train on those labels beside the BC data. (The paper's LFPC answers the
same problem with the experts' Jacobians around their nominal; these labels come from the same
law, at the states the model actually reaches.)

What is logged matches how one-shot imitation runs (``model.imitation``): the latent of step t
is the encoder's posterior mean along the clip's own reference, so the reference features stored
for the encoder are those of the reference placed on itself, and the proprioception is the
model's body's. Rows go to ``<dataset>/dagger/<clip>.h5`` in the BC layout (``mean_action`` is
the expert's label), so training reads them as more BC data (``TrainConfig.dagger``).

    npmp-studio dagger --model models/npmp.pt --dataset runs/datasets --experts-dir runs/experts
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.datasets.bc import Rollouts, collect_episodes, start_on_nominal
from npmp_studio.experts.stage import Expert
from npmp_studio.model.imitation import encode_features, make_env, reference_on_itself
from npmp_studio.model.networks import NPMP


@dataclass(frozen=True)
class DaggerConfig:
    rollouts: int = 20
    """Closed-loop runs of the model per clip."""
    noise_std: float = 0.05
    """Action noise on the model's actions (wider coverage of the states around its own runs)."""
    expert_mix: float = 0.0
    """beta of DAgger's mixture: the run executes beta x the expert's law + (1 - beta) x the
    model (then the noise). 0: the model alone (the first DAgger); near 1 the runs stay near the
    expert's states and reach the whole clip, so a model that falls early still gets labels
    along all of it (the latent optimisation's labelling runs measured this, issue 5)."""
    random_start_fraction: float = 0.5
    """Share of runs that start on the expert's nominal state at a random step (the model falls
    early on many clips; these cover the rest of the clip); the others start as one-shot
    imitation does."""
    seed: int = 0


@torch.no_grad()
def dagger_rollouts(model: NPMP, reference: ReferenceTrajectory, expert: Expert, config: DaggerConfig = DaggerConfig()) -> Rollouts:
    """The model's closed-loop runs on ``reference``, each state labelled by ``expert``."""
    env = make_env(reference)
    features = reference_on_itself(env)
    latents = torch.from_numpy(encode_features(model, features))

    def model_step(env, t: int, proprio: np.ndarray, _ref: np.ndarray, rng: np.random.Generator):
        label = expert.policy.action(env.model, env.data, t)
        action = model.decode(torch.from_numpy(proprio)[None], latents[t : t + 1])[0].numpy()
        action = config.expert_mix * label + (1.0 - config.expert_mix) * action
        return features[t], label, np.clip(action + config.noise_std * rng.standard_normal(action.shape), -1.0, 1.0)

    def start(env, step: int) -> None:
        if step:
            start_on_nominal(env, expert, step)
        else:
            env.reset(0)  # where one-shot imitation starts: the reference's first frame

    return collect_episodes(env, expert, rollouts=config.rollouts, random_start_fraction=config.random_start_fraction,
                            seed=config.seed, step_rule=model_step, start=start)


def _dagger_job(job) -> None:
    """One clip's DAgger file (a worker process: loads the model itself)."""
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.datasets.stage import FORMAT_BC, _current, _resolve_expert, _write_h5
    from npmp_studio.model.train import load_model

    model_path, library_path, experts_dir, nominal_dir, path, name, record, config, settings, aggregate = job
    expert, key = _resolve_expert(Path(experts_dir), None if nominal_dir is None else Path(nominal_dir), name, record)
    if _current(Path(path), key, settings):
        return
    earlier = _earlier_rows(Path(path), key) if aggregate else None
    torch.set_num_threads(1)  # one worker a core
    model, _, _ = load_model(model_path)
    reference = ClipLibrary(library_path).load(name)
    rollouts = dagger_rollouts(model, reference, expert, config)
    arrays = {k: getattr(rollouts, k) for k in rollouts.__dataclass_fields__}
    arrays["reference"] = arrays["reference"].astype(np.float16)
    dagger_of = [str(model_path)]
    if earlier is not None:
        earlier_arrays, earlier_models = earlier
        arrays = _concatenate(earlier_arrays, arrays)
        dagger_of = earlier_models + dagger_of
    attrs = {"clip": name, "split": reference.info.split, "category": reference.info.category, "expert_key": key,
             "expert_record": json.dumps(expert.record), "dt_s": reference.dt_s, "format": FORMAT_BC,
             "config": settings, "dagger_of": json.dumps(dagger_of)}
    _write_h5(Path(path), attrs, arrays)


def _earlier_rows(path: Path, expert_key: str) -> tuple[dict[str, np.ndarray], list[str]] | None:
    """The rows an earlier iteration wrote to ``path`` and the models they came from, if they
    were labelled by the same expert (labels of another expert are not kept)."""
    import h5py

    if not path.is_file():
        return None
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("expert_key") != expert_key:
                return None
            arrays = {k: f[k][:] for k in Rollouts.__dataclass_fields__}
            models = f.attrs.get("dagger_of", "")
    except (OSError, KeyError) as error:
        raise ValueError(f"{path}: earlier DAgger rows unreadable ({error}); delete the file or run without --aggregate") from error
    models = json.loads(models) if models.startswith("[") else [models]  # files of before aggregation: one model's path
    return arrays, models


def _concatenate(first: dict[str, np.ndarray], second: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Two files' rows as one: the second's episodes after the first's."""
    joined = {k: np.concatenate([first[k], second[k]]) for k in first}
    joined["episode_start"] = np.concatenate([first["episode_start"], second["episode_start"] + len(first["proprio"])])
    return joined


def iteration_summary(dataset_dir: str | Path, names: list[str], rollouts: int) -> dict:
    """What an iteration collected: its runs (the last ``rollouts`` episodes of each clip's file,
    the newest iteration's also when rows are aggregated), their states and the share that fell,
    and the rows in the files in all. The share that fell says how far the labels reach: labels
    from states on the way to a fall are the expert's law extrapolated."""
    import h5py

    runs = states = fell = rows = 0
    iterations = 0
    for name in names:
        with h5py.File(Path(dataset_dir) / "dagger" / f"{name}.h5", "r") as f:
            lengths, failed = f["episode_length"][-rollouts:], f["episode_failed"][-rollouts:]
            runs, states, fell = runs + len(lengths), states + int(lengths.sum()), fell + int(failed.sum())
            rows += len(f["proprio"])
            models = f.attrs.get("dagger_of", "")
            iterations = max(iterations, len(json.loads(models)) if models.startswith("[") else 1)
    return {"clips": len(names), "runs": runs, "states": states, "fell": fell / max(runs, 1), "rows": rows,
            "iterations": iterations}


def build_dagger(model_path: str | Path, library_path: str | Path, experts_dir: str | Path, dataset_dir: str | Path, *,
                 names: list[str] | None = None, config: DaggerConfig = DaggerConfig(), progress: bool = True,
                 nominal_dir: str | Path | None = None, experts_summary: str | Path | None = None, workers: int = 1,
                 aggregate: bool = False) -> list[str]:
    """``dagger/<clip>.h5`` for every clip with BC data in ``dataset_dir`` (or ``names``);
    a file of the same model, expert and settings is kept. ``aggregate``: the new rows are added
    to those of earlier iterations (DAgger's aggregated data set; the same expert's labels only)
    instead of replacing them. Returns the clips written or kept.
    Experts as the datasets stage finds them (``nominal_dir``: the shipped nominals for clips
    without a run in ``experts_dir``)."""
    from npmp_studio.datasets.stage import _file_digest, shipped_records
    from npmp_studio.model.data import dataset_clips
    from npmp_studio.parallel import run_jobs

    if not Path(model_path).is_file():
        raise FileNotFoundError(f"{model_path}: no such model")
    model_id = _file_digest(Path(model_path))[:12]  # data of another model is made again
    names = list(names) if names else dataset_clips(dataset_dir, None)
    out = Path(dataset_dir) / "dagger"
    settings = json.dumps({**asdict(config), "model": model_id}, sort_keys=True)
    records = shipped_records(experts_summary)
    jobs = [(str(model_path), str(library_path), str(experts_dir), None if nominal_dir is None else str(nominal_dir),
             str(out / f"{name}.h5"), name, records.get(name), config, settings, aggregate) for name in names]
    run_jobs(_dagger_job, jobs, workers=workers, desc="dagger", unit="clip", progress=progress)
    return names
