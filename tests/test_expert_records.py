"""The shipped expert records against their nominals on today's references (experts.audit)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from npmp_studio.clips.library import ClipLibrary
from npmp_studio.experts import audit
from npmp_studio.experts.nominal import load_nominal
from npmp_studio.facade import DEFAULT_EXPERT_NOMINALS, DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES


def test_every_shipped_record_agrees_with_its_nominal_on_todays_reference():
    # A reference changed after its expert was made (a polish, a repair) fails here until the
    # clip's expert is made again: its record, relative returns and datasets would be stale.
    records = json.loads(DEFAULT_EXPERTS_SUMMARY.read_text())
    checks = audit.audit(records, DEFAULT_REFERENCES, DEFAULT_EXPERT_NOMINALS)
    assert len(checks) == len(records)
    assert [(c.clip, c.problem) for c in checks if c.problem] == []
    working = {r["clip"] for r in records if r["working"]}
    assert max(abs(c.rescored_reward - c.recorded_reward) for c in checks if c.clip in working) < audit.REWARD_TOLERANCE


def test_a_moved_reference_is_named_stale():
    clip = "amc_walk_1"
    record = next(r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text()) if r["clip"] == clip)
    reference = ClipLibrary(DEFAULT_REFERENCES).load(clip)
    states, controls = load_nominal(DEFAULT_EXPERT_NOMINALS, clip)
    assert audit.check_record(record, reference, states, controls).problem == ""

    qpos = reference.qpos.copy()
    qpos[60:, 0] += 0.05  # the second half 5 cm further on: a repair that moved the root
    moved = type(reference)(qpos=qpos, info=reference.info, dt_s=reference.dt_s)
    check = audit.check_record(record, moved, states, controls)
    assert "mean reward" in check.problem
    assert abs(check.rescored_reward - check.recorded_reward) > audit.REWARD_TOLERANCE


def test_the_score_of_a_nominal_is_the_reward_its_run_earned():
    clip = "amc_walk_1"
    reference = ClipLibrary(DEFAULT_REFERENCES).load(clip)
    states, controls = load_nominal(DEFAULT_EXPERT_NOMINALS, clip)
    score = audit.score_nominal(reference, states, controls)
    assert score.normalized_length == 1.0 and len(score.rewards) == len(controls)
    assert np.all(np.isfinite(score.rewards)) and score.termination_errors.max() < 0.3
    # a nominal cut short covers that share of the clip
    short = audit.score_nominal(reference, states[:31], controls[:30])
    assert short.normalized_length == pytest.approx(30 / score.clip_steps)
    np.testing.assert_allclose(short.rewards, score.rewards[:30])


def test_cli_names_missing_files_and_records_without_a_nominal(tmp_path, capsys):
    missing = tmp_path / "nope.json"
    with pytest.raises(SystemExit) as exit_info:
        audit.main(["--summary", str(missing)])
    assert exit_info.value.code == 2 and str(missing) in capsys.readouterr().err

    summary = tmp_path / "experts.json"
    record = next(r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text()) if r["clip"] == "amc_walk_1")
    summary.write_text(json.dumps([record, {**record, "clip": "no_such_clip"}]))
    empty = tmp_path / "nominals"
    empty.mkdir()
    assert audit.main(["--summary", str(summary), "--nominals", str(empty)]) == 1
    out = capsys.readouterr().out
    assert "0 of 2 records agree" in out and "no nominal" in out and "no_such_clip: not a clip of" in out


def test_remeasuring_a_record_on_an_unchanged_reference_reproduces_it(tmp_path, capsys):
    # The record was measured on the stage's float64 run; the law the app and datasets use is
    # fitted along the shipped float16/float32 nominal: on this walk every number agrees.
    clip = "amc_walk_1"
    record = next(r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text()) if r["clip"] == clip)
    summary = tmp_path / "experts.json"
    summary.write_text(json.dumps([record]))
    with pytest.raises(SystemExit):
        audit.main(["--summary", str(summary), "--remeasure", clip])  # no --reason
    with pytest.raises(SystemExit):
        audit.main(["--summary", str(summary), "--remeasure", "cmu_007_01", "--reason", "test"])  # no such record
    assert "no record in" in capsys.readouterr().err
    assert audit.main(["--summary", str(summary), "--remeasure", clip, "--reason", "test"]) == 0
    (new,) = json.loads(summary.read_text())
    assert new["remeasured"] == {"reason": "test", "before": {key: record[key] for key in
                                 ("normalized_length", "mean_reward", "noise", "open_loop", "working")}}
    assert {key: new[key] for key in new if key != "remeasured"} == record
    assert "remeasured amc_walk_1: mean reward 0.8451 -> 0.8451" in capsys.readouterr().out
