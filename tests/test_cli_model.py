"""The model-stage commands refuse bad arguments and files with a clear message (exit 2)."""

from __future__ import annotations

import json

import pytest

from conftest import require_data
from npmp_studio.cli import main
from npmp_studio.facade import DEFAULT_MODEL


@pytest.fixture(autouse=True)
def _data():
    require_data()


@pytest.mark.parametrize("argv, message", [
    (["rollouts", "--rollouts", "0"], "--rollouts must be at least 1"),
    (["rollouts", "--experts-dir", "/nonexistent", "--nominals", "None", "--clip", "cmu_007_08"], "no expert for ['cmu_007_08']"),
    (["rollouts", "--experts-dir", "/nonexistent", "--clip", "no_such_clip"], "no expert for ['no_such_clip']"),
    (["train", "--steps", "0", "--dataset", "/nonexistent"], "--steps must be at least 1"),
    (["train", "--alpha", "1.5"], "--alpha must be in [0, 1)"),
    (["train", "--learning-rate", "1e-4", "--final-learning-rate", "1e-3"], "--final-learning-rate must be in (0, --learning-rate]"),
    (["train", "--lfpc-weight", "-1"], "--lfpc-weight must be >= 0, and is for --objective bc"),
    (["train", "--objective", "lfpc", "--lfpc-weight", "1"], "--lfpc-weight must be >= 0, and is for --objective bc"),
    (["train", "--drop-before-fall", "-3"], "--drop-before-fall must be >= 0"),
    (["train", "--config", "/nonexistent.json"], "no such configuration file"),
    (["eval", "--model", "/nonexistent.pt"], "no such model file"),
    (["eval", "--clip", "no_such_clip"], "has no clips ['no_such_clip']"),
    (["optimize-latents", "--clip", "no_such_clip"], "has no clip 'no_such_clip'"),
    (["optimize-latents", "--clip", "cmu_007_08", "--relabel-mix", "1.5"], "--relabel-mix must be in [0, 1], got 1.5"),
    (["optimize-latents", "--clip", "cmu_007_08", "--search-rounds", "-1"], "--search-rounds >= 0"),
    (["optimize-latents", "--clip", "cmu_007_08", "--wide-search-rounds", "-2"], "--wide-search-rounds >= 0"),
    (["splice", "cmu_007_08:0-5", "cmu_007_08:9-3"], "0 <= start < end"),
])
def test_bad_arguments_exit_2_with_a_message(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_a_file_that_is_not_a_model_is_refused(tmp_path, capsys):
    fake = tmp_path / "model.pt"
    fake.write_bytes(b"not a checkpoint")
    assert main(["eval", "--model", str(fake)]) == 2
    assert f"{fake}: not a model file" in capsys.readouterr().err


def test_eval_names_a_missing_or_malformed_experts_summary(tmp_path, capsys):
    broken, card = tmp_path / "broken.json", tmp_path / "card.json"
    broken.write_text("[{")
    card.write_text(json.dumps({"clips": []}))
    for path, message in ((tmp_path / "missing.json", "no such experts summary"),
                          (broken, "not an experts summary"), (card, "not an experts summary")):
        assert main(["eval", "--experts", str(path), "--clip", "deepmimic_run"]) == 2
        assert f"{path}: {message}" in capsys.readouterr().err


def test_a_malformed_training_config_names_the_file(tmp_path, capsys):
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"beta": 0.1, "learning_rat": 1}))
    assert main(["train", "--config", str(config), "--dataset", str(tmp_path)]) == 2
    assert f"{config}: not a training configuration" in capsys.readouterr().err


def test_eval_writes_the_issue_layout(tmp_path):
    assert DEFAULT_MODEL.is_file()
    out = tmp_path / "eval.json"
    assert main(["eval", "--clip", "deepmimic_run", "cmu_007_12", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert {r["clip"] for r in result["clips"]} == {"deepmimic_run", "cmu_007_12"}
    for record in result["clips"]:
        assert set(record) >= {"clip", "split", "normalized_length", "relative_return", "normalized_return"}
    assert result["summary"]["held_out"]["clips"] == 1 and result["summary"]["train"]["clips"] == 1


def test_eval_runs_on_a_freshly_imported_library_without_experts(tmp_path, small_library):
    out, no_experts = tmp_path / "eval.json", tmp_path / "none.json"
    no_experts.write_text("[]")  # an empty summary: no clip has an expert (a missing file is an error)
    assert main(["eval", "--library", str(small_library), "--experts", str(no_experts), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert len(result["clips"]) == 3
    for record in result["clips"]:
        assert record["relative_return"] is None
        assert 0.0 <= record["normalized_length"] <= 1.0 and record["normalized_return"] >= 0.0


def test_the_ablation_varies_the_given_base_and_names_a_bad_base_file(tmp_path, capsys):
    import dataclasses

    from npmp_studio.model import ablation
    from npmp_studio.model.config import CPU_PRESET

    base = dataclasses.replace(CPU_PRESET, mirror=False)
    config = ablation.variant_config("latent_20", base, 7)
    assert (config.model.latent_size, config.mirror, config.steps) == (20, False, 7)
    assert ablation.variant_config("base", base, 7) == dataclasses.replace(base, steps=7)
    bad = tmp_path / "base.json"
    bad.write_text("{not json")
    with pytest.raises(SystemExit) as exit_info:
        ablation.main(["--base-config", str(bad), "--root", str(tmp_path), "--figure", str(tmp_path / "f.svg")])
    assert exit_info.value.code == 2
    assert f"--base-config {bad}" in capsys.readouterr().err
    assert not (tmp_path / "f.svg").exists()


def test_the_ablation_pairs_each_clip_with_the_base():
    from npmp_studio.model.ablation import paired_with_base

    def records(values):
        return [{"clip": clip, "relative_return": value} for clip, value in values.items()]

    base = records({"a": 0.5, "b": 0.5, "c": 0.5, "d": None, "e": 0.1})
    variant = records({"a": 0.7, "b": 0.4, "c": 0.6, "d": 0.9, "e": 0.9})
    # e was not trained on and d has no expert: only a, b, c pair up.
    assert paired_with_base(variant, base, ["a", "b", "c", "d"]) == {
        "clips": 3, "better": 2, "worse": 1, "median_difference": pytest.approx(0.1)}
    assert paired_with_base(variant, base, [])["median_difference"] is None
