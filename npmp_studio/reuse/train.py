"""Train a high-level policy on a reuse task with SAC (stable-baselines3), in the NPMP's latent
space or on raw joint controls, and evaluate it as it learns.

Why SAC from stable-baselines3: the paper's SVG(0) with Retrace is an off-policy actor-critic
with a reparameterised Gaussian policy; SAC is the well-kept member of that family, CPU-friendly
at this size, and needs no code of ours beyond the environment.

Outputs in ``out_dir``: ``policy.pt`` (the deterministic actor, loadable with
``torch.load(weights_only=True)``, with its configuration), ``curve.json`` (deterministic
evaluations every ``eval_every`` steps: return, task metric, episode length), TensorBoard logs
under ``tb/``.

Usage::

    result = train_reuse(ReuseTrainConfig(env=ReuseEnvConfig(task="speed"), steps=50_000), "runs/reuse/speed")
    policy = load_policy("runs/reuse/speed/policy.pt")
    action = policy.act(observation)
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from npmp_studio.atomic import atomic_path
from npmp_studio.facade import DEFAULT_MODEL, DEFAULT_REFERENCES, REPO_ROOT
from npmp_studio.model.train import load_model, weights_digest
from npmp_studio.reuse.env import HumanoidTaskEnv, ReuseEnvConfig, load_decoder, start_states

POLICY_FORMAT = "npmp_studio.reuse.policy.v1"


@dataclass(frozen=True)
class ReuseTrainConfig:
    env: ReuseEnvConfig = field(default_factory=ReuseEnvConfig)
    steps: int = 100_000
    seed: int = 0
    learning_rate: float = 3e-4
    batch_size: int = 256
    learning_starts: int = 2_000
    gamma: float = 0.99
    train_every: int = 2
    """Environment steps per gradient step: 2 halves the update cost, which dominates on CPU."""
    hidden: tuple[int, ...] = (256, 256)
    eval_every: int = 5_000
    eval_episodes: int = 5
    model: str = str(DEFAULT_MODEL)
    library: str = str(DEFAULT_REFERENCES)
    start_clips: tuple[str, ...] = ()
    """Episodes start on these clips' first frames; default: the model's training clips."""

    def to_dict(self) -> dict:
        """Paths inside the repository are stored relative to it, so a shipped policy finds
        its model and library on another checkout."""
        data = asdict(self)
        for key in ("model", "library"):
            path = Path(data[key]).resolve()
            if path.is_relative_to(REPO_ROOT):
                data[key] = str(path.relative_to(REPO_ROOT))
        return data

    @classmethod
    def from_dict(cls, data: dict) -> "ReuseTrainConfig":
        data = dict(data)
        data["env"] = ReuseEnvConfig(**data["env"])
        data["hidden"] = tuple(data["hidden"])
        data["start_clips"] = tuple(data["start_clips"])
        for key in ("model", "library"):
            if not Path(data[key]).is_absolute():
                data[key] = str(REPO_ROOT / data[key])
        return cls(**data)


def _atomic_write(path: Path, write) -> None:
    with atomic_path(path) as temp:
        write(str(temp))


def model_training_clips(model_path: str | Path) -> tuple[str, ...]:
    card = Path(model_path).with_suffix(".json")
    if card.is_file():
        return tuple(json.loads(card.read_text()).get("training_clips", ()))
    _, config, meta = load_model(model_path)
    return tuple(meta.get("clips") or meta.get("training_clips") or config.clips)  # a run's meta says "clips"


def decoder_id(model_path: str | Path) -> str:
    """The decoder a policy acts through: the digest of the model's weights (as the latent
    tools' ``model_id``)."""
    return weights_digest(load_model(model_path)[0])


def make_env(config: ReuseTrainConfig) -> HumanoidTaskEnv:
    clips = list(config.start_clips or model_training_clips(config.model))
    if not clips:
        raise ValueError(f"{config.model}: no training clips recorded; pass start_clips")
    return HumanoidTaskEnv(config.env, start_states(config.library, clips), load_decoder(config.model))


class HighLevelPolicy(nn.Module):
    """SAC's deterministic actor: tanh(mu(MLP(obs)))."""

    def __init__(self, observation_size: int, action_size: int, hidden: tuple[int, ...]):
        super().__init__()
        layers, width = [], observation_size
        for size in hidden:
            layers += [nn.Linear(width, size), nn.ReLU()]
            width = size
        self.body = nn.Sequential(*layers)
        self.mu = nn.Linear(width, action_size)

    @torch.no_grad()
    def act(self, observation: np.ndarray) -> np.ndarray:
        out = torch.tanh(self.mu(self.body(torch.as_tensor(observation, dtype=torch.float32)[None])))
        return out[0].numpy()


def _actor_weights(sac) -> dict[str, torch.Tensor]:
    """SB3's actor (flatten features, ``latent_pi`` MLP, ``mu``) as :class:`HighLevelPolicy` weights."""
    actor = sac.policy.actor
    weights = {}
    linears = [m for m in actor.latent_pi if isinstance(m, nn.Linear)]
    for i, linear in enumerate(linears):
        weights[f"body.{2 * i}.weight"] = linear.weight.detach().clone()
        weights[f"body.{2 * i}.bias"] = linear.bias.detach().clone()
    weights["mu.weight"] = actor.mu.weight.detach().clone()
    weights["mu.bias"] = actor.mu.bias.detach().clone()
    return weights


def write_policy(path: str | Path, weights: dict[str, torch.Tensor], sizes: tuple[int, int], config: ReuseTrainConfig,
                 meta: dict) -> None:
    """The deterministic actor's weights with its configuration, written atomically."""
    payload = {
        "format": POLICY_FORMAT,
        "config": json.dumps(config.to_dict()),
        "sizes": [int(sizes[0]), int(sizes[1])],
        "state_dict": weights,
        "meta": json.dumps(meta),
    }
    _atomic_write(Path(path), lambda temp: torch.save(payload, temp))


def save_policy(path: Path, sac, config: ReuseTrainConfig, env: HumanoidTaskEnv, meta: dict) -> None:
    sizes = (env.observation_space.shape[0], env.action_space.shape[0])
    write_policy(path, _actor_weights(sac), sizes, config, meta)


def load_policy(path: str | Path) -> tuple[HighLevelPolicy, ReuseTrainConfig, dict]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such policy file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - torch raises several kinds for a bad file
        raise ValueError(f"{path}: not a policy file ({error})") from error
    if not isinstance(payload, dict) or payload.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path}: not an NPMP Studio high-level policy")
    config = ReuseTrainConfig.from_dict(json.loads(payload["config"]))
    meta = json.loads(payload["meta"])
    if "decoder" in meta and Path(config.model).is_file() and decoder_id(config.model) != meta["decoder"]:
        raise ValueError(f"{path}: trained on the decoder {meta['decoder']}, but {config.model} is "
                         f"{decoder_id(config.model)} (retrain the policy for this model)")
    policy = HighLevelPolicy(*payload["sizes"], config.hidden)
    policy.load_state_dict(payload["state_dict"])
    return policy.eval(), config, meta


def evaluate_policy(act, env: HumanoidTaskEnv, episodes: int, seed: int = 10_000) -> dict[str, float]:
    """Deterministic episodes from fixed seeds: mean return, length (s), the task's metric."""
    returns, lengths, metrics = [], [], []
    for k in range(episodes):
        observation, _ = env.reset(seed=seed + k)
        total, done, info = 0.0, False, {}
        while not done:
            observation, reward, terminated, truncated, info = env.step(act(observation))
            total += reward
            done = terminated or truncated
        returns.append(total)
        lengths.append(env.steps * 0.03)
        metrics.append(env.task.metrics())
    summary = {"return": float(np.mean(returns)), "episode_s": float(np.mean(lengths))}
    if env.config.task == "go_to_target":
        reached = sum(m["reached"] for m in metrics)
        attempted = reached + sum(m["missed"] for m in metrics)
        summary["success_rate"] = reached / attempted if attempted else 0.0
        summary["reached_per_episode"] = reached / episodes
        # Attempted: reached or timed out; a fall before half a target's time limit does not count.
        summary["targets_attempted"] = attempted
    else:
        errors = [m["mean_abs_speed_error_mps"] for m in metrics if not math.isnan(m["mean_abs_speed_error_mps"])]
        summary["mean_abs_speed_error_mps"] = float(np.mean(errors)) if errors else float("nan")
    return summary


def train_reuse(config: ReuseTrainConfig, out_dir: str | Path, *, progress: bool = True) -> dict:
    """Train with SAC for ``config.steps`` environment steps; returns the final evaluation."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    if config.steps < 1 or config.eval_every < 1 or config.eval_episodes < 1:
        raise ValueError("steps, eval_every and eval_episodes must be at least 1")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    # One thread: at these sizes torch's worker threads only wait on each other, and the
    # physics is single-threaded anyway.
    torch.set_num_threads(1)
    env, eval_env = make_env(config), make_env(config)
    decoder = decoder_id(config.model)
    sac = SAC(
        "MlpPolicy", env, learning_rate=config.learning_rate, buffer_size=max(config.steps, 1_000),
        learning_starts=min(config.learning_starts, config.steps), batch_size=config.batch_size, gamma=config.gamma,
        train_freq=config.train_every,
        policy_kwargs={"net_arch": list(config.hidden)}, tensorboard_log=str(out_dir / "tb"), seed=config.seed,
        device="cpu", verbose=0,
    )
    curve: list[dict] = []
    started = time.perf_counter()

    def record() -> None:
        row = {"steps": int(sac.num_timesteps), "wall_s": round(time.perf_counter() - started, 1),
               **evaluate_policy(lambda o: sac.predict(o, deterministic=True)[0], eval_env, config.eval_episodes)}
        curve.append(row)
        for key, value in row.items():
            if key != "steps":
                sac.logger.record(f"eval/{key}", value)
        _atomic_write(out_dir / "curve.json", lambda temp: Path(temp).write_text(json.dumps(curve, indent=1)))
        # The policy of every evaluation: a run stopped early still leaves its latest actor.
        save_policy(out_dir / "policy.pt", sac, config, env, {"steps": row["steps"], "final": row, "torch": torch.__version__,
                                                               "train_time_s": row["wall_s"], "decoder": decoder})

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % config.eval_every == 0:
                record()
            return True

    sac.learn(total_timesteps=config.steps, callback=Evaluate(), progress_bar=progress, tb_log_name="sac")
    if not curve or curve[-1]["steps"] != sac.num_timesteps:
        record()
    meta = {"steps": int(sac.num_timesteps), "train_time_s": round(time.perf_counter() - started, 1),
            "final": curve[-1], "torch": torch.__version__, "decoder": decoder}
    save_policy(out_dir / "policy.pt", sac, config, env, meta)
    return meta
