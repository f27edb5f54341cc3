"""The library is dm_control's mocap layout: its loader and its tracking task run on it."""

from __future__ import annotations

import numpy as np
import pytest

from npmp_studio.clips.features import compute_features
from npmp_studio.clips.library import ClipLibrary, read_foreign_hdf5
from npmp_studio.humanoid import load_humanoid
from npmp_studio.humanoid.model import build_dm_control_physics


def test_humanoid_is_the_2020_position_controlled_walker():
    body = load_humanoid()
    assert body.model.opt.timestep == pytest.approx(0.005)
    assert body.model.nu == 56 and body.num_joints == 56 and body.nq == 63
    assert np.allclose(body.model.actuator_ctrlrange, [[-1.0, 1.0]] * 56)
    assert body.mass_kg == pytest.approx(70.0, rel=1e-3)
    # Every actuator drives one of the mocap joints, each joint exactly once.
    assert sorted(body.actuator_joint_index.tolist()) == list(range(56))


def test_features_equal_dm_control_get_features():
    from dm_control.locomotion.tasks.reference_pose import utils

    body = load_humanoid()
    walker, _, physics = build_dm_control_physics()
    rng = np.random.default_rng(0)
    qpos = np.tile(body.standing_qpos(), (2, 1))
    qpos[:, body.joint_qpos_adr] = rng.uniform(body.joint_range_rad[:, 0], body.joint_range_rad[:, 1], (2, 56))
    qpos[1, :3] += [0.1, -0.05, 0.02]
    features = compute_features(body, qpos, 0.03)
    physics.data.qpos[:] = qpos[0]
    physics.forward()
    theirs = utils.get_features(physics, walker)
    for key in ("position", "quaternion", "joints", "center_of_mass", "end_effectors", "appendages",
                "body_positions", "body_quaternions"):
        np.testing.assert_allclose(features[key][0].reshape(-1), np.asarray(theirs[key]).reshape(-1), atol=1e-12, err_msg=key)


def test_dm_control_loader_reads_our_library_round_trip(small_library):
    from dm_control.locomotion.mocap import loader

    ours = ClipLibrary(small_library)
    dm_loader = loader.HDF5TrajectoryLoader(str(small_library))
    assert sorted(dm_loader.keys()) == sorted(ours.names())
    for name in ours.names():
        clip = ours.load(name)
        trajectory = dm_loader.get_trajectory(name, zero_out_velocities=False)
        as_dict = trajectory.as_dict()
        joints = np.asarray(as_dict["walker/joints"])
        assert joints.shape == (clip.num_frames, 56)
        np.testing.assert_allclose(joints, clip.qpos[:, 7:], atol=1e-6)
        assert trajectory.dt == pytest.approx(0.03)
    # A foreign reader of the same layout gets the same clips back.
    foreign = {clip.name: clip for clip in read_foreign_hdf5(small_library)}
    assert set(foreign) == set(ours.names())


def test_dm_control_tracking_task_runs_on_our_library(small_library):
    from dm_control import composer
    from dm_control.locomotion.arenas import floors
    from dm_control.locomotion.tasks.reference_pose import tracking, types
    from dm_control.locomotion.walkers import cmu_humanoid

    name = ClipLibrary(small_library).names()[0]
    task = tracking.MultiClipMocapTracking(
        walker=cmu_humanoid.CMUHumanoidPositionControlledV2020,
        arena=floors.Floor(),
        ref_path=str(small_library),
        dataset=types.ClipCollection(ids=(name,)),
        ref_steps=(1, 2, 3, 4, 5),
        min_steps=1,
        reward_type="comic",
        always_init_at_clip_start=True,
    )
    env = composer.Environment(task=task, random_state=np.random.RandomState(0))
    step = env.reset()
    assert "walker/reference_rel_joints" in step.observation
    # The episode starts on our reference's first frame.
    clip = ClipLibrary(small_library).load(name)
    walker_joints = env.physics.bind(task._walker.mocap_joints).qpos
    np.testing.assert_allclose(walker_joints, clip.qpos[0, 7:], atol=1e-5)
    step = env.step(np.zeros(56))
    assert np.isfinite(step.reward) and 0.0 < step.reward


def test_features_are_stored_as_dm_control_expects(small_library):
    import h5py

    with h5py.File(small_library, "r") as f:
        name = sorted(f.keys())[0]
        walker = f[name]["walkers/walker_0"]
        num_steps = int(f[name].attrs["num_steps"])
        assert walker["joints"].shape == (56, num_steps)
        assert walker["body_positions"].shape == (3 * 31, num_steps)
        assert walker["appendages"].shape == (15, num_steps)
        assert int(walker.attrs["model"]) == 4  # CMU_2020


def test_importing_a_dm_control_hdf5_file(small_library, tmp_path):
    from npmp_studio.clips.importers import import_file

    clips = import_file(small_library)
    assert {c.name for c in clips} == set(ClipLibrary(small_library).names())
    assert all(c.info.report is not None for c in clips)


def test_a_2019_walker_file_is_refused_with_a_reason():
    import dm_control.locomotion.mocap as mocap_package
    from pathlib import Path

    from npmp_studio.errors import LibraryError

    old_file = Path(mocap_package.__file__).parent / "test_trajectories.h5"  # CMU_2019 walker
    with pytest.raises(LibraryError, match="test_trajectories.h5.*CMU_2020"):
        read_foreign_hdf5(old_file)
