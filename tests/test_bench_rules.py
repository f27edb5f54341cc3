"""The rules by which a measured feedback-law change ships (``bench/apply_variant.py``): they
decide what goes into ``assets/experts.json``, so they are tested on the shipped records."""

from __future__ import annotations

import dataclasses
import importlib.util
import json

import pytest

from npmp_studio.experts.feedback import FeedbackConfig
from npmp_studio.experts.nominal import nominal_weights
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, REPO_ROOT

CLIP = "cmu_007_05"


def _bench(name: str):
    spec = importlib.util.spec_from_file_location(name, REPO_ROOT / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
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
