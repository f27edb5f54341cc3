"""Offline NPMP training (BC or LFPC) with atomic, resumable checkpoints.

A run folder holds ``checkpoint.pt`` (weights, optimiser, RNG states, step: resumable),
``model.pt`` (weights, config, normalisers, data hash: what evaluation and the app load),
``config.json`` and TensorBoard logs. Both ``.pt`` files load with
``torch.load(..., weights_only=True)``.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from npmp_studio.atomic import atomic_path
from npmp_studio.model.config import ModelConfig, TrainConfig, learning_rate_at
from npmp_studio.model.data import clip_frame_features, data_hash, dataset_clips, features_digest, load_bc, load_lfpc
from npmp_studio.model.networks import NPMP
from npmp_studio.model.widen import can_widen, widen_npmp


def atomic_torch_save(obj, path: Path) -> None:
    with atomic_path(path) as temp:
        torch.save(obj, temp)


def weights_digest(model: NPMP) -> str:
    """What identifies a trained model: a digest of its weights and input normalisers (its
    state dict), so two runs with the same data and steps still differ, and a copy of a
    model (a run's ``model.pt`` and its shipped copy, whose card differs) is the same one."""
    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        tensor = tensor.detach().cpu().contiguous()
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)};".encode())
        digest.update(tensor.numpy().tobytes())
    return "w" + digest.hexdigest()[:16]


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def model_payload(model: NPMP, config: TrainConfig, meta: dict) -> dict:
    """What ``model.pt`` holds: tensors and plain values only (``weights_only`` loadable)."""
    return {"format": "npmp_studio.model.v1", "config": config.to_json(), "sizes": list(model.sizes),
            "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()}, "meta": json.dumps(meta)}


def load_model(path: str | Path) -> tuple[NPMP, TrainConfig, dict]:
    """A trained NPMP (eval mode, CPU) from a ``model.pt`` or ``checkpoint.pt``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such model file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - torch raises several kinds for a bad file
        raise ValueError(f"{path}: not a model file ({error})") from error
    if not isinstance(payload, dict) or payload.get("format") != "npmp_studio.model.v1":
        raise ValueError(f"{path}: not an NPMP Studio model (format {payload.get('format') if isinstance(payload, dict) else None!r})")
    config = TrainConfig.from_dict(json.loads(payload["config"]))
    model = NPMP(config.model, *payload["sizes"])
    model.load_state_dict(payload["state_dict"])
    model.eval()
    return model, config, json.loads(payload["meta"])


def train(config: TrainConfig, dataset_dir: str | Path, run_dir: str | Path, *, progress: bool = True,
          log_every: int = 50, init_from: str | Path | None = None, library: str | Path | None = None) -> dict:
    """Train (or resume) a run; returns the final ``meta`` (steps, losses, time, data hash).

    ``init_from``: a ``model.pt`` whose weights (and input normalisation) a new run starts
    from, e.g. to go on training a shipped model on more data (DAgger); a resumed run ignores it.
    ``library``: the clips' references library, needed for ``encoder_input`` ``clip``."""
    run_dir, dataset_dir = Path(run_dir), Path(dataset_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    config_path, checkpoint_path = run_dir / "config.json", run_dir / "checkpoint.pt"
    if config_path.is_file() and checkpoint_path.is_file():
        # Through TrainConfig: a setting added since the run was saved reads as its default.
        saved, wanted = json.loads(TrainConfig.from_dict(json.loads(config_path.read_text())).to_json()), json.loads(config.to_json())
        saved.pop("steps", None), wanted.pop("steps", None)  # a run may be extended
        if saved != wanted:
            raise ValueError(f"{run_dir}: holds a run of another configuration; choose a new --run-dir")
    clips = list(config.clips) or dataset_clips(dataset_dir, "train")
    if not clips:
        raise ValueError(f"{dataset_dir}: no training clips with rollouts")
    length = config.sequence_length
    clip_features = None
    if config.encoder_input == "clip" and config.objective == "bc":
        if library is None:
            raise ValueError("encoder_input 'clip' needs the clips' references library (train --library)")
        clip_features = clip_frame_features(library, clips)
    data = load_lfpc(dataset_dir, clips, length) if config.objective == "lfpc" else load_bc(
        dataset_dir, clips, length, config.mirror, config.dagger, config.dagger_fraction, config.balance_clips, clip_features,
        config.drop_before_fall, config.dagger_drop_before_fall)
    with_lfpc = config.objective == "bc" and config.lfpc_weight > 0
    lfpc_data = load_lfpc(dataset_dir, clips, length) if with_lfpc else None
    digest = data_hash(dataset_dir, clips, config.objective, config.mirror, config.dagger, with_lfpc)
    if clip_features is not None:  # the encoder's inputs come from the library: part of the data
        digest = hashlib.sha1((digest + features_digest(clip_features)).encode()).hexdigest()
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    if config.objective == "lfpc":
        sample_p, sample_r = torch.cat([p.flatten(0, 1) for p in data.proprio]), torch.cat([r.flatten(0, 1) for r in data.reference])
    else:
        sample_p, sample_r = data.proprio, data.reference
    model = NPMP(config.model, sample_p.shape[-1], sample_r.shape[-1], 56)
    model.proprio_norm.fit(sample_p)
    model.reference_norm.fit(sample_r)
    device = _device(config.device)
    model.to(device)
    if config.frozen_decoder:
        if init_from is None and not checkpoint_path.is_file():
            raise ValueError("frozen_decoder keeps the decoder of --init-from: give the model whose decoder to keep")
        model.decoder.requires_grad_(False)
    optimiser = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=config.learning_rate)
    step, elapsed, history = 0, 0.0, []
    if checkpoint_path.is_file():
        state = torch.load(checkpoint_path, map_location=device, weights_only=True)
        if state["data_hash"] != digest:
            raise ValueError(f"{run_dir}: checkpoint was trained on other data (hash {state['data_hash'][:12]} vs {digest[:12]})")
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        step, elapsed, history = int(state["step"]), float(state["elapsed_s"]), json.loads(state["history"])
        torch.set_rng_state(state["torch_rng"])
        rng.bit_generator.state = json.loads(state["numpy_rng"])
    elif init_from is not None:
        start, _, start_meta = load_model(init_from)
        widened = start.sizes == model.sizes and can_widen(start.config, model.config)
        if not widened and (start.sizes != model.sizes or start.config != model.config):
            raise ValueError(f"{init_from}: a model of another shape ({start.config}, sizes {start.sizes}) "
                             f"than this run's ({model.config}, sizes {model.sizes}), and not a narrower one of the same depths")
        if widened:  # the wider run starts from the narrower model's function (model.widen)
            widen_npmp(start, model, seed=config.seed)
        else:
            model.load_state_dict(start.state_dict())
        init_note = {"path": str(init_from), "steps": start_meta.get("steps"), "data_hash": start_meta.get("data_hash"),
                     **({"widened_from": {"encoder_hidden": list(start.config.encoder_hidden),
                                          "decoder_hidden": list(start.config.decoder_hidden)}} if widened else {})}
        (run_dir / "init_from.json").write_text(json.dumps(init_note, indent=1))
    config_path.write_text(json.dumps(json.loads(config.to_json()), indent=1))
    try:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run_dir / "tensorboard"), purge_step=step)
    except ImportError:
        writer = None
    meta = {}

    def save() -> None:
        nonlocal meta
        init_path = run_dir / "init_from.json"
        meta = {"steps": step, "train_time_s": round(elapsed, 1), "data_hash": digest, "clips": clips, "seed": config.seed,
                **({"init_from": json.loads(init_path.read_text())} if init_path.is_file() else {}),
                "hardware": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {device.type}",
                "torch": torch.__version__, "final_loss": history[-1] if history else None}
        atomic_torch_save({"model": model.state_dict(), "optimiser": optimiser.state_dict(), "step": step, "elapsed_s": elapsed,
                           "history": json.dumps(history), "torch_rng": torch.get_rng_state(),
                           "numpy_rng": json.dumps(rng.bit_generator.state), "data_hash": digest}, checkpoint_path)
        atomic_torch_save(model_payload(model, config, meta), run_dir / "model.pt")

    bar = tqdm(total=config.steps, initial=step, desc=f"train {config.objective}", unit="step", disable=not progress)
    model.train()
    while step < config.steps:
        started = time.perf_counter()
        if config.objective == "lfpc":
            batch = data.batch(config.lfpc_subsequences, config.lfpc_perturbations, length, rng)
        else:
            batch = data.batch(config.batch_size, length, rng)
        for group in optimiser.param_groups:
            group["lr"] = learning_rate_at(config, step)
        proprio, reference, target = (x.to(device) for x in batch)
        loss, parts = model.loss(proprio, reference, target, config.beta)
        if lfpc_data is not None:
            extra = lfpc_data.batch(config.lfpc_subsequences, config.lfpc_perturbations, length, rng)
            lfpc_loss, lfpc_parts = model.loss(*(x.to(device) for x in extra), config.beta)
            loss = loss + config.lfpc_weight * lfpc_loss
            parts["lfpc_mse"], parts["lfpc_loss"] = lfpc_parts["mse"], lfpc_loss.item()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        step += 1
        elapsed += time.perf_counter() - started
        bar.update(1)
        if step % log_every == 0 or step == config.steps:
            record = {"step": step, "loss": round(loss.item(), 4), **{k: round(v, 5) for k, v in parts.items()},
                      "learning_rate": optimiser.param_groups[0]["lr"]}
            history.append(record)
            bar.set_postfix(loss=f"{record['loss']:.2f}", mse=f"{parts['mse']:.4f}", kl=f"{parts['kl']:.2f}")
            if writer is not None:
                for key, value in record.items():
                    if key != "step":
                        writer.add_scalar(f"train/{key}", value, step)
        if step % config.checkpoint_every == 0 or step == config.steps:
            save()
    bar.close()
    if writer is not None:
        writer.close()
    if not meta:
        save()
    return meta


__all__ = ["ModelConfig", "TrainConfig", "load_model", "train"]
