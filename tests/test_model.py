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
