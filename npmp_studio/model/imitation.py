"""One-shot imitation in physics: encode a clip's reference into latents (posterior means), then
run the decoder closed loop in MuJoCo from the clip's first state with those latents open loop,
until the clip ends or dm_control's termination fires.

The encoder sees the reference's next K frames relative to the body; for one-shot imitation
the body is the reference itself at each step (the walker placed on the clip's frame), so the
latents are a function of the clip alone: the app projects, optimises and splices them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from npmp_studio.clips.library import ClipLibrary
from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.datasets.features import split_observation
from npmp_studio.model.networks import NPMP
from npmp_studio.sim import ReferenceFeatures, TrackingConfig, TrackingEnv

EVAL_CONFIG = TrackingConfig(initial_activation="hold_reference")
"""Episodes start on the clip's first frame with the actuators holding it (a user's clip has no
expert to take activations from)."""


def make_env(reference: ReferenceTrajectory) -> TrackingEnv:
    return TrackingEnv(ReferenceFeatures.from_trajectory(reference), EVAL_CONFIG)


def reference_on_itself(env: TrackingEnv) -> np.ndarray:
    """(last_step, R) the reference features of the clip's own states (the body placed on each
    reference frame): what the one-shot encoder sees."""
    features = []
    env.reset(0)
    for t in range(env.last_step):
        hold = env.hold_action(env.reference.joints[t])
        env.place(env.reference.qpos(t), env.reference.qvel(t), hold, t, hold)
        features.append(split_observation(env)[1])
    return np.asarray(features)


@torch.no_grad()
def encode_reference(model: NPMP, env: TrackingEnv) -> np.ndarray:
    """(last_step, latent) posterior means along the environment's clip, from z_{-1} = 0."""
    return encode_features(model, reference_on_itself(env))


@torch.no_grad()
def encode_features(model: NPMP, features: np.ndarray) -> np.ndarray:
    """(T, latent) posterior means along reference ``features`` (T, R), from z_{-1} = 0."""
    reference = torch.from_numpy(np.asarray(features))
    z_prev = torch.zeros(1, model.config.latent_size)
    means = []
    for t in range(len(reference)):
        mean, _ = model.encode_step(reference[t : t + 1], z_prev)
        means.append(mean[0])
        z_prev = mean
    return torch.stack(means).numpy()


@dataclass
class ImitationRun:
    rewards: np.ndarray
    survived_steps: int
    clip_steps: int
    qpos: np.ndarray
    """(survived + 1, nq) the simulated walker."""

    @property
    def normalized_length(self) -> float:
        return self.survived_steps / max(self.clip_steps, 1)

    @property
    def normalized_return(self) -> float:
        """MoCapAct's: mean reward per step x fraction of the clip survived."""
        return float(np.mean(self.rewards)) * self.normalized_length if len(self.rewards) else 0.0


@torch.no_grad()
def imitate(model: NPMP, env: TrackingEnv, latents: np.ndarray, start_step: int = 0) -> ImitationRun:
    """Decoder (action means) closed loop with ``latents[t]`` at clip step ``t``."""
    env.reset(start_step)
    steps = min(len(latents), env.last_step)
    rewards, qpos, survived = [], [env.data.qpos.copy()], 0
    z = torch.from_numpy(np.asarray(latents, dtype=np.float32))
    for t in range(start_step, steps):
        proprio, _ = split_observation(env)
        action = model.decode(torch.from_numpy(proprio)[None], z[t : t + 1])[0].numpy()
        result = env.step(action)
        rewards.append(result.reward)
        qpos.append(env.data.qpos.copy())
        if result.failed:
            break
        survived = t + 1 - start_step
    return ImitationRun(np.asarray(rewards), survived, steps - start_step, np.asarray(qpos))


def expert_returns(experts_json: str | Path | None) -> dict[str, float]:
    """Clip -> the expert's return (mean comic reward x steps survived) without noise."""
    if experts_json is None or not Path(experts_json).is_file():
        return {}
    try:
        records = json.loads(Path(experts_json).read_text())
    except ValueError as error:
        raise ValueError(f"{experts_json}: not an experts summary ({error})") from error
    if not isinstance(records, list) or not all(
            isinstance(r, dict) and {"clip", "mean_reward", "normalized_length"} <= r.keys() for r in records):
        raise ValueError(f"{experts_json}: not an experts summary (a list of records with clip, mean_reward, normalized_length)")
    returns = {}
    for record in records:
        if record.get("working", record.get("normalized_length", 0) >= 1.0):
            returns[record["clip"]] = record["mean_reward"] * record["normalized_length"]
    return returns


def evaluate_clip(model: NPMP, reference: ReferenceTrajectory, expert_return: float | None) -> dict:
    env = make_env(reference)
    latents = encode_reference(model, env)
    run = imitate(model, env, latents)
    # Returns per clip step, so the expert's (over the same steps) compares directly.
    model_return = float(np.sum(run.rewards[: run.survived_steps])) / max(run.clip_steps, 1)
    return {
        "clip": reference.name,
        "split": "held_out" if reference.info.split == "held_out" else "train",
        "category": reference.info.category,
        "normalized_length": round(run.normalized_length, 4),
        "relative_return": None if expert_return is None else round(model_return / expert_return, 4),
        "normalized_return": round(run.normalized_return, 4),
    }


def summarise(records: list[dict], trained_clips: list[str] | None = None) -> dict:
    """Medians per split; with ``trained_clips``, also over the clips the model was trained on
    (the training split holds clips of every category, the model may have seen a few)."""
    groups = {split: [r for r in records if r["split"] == split] for split in ("train", "held_out")}
    if trained_clips is not None:
        groups["trained_on"] = [r for r in records if r["clip"] in set(trained_clips)]
    summary = {}
    for split, chosen in groups.items():
        relative = [r["relative_return"] for r in chosen if r["relative_return"] is not None]
        summary[split] = {
            "clips": len(chosen),
            "median_normalized_length": float(np.median([r["normalized_length"] for r in chosen])) if chosen else None,
            "median_normalized_return": float(np.median([r["normalized_return"] for r in chosen])) if chosen else None,
            "clips_with_expert": len(relative),
            "median_relative_return": float(np.median(relative)) if relative else None,
        }
    return summary


def evaluate_library(model: NPMP, library_path: str | Path, experts_json: str | Path | None = None,
                     clips: list[str] | None = None, progress: bool = True, trained_clips: list[str] | None = None) -> dict:
    library = ClipLibrary(library_path)
    names = clips or [info.name for info in library.infos()]
    returns = expert_returns(experts_json)
    records = [evaluate_clip(model, library.load(name), returns.get(name)) for name in tqdm(names, desc="one-shot imitation", unit="clip", disable=not progress)]
    return {"clips": records, "summary": summarise(records, trained_clips)}
