"""Start a wider NPMP from a trained narrower one (Net2WiderNet, Chen et al. 2016).

A run whose hidden layers are wider than its ``--init-from`` model's (same depths, latent size
and prior) starts from the narrower model's function instead of from scratch: each added unit
copies the incoming weights of a unit drawn from the old ones, and every unit's outgoing
weights are divided by how many copies of it there now are, so the wider network computes the
same outputs (ELU acts unit by unit). The copies' incoming weights get a little noise: without
it a unit and its copy receive the same gradients and stay one unit.
"""

from __future__ import annotations

import torch
from torch import nn

from npmp_studio.model.config import ModelConfig


def can_widen(narrow: ModelConfig, wide: ModelConfig) -> bool:
    """Whether ``wide`` differs from ``narrow`` only by hidden layers at least as wide."""
    same_depths = len(narrow.encoder_hidden) == len(wide.encoder_hidden) and len(narrow.decoder_hidden) == len(wide.decoder_hidden)
    if not same_depths or (narrow.latent_size, narrow.alpha, narrow.action_std) != (wide.latent_size, wide.alpha, wide.action_std):
        return False
    pairs = list(zip(narrow.encoder_hidden, wide.encoder_hidden)) + list(zip(narrow.decoder_hidden, wide.decoder_hidden))
    return all(w >= n for n, w in pairs) and any(w > n for n, w in pairs)


@torch.no_grad()
def widen_mlp(narrow: nn.Sequential, wide: nn.Sequential, generator: torch.Generator, noise: float = 1e-3) -> None:
    """Write into ``wide`` (the same layer count, hidden layers at least as wide) the weights
    that make it compute ``narrow``'s function, up to ``noise`` (relative to each layer's weight
    spread) on the added units' incoming weights."""
    narrow_linear = [m for m in narrow if isinstance(m, nn.Linear)]
    wide_linear = [m for m in wide if isinstance(m, nn.Linear)]
    if len(narrow_linear) != len(wide_linear):
        raise ValueError(f"cannot widen an MLP of {len(narrow_linear)} layers into one of {len(wide_linear)}")
    # source[i]: for each unit of the wide layer's input, the narrow unit it copies.
    source = torch.arange(narrow_linear[0].in_features)
    for index, (old, new) in enumerate(zip(narrow_linear, wide_linear)):
        last = index == len(narrow_linear) - 1
        if new.in_features != len(source) or (last and new.out_features != old.out_features):
            raise ValueError(f"layer {index}: shapes {tuple(old.weight.shape)} -> {tuple(new.weight.shape)} do not widen")
        counts = torch.bincount(source, minlength=old.in_features).to(old.weight.dtype)
        incoming = old.weight[:, source] / counts[source]  # each copy carries its share of the unit
        if last:
            out_source = torch.arange(old.out_features)
        else:
            extra = torch.randint(old.out_features, (new.out_features - old.out_features,), generator=generator)
            out_source = torch.cat([torch.arange(old.out_features), extra])
        weight, bias = incoming[out_source].clone(), old.bias[out_source].clone()
        if not last and noise > 0 and len(out_source) > old.out_features:
            added = slice(old.out_features, None)
            scale = noise * float(old.weight.std())
            weight[added] += scale * torch.randn(weight[added].shape, generator=generator)
        new.weight.copy_(weight)
        new.bias.copy_(bias)
        source = out_source


def widen_npmp(narrow: nn.Module, wide: nn.Module, seed: int = 0, noise: float = 1e-3) -> None:
    """Copy ``narrow``'s normalisers into ``wide`` and widen its encoder and decoder."""
    generator = torch.Generator().manual_seed(seed)
    wide.proprio_norm.load_state_dict(narrow.proprio_norm.state_dict())
    wide.reference_norm.load_state_dict(narrow.reference_norm.state_dict())
    widen_mlp(narrow.encoder, wide.encoder, generator, noise)
    widen_mlp(narrow.decoder, wide.decoder, generator, noise)
