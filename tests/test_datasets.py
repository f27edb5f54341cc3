"""Expert quality under noise, the BC rollouts and the LFPC data built from an expert."""

from __future__ import annotations

import json
import os

import h5py
import pytest
import mujoco
import numpy as np

from npmp_studio.clips.library import ClipLibrary
from npmp_studio.datasets.bc import RolloutConfig, roll_out
from npmp_studio.datasets.lfpc import LFPCConfig, lfpc_data
from npmp_studio.experts.feedback import evaluate
from npmp_studio.facade import DEFAULT_REFERENCES
from npmp_studio.humanoid import load_humanoid


def _reference(name):
    return ClipLibrary(DEFAULT_REFERENCES).load(name)


def test_feedback_expert_beats_open_loop_under_noise(walk_expert):
    reference = _reference("cmu_007_08")
    policy = walk_expert.policy
    closed = evaluate(reference, policy, policy.controls, policy.states[0], 0.1, 8, seed=3)
    opened = evaluate(reference, policy, policy.controls, policy.states[0], 0.1, 8, seed=3, feedback=False)
    assert closed.fall_rate < opened.fall_rate
    assert closed.mean_reward > opened.mean_reward
    assert closed.normalized_length > 0.9


def test_rollouts_log_the_expert_mean_action_at_the_logged_state(walk_expert):
    reference = _reference("cmu_007_08")
    rollouts = roll_out(reference, walk_expert, RolloutConfig(rollouts=4, noise_std=0.1, seed=1))
    steps = len(rollouts.reward)
    assert rollouts.proprio.shape == (steps, 224) and rollouts.reference.shape == (steps, 1085)
    assert rollouts.action.shape == rollouts.mean_action.shape == (steps, 56)
    assert rollouts.episode_start.tolist() == np.concatenate([[0], np.cumsum(rollouts.episode_length)[:-1]]).tolist()
    assert rollouts.episode_start_step[:2].tolist() == [0, 0] and (rollouts.episode_start_step[2:] > 0).all()
    # The noise really was applied, and the targets are mu_E at the states the rollouts visited.
    assert np.abs(rollouts.action - rollouts.mean_action).std() > 0.05
    body = load_humanoid()
    data = mujoco.MjData(body.model)
    for i in (0, 7, steps // 2, steps - 1):
        state = rollouts.state[i].astype(float)
        data.qpos[:], data.qvel[:], data.act[:] = state[: body.nq], state[body.nq : body.nq + body.nv], state[body.nq + body.nv :]
        expected = walk_expert.policy.action(body.model, data, int(rollouts.time_step[i]))
        np.testing.assert_allclose(rollouts.mean_action[i], expected, atol=2e-3)


def test_lfpc_targets_follow_the_feedback_jacobian(walk_expert):
    reference = _reference("cmu_007_08")
    data = lfpc_data(reference, walk_expert, LFPCConfig(perturbations=3, estimate_rollouts=2))
    copies, steps = data.target.shape[:2]
    assert copies == 4 and data.jacobian.shape == (steps, 56, 180) and data.perturbation_std.shape == (180,)
    np.testing.assert_array_equal(data.target[0], np.clip(data.nominal_action, -1, 1))
    assert (data.perturbation_std > 0).mean() > 0.5
    # Finite differences of the expert's feedback law mu_E at a nominal state give J_t, and the
    # stored target is mu_E at the perturbed state.
    body = load_humanoid()
    model, mj = body.model, mujoco.MjData(body.model)
    t = steps // 2
    nominal = walk_expert.policy.states[t]
    for c in (1, 2):
        ds = data.perturbation[c, t].astype(float)
        mj.qpos[:] = nominal[: body.nq]
        mujoco.mj_integratePos(model, mj.qpos, ds[: body.nv], 1.0)
        mj.qvel[:] = nominal[body.nq : body.nq + body.nv] + ds[body.nv : 2 * body.nv]
        mj.act[:] = nominal[body.nq + body.nv :] + ds[2 * body.nv :]
        np.testing.assert_allclose(data.target[c, t], walk_expert.policy.action(model, mj, t), atol=1e-4)
    mj.qpos[:], mj.qvel[:], mj.act[:] = nominal[: body.nq], nominal[body.nq : body.nq + body.nv], nominal[body.nq + body.nv :]
    base = walk_expert.policy.action(model, mj, t)
    free = np.abs(base) < 0.99
    for index in (8, 70, 150):
        eps = 1e-5
        bumped = np.zeros(180)
        bumped[index] = eps
        mj.qpos[:] = nominal[: body.nq]
        mujoco.mj_integratePos(model, mj.qpos, bumped[: body.nv], 1.0)
        mj.qvel[:] = nominal[body.nq : body.nq + body.nv] + bumped[body.nv : 2 * body.nv]
        mj.act[:] = nominal[body.nq + body.nv :] + bumped[2 * body.nv :]
        column = (walk_expert.policy.action(model, mj, t) - base) / eps
        np.testing.assert_allclose(column[free], data.jacobian[t][free, index], rtol=1e-3, atol=1e-3)


def test_dataset_stage_writes_files_and_resumes(tmp_path, walk_expert):
    from npmp_studio.datasets.stage import DatasetConfig, _job

    experts = tmp_path / "experts"
    from npmp_studio.experts.stage import atomic_savez
    import json

    states = np.vstack([walk_expert.policy.states, walk_expert.policy.states[-1:]])
    atomic_savez(experts / "cmu_007_08.npz", record=json.dumps(walk_expert.record), states=states, controls=walk_expert.policy.controls)
    atomic_savez(experts / "feedback" / "cmu_007_08.npz", record=json.dumps(walk_expert.record), key="k1",
                 gains=walk_expert.policy.gains.astype(np.float32))
    config = DatasetConfig(RolloutConfig(rollouts=2), LFPCConfig(perturbations=1, estimate_rollouts=1))
    out = tmp_path / "data"
    # A temporary file left by a killed run does not disturb the next one.
    (out / "bc").mkdir(parents=True)
    (out / "bc" / "cmu_007_08.h5abc.tmp").write_bytes(b"partial")
    job = (str(DEFAULT_REFERENCES), str(experts), str(out), "cmu_007_08", config)
    _job(job)
    with h5py.File(out / "bc" / "cmu_007_08.h5") as f:
        assert f.attrs["format"] == "npmp_studio.bc.v1" and f.attrs["expert_key"] == "k1"
        assert f["proprio"].shape[1] == 224 and f["episode_length"].shape == (2,)
    # The mirrored copy: the same episodes, each state the mirror image of the logged one.
    from npmp_studio.datasets.mirror import mirror_states
    from npmp_studio.humanoid import load_humanoid

    with h5py.File(out / "bc" / "cmu_007_08.h5") as f, h5py.File(out / "bc_mirrored" / "cmu_007_08.h5") as m:
        assert m.attrs["mirrored"] and m.attrs["clip"] == "cmu_007_08" and m.attrs["format"] == "npmp_studio.bc.v1"
        np.testing.assert_array_equal(m["episode_length"][:], f["episode_length"][:])
        np.testing.assert_allclose(m["state"][:], mirror_states(load_humanoid(), f["state"][:].astype(float)), atol=1e-5)
        assert m["proprio"].shape == f["proprio"].shape and not np.allclose(m["proprio"][:], f["proprio"][:])
    stamp = os.stat(out / "bc" / "cmu_007_08.h5").st_mtime_ns
    mirrored_stamp = os.stat(out / "bc_mirrored" / "cmu_007_08.h5").st_mtime_ns
    _job(job)
    assert os.stat(out / "bc" / "cmu_007_08.h5").st_mtime_ns == stamp
    assert os.stat(out / "bc_mirrored" / "cmu_007_08.h5").st_mtime_ns == mirrored_stamp


def test_a_subset_keeps_the_first_clip_start_and_random_start_rollouts_whole(tmp_path, walk_expert):
    """The nested dataset of a data-size comparison: its rollouts are the larger set's, step for step."""
    from npmp_studio.datasets.stage import FORMAT_BC, _write_h5
    from npmp_studio.datasets.subset import main, subset_dataset

    rollouts = roll_out(_reference("cmu_007_08"), walk_expert, RolloutConfig(rollouts=4, seed=3))
    source = tmp_path / "d4"
    _write_h5(source / "bc" / "cmu_007_08.h5", {"format": FORMAT_BC, "split": "train", "config": json.dumps(
        {"noise_std": 0.1, "random_start_fraction": 0.5, "rollouts": 4, "seed": 3})},
        {k: getattr(rollouts, k) for k in rollouts.__dataclass_fields__})
    kept = subset_dataset(source, tmp_path / "d2", 2)
    with h5py.File(source / "bc" / "cmu_007_08.h5") as f, h5py.File(tmp_path / "d2" / "bc" / "cmu_007_08.h5") as g:
        starts, lengths = f["episode_start"][:], f["episode_length"][:]
        # Episode 0 starts at the clip start, episode 2 at a random step: the subset is those two.
        np.testing.assert_array_equal(g["episode_seed"][:], f["episode_seed"][:][[0, 2]])
        np.testing.assert_array_equal(g["episode_start"][:], [0, lengths[0]])
        rows = np.r_[starts[0]:starts[0] + lengths[0], starts[2]:starts[2] + lengths[2]]
        np.testing.assert_array_equal(g["mean_action"][:], f["mean_action"][:][rows])
        np.testing.assert_array_equal(g["proprio"][:], f["proprio"][:][rows])
        assert kept == {"cmu_007_08": len(rows)}
        assert json.loads(g.attrs["config"])["rollouts"] == 2 and g.attrs["split"] == "train"
    # More rollouts than the source holds, or a bad argument: a clear error, nothing written.
    with pytest.raises(ValueError, match="fewer than"):
        subset_dataset(source, tmp_path / "d6", 6)
    assert not list((tmp_path / "d6" / "bc").glob("*"))
    assert main([str(source), str(tmp_path / "d0"), "many"]) == 2


def test_dataset_stage_uses_a_shipped_nominal_where_the_work_folder_has_no_expert(tmp_path, walk_expert):
    """A fresh checkout has no experts' work folder: the stage takes the shipped nominal with
    its gains fitted (here the cache is seeded with the fixture's gains, so the law is known),
    keys the data by the nominal's hash and skips a clip whose record says it is not working."""
    import json

    from npmp_studio.datasets.stage import DatasetConfig, build_datasets, working_experts
    from npmp_studio.experts.nominal import _store_gains, nominal_digest
    from npmp_studio.experts.stage import atomic_savez

    nominals, work = tmp_path / "nominals", tmp_path / "work"
    states = np.vstack([walk_expert.policy.states, walk_expert.policy.states[-1:]])
    for name in ("cmu_007_08", "cmu_007_01"):
        atomic_savez(nominals / f"{name}.npz", states=states, controls=walk_expert.policy.controls)
    _store_gains(work / "fitted_gains" / "cmu_007_08.npz", nominal_digest(nominals, "cmu_007_08"),
                 walk_expert.policy.gains.astype(np.float32))
    summary = tmp_path / "experts.json"
    summary.write_text(json.dumps([{"clip": "cmu_007_08", "working": True, "mean_reward": 0.7},
                                   {"clip": "cmu_007_01", "working": False}]))
    config = DatasetConfig(RolloutConfig(rollouts=2, noise_std=0.0), LFPCConfig(perturbations=1, estimate_rollouts=1), mirror=False)
    out = tmp_path / "data"
    done, broken = build_datasets(DEFAULT_REFERENCES, work, out, config=config, nominal_dir=nominals,
                                  experts_summary=summary, progress=False)
    assert done == ["cmu_007_08"] and broken == ["cmu_007_01"]
    with h5py.File(out / "bc" / "cmu_007_08.h5") as f:
        assert f.attrs["expert_key"] == "nominal-sha1:" + nominal_digest(nominals, "cmu_007_08")
        assert json.loads(f.attrs["expert_record"])["mean_reward"] == 0.7
        # Without noise, the first rollout's actions are the fixture's feedback law at its states.
        body = load_humanoid()
        data = mujoco.MjData(body.model)
        state = f["state"][4].astype(float)
        data.qpos[:], data.qvel[:], data.act[:] = state[: body.nq], state[body.nq : body.nq + body.nv], state[body.nq + body.nv :]
        np.testing.assert_allclose(f["mean_action"][4], walk_expert.policy.action(body.model, data, int(f["time_step"][4])), atol=2e-3)
    assert (out / "lfpc" / "cmu_007_08.h5").is_file()
    # Without the nominals the work folder alone has nothing; an unknown clip names both folders.
    assert working_experts(work) == ([], [])
    with pytest.raises(FileNotFoundError, match="nominals"):
        working_experts(work, ["cmu_999_99"], nominal_dir=nominals)


def test_a_nominal_with_weights_of_its_own_overrides_the_work_folders_gains(tmp_path, walk_expert):
    """A tuned nominal (``feedback_weights``) is the clip's expert even where the work folder
    has a run: its gains (here seeded in the cache under the nominal's hash and weights) make
    the data, not the work folder's (here zero: open loop)."""
    import json

    from npmp_studio.datasets.stage import DatasetConfig, build_datasets
    from npmp_studio.experts.nominal import _store_gains, nominal_digest, weights_digest
    from npmp_studio.experts.stage import atomic_savez
    from npmp_studio.experts.tuning import CANDIDATES

    nominals, work = tmp_path / "nominals", tmp_path / "work"
    states = np.vstack([walk_expert.policy.states, walk_expert.policy.states[-1:]])
    weights = weights_digest(CANDIDATES["states_x3"])
    atomic_savez(nominals / "cmu_007_08.npz", states=states, controls=walk_expert.policy.controls, feedback_weights=np.array(weights))
    record = json.dumps({"clip": "cmu_007_08", "working": True})
    atomic_savez(work / "cmu_007_08.npz", record=record, states=states, controls=walk_expert.policy.controls)
    atomic_savez(work / "feedback" / "cmu_007_08.npz", record=record, key="work", gains=np.zeros_like(walk_expert.policy.gains, np.float32))
    _store_gains(work / "fitted_gains" / "cmu_007_08.npz", nominal_digest(nominals, "cmu_007_08") + ":" + weights,
                 walk_expert.policy.gains.astype(np.float32))
    summary = tmp_path / "experts.json"
    summary.write_text(json.dumps([{"clip": "cmu_007_08", "working": True}]))
    config = DatasetConfig(RolloutConfig(rollouts=1, noise_std=0.1), LFPCConfig(perturbations=1, estimate_rollouts=1), mirror=False)
    out = tmp_path / "data"
    build_datasets(DEFAULT_REFERENCES, work, out, config=config, nominal_dir=nominals, experts_summary=summary, progress=False)
    body = load_humanoid()
    data = mujoco.MjData(body.model)
    with h5py.File(out / "bc" / "cmu_007_08.h5") as f:
        assert f.attrs["expert_key"] == "nominal-sha1:" + nominal_digest(nominals, "cmu_007_08")
        feedback = []
        for row in range(min(20, len(f["state"]))):
            state, step = f["state"][row].astype(float), int(f["time_step"][row])
            data.qpos[:], data.qvel[:], data.act[:] = state[: body.nq], state[body.nq : body.nq + body.nv], state[body.nq + body.nv :]
            np.testing.assert_allclose(f["mean_action"][row], walk_expert.policy.action(body.model, data, step), atol=2e-3)
            feedback.append(np.abs(f["mean_action"][row] - np.clip(walk_expert.policy.controls[step], -1, 1)).max())
    assert max(feedback) > 1e-2  # the noisy states get feedback: not the work folder's zero gains (open loop)


def test_mirrored_controls_from_the_mirrored_state_replay_the_mirror_image_in_physics(walk_expert):
    """The mirror maps (state, velocities, activations, controls) agree with MuJoCo: the expert's
    nominal controls mirrored, from the mirrored start, walk the mirror image of the walk."""
    import mujoco

    from npmp_studio.clips.mirror import mirror_controls, mirror_qpos
    from npmp_studio.datasets.mirror import mirror_states
    from npmp_studio.humanoid import load_humanoid

    body = load_humanoid()
    nq, nv = body.nq, body.nv
    original, mirrored = mujoco.MjData(body.model), mujoco.MjData(body.model)
    start = walk_expert.policy.states[0]
    for data, state in ((original, start), (mirrored, mirror_states(body, start[None])[0])):
        data.qpos[:], data.qvel[:], data.act[:] = state[:nq], state[nq : nq + nv], state[nq + nv :]
    controls = walk_expert.policy.controls[:10]
    for control, mirrored_control in zip(controls, mirror_controls(body, controls)):
        original.ctrl[:], mirrored.ctrl[:] = control, mirrored_control
        mujoco.mj_step(body.model, original, 6)
        mujoco.mj_step(body.model, mirrored, 6)
    image = mirror_qpos(body, original.qpos[None])[0]
    assert np.abs(image[:3] - mirrored.qpos[:3]).max() < 0.01  # 0.3 s of walking: the root within 1 cm
    assert np.median(np.abs(image[7:] - mirrored.qpos[7:])) < 0.005  # joints (the few at an asymmetric limit aside)
    # The mirror image is not the walk itself (the check above is not trivial).
    assert np.abs(image[7:] - original.qpos[7:]).max() > 0.1


def test_mirrored_velocities_are_the_rate_of_the_mirrored_poses():
    import mujoco

    from npmp_studio.clips.mirror import mirror_qpos, mirror_qvel
    from npmp_studio.humanoid import load_humanoid

    body = load_humanoid()
    clip = _reference("cmu_007_08")
    poses = clip.qpos[20:22]
    image = mirror_qpos(body, poses)
    rate, image_rate = np.zeros(body.nv), np.zeros(body.nv)
    mujoco.mj_differentiatePos(body.model, rate, clip.dt_s, poses[0], poses[1])
    mujoco.mj_differentiatePos(body.model, image_rate, clip.dt_s, image[0], image[1])
    mirrored = mirror_qvel(body, rate[None])[0]
    low, high = body.joint_range_rad[:, 0], body.joint_range_rad[:, 1]
    free = ((image[:, 7:] > low + 1e-9) & (image[:, 7:] < high - 1e-9)).all(axis=0)  # joints not clipped at a limit
    np.testing.assert_allclose(mirrored[:6], image_rate[:6], atol=1e-3)
    np.testing.assert_allclose(mirrored[6:][free], image_rate[6:][free], atol=1e-6)



def test_single_skill_lfpc_student_beats_open_loop_under_noise(walk_expert):
    """Issue 8's check: a time-indexed student trained by LFPC from the one nominal of a walk
    on which open loop always falls under noise 0.05 falls less and returns more."""
    from npmp_studio.validation.single_skill import SingleSkillConfig, single_skill_study

    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    config = SingleSkillConfig(bc_rollouts=(), eval_rollouts=6, noise_levels=(0.05,))
    study = single_skill_study(_reference("cmu_007_08"), walk_expert, config)
    rows = {row["policy"]: row["0.05"] for row in study["rows"]}
    assert rows["open loop"]["fall_rate"] == 1.0
    assert rows["LFPC (1 nominal)"]["fall_rate"] < rows["open loop"]["fall_rate"]
    assert rows["LFPC (1 nominal)"]["return"] > rows["open loop"]["return"]


def test_single_skill_figure_combines_separate_runs(tmp_path):
    import json

    from npmp_studio.validation.single_skill import main

    def study(clip, lfpc):
        level = lambda r: {"fall_rate": 0.0, "return": 1.0, "relative_return": r}  # noqa: E731
        return {"clip": clip, "steps": 10, "rows": [
            {"policy": "open loop", "data_seconds": 0.0, "0.0": level(1.0), "0.05": level(0.5)},
            {"policy": "LFPC (1 nominal)", "data_seconds": 1.0, "0.0": level(lfpc), "0.05": level(lfpc)}]}

    (tmp_path / "a.json").write_text(json.dumps({"clips": [study("walk", 0.9)]}))
    (tmp_path / "b.json").write_text(json.dumps({"clips": [study("run", 0.7)]}))
    assert main([str(tmp_path / "fig.svg"), str(tmp_path / "a.json"), str(tmp_path / "b.json")]) == 0
    svg = (tmp_path / "fig.svg").read_text()
    assert svg.startswith("<svg") and "walk @0.05" in svg and "run @0.0" in svg and "LFPC (1 nominal)" in svg
    (tmp_path / "bad.json").write_text("{}")
    assert main([str(tmp_path / "fig2.svg"), str(tmp_path / "bad.json")]) == 2 and not (tmp_path / "fig2.svg").exists()
