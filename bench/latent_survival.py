"""How long the frozen decoder keeps the walker up when the latents come from what an untrained
high-level policy would give it: the reuse tasks' starting point (issue 7).

    OMP_NUM_THREADS=1 python bench/latent_survival.py [--model models/npmp.pt] [--episodes 12]

Each episode starts as the reuse environment does (the first frame of one of the model's
training clips, actuators holding it) and runs the decoder closed loop with one latent
process until the pelvis drops below 0.5 m or 10 s pass:
- zero: z_t = 0 (the prior's mean);
- white_tanh: z_t = 2 tanh(eps_t), a fresh draw every step (SAC's first, untrained actions);
- ar1_prior: samples of the model's AR(1) prior (what the decoder's training latents look like
  marginally);
- ar1_innovation: z_t = alpha z_{t-1} + sqrt(1 - alpha^2) 2 tanh(eps_t), the innovation-driven
  alternative parameterisation of a high-level action.
Reports the seconds survived (median, mean, max) per process.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from npmp_studio.facade import DEFAULT_MODEL, DEFAULT_REFERENCES
from npmp_studio.reuse.env import HumanoidTaskEnv, ReuseEnvConfig, load_decoder, start_states
from npmp_studio.reuse.train import model_training_clips
from npmp_studio.humanoid import CONTROL_DT_S

PROCESSES = ("zero", "white_tanh", "ar1_prior", "ar1_innovation")


def survive(env: HumanoidTaskEnv, process: str, seed: int) -> float:
    """Seconds the walker stays up under ``process``'s latents from the start ``seed`` draws."""
    rng = np.random.default_rng(seed)
    alpha = env.decoder.model.config.alpha
    innovation_std = np.sqrt(1 - alpha**2)
    scale = env.config.latent_scale
    env.reset(seed=seed)
    z = np.zeros(env.decoder.latent_size)
    for step in range(env.max_steps):
        if process == "white_tanh":
            z = scale * np.tanh(rng.normal(size=z.size))
        elif process == "ar1_prior":
            z = alpha * z + innovation_std * rng.normal(size=z.size) if step else rng.normal(size=z.size)
        elif process == "ar1_innovation":
            z = alpha * z + innovation_std * scale * np.tanh(rng.normal(size=z.size))
        _, _, fallen, truncated, _ = env.step(np.clip(z / scale, -1.0, 1.0))
        if fallen or truncated:
            return (step + 1) * CONTROL_DT_S
    return env.max_steps * CONTROL_DT_S


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=str(DEFAULT_MODEL))
    parser.add_argument("--episodes", type=int, default=12)
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error("--episodes must be at least 1")
    decoder = load_decoder(args.model)
    env = HumanoidTaskEnv(ReuseEnvConfig(task="speed"), start_states(DEFAULT_REFERENCES, model_training_clips(args.model)), decoder)
    print("| latents | episodes | seconds up: median | mean | max |\n|---|---|---|---|---|")
    for process in PROCESSES:
        seconds = [survive(env, process, seed) for seed in range(args.episodes)]
        print(f"| {process} | {args.episodes} | {np.median(seconds):.2f} | {np.mean(seconds):.2f} | {max(seconds):.2f} |", flush=True)


if __name__ == "__main__":
    main()
