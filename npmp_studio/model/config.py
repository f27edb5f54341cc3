"""Model and training configuration. Defaults are the paper's (Sec. 2.2, appendix B); the
``cpu`` preset is the batch and width measured to train in hours on two cores."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Literal


@dataclass(frozen=True)
class ModelConfig:
    latent_size: int = 60
    alpha: float = 0.95
    """AR(1) prior z_t = alpha z_{t-1} + sqrt(1 - alpha^2) eps."""
    encoder_hidden: tuple[int, ...] = (1024, 1024)
    decoder_hidden: tuple[int, ...] = (1024, 1024, 1024)
    action_std: float = 0.1
    """The decoder's fixed Gaussian std on actions in [-1, 1]."""


@dataclass(frozen=True)
class TrainConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    objective: Literal["bc", "lfpc"] = "bc"
    beta: float = 0.1
    """Weight of the KL term of the ELBO (paper eq. 3)."""
    learning_rate: float = 1e-4
    final_learning_rate: float | None = None
    """Decay the learning rate along a half cosine from ``learning_rate`` at the run's first
    step to this at its last (``steps``); None: constant. Annealing at the end of a run is what
    lowers the loss most per step once a constant rate has stopped making headway."""
    batch_size: int = 512
    """BC: subsequences per minibatch."""
    sequence_length: int = 30
    lfpc_subsequences: int = 32
    lfpc_perturbations: int = 5
    steps: int = 100_000
    checkpoint_every: int = 500
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    clips: tuple[str, ...] = ()
    """Train on these clips only (default: every clip of the dataset's training split)."""
    mirror: bool = True
    """Also train on the left/right mirrored rollouts (``bc_mirrored/`` of the dataset, written by
    ``npmp-studio rollouts``), as the paper does. BC only: the LFPC copies are not mirrored."""
    dagger: bool = False
    """Also train on a model's own one-shot runs labelled by the experts (``dagger/`` of the
    dataset, written by ``npmp-studio dagger``). BC only."""
    balance_clips: bool = False
    """Draw each subsequence from a clip chosen uniformly (then a window in it), not uniformly
    over all windows: a clip whose expert falls often has short rollouts and so fewer windows."""
    dagger_fraction: float | None = None
    """With ``dagger``: the share of each batch's subsequences drawn from the DAgger rows
    (DAgger's usual even mix is 0.5); None: in proportion to their rows (~12% for 20 runs a
    clip beside 100 rollouts)."""

    encoder_input: Literal["rollout", "clip"] = "rollout"
    """What the encoder is trained on for the BC rollouts' steps: ``rollout``, the reference
    features relative to the rollout's own body (what the datasets log); ``clip``, those of the
    clip's frame placed on itself at the same clip step, which is exactly what one-shot
    imitation feeds the encoder (``model.imitation.reference_on_itself``). With ``clip`` the
    latents the decoder is trained under are the ones it runs under, and the feedback that
    returns a perturbed body to the clip has to come from the proprioception, as the experts'
    does. DAgger rows are logged this way already."""

    frozen_decoder: bool = False
    """Train the encoder alone, the decoder's weights fixed (e.g. those of ``--init-from``): with
    DAgger rows, the encoder learns the latents under which the decoder, as it is, acts as the
    experts would at the states it reaches itself (what latent optimisation does per clip,
    issue 5, amortised), and whatever uses the decoder (the high-level policies) stays valid."""

    lfpc_weight: float = 0.0
    """With ``objective`` bc: add this times the LFPC loss (eq. 9, ``lfpc_subsequences`` x
    ``lfpc_perturbations`` windows of the experts' perturbed nominals, targets a*_t + J_t ds) to
    every step's BC loss: labels at states beside the rollouts', from the experts' own feedback
    law. 0: BC alone."""

    drop_before_fall: int = 0
    """Leave out the last this many steps of every expert rollout that ended in a fall (BC and
    mirrored rows, not DAgger's): there the expert's own labels did not keep the walker up, and
    the student imitates them on the states it reaches before it falls too (docs/RESULTS.md: the
    student's one-shot length follows its expert's fall rate). 0: every logged step."""

    dagger_drop_before_fall: int = 0
    """The same for the DAgger runs (with ``dagger``): leave out the last this many steps of every
    run that ended in a fall. Their labels are the expert's law at states it cannot save either:
    handed the body 0.6 s before a one-shot run's termination, the law falls too (docs/RESULTS.md,
    "Where the one-shot runs leave the experts' reach"). 0: every logged step."""

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @staticmethod
    def from_dict(data: dict) -> "TrainConfig":
        model = ModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.get("model", {}).items()})
        known = {f.name for f in fields(TrainConfig)} - {"model"}
        unknown = set(data) - known - {"model"}
        if unknown:
            raise ValueError(f"unknown training settings {sorted(unknown)}")
        rest = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items() if k != "model"}
        config = TrainConfig(model=model, **rest)
        if config.encoder_input not in ("rollout", "clip"):
            raise ValueError(f"encoder_input must be 'rollout' or 'clip', got {config.encoder_input!r}")
        if config.lfpc_weight < 0 or (config.lfpc_weight > 0 and config.objective != "bc"):
            raise ValueError(f"lfpc_weight must be >= 0 and is for objective 'bc' (got {config.lfpc_weight} with {config.objective!r})")
        if config.lfpc_weight > 0 and config.encoder_input == "clip":
            raise ValueError("lfpc_weight does not combine with encoder_input 'clip' (the LFPC copies carry their own features)")
        if config.drop_before_fall < 0:
            raise ValueError(f"drop_before_fall must be >= 0, got {config.drop_before_fall}")
        if config.dagger_drop_before_fall < 0:
            raise ValueError(f"dagger_drop_before_fall must be >= 0, got {config.dagger_drop_before_fall}")
        if config.final_learning_rate is not None and not 0 < config.final_learning_rate <= config.learning_rate:
            raise ValueError(f"final_learning_rate must be in (0, learning_rate = {config.learning_rate}], got {config.final_learning_rate}")
        return config

    @staticmethod
    def load(path: str | Path) -> "TrainConfig":
        path = Path(path)
        try:
            return TrainConfig.from_dict(json.loads(path.read_text()))
        except (json.JSONDecodeError, TypeError, ValueError) as error:
            raise ValueError(f"{path}: not a training configuration ({error})") from error


def learning_rate_at(config: TrainConfig, step: int) -> float:
    """The rate of gradient step ``step`` (0-based) of a run; a function of the step alone, so a
    resumed run follows the same schedule. Extending a run (more ``steps``) stretches it."""
    if config.final_learning_rate is None or config.steps <= 1:
        return config.learning_rate
    progress = min(step, config.steps - 1) / (config.steps - 1)
    return config.final_learning_rate + 0.5 * (config.learning_rate - config.final_learning_rate) * (1 + math.cos(math.pi * progress))


CPU_PRESET = TrainConfig(model=ModelConfig(encoder_hidden=(512, 512), decoder_hidden=(512, 512, 512)), batch_size=64, learning_rate=3e-4)
"""Measured on 2 cores (shared compute notes): 64 x 30 subsequences at width 512 take ~0.15 s a
step against 2.3 s for the paper's 512 x 30 at width 1024; a higher learning rate for the smaller
batch."""


def preset(name: str) -> TrainConfig:
    presets = {"paper": TrainConfig(), "cpu": CPU_PRESET}
    if name not in presets:
        raise ValueError(f"unknown preset {name!r}; choose from {sorted(presets)}")
    return presets[name]


__all__ = ["CPU_PRESET", "ModelConfig", "TrainConfig", "preset", "replace"]
