"""Reuse of the motor primitives: the tasks' rewards, the latent-action environment with the
shipped decoder, a short SAC run that writes a loadable policy, and the CLI's errors."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest
import torch

from npmp_studio.cli import main
from npmp_studio.facade import DEFAULT_MODEL, DEFAULT_REFERENCES
from npmp_studio.humanoid import CONTROL_DT_S, load_humanoid
from npmp_studio.reuse.env import HumanoidTaskEnv, ReuseEnvConfig, load_decoder, start_states
from npmp_studio.reuse.tasks import GoToTarget, GoToTargetConfig, TargetSpeed
from npmp_studio.reuse.train import ReuseTrainConfig, load_policy, make_env, train_reuse

START_CLIP = "cmu_007_08"
needs_model = pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no shipped model")


def standing_data():
    body = load_humanoid()
    data = mujoco.MjData(body.model)
    data.qpos[:] = body.standing_qpos()
    mujoco.mj_kinematics(body.model, data)
    return body, data


def test_go_to_target_rewards_near_steps_and_counts_reached_and_missed():
    body, data = standing_data()
    task = GoToTarget(GoToTargetConfig(dwell_steps=3, target_time_limit_s=0.3), root_body=body.root_body_id)
    rng = np.random.default_rng(0)
    task.reset(rng, data)
    distance = np.linalg.norm(task.target - data.qpos[:2])
    assert 1.0 <= distance <= 3.0
    task.place_target(data.qpos[:2] + [0.2, 0.0])
    assert [task.step(data, rng) for _ in range(3)] == [1.0, 1.0, 1.0]
    assert task.reached == 1 and np.linalg.norm(task.target - data.qpos[:2]) >= 1.0
    # A far target: no reward, missed when its 0.3 s (10 steps) run out.
    rewards = [task.step(data, rng) for _ in range(10)]
    assert sum(rewards) == 0.0 and task.missed == 1
    assert task.metrics()["success_rate"] == pytest.approx(0.5)
    observed = task.observe(data)
    assert observed.shape == (4,) and observed[2] == pytest.approx(np.linalg.norm(task.target - data.qpos[:2]))


def test_target_speed_measures_forward_displacement():
    body, data = standing_data()
    task = TargetSpeed(root_body=body.root_body_id)
    task.reset(np.random.default_rng(0), data)
    task.set_target(1.0)
    forward = data.xmat[body.root_body_id].reshape(3, 3)[:2, 0]
    forward /= np.linalg.norm(forward)
    data.qpos[:2] += forward * 1.0 * CONTROL_DT_S  # exactly 1 m/s along the heading
    mujoco.mj_kinematics(body.model, data)
    assert task.step(data, np.random.default_rng(0)) == pytest.approx(1.0)
    data.qpos[:2] += forward * 0.5 * CONTROL_DT_S  # 0.5 m/s: half a metre per second short
    reward = task.step(data, np.random.default_rng(0))
    assert reward == pytest.approx(np.exp(-0.5 * (0.5 / task.config.sigma_mps) ** 2))
    assert task.metrics()["mean_abs_speed_error_mps"] == pytest.approx(0.25)


@needs_model
@pytest.mark.parametrize("action_space", ["latent", "raw"])
def test_environment_steps_physics_without_root_forces(action_space):
    starts = start_states(DEFAULT_REFERENCES, [START_CLIP])
    env = HumanoidTaskEnv(ReuseEnvConfig(task="speed", action_space=action_space, episode_s=0.6), starts, load_decoder(DEFAULT_MODEL))
    assert env.action_space.shape == ((60,) if action_space == "latent" else (56,))
    first, info = env.reset(seed=3)
    assert info["clip"] == START_CLIP and first.shape == env.observation_space.shape
    np.testing.assert_allclose(env.data.qpos, starts[0].qpos)
    observations, done = [first], False
    while not done:
        obs, reward, terminated, truncated, info = env.step(np.zeros(env.action_space.shape))
        assert 0.0 <= reward <= 1.0 and np.isfinite(obs).all()
        assert not env.data.xfrc_applied.any() and not env.data.qfrc_applied.any()
        observations.append(obs)
        done = terminated or truncated
    assert truncated and env.steps == 20 and "mean_abs_speed_error_mps" in info
    assert not np.allclose(observations[0], observations[-1])  # the walker moved
    # Same seed, same actions: the same episode.
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(again, first)


@needs_model
def test_latent_action_is_decoded_by_the_frozen_decoder():
    starts = start_states(DEFAULT_REFERENCES, [START_CLIP])
    decoder = load_decoder(DEFAULT_MODEL)
    env = HumanoidTaskEnv(ReuseEnvConfig(task="go_to_target"), starts, decoder)
    env.reset(seed=0)
    action = np.linspace(-1, 1, 60)
    controls = env.controls(action)
    expected = decoder.model.decode(torch.from_numpy(env.proprio().astype(np.float32))[None],
                                    torch.from_numpy((2.0 * action).astype(np.float32))[None])[0].numpy()
    np.testing.assert_allclose(controls, expected, atol=1e-6)
    assert all(not p.requires_grad for p in decoder.model.parameters())


@needs_model
def test_short_sac_run_writes_a_policy_equal_to_its_actor(tmp_path):
    config = ReuseTrainConfig(env=ReuseEnvConfig(task="speed", episode_s=0.9), steps=160, learning_starts=64,
                              batch_size=32, hidden=(32, 32), eval_every=80, eval_episodes=1, start_clips=(START_CLIP,))
    meta = train_reuse(config, tmp_path, progress=False)
    assert meta["steps"] == 160
    curve = json.loads((tmp_path / "curve.json").read_text())
    assert [row["steps"] for row in curve] == [80, 160]
    assert all("mean_abs_speed_error_mps" in row for row in curve)
    assert any((tmp_path / "tb").rglob("events.*"))
    policy, loaded, _ = load_policy(tmp_path / "policy.pt")
    assert loaded == config
    env = make_env(loaded)
    observation, _ = env.reset(seed=1)
    action = policy.act(observation)
    assert action.shape == (60,) and np.abs(action).max() <= 1.0
    payload = torch.load(tmp_path / "policy.pt", weights_only=True)
    assert payload["format"] == "npmp_studio.reuse.policy.v1"
    from npmp_studio.reuse.report import curve_markdown

    table = curve_markdown([tmp_path])
    assert f"| {tmp_path.name} | 160 |" in table and "mean abs speed error" in table
    # Shipped: paths relative to the repository, the decoder recorded and checked.
    from npmp_studio.reuse.ship import ship_policy

    shipped = ship_policy(tmp_path, tmp_path / "hl.pt")
    stored = json.loads(torch.load(shipped, weights_only=True)["config"])
    assert stored["model"] == "models/npmp.pt" and stored["library"] == "assets/references.h5"
    _, _, meta = load_policy(shipped)
    from npmp_studio.reuse.train import decoder_id

    assert meta["decoder"] == decoder_id(DEFAULT_MODEL)
    # Trained through a run's copy of the shipped decoder: shipped pointing at models/npmp.pt;
    # through another decoder: refused.
    import dataclasses
    import shutil

    from npmp_studio.reuse.train import write_policy

    run_model = tmp_path / "run_model.pt"
    shutil.copyfile(DEFAULT_MODEL, run_model)
    payload = torch.load(tmp_path / "policy.pt", weights_only=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    write_policy(elsewhere / "policy.pt", payload["state_dict"], tuple(payload["sizes"]),
                 dataclasses.replace(config, model=str(run_model)), {"steps": 160})
    stored = json.loads(torch.load(ship_policy(elsewhere, tmp_path / "hl2.pt"), weights_only=True)["config"])
    assert stored["model"] == "models/npmp.pt"
    other = torch.load(run_model, weights_only=True)
    name = next(iter(other["state_dict"]))
    other["state_dict"][name] = other["state_dict"][name] + 1e-3  # other weights, the same card
    torch.save(other, run_model)
    write_policy(elsewhere / "policy.pt", payload["state_dict"], tuple(payload["sizes"]),
                 dataclasses.replace(config, model=str(run_model)), {"steps": 160})
    with pytest.raises(ValueError, match="ship that model first"):
        ship_policy(elsewhere, tmp_path / "hl3.pt")


def test_load_policy_names_the_bad_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_policy(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_text("not torch")
    with pytest.raises(ValueError, match="bad.pt"):
        load_policy(bad)


def test_cli_rejects_bad_arguments(tmp_path, capsys):
    assert main(["train-reuse", "--steps", "0", "--out", str(tmp_path / "r")]) == 2
    assert "--steps must be at least 1" in capsys.readouterr().err
    assert main(["train-reuse", "--model", str(tmp_path / "none.pt"), "--out", str(tmp_path / "r")]) == 2
    assert "none.pt: no such file" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@needs_model
def test_driver_steers_to_a_clicked_target_and_restarts_after_a_fall():
    from npmp_studio.reuse.drive import Driver
    from npmp_studio.reuse.train import HighLevelPolicy

    config = ReuseTrainConfig(env=ReuseEnvConfig(task="go_to_target"), start_clips=(START_CLIP,), hidden=(16,))
    env = make_env(config)
    torch.manual_seed(0)
    driver = Driver(HighLevelPolicy(env.observation_space.shape[0], 60, (16,)), config, env=env)
    driver.set_target_xy([3.0, -1.0])
    frame = driver.step()
    np.testing.assert_allclose(frame.target_xy, [3.0, -1.0])
    assert frame.latent.shape == (60,) and np.abs(frame.latent).max() <= 2.0
    with pytest.raises(ValueError, match="no target speed"):
        driver.set_target_speed(1.0)
    frames = [driver.step() for _ in range(200)]
    restarts = [f for f in frames if f.restarted]
    assert driver.falls == len(restarts) >= 1  # an untrained policy falls; the episode restarts
    np.testing.assert_allclose(frames[-1].target_xy, [3.0, -1.0])  # and the user's target stays
