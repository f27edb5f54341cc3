"""Training data in memory: the BC rollouts and the LFPC copies of every chosen clip, and
minibatches of subsequences drawn from them."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch

from npmp_studio.datasets.stage import FORMAT_BC, FORMAT_LFPC


def _open(path: Path, fmt: str) -> h5py.File:
    try:
        f = h5py.File(path, "r")
    except OSError as error:
        raise ValueError(f"{path}: not a readable HDF5 dataset file ({error})") from error
    if f.attrs.get("format") != fmt:
        f.close()
        raise ValueError(f"{path}: format {f.attrs.get('format')!r}, expected {fmt!r}")
    return f


def dataset_clips(dataset_dir: str | Path, split: str | None = "train") -> list[str]:
    """Clips with BC data under ``dataset_dir`` (of ``split``, or every clip for None)."""
    names = []
    for path in sorted((Path(dataset_dir) / "bc").glob("*.h5")):
        with _open(path, FORMAT_BC) as f:
            if split is None or f.attrs["split"] == split:
                names.append(path.stem)
    return names


def data_kinds(objective: str, mirror: bool, dagger: bool = False, lfpc: bool = False) -> tuple[str, ...]:
    """The dataset folders a run reads (``lfpc``: BC with the LFPC copies beside, ``lfpc_weight``)."""
    if objective == "lfpc":
        return ("bc", "lfpc")
    return ("bc",) + (("bc_mirrored",) if mirror else ()) + (("dagger",) if dagger else ()) + (("lfpc",) if lfpc else ())


def data_hash(dataset_dir: str | Path, clips: list[str], objective: str, mirror: bool = False, dagger: bool = False,
              lfpc: bool = False) -> str:
    """SHA-1 over the bytes of every file the run reads (which clips, rollouts and experts)."""
    digest = hashlib.sha1(objective.encode())
    for clip in clips:
        for kind in data_kinds(objective, mirror, dagger, lfpc):
            path = Path(dataset_dir) / kind / f"{clip}.h5"
            digest.update(f"{kind}/{clip}".encode())
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 22), b""):
                    digest.update(block)
    return digest.hexdigest()


def clip_frame_features(library_path: str | Path, clips: list[str]) -> dict[str, np.ndarray]:
    """Per clip, (last_step, R) the reference features of its frames placed on themselves:
    what one-shot imitation's encoder sees at each clip step (``TrainConfig.encoder_input``)."""
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.model.imitation import make_env, reference_on_itself

    if not Path(library_path).is_file():
        raise FileNotFoundError(f"{library_path}: no such clip library (encoder_input 'clip' needs the clips' references)")
    library = ClipLibrary(library_path)
    missing = sorted(set(clips) - set(library.names()))
    if missing:
        raise ValueError(f"{library_path}: has no clip {missing[:5]} of the training data (encoder_input 'clip')")
    return {clip: reference_on_itself(make_env(library.load(clip))) for clip in clips}


def features_digest(features: dict[str, np.ndarray]) -> str:
    digest = hashlib.sha1()
    for clip in sorted(features):
        digest.update(clip.encode())
        digest.update(np.ascontiguousarray(features[clip], dtype=np.float32).tobytes())
    return digest.hexdigest()


@dataclass
class BCData:
    proprio: torch.Tensor
    reference: torch.Tensor
    target: torch.Tensor
    starts: np.ndarray
    """Indices where a subsequence of the configured length may start."""
    dagger_starts: np.ndarray | None = None
    """The starts that lie in DAgger rows (a part of ``starts``)."""
    other_starts: np.ndarray | None = None
    """The rest of ``starts`` (the experts' rollouts)."""
    dagger_fraction: float | None = None
    """Share of each batch drawn from ``dagger_starts``; None: uniform over ``starts``."""
    clip_starts: list[np.ndarray] | None = None
    """Per clip, its starts: given, a window's clip is drawn uniformly first (``balance_clips``)."""

    def batch(self, size: int, length: int, rng: np.random.Generator):
        first = self.window_starts(size, rng)
        index = torch.as_tensor(first[:, None] + np.arange(length)[None, :])
        return self.proprio[index], self.reference[index].float(), self.target[index]

    def window_starts(self, size: int, rng: np.random.Generator) -> np.ndarray:
        """The first rows of ``size`` subsequences."""
        if self.clip_starts is not None:
            clips = rng.integers(0, len(self.clip_starts), size)
            return np.array([self.clip_starts[c][rng.integers(0, len(self.clip_starts[c]))] for c in clips])
        if self.dagger_fraction is None or self.dagger_starts is None or self.other_starts is None:
            return self.starts[rng.integers(0, len(self.starts), size)]
        from_dagger = int(round(size * self.dagger_fraction))
        return np.concatenate([self.dagger_starts[rng.integers(0, len(self.dagger_starts), from_dagger)],
                               self.other_starts[rng.integers(0, len(self.other_starts), size - from_dagger)]])


def _count_rows(paths: list[Path]) -> tuple[int, bool]:
    """Rows in all of ``paths`` (each checked to exist and be a BC file first), and whether
    every file stores its reference features as float16."""
    rows, half = 0, True
    for path in paths:
        clip = path.stem
        if not path.is_file():
            if path.parent.name == "dagger":
                raise FileNotFoundError(f"{path}: no DAgger data for clip {clip!r} (run `npmp-studio dagger` first, "
                                        "or set \"dagger\": false in the training config)")
            hint = " or set \"mirror\": false in the training config" if path.parent.name == "bc_mirrored" else ""
            raise FileNotFoundError(f"{path}: no rollouts for clip {clip!r} (run `npmp-studio rollouts` first{hint})")
        with _open(path, FORMAT_BC) as f:
            rows += len(f["proprio"])
            half = half and f["reference"].dtype == np.float16
    return rows, half


def load_bc(dataset_dir: str | Path, clips: list[str], length: int, mirror: bool = False, dagger: bool = False,
            dagger_fraction: float | None = None, balance_clips: bool = False,
            clip_features: dict[str, np.ndarray] | None = None, drop_before_fall: int = 0,
            dagger_drop_before_fall: int = 0) -> BCData:
    """The rollouts of ``clips`` (and, with ``mirror``, their mirrored copies; with ``dagger``,
    the model's own runs labelled by the experts, :mod:`npmp_studio.model.dagger`, a share
    ``dagger_fraction`` of each batch if given; ``balance_clips``: windows drawn clip by clip).
    ``clip_features`` (:func:`clip_frame_features`): the encoder's input of every rollout step is
    its clip's frame on itself at the step's clip step, not the logged features.
    ``drop_before_fall``: no window reaches into the last this many steps of an expert rollout
    that ended in a fall (``episode_failed``); ``dagger_drop_before_fall``: the same for the
    DAgger runs."""
    if balance_clips and dagger_fraction is not None:
        raise ValueError("balance_clips and dagger_fraction do not combine (both choose where a window comes from)")
    paths = [Path(dataset_dir) / kind / f"{clip}.h5" for kind in data_kinds("bc", mirror, dagger) for clip in clips]
    rows, stored_half = _count_rows(paths)
    # One array per field, filled file by file: concatenating per-file copies needed twice the
    # memory at the end, which the aggregated DAgger rows (over a million) no longer leave free.
    with _open(paths[0], FORMAT_BC) as f:
        widths = {name: f[name].shape[1] for name in ("proprio", "reference", "mean_action")}
    if clip_features is not None:
        widths["reference"] = next(iter(clip_features.values())).shape[1]
    # The reference features (most of the bytes) stay in the type they were stored in when that
    # is float16: a batch converts its rows to float32, the same values as converting them all.
    reference_type = np.float16 if clip_features is None and stored_half else np.float32
    proprio = np.empty((rows, widths["proprio"]), np.float32)
    reference = np.empty((rows, widths["reference"]), reference_type)
    target = np.empty((rows, widths["mean_action"]), np.float32)
    starts, offset = [], 0
    by_clip: dict[str, list[np.ndarray]] = {}
    dagger_starts, other_starts = [], []
    for path in paths:
        clip = path.stem
        with _open(path, FORMAT_BC) as f:
            end = offset + len(f["proprio"])
            proprio[offset:end] = f["proprio"][:]
            if clip_features is not None and path.parent.name == "bc":
                table, steps = clip_features[clip], f["time_step"][:]
                if len(steps) and steps.max() >= len(table):
                    raise ValueError(f"{path}: clip step {int(steps.max())} beyond the clip's {len(table)} frames in the library")
                reference[offset:end] = table[steps]
            elif clip_features is not None and path.parent.name == "bc_mirrored":
                raise ValueError("encoder_input 'clip' does not combine with mirror (the mirrored clips are not in the library)")
            else:
                reference[offset:end] = f["reference"][:]
            target[offset:end] = f["mean_action"][:]
            drop = dagger_drop_before_fall if path.parent.name == "dagger" else drop_before_fall
            failed = f["episode_failed"][:] if drop else None
            for episode, (start, count) in enumerate(zip(f["episode_start"][:], f["episode_length"][:])):
                if failed is not None and failed[episode]:
                    count -= drop
                if count >= length:
                    starts.append(offset + start + np.arange(count - length + 1))
                    (dagger_starts if path.parent.name == "dagger" else other_starts).append(starts[-1])
                    by_clip.setdefault(clip, []).append(starts[-1])
            offset = end
    if not starts:
        raise ValueError(f"{dataset_dir}: no episode of {length} steps in clips {clips}")
    if dagger_fraction is not None and not 0.0 <= dagger_fraction < 1.0:
        raise ValueError(f"dagger_fraction must be in [0, 1), got {dagger_fraction}")
    data = BCData(torch.from_numpy(proprio), torch.from_numpy(reference), torch.from_numpy(target),
                  np.concatenate(starts),
                  *((np.concatenate(dagger_starts), np.concatenate(other_starts), dagger_fraction)
                    if dagger and dagger_fraction is not None and dagger_starts and other_starts else ()))
    if balance_clips:
        data.clip_starts = [np.concatenate(parts) for parts in by_clip.values()]
    return data


@dataclass
class LFPCData:
    proprio: list[torch.Tensor]
    """Per clip (P + 1, S, 224)."""
    reference: list[torch.Tensor]
    target: list[torch.Tensor]

    def batch(self, subsequences: int, perturbations: int, length: int, rng: np.random.Generator):
        """``subsequences`` windows, each under ``perturbations`` perturbed copies (eq. 9)."""
        out = ([], [], [])
        for _ in range(subsequences):
            clip = int(rng.integers(0, len(self.proprio)))
            steps = self.proprio[clip].shape[1]
            first = int(rng.integers(0, max(steps - length, 0) + 1))
            copies = torch.as_tensor(rng.choice(self.proprio[clip].shape[0], perturbations, replace=False))
            window = slice(first, first + length)
            for store, source in zip(out, (self.proprio, self.reference, self.target)):
                store.append(source[clip][copies, window])
        return tuple(torch.cat(store) for store in out)


def load_lfpc(dataset_dir: str | Path, clips: list[str], length: int) -> LFPCData:
    proprio, reference, target = [], [], []
    for clip in clips:
        path = Path(dataset_dir) / "lfpc" / f"{clip}.h5"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no LFPC data for clip {clip!r} (run `npmp-studio rollouts` first)")
        with _open(path, FORMAT_LFPC) as f:
            if f["proprio"].shape[1] < length:
                continue
            proprio.append(torch.from_numpy(f["proprio"][:]))
            reference.append(torch.from_numpy(f["reference"][:]))
            target.append(torch.from_numpy(f["target"][:]))
    if not proprio:
        raise ValueError(f"{dataset_dir}: no LFPC nominal of {length} steps in clips {clips}")
    return LFPCData(proprio, reference, target)
