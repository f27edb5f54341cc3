"""The NPMP: shapes and gradients, the prior, the KL, and a tiny train that imitates in physics."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from npmp_studio.model.config import ModelConfig, TrainConfig
from npmp_studio.model.networks import NPMP, gaussian_kl

TINY = ModelConfig(latent_size=8, encoder_hidden=(64, 64), decoder_hidden=(128, 128, 128))


def test_loss_has_the_right_shapes_and_reaches_every_parameter():
    model = NPMP(TINY, 224, 1085, 56)
    proprio, reference, target = torch.randn(3, 7, 224), torch.randn(3, 7, 1085), torch.rand(3, 7, 56) * 2 - 1
    z, kl = model.posterior(reference)
    assert z.shape == (3, 7, 8) and kl.shape == (3, 7) and (kl >= 0).all()
    assert model.decode(proprio, z).shape == (3, 7, 56)
    loss, parts = model.loss(proprio, reference, target, beta=0.1)
    loss.backward()
    assert set(parts) == {"nll", "kl", "mse"}
    for name, parameter in model.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name


def test_ar1_prior_is_stationary_with_unit_variance():
    model = NPMP(ModelConfig(latent_size=4, alpha=0.95, encoder_hidden=(8,), decoder_hidden=(8,)), 3, 3, 2)
    z = model.sample_prior(200, batch=4000, generator=torch.Generator().manual_seed(0))
    assert abs(z[:, -1].var().item() - 1.0) < 0.05 and abs(z[:, 50].var().item() - 1.0) < 0.05
    lag_one = (z[:, 100] * z[:, 101]).mean().item()
    assert abs(lag_one - 0.95) < 0.05
    assert math.isclose(model.prior_std, math.sqrt(1 - 0.95**2))


def test_kl_matches_the_closed_form_of_torch_distributions():
    generator = torch.Generator().manual_seed(1)
    mq, mp = torch.randn(5, 6, generator=generator), torch.randn(5, 6, generator=generator)
    sq, sp = torch.rand(5, 6, generator=generator) + 0.1, torch.rand(5, 6, generator=generator) + 0.1
    expected = torch.distributions.kl_divergence(torch.distributions.Normal(mq, sq), torch.distributions.Normal(mp, sp)).sum(-1)
    torch.testing.assert_close(gaussian_kl(mq, sq, mp, sp), expected)


def test_a_model_is_identified_by_its_weights_not_its_training_record(tmp_path):
    """Two runs with the same data hash and steps but other weights are two decoders; a copy
    of a model with another card (a shipped copy) is the same one."""
    from npmp_studio.model.train import atomic_torch_save, load_model, model_payload, weights_digest
    from npmp_studio.reuse.train import decoder_id

    config = TrainConfig(model=TINY)
    meta = {"data_hash": "same", "steps": 100}
    first, second = NPMP(TINY, 224, 1085, 56), NPMP(TINY, 224, 1085, 56)
    for name, model, card in (("a", first, meta), ("b", second, meta), ("a_copy", first, {**meta, "shipped": True})):
        atomic_torch_save(model_payload(model, config, card), tmp_path / f"{name}.pt")
    assert decoder_id(tmp_path / "a.pt") != decoder_id(tmp_path / "b.pt")
    assert decoder_id(tmp_path / "a.pt") == decoder_id(tmp_path / "a_copy.pt") == weights_digest(first)
    assert weights_digest(load_model(tmp_path / "a.pt")[0]) == weights_digest(first)
    # the normalisers are part of it: the same weights under another input scaling differ
    with torch.no_grad():
        next(buffer for name, buffer in first.named_buffers() if name.endswith("std")).mul_(2.0)
    assert weights_digest(first) != decoder_id(tmp_path / "a.pt")


@pytest.fixture(scope="module")
def two_clip_dataset(tmp_path_factory, walk_expert, jog_expert):
    from npmp_studio.datasets.bc import RolloutConfig
    from npmp_studio.datasets.lfpc import LFPCConfig
    from npmp_studio.datasets.stage import DatasetConfig, _job
    from npmp_studio.experts.stage import atomic_savez
    from npmp_studio.facade import DEFAULT_REFERENCES

    root = tmp_path_factory.mktemp("npmp")
    config = DatasetConfig(RolloutConfig(rollouts=12), LFPCConfig(perturbations=3, estimate_rollouts=2))
    for expert in (walk_expert, jog_expert):
        states = np.vstack([expert.policy.states, expert.policy.states[-1:]])
        atomic_savez(root / "experts" / f"{expert.clip}.npz", record=json.dumps(expert.record), states=states, controls=expert.policy.controls)
        atomic_savez(root / "experts" / "feedback" / f"{expert.clip}.npz", record=json.dumps(expert.record), key="test",
                     gains=expert.policy.gains.astype(np.float32))
        _job((str(DEFAULT_REFERENCES), str(root / "experts"), str(root / "data"), expert.clip, config))
    return root / "data"


def test_tiny_training_lowers_the_loss_resumes_and_imitates_better_than_untrained(tmp_path, two_clip_dataset):
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.facade import DEFAULT_REFERENCES
    from npmp_studio.model.imitation import encode_reference, imitate, make_env
    from npmp_studio.model.train import load_model, train

    torch.set_num_threads(1)
    config = TrainConfig(model=TINY, batch_size=16, sequence_length=10, learning_rate=1e-3, steps=150, checkpoint_every=50,
                         clips=("cmu_007_08", "deepmimic_jog"))
    straight, interrupted = tmp_path / "straight", tmp_path / "interrupted"
    train(config, two_clip_dataset, straight, progress=False, log_every=10)
    # A run stopped at step 100 and started again finishes exactly like the uninterrupted one.
    train(dataclasses.replace(config, steps=100), two_clip_dataset, interrupted, progress=False, log_every=10)
    train(config, two_clip_dataset, interrupted, progress=False, log_every=10)
    with pytest.raises(ValueError, match="another configuration"):
        train(dataclasses.replace(config, beta=0.5), two_clip_dataset, interrupted, progress=False)
    state = torch.load(straight / "checkpoint.pt", weights_only=True)
    again = torch.load(interrupted / "checkpoint.pt", weights_only=True)
    assert state["step"] == again["step"] == 150
    for key, value in state["model"].items():
        torch.testing.assert_close(again["model"][key], value, rtol=0, atol=0)
    history = json.loads(state["history"])
    assert history[-1]["loss"] < history[0]["loss"]
    trained, _, meta = load_model(straight / "model.pt")
    assert meta["steps"] == 150 and len(meta["data_hash"]) == 40

    untrained = NPMP(TINY, *trained.sizes)
    untrained.load_state_dict({k: v for k, v in trained.state_dict().items() if "norm" in k}, strict=False)
    reference = ClipLibrary(DEFAULT_REFERENCES).load("cmu_007_08")
    scores = []
    for model in (untrained.eval(), trained):
        env = make_env(reference)
        scores.append(imitate(model, env, encode_reference(model, env)).normalized_return)
    assert scores[1] > scores[0] + 0.05, scores


def test_learning_rate_anneals_along_a_half_cosine_and_training_follows_it(tmp_path, two_clip_dataset):
    from npmp_studio.model.config import learning_rate_at
    from npmp_studio.model.train import train

    constant = TrainConfig(learning_rate=3e-4, steps=101)
    assert {learning_rate_at(constant, step) for step in (0, 50, 100)} == {3e-4}
    annealed = dataclasses.replace(constant, final_learning_rate=1e-5)
    rates = [learning_rate_at(annealed, step) for step in range(101)]
    assert rates[0] == pytest.approx(3e-4) and rates[-1] == pytest.approx(1e-5)
    assert rates[50] == pytest.approx((3e-4 + 1e-5) / 2)
    assert all(a > b for a, b in zip(rates, rates[1:]))
    for bad in (0.0, 1e-3):
        with pytest.raises(ValueError, match="final_learning_rate"):
            TrainConfig.from_dict({"learning_rate": 3e-4, "final_learning_rate": bad})

    torch.set_num_threads(1)
    config = TrainConfig(model=TINY, batch_size=4, sequence_length=10, learning_rate=1e-3, final_learning_rate=1e-4,
                         steps=12, checkpoint_every=6, clips=("cmu_007_08",))
    train(config, two_clip_dataset, tmp_path / "run", progress=False, log_every=1)
    history = json.loads(torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)["history"])
    # Each logged rate is the one its step was taken with; the last step runs at the final rate.
    assert [r["learning_rate"] for r in history] == pytest.approx([learning_rate_at(config, r["step"] - 1) for r in history])
    assert history[-1]["learning_rate"] == pytest.approx(1e-4)


def test_balanced_sampling_draws_each_clip_equally_however_many_windows_it_has(two_clip_dataset):
    from npmp_studio.model.data import load_bc

    clips = ["cmu_007_08", "deepmimic_jog"]
    each = [load_bc(two_clip_dataset, [clip], 10).starts for clip in clips]
    uniform, balanced = load_bc(two_clip_dataset, clips, 10), load_bc(two_clip_dataset, clips, 10, balance_clips=True)
    walk_rows = len(load_bc(two_clip_dataset, clips[:1], 10).proprio)  # the walk's rows come first
    counts = [len(e) for e in each]
    assert max(counts) > 1.5 * min(counts)  # the clips differ in windows, so the two samplers differ
    for data, expected in ((uniform, counts[0] / sum(counts)), (balanced, 0.5)):
        share = (data.window_starts(4000, np.random.default_rng(1)) < walk_rows).mean()
        assert abs(share - expected) < 0.04, (share, expected)
    assert set(balanced.window_starts(500, np.random.default_rng(2))) <= set(uniform.starts)
    with pytest.raises(ValueError, match="do not combine"):
        load_bc(two_clip_dataset, clips, 10, balance_clips=True, dagger_fraction=0.5)


def test_loaded_rows_are_the_files_rows_and_batches_and_normalisers_see_them_in_float32(two_clip_dataset):
    import h5py

    from npmp_studio.model.data import load_bc
    from npmp_studio.model.networks import Normaliser

    clips = ["cmu_007_08", "deepmimic_jog"]
    data = load_bc(two_clip_dataset, clips, 10, mirror=True)
    files = [h5py.File(two_clip_dataset / kind / f"{clip}.h5", "r") for kind in ("bc", "bc_mirrored") for clip in clips]
    for name, loaded in (("proprio", data.proprio), ("reference", data.reference), ("mean_action", data.target)):
        stored = np.concatenate([f[name][:] for f in files])
        assert loaded.numpy().dtype == stored.dtype  # float16 references stay float16 in memory
        np.testing.assert_array_equal(loaded.numpy(), stored)
    proprio, reference, target = data.batch(8, 10, np.random.default_rng(0))
    assert reference.dtype == proprio.dtype == target.dtype == torch.float32
    # The chunked float64 fit gives torch's whole-array mean and (unbiased) std.
    norm = Normaliser(data.reference.shape[1])
    norm.fit(data.reference, chunk=1000)
    whole = data.reference.double()
    std = whole.std(0)
    torch.testing.assert_close(norm.mean, whole.mean(0).float())
    torch.testing.assert_close(norm.std, torch.where(std > 1e-6, std, torch.ones_like(std)).float())


# --- DAgger: the model's own runs, labelled by the expert ---------------------------------------


def test_dagger_rows_are_the_models_one_shot_run_labelled_by_the_expert(tmp_path):
    from conftest import require_data
    from npmp_studio.analysis.expert_rollout import find_expert
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_MODEL, DEFAULT_REFERENCES
    from npmp_studio.model.dagger import DaggerConfig, dagger_rollouts
    from npmp_studio.model.imitation import encode_features, encode_reference, imitate, make_env, reference_on_itself
    from npmp_studio.model.train import load_model

    require_data()
    model, _, _ = load_model(DEFAULT_MODEL)
    clip = "deepmimic_run"  # 21 steps: its gains are fitted along the shipped nominal in seconds
    reference = ClipLibrary(DEFAULT_REFERENCES).load(clip)
    expert, _ = find_expert(clip, work_dir=tmp_path, nominal_dir=DEFAULT_EXPERTS_SUMMARY.parent / "experts")
    rows = dagger_rollouts(model, reference, expert, DaggerConfig(rollouts=2, noise_std=0.0, random_start_fraction=0.5))
    env = make_env(reference)
    latents = encode_reference(model, env)
    np.testing.assert_allclose(encode_features(model, reference_on_itself(env)), latents, atol=1e-6)
    # Episode 0, without noise, is the one-shot imitation itself; episode 1 starts mid-clip.
    run = imitate(model, env, latents)
    length = rows.episode_length[0]
    assert rows.episode_start_step.tolist()[0] == 0 and rows.episode_start_step[1] > 0
    assert length == len(run.rewards)
    np.testing.assert_allclose(rows.reward[:length], run.rewards, atol=1e-5)
    # Each row: the encoder's input of the reference on itself, and the expert's action at the state.
    features = reference_on_itself(env)
    np.testing.assert_allclose(rows.reference, features[rows.time_step], atol=1e-6)
    t = 5
    nq, nv = env.model.nq, env.model.nv
    env.reset(0)
    env.data.qpos[:], env.data.qvel[:], env.data.act[:] = rows.state[t, :nq], rows.state[t, nq : nq + nv], rows.state[t, nq + nv :]
    np.testing.assert_allclose(rows.mean_action[t], expert.policy.action(env.model, env.data, int(rows.time_step[t])), atol=1e-5)
    assert not np.allclose(rows.mean_action[:length], rows.action[:length])  # labels are the expert's, not the model's


def test_dagger_mix_one_runs_the_experts_law_and_mix_half_runs_between(tmp_path):
    """beta = 1: the runs execute the expert's feedback law (its labels), closed loop from where
    one-shot imitation starts; beta = 0.5: halfway between the expert and the model."""
    from conftest import require_data
    from npmp_studio.analysis.expert_rollout import find_expert
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.facade import DEFAULT_EXPERT_NOMINALS, DEFAULT_MODEL, DEFAULT_REFERENCES
    from npmp_studio.model.dagger import DaggerConfig, dagger_rollouts
    from npmp_studio.model.imitation import encode_features, make_env, reference_on_itself
    from npmp_studio.model.train import load_model

    require_data()
    model, _, _ = load_model(DEFAULT_MODEL)
    clip = "deepmimic_run"
    reference = ClipLibrary(DEFAULT_REFERENCES).load(clip)
    expert, _ = find_expert(clip, work_dir=tmp_path, nominal_dir=DEFAULT_EXPERT_NOMINALS)
    expert_run = dagger_rollouts(model, reference, expert, DaggerConfig(rollouts=1, noise_std=0.0, expert_mix=1.0, random_start_fraction=0.0))
    np.testing.assert_allclose(expert_run.action, np.clip(expert_run.mean_action, -1, 1), atol=1e-6)
    assert expert_run.episode_length[0] == len(expert_run.reward)
    half = dagger_rollouts(model, reference, expert, DaggerConfig(rollouts=1, noise_std=0.0, expert_mix=0.5, random_start_fraction=0.0))
    latents = torch.from_numpy(encode_features(model, reference_on_itself(make_env(reference))))
    t = 3
    decoded = model.decode(torch.from_numpy(half.proprio[t : t + 1].astype(np.float32)), latents[t : t + 1])[0].detach().numpy()
    np.testing.assert_allclose(half.action[t], np.clip(0.5 * half.mean_action[t] + 0.5 * decoded, -1, 1), atol=1e-5)


def test_training_reads_the_dagger_rows_beside_the_rollouts(tmp_path, two_clip_dataset):
    import shutil

    from npmp_studio.facade import DEFAULT_MODEL, DEFAULT_REFERENCES
    from npmp_studio.model.dagger import DaggerConfig, build_dagger
    from npmp_studio.model.data import data_hash, load_bc
    from npmp_studio.model.train import train

    dataset = tmp_path / "data"
    shutil.copytree(two_clip_dataset, dataset)
    clips = ["cmu_007_08", "deepmimic_jog"]
    config = TrainConfig(model=TINY, batch_size=8, sequence_length=10, steps=2, clips=tuple(clips), mirror=False, dagger=True)
    with pytest.raises(FileNotFoundError, match="npmp-studio dagger"):
        train(config, dataset, tmp_path / "run", progress=False)
    experts = two_clip_dataset.parent / "experts"
    assert build_dagger(DEFAULT_MODEL, DEFAULT_REFERENCES, experts, dataset, config=DaggerConfig(rollouts=2), progress=False) == clips
    stamps = [(dataset / "dagger" / f"{c}.h5").stat().st_mtime_ns for c in clips]
    build_dagger(DEFAULT_MODEL, DEFAULT_REFERENCES, experts, dataset, config=DaggerConfig(rollouts=2), progress=False)
    assert [(dataset / "dagger" / f"{c}.h5").stat().st_mtime_ns for c in clips] == stamps  # current: kept
    plain, both = load_bc(dataset, clips, 10), load_bc(dataset, clips, 10, dagger=True)
    assert len(both.proprio) > len(plain.proprio)
    # The DAgger rows follow the rollouts; with a fraction, that share of each batch is drawn from them.
    half = load_bc(dataset, clips, 10, dagger=True, dagger_fraction=0.5)
    starts = half.window_starts(64, np.random.default_rng(0))
    assert (starts >= len(plain.proprio)).sum() == 32 and set(starts) <= set(both.starts)
    share = (both.window_starts(4000, np.random.default_rng(0)) >= len(plain.proprio)).mean()
    assert abs(share - (both.starts >= len(plain.proprio)).mean()) < 0.05  # None: in proportion to the rows
    with pytest.raises(ValueError, match="dagger_fraction"):
        load_bc(dataset, clips, 10, dagger=True, dagger_fraction=1.0)
    assert data_hash(dataset, clips, "bc", dagger=True) != data_hash(dataset, clips, "bc")
    meta = train(config, dataset, tmp_path / "run", progress=False)
    # Going on from a model: its weights are the start; another shape is refused.
    from npmp_studio.model.train import load_model

    first, _, _ = load_model(tmp_path / "run" / "model.pt")
    zero = dataclasses.replace(config, steps=1, learning_rate=0.0)
    again = train(zero, dataset, tmp_path / "again", progress=False, init_from=tmp_path / "run" / "model.pt")
    assert again["init_from"]["steps"] == meta["steps"]
    continued, _, _ = load_model(tmp_path / "again" / "model.pt")
    for key, value in first.state_dict().items():
        torch.testing.assert_close(continued.state_dict()[key], value)  # lr 0: one step changes nothing
    with pytest.raises(ValueError, match="another shape"):
        train(dataclasses.replace(zero, model=dataclasses.replace(TINY, latent_size=TINY.latent_size + 1)), dataset,
              tmp_path / "other", progress=False, init_from=tmp_path / "run" / "model.pt")
    # A second iteration from the trained model, aggregated: the first model's rows kept as they
    # were, the new model's episodes after them; run again, the file is current and kept.
    import h5py

    path = dataset / "dagger" / "cmu_007_08.h5"
    with h5py.File(path, "r") as f:
        earlier = {k: f[k][:] for k in ("proprio", "mean_action", "episode_start", "episode_length")}
    second = tmp_path / "run" / "model.pt"
    build_dagger(second, DEFAULT_REFERENCES, experts, dataset, config=DaggerConfig(rollouts=2, seed=1), progress=False, aggregate=True)
    with h5py.File(path, "r") as f:
        rows, starts, lengths = len(earlier["proprio"]), f["episode_start"][:], f["episode_length"][:]
        assert len(starts) == len(earlier["episode_start"]) + 2 and starts[len(earlier["episode_start"])] == rows
        assert np.all(np.diff(starts) == lengths[:-1]) and starts[-1] + lengths[-1] == len(f["proprio"]) > rows
        np.testing.assert_array_equal(f["proprio"][:rows], earlier["proprio"])
        np.testing.assert_array_equal(f["mean_action"][:rows], earlier["mean_action"])
        assert json.loads(f.attrs["dagger_of"]) == [str(DEFAULT_MODEL), str(second)]
    stamp = path.stat().st_mtime_ns
    build_dagger(second, DEFAULT_REFERENCES, experts, dataset, config=DaggerConfig(rollouts=2, seed=1), progress=False, aggregate=True)
    assert path.stat().st_mtime_ns == stamp
    from npmp_studio.model.dagger import iteration_summary

    made = iteration_summary(dataset, clips, rollouts=2)
    newest, everything = 0, 0
    for c in clips:
        with h5py.File(dataset / "dagger" / f"{c}.h5", "r") as f:
            newest, everything = newest + int(f["episode_length"][-2:].sum()), everything + len(f["proprio"])
    assert made["runs"] == 4 and made["iterations"] == 2 and 0.0 <= made["fell"] <= 1.0
    assert made["states"] == newest and made["rows"] == everything > newest  # the second iteration's runs; all rows
    assert len(load_bc(dataset, clips, 10, dagger=True).proprio) > len(both.proprio)


def test_clip_encoder_input_feeds_the_encoder_what_one_shot_imitation_feeds_it(tmp_path, two_clip_dataset):
    import h5py

    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.facade import DEFAULT_REFERENCES
    from npmp_studio.model.data import clip_frame_features, load_bc
    from npmp_studio.model.imitation import make_env, reference_on_itself
    from npmp_studio.model.train import load_model, train

    clips = ["cmu_007_08", "deepmimic_jog"]
    features = clip_frame_features(DEFAULT_REFERENCES, clips)
    expected = reference_on_itself(make_env(ClipLibrary(DEFAULT_REFERENCES).load("cmu_007_08")))
    np.testing.assert_array_equal(features["cmu_007_08"], expected)
    logged, fed = load_bc(two_clip_dataset, clips, 10), load_bc(two_clip_dataset, clips, 10, clip_features=features)
    # The same rows, actions and windows; only the encoder's input differs, row by row the clip's own frame.
    torch.testing.assert_close(fed.proprio, logged.proprio, rtol=0, atol=0)
    torch.testing.assert_close(fed.target, logged.target, rtol=0, atol=0)
    np.testing.assert_array_equal(fed.starts, logged.starts)
    with h5py.File(two_clip_dataset / "bc" / "cmu_007_08.h5") as f:
        steps = f["time_step"][:]
    np.testing.assert_allclose(fed.reference[: len(steps)].numpy(), expected[steps], rtol=0, atol=0)
    rows_off_the_clip = (fed.reference[: len(steps)] - logged.reference[: len(steps)]).abs().amax(-1) > 1e-2
    assert rows_off_the_clip.float().mean() > 0.5  # the noisy rollouts leave the frames they track

    config = TrainConfig(model=TINY, batch_size=4, sequence_length=10, steps=2, clips=tuple(clips), mirror=False, encoder_input="clip")
    with pytest.raises(ValueError, match="library"):
        train(config, two_clip_dataset, tmp_path / "no_library", progress=False)
    with pytest.raises(ValueError, match="no clip"):
        clip_frame_features(DEFAULT_REFERENCES, ["not_a_clip"])
    with pytest.raises(ValueError, match="mirror"):
        load_bc(two_clip_dataset, clips, 10, mirror=True, clip_features=features)
    with pytest.raises(ValueError, match="encoder_input"):
        TrainConfig.from_dict({"encoder_input": "future"})
    meta = train(config, two_clip_dataset, tmp_path / "run", progress=False, library=DEFAULT_REFERENCES)
    plain = train(dataclasses.replace(config, encoder_input="rollout"), two_clip_dataset, tmp_path / "plain", progress=False)
    assert meta["data_hash"] != plain["data_hash"]  # the library's frames are part of what it was trained on
    assert load_model(tmp_path / "run" / "model.pt")[1].encoder_input == "clip"


def test_frozen_decoder_trains_the_encoder_alone(tmp_path, two_clip_dataset):
    from npmp_studio.model.train import load_model, train

    torch.set_num_threads(1)
    clips = ("cmu_007_08", "deepmimic_jog")
    base = TrainConfig(model=TINY, batch_size=4, sequence_length=10, learning_rate=1e-3, steps=3, clips=clips, mirror=False)
    train(base, two_clip_dataset, tmp_path / "start", progress=False)
    frozen = dataclasses.replace(base, frozen_decoder=True, steps=5)
    with pytest.raises(ValueError, match="init-from"):
        train(frozen, two_clip_dataset, tmp_path / "no_start", progress=False)
    train(frozen, two_clip_dataset, tmp_path / "frozen", progress=False, init_from=tmp_path / "start" / "model.pt")
    start, after = load_model(tmp_path / "start" / "model.pt")[0], load_model(tmp_path / "frozen" / "model.pt")[0]
    for name, value in start.state_dict().items():
        if name.startswith("decoder."):
            torch.testing.assert_close(after.state_dict()[name], value, rtol=0, atol=0)
    assert any(not torch.equal(after.state_dict()[n], v) for n, v in start.state_dict().items() if n.startswith("encoder."))


def test_a_wider_model_starts_from_a_narrower_ones_function(tmp_path, two_clip_dataset):
    from npmp_studio.model.train import load_model, train
    from npmp_studio.model.widen import can_widen, widen_npmp

    wide_config = dataclasses.replace(TINY, encoder_hidden=(96, 64), decoder_hidden=(128, 200, 256))
    assert can_widen(TINY, wide_config) and not can_widen(wide_config, TINY) and not can_widen(TINY, TINY)
    assert not can_widen(TINY, dataclasses.replace(wide_config, decoder_hidden=(128, 200)))
    torch.manual_seed(0)
    narrow, wide = NPMP(TINY, 20, 30, 56), NPMP(wide_config, 20, 30, 56)
    narrow.proprio_norm.mean.normal_()
    proprio, reference, z = torch.randn(16, 20), torch.randn(16, 3, 30), torch.randn(16, TINY.latent_size)
    widen_npmp(narrow, wide, noise=0.0)
    torch.testing.assert_close(wide.decode(proprio, z), narrow.decode(proprio, z), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(wide.posterior(reference, sample=False)[0], narrow.posterior(reference, sample=False)[0], rtol=1e-5, atol=1e-5)
    widen_npmp(narrow, wide)  # the default noise on the copies: the same function, nearly
    assert (wide.decode(proprio, z) - narrow.decode(proprio, z)).abs().max() < 1e-2
    copies = wide.decoder[2].weight[128:]
    assert not any(torch.equal(row, other) for row in copies for other in wide.decoder[2].weight[:128])  # copies made distinct
    # Through train: a wider run from a narrower model, learning rate 0, acts as that model.
    clips = ("cmu_007_08", "deepmimic_jog")
    base = TrainConfig(model=TINY, batch_size=4, sequence_length=10, learning_rate=1e-3, steps=3, clips=clips, mirror=False)
    train(base, two_clip_dataset, tmp_path / "narrow", progress=False)
    meta = train(dataclasses.replace(base, model=wide_config, learning_rate=0.0, steps=1), two_clip_dataset, tmp_path / "wide",
                 progress=False, init_from=tmp_path / "narrow" / "model.pt")
    assert meta["init_from"]["widened_from"]["decoder_hidden"] == [128, 128, 128]
    start, widened = load_model(tmp_path / "narrow" / "model.pt")[0], load_model(tmp_path / "wide" / "model.pt")[0]
    proprio = start.proprio_norm.mean + start.proprio_norm.std * torch.randn(16, start.sizes[0])
    assert (widened.decode(proprio, z) - start.decode(proprio, z)).abs().max() < 1e-2


def test_lfpc_weight_adds_the_lfpc_loss_to_bc(tmp_path, two_clip_dataset):
    from npmp_studio.model.train import train

    torch.set_num_threads(1)
    clips = ("cmu_007_08", "deepmimic_jog")
    plain = TrainConfig(model=TINY, batch_size=4, sequence_length=10, steps=4, clips=clips, mirror=False,
                        lfpc_subsequences=2, lfpc_perturbations=2)
    both = dataclasses.replace(plain, lfpc_weight=0.5)
    meta_plain = train(plain, two_clip_dataset, tmp_path / "plain", progress=False, log_every=1)
    meta_both = train(both, two_clip_dataset, tmp_path / "both", progress=False, log_every=1)
    history = json.loads(torch.load(tmp_path / "both" / "checkpoint.pt", weights_only=True)["history"])
    assert all(r["lfpc_mse"] > 0 for r in history) and "lfpc_mse" not in meta_plain["final_loss"]
    # The total is BC's negative beta-ELBO plus the weighted LFPC one.
    assert all(r["loss"] == pytest.approx(r["nll"] + 0.1 * r["kl"] + 0.5 * r["lfpc_loss"], abs=1e-3) for r in history)
    assert meta_both["data_hash"] != meta_plain["data_hash"]  # the LFPC copies are read, so hashed
    for bad in ({"lfpc_weight": -1.0}, {"lfpc_weight": 1.0, "objective": "lfpc"}, {"lfpc_weight": 1.0, "encoder_input": "clip"}):
        with pytest.raises(ValueError, match="lfpc_weight"):
            TrainConfig.from_dict(bad)


def test_drop_before_fall_keeps_windows_out_of_the_last_steps_of_falling_rollouts(tmp_path, two_clip_dataset):
    import shutil

    import h5py

    from npmp_studio.model.data import load_bc

    # A copy of the walk's rollouts in which every other episode is marked as a fall.
    dataset = tmp_path / "data"
    (dataset / "bc").mkdir(parents=True)
    shutil.copy(two_clip_dataset / "bc" / "cmu_007_08.h5", dataset / "bc" / "cmu_007_08.h5")
    with h5py.File(dataset / "bc" / "cmu_007_08.h5", "r+") as f:
        failed = np.arange(len(f["episode_failed"])) % 2 == 0
        f["episode_failed"][:] = failed
        begins, lengths = f["episode_start"][:], f["episode_length"][:]
    length, drop = 10, 4
    kept, every = load_bc(dataset, ["cmu_007_08"], length, drop_before_fall=drop), load_bc(dataset, ["cmu_007_08"], length)
    for begin, count, fell in zip(begins, lengths, failed):
        windows = [s for s in every.starts if begin <= s < begin + count]
        left = [s for s in kept.starts if begin <= s < begin + count]
        if fell:  # no window reaches into the last `drop` steps
            assert all(s + length <= begin + count - drop for s in left)
            assert len(left) == max(0, len(windows) - drop)
        else:
            assert left == windows
    assert len(kept.starts) < len(every.starts)
    with pytest.raises(ValueError, match="drop_before_fall"):
        TrainConfig.from_dict({"drop_before_fall": -1})

    # The same file as DAgger rows: drop_before_fall leaves them whole, dagger_drop_before_fall
    # trims their falling runs the same way (and leaves the rollouts whole).
    (dataset / "dagger").mkdir()
    shutil.copy(dataset / "bc" / "cmu_007_08.h5", dataset / "dagger" / "cmu_007_08.h5")
    rows = len(every.proprio)
    both = load_bc(dataset, ["cmu_007_08"], length, dagger=True)
    rollouts_trimmed = load_bc(dataset, ["cmu_007_08"], length, dagger=True, drop_before_fall=drop)
    dagger_trimmed = load_bc(dataset, ["cmu_007_08"], length, dagger=True, dagger_drop_before_fall=drop)
    as_sets = lambda data, lo, hi: sorted(int(s) - lo for s in data.starts if lo <= s < hi)
    assert as_sets(rollouts_trimmed, 0, rows) == as_sets(kept, 0, rows)
    assert as_sets(rollouts_trimmed, rows, 2 * rows) == as_sets(both, rows, 2 * rows)
    assert as_sets(dagger_trimmed, 0, rows) == as_sets(every, 0, rows)
    assert as_sets(dagger_trimmed, rows, 2 * rows) == as_sets(kept, 0, rows)
    with pytest.raises(ValueError, match="dagger_drop_before_fall"):
        TrainConfig.from_dict({"dagger_drop_before_fall": -1})
