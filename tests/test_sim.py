"""The simulation agrees with dm_control's own tracking task, and never pushes the humanoid.

Each story runs dm_control's ``MultiClipMocapTracking`` (``comic`` reward, 2020 walker, flat
floor) on a clip of a small real library and our ``TrackingEnv`` on the same clip with the same
actions, and compares what both report after every step.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from npmp_studio.sim import (
    PROPRIOCEPTION_TABLE,
    REFERENCE_TABLE,
    ReferenceFeatures,
    TrackingConfig,
    TrackingEnv,
)

ALL_REFERENCE = tuple(spec.name for spec in REFERENCE_TABLE)
ALL_FEATURES = tuple(spec.name for spec in PROPRIOCEPTION_TABLE) + ALL_REFERENCE
TOLERANCE = 1e-6


def dm_control_env(library, clip: str, start_step: int):
    from dm_control import composer
    from dm_control.locomotion.arenas import floors
    from dm_control.locomotion.tasks.reference_pose import tracking, types
    from dm_control.locomotion.walkers import cmu_humanoid

    warnings.simplefilter("ignore", DeprecationWarning)  # its loader, on every reset
    task = tracking.MultiClipMocapTracking(
        walker=cmu_humanoid.CMUHumanoidPositionControlledV2020,
        arena=floors.Floor(),
        ref_path=str(library),
        ref_steps=(1, 2, 3, 4, 5),
        dataset=types.ClipCollection(ids=(clip,), start_steps=(start_step,)),
        reward_type="comic",
        always_init_at_clip_start=True,
    )
    return task, composer.Environment(task=task, random_state=0)


def assert_same_observation(ours: dict, theirs: dict, names: tuple[str, ...], when: str) -> None:
    for name in names:
        np.testing.assert_allclose(
            ours[name], np.asarray(theirs[name]).reshape(-1), atol=TOLERANCE, rtol=0, err_msg=f"{name} {when}"
        )


@pytest.mark.parametrize(
    "clip, start_step, noise",
    [("cmu_002_03", 0, 0.1), ("amc_walk_1", 4, 0.03)],
)
def test_reward_termination_and_observations_equal_dm_control(small_library, clip, start_step, noise):
    task, theirs = dm_control_env(small_library, clip, start_step)
    reference = ReferenceFeatures.from_library(small_library, clip)
    ours = TrackingEnv(reference, TrackingConfig(reference_observables=ALL_REFERENCE))
    # dm_control caches reference_ego_bodies_quats by clip-relative step and fills the cache
    # before the episode's start is chosen, so its first 5 steps are stale when the episode
    # does not start at frame 0: compare that feature only for starts at 0.
    names = ALL_FEATURES if start_step == 0 else tuple(n for n in ALL_FEATURES if "ego_bodies" not in n)

    first = theirs.reset()
    ours.reset(start_step)
    # Both read the same stored reference (float32 on disk); dm_control's starts at the start step.
    stored = task._clip_reference_features
    for key in ("joints", "body_positions", "body_quaternions", "center_of_mass", "appendages", "joints_velocity"):
        np.testing.assert_array_equal(getattr(reference, key)[start_step:], stored[key], err_msg=key)
    assert ours.last_step - start_step == task._last_step
    assert_same_observation(ours.observation(), first.observation, names, "at reset")

    rng = np.random.default_rng(0)
    steps = 0
    while True:
        action = ours.hold_action() + noise * rng.standard_normal(56)
        expected = theirs.step(action)
        result = ours.step(action)
        steps += 1
        when = f"after step {steps}"
        assert result.reward == pytest.approx(expected.reward, abs=TOLERANCE), when
        assert result.termination_error == pytest.approx(task._termination_error, abs=TOLERANCE), when
        for channel, value in result.terms.channels().items():
            assert value == pytest.approx(task.last_reward_channels[channel], abs=TOLERANCE), (channel, when)
        assert result.discount == expected.discount, when
        assert result.done == expected.last(), when
        assert_same_observation(ours.observation(), expected.observation, names, when)
        if result.done:
            break
    assert steps >= 10


def test_the_root_is_never_pushed_and_actions_are_clipped(small_library):
    reference = ReferenceFeatures.from_library(small_library, "amc_walk_1")
    env = TrackingEnv(reference)
    twin = TrackingEnv(reference)
    env.reset(0)
    twin.reset(0)
    rng = np.random.default_rng(1)
    for _ in range(10):
        action = 3.0 * rng.standard_normal(56)  # far outside [-1, 1]
        env.step(action)
        twin.step(np.clip(action, -1.0, 1.0))
        assert np.all(np.abs(env.data.ctrl) <= 1.0)
        np.testing.assert_array_equal(env.data.qpos, twin.data.qpos)
        assert not np.any(env.data.qfrc_applied) and not np.any(env.data.xfrc_applied)
    with pytest.raises(ValueError, match="expected"):
        env.step(np.zeros(55))


def test_holding_the_reference_from_a_held_start_earns_near_the_maximum(small_library):
    reference = ReferenceFeatures.from_library(small_library, "amc_walk_1")
    held = TrackingEnv(reference, TrackingConfig(initial_activation="hold_reference"))
    held.reset(0)
    np.testing.assert_allclose(held.data.act, held.hold_action(reference.joints[0]))
    first = held.step(held.hold_action())
    # The comic reward is at most 1.45 (0.5 * 1 + 0.5 * 1.9). Holding the next frame's angles
    # keeps the pose (termination error ~1 cm / 0.01 rad) but not the reference's joint
    # velocities, so the joints-velocity term (up to 0.5) is mostly lost: about 0.95 in all.
    assert first.termination_error < 0.02 and first.terms.body_quaternions > 0.3
    assert first.reward > 0.9 and not first.done
    # From dm_control's zero activations the same action earns less: the filter lags.
    zero = TrackingEnv(reference)
    zero.reset(0)
    assert zero.step(zero.hold_action()).reward < first.reward


def test_a_snapshot_replays_the_same_steps(small_library):
    env = TrackingEnv(ReferenceFeatures.from_library(small_library, "cmu_002_03"))
    env.reset(2)
    env.step(env.hold_action())
    snapshot = env.get_state()
    actions = [env.hold_action() + 0.05 * np.random.default_rng(i).standard_normal(56) for i in range(5)]
    first = [env.step(a).reward for a in actions]
    env.set_state(snapshot)
    assert env.time_step == 3
    assert [env.step(a).reward for a in actions] == first


def test_observation_sizes_follow_the_feature_table(small_library):
    env = TrackingEnv(ReferenceFeatures.from_library(small_library, "cmu_002_03"))
    env.reset(0)
    sizes = env.observation_sizes()
    assert sum(sizes[spec.name] for spec in PROPRIOCEPTION_TABLE) == 224
    assert sizes["walker/reference_rel_bodies_pos_local"] == 5 * 31 * 3
    assert sizes["walker/reference_rel_bodies_quats"] == 5 * 31 * 4
    assert {k: v.size for k, v in env.observation().items()} == sizes
    assert env.flat_observation().shape == (224 + 465 + 620,)
    assert set(env.observation()["walker/sensors_touch"]) <= {0.0, 1.0}


def test_features_computed_from_a_trajectory_match_the_stored_ones(small_library):
    from npmp_studio.clips.library import ClipLibrary

    stored = ReferenceFeatures.from_library(small_library, "cmu_002_03")
    computed = ReferenceFeatures.from_trajectory(ClipLibrary(small_library).load("cmu_002_03"))
    for key in ("body_positions", "body_quaternions", "appendages", "center_of_mass"):
        np.testing.assert_allclose(getattr(computed, key), getattr(stored, key), atol=1e-5, err_msg=key)


def test_episode_bounds_are_checked(small_library):
    env = TrackingEnv(ReferenceFeatures.from_library(small_library, "cmu_002_03"))
    with pytest.raises(ValueError, match="start step"):
        env.reset(env.last_step)
    env.reset(env.last_step - 1)
    assert env.step(env.hold_action()).clip_ended
    with pytest.raises(RuntimeError, match="reset"):
        env.step(env.hold_action())
