"""The references stage: contact labels, ballistic flight, inverse dynamics, optimisation."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from conftest import require_data
from npmp_studio.clips.grounding import ground
from npmp_studio.humanoid import load_humanoid
from npmp_studio.references.contacts import PARTS, _runs, flight_phases, label_contacts, track_parts
from npmp_studio.references.dynamics import inverse_dynamics
from npmp_studio.references.feedforward import feedforward
from npmp_studio.references.repair import GRAVITY_M_S2, centre_of_mass, flight_acceleration_error, make_ballistic

DT = 0.03


def _standing(frames: int = 10) -> np.ndarray:
    """A symmetric standing pose (feet under the hips), grounded, held still."""
    body = load_humanoid()
    qpos = body.standing_qpos()
    qpos[body.joint_qpos_adr[body.joint_index("lfemurrz")]] = -0.35
    qpos[body.joint_qpos_adr[body.joint_index("rfemurrz")]] = 0.35
    grounded, _ = ground(body, np.tile(qpos, (frames, 1)), every_frame=True)
    return grounded


def _hop(ballistic: bool) -> np.ndarray:
    """Stand 10 frames, fly 10 frames (root up and down), stand 10 frames."""
    qpos = _standing(30)
    times = np.arange(11) * DT
    duration = times[-1]
    if ballistic:
        lift = 0.5 * GRAVITY_M_S2 * times * (duration - times)  # a parabola under gravity
    else:
        lift = 0.25 * np.sin(np.pi * times / duration)  # same take-off and landing, not ballistic
    qpos[9:20, 2] += lift
    return qpos


def test_static_standing_needs_almost_no_residual():
    body = load_humanoid()
    qpos = _standing()
    labels = label_contacts(track_parts(body, qpos, DT), DT)
    assert labels[:, :4].all() and not labels[:, 4:].any()  # both feet flat, hands free
    summary = inverse_dynamics(body, qpos, DT, labels).summary()
    weight = body.mass_kg * GRAVITY_M_S2
    assert summary["residual_force_mean_n"] < 0.01 * weight  # ~0 of 687 N
    assert summary["residual_torque_mean_nm"] < 2.0
    assert summary["max_torque_ratio"] < 1.0


def test_sliding_friction_charges_a_standing_body_that_glides_on_its_soles():
    """The standing pose carried across the floor at a steady 0.5 m/s, feet in stance: no
    acceleration, so static friction supports it as if it stood still; with sliding friction at
    soles slipping over 0.3 m/s each sole can push only along the normal tilted back against the
    glide, and carrying the weight leaves a backward push that no contact balances (~0.7 of the
    weight with friction 1). Slipping slower than the threshold changes nothing."""
    body = load_humanoid()
    qpos = _standing(12)
    labels = label_contacts(track_parts(body, qpos, DT), DT)
    qpos[:, 0] += 0.5 * DT * np.arange(len(qpos))  # the whole body glides along x
    weight = body.mass_kg * GRAVITY_M_S2
    static = inverse_dynamics(body, qpos, DT, labels).summary()
    assert static["residual_force_mean_n"] < 0.01 * weight
    sliding = inverse_dynamics(body, qpos, DT, labels, slip_speed_m_s=0.3)
    assert 0.5 * weight < sliding.summary()["residual_force_mean_n"] < 0.8 * weight
    assert (sliding.contact_force_n[1:-1, 0] < -0.2 * weight).all()  # friction against the glide
    assert inverse_dynamics(body, qpos, DT, labels, slip_speed_m_s=0.6).summary() == static
    with pytest.raises(ValueError, match="slip_speed_m_s"):
        inverse_dynamics(body, qpos, DT, labels, slip_speed_m_s=-1.0)


def test_a_ballistic_hop_stays_ballistic_and_a_false_one_is_made_ballistic():
    body = load_humanoid()
    for ballistic in (True, False):
        qpos = _hop(ballistic)
        labels = label_contacts(track_parts(body, qpos, DT), DT)
        phases = flight_phases(labels)
        assert len(phases) == 1
        start, stop = phases[0]
        assert 9 <= start <= 12 and 17 <= stop <= 20
        before = flight_acceleration_error(body, qpos, labels, DT)
        repaired = make_ballistic(body, qpos, labels, DT)
        after = flight_acceleration_error(body, repaired, labels, DT)
        assert after < 1e-6
        if ballistic:
            assert before < 1e-6
            np.testing.assert_allclose(repaired, qpos, atol=1e-9)
        else:
            assert before > 5.0
        com = centre_of_mass(body, repaired)
        np.testing.assert_allclose(com[: start - 1], centre_of_mass(body, qpos)[: start - 1], atol=1e-12)


@pytest.fixture(scope="module")
def shipped():
    require_data()
    from npmp_studio.facade import DEFAULT_LIBRARY, Studio

    return Studio(DEFAULT_LIBRARY)


def test_contact_labels_on_a_walk_alternate(shipped):
    body = load_humanoid()
    clip = shipped.reference("amc_walk_1")
    labels = label_contacts(track_parts(body, clip.qpos, clip.dt_s), clip.dt_s)
    left = labels[:, PARTS.index("left_heel")] | labels[:, PARTS.index("left_toe")]
    right = labels[:, PARTS.index("right_heel")] | labels[:, PARTS.index("right_toe")]
    assert (left | right).all()  # a walk never flies
    assert not labels[:, 4:].any()  # nor walks on its hands
    left_runs = [(a, b) for a, b, v in _runs(left) if v]
    right_runs = [(a, b) for a, b, v in _runs(right) if v]
    assert len(left_runs) >= 2 and len(right_runs) >= 2
    # Alternation: between the starts of two left stances a right stance starts, and it
    # starts after the first of them has begun (one step each).
    for (first, _), (second, _) in zip(left_runs, left_runs[1:]):
        assert sum(first < a < second for a, _ in right_runs) == 1
    double_support = (left & right).mean()
    assert 0.05 < double_support < 0.5


def test_optimised_run_has_lower_residual_than_its_input(shipped):
    from npmp_studio.references.stage import process_clip

    result = process_clip(shipped.reference("deepmimic_run"))
    before, after = result.report["before"], result.report["after"]
    assert after["residual_force_mean_n"] < 0.5 * before["residual_force_mean_n"]
    assert after["flight_com_acceleration_error_m_s2"] < 1e-6
    assert result.ctrl.shape == (result.qpos.shape[0], 56)
    assert np.all(np.abs(result.ctrl) <= 1.0)


def test_the_contact_fit_keeps_joints_inside_their_limits_when_some_forces_can():
    """Two friction-cone edges lift the body equally; one of them loads a joint far past its
    limit, the other not at all. A root-only fit may take either; the stage's fit must take
    (almost only) the harmless one, and it never supports the root worse than it needs to."""
    from npmp_studio.references.dynamics import ROOT_UNIT_N, TORQUE_EXCESS_UNIT, _fit_contact_forces

    nv = 8
    basis = np.zeros((nv, 2))
    basis[2] = 1.0  # both push the root up
    basis[6, 0] = 50.0  # edge 0 twists joint 0 by 50 N m per N
    needed = np.zeros(nv)
    needed[2] = 100.0  # 100 N of weight to carry
    limits = np.full(nv, np.inf)
    limits[6:] = 10.0
    weights = _fit_contact_forces(basis, needed, limits)
    assert np.all(weights >= 0.0)
    assert weights.sum() == pytest.approx(100.0, abs=0.5)  # the root is carried
    torque = needed[6:] - basis[6:] @ weights
    assert np.abs(torque).max() <= 10.0 * (1 + TORQUE_EXCESS_UNIT)  # joint 0 within its limit
    # A case no force can help (the joint's torque does not depend on the contacts): the fit
    # is the root-only one, and the excess stays for the measurement to report.
    needed[7] = 30.0
    weights = _fit_contact_forces(basis, needed, limits)
    assert abs((needed - basis @ weights)[7]) == pytest.approx(30.0)
    assert np.linalg.norm((needed - basis @ weights)[:6]) < ROOT_UNIT_N


def test_torque_weights_lower_the_frames_they_weigh_up():
    """An elbow that snaps in one frame needs 1.3x its actuator's torque there. A fit held close
    to its keypoints and posture leaves it so; the same fit with that frame's torque rows (and
    root rows) weighed up 30x brings it to the limit, spreading the motion over its neighbours:
    what each round of the minimax polish does to the frames the measurement finds over."""
    from npmp_studio.references.optimise import OptimiseConfig, optimise
    from npmp_studio.references.repair import repair

    body = load_humanoid()
    qpos = _standing(16)
    elbow = body.joint_index("rradiusrx")
    qpos[8:, body.joint_qpos_adr[elbow]] += 0.8
    labels = label_contacts(track_parts(body, qpos, DT), DT)
    assert inverse_dynamics(body, qpos, DT, labels).torque_ratio[7, elbow] > 1.2
    _, targets = repair(body, qpos, labels, DT)
    stiff = OptimiseConfig(iterations=20, keypoint_m=0.0005, posture_rad=0.005)
    plain, _ = optimise(body, qpos, DT, labels, targets, stiff)
    plain_ratio = inverse_dynamics(body, plain, DT, labels).torque_ratio
    weights = np.ones((len(qpos), body.num_joints))
    weights[plain_ratio > 1.0] = 30.0
    weighted, _ = optimise(body, qpos, DT, labels, targets, stiff, torque_weights=weights)
    weighted_ratio = inverse_dynamics(body, weighted, DT, labels).torque_ratio
    assert plain_ratio[7, elbow] > 1.2 and weighted_ratio[7, elbow] < 1.05
    assert weighted_ratio[1:-1].max() < 1.1
    # The torque rows alone weighed up (minimax_torque_rows_only) do it as well, by another fit.
    torque_only, _ = optimise(body, qpos, DT, labels, targets, stiff, torque_weights=weights, weigh_root_and_soles=False)
    assert inverse_dynamics(body, torque_only, DT, labels).torque_ratio[7, elbow] < 1.05
    assert not np.allclose(torque_only, weighted)
    with pytest.raises(ValueError, match="torque_weights"):
        optimise(body, qpos, DT, labels, targets, stiff, torque_weights=weights[:-1])


def test_root_weights_lower_the_residual_force_of_the_frames_they_weigh_up():
    """A standing body whose root jumps 3 cm up for one frame falls back faster than gravity,
    which no foot can pull: a fit held close to its keypoints leaves hundreds of newtons on the
    root there; the same fit with those frames' root rows weighed up 30x smooths the jump away:
    what each round of ``minimax_force_over_n`` does to the frames the measurement finds over it."""
    from npmp_studio.references.optimise import OptimiseConfig, optimise
    from npmp_studio.references.repair import repair
    from npmp_studio.references.stage import MINIMAX_FORCE_OVER_N

    body = load_humanoid()
    qpos = _standing(16)
    labels = label_contacts(track_parts(body, qpos, DT), DT)
    qpos[8, 2] += 0.03
    _, targets = repair(body, qpos, labels, DT)
    stiff = OptimiseConfig(iterations=20, keypoint_m=0.0005, posture_rad=0.005)
    plain, _ = optimise(body, qpos, DT, labels, targets, stiff)
    plain_force = inverse_dynamics(body, plain, DT, labels).residual_force_n
    heavy = plain_force > MINIMAX_FORCE_OVER_N
    heavy[[0, -1]] = False
    assert heavy.any()
    root_weights = np.where(heavy, 30.0, 1.0)
    weighted, _ = optimise(body, qpos, DT, labels, targets, stiff, root_weights=root_weights)
    weighted_force = inverse_dynamics(body, weighted, DT, labels).residual_force_n
    assert weighted_force[heavy].max() < 0.5 * plain_force[heavy].max()
    assert weighted_force[1:-1].mean() < plain_force[1:-1].mean()
    with pytest.raises(ValueError, match="root_weights"):
        optimise(body, qpos, DT, labels, targets, stiff, root_weights=root_weights[:-1])


def test_the_quality_table_names_the_clips_made_with_force_rounds_and_past_the_gate():
    """The shipped report: the clips force rounds let through say so, with their round and
    threshold, and the one the polish gate let in says at what gate; a clip made without them is
    not listed."""
    from npmp_studio.facade import DEFAULT_REFERENCES
    from npmp_studio.references.quality import quality_markdown

    reports = json.loads(DEFAULT_REFERENCES.with_name("references_report.json").read_text())["clips"]
    table = quality_markdown({name: reports[name] for name in ("deepmimic_kick", "deepmimic_dance_spin", "deepmimic_walk")})
    assert ("- Made with force rounds (the minimax rounds also weighed up the root rows of the frames over a force): "
            "deepmimic_dance_spin (round 2, over 60 N), deepmimic_kick (round 2, over 100 N)") in table
    assert "force rounds" not in quality_markdown({"deepmimic_walk": reports["deepmimic_walk"]})
    # cmu_005_09_s0 (149 N, its closest try 2.7x the targets) was let into the rounds by the gate at 3x.
    gated = quality_markdown({name: reports[name] for name in ("cmu_005_09_s0", "deepmimic_kick")})
    assert ("- Polished past the default gate (the closest try beyond twice the targets, let in by --polish-max-miss): "
            "cmu_005_09_s0 (within 3x)") in gated
    assert "past the default gate" not in table


def test_a_retry_is_tried_only_on_a_miss_and_kept_only_if_it_meets_the_targets(shipped, tmp_path):
    from npmp_studio.references.quality import quality_markdown
    from npmp_studio.references.stage import POLISH_MAX_MISS, ReferenceConfig, build_references, target_miss

    work = tmp_path / "work"
    names = ["deepmimic_run", "deepmimic_walk"]  # the run misses after the first optimisation, the walk does not
    plain = build_references(shipped.library_path, tmp_path / "plain.h5", work_dir=work, names=names,
                             config=ReferenceConfig(retry_optimise=(), polish_optimise=()), progress=False)
    assert target_miss(plain["deepmimic_run"]) > 1.0 and target_miss(plain["deepmimic_walk"]) <= 1.0
    stamp = (work / "deepmimic_run.npz").stat().st_mtime_ns
    config = ReferenceConfig()  # retries and polish on
    assert config.digest() != ReferenceConfig(retry_optimise=()).digest() != ReferenceConfig(polish_optimise=()).digest()
    retried = build_references(shipped.library_path, tmp_path / "retry.h5", work_dir=work, names=names,
                               config=config, progress=False)
    # The plain result is the first try (reused from its cache, which is left as it was).
    assert (work / "deepmimic_run.npz").stat().st_mtime_ns == stamp
    assert retried["deepmimic_walk"] == {**plain["deepmimic_walk"], "optimiser_try": 0}  # met the targets: no retry
    run = retried["deepmimic_run"]
    tries = run["optimiser_tries"]
    retries = [t for t in tries if "optimiser_try" in t]
    assert [t["optimiser_try"] for t in retries] == [0, 1]
    assert tries[0]["max_torque_ratio"] == plain["deepmimic_run"]["after"]["max_torque_ratio"]
    miss = [max(t["residual_force_mean_n"] / 50.0, t["max_torque_ratio"] / 1.2) for t in tries]
    retry_meets = miss[1] <= 1.0
    assert run["optimiser_try"] == (1 if retry_meets else 0)
    # The polish: only after the retries missed, only on a near miss, in turn until one meets both.
    polishes = [t for t in tries if "polish_try" in t]
    near = not retry_meets and miss[0] <= POLISH_MAX_MISS
    assert bool(polishes) == near
    assert all(m > 1.0 for m in miss[2:-1])
    if polishes:
        assert [t["polish_try"] for t in polishes] == list(range(1, len(polishes) + 1))
    polished = run.get("polish_try")
    assert polished == (len(polishes) if polishes and miss[-1] <= 1.0 else None)
    kept = polishes[polished - 1] if polished else retries[run["optimiser_try"]]
    assert run["after"]["max_torque_ratio"] == kept["max_torque_ratio"]
    assert run["after"]["residual_force_mean_n"] == kept["residual_force_mean_n"]
    # Flights are ballistic whichever try is kept (make_ballistic runs after every optimisation).
    assert run["after"]["flight_com_acceleration_error_m_s2"] < 1e-6
    table = quality_markdown(retried)
    assert "- Retried optimisation (after a miss): 1 clips" in table
    assert ("(retry 1)" in table) == retry_meets
    assert ("- Polished" in table) == near and ("(polish " in table) == bool(polished)


def test_first_tries_from_a_stored_library_leave_its_references_as_they_are(shipped, tmp_path):
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.facade import DEFAULT_REFERENCES
    from npmp_studio.references.quality import quality_markdown
    from npmp_studio.references.stage import ReferenceConfig, build_references

    names = ["deepmimic_walk", "cmu_002_01"]
    work = tmp_path / "work"
    config = ReferenceConfig(retry_optimise=(), polish_optimise=())  # measured again only: no optimisation runs
    reports = build_references(shipped.library_path, tmp_path / "out.h5", work_dir=work, names=names, config=config,
                               progress=False, first_from=DEFAULT_REFERENCES)
    stored, out = ClipLibrary(DEFAULT_REFERENCES), ClipLibrary(tmp_path / "out.h5")
    for name in names:
        # The same frames (to the library's 1e-6 storage rounding), labels and feed-forward.
        np.testing.assert_allclose(out.load(name).qpos, stored.load(name).qpos, atol=2e-6)
        for key in ("contacts", "ctrl", "act0"):
            np.testing.assert_array_equal(out.extras(name)[key], stored.extras(name)[key])
        report, old = reports[name], stored.load(name).info.report.notes["references"]
        assert report["first_try_from"] == DEFAULT_REFERENCES.name and report["optimiser_try"] == 0
        assert report["before"]["residual_force_mean_n"] > report["after"]["residual_force_mean_n"]
        assert report["keypoint_error_vs_mocap_cm_after"] == old["keypoint_error_vs_mocap_cm_after"]
    # How the stored references were made stays in their reports and in the table: cmu_002_01
    # is a keypoint polish of the shipped build, deepmimic_walk its first try.
    assert reports["cmu_002_01"]["earlier_build"]["keypoint_polish_try"] == 1
    assert reports["cmu_002_01"]["earlier_build"]["optimiser_tries"] == stored.load("cmu_002_01").info.report.notes["references"]["optimiser_tries"]
    assert "keypoint_polish_try" not in reports["cmu_002_01"] and "earlier_build" not in reports["deepmimic_walk"] or \
        "keypoint_polish_try" not in reports["deepmimic_walk"]["earlier_build"]
    table = quality_markdown(reports)
    assert "met all three and kept on 1: cmu_002_01 (try 1)" in table and "(keypoint polish 1)" in table
    # Cached by the stored reference: a second run reads it back.
    stamps = {p.name: p.stat().st_mtime_ns for p in work.glob("*.npz")}
    assert len(stamps) == 2
    assert build_references(shipped.library_path, tmp_path / "out2.h5", work_dir=work, names=names, config=config,
                            progress=False, first_from=DEFAULT_REFERENCES) == reports
    assert {p.name: p.stat().st_mtime_ns for p in work.glob("*.npz")} == stamps
    # A library that lacks a clip, or is not there, is named in the error before any work.
    with pytest.raises(ValueError, match="out.h5: has no clips \\['deepmimic_run'\\]"):
        build_references(shipped.library_path, tmp_path / "x.h5", work_dir=work, names=["deepmimic_run"],
                         config=config, progress=False, first_from=tmp_path / "out.h5")
    with pytest.raises(ValueError, match="no such references library"):
        build_references(shipped.library_path, tmp_path / "x.h5", work_dir=work, names=names, config=config,
                         progress=False, first_from=tmp_path / "missing.h5")


SLOWED_CMU_005_20_S1 = Path(__file__).parent / "data" / "slowed_cmu_005_20_s1.h5"


def test_a_slowed_stored_reference_is_the_first_try_at_its_own_speed(shipped, tmp_path):
    """cmu_005_20_s1 as the stage made it slowed 1.2x (its stance phases; floating support 0.2 m,
    the chain of force rounds), stored in tests/data: taken as the first try from there, it is
    measured again at that speed and kept as it is, not compared with the clip at its own speed;
    a stored try of another length is refused with the clip named."""
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.references.contacts import ContactConfig
    from npmp_studio.references.quality import quality_markdown
    from npmp_studio.references.stage import ReferenceConfig, build_references, process_clip, stored_first_try

    name = "cmu_005_20_s1"
    stored = ClipLibrary(SLOWED_CMU_005_20_S1)
    assert stored.load(name).info.report.notes["references"]["time_scale"] == 1.2
    assert stored.load(name).num_frames > shipped.reference(name).num_frames
    measured_only = dict(retry_optimise=(), polish_optimise=())
    config = ReferenceConfig(**measured_only, contacts=ContactConfig(floating_support_m=0.2))  # as it was made
    report = build_references(shipped.library_path, tmp_path / "out.h5", work_dir=tmp_path / "work", names=[name],
                              config=config, progress=False, first_from=SLOWED_CMU_005_20_S1)[name]
    out = ClipLibrary(tmp_path / "out.h5")
    np.testing.assert_allclose(out.load(name).qpos, stored.load(name).qpos, atol=2e-6)
    for key in ("contacts", "ctrl", "act0"):
        np.testing.assert_array_equal(out.extras(name)[key], stored.extras(name)[key])
    assert report["time_scale"] == 1.2 and report["optimiser_try"] == 0 and "time_scale_tries" not in report
    assert report["after"]["residual_force_mean_n"] <= 50 and report["after"]["max_torque_ratio"] <= 1.2
    assert report["before"]["residual_force_mean_n"] > 150  # the clip at its own speed, unrepaired
    assert f"- Slowed down (time scale > 1): 1 clips: {name} (1.2x)" in quality_markdown({name: report})
    # A stored try whose length is not the clip's at that speed is not the same clip.
    first = stored_first_try(SLOWED_CMU_005_20_S1, name, shipped.reference(name))
    cut = dataclasses.replace(first, qpos=first.qpos[:-1])
    with pytest.raises(ValueError, match=f"clip '{name}': the stored first try has {len(first.qpos) - 1} frames, the clip "
                                         f"slowed 1.2x with these contact settings has {len(first.qpos)}"):
        process_clip(shipped.reference(name), config, own_speed=cut)


def test_the_keypoint_polish_brings_a_clip_back_to_the_mocap_only_when_it_keeps_the_targets(shipped, tmp_path):
    from npmp_studio.references.quality import keypoint_rise_cm, passes, quality_markdown
    from npmp_studio.references.stage import KEYPOINT_POLISH, ReferenceConfig, build_references

    off = ReferenceConfig(retry_optimise=(), polish_optimise=())
    on = ReferenceConfig(retry_optimise=(), polish_optimise=(), keypoint_polish=KEYPOINT_POLISH[:1])
    assert off.digest() == ReferenceConfig(retry_optimise=(), polish_optimise=(), keypoint_polish=()).digest() != on.digest()
    # cmu_005_12_s0 from the clip library: the first optimisation meets force and torque (4 N,
    # 1.01x) with its keypoints 1.31 cm further from the mocap than the retarget (the repair's
    # stance rows), and the first keypoint polish brings them within 1 cm.
    reports = build_references(shipped.library_path, tmp_path / "out.h5", work_dir=tmp_path / "work",
                               names=["cmu_005_12_s0"], config=on, progress=False)
    polished = reports["cmu_005_12_s0"]
    first, tried = polished["optimiser_tries"]
    assert "keypoint_polish_try" not in first and first["residual_force_mean_n"] <= 50 and first["max_torque_ratio"] <= 1.2
    assert polished["keypoint_polish_try"] == tried["keypoint_polish_try"] == 1 and passes(polished) == (True, True, True)
    assert tried["keypoint_rise_cm"] == pytest.approx(keypoint_rise_cm(polished), abs=1e-3) and tried["keypoint_rise_cm"] < 1.0
    # cmu_005_07_s1 as stored before force rounds misses force and torque: never keypoint-polished.
    missing = build_references(shipped.library_path, tmp_path / "run.h5", work_dir=tmp_path / "work", names=["cmu_005_07_s1"],
                               config=on, progress=False, first_from=BEFORE_FORCE_ROUNDS)["cmu_005_07_s1"]
    assert not all(passes(missing)[:2]) and "optimiser_tries" not in missing
    table = quality_markdown({**reports, "cmu_005_07_s1": missing})
    assert "- Keypoint polish (meeting force and torque, keypoints risen > 1.0 cm" in table
    assert "1 clips; met all three and kept on 1: cmu_005_12_s0 (try 1)" in table and "(keypoint polish 1)" in table
    assert "- Retried optimisation" not in quality_markdown(reports)  # a keypoint polish is not a retry
    # cmu_005_07_s1's stored build retried and polished it: counted from its earlier build.
    assert "- Retried optimisation (after a miss): 1 clips" in table and "- Polished (a near miss" in table


def test_merge_replaces_the_clips_made_and_keeps_the_others_and_their_report(shipped, tmp_path):
    """``merge``: the clips made replace their namesakes in an existing library and report, the
    rest stay as they were; a clip made with floating support or planted feet says so in its report."""
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.facade import DEFAULT_REFERENCES, build_references
    from npmp_studio.references.contacts import PLANTED_SPEED_M_S, ContactConfig
    from npmp_studio.references.stage import ReferenceConfig

    out, report, work = tmp_path / "out.h5", tmp_path / "report.json", tmp_path / "work"
    plain = ReferenceConfig(retry_optimise=(), polish_optimise=())
    first = build_references(shipped.library_path, out, work_dir=work, report=report, names=["deepmimic_walk", "cmu_002_01"],
                             config=plain, progress=False, first_from=DEFAULT_REFERENCES)
    kept_qpos = ClipLibrary(out).load("cmu_002_01").qpos
    floating = ReferenceConfig(retry_optimise=(), polish_optimise=(),
                               contacts=ContactConfig(floating_support_m=0.2, planted_speed_m_s=PLANTED_SPEED_M_S))
    made = build_references(shipped.library_path, out, work_dir=work, report=report, names=["deepmimic_walk"],
                            config=floating, progress=False, first_from=DEFAULT_REFERENCES, merge=True)
    library, stored = ClipLibrary(out), json.loads(report.read_text())["clips"]
    assert library.names() == ["cmu_002_01", "deepmimic_walk"] and sorted(stored) == library.names()
    np.testing.assert_array_equal(library.load("cmu_002_01").qpos, kept_qpos)
    assert stored["cmu_002_01"] == json.loads(json.dumps(first["cmu_002_01"]))
    assert made["deepmimic_walk"]["floating_support_m"] == 0.2 and stored["deepmimic_walk"]["floating_support_m"] == 0.2
    assert library.load("deepmimic_walk").info.report.notes["references"]["floating_support_m"] == 0.2
    assert made["deepmimic_walk"]["planted_speed_m_s"] == PLANTED_SPEED_M_S
    assert "floating_support_m" not in stored["cmu_002_01"] and "planted_speed_m_s" not in stored["cmu_002_01"]
    from npmp_studio.references.quality import quality_markdown
    assert "- Made with floating support (raised stances taken as support, put on the floor): deepmimic_walk (0.2 m)" in quality_markdown(stored)
    assert "- Made with planted feet (still feet inside labelled flights taken as stance): deepmimic_walk" in quality_markdown(stored)
    # Without merge the library holds the clips made only; a report that is not one fails first.
    build_references(shipped.library_path, out, work_dir=work, names=["deepmimic_walk"], config=floating, progress=False,
                     first_from=DEFAULT_REFERENCES)
    assert ClipLibrary(out).names() == ["deepmimic_walk"]
    report.write_text("[1, 2]")
    with pytest.raises(ValueError, match="report.json: not a references report"):
        build_references(shipped.library_path, out, work_dir=work, report=report, names=["cmu_002_01"], config=plain,
                         progress=False, first_from=DEFAULT_REFERENCES, merge=True)
    assert ClipLibrary(out).names() == ["deepmimic_walk"]


def test_feedforward_holds_a_standing_pose_with_its_torques():
    body = load_humanoid()
    qpos = _standing()
    labels = label_contacts(track_parts(body, qpos, DT), DT)
    dynamics = inverse_dynamics(body, qpos, DT, labels)
    nominal = feedforward(body, qpos, dynamics.joint_torque_nm)
    model = body.model
    kp = -model.actuator_biasprm[:, 1]
    target = (model.actuator_gainprm[:, 0] * nominal.act0 + model.actuator_biasprm[:, 0]) / kp
    angles = qpos[0, body.joint_qpos_adr][body.actuator_joint_index]
    torque = dynamics.joint_torque_nm[0][body.actuator_joint_index]
    # A servo's target cannot leave its joint range (controls in [-1, 1]): where the pose sits
    # at a limit, the torque pushing further is out of reach; everywhere else it is exact.
    reachable = np.abs(nominal.act0) < 1.0 - 1e-9
    assert reachable.mean() > 0.8
    np.testing.assert_allclose((kp * (target - angles))[reachable], np.clip(torque, -kp, kp)[reachable], atol=1e-6)
    # Held still: the filter is at rest, so the control equals the activation.
    np.testing.assert_allclose(nominal.ctrl[3], nominal.act0, atol=1e-9)


def test_stage_is_deterministic_and_resumes(shipped, tmp_path):
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.references.stage import ReferenceConfig, build_references

    names = ["deepmimic_jog", "deepmimic_walk"]
    work = tmp_path / "work"
    plain = ReferenceConfig(retry_optimise=(), polish_optimise=())  # retries and polish: the test below
    first = build_references(shipped.library_path, tmp_path / "a.h5", work_dir=work, names=names[:1], config=plain, progress=False)
    cached = (work / "deepmimic_jog.npz").stat().st_mtime_ns
    # "Killed" after one clip: the next run reuses it and does the other.
    second = build_references(shipped.library_path, tmp_path / "b.h5", work_dir=work, names=names, config=plain, progress=False)
    assert (work / "deepmimic_jog.npz").stat().st_mtime_ns == cached
    assert second["deepmimic_jog"] == first["deepmimic_jog"]
    fresh = build_references(shipped.library_path, tmp_path / "c.h5", work_dir=tmp_path / "fresh", names=names,
                             config=plain, progress=False)
    assert fresh == second
    a, c = ClipLibrary(tmp_path / "b.h5"), ClipLibrary(tmp_path / "c.h5")
    for name in names:
        np.testing.assert_array_equal(a.load(name).qpos, c.load(name).qpos)
        extras = a.extras(name)
        assert extras["contacts"].shape == (a.load(name).num_frames, len(PARTS))
        assert extras["ctrl"].shape == (a.load(name).num_frames, 56)


def test_a_long_unsupported_phase_is_not_taken_for_a_flight():
    from npmp_studio.references.contacts import MAX_FLIGHT_FRAMES, unsupported_phases

    labels = np.ones((60, len(PARTS)), dtype=bool)
    labels[10 : 10 + MAX_FLIGHT_FRAMES + 5] = False  # e.g. hanging from a bar
    labels[45:50] = False  # a real hop
    assert flight_phases(labels) == [(45, 50)]
    assert unsupported_phases(labels) == [(10, 10 + MAX_FLIGHT_FRAMES + 5)]


# --- time scaling: the same motion, slower -------------------------------------------------------


def test_a_time_scaled_clip_is_the_same_motion_on_a_finer_time_grid(shipped):
    from npmp_studio.references.timescale import scaled_frame_count, source_times, time_scaled

    clip = shipped.reference("deepmimic_punch")
    assert time_scaled(clip, 1.0) is clip
    slow = time_scaled(clip, 2.0)
    assert slow.num_frames == scaled_frame_count(clip.num_frames, 2.0) == 2 * clip.num_frames - 1
    assert slow.dt_s == clip.dt_s and slow.name == clip.name
    np.testing.assert_allclose(slow.qpos[::2], clip.qpos, atol=1e-6)  # every source frame is kept (float32 in the file)
    np.testing.assert_allclose(slow.mocap_keypoints_m[::2], clip.mocap_keypoints_m, atol=1e-12)
    # Between them: joints halfway, the root's orientation a unit quaternion on the arc.
    np.testing.assert_allclose(slow.qpos[1::2, 7:], 0.5 * (clip.qpos[:-1, 7:] + clip.qpos[1:, 7:]), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(slow.qpos[:, 3:7], axis=1), 1.0, atol=1e-12)
    # Half the speed: the root's mean speed halves.
    speed = lambda c: np.linalg.norm(np.diff(c.qpos[:, :2], axis=0), axis=1).sum() / c.duration_s  # noqa: E731
    assert abs(speed(slow) / speed(clip) - 0.5) < 0.05
    with pytest.raises(ValueError, match="deepmimic_punch: time scale"):
        time_scaled(clip, 0.0)
    # Kept frames (a flight) keep their speed: only the others stretch.
    keep = np.zeros(clip.num_frames, bool)
    keep[10:15] = True  # intervals 9-15 touch it
    times = source_times(clip.num_frames, 2.0, keep)
    steps = np.diff(times)
    assert np.allclose(steps[times[:-1] >= 9.0 - 1e-9][:6], 1.0)  # flight: one source frame a frame
    assert np.allclose(steps[:18], 0.5)  # before it: half
    assert len(times) == 1 + 2 * (clip.num_frames - 1 - 6) + 6


def test_the_stage_keeps_the_speed_that_misses_the_targets_least(shipped, tmp_path):
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.references.quality import quality_markdown
    from npmp_studio.references.stage import ReferenceConfig, build_references, target_miss
    from npmp_studio.references.timescale import scaled_frame_count

    with pytest.raises(ValueError, match="time_scales"):
        ReferenceConfig(time_scales=(0.5,))
    plain = ReferenceConfig(retry_optimise=(), polish_optimise=())  # the retries and polish have their own test
    assert ReferenceConfig(time_scales=(1,), retry_optimise=(), polish_optimise=()).digest() == plain.digest()  # old caches stay valid
    config = ReferenceConfig(time_scales=(1.0, 1.2), retry_optimise=(), polish_optimise=())
    assert config.digest() != plain.digest()
    name = "deepmimic_punch"  # misses the torque target at its own speed
    work = tmp_path / "work"
    own = build_references(shipped.library_path, tmp_path / "own.h5", work_dir=work, names=[name], config=plain,
                           progress=False)[name]
    own_cache = work / f"{name}.npz"
    stamp = own_cache.stat().st_mtime_ns
    reports = build_references(shipped.library_path, tmp_path / "slow.h5", work_dir=work,
                               names=[name], config=config, progress=False)
    report = reports[name]
    # The own-speed result was reused as the first try, and is still there for the plain stage.
    assert own_cache.stat().st_mtime_ns == stamp and (work / f"{name}.{config.digest()}.npz").is_file()
    assert report["time_scale_tries"][0]["max_torque_ratio"] == own["after"]["max_torque_ratio"]
    assert build_references(shipped.library_path, tmp_path / "own2.h5", work_dir=work, names=[name], config=plain,
                            progress=False)[name] == own
    tries = report["time_scale_tries"]
    assert [t["time_scale"] for t in tries] == [1.0, 1.2]  # own speed missed, so 1.2 was tried
    misses = [max(t["residual_force_mean_n"] / 50.0, t["max_torque_ratio"] / 1.2) for t in tries]
    assert misses[0] > 1.0
    assert report["time_scale"] == tries[int(np.argmin(misses))]["time_scale"]
    assert target_miss(report) == pytest.approx(min(misses), abs=1e-3)
    # "before" is the clip at its own speed, whatever speed was kept.
    own = shipped.reference(name)
    library = ClipLibrary(tmp_path / "slow.h5")
    kept = library.load(name)
    if report["time_scale"] > 1.0:  # slower, though its flights kept their speed
        assert own.num_frames < kept.num_frames <= scaled_frame_count(own.num_frames, report["time_scale"])
    assert kept.mocap_keypoints_m.shape[0] == kept.num_frames
    assert library.extras(name)["ctrl"].shape == (kept.num_frames, 56)
    assert kept.info.report.notes["references"]["time_scale"] == report["time_scale"]
    assert "tried 1: " in quality_markdown(reports)


# --- diagnosis: why a reference misses the targets ----------------------------------------------


def test_a_standing_pose_meets_the_targets_and_has_no_reason():
    from npmp_studio.references.diagnosis import diagnose

    body = load_humanoid()
    qpos = _standing(20)
    labels = label_contacts(track_parts(body, qpos, DT), DT)
    result = diagnose(body, "stand", "test", qpos, labels, DT)
    assert result.meets_targets and result.reasons == [] and result.torque_frames_over == 0


def test_a_body_held_up_without_contact_is_unsupported_and_one_lying_down_is_on_the_floor():
    from npmp_studio.references.diagnosis import diagnose

    body = load_humanoid()
    no_contact = np.zeros((20, len(PARTS)), dtype=bool)
    floating = _standing(20)
    floating[:, 2] += 0.3  # held 30 cm up, still: all of its weight is residual
    result = diagnose(body, "float", "test", floating, no_contact, DT)
    assert result.force_shares["unsupported"] == pytest.approx(1.0)
    assert result.residual_force_mean_n == pytest.approx(body.mass_kg * GRAVITY_M_S2, rel=0.02)
    assert any("no labelled support" in reason for reason in result.reasons)

    lying = _standing(20)
    lying[:, 2] = 0.12  # pelvis 12 cm up, body rotated onto its back (root quaternion about y)
    lying[:, 3:7] = [np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0]
    result = diagnose(body, "lying", "test", lying, no_contact, DT)
    assert result.force_shares["body_on_floor"] == pytest.approx(1.0)
    assert any("other than feet and hands" in reason for reason in result.reasons)


def test_a_torque_spike_is_named_with_its_joints_and_frame_count():
    from npmp_studio.references.diagnosis import diagnose

    body = load_humanoid()
    qpos = _standing(20)
    labels = label_contacts(track_parts(body, qpos, DT), DT)
    elbow = body.joint_qpos_adr[body.joint_index("rradiusrx")]
    qpos[10, elbow] += 0.6  # one frame's jerk of the forearm: a huge acceleration there
    result = diagnose(body, "jerk", "test", qpos, labels, DT)
    assert not result.meets_targets and result.residual_force_mean_n <= 50
    # The jerk needs torque along the arm's chain (shoulder, back) for the frames around it only.
    assert 1 <= result.torque_frames_over <= 3 and result.torque_joints
    assert result.reasons and result.reasons[0].startswith(f"torque: {result.torque_frames_over} of 18 frames")


def test_the_diagnosis_cli_names_a_missing_library(tmp_path, capsys):
    from npmp_studio.references.diagnosis import main

    with pytest.raises(SystemExit):
        main([str(tmp_path / "missing.h5")])
    assert "missing.h5: no such references library" in capsys.readouterr().err
    from npmp_studio.facade import DEFAULT_REFERENCES

    with pytest.raises(SystemExit):
        main([str(DEFAULT_REFERENCES), "--slip-speed", "0"])
    assert "--slip-speed must be a speed in m/s > 0, got 0.0" in capsys.readouterr().err


def test_the_diagnosis_with_sliding_friction_finds_the_walk_whose_lifting_feet_slip(capsys):
    """cmu_007_09 as shipped meets the targets (12 N) with static friction at every stance sole;
    its feet slip at take-off and landing, so with sliding friction over 0.3 m/s it misses, the
    residual at its contact changes. deepmimic_walk's soles barely slip: it meets both."""
    from npmp_studio.facade import DEFAULT_REFERENCES
    from npmp_studio.references.diagnosis import main

    assert main([str(DEFAULT_REFERENCES), "--clip", "cmu_007_09", "deepmimic_walk"]) == 0
    assert "missing the force or torque target: 0 of 2" in capsys.readouterr().out
    assert main([str(DEFAULT_REFERENCES), "--clip", "cmu_007_09", "deepmimic_walk", "--slip-speed", "0.3"]) == 0
    out = capsys.readouterr().out
    assert "missing the force or torque target: 1 of 2" in out and "| cmu_007_09 | walk |" in out
    assert "impulses at take-off and landing" in out.split("| cmu_007_09 |")[1]


def test_floating_support_puts_a_low_floating_foot_on_the_floor_and_leaves_a_high_one():
    from npmp_studio.references.contacts import ContactConfig, unsupported_phases
    from npmp_studio.references.stage import ReferenceConfig, _cache_path, own_speed_config

    body = load_humanoid()
    config = ContactConfig(floating_support_m=0.2)
    for lift_m, supported in ((0.1, True), (0.5, False)):
        qpos = _standing(40)
        qpos[5:35, 2] += lift_m  # held up for 0.9 s: too long to be a flight
        tracks = track_parts(body, qpos, DT)
        plain = label_contacts(tracks, DT)
        assert unsupported_phases(plain) == [(5, 35)]
        labels = label_contacts(tracks, DT, config)
        assert labels[:, 4:].sum() == 0  # hands untouched
        assert (unsupported_phases(labels) == []) == supported
        np.testing.assert_array_equal(labels[:5], plain[:5])
    # Off by default, and the shipped stage's cache (named by the clip alone) stays its own.
    assert ContactConfig().floating_support_m is None
    floating = ReferenceConfig(contacts=config)
    assert floating.digest() != ReferenceConfig().digest()
    assert _cache_path(Path("w"), "clip", own_speed_config(ReferenceConfig())) == Path("w/clip.npz")
    assert _cache_path(Path("w"), "clip", ReferenceConfig()) == Path(f"w/clip.{ReferenceConfig().digest()}.npz")
    assert _cache_path(Path("w"), "clip", floating) == Path(f"w/clip.{floating.digest()}.npz")


def test_planted_feet_turn_a_walks_false_flight_into_stance_and_leave_real_flights(shipped):
    from npmp_studio.references.contacts import PLANTED_SPEED_M_S, ContactConfig
    from npmp_studio.references.stage import ReferenceConfig

    body = load_humanoid()
    planted = ContactConfig(planted_speed_m_s=PLANTED_SPEED_M_S)
    # cmu_007_02: a walk whose retarget left the left foot ~5 cm above the right one's floor
    # while it carries the body: the plain labeller finds a 15-frame "flight" there.
    clip = shipped.reference("cmu_007_02")
    tracks = track_parts(body, clip.qpos, clip.dt_s)
    plain = label_contacts(tracks, clip.dt_s)
    (start, stop), = flight_phases(plain)
    assert stop - start >= 10
    labels = label_contacts(tracks, clip.dt_s, planted)
    assert flight_phases(labels) == []
    assert (labels >= plain).all()  # only adds stance
    added = labels & ~plain
    assert added[:, [PARTS.index("left_heel"), PARTS.index("left_toe")]].sum() == added.sum()
    assert tracks.speed_m_s[added].max() <= PLANTED_SPEED_M_S  # still across the floor
    # Real flights keep their labels: a synthetic hop and a mocap jump.
    hop = _hop(ballistic=True)
    hop_tracks = track_parts(body, hop, DT)
    np.testing.assert_array_equal(label_contacts(hop_tracks, DT, planted), label_contacts(hop_tracks, DT))
    jump = shipped.reference("deepmimic_jump")
    jump_tracks = track_parts(body, jump.qpos, jump.dt_s)
    jump_labels = label_contacts(jump_tracks, jump.dt_s, planted)
    assert len(flight_phases(jump_labels)) == 1
    np.testing.assert_array_equal(jump_labels, label_contacts(jump_tracks, jump.dt_s))
    # Off by default; on, the stage's settings (and cache) are its own.
    assert ContactConfig().planted_speed_m_s is None
    assert ReferenceConfig(contacts=planted).digest() != ReferenceConfig().digest()


BEFORE_KEYPOINT_MINIMAX = Path(__file__).parent / "data" / "cmu_005_10_s0_before_keypoint_minimax.h5"
"""The one clip's stored reference as the library held it before its keypoint minimax round."""


def test_minimax_rounds_after_a_keypoint_fit_that_misses_on_torque_only(shipped, tmp_path):
    from npmp_studio.references.quality import passes, quality_markdown
    from npmp_studio.references.stage import KEYPOINT_POLISH, ReferenceConfig, build_references

    plain = ReferenceConfig(retry_optimise=(), polish_optimise=(), keypoint_polish=KEYPOINT_POLISH[:1])
    rounds = ReferenceConfig(retry_optimise=(), polish_optimise=(), keypoint_polish=KEYPOINT_POLISH[:1], minimax_rounds=1)
    assert plain.digest() != rounds.digest()
    # cmu_005_10_s0 as shipped before these rounds were applied to it (its stored reference, kept
    # in tests/data) meets force and torque with its keypoints 1.17 cm further from the mocap; the
    # keypoint fit brings them within 1 cm with a joint at 1.50x its limit, and one minimax round
    # with that keypoint weight meets all three (docs/RESULTS.md).
    report = build_references(shipped.library_path, tmp_path / "out.h5", work_dir=tmp_path / "work",
                              names=["cmu_005_10_s0"], config=rounds, progress=False,
                              first_from=BEFORE_KEYPOINT_MINIMAX)["cmu_005_10_s0"]
    stored, fit, rounded = report["optimiser_tries"]
    assert fit["max_torque_ratio"] > 1.2 and fit["residual_force_mean_n"] <= 50  # the fit misses on torque only
    assert fit["keypoint_rise_cm"] <= 1.0 and "keypoint_minimax_round" not in fit
    assert rounded["keypoint_minimax_round"] == report["keypoint_minimax_round"] == 1 and report["keypoint_polish_try"] == 1
    assert passes(report) == (True, True, True)
    table = quality_markdown({"cmu_005_10_s0": report})
    assert "kept on 1: cmu_005_10_s0 (try 1, minimax round 1)" in table and "(its minimax round 1)" in table
    # The stored reference is itself the third round of the earlier build's minimax polish.
    assert "met both targets and kept on 1: cmu_005_10_s0 (round 3)" in table


def test_a_keypoint_fit_that_lifts_the_stance_feet_is_not_kept(shipped, tmp_path):
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.facade import DEFAULT_REFERENCES
    from npmp_studio.references.quality import KEYPOINT_POLISH_MAX_FLOAT_SHARE, passes
    from npmp_studio.references.stage import KEYPOINT_POLISH, ReferenceConfig, build_references

    config = ReferenceConfig(retry_optimise=(), polish_optimise=(), keypoint_polish=KEYPOINT_POLISH[1:2], minimax_rounds=1)
    # cmu_005_04_s0 as shipped meets force and torque with its keypoints 1.66 cm further from the
    # mocap, whose feet float in this dance; the keypoint fit at 16x and its minimax round meet
    # all three numbers with most of the labelled stance part-frames over 1 cm up (docs/RESULTS.md).
    report = build_references(shipped.library_path, tmp_path / "out.h5", work_dir=tmp_path / "work",
                              names=["cmu_005_04_s0"], config=config, progress=False,
                              first_from=DEFAULT_REFERENCES)["cmu_005_04_s0"]
    stored, fit, rounded = report["optimiser_tries"]
    assert rounded["keypoint_minimax_round"] == 1 and rounded["residual_force_mean_n"] <= 50
    assert rounded["max_torque_ratio"] <= 1.2 and rounded["keypoint_rise_cm"] <= 1.0
    assert rounded["stance_float_share"] > KEYPOINT_POLISH_MAX_FLOAT_SHARE >= report["after"]["stance_float_share"]
    # Not kept: the stored reference stays, frame for frame.
    assert "keypoint_polish_try" not in report and passes(report) == (True, True, False)
    np.testing.assert_array_equal(ClipLibrary(tmp_path / "out.h5").load("cmu_005_04_s0").qpos,
                                  ClipLibrary(DEFAULT_REFERENCES).load("cmu_005_04_s0").qpos)


def test_held_on_floor_keeps_a_take_off_toe_down_so_that_its_push_counts(shipped):
    """deepmimic_jog: the fit (the retry's settings, from the repair) lifts the pushing toe of
    each take-off frame 3-4 cm off the floor, where the measurement lets no force act, and
    misses the force target (112 N); with the held-height hinge the toe stays within the
    measurement's gate and the residual falls under the target."""
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.references.contacts import point_bottom
    from npmp_studio.references.dynamics import CONTACT_SLACK_M
    from npmp_studio.references.optimise import OptimiseConfig
    from npmp_studio.references.quality import quality_markdown
    from npmp_studio.references.repair import repair
    from npmp_studio.references.stage import HELD_HEIGHT_M, RETRY_OPTIMISE, ReferenceConfig, _process_at_speed

    plain, held = ReferenceConfig(), ReferenceConfig(held_height_m=HELD_HEIGHT_M)
    assert plain.digest() == ReferenceConfig(held_height_m=None).digest() != held.digest()
    assert held.fit(OptimiseConfig()).held_height_m == HELD_HEIGHT_M and plain.fit(OptimiseConfig()) == OptimiseConfig()
    with pytest.raises(ValueError, match="held_height_m"):
        ReferenceConfig(held_height_m=0.5)
    body = load_humanoid()
    clip = ClipLibrary(shipped.library_path).load("deepmimic_jog")
    lifted = _process_at_speed(body, clip, ReferenceConfig(optimise=RETRY_OPTIMISE[0]))
    grounded = _process_at_speed(body, clip, ReferenceConfig(optimise=RETRY_OPTIMISE[0], held_height_m=HELD_HEIGHT_M))
    np.testing.assert_array_equal(lifted.contacts, grounded.contacts)
    assert lifted.report["after"]["residual_force_mean_n"] > 100
    assert grounded.report["after"]["residual_force_mean_n"] < 50

    def highest_held_point_m(qpos):
        _, targets = repair(body, clip.qpos, lifted.contacts, clip.dt_s, mocap_keypoints=clip.mocap_keypoints_m)
        data = body.new_data()
        heights = []
        for t in range(1, len(qpos) - 1):  # the measured frames
            data.qpos[:] = qpos[t]
            mujoco.mj_kinematics(body.model, data)
            heights += [point_bottom(body.model, data, point)[2] for point, _ in targets[t]]
        return max(heights)

    assert highest_held_point_m(lifted.qpos) > CONTACT_SLACK_M > highest_held_point_m(grounded.qpos)
    table = quality_markdown({"deepmimic_jog": {**grounded.report, "before": lifted.report["after"], "held_height_m": HELD_HEIGHT_M}})
    assert "- Made with held points on the floor (sole points that push kept within 2 cm of it): deepmimic_jog" in table


BEFORE_FORCE_ROUNDS = Path(__file__).parent / "data" / "before_force_rounds.h5"
"""deepmimic_kick's and cmu_005_07_s1's stored references as the library held them before force
rounds let them through."""


def test_polish_from_closest_polishes_the_kept_try_then_the_retry_that_came_closest(shipped, tmp_path):
    """deepmimic_kick as shipped before force rounds (122 N, 2.25x) with held points: the retry
    comes closer (66 N, 1.58x) but misses, so it is not kept; with polish_from_closest the polish
    runs from the stored try and then from the retry (each try says which it polished), and the
    stored reference stays since none meets both targets."""
    from npmp_studio.references.stage import HELD_HEIGHT_M, POLISH_OPTIMISE, ReferenceConfig, build_references

    config = ReferenceConfig(held_height_m=HELD_HEIGHT_M, polish_from_closest=True, polish_optimise=POLISH_OPTIMISE[:1])
    assert config.digest() != ReferenceConfig(held_height_m=HELD_HEIGHT_M, polish_optimise=POLISH_OPTIMISE[:1]).digest()
    assert ReferenceConfig(minimax_torque_rows_only=False).digest() == ReferenceConfig().digest()
    assert ReferenceConfig(minimax_torque_rows_only=True).digest() != ReferenceConfig().digest()
    report = build_references(shipped.library_path, tmp_path / "run.h5", work_dir=tmp_path / "work", names=["deepmimic_kick"],
                              config=config, progress=False, first_from=BEFORE_FORCE_ROUNDS)["deepmimic_kick"]
    first, retry, *polishes = report["optimiser_tries"]
    assert first["optimiser_try"] == 0 and retry["optimiser_try"] == 1
    assert retry["residual_force_mean_n"] < 0.6 * first["residual_force_mean_n"] and retry["max_torque_ratio"] > 1.2
    assert [p["polished_try"] for p in polishes] == [0, 1] and all(p["polish_try"] == 1 for p in polishes)
    assert report["optimiser_try"] == 0 and "polish_try" not in report  # nothing met both: the stored reference stays
    assert report["held_height_m"] == HELD_HEIGHT_M


def test_polish_max_miss_lets_a_clip_beyond_twice_the_targets_be_polished(shipped, tmp_path):
    """deepmimic_kick as stored before force rounds misses its targets by 2.4x (122 N): beyond the
    default gate (2x) nothing runs after its first try; with the gate at 3x the polish runs from
    it. The default's digest is the one the stage had before the gate was an option."""
    import dataclasses

    from npmp_studio.references.stage import POLISH_MAX_MISS, POLISH_OPTIMISE, ReferenceConfig, build_references, target_miss

    gated = ReferenceConfig(retry_optimise=(), polish_optimise=POLISH_OPTIMISE[:1])
    opened = dataclasses.replace(gated, polish_max_miss=3.0)
    assert dataclasses.replace(gated, polish_max_miss=POLISH_MAX_MISS).digest() == gated.digest() != opened.digest()
    with pytest.raises(ValueError, match="polish_max_miss"):
        ReferenceConfig(polish_max_miss=0.9)
    kwargs = dict(names=["deepmimic_kick"], progress=False, first_from=BEFORE_FORCE_ROUNDS)
    first = build_references(shipped.library_path, tmp_path / "gated.h5", work_dir=tmp_path / "gated", config=gated,
                             **kwargs)["deepmimic_kick"]
    assert POLISH_MAX_MISS < target_miss(first) < 3.0
    assert "optimiser_tries" not in first and "polish_max_miss" not in first  # the first try alone
    report = build_references(shipped.library_path, tmp_path / "opened.h5", work_dir=tmp_path / "opened", config=opened,
                              **kwargs)["deepmimic_kick"]
    stored, polish = report["optimiser_tries"]
    assert stored == {"optimiser_try": 0, "residual_force_mean_n": first["after"]["residual_force_mean_n"],
                      "max_torque_ratio": first["after"]["max_torque_ratio"]}
    assert polish["polish_try"] == 1
    assert polish["residual_force_mean_n"] != stored["residual_force_mean_n"]  # a fit ran from the stored try
    assert ("polish_max_miss" in report) == ("polish_try" in report)  # named where the gate let the kept fit through


def test_smoothed_height_spreads_a_landing_and_keeps_flights_ballistic(shipped):
    """deepmimic_run as shipped: the landing frames stop the fall within one frame (the root's
    upward acceleration peaks there); the smoothed start (3-frame average of the root height
    over the supported frames, flights made ballistic again) lowers that peak, leaves every
    flight ballistic and the clip's first and last frames as they were."""
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.facade import DEFAULT_REFERENCES
    from npmp_studio.references.dynamics import accelerations
    from npmp_studio.references.repair import smooth_supported_height

    body = load_humanoid()
    library = ClipLibrary(DEFAULT_REFERENCES)
    clip = library.load("deepmimic_run")
    labels = library.extras("deepmimic_run")["contacts"].astype(bool)
    flights = flight_phases(labels)
    assert flights
    smoothed = smooth_supported_height(body, clip.qpos, labels, clip.dt_s, 3)
    assert flight_acceleration_error(body, smoothed, labels, clip.dt_s) < 1e-6
    np.testing.assert_array_equal(smoothed[[0, -1]], clip.qpos[[0, -1]])
    np.testing.assert_array_equal(smoothed[:, 3:], clip.qpos[:, 3:])  # only the root's position moves
    landings = [stop for _, stop in flights if stop < len(labels) - 1]

    def peak_rise(qpos):
        return max(accelerations(body, qpos, clip.dt_s)[1][t, 2] for t in landings)

    assert peak_rise(smoothed) < 0.8 * peak_rise(clip.qpos)
    with pytest.raises(ValueError, match="odd"):
        smooth_supported_height(body, clip.qpos, labels, clip.dt_s, 2)


def test_a_smoothed_restart_starts_from_the_closest_fit_and_ends_when_it_comes_no_closer(shipped, tmp_path):
    """deepmimic_run from the clip library, without held points: the first fit misses (96 N,
    1.23x), its 90% polish misses by more, so the smoothed restart starts from the first fit;
    it comes no closer (its ankle under the limit, its force over), which ends the restarts,
    and the first fit is kept. Off, the cache digest is the one the stage had before."""
    from npmp_studio.facade import DEFAULT_LIBRARY
    from npmp_studio.references.stage import POLISH_OPTIMISE, ReferenceConfig, build_references, target_miss

    assert ReferenceConfig(smoothed_restarts=0).digest() == ReferenceConfig().digest() != ReferenceConfig(smoothed_restarts=3).digest()
    with pytest.raises(ValueError, match="smoothed_restarts"):
        ReferenceConfig(smoothed_restarts=-1)
    # The average's width is part of the restarts' digest (3, the default, keeps the one it had as a
    # constant) and changes nothing while the restarts are off.
    assert ReferenceConfig(smoothed_height_frames=5).digest() == ReferenceConfig().digest()
    assert (ReferenceConfig(smoothed_restarts=3, smoothed_height_frames=5).digest()
            != ReferenceConfig(smoothed_restarts=3).digest() == ReferenceConfig(smoothed_restarts=3, smoothed_height_frames=3).digest())
    with pytest.raises(ValueError, match="smoothed_height_frames"):
        ReferenceConfig(smoothed_height_frames=4)
    config = ReferenceConfig(retry_optimise=(), polish_optimise=POLISH_OPTIMISE[:1], smoothed_restarts=3)
    report = build_references(DEFAULT_LIBRARY, tmp_path / "run.h5", work_dir=tmp_path / "work", names=["deepmimic_run"],
                              config=config, progress=False)["deepmimic_run"]
    first, polish, *restarts = report["optimiser_tries"]
    miss = lambda t: target_miss({"after": t})  # noqa: E731
    assert first["optimiser_try"] == 0 and polish["polish_try"] == 1 and miss(polish) > miss(first) > 1.0
    assert [r["smoothed_restart"] for r in restarts] == [1]  # no closer than the first fit: no second restart
    assert miss(restarts[0]) >= miss(first) and restarts[0]["max_torque_ratio"] < first["max_torque_ratio"]
    assert report["optimiser_try"] == 0 and "smoothed_restart" not in report
