"""The iLQR tracker: its chained derivatives and that a solve improves the plan."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import require_data
from npmp_studio.experts.ilqr import ILQRConfig, Tracker
from npmp_studio.humanoid import load_humanoid
from npmp_studio.references.dynamics import accelerations
from npmp_studio.references.feedforward import activations


@pytest.fixture(scope="module")
def tracker():
    require_data()
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.facade import DEFAULT_REFERENCES

    library = ClipLibrary(DEFAULT_REFERENCES)
    reference = library.load("amc_walk_1")
    extras = library.extras("amc_walk_1")
    ctrl, act0 = extras["ctrl"].astype(float), extras["act0"].astype(float)
    body = load_humanoid()
    qvel, _ = accelerations(body, reference.qpos, reference.dt_s)
    acts = activations(body, ctrl, act0)
    config = ILQRConfig(horizon=4, iterations_per_step=1)
    state = np.concatenate([reference.qpos[0], qvel[0], act0])
    return Tracker(body, reference.qpos, qvel, ctrl, acts, config), state, ctrl


def test_chained_control_derivative_matches_finite_differences(tracker):
    solver, state, ctrl = tracker
    control = np.clip(ctrl[0], -0.95, 0.95)
    base, _, b_matrix = solver.step(state, control, True)
    for index in (0, 17, 40):
        bumped = control.copy()
        bumped[index] += 1e-4
        moved, _, _ = solver.step(state, bumped, False)
        column = solver._difference(moved, base) / 1e-4
        np.testing.assert_allclose(b_matrix[:, index], column, rtol=0.05, atol=1e-2)


def test_one_solve_lowers_the_tracking_cost(tracker):
    solver, state, ctrl = tracker
    plan = ctrl[: solver.config.horizon].copy()
    _, _, _, before = solver.rollout(state, plan, 0, False)
    improved, gain, after = solver.optimise(state, plan, 0)
    assert after <= before
    assert improved.shape == plan.shape and np.all(np.abs(improved) <= 1.0)
    assert gain.shape == (56, solver.nx)


def test_reused_jacobians_linearise_only_the_first_and_new_steps_and_still_lower_the_cost(tracker):
    """``jacobian_refresh_steps``: the next solve of a receding horizon takes the previous plan's
    Jacobians beyond its first steps; finite differences only where the horizon is new."""
    solver, state, ctrl = tracker
    reusing = Tracker(solver.body, solver.ref_qpos, solver.ref_qvel, solver.ref_ctrl, solver.ref_act,
                      ILQRConfig(horizon=4, iterations_per_step=1), jacobian_refresh_steps=1)
    linearised = []
    step = reusing.step

    def counting(state, control, linearise):
        linearised.append(linearise)
        return step(state, control, linearise)

    reusing.step = counting
    plan = ctrl[:4].copy()
    first, _, _ = reusing.optimise(state, plan, 0)
    assert sum(linearised) in (4, 5)  # nothing to reuse (and the first step again after an improvement)
    following, _, _ = reusing.step(state, first[0], False)
    linearised.clear()
    shifted = np.vstack([first[1:], ctrl[4:5]])
    _, _, _, before = reusing.rollout(following, shifted, 1, False)
    linearised.clear()
    replanned, _, after = reusing.optimise(following, shifted, 1)
    assert sum(linearised) in (2, 3)  # the first step (refreshed, again after an improvement), frame 4 (new)
    assert after <= before
    full, _, _ = solver.optimise(following, shifted, 1)  # the same solve with every step linearised
    assert np.abs(replanned - full).mean() < 0.05


def test_nominal_jacobians_replace_the_solves_finite_differences(tracker):
    """``nominal_jacobians``: the backward pass takes a nominal's (A, B) by reference frame; the
    rollouts still step the true dynamics."""
    solver, state, ctrl = tracker
    plan = ctrl[:4].copy()
    _, a_list, b_list, before = solver.rollout(state, plan, 0, True)
    fixed = Tracker(solver.body, solver.ref_qpos, solver.ref_qvel, solver.ref_ctrl, solver.ref_act, solver.config,
                    nominal_jacobians=(np.array(a_list), np.array(b_list)))
    linearised = []
    step = fixed.step
    fixed.step = lambda state, control, linearise: linearised.append(linearise) or step(state, control, linearise)
    replanned, _, after = fixed.optimise(state, plan, 0)
    assert not any(linearised) and after <= before
    full, _, _ = solver.optimise(state, plan, 0)  # at the nominal itself its Jacobians are the solve's own
    np.testing.assert_allclose(replanned, full, atol=1e-6)


def test_body_position_cost_gradient_matches_finite_differences(tracker):
    """The Gauss-Newton body term: its gradient in the tangent space is the cost's derivative."""
    solver, state, _ = tracker
    assert solver.config.body_positions > 0 and solver.ref_bodies.shape == (len(solver.ref_qpos), 31, 3)
    moved = state.copy()
    moved[:3] += [0.03, -0.02, 0.01]  # off the reference, so the gradient is not zero
    moved[10] += 0.1
    cost, grad, hess = solver._body_terms(moved, 5, 10.0)
    assert cost > 0 and hess.shape == (solver.nv, solver.nv)
    nq = solver.model.nq
    import mujoco

    for index in (0, 2, 4, 12, 30):
        tangent = np.zeros(solver.nv)
        tangent[index] = 1e-6
        bumped = moved.copy()
        mujoco.mj_integratePos(solver.model, bumped[:nq], tangent, 1.0)
        numeric = (solver._body_terms(bumped, 5, 10.0)[0] - cost) / 1e-6
        assert numeric == pytest.approx(grad[index], rel=1e-3, abs=1e-4)


def test_mpc_swing_clearance_term_holds_swing_soles_above_the_reference_and_lifts_the_plan(tracker):
    """``ILQRConfig.swing_clearance``: on the reference pose each sole point the reference has off
    the floor falls short of its target by the margin (cost ``w m^2 / 2`` each), stance soles cost
    nothing; the gradient is the cost's derivative; and one solve from a swing frame plans the
    swing foot higher than the same solve without the term."""
    import dataclasses

    import mujoco

    from npmp_studio.experts.feedback import SOLE_RADIUS_M, sole_points

    base, state, ctrl = tracker
    config = dataclasses.replace(base.config, swing_clearance=1000.0, swing_clearance_margin=0.03)
    solver = Tracker(base.body, base.ref_qpos, base.ref_qvel, base.ref_ctrl, base.ref_act, config)
    nq = solver.model.nq
    # a foot swings where all its points (heel and toes) are off the floor in the reference
    heights, swing = solver.ref_soles, solver.ref_swing
    assert np.all(heights[swing] > 0.01) and not np.any(swing & (heights <= 0.01))
    swinging = np.flatnonzero(swing.any(axis=1))
    standing = np.flatnonzero(~swing.any(axis=1))
    assert len(swinging) > 20 and len(standing) > 0  # a walk: both kinds of frames
    k = int(swinging[len(swinging) // 2])
    pose = np.concatenate([solver.ref_qpos[k], solver.ref_qvel[k], solver.ref_act[k]])
    cost, grad, _ = solver._clearance_terms(pose, k, 1000.0)
    active = int(swing[k].sum())
    assert active in (5, 10)  # all of a foot's points
    assert cost == pytest.approx(0.5 * 1000.0 * 0.03**2 * active, rel=1e-6)
    still = np.concatenate([solver.ref_qpos[standing[0]], solver.ref_qvel[standing[0]], solver.ref_act[standing[0]]])
    assert solver._clearance_terms(still, int(standing[0]), 1000.0)[0] == 0.0
    for index in (0, 2, 4, 9, 13):
        tangent = np.zeros(solver.nv)
        tangent[index] = 1e-6
        bumped = pose.copy()
        mujoco.mj_integratePos(solver.model, bumped[:nq], tangent, 1.0)
        numeric = (solver._clearance_terms(bumped, k, 1000.0)[0] - cost) / 1e-6
        assert numeric == pytest.approx(grad[index], rel=1e-3, abs=1e-3)

    def planned_swing_height(tracker_):
        plan, _, _ = tracker_.optimise(pose, ctrl[k : k + tracker_.config.horizon].copy(), k)
        states, _, _, _ = tracker_.rollout(pose, plan, k, False)
        data = tracker_.data
        lows = []
        for t, x in enumerate(states[1:], start=1):
            reference = solver.ref_swing[min(k + t, len(solver.ref_swing) - 1)]
            data.qpos[:] = x[:nq]
            mujoco.mj_kinematics(tracker_.model, data)
            heights = np.array([point[2] - SOLE_RADIUS_M for _, point in sole_points(tracker_.model, data)])
            lows.append(heights[reference].min() if reference.any() else np.nan)
        return np.nanmean(lows)

    assert planned_swing_height(solver) > planned_swing_height(base) + 0.002


def test_mpc_restarts_from_a_given_state_and_truncate_plans_no_further_than_the_clip(monkeypatch):
    """``run_expert`` re-plans a nominal's tail from one of its states; with ``past_end="truncate"``
    the last windows end at the reference's last frame instead of aiming at it held still."""
    require_data()
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.experts import mpc
    from npmp_studio.facade import DEFAULT_REFERENCES

    library = ClipLibrary(DEFAULT_REFERENCES)
    reference, extras = library.load("deepmimic_zombie_walk"), library.extras("deepmimic_zombie_walk")
    ctrl, act0 = extras["ctrl"].astype(float), extras["act0"].astype(float)
    config = ILQRConfig(horizon=8, iterations_per_step=1)
    windows: list[int] = []

    class Spy(mpc.Tracker):
        def optimise(self, state, controls, k0):
            windows.append(len(controls))
            return super().optimise(state, controls, k0)

    monkeypatch.setattr(mpc, "Tracker", Spy)
    start = mpc.run_expert(reference, ctrl, act0, config, max_steps=2)
    assert windows == [8, 8] and start.survived_steps == 2
    last_frame = len(reference.qpos) - 1
    body = load_humanoid()
    qvel, _ = accelerations(body, reference.qpos, reference.dt_s)
    acts = activations(body, ctrl, act0)
    for past_end, expected in (("hold", [8, 8]), ("truncate", None)):
        windows.clear()
        run = mpc.run_expert(reference, ctrl, act0, config, first_step=49,
                             first_state=np.concatenate([reference.qpos[49], qvel[49], acts[49]]),
                             first_plan=ctrl[49:57], past_end=past_end)
        assert run.clip_steps == 51 and len(run.controls) == run.survived_steps - 49 == 2
        np.testing.assert_allclose(run.states[0][: body.nq], reference.qpos[49])
        assert windows == (expected or [min(8, last_frame - t) for t in (49, 50)])
    assert windows == [7, 6]  # the clip has 56 frames after step 0: 7 and 6 left from steps 49 and 50
    with pytest.raises(ValueError, match="past_end"):
        mpc.run_expert(reference, ctrl, act0, config, max_steps=1, past_end="mirror")


def test_expert_stage_writes_records_and_nominals_and_resumes(tmp_path):
    require_data()
    import json

    from npmp_studio.experts.stage import ExpertConfig, build_experts
    from npmp_studio.facade import DEFAULT_REFERENCES

    config = ExpertConfig(mpc=ILQRConfig(horizon=2, iterations_per_step=1), rollouts=2, max_steps=4, candidates=())
    work = tmp_path / "work"
    # A summary already there (the shipped one, made elsewhere): its clips' records stay, but
    # not one of a clip the library no longer has.
    shipped_walk = {"clip": "deepmimic_walk", "category": "walk", "normalized_length": 1.0}
    (tmp_path / "experts.json").write_text(json.dumps([{"clip": "gone_clip"}, shipped_walk]))
    records = build_experts(DEFAULT_REFERENCES, tmp_path / "experts.json", tmp_path / "nominal", work_dir=work,
                            names=["deepmimic_jog"], config=config, progress=False)
    [record, kept] = records
    assert kept == shipped_walk
    assert record["clip"] == "deepmimic_jog" and record["category"] == "run"
    assert 0.0 <= record["normalized_length"] <= 1.0
    assert set(record["noise"]) == set(record["open_loop"]) == {"0.05", "0.1"}
    assert json.loads((tmp_path / "experts.json").read_text()) == records
    with np.load(tmp_path / "nominal" / "deepmimic_jog.npz") as nominal:
        assert nominal["controls"].dtype == np.float16 and nominal["states"].shape[0] == nominal["controls"].shape[0] + 1
    cached = (work / "deepmimic_jog.npz").stat().st_mtime_ns
    fitted = (work / "feedback" / "deepmimic_jog.npz").stat().st_mtime_ns
    build_experts(DEFAULT_REFERENCES, tmp_path / "experts.json", tmp_path / "nominal", work_dir=work,
                  names=["deepmimic_jog"], config=config, progress=False)
    assert (work / "deepmimic_jog.npz").stat().st_mtime_ns == cached
    # The jog is tuned since (weights in its record and nominal, as experts.tuning writes them);
    # a run for another clip in the same work folder leaves both as they are.
    tuned = [{**r, "feedback": {"kept": "states_x3"}} if r["clip"] == "deepmimic_jog" else r for r in records]
    (tmp_path / "experts.json").write_text(json.dumps(tuned))
    with np.load(tmp_path / "nominal" / "deepmimic_jog.npz") as nominal:
        arrays = {**nominal, "feedback_weights": np.array('{"states": 3.0}')}
    np.savez(tmp_path / "nominal" / "deepmimic_jog.npz", **arrays)
    nominal_bytes = (tmp_path / "nominal" / "deepmimic_jog.npz").read_bytes()
    after = build_experts(DEFAULT_REFERENCES, tmp_path / "experts.json", tmp_path / "nominal", work_dir=work,
                          names=["deepmimic_run"], config=config, progress=False)
    assert [r["clip"] for r in after] == ["deepmimic_jog", "deepmimic_run", "deepmimic_walk"]
    assert after[0] == tuned[0] and (tmp_path / "nominal" / "deepmimic_jog.npz").read_bytes() == nominal_bytes
    # Asked for again, the jog is rewritten from the work folder (its tuning is to be rerun).
    again = build_experts(DEFAULT_REFERENCES, tmp_path / "experts.json", tmp_path / "nominal", work_dir=work,
                          names=["deepmimic_jog"], config=config, progress=False)
    assert again[0] == record
    (tmp_path / "experts.json").write_text(json.dumps([r for r in again if r["clip"] != "deepmimic_run"]))
    # The clip's reference changes (e.g. the references stage re-optimised it): its cached
    # expert is stale, MPC and feedback both, though the settings are the same.
    import dataclasses

    from npmp_studio.clips.library import ClipLibrary, write_library

    shipped = ClipLibrary(DEFAULT_REFERENCES)
    clip = shipped.load("deepmimic_jog")
    moved = clip.qpos.copy()
    moved[:, 7:] += 0.01
    changed = tmp_path / "changed.h5"
    write_library(changed, [dataclasses.replace(clip, qpos=moved)], append=False,
                  extras={"deepmimic_jog": shipped.extras("deepmimic_jog")})
    # Written again (frames re-rounded by up to 1e-6): still the same reference, nothing redone.
    rewritten = tmp_path / "rewritten.h5"
    write_library(rewritten, [shipped.load("deepmimic_jog")], append=False, extras={"deepmimic_jog": shipped.extras("deepmimic_jog")})
    build_experts(rewritten, tmp_path / "experts.json", tmp_path / "nominal", work_dir=work,
                  names=["deepmimic_jog"], config=config, progress=False)
    assert (work / "deepmimic_jog.npz").stat().st_mtime_ns == cached
    build_experts(changed, tmp_path / "experts.json", tmp_path / "nominal", work_dir=work,
                  names=["deepmimic_jog"], config=config, progress=False)
    assert (work / "deepmimic_jog.npz").stat().st_mtime_ns != cached
    assert (work / "feedback" / "deepmimic_jog.npz").stat().st_mtime_ns != fitted


def test_where_every_mpc_run_falls_the_stage_keeps_the_one_that_survives_clearly_longer():
    """The stage's choice among MPC settings: by falls (with its margin), but where every run falls
    in 90% or more of the selection rollouts at noise 0.1, by the mean share of the clip survived
    over both levels, the main run unless a candidate survives ``selection_margin_survival`` longer."""
    from npmp_studio.experts.stage import ExpertConfig, choose_run

    def run(falls, survival, reward=0.5):
        return {"selection": {level: {"fall_rate": f, "mean_reward": reward, "survival": s}
                              for level, f, s in zip(("0.05", "0.1"), falls, survival)}}

    config = ExpertConfig()
    margins = (config.selection_margin_falls, config.selection_survival_regime, config.selection_margin_survival)
    # Both fall nearly always: the falls (39 against 40 of 40) say nothing; the time survived does.
    scores = {"main": run((1.0, 1.0), (0.40, 0.30)), "other": run((0.95, 1.0), (0.50, 0.40))}
    assert choose_run(scores, 20, *margins) == ("other", "survival")
    scores["other"] = run((0.95, 1.0), (0.42, 0.31))  # 0.015 longer: within the margin
    assert choose_run(scores, 20, *margins) == ("main", "survival")
    scores["other"] = run((0.0, 0.85), (1.0, 0.5))  # one run below the regime: by falls
    assert choose_run(scores, 20, *margins) == ("other", "falls")
    scores["other"] = run((0.95, 0.95), (0.9, 0.9))
    assert choose_run(scores, 20, margins[0], None) == ("main", "falls")  # the regime off: 2 falls fewer of 40, within the margin of 3
    # Selections recorded before survival was: by falls.
    old = {name: {"selection": {level: {k: v for k, v in value.items() if k != "survival"} for level, value in r["selection"].items()}}
           for name, r in {"main": run((1.0, 1.0), (0.4, 0.3)), "other": run((0.5, 0.9), (0.9, 0.6))}.items()}
    assert choose_run(old, 20, *margins) == ("other", "falls")


def test_expert_stage_keeps_the_mpc_settings_that_fall_least_on_selection_seeds(tmp_path):
    require_data()
    import json

    import dataclasses

    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.experts.feedback import evaluate
    from npmp_studio.experts.stage import SELECTION_SEED, ExpertConfig, build_experts, load_expert, load_expert_run
    from npmp_studio.facade import DEFAULT_REFERENCES

    tiny = ILQRConfig(horizon=2, iterations_per_step=1)
    other = ILQRConfig(horizon=2, iterations_per_step=1, body_positions=0.0, root_horizontal=3.0)
    config = ExpertConfig(mpc=tiny, rollouts=3, max_steps=6, candidates=(other,), candidates_only_if_falling=False)
    work, nominal = tmp_path / "work", tmp_path / "nominal"
    [record] = build_experts(DEFAULT_REFERENCES, tmp_path / "experts.json", nominal, work_dir=work,
                             names=["deepmimic_jog"], config=config, progress=False)
    candidate_key = config.for_candidate(other).mpc_key()
    assert (work / "candidates" / candidate_key / "deepmimic_jog.npz").is_file()
    selection = json.loads((work / "selection" / "deepmimic_jog.json").read_text())
    assert selection["seed"] == SELECTION_SEED and set(selection["runs"]) == {"main", candidate_key}
    falls = {run: round(sum(3 * level["fall_rate"] for level in value["selection"].values())) for run, value in selection["runs"].items()}
    margin = config.selection_margin_falls
    assert selection["ranked_by"] == ("survival" if min(v["selection"]["0.1"]["fall_rate"] for v in selection["runs"].values())
                                      >= config.selection_survival_regime else "falls") == record["selection"]["ranked_by"]
    if selection["ranked_by"] == "survival":
        survival = {run: np.mean([level["survival"] for level in value["selection"].values()]) for run, value in selection["runs"].items()}
        assert selection["chosen"] == "main" or survival[selection["chosen"]] >= survival["main"] + config.selection_margin_survival
    elif selection["chosen"] == "main":  # no candidate fell clearly less
        assert all(f > falls["main"] - margin for f in falls.values())
    else:
        assert falls[selection["chosen"]] == min(falls.values()) <= falls["main"] - margin
    kept_dir = work if selection["chosen"] == "main" else work / "candidates" / candidate_key
    assert record["selection"]["kept"] == selection["chosen"]
    from npmp_studio.experts.quality import quality_markdown

    table = quality_markdown([record])
    assert "body positions" in table  # the table says which settings were kept
    assert f"All 1 experts by category (noise 0.05 / 0.1): {record['category']} 1 (whole clip " in table
    assert record["mpc_settings"]["root_horizontal"] == (tiny if selection["chosen"] == "main" else other).root_horizontal
    # What the later stages read is the kept run: the expert, the shipped nominal, the record.
    with np.load(kept_dir / "deepmimic_jog.npz") as kept, np.load(nominal / "deepmimic_jog.npz") as shipped:
        np.testing.assert_allclose(load_expert(work, "deepmimic_jog").policy.controls, kept["controls"])
        np.testing.assert_allclose(shipped["controls"], kept["controls"].astype(np.float16))
    assert {k: record[k] for k in ("noise", "open_loop")} == {
        k: json.loads(str(np.load(kept_dir / "feedback" / "deepmimic_jog.npz")["record"]))[k] for k in ("noise", "open_loop")}
    # Resumed: nothing is chosen again.
    chosen_at = (work / "selection" / "deepmimic_jog.json").stat().st_mtime_ns
    build_experts(DEFAULT_REFERENCES, tmp_path / "experts.json", nominal, work_dir=work,
                  names=["deepmimic_jog"], config=config, progress=False)
    assert (work / "selection" / "deepmimic_jog.json").stat().st_mtime_ns == chosen_at
    # Other selection seeds and rollouts choose again, on those (the runs themselves are reused).
    elsewhere = dataclasses.replace(config, selection_rollouts=4, selection_seed=7000)
    build_experts(DEFAULT_REFERENCES, tmp_path / "experts.json", nominal, work_dir=work,
                  names=["deepmimic_jog"], config=elsewhere, progress=False)
    again = json.loads((work / "selection" / "deepmimic_jog.json").read_text())
    assert (again["seed"], again["rollouts"]) == (7000, 4) and again["key"] != selection["key"]
    policy = load_expert_run(work, "deepmimic_jog").policy
    run = evaluate(ClipLibrary(DEFAULT_REFERENCES).load("deepmimic_jog"), policy, policy.controls, policy.states[0], 0.1, 4, seed=7000)
    assert again["runs"]["main"]["selection"]["0.1"]["fall_rate"] == run.fall_rate


def test_feedback_tuning_keeps_the_weights_that_fall_least_and_reports_the_default_as_shipped(tmp_path):
    import dataclasses
    import json

    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.experts.feedback import evaluate
    from npmp_studio.experts.nominal import find_expert
    from npmp_studio.experts.tuning import DEFAULT_WEIGHTS, TuningConfig, tune_clip
    from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES

    from npmp_studio.experts.stage import atomic_savez

    require_data()
    # 48 steps; its expert never falls in the reported rollouts at noise 0.1, open loop in 70%.
    # Its nominal without weights of its own (if tuning gave it some), so its law is the default's.
    clip, nominals = "deepmimic_dance_a", tmp_path / "nominals"
    with np.load(DEFAULT_EXPERTS_SUMMARY.parent / "experts" / f"{clip}.npz") as shipped_nominal:
        atomic_savez(nominals / f"{clip}.npz", states=shipped_nominal["states"], controls=shipped_nominal["controls"])
    config = TuningConfig(rollouts=4, reported_rollouts=4)
    # A candidate whose control weight makes the gains vanish: nearly open loop, so it falls more.
    candidates = {"almost_open_loop": dataclasses.replace(DEFAULT_WEIGHTS, control=1e7), "default": DEFAULT_WEIGHTS}
    result = tune_clip(clip, DEFAULT_REFERENCES, nominals, config, candidates)
    assert result["selection"]["almost_open_loop"] > result["selection"]["default"]
    assert result["kept"] == "default" and set(result["reported"]) == {"default"}
    # The default candidate is the shipped expert's law: its reported numbers are that law's.
    expert, _ = find_expert(clip, work_dir=tmp_path, nominal_dir=nominals)
    reference = ClipLibrary(DEFAULT_REFERENCES).load(clip)
    start = np.load(nominals / f"{clip}.npz")["states"].astype(float)[0]
    shipped = evaluate(reference, expert.policy, expert.policy.controls, start, 0.1, config.rollouts)
    assert result["reported"]["default"]["0.1"] == {"fall_rate": shipped.fall_rate, "mean_reward": round(shipped.mean_reward, 4)}
    json.dumps(result)  # a plain record

    # Ties on the selection seeds are ranked again on the seeds after them; a tie there too keeps
    # the default, or else the earliest candidate.
    from npmp_studio.experts.stage import SELECTION_SEED

    tie_config = TuningConfig(rollouts=2, reported_rollouts=2, tie_break_rollouts=3)
    twins = tune_clip(clip, DEFAULT_REFERENCES, nominals, tie_config, {"twin": DEFAULT_WEIGHTS, "default": DEFAULT_WEIGHTS})
    assert twins["kept"] == "default" and set(twins["tie_break"]) == {"twin", "default"}
    assert twins["tie_break_seed"] == SELECTION_SEED + 2
    again = evaluate(reference, expert.policy, expert.policy.controls, start, 0.1, 3, seed=SELECTION_SEED + 2)
    assert twins["tie_break"]["default"] == again.fall_rate
    default_falls = tune_clip(clip, DEFAULT_REFERENCES, nominals, tie_config, {
        "default": candidates["almost_open_loop"], "first": DEFAULT_WEIGHTS, "second": DEFAULT_WEIGHTS})
    assert default_falls["selection"]["default"] > default_falls["selection"]["first"]
    assert default_falls["kept"] == "first" and set(default_falls["tie_break"]) == {"first", "second"}
    assert "tie_break" not in tune_clip(clip, DEFAULT_REFERENCES, nominals, config, candidates)  # no tie, none


def test_feedback_tuning_ranks_by_the_time_survived_where_every_candidate_falls(tmp_path):
    import dataclasses

    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.experts.feedback import FeedbackPolicy, evaluate, linearise, lqr_gains, sanitise_jacobians
    from npmp_studio.experts.nominal import load_nominal
    from npmp_studio.experts.stage import SELECTION_SEED, atomic_savez
    from npmp_studio.experts.tuning import DEFAULT_WEIGHTS, TuningConfig, tune_clip
    from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES
    from npmp_studio.humanoid import load_humanoid

    require_data()
    clip, nominals = "deepmimic_dance_a", tmp_path / "nominals"
    with np.load(DEFAULT_EXPERTS_SUMMARY.parent / "experts" / f"{clip}.npz") as shipped_nominal:
        atomic_savez(nominals / f"{clip}.npz", states=shipped_nominal["states"], controls=shipped_nominal["controls"])
    # At noise 0.3 both laws fall in every selection rollout; the one with gains falls later.
    # The nearly open-loop one is named "default", so that a tie on falls keeps it.
    candidates = {"default": dataclasses.replace(DEFAULT_WEIGHTS, control=1e7), "feedback": DEFAULT_WEIGHTS}
    config = TuningConfig(rollouts=3, reported_rollouts=1, selection_noise=0.3)
    by_survival = tune_clip(clip, DEFAULT_REFERENCES, nominals, config, candidates)
    assert by_survival["selection"] == {"default": 1.0, "feedback": 1.0}
    assert by_survival["ranked_by"] == "survival" and by_survival["kept"] == "feedback"
    assert by_survival["selection_survival"]["feedback"] > by_survival["selection_survival"]["default"]
    # The survival is the selection rollouts' mean share of the clip, as evaluate reports it.
    states, controls = load_nominal(nominals, clip)
    body = load_humanoid()
    a, b, _ = sanitise_jacobians(*linearise(body, states[:-1], controls))
    policy = FeedbackPolicy(states[:-1], controls, lqr_gains(body, a, b, DEFAULT_WEIGHTS, states).astype(np.float32).astype(float))
    run = evaluate(ClipLibrary(DEFAULT_REFERENCES).load(clip), policy, controls, states[0], 0.3, 3, seed=SELECTION_SEED)
    assert by_survival["selection_survival"]["feedback"] == round(run.normalized_length, 4) < 1.0
    # Ranked by falls alone (the rule before), the tie keeps the default.
    by_falls = tune_clip(clip, DEFAULT_REFERENCES, nominals, dataclasses.replace(config, survival_regime=None), candidates)
    assert by_falls["ranked_by"] == "falls" and by_falls["kept"] == "default"
    # Selection seeds of one's own (seeds no earlier ranking used): the rollouts from that seed.
    elsewhere = tune_clip(clip, DEFAULT_REFERENCES, nominals, dataclasses.replace(config, selection_seed=50_000), candidates)
    run = evaluate(ClipLibrary(DEFAULT_REFERENCES).load(clip), policy, controls, states[0], 0.3, 3, seed=50_000)
    assert elsewhere["selection_seed"] == 50_000
    assert elsewhere["selection_survival"]["feedback"] == round(run.normalized_length, 4) != by_survival["selection_survival"]["feedback"]


def test_the_experts_table_marks_a_law_ranked_by_the_time_survived():
    from npmp_studio.experts.quality import weights_kept

    falls = {"0.05": {"fall_rate": 0.9, "mean_reward": 0.4}, "0.1": {"fall_rate": 1.0, "mean_reward": 0.4}}
    by_falls = {"feedback": {"kept": "states_x3", "default_noise": falls}}
    by_survival = {"feedback": {"kept": "states_x3", "default_noise": falls, "ranked_by": "survival"}}
    assert weights_kept(by_falls) == "states_x3 (90% / 100%)"
    assert weights_kept(by_survival) == "states_x3 (by time survived; 90% / 100%)"
    assert weights_kept({"feedback": {"kept": "default", "ranked_by": "survival"}}) == "default (by time survived)"
    assert weights_kept({"feedback": {"kept": "default", "ranked_by": "falls"}}) == "default"
    assert weights_kept({}) == "default (not tuned)"


def test_applied_tuning_puts_the_weights_in_the_nominal_and_the_expert_uses_them(tmp_path):
    import dataclasses
    import hashlib
    import json

    from npmp_studio.experts.feedback import linearise, lqr_gains, sanitise_jacobians
    from npmp_studio.experts.nominal import find_expert, nominal_digest, nominal_weights
    from npmp_studio.experts.tuning import CANDIDATES, apply_tuning
    from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY

    require_data()
    nominals, summary = tmp_path / "experts", tmp_path / "experts.json"
    nominals.mkdir()
    tuned, untouched = "deepmimic_run", "deepmimic_jog"  # 21 and 22 steps
    from npmp_studio.experts.stage import atomic_savez

    for clip in (tuned, untouched):  # the shipped nominals without weights of their own (if tuning gave them some)
        with np.load(DEFAULT_EXPERTS_SUMMARY.parent / "experts" / f"{clip}.npz") as shipped_nominal:
            atomic_savez(nominals / f"{clip}.npz", states=shipped_nominal["states"], controls=shipped_nominal["controls"])
    summary.write_text(json.dumps([r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text()) if r["clip"] in (tuned, untouched)]))
    before = {clip: (nominals / f"{clip}.npz").read_bytes() for clip in (tuned, untouched)}
    noise = {"0.05": {"fall_rate": 0.0, "mean_reward": 0.7}, "0.1": {"fall_rate": 0.05, "mean_reward": 0.6}}
    default_noise = {"0.05": {"fall_rate": 0.1, "mean_reward": 0.6}, "0.1": {"fall_rate": 0.2, "mean_reward": 0.5}}

    def result(clip, kept):
        weights = dataclasses.asdict(CANDIDATES[kept])
        reported = {"default": default_noise, **({kept: noise} if kept != "default" else {})}
        return {"clip": clip, "kept": kept, "weights": weights, "selection": {"default": 0.3, kept: 0.1}, "selection_seed": 1000,
                "selection_noise": 0.1, "reported": reported}

    assert apply_tuning([result(tuned, "states_x3"), result(untouched, "default")], nominals, summary) == 1
    assert (nominals / f"{untouched}.npz").read_bytes() == before[untouched]  # a kept default leaves the file alone
    assert nominal_weights(nominals, untouched) is None
    assert nominal_weights(nominals, tuned) == CANDIDATES["states_x3"]
    assert nominal_digest(nominals, tuned) != hashlib.sha1(before[tuned]).hexdigest()  # data keyed anew
    with np.load(nominals / f"{tuned}.npz") as nominal:
        states, controls = nominal["states"].astype(float), nominal["controls"].astype(float)
    records = {r["clip"]: r for r in json.loads(summary.read_text())}
    assert records[tuned]["noise"] == noise and records[tuned]["feedback"]["default_noise"] == default_noise
    assert records[untouched]["feedback"]["kept"] == "default" and records[untouched]["noise"] != noise
    from npmp_studio.experts.quality import quality_markdown

    table = quality_markdown(list(records.values()))
    assert "| states_x3 (10% / 20%) |" in table and table.count("| default |") == 1  # the kept weights, the default's falls
    # The expert fits its gains with the nominal's weights, not the default ones.
    expert, source = find_expert(tuned, work_dir=tmp_path / "work", nominal_dir=nominals)
    assert "own weights" in source
    body = load_humanoid()
    a, b, _ = sanitise_jacobians(*linearise(body, states[:-1], controls))
    np.testing.assert_allclose(expert.policy.gains, lqr_gains(body, a, b, CANDIDATES["states_x3"]).astype(np.float32), rtol=0, atol=0)
    assert np.abs(expert.policy.gains - lqr_gains(body, a, b, CANDIDATES["default"])).max() > 1e-3
    # Asked for the default law (latent optimisation's labels): the default weights' gains,
    # cached apart from the tuned law's, which a later call still finds.
    default, source = find_expert(tuned, work_dir=tmp_path / "work", nominal_dir=nominals, tuned=False)
    assert "own weights" not in source
    np.testing.assert_allclose(default.policy.gains, lqr_gains(body, a, b, CANDIDATES["default"]).astype(np.float32), rtol=0, atol=0)
    again, _ = find_expert(tuned, work_dir=tmp_path / "work", nominal_dir=nominals)
    np.testing.assert_array_equal(again.policy.gains, expert.policy.gains)
    # Tuned again, the clip goes back to the default: its weights leave the nominal (the hash
    # returns to the untuned file's) and the record reports the default law's falls.
    back = result(tuned, "default")
    back["reported"]["default"] = {"0.05": {"fall_rate": 0.15, "mean_reward": 0.6}, "0.1": {"fall_rate": 0.5, "mean_reward": 0.5}}
    assert apply_tuning([back], nominals, summary) == 0
    assert nominal_weights(nominals, tuned) is None
    assert nominal_digest(nominals, tuned) == hashlib.sha1(before[tuned]).hexdigest()
    assert {r["clip"]: r for r in json.loads(summary.read_text())}[tuned]["noise"] == back["reported"]["default"]


def test_risk_sensitive_gains_follow_the_leqg_recursion_and_stiffen_the_law():
    """``FeedbackConfig.risk``: each step's cost-to-go inflated as ``P (I - s B B^T P)^-1`` with
    ``s`` the given share of that step's bound, checked against the recursion written out with
    the plain inverse on random dynamics of the humanoid's size; 0 is plain LQR."""
    import dataclasses

    from npmp_studio.experts.feedback import FeedbackConfig, lqr_gains

    body = load_humanoid()
    nx, nu, steps = 2 * body.nv + body.model.na, body.model.nu, 4
    rng = np.random.default_rng(3)
    a = np.eye(nx) + 0.05 * rng.standard_normal((steps, nx, nx))
    b = 0.1 * rng.standard_normal((steps, nx, nu))
    plain, risky = FeedbackConfig(), dataclasses.replace(FeedbackConfig(), risk=0.8)
    weights = np.zeros(nx)
    weights[0:3], weights[3:6], weights[6:body.nv], weights[body.nv:2 * body.nv] = 1.0, 1.0, 0.3, 0.01
    q, p, expected = np.diag(weights), np.diag(weights), np.zeros((steps, nu, nx))
    for t in range(steps - 1, -1, -1):
        scale = 0.8 / np.linalg.eigvalsh(b[t].T @ p @ b[t])[-1]
        p = p @ np.linalg.inv(np.eye(nx) - scale * b[t] @ b[t].T @ p)
        expected[t] = np.linalg.solve(np.eye(nu) + b[t].T @ p @ b[t], b[t].T @ p @ a[t])
        p = q + a[t].T @ p @ (a[t] - b[t] @ expected[t])
    np.testing.assert_allclose(lqr_gains(body, a, b, risky), expected, rtol=1e-6, atol=1e-9)
    assert np.linalg.norm(expected[0]) > 1.05 * np.linalg.norm(lqr_gains(body, a, b, plain)[0])
    with pytest.raises(ValueError, match="risk must be in"):
        lqr_gains(body, a, b, dataclasses.replace(plain, risk=1.0))


def test_swing_clearance_cost_is_the_low_swing_soles_height_change_and_keeps_a_scuffing_walk_up():
    """``FeedbackConfig.clearance``: per nominal state, the quadratic form of the cost on a small
    joint-space step is the weighted sum of the squared height changes (finite differences) of the
    sole points that are off the floor and below the clearance height; stance soles and high soles
    (a foot's heel and toes each count as touching or not) cost nothing, and with
    ``clearance_single_support`` only a foot whose other foot touches the floor; the stance cost
    weighs the soles of the bodies on the floor alike. On the zombie walk, whose expert fell when a swing toe scuffed the floor, the law
    with the cost falls less under noise 0.1 than the same law without it."""
    import copy
    import dataclasses

    import mujoco

    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.experts.feedback import (SOLE_RADIUS_M, FeedbackConfig, FeedbackPolicy, evaluate, linearise,
                                              lqr_gains, sanitise_jacobians, sole_points, swing_clearance_costs)
    from npmp_studio.experts.nominal import load_nominal, nominal_weights
    from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES

    nominal_dir = DEFAULT_EXPERTS_SUMMARY.parent / "experts"
    states, controls = load_nominal(nominal_dir, "deepmimic_zombie_walk")
    body = load_humanoid()
    model = copy.deepcopy(body.model)
    data = mujoco.MjData(model)
    nq, nv = model.nq, model.nv
    config = FeedbackConfig(clearance=1000.0)
    costs = swing_clearance_costs(body, states[:-1], config)
    swing_only = swing_clearance_costs(body, states[:-1], dataclasses.replace(config, clearance_single_support=True))
    stance_costs = swing_clearance_costs(body, states[:-1], FeedbackConfig(stance=500.0))
    left, right = ({mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"walker/{side}{name}") for name in ("foot", "toes")}
                   for side in "lr")
    floor = int(np.flatnonzero(model.geom_type == mujoco.mjtGeom.mjGEOM_PLANE)[0])
    rng = np.random.default_rng(0)

    def sole_heights(qpos):
        data.qpos[:] = qpos
        mujoco.mj_forward(model, data)
        return np.array([point[2] - SOLE_RADIUS_M for _, point in sole_points(model, data)])

    swinging = standing = left_out = 0
    for t in range(0, len(controls), 5):
        heights = sole_heights(states[t, :nq])
        touching = {int(model.geom_bodyid[c.geom2 if c.geom1 == floor else c.geom1])
                    for c in data.contact[: data.ncon] if floor in (c.geom1, c.geom2)}
        parts = [part for part, _ in sole_points(model, data)]
        weights = np.array([0.0 if part in touching or h > 0.05 else 1000.0 * (1 - max(h, 0.0) / 0.05)
                            for part, h in zip(parts, heights)])
        step = 1e-5 * rng.standard_normal(nv)
        moved = states[t, :nq].copy()
        mujoco.mj_integratePos(model, moved, step, 1.0)
        expected = float(weights @ (sole_heights(moved) - heights) ** 2)
        np.testing.assert_allclose(step @ costs[t, :nv, :nv] @ step, expected, rtol=1e-3, atol=1e-14)
        # single support: only the soles of a foot whose other foot touches the floor
        other_down = np.array([bool(touching & (right if part in left else left)) for part in parts])
        expected_swing = float((weights * other_down) @ (sole_heights(moved) - heights) ** 2)
        np.testing.assert_allclose(step @ swing_only[t, :nv, :nv] @ step, expected_swing, rtol=1e-3, atol=1e-14)
        left_out += bool((weights * ~other_down).any())
        # the stance cost: every point of a body on the floor, weighted alike
        on_floor = np.array([500.0 if part in touching else 0.0 for part in parts])
        expected_stance = float(on_floor @ (sole_heights(moved) - heights) ** 2)
        np.testing.assert_allclose(step @ stance_costs[t, :nv, :nv] @ step, expected_stance, rtol=1e-3, atol=1e-14)
        np.testing.assert_allclose(costs[t, nv:2 * nv, nv:2 * nv], 0.01 * costs[t, :nv, :nv], atol=1e-12)
        swinging += bool(weights.any())
        standing += any(part in touching and h <= 0.05 for part, h in zip(parts, heights))
    assert swinging >= 2 and standing >= 2 and left_out >= 1  # the check covered soles weighted and soles left out

    with pytest.raises(ValueError, match="needs the nominal states"):
        lqr_gains(body, np.zeros((2, 1, 1)), np.zeros((2, 1, 1)), config)
    with pytest.raises(ValueError, match="needs the nominal states"):
        lqr_gains(body, np.zeros((2, 1, 1)), np.zeros((2, 1, 1)), FeedbackConfig(stance=1.0))
    reference = ClipLibrary(DEFAULT_REFERENCES).load("deepmimic_zombie_walk")
    a, b, _ = sanitise_jacobians(*linearise(body, states[:-1], controls))
    shipped = nominal_weights(nominal_dir, "deepmimic_zombie_walk") or FeedbackConfig()
    falls = {}
    for clearance in (0.0, 1000.0):
        gains = lqr_gains(body, a, b, dataclasses.replace(shipped, clearance=clearance), states)
        falls[clearance] = evaluate(reference, FeedbackPolicy(states[:-1], controls, gains), controls, states[0], 0.1, 20,
                                    seed=2000).fall_rate
    assert falls[1000.0] < falls[0.0], falls


def test_balance_cost_is_the_capture_points_horizontal_change():
    """``FeedbackConfig.balance``: per nominal state, the cost's quadratic form on a small
    joint-space step is the weight times the squared horizontal move of the walker's centre of
    mass (finite differences), and on a velocity step the squared move of its velocity (MuJoCo's
    own subtree velocity) times ``sqrt(z / g)``: the capture point to first order. A negative
    weight is refused."""
    import copy

    import mujoco

    from npmp_studio.experts.feedback import FeedbackConfig, balance_costs, lqr_gains
    from npmp_studio.experts.nominal import load_nominal
    from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY

    require_data()
    states, _ = load_nominal(DEFAULT_EXPERTS_SUMMARY.parent / "experts", "deepmimic_zombie_walk")
    body = load_humanoid()
    model = copy.deepcopy(body.model)
    data = mujoco.MjData(model)
    nq, nv = model.nq, model.nv
    picked = states[::10][:5]
    costs = balance_costs(body, picked, 40.0)
    rng = np.random.default_rng(1)

    def com_and_velocity(qpos, qvel):
        data.qpos[:], data.qvel[:] = qpos, qvel
        mujoco.mj_forward(model, data)
        mujoco.mj_subtreeVel(model, data)
        return data.subtree_com[1].copy(), data.subtree_linvel[1].copy()

    for state, cost in zip(picked, costs):
        qpos, qvel = state[:nq], state[nq : nq + nv]
        com, velocity = com_and_velocity(qpos, qvel)
        step = 1e-5 * rng.standard_normal(nv)
        moved = qpos.copy()
        mujoco.mj_integratePos(model, moved, step, 1.0)
        moved_com, _ = com_and_velocity(moved, qvel)
        np.testing.assert_allclose(step @ cost[:nv, :nv] @ step, 40.0 * np.sum((moved_com - com)[:2] ** 2), rtol=1e-3)
        kick = 1e-3 * rng.standard_normal(nv)
        _, kicked = com_and_velocity(qpos, qvel + kick)
        lag_squared = com[2] / np.linalg.norm(model.opt.gravity)
        np.testing.assert_allclose(kick @ cost[nv : 2 * nv, nv : 2 * nv] @ kick,
                                   40.0 * lag_squared * np.sum((kicked - velocity)[:2] ** 2), rtol=1e-6)
        assert not cost[2 * nv :].any() and not cost[:, 2 * nv :].any()  # actuator states carry no balance cost
    with pytest.raises(ValueError, match="balance must be >= 0"):
        lqr_gains(body, np.zeros((2, 1, 1)), np.zeros((2, 1, 1)), FeedbackConfig(balance=-1.0), states)
    with pytest.raises(ValueError, match="needs the nominal states"):
        lqr_gains(body, np.zeros((2, 1, 1)), np.zeros((2, 1, 1)), FeedbackConfig(balance=1.0))


def test_quality_table_cli_names_a_bad_summary_file(tmp_path, capsys):
    import json

    from npmp_studio.experts.quality import main

    missing, not_json, not_records = tmp_path / "missing.json", tmp_path / "broken.json", tmp_path / "card.json"
    not_json.write_text("{truncated")
    not_records.write_text(json.dumps({"clips": []}))
    for path, reason in ((missing, "no such file"), (not_json, "not JSON"), (not_records, "not an experts summary")):
        with pytest.raises(SystemExit) as stopped:
            main([str(path)])
        assert stopped.value.code == 2
        assert f"{path}: {reason}" in capsys.readouterr().err
    record = {"clip": "c", "category": "walk", "normalized_length": 1.0, "mean_reward": 0.8,
              "noise": {level: {"fall_rate": 0.0, "mean_reward": 0.7} for level in ("0.05", "0.1")},
              "open_loop": {level: {"fall_rate": 1.0, "mean_reward": 0.4} for level in ("0.05", "0.1")}, "mpc_wall_s": 60.0}
    good = tmp_path / "experts.json"
    good.write_text(json.dumps([record]))
    assert main([str(good)]) == 0
    assert "All 1 experts by category (noise 0.05 / 0.1): walk 1 (whole clip 1, never falls 1 / 1" in capsys.readouterr().out


def test_tuning_refuses_an_unknown_clip_and_skips_one_whose_expert_does_not_track(tmp_path, capsys):
    import json

    from npmp_studio.experts.tuning import main
    from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY

    failed = [r["clip"] for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text()) if not r.get("working", True)]
    assert failed, "the shipped summary marks the clips whose MPC fell"
    out = tmp_path / "tuning.json"
    with pytest.raises(SystemExit) as stopped:
        main(["--out", str(out), "--clips", "no_such_clip"])
    assert stopped.value.code == 2 and "has no expert for ['no_such_clip']" in capsys.readouterr().err
    assert main(["--out", str(out), "--clips", failed[0]]) == 0
    assert f"skipped (their experts do not track the whole clip): ['{failed[0]}']" in capsys.readouterr().out
    assert not out.exists()  # nothing was tuned


def test_category_means_leave_out_runs_that_do_not_track_the_whole_clip():
    from npmp_studio.experts.quality import category_summary

    def record(clip, category, length, falls):
        return {"clip": clip, "category": category, "normalized_length": length,
                "noise": {level: {"fall_rate": falls, "mean_reward": 0.5} for level in ("0.05", "0.1")}}

    line = category_summary([record("a", "jump", 1.0, 0.6), record("b", "jump", 0.1, 0.0), record("c", "climb", 0.2, 0.0)])
    # The truncated run's 0% would halve the jump's mean; a category with no tracking run has no mean.
    assert "jump 2 (whole clip 1, never falls 0 / 0, mean falls 60% / 60%)" in line
    assert "climb 1 (whole clip 0, never falls 0 / 0, no expert tracks a whole clip)" in line


def test_expert_stage_refuses_to_replace_an_expert_kept_over_a_newer_run(tmp_path):
    require_data()
    import json

    from npmp_studio.experts.stage import build_experts, kept_over_work_runs
    from npmp_studio.facade import DEFAULT_REFERENCES

    # The shipped summary marks the experts kept over newer MPC runs (audit --remeasure).
    shipped = DEFAULT_REFERENCES.parent / "experts.json"
    assert "deepmimic_zombie_walk" in kept_over_work_runs(shipped, ["deepmimic_zombie_walk", "deepmimic_walk"])
    assert kept_over_work_runs(shipped, ["deepmimic_walk"]) == []
    summary = tmp_path / "experts.json"
    kept = {"clip": "deepmimic_jog", "remeasured": {"reason": "test", "before": {}}}
    summary.write_text(json.dumps([kept]))
    work = tmp_path / "work"
    with pytest.raises(RuntimeError, match=r"deepmimic_jog.*--replace-kept"):
        build_experts(DEFAULT_REFERENCES, summary, tmp_path / "nominal", work_dir=work, names=["deepmimic_jog"], progress=False)
    # Refused before any work: nothing written, the summary as it was.
    assert not work.exists() and not (tmp_path / "nominal").exists()
    assert json.loads(summary.read_text()) == [kept]
