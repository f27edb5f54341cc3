"""The NPMP networks: encoder q(z_t | z_{t-1}, x_t), AR(1) prior, decoder pi(a_t | s_t, z_t)."""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from npmp_studio.model.config import ModelConfig


def mlp(inputs: int, hidden: tuple[int, ...], outputs: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(inputs, width), nn.ELU()]
        inputs = width
    layers.append(nn.Linear(inputs, outputs))
    return nn.Sequential(*layers)


class Normaliser(nn.Module):
    """Fixed per-feature standardisation from the training data, saved with the model."""

    def __init__(self, size: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))

    def fit(self, samples: torch.Tensor, chunk: int = 1 << 16) -> None:
        # In float64 over chunks of rows: the whole-array temporaries of torch's std (as large as
        # the training data, millions of rows) would not fit beside it, and float16 data (the
        # stored reference features) would lose precision summed in its own type.
        count = len(samples)
        total = sum(part.double().sum(0) for part in samples.split(chunk))
        mean = total / count
        squares = sum(((part.double() - mean) ** 2).sum(0) for part in samples.split(chunk))
        std = (squares / max(count - 1, 1)).sqrt()
        self.mean.copy_(mean)
        # Constant features (e.g. touch sensors never fired) keep unit scale, not a division by 0.
        self.std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


def gaussian_kl(mean_q, std_q, mean_p, std_p) -> torch.Tensor:
    """KL(N(mean_q, std_q^2) || N(mean_p, std_p^2)), summed over the last axis."""
    return (torch.log(std_p / std_q) + (std_q**2 + (mean_q - mean_p) ** 2) / (2 * std_p**2) - 0.5).sum(-1)


class NPMP(nn.Module):
    def __init__(self, config: ModelConfig, proprio_size: int, reference_size: int, action_size: int):
        super().__init__()
        self.config = config
        self.sizes = (proprio_size, reference_size, action_size)
        self.proprio_norm = Normaliser(proprio_size)
        self.reference_norm = Normaliser(reference_size)
        self.encoder = mlp(reference_size + config.latent_size, config.encoder_hidden, 2 * config.latent_size)
        self.decoder = mlp(proprio_size + config.latent_size, config.decoder_hidden, action_size)

    # -- prior ------------------------------------------------------------------------------
    @property
    def prior_std(self) -> float:
        return math.sqrt(1.0 - self.config.alpha**2)

    def prior_step(self, z_prev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std of p(z_t | z_{t-1})."""
        return self.config.alpha * z_prev, torch.full_like(z_prev, self.prior_std)

    def sample_prior(self, steps: int, batch: int = 1, generator: torch.Generator | None = None) -> torch.Tensor:
        """(batch, steps, latent) from the stationary AR(1) process (z_0 ~ N(0, I))."""
        z = torch.randn(batch, self.config.latent_size, generator=generator)
        out = [z]
        for _ in range(steps - 1):
            z = self.config.alpha * z + self.prior_std * torch.randn(batch, self.config.latent_size, generator=generator)
            out.append(z)
        return torch.stack(out, 1)

    # -- encoder / decoder ------------------------------------------------------------------------
    def encode_step(self, reference: torch.Tensor, z_prev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std of q(z_t | z_{t-1}, x_t); ``reference`` raw (unnormalised)."""
        out = self.encoder(torch.cat([self.reference_norm(reference), z_prev], -1))
        mean, raw_std = out.chunk(2, -1)
        return mean, F.softplus(raw_std) + 1e-4

    def decode(self, proprio: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """The action mean of pi(a_t | s_t, z_t)."""
        return self.decoder(torch.cat([self.proprio_norm(proprio), z], -1))

    def posterior(self, reference: torch.Tensor, sample: bool = True):
        """Run the encoder along ``reference (B, T, R)`` from z_{-1} = 0.

        Returns z (B, T, L) (samples by reparameterisation, or the means) and the KL of each step
        against the prior (B, T): p(z_0) = N(0, I), the AR(1) step after."""
        batch, steps, _ = reference.shape
        z_prev = reference.new_zeros(batch, self.config.latent_size)
        zs, kls = [], []
        for t in range(steps):
            mean, std = self.encode_step(reference[:, t], z_prev)
            if t == 0:
                prior_mean, prior_std = torch.zeros_like(mean), torch.ones_like(std)
            else:
                prior_mean, prior_std = self.prior_step(z_prev)
            kls.append(gaussian_kl(mean, std, prior_mean, prior_std))
            z = mean + std * torch.randn_like(std) if sample else mean
            zs.append(z)
            z_prev = z
        return torch.stack(zs, 1), torch.stack(kls, 1)

    def loss(self, proprio: torch.Tensor, reference: torch.Tensor, target: torch.Tensor, beta: float):
        """Negative beta-ELBO per step (paper eq. 3) and its parts, averaged over the batch."""
        z, kl = self.posterior(reference)
        action = self.decode(proprio, z)
        sigma = self.config.action_std
        nll = (((target - action) ** 2) / (2 * sigma**2)).sum(-1) + target.shape[-1] * math.log(sigma * math.sqrt(2 * math.pi))
        total = (nll + beta * kl).mean()
        return total, {"nll": nll.mean().item(), "kl": kl.mean().item(), "mse": ((target - action) ** 2).mean().item()}
