"""The rules by which a measured feedback-law change ships (``bench/apply_variant.py``): they
decide what goes into ``assets/experts.json``, so they are tested on the shipped records."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import sys

import pytest

from npmp_studio.experts.feedback import FeedbackConfig
from npmp_studio.experts.nominal import nominal_weights
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, REPO_ROOT

CLIP = "cmu_007_05"


def _bench(name: str):
    spec = importlib.util.spec_from_file_location(name, REPO_ROOT / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # a dataclass's module must be importable by name
    spec.loader.exec_module(module)
    return module


def _apply_variant():
    return _bench("apply_variant")


def _measured(selection: tuple[float, float], fresh_01: tuple[float, float], rollouts: int = 60) -> dict:
    """A ``bench/risk_gains.py`` result for the shipped law (first of each pair) and a variant."""
    weights = dataclasses.asdict(nominal_weights(DEFAULT_EXPERTS_SUMMARY.parent / "experts", CLIP) or FeedbackConfig())
    record = {r["clip"]: r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text())}[CLIP]
    result = {"clip": CLIP, "weights": weights, "changes": {"clearance": 300.0}, "fresh_seed": 4000, "selection_rollouts": rollouts}
    for k, name in enumerate(("shipped", "variant")):
        result[name] = {"selection_0.1": selection[k]}
        for level in ("0.05", "0.1"):
            reported = record["noise"][level] if name == "shipped" else {"fall_rate": 0.0, "mean_reward": 0.5}
            result[name][level] = {**reported, "fresh_fall_rate": fresh_01[k] if level == "0.1" else 0.0}
    return result


@pytest.mark.parametrize(("selection", "fresh", "kept_per_clip", "kept_batch"), [
    ((0.05, 0.0), (0.025, 0.025), True, True),     # fewer selection falls, fresh no more
    ((0.05, 0.0), (0.025, 0.05), False, True),     # the per-clip rule also asks the fresh seeds
    ((0.05, 0.05), (0.025, 0.0), False, False),    # a tie on the selection seeds keeps the shipped law
])
def test_per_clip_rule_asks_fewer_selection_falls_and_no_more_fresh_falls(selection, fresh, kept_per_clip, kept_batch):
    module = _apply_variant()
    records = {r["clip"]: r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text())}
    measured = [_measured(selection, fresh)]
    per_clip, _ = module.choose(measured, records, "clear300", per_clip=True)
    batch, means = module.choose(measured, records, "clear300")
    assert bool(per_clip) == kept_per_clip and bool(batch) == kept_batch
    assert means["shipped"]["0.1"] == pytest.approx(fresh[0])
    for kept in per_clip:
        shipped_kept = records[CLIP]["feedback"]["kept"]
        assert kept["kept"] == f"{shipped_kept}_clear300" and kept["weights"]["clearance"] == 300.0
        assert kept["variant_selection"] == {"rollouts": 60, "shipped": selection[0], kept["kept"]: selection[1]}
        assert kept["variant_fresh"] == {"seed": 4000, "rollouts": 40, "shipped": {"0.05": 0.0, "0.1": fresh[0]},
                                         kept["kept"]: {"0.05": 0.0, "0.1": fresh[1]}}
        assert kept["selection"][kept["kept"]] == selection[1]


def test_a_named_law_keeps_its_name():
    module = _apply_variant()
    records = {r["clip"]: r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text())}
    kept, _ = module.choose([_measured((0.05, 0.0), (0.025, 0.0))], records, "unused", per_clip=True, name="default_risk_stance")
    assert [k["kept"] for k in kept] == ["default_risk_stance"] and kept[0]["reported"]["default_risk_stance"]["0.1"]["fall_rate"] == 0.0


def test_an_mpc_setting_keeps_the_type_of_its_field():
    """``bench/mpc_horizon.py --set``: counts stay integers (a float count crashed the MPC loop),
    numbers stay floats, and a bad value is refused up front."""
    setting = _bench("mpc_horizon")._setting
    assert setting("iterations_per_step=4") == ("iterations_per_step", 4)
    assert isinstance(setting("iterations_per_step=4")[1], int)
    assert setting("control=0.1") == ("control", 0.1)
    for bad in ("iterations_per_step=2.5", "control=soft", "no_such_field=1"):
        with pytest.raises(Exception, match="--set"):
            setting(bad)


def test_fresh_seed_sets_pool_into_per_clip_fall_counts():
    """``bench/fresh_seeds.py --pool``: each seed set keeps its own never-fall count, and a clip's
    falls add up over the sets in rollouts, not in rates (a 40-rollout set weighs twice a 20)."""
    fresh_seeds = _bench("fresh_seeds")
    results = [{"clip": "a", "seed": 5000, "rollouts": 40, "0.05": 0.0, "0.1": 0.05},
               {"clip": "b", "seed": 5000, "rollouts": 40, "0.05": 0.0, "0.1": 0.0},
               {"clip": "a", "seed": 6000, "rollouts": 20, "0.05": 0.05, "0.1": 0.0},
               {"clip": "b", "seed": 6000, "rollouts": 20, "0.05": 0.0, "0.1": 0.1}]
    lines = fresh_seeds.pooled(results).splitlines()
    assert lines[0] == "seeds 5000-5039 (40 rollouts): never falling at 0.05: 2/2, 0.1: 1/2"
    assert lines[1] == "seeds 6000-6019 (20 rollouts): never falling at 0.05: 1/2, 0.1: 1/2"
    assert lines[3:] == ["  a: 1/60, 2/60", "  b: 0/60, 2/60"]
    with pytest.raises(SystemExit):
        fresh_seeds.main(["--shard", "2/2", "out.json"])


def _check(shipped: dict, kept: dict) -> dict:
    """A ``bench/tuning_check.py`` fresh check: per law and level, (fall rate, share survived)."""
    return {name: {level: {"fall_rate": f, "survival": s, "mean_reward": 0.5} for level, (f, s) in levels.items()}
            for name, levels in (("old", shipped), ("new", kept))}


@pytest.mark.parametrize(("shipped", "kept", "ranked_by", "ships"), [
    # Ranked by survival: longer at 0.1, and at 0.05 no more falls and no shorter survival.
    ({"0.05": (0.9, 0.6), "0.1": (1.0, 0.5)}, {"0.05": (0.9, 0.6), "0.1": (1.0, 0.55)}, "survival", True),
    ({"0.05": (0.9, 0.6), "0.1": (1.0, 0.5)}, {"0.05": (0.95, 0.7), "0.1": (1.0, 0.55)}, "survival", False),
    ({"0.05": (0.9, 0.6), "0.1": (1.0, 0.5)}, {"0.05": (0.9, 0.55), "0.1": (1.0, 0.55)}, "survival", False),
    ({"0.05": (0.9, 0.6), "0.1": (1.0, 0.5)}, {"0.05": (0.8, 0.7), "0.1": (0.9, 0.5)}, "survival", False),  # falls do not count there
    # Ranked by falls: no more at either level and fewer over both; survival does not count.
    ({"0.05": (0.1, 0.9), "0.1": (0.5, 0.8)}, {"0.05": (0.1, 0.8), "0.1": (0.4, 0.7)}, "falls", True),
    ({"0.05": (0.1, 0.9), "0.1": (0.5, 0.8)}, {"0.05": (0.1, 0.9), "0.1": (0.5, 0.9)}, "falls", False),
    ({"0.05": (0.1, 0.9), "0.1": (0.5, 0.8)}, {"0.05": (0.15, 0.9), "0.1": (0.2, 0.9)}, "falls", False),
])
def test_a_re_ranked_law_ships_by_the_rule_of_its_regime(shipped, kept, ranked_by, ships):
    module = _bench("tuning_check")
    assert module.passes(_check(shipped, kept), "old", "new", ranked_by) is ships


def test_the_shipped_law_is_among_the_candidates_under_its_own_name():
    from npmp_studio.experts.tuning import CANDIDATES

    module = _bench("tuning_check")
    records = {r["clip"]: r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text())}
    record = records[CLIP]
    shipped = nominal_weights(DEFAULT_EXPERTS_SUMMARY.parent / "experts", CLIP) or FeedbackConfig()
    name, candidates = module.shipped_candidates(record)
    assert candidates[name] == shipped and set(CANDIDATES) <= set(candidates)
    # --variants: the shipped law first, its one-field changes (a change to what it has already
    # is no candidate), the default weights beside them for the records; not the other candidates.
    name, laws = module.variant_candidates(record, {"stance": 300.0, "risk": shipped.risk})
    assert list(laws)[0] == name and laws[name] == shipped and laws["default"] == CANDIDATES["default"]
    assert laws[f"{name}_stance300"] == dataclasses.replace(shipped, stance=300.0)
    assert len(laws) == (2 if shipped == CANDIDATES["default"] else 3)


def test_the_phase_adaptive_probe_law_steers_from_the_nominal_step_the_state_matches():
    """``bench/phase_law.py``'s law: on the nominal's own state of step t + 2 at clock step t it
    takes step t + 2 (zero deviation: that step's control); with a window of 0 it is the law."""
    import mujoco
    import numpy as np

    from npmp_studio.experts.feedback import FeedbackPolicy
    from npmp_studio.experts.nominal import load_nominal
    from npmp_studio.humanoid import load_humanoid

    phase_law = _bench("phase_law")
    states, controls = load_nominal(DEFAULT_EXPERTS_SUMMARY.parent / "experts", CLIP)
    body = load_humanoid()
    model, data = body.model, mujoco.MjData(body.model)
    nq, nv = model.nq, model.nv
    gains = np.random.default_rng(0).normal(scale=0.01, size=(len(controls), model.nu, 2 * nv + model.na))
    law = FeedbackPolicy(states[:-1], controls.astype(float), gains)
    t = 20

    def place(state):
        data.qpos[:], data.qvel[:], data.act[:] = state[:nq], state[nq : nq + nv], state[nq + nv :]

    place(states[t + 2])
    log: list[int] = []
    phased = phase_law.PhasePolicy(law.states, law.controls, law.gains, window=3, log=log)
    np.testing.assert_allclose(phased.action(model, data, t), np.clip(controls[t + 2], -1, 1), atol=1e-5)
    assert log == [2]
    place(states[t] + 0.01)
    exact = phase_law.PhasePolicy(law.states, law.controls, law.gains, window=0)
    np.testing.assert_allclose(exact.action(model, data, t), law.action(model, data, t))


def test_an_mpc_probe_tuned_on_other_seeds_is_compared_with_the_shipped_law_on_those_seeds():
    """``bench/mpc_horizon.py``'s rule: selection falls below the shipped law's, on the seeds the
    tuning ran on where it ran off the default ones; and no more fresh falls at either level."""
    passes = _bench("mpc_horizon").passes
    fresh = {"seed": 31000, "rollouts": 500, "shipped": {"0.05": 0.0, "0.1": 0.02}, "new": {"0.05": 0.0, "0.1": 0.01}}
    record_only = {"kept": "default", "selection_fall_rates": {"default": 0.0}}
    result = {"tuning": {"kept": "states_x3", "selection": {"states_x3": 0.01}}, "fresh": fresh,
              "shipped": {**record_only, "mean_reward": 1.0}, "mpc": {"mean_reward": 0.95}}
    assert not passes(result)  # the record's 0 of 20 selection falls
    result["shipped"]["selection_same_seeds"] = {"seed": 50000, "rollouts": 300, "fall_rate": 0.02}
    assert passes(result)
    result["mpc"]["mean_reward"] = 0.89
    assert not passes(result)  # tracks more than 10% worse than the shipped nominal
    result["mpc"]["mean_reward"] = 1.2
    assert passes(result)
    result["fresh"] = {**fresh, "new": {"0.05": 0.002, "0.1": 0.0}}
    assert not passes(result)  # one more fresh fall at 0.05


def test_where_the_shipped_law_always_falls_an_mpc_probe_is_judged_on_the_time_survived():
    """``bench/mpc_horizon.py``'s survival rule: with the shipped law falling in 90% or more of the
    selection rollouts, a new law passes on a longer share of the clip survived there, and on the
    fresh seeds no more falls and no shorter survival at either level; a result measured before
    the rule recorded survival is not judged on its tying falls."""
    passes = _bench("mpc_horizon").passes
    fresh = {"seed": 34000, "rollouts": 100, "shipped": {"0.05": 0.9, "0.1": 1.0}, "new": {"0.05": 0.9, "0.1": 1.0},
             "survival": {"shipped": {"0.05": 0.60, "0.1": 0.40}, "new": {"0.05": 0.62, "0.1": 0.45}}}
    result = {"tuning": {"kept": "default_risk", "selection": {"default_risk": 1.0}, "selection_survival": {"default_risk": 0.47}},
              "fresh": fresh, "mpc": {"mean_reward": 0.6},
              "shipped": {"kept": "default", "mean_reward": 0.6,
                          "selection_same_seeds": {"seed": 60000, "rollouts": 60, "fall_rate": 1.0, "survival": 0.41}}}
    assert passes(result)  # the falls tie at 60 of 60; it survives longer
    result["tuning"]["selection"]["default_risk"] = 0.95
    assert passes(result)
    result["shipped"]["selection_same_seeds"]["survival"] = 0.47
    assert not passes(result)  # a tie on the time survived
    result["shipped"]["selection_same_seeds"]["survival"] = 0.41
    fresh["survival"]["new"]["0.05"] = 0.59
    assert not passes(result)  # shorter at 0.05 on the fresh seeds
    fresh["survival"]["new"]["0.05"] = 0.62
    fresh["new"]["0.05"] = 0.91
    assert not passes(result)  # one more fresh fall at 0.05
    fresh["new"]["0.05"] = 0.9
    result["mpc"]["mean_reward"] = 0.5
    assert not passes(result)  # the tracking guard still holds
    result["mpc"]["mean_reward"] = 0.6
    del result["shipped"]["selection_same_seeds"]["survival"]
    assert not passes(result)  # measured before the rule: the tying falls decide nothing
    result["shipped"]["selection_same_seeds"].update(fall_rate=0.85, survival=0.41)
    assert not passes(result)  # below the regime the falls rule holds: 0.95 is no fewer falls than 0.85


def test_a_re_ranking_that_ties_with_the_shipped_law_keeps_it():
    from npmp_studio.experts.tuning import CANDIDATES

    module = _bench("tuning_check")
    tied = {"kept": "default_risk_clear", "ranked_by": "falls", "selection": {"default_risk_clear": 0.01, "default_risk": 0.01},
            "selection_survival": {"default_risk_clear": 0.99, "default_risk": 0.98}}
    module.keep_shipped_on_a_tie(tied, "default_risk", CANDIDATES)
    assert tied["kept"] == "default_risk" and tied["tied_with_shipped"] == "default_risk_clear"
    assert FeedbackConfig(**tied["weights"]) == CANDIDATES["default_risk"]
    fewer = {"kept": "default_risk_clear", "ranked_by": "falls", "selection": {"default_risk_clear": 0.01, "default_risk": 0.02},
             "selection_survival": {"default_risk_clear": 0.99, "default_risk": 0.99}}
    module.keep_shipped_on_a_tie(fewer, "default_risk", CANDIDATES)
    assert fewer["kept"] == "default_risk_clear" and "tied_with_shipped" not in fewer
    by_survival = {"kept": "default_risk_clear", "ranked_by": "survival", "selection": {"default_risk_clear": 1.0, "default_risk": 1.0},
                   "selection_survival": {"default_risk_clear": 0.6, "default_risk": 0.5}}
    module.keep_shipped_on_a_tie(by_survival, "default_risk", CANDIDATES)
    assert by_survival["kept"] == "default_risk_clear"  # the falls tie; the time survived does not


def test_an_applied_mpc_nominal_keeps_the_records_of_the_nominals_it_replaced(tmp_path, monkeypatch):
    import shutil

    import numpy as np

    module = _bench("mpc_horizon")
    clip = "cmu_003_02"  # its shipped nominal is an earlier probe's
    shipped_nominals = DEFAULT_EXPERTS_SUMMARY.parent / "experts"
    summary, nominals, new_dir = tmp_path / "experts.json", tmp_path / "experts", tmp_path / "new"
    nominals.mkdir(), new_dir.mkdir()
    shutil.copy(DEFAULT_EXPERTS_SUMMARY, summary)
    shutil.copy(shipped_nominals / f"{clip}.npz", nominals)
    with np.load(shipped_nominals / f"{clip}.npz") as shipped:  # the "new" run: the shipped one's arrays, a little changed
        np.savez(new_dir / f"{clip}.npz", states=shipped["states"], controls=(shipped["controls"] * 0.5).astype(np.float16))
    monkeypatch.setattr(module, "DEFAULT_EXPERTS_SUMMARY", summary)
    monkeypatch.setattr(module, "SHIPPED_NOMINALS", nominals)
    before = {r["clip"]: r for r in json.loads(summary.read_text())}
    kept, weights = before[clip]["feedback"]["kept"], before[clip]["feedback"]["weights"]
    result = {"clip": clip, "horizon": 16, "settings": {"swing_clearance": 1000.0}, "nominal": str(new_dir / f"{clip}.npz"),
              "mpc": {"normalized_length": 1.0, "mean_reward": 0.5, "mpc_wall_s": 1.0},
              "shipped": {"kept": kept, "noise": before[clip]["noise"]},
              "tuning": {"kept": kept, "weights": weights, "selection": {kept: 0.01}, "selection_seed": 60000, "selection_noise": 0.1,
                         "reported": {kept: before[clip]["noise"], "default": before[clip]["noise"]}},
              "fresh": {"seed": 33000, "rollouts": 500, "shipped": {"0.05": 0.0, "0.1": 0.02}, "new": {"0.05": 0.0, "0.1": 0.01}}}
    module.apply_nominal(result)
    after = {r["clip"]: r for r in json.loads(summary.read_text())}
    assert after[clip]["nominal"]["mpc"] == {"horizon": 16, "swing_clearance": 1000.0}
    assert after[clip]["nominal"]["replaced"]["nominal"] == before[clip]["nominal"]  # the chain, not the last run alone
    assert after[clip]["mpc_settings"]["swing_clearance"] == 1000.0 and after[clip]["mean_reward"] == 0.5
    assert {c: r for c, r in after.items() if c != clip} == {c: r for c, r in before.items() if c != clip}
    with np.load(nominals / f"{clip}.npz") as written:
        np.testing.assert_array_equal(written["controls"], np.load(new_dir / f"{clip}.npz")["controls"])
        assert json.loads(str(written["feedback_weights"])) == weights


def test_an_mpc_probe_stopped_after_its_mpc_run_starts_again_from_the_saved_run(tmp_path, monkeypatch):
    """``bench/mpc_horizon.py``: the MPC run (10-20 min a clip) is saved with its record, so a
    probe killed in its tuning does not run the MPC again; other settings are another run."""
    import numpy as np

    module = _bench("mpc_horizon")
    calls = []

    def fake_mpc(library, clip, config):
        calls.append(config.mpc.horizon)
        return {"record": {"clip": clip, "normalized_length": 0.5, "mean_reward": 0.4, "mpc_wall_s": 1.0},
                "states": np.zeros((3, 4)), "controls": np.full((2, 2), 0.25)}

    monkeypatch.setattr(module, "PROBE_NOMINALS", tmp_path)
    monkeypatch.setattr(module, "mpc_for_clip", fake_mpc)
    first = module.probe(CLIP, 24, {"iterations_per_step": 3})
    again = module.probe(CLIP, 24, {"iterations_per_step": 3})
    assert calls == [24] and again["mpc"] == first["mpc"] and again["nominal"] == first["nominal"]
    assert "tuning" not in again  # a run that fell is not tuned, saved or not
    module.probe(CLIP, 24, {"iterations_per_step": 4})
    assert calls == [24, 24]
    with np.load(first["nominal"]) as nominal:
        np.testing.assert_array_equal(nominal["controls"], np.full((2, 2), 0.25))
