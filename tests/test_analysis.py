"""Latent tools on the shipped model: optimisation, PCA, splicing, and their errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from sklearn.decomposition import PCA

from conftest import require_data
from npmp_studio.analysis.pca import LatentProjection, fit_projection
from npmp_studio.analysis.session import LatentSession
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_MODEL, DEFAULT_REFERENCES


@pytest.fixture(scope="module")
def session():
    require_data()
    assert DEFAULT_MODEL.is_file(), f"the shipped model {DEFAULT_MODEL} is missing"
    torch.set_num_threads(1)
    return LatentSession(DEFAULT_MODEL, DEFAULT_REFERENCES, DEFAULT_EXPERTS_SUMMARY, DEFAULT_EXPERTS_SUMMARY.parent / "experts")


def test_optimisation_lowers_the_action_error_and_keeps_the_physics(session):
    from npmp_studio.analysis.optimise import OptimiseConfig

    result = session.optimise("cmu_007_08", OptimiseConfig(iterations=60, relabel_rounds=0, search_rounds=0, wide_search_rounds=0))  # eq. 10 alone
    assert result["demonstration"] == "expert"
    assert result["after"]["action_error"] < 0.8 * result["before"]["action_error"]
    assert result["latents"].shape == result["initial_latents"].shape
    assert result["after"]["normalized_return"] >= result["before"]["normalized_return"] - 0.05


def test_labels_tied_to_their_steps_fit_as_the_plain_demonstration(session):
    from npmp_studio.analysis.optimise import Demonstration, OptimiseConfig, expert_demonstration, optimise_latents
    from npmp_studio.model.imitation import encode_reference, make_env

    reference = session.library.load("deepmimic_run")
    initial = encode_reference(session.model, make_env(reference))
    demo = expert_demonstration(reference, session.nominal_dir / "deepmimic_run.npz")
    steps = min(len(initial), len(demo.actions))
    config = OptimiseConfig(iterations=10)
    plain, before, after = optimise_latents(session.model, demo, initial, config)
    spelled = Demonstration(demo.proprio, demo.actions, demo.source, np.arange(len(demo.actions)))
    indexed, before_i, after_i = optimise_latents(session.model, spelled, initial, config)
    np.testing.assert_allclose(indexed[:steps], plain[:steps], atol=1e-5)
    assert before_i == pytest.approx(before, rel=1e-5) and after_i == pytest.approx(after, rel=1e-5)
    # One more label of step 3, far from the first: step 3's latent moves, the others barely.
    doubled = spelled.extended(demo.proprio[3:4], np.clip(demo.actions[3:4] + 0.5, -1, 1), np.array([3]))
    pulled, _, _ = optimise_latents(session.model, doubled, initial, config)
    moved = np.linalg.norm(pulled[:steps] - indexed[:steps], axis=1)
    assert moved.argmax() == 3 and moved[3] > 3 * np.median(moved)
    # Random batches of the rows: a batch as large as the rows is the full fit; a smaller one
    # is reproducible and still lowers the action error.
    whole, _, _ = optimise_latents(session.model, spelled, initial, dataclasses.replace(config, label_batch=len(demo.actions)))
    np.testing.assert_allclose(whole, indexed, atol=1e-6)
    small = dataclasses.replace(config, label_batch=8)
    batched, before_b, after_b = optimise_latents(session.model, spelled, initial, small)
    np.testing.assert_array_equal(batched, optimise_latents(session.model, spelled, initial, small)[0])
    assert not np.allclose(batched, indexed) and after_b < 0.8 * before_b


def test_relabelling_by_the_expert_keeps_the_best_run_in_physics(session, tmp_path):
    from npmp_studio.analysis.optimise import OptimiseConfig, optimise_clip

    clip = "deepmimic_run"  # 21 steps: its gains are fitted along the nominal in seconds
    config = OptimiseConfig(relabel_rounds=2, relabel_iterations=40, search_rounds=0)
    result = optimise_clip(session.model, session.library_path, clip, session.nominal_dir, session.expert_returns.get(clip),
                           config, experts_work_dir=tmp_path)  # no work folder: as on a fresh checkout
    assert result["gains"] == "fitted along the nominal" and result["relabel_rounds"] == 2
    returns = result["round_returns"]  # the one-shot, the fit on the nominal, then each round
    assert len(returns) == 4
    run = session.imitate(clip, result["latents"])
    assert float(np.sum(run.rewards[: run.survived_steps])) == pytest.approx(max(returns), abs=1e-3)
    assert result["after"]["normalized_return"] >= result["before"]["normalized_return"]
    assert result["kept"] == ("one-shot" if max(returns) == returns[0] else "optimised")
    # More rounds extend fewer: the same first rounds, so the kept run is never worse (what lets a
    # rerun with more rounds of the clips not yet at 0.80 stand for all of them, docs/RESULTS.md).
    longer = optimise_clip(session.model, session.library_path, clip, session.nominal_dir, session.expert_returns.get(clip),
                           dataclasses.replace(config, relabel_rounds=3), experts_work_dir=tmp_path)
    assert longer["round_returns"][: len(returns)] == returns and len(longer["round_returns"]) == 5
    assert longer["after"]["relative_return"] >= result["after"]["relative_return"]
    # The search in physics comes after the rounds and starts from their best: never below it.
    searched = optimise_clip(session.model, session.library_path, clip, session.nominal_dir, session.expert_returns.get(clip),
                             dataclasses.replace(config, search_rounds=2, search_samples=3), experts_work_dir=tmp_path)
    assert searched["round_returns"] == returns and searched["search_returns"][0] == pytest.approx(max(returns), abs=1e-3)
    run = session.imitate(clip, searched["latents"])
    assert float(np.sum(run.rewards[: run.survived_steps])) == pytest.approx(searched["search_returns"][-1], abs=1e-3)


def test_relabelling_uses_the_default_law_unless_asked_for_the_tuned_one(session, tmp_path):
    """The shipped deepmimic_kick carries tuned LQR weights; the labels come from the default
    law's gains (what the decoder was trained on) unless ``relabel_tuned_law``."""
    from npmp_studio.analysis.optimise import OptimiseConfig, optimise_clip
    from npmp_studio.experts.nominal import nominal_weights

    clip = "deepmimic_kick"  # 46 steps
    assert nominal_weights(session.nominal_dir, clip) is not None
    config = OptimiseConfig(iterations=5, relabel_rounds=1, relabel_iterations=5, search_rounds=0, wide_search_rounds=0)  # the labels only
    sources = {}
    for tuned in (False, True):
        result = optimise_clip(session.model, session.library_path, clip, session.nominal_dir, session.expert_returns.get(clip),
                               dataclasses.replace(config, relabel_tuned_law=tuned), experts_work_dir=tmp_path)
        sources[tuned] = result["gains"]
    assert sources == {False: "fitted along the nominal", True: "fitted along the nominal with its own weights"}


def test_the_search_in_physics_keeps_the_best_run_and_never_lowers_it(session):
    """From the one-shot latents of a clip the decoder falls on: the scores never fall, the
    latents it returns score the last one in physics, and it is deterministic."""
    from npmp_studio.analysis.optimise import OptimiseConfig, search_in_physics
    from npmp_studio.model.imitation import encode_reference, imitate, make_env

    env = make_env(session.library.load("cmu_002_01"))  # the one-shot run falls 58 steps into 95
    initial = encode_reference(session.model, env)
    fall = imitate(session.model, env, initial).survived_steps
    assert 45 < fall < len(initial)
    config = OptimiseConfig(search_rounds=3, search_samples=4)
    found, scores = search_in_physics(session.model, env, initial, config)
    assert len(scores) == 4 and all(b >= a for a, b in zip(scores, scores[1:]))
    run = session.imitate("cmu_002_01", found)
    assert float(np.sum(run.rewards[: run.survived_steps])) == pytest.approx(scores[-1], abs=1e-3)
    again, _ = search_in_physics(session.model, env, initial, config)
    np.testing.assert_array_equal(found, again)
    # No rounds: nothing beat the latents, which come back as they were (the record keeps its label).
    assert search_in_physics(session.model, env, initial, dataclasses.replace(config, search_rounds=0))[0] is initial
    # One round perturbs only the steps from a little before the one-shot run's fall. (Over
    # several rounds the window follows the best run's fall, which may come a step earlier
    # than the first one's if that run scores more before it.)
    one, one_scores = search_in_physics(session.model, env, initial, config, rounds=1)
    if one_scores[-1] > one_scores[0]:
        start = max(0, fall - config.search_window)
        np.testing.assert_array_equal(one[:start], initial[:start])
        assert np.abs(one[start:] - initial[start:]).max() > 0
    else:
        assert one is initial


def test_the_wide_search_starts_further_back_and_only_adds_to_the_first_search(session):
    """The second search, while the run still falls, perturbs from its wider windows before the
    fall; with the first search's windows it is the first search itself; and after the first
    search it keeps the first search's best unless it beats it."""
    from npmp_studio.analysis.optimise import OptimiseConfig, search_in_physics
    from npmp_studio.model.imitation import encode_reference, imitate, make_env

    env = make_env(session.library.load("cmu_002_01"))  # the one-shot run falls 58 steps into 95
    initial = encode_reference(session.model, env)
    fall = imitate(session.model, env, initial).survived_steps
    assert 45 < fall < len(initial)
    config = OptimiseConfig(search_rounds=2, search_samples=6, wide_search_windows=(35, 45))
    first, first_scores = search_in_physics(session.model, env, initial, config)
    same, same_scores = search_in_physics(session.model, env, initial, config, windows=(config.search_window,))
    np.testing.assert_array_equal(same, first)
    assert same_scores == first_scores
    wide, wide_scores = search_in_physics(session.model, env, initial, config, windows=config.wide_search_windows, seed=1)
    assert all(b >= a for a, b in zip(wide_scores, wide_scores[1:])) and wide_scores[0] == first_scores[0]
    assert wide_scores[-1] > wide_scores[0]  # (seed 1 finds a better run in its second round)
    # The samples start 35 or 45 steps before the fall, further back than the first search's 30.
    np.testing.assert_array_equal(wide[: fall - 45], initial[: fall - 45])
    assert np.abs(wide[fall - 45: fall - config.search_window] - initial[fall - 45: fall - config.search_window]).max() > 0
    with_wide = session.optimise("cmu_002_01", dataclasses.replace(config, iterations=5, relabel_rounds=0, wide_search_rounds=2))
    without = session.optimise("cmu_002_01", dataclasses.replace(config, iterations=5, relabel_rounds=0, wide_search_rounds=0))
    assert with_wide["search_returns"] == without["search_returns"]
    if without["after"]["normalized_length"] < 1.0:
        assert with_wide["wide_search_returns"][0] == pytest.approx(without["search_returns"][-1], abs=1e-3)
        assert with_wide["after"]["relative_return"] >= without["after"]["relative_return"]
    else:
        assert "wide_search_returns" not in with_wide


def test_the_report_reruns_chosen_failed_clips_and_summarises_reruns_over_first_records(tmp_path, capsys):
    import json

    from npmp_studio.analysis import report

    evaluation = tmp_path / "eval.json"
    evaluation.write_text(json.dumps({"clips": [{"clip": "cmu_007_08", "relative_return": 0.9},
                                                {"clip": "deepmimic_run", "relative_return": 0.3}]}))
    with pytest.raises(SystemExit) as refused:
        report.main([str(evaluation), "--clips", "cmu_007_08"])  # did not fail: nothing to rerun
    assert refused.value.code == 2 and "not failed clips" in capsys.readouterr().err

    def record(clip, after):
        return {"clip": clip, "before": {"relative_return": 0.3, "normalized_length": 0.4},
                "after": {"relative_return": after, "normalized_length": 0.9}, "seconds": 1.0}

    first, rerun = tmp_path / "first.json", tmp_path / "rerun.json"
    first.write_text(json.dumps({"optimised": [record("a", 0.5), record("b", 0.7), record("c", 0.9)]}))
    rerun.write_text(json.dumps({"optimised": [record("b", 0.85)]}))
    assert report.main(["--summarise", str(first), str(rerun)]) == 0
    out = capsys.readouterr().out
    assert "on 3 failed clips: median relative return 0.30 -> 0.85; >= 0.80 after: 2" in out

    # A real (short) rerun saves each clip's latents for replay beside its record.
    require_data()
    out_json, latents_dir = tmp_path / "out.json", tmp_path / "latents"
    assert report.main([str(evaluation), "--clips", "deepmimic_run", "--pairs", "0", "--threads", "1", "--relabel-rounds", "0",
                        "--search-rounds", "1", "--wide-search-rounds", "1", "--latents-dir", str(latents_dir),
                        "--out", str(out_json)]) == 0
    (saved,) = json.loads(out_json.read_text())["optimised"]
    with np.load(latents_dir / "deepmimic_run.npz") as latents:
        assert str(latents["clip"]) == "deepmimic_run" and latents["latents"].shape == latents["initial_latents"].shape
    assert saved["clip"] == "deepmimic_run" and len(saved["search_returns"]) == 2


def test_labelling_runs_mix_the_experts_action_into_the_decoders(session, tmp_path):
    from npmp_studio.analysis.expert_rollout import find_expert
    from npmp_studio.analysis.optimise import relabelled_rows
    from npmp_studio.datasets.features import split_observation
    from npmp_studio.model.imitation import make_env

    clip = "deepmimic_run"
    expert, _ = find_expert(clip, work_dir=tmp_path, nominal_dir=session.nominal_dir)
    env = make_env(session.library.load(clip))
    latents = session.latents(clip)
    # mix 0: the decoder's own run (the one-shot imitation), labelled by the expert
    proprio, labels, steps = relabelled_rows(session.model, env, latents, expert.policy)
    assert len(labels) == len(session.imitate(clip, latents).rewards)
    np.testing.assert_array_equal(steps, np.arange(len(labels)))
    # mix 1: the expert's feedback law itself runs, so its labels are the actions run
    proprio, labels, _ = relabelled_rows(session.model, env, latents, expert.policy, mix=1.0)
    env.reset(0)
    for t in range(len(labels)):
        np.testing.assert_allclose(split_observation(env)[0], proprio[t], atol=1e-5)
        action = expert.policy.action(env.model, env.data, t)
        np.testing.assert_allclose(action, labels[t], atol=1e-12)
        env.step(action)
    # noise moves the run off the decoder's path, reproducibly for a seed
    noisy = [relabelled_rows(session.model, env, latents, expert.policy, noise=0.1, rng=np.random.default_rng(3))[0]
             for _ in range(2)]
    np.testing.assert_array_equal(noisy[0], noisy[1])
    steps = min(len(noisy[0]), len(proprio))
    assert not np.allclose(noisy[0][1:steps], relabelled_rows(session.model, env, latents, expert.policy)[0][1:steps])


def test_pca_is_deterministic_and_matches_sklearn(session, tmp_path):
    latents = {name: session.latents(name) for name in ("cmu_007_08", "deepmimic_walk", "cmu_002_03")}
    projection = fit_projection(latents)
    again = fit_projection(dict(reversed(list(latents.items()))))
    np.testing.assert_array_equal(projection.components, again.components)
    stacked = np.concatenate([latents[n] for n in sorted(latents)])
    reference = PCA(n_components=3, svd_solver="full").fit(stacked)
    np.testing.assert_allclose(np.abs(projection.project(stacked)), np.abs(reference.transform(stacked)), atol=1e-5)
    np.testing.assert_allclose(projection.explained_variance_ratio, reference.explained_variance_ratio_, rtol=1e-6)
    projection.save(tmp_path / "p.json")
    loaded = LatentProjection.load(tmp_path / "p.json")
    np.testing.assert_allclose(loaded.project(stacked[:5]), projection.project(stacked[:5]))


def test_splicing_a_clip_with_itself_reproduces_its_rollout(session):
    run = session.imitate("cmu_007_08")
    spliced = session.splice(["cmu_007_08:0-15", "cmu_007_08:15-30"])
    steps = min(30, run.survived_steps)
    np.testing.assert_array_equal(spliced.qpos[: steps + 1], run.qpos[: steps + 1])
    np.testing.assert_array_equal(spliced.reference_qpos[:31], session.library.load("cmu_007_08").qpos[:31])
    assert [s["steps"] for s in spliced.segments] == [15, 15]


def test_transition_windows_interpolate_between_segments(session):
    spliced = session.splice(["cmu_007_08:0-10", "deepmimic_walk:5-15"], window=4)
    assert spliced.total_steps == 24 and len(spliced.latents) == 24
    a, b = session.latents("cmu_007_08")[9], session.latents("deepmimic_walk")[5]
    np.testing.assert_allclose(spliced.latents[10:14], [(1 - w) * a + w * b for w in (0.2, 0.4, 0.6, 0.8)], atol=1e-6)


@pytest.mark.parametrize("spec, message", [
    (["nope:0-10"], "no clip 'nope'"),
    (["cmu_007_08:0-10000"], "0 <= start < end"),
    (["cmu_007_08:10-5"], "0 <= start < end"),
    (["cmu_007_08-0-10"], "expected CLIP:START-END"),
])
def test_bad_segments_are_refused_with_a_clear_message(session, spec, message):
    with pytest.raises(ValueError, match=message):
        session.splice(spec)
