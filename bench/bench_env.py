"""Control steps per second: ``TrackingEnv`` vs raw ``mj_step`` vs dm_control's tracking env.

All three run the same trajectories: the actions and episode starts are recorded once from
``TrackingEnv`` (a pose-holding policy with a little noise, reset at the clip start whenever an
episode ends), then replayed by raw MuJoCo (6 ``mj_step`` per control step, nothing else) and
by dm_control's ``MultiClipMocapTracking`` (``comic`` reward) env on the same clip. Only steps
are timed, not resets; ours and raw are repeated interleaved and the best time of each is kept.

    OPENBLAS_NUM_THREADS=1 python bench/bench_env.py [--clip cmu_005_01] [--steps 3000]
"""

from __future__ import annotations

import argparse
import os
import time
import warnings
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "disable")
warnings.filterwarnings("ignore")

import mujoco
import numpy as np

from npmp_studio.sim import ReferenceFeatures, TrackingEnv

REPO = Path(__file__).resolve().parents[1]


def record_episodes(env: TrackingEnv, num_steps: int, noise: float, seed: int) -> list[np.ndarray]:
    """Actions of consecutive episodes from the clip start, ``num_steps`` in all."""
    rng = np.random.default_rng(seed)
    episodes, actions, total = [], [], 0
    env.reset(0)
    while total < num_steps:
        action = np.clip(env.hold_action() + noise * rng.standard_normal(env.model.nu), -1, 1)
        actions.append(action)
        total += 1
        if env.step(action).done or total == num_steps:
            episodes.append(np.array(actions))
            actions = []
            env.reset(0)
    return episodes


def time_ours(env: TrackingEnv, episodes: list[np.ndarray], observe: bool) -> float:
    elapsed = 0.0
    for actions in episodes:
        env.reset(0)
        start = time.perf_counter()
        for action in actions:
            env.step(action)
            if observe:
                env.observation()
        elapsed += time.perf_counter() - start
    return elapsed


def time_raw(env: TrackingEnv, episodes: list[np.ndarray]) -> float:
    model, data = env.model, mujoco.MjData(env.model)
    substeps = env.num_substeps
    elapsed = 0.0
    for actions in episodes:
        mujoco.mj_resetData(model, data)
        data.qpos[:] = env.reference.qpos(0)
        data.qvel[:] = env.reference.qvel(0)
        mujoco.mj_forward(model, data)
        start = time.perf_counter()
        for action in actions:
            data.ctrl[:] = action
            mujoco.mj_step(model, data, substeps)
        elapsed += time.perf_counter() - start
    return elapsed


def time_dm_control(library: Path, clip: str, episodes: list[np.ndarray]) -> tuple[float, int]:
    from dm_control import composer
    from dm_control.locomotion.arenas import floors
    from dm_control.locomotion.tasks.reference_pose import tracking, types
    from dm_control.locomotion.walkers import cmu_humanoid

    warnings.simplefilter("ignore")
    task = tracking.MultiClipMocapTracking(
        walker=cmu_humanoid.CMUHumanoidPositionControlledV2020,
        arena=floors.Floor(),
        ref_path=str(library),
        ref_steps=(1, 2, 3, 4, 5),
        dataset=types.ClipCollection(ids=(clip,), start_steps=(0,)),
        reward_type="comic",
        always_init_at_clip_start=True,
    )
    env = composer.Environment(task=task, random_state=0)
    warnings.simplefilter("ignore")  # dm_control's loader warns on every reset
    elapsed, steps = 0.0, 0
    for actions in episodes:
        env.reset()
        start = time.perf_counter()
        for action in actions:
            env.step(action)
        elapsed += time.perf_counter() - start
        steps += len(actions)
    return elapsed, steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--library", type=Path, default=REPO / "assets" / "library.h5")
    parser.add_argument("--clip", default="cmu_005_01")
    parser.add_argument("--steps", type=int, default=3000, help="control steps for ours and raw")
    parser.add_argument("--dm-steps", type=int, default=1000, help="control steps for dm_control")
    parser.add_argument("--noise", type=float, default=0.05)
    parser.add_argument("--repeats", type=int, default=3, help="interleaved repeats (best is kept)")
    args = parser.parse_args()

    env = TrackingEnv(ReferenceFeatures.from_library(args.library, args.clip))
    episodes = record_episodes(env, args.steps, args.noise, seed=0)
    num_steps = sum(len(e) for e in episodes)
    # Interleaved repeats, best of each: the machine's noise hits all three alike.
    ours, ours_no_obs, raw = float("inf"), float("inf"), float("inf")
    for _ in range(args.repeats):
        ours = min(ours, time_ours(env, episodes, observe=True))
        ours_no_obs = min(ours_no_obs, time_ours(env, episodes, observe=False))
        raw = min(raw, time_raw(env, episodes))
    dm_episodes, count = [], 0
    for actions in episodes:
        if count >= args.dm_steps:
            break
        dm_episodes.append(actions)
        count += len(actions)
    dm_time, dm_steps = time_dm_control(args.library, args.clip, dm_episodes)

    rates = {
        "TrackingEnv (step + reward + observation)": num_steps / ours,
        "TrackingEnv (step + reward)": num_steps / ours_no_obs,
        "raw mj_step x6": num_steps / raw,
        "dm_control composer env.step": dm_steps / dm_time,
    }
    print(f"clip {args.clip}, {len(episodes)} episodes, {num_steps} control steps "
          f"({dm_steps} for dm_control), {env.num_substeps} physics steps each, "
          f"observation {sum(env.observation_sizes().values())} floats")
    print(f"| {'what':<44} | {'control steps/s':>15} | {'us/step':>8} |")
    print(f"|{'-' * 46}|{'-' * 17}|{'-' * 10}|")
    for name, rate in rates.items():
        print(f"| {name:<44} | {rate:>15.0f} | {1e6 / rate:>8.1f} |")
    full = rates["TrackingEnv (step + reward + observation)"]
    print(f"ours / raw: {full / rates['raw mj_step x6']:.2f} (target >= 0.70)")
    print(f"ours / dm_control: {full / rates['dm_control composer env.step']:.1f}x (target >= 3x)")


if __name__ == "__main__":
    main()
