"""Single-skill policy transfer (paper Sec. 3.1, Fig. 3): is LFPC from one nominal trajectory on
par with behavioural cloning from hundreds of noisy rollouts?

For one clip's expert: a time-indexed student MLP pi(s_t, phase_t) (s_t: proprioception and
the reference features - the next 5 reference frames relative to the body, which carry the
drift from the reference that the expert's feedback corrects and proprioception alone does not
show - plus the clip phase as sin/cos/linear features) is trained (a) by LFPC on the nominal with perturbed
copies whose targets are ``a*_t + J_t ds`` and (b) by BC on N noisy rollouts (targets: the
expert's mean action). Every policy is rolled out in physics 20 times per action-noise level,
as are the expert (the TVLQR feedback law ``mu_E`` - here the expert *is* the linear-feedback
policy around its nominal, so the paper's two rows coincide) and the open-loop nominal.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.datasets.bc import RolloutConfig, roll_out, start_on_nominal
from npmp_studio.datasets.features import split_observation
from npmp_studio.datasets.lfpc import LFPCConfig, lfpc_data
from npmp_studio.experts.stage import Expert
from npmp_studio.model.networks import Normaliser, mlp
from npmp_studio.sim import ReferenceFeatures, TrackingEnv

NOISE_LEVELS = (0.0, 0.05, 0.1)


@dataclass(frozen=True)
class SingleSkillConfig:
    bc_rollouts: tuple[int, ...] = (100, 200, 500, 1000)
    lfpc_perturbations: int = 64
    hidden: tuple[int, ...] = (256, 256)
    steps: int = 3000
    batch_size: int = 256
    learning_rate: float = 1e-3
    eval_rollouts: int = 20
    seed: int = 0
    noise_levels: tuple[float, ...] = field(default=NOISE_LEVELS)


def phase_features(t: np.ndarray, steps: int) -> np.ndarray:
    phase = np.asarray(t, dtype=np.float32)[:, None] / max(steps, 1)
    return np.concatenate([phase, np.sin(2 * np.pi * phase), np.cos(2 * np.pi * phase)], 1).astype(np.float32)


class TimeIndexedStudent(nn.Module):
    def __init__(self, proprio_size: int, action_size: int, hidden: tuple[int, ...], steps: int):
        super().__init__()
        self.steps = steps
        self.norm = Normaliser(proprio_size)
        self.net = mlp(proprio_size + 3, hidden, action_size)

    def forward(self, proprio: torch.Tensor, phase: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([self.norm(proprio), phase], -1))


def fit_student(proprio: np.ndarray, time_step: np.ndarray, target: np.ndarray, steps: int, config: SingleSkillConfig) -> TimeIndexedStudent:
    """``proprio``: the student's state input (proprioception and reference features, concatenated)."""
    torch.manual_seed(config.seed)
    student = TimeIndexedStudent(proprio.shape[1], target.shape[1], config.hidden, steps)
    x = torch.from_numpy(proprio.astype(np.float32))
    phase = torch.from_numpy(phase_features(time_step, steps))
    y = torch.from_numpy(target.astype(np.float32))
    student.norm.fit(x)
    optimiser = torch.optim.Adam(student.parameters(), lr=config.learning_rate)
    rng = np.random.default_rng(config.seed)
    for _ in range(config.steps):
        index = torch.from_numpy(rng.integers(0, len(x), min(config.batch_size, len(x))))
        loss = ((student(x[index], phase[index]) - y[index]) ** 2).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return student.eval()


@torch.no_grad()
def evaluate_policy(reference: ReferenceTrajectory, expert: Expert, act, noise: float, rollouts: int, seed: int) -> dict:
    """``act(env, t) -> action``; from the expert's start state, 20 noisy rollouts."""
    env = TrackingEnv(ReferenceFeatures.from_trajectory(reference))
    steps = min(expert.steps, env.last_step)
    falls, returns = 0, []
    for k in range(rollouts):
        rng = np.random.default_rng(seed + k)
        start_on_nominal(env, expert, 0)
        total = 0.0
        for t in range(steps):
            action = act(env, t)
            result = env.step(np.clip(action + noise * rng.standard_normal(action.shape), -1, 1))
            if result.failed:
                falls += 1
                break
            total += result.reward
        returns.append(total)
    return {"fall_rate": falls / rollouts, "return": float(np.mean(returns))}


def single_skill_study(reference: ReferenceTrajectory, expert: Expert, config: SingleSkillConfig = SingleSkillConfig(),
                       progress=None) -> dict:
    steps = expert.steps
    say = progress or (lambda message: None)
    policy = expert.policy
    policies, data_seconds = {}, {}

    policies["expert (= linear feedback)"] = lambda env, t: policy.action(env.model, env.data, t)
    policies["open loop"] = lambda env, t: policy.controls[t]
    started = time.perf_counter()
    lfpc = lfpc_data(reference, expert, LFPCConfig(perturbations=config.lfpc_perturbations, seed=config.seed))
    data_seconds["LFPC (1 nominal)"] = time.perf_counter() - started
    copies, s = lfpc.target.shape[:2]
    inputs = np.concatenate([lfpc.proprio, lfpc.reference], -1).reshape(copies * s, -1)
    student = fit_student(inputs, np.tile(np.arange(s), copies), lfpc.target.reshape(copies * s, -1), steps, config)
    say("LFPC student trained")
    policies["LFPC (1 nominal)"] = _student_policy(student)
    for n in config.bc_rollouts:
        started = time.perf_counter()
        rollouts = roll_out(reference, expert, RolloutConfig(rollouts=n, seed=config.seed))
        data_seconds[f"BC ({n} rollouts)"] = time.perf_counter() - started
        inputs = np.concatenate([rollouts.proprio, rollouts.reference.astype(np.float32)], -1)
        policies[f"BC ({n} rollouts)"] = _student_policy(fit_student(inputs, rollouts.time_step, rollouts.mean_action, steps, config))
        say(f"BC {n} student trained")
    # The yardstick: the expert without noise (deterministic, one rollout is all of them).
    expert_return = evaluate_policy(reference, expert, policies["expert (= linear feedback)"], 0.0, 1, 0)["return"]
    rows = []
    for name, act in policies.items():
        row = {"policy": name, "data_seconds": round(data_seconds.get(name, 0.0), 2)}
        for noise in config.noise_levels:
            row[str(noise)] = evaluate_policy(reference, expert, act, noise, config.eval_rollouts, config.seed + 101)
        for noise in config.noise_levels:
            row[str(noise)]["relative_return"] = round(row[str(noise)]["return"] / max(expert_return, 1e-9), 4)
        rows.append(row)
        say(f"evaluated {name}")
    return {"clip": reference.name, "steps": steps, "rows": rows}


def _student_policy(student: TimeIndexedStudent):
    def act(env, t):
        proprio, reference = split_observation(env)
        phase = torch.from_numpy(phase_features(np.array([t]), student.steps))
        return student(torch.from_numpy(np.concatenate([proprio, reference]))[None], phase)[0].numpy()

    return act


def studies_figure(studies: list[dict]) -> str:
    """The grouped bar chart (SVG) of the relative return: a group per clip and noise level, a bar
    per policy (the paper's Fig. 3)."""
    from npmp_studio.figures import grouped_bars_svg

    levels = [key for key in studies[0]["rows"][0] if key not in ("policy", "data_seconds")]
    groups = [f"{study['clip']} @{level}" for study in studies for level in levels]
    policies = [row["policy"] for row in studies[0]["rows"]]
    series = {
        policy: [next(r for r in study["rows"] if r["policy"] == policy)[level]["relative_return"] for study in studies for level in levels]
        for policy in policies
    }
    return grouped_bars_svg(groups, series, "Single-skill transfer: return relative to the expert", y_max=1.2)


def main(argv: list[str] | None = None) -> int:
    """``python -m npmp_studio.validation.single_skill FIGURE.svg STUDY.json ...``: one figure of
    the clips of several ``npmp-studio single-skill --json`` outputs (runs made separately)."""
    import json
    import sys

    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 2:
        print("usage: python -m npmp_studio.validation.single_skill FIGURE.svg STUDY.json [STUDY.json ...]", file=sys.stderr)
        return 2
    studies = []
    for path in argv[1:]:
        try:
            studies += json.loads(Path(path).read_text())["clips"]
        except (OSError, ValueError, KeyError) as error:
            print(f"{path}: not a single-skill --json output ({error})", file=sys.stderr)
            return 2
    Path(argv[0]).write_text(studies_figure(studies))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
