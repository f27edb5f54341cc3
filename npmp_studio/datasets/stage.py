"""Datasets over every working expert: BC rollouts and LFPC data, one HDF5 file per clip each.

``<out>/bc/<clip>.h5``, ``<out>/bc_mirrored/<clip>.h5`` (the same rollouts mirrored left/right,
:mod:`npmp_studio.datasets.mirror`; on by default, as the paper mirrors its data) and
``<out>/lfpc/<clip>.h5`` are written to a temporary file and renamed,
and carry in their attributes the expert they came from (clip, feedback key, record) and the
configuration and seeds, so a killed run resumes by skipping the files that are current, and a
refitted expert or a new configuration regenerates them. Large and regenerable: not committed.

Experts come from the experts' work folder (the MPC run and its gains) or, for a clip without
one there (a fresh checkout), from its shipped nominal (``assets/experts/<clip>.npz``) with the
gains fitted along it and cached (:mod:`npmp_studio.experts.nominal`); such data are keyed by
the nominal file's hash and take the expert's record from the shipped ``experts.json``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import h5py
import numpy as np

from npmp_studio.atomic import atomic_path
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.datasets.bc import RolloutConfig, roll_out
from npmp_studio.datasets.lfpc import LFPCConfig, lfpc_data
from npmp_studio.datasets.mirror import mirror_bc
from npmp_studio.experts.nominal import find_expert, nominal_digest, nominal_weights
from npmp_studio.experts.stage import Expert, expert_run_dir, load_expert
from npmp_studio.parallel import run_jobs

FORMAT_BC = "npmp_studio.bc.v1"
FORMAT_LFPC = "npmp_studio.lfpc.v1"


@dataclass(frozen=True)
class DatasetConfig:
    rollouts: RolloutConfig = field(default_factory=RolloutConfig)
    lfpc: LFPCConfig = field(default_factory=LFPCConfig)
    mirror: bool = True
    """Also write the left/right mirrored copy of each clip's BC rollouts."""


def _expert_key(experts_dir: Path, name: str) -> str:
    """The kept run's feedback key: a refit, or a clip keeping other MPC settings, regenerates its data."""
    with np.load(expert_run_dir(experts_dir, name) / "feedback" / f"{name}.npz") as fitted:
        return str(fitted["key"])


def _in_work_folder(experts_dir: Path, name: str) -> bool:
    return (experts_dir / "feedback" / f"{name}.npz").is_file()


def _resolve_expert(experts_dir: Path, nominal_dir: Path | None, name: str, record: dict | None) -> tuple[Expert, str]:
    """(expert, key): the work folder's run if it has one (and the shipped nominal carries no
    weights of its own), else the shipped nominal's law."""
    if nominal_dir is None or (_in_work_folder(experts_dir, name) and nominal_weights(nominal_dir, name) is None):
        return load_expert(experts_dir, name), _expert_key(experts_dir, name)
    expert, _ = find_expert(name, work_dir=experts_dir, nominal_dir=nominal_dir)
    return Expert(name, record or {"clip": name}, expert.policy), f"nominal-sha1:{nominal_digest(nominal_dir, name)}"


def _write_h5(path: Path, attrs: dict, arrays: dict[str, np.ndarray]) -> None:
    with atomic_path(path) as temp, h5py.File(temp, "w") as f:
        for key, value in attrs.items():
            f.attrs[key] = value
        for key, value in arrays.items():
            chunks = (min(len(value), 1024),) + value.shape[1:] if value.ndim > 1 and value.shape[0] > 1 else None
            f.create_dataset(key, data=value, chunks=chunks, compression="gzip" if value.size > 1024 else None, compression_opts=1 if value.size > 1024 else None)


def _read_h5(path: Path) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as f:
        return {key: f[key][:] for key in f.keys()}


def _file_digest(path: Path) -> str:
    digest = hashlib.sha1()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def _current(path: Path, expert_key: str, config_json: str) -> bool:
    if not path.is_file():
        return False
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("expert_key") == expert_key and f.attrs.get("config") == config_json
    except OSError:
        return False


def _job(job) -> str:
    library_path, experts_dir, out_dir, name, config, *shipped = job
    nominal_dir, record = shipped if shipped else (None, None)
    experts_dir, out_dir = Path(experts_dir), Path(out_dir)
    library = ClipLibrary(library_path)
    reference = library.load(name)
    expert, key = _resolve_expert(experts_dir, None if nominal_dir is None else Path(nominal_dir), name, record)
    common = {"clip": name, "split": reference.info.split, "category": reference.info.category,
              "expert_key": key, "expert_record": json.dumps(expert.record), "dt_s": reference.dt_s}
    bc_json, lfpc_json = json.dumps(asdict(config.rollouts), sort_keys=True), json.dumps(asdict(config.lfpc), sort_keys=True)
    bc_path, lfpc_path = out_dir / "bc" / f"{name}.h5", out_dir / "lfpc" / f"{name}.h5"
    arrays = None
    if not _current(bc_path, key, bc_json):
        rollouts = roll_out(reference, expert, config.rollouts)
        arrays = {k: getattr(rollouts, k) for k in rollouts.__dataclass_fields__}
        arrays["reference"] = arrays["reference"].astype(np.float16)  # 1085 numbers a step: half the disk
        _write_h5(bc_path, {**common, "format": FORMAT_BC, "config": bc_json}, arrays)
    mirrored_path = out_dir / "bc_mirrored" / f"{name}.h5"
    # Keyed by the rollouts it mirrors: new rollouts make a new mirror.
    mirrored_json = json.dumps({"rollouts": bc_json, "mirror_of": _file_digest(bc_path)}, sort_keys=True)
    if config.mirror and not _current(mirrored_path, key, mirrored_json):
        if arrays is None:
            arrays = _read_h5(bc_path)
        mirrored = mirror_bc(reference, arrays, expert.policy.controls)
        mirrored["reference"] = mirrored["reference"].astype(np.float16)
        _write_h5(mirrored_path, {**common, "format": FORMAT_BC, "config": mirrored_json, "mirrored": True}, mirrored)
    if not _current(lfpc_path, key, lfpc_json):
        data = lfpc_data(reference, expert, config.lfpc)
        arrays = {k: getattr(data, k) for k in data.__dataclass_fields__}
        _write_h5(lfpc_path, {**common, "format": FORMAT_LFPC, "config": lfpc_json}, arrays)
    return name


def shipped_records(experts_summary: str | Path | None) -> dict[str, dict]:
    """Clip -> the shipped expert record (``assets/experts.json``); empty without the file."""
    if experts_summary is None or not Path(experts_summary).is_file():
        return {}
    try:
        return {record["clip"]: record for record in json.loads(Path(experts_summary).read_text())}
    except (ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{experts_summary}: not a list of expert records ({error})") from error


def working_experts(experts_dir: str | Path, names: list[str] | None = None, *, nominal_dir: str | Path | None = None,
                    records: dict[str, dict] | None = None) -> tuple[list[str], list[str]]:
    """(clips with a working expert, clips whose expert did not reach the clip's end): the work
    folder's fitted experts and, with ``nominal_dir``, the shipped nominals there (working as
    their ``records`` say)."""
    experts_dir = Path(experts_dir)
    records = records or {}
    in_work = {p.stem for p in (experts_dir / "feedback").glob("*.npz")}
    shipped = set() if nominal_dir is None else {p.stem for p in Path(nominal_dir).glob("*.npz")} - in_work
    available = sorted(in_work | shipped)
    if names is not None:
        missing = sorted(set(names) - set(available))
        if missing:
            where = str(experts_dir) + ("" if nominal_dir is None else f" or {nominal_dir}")
            raise FileNotFoundError(f"{where}: no expert for {missing} (run `npmp-studio experts` first)")
        available = [n for n in available if n in set(names)]
    working, broken = [], []
    for name in available:
        if name in in_work:
            with np.load(expert_run_dir(experts_dir, name) / "feedback" / f"{name}.npz") as fitted:
                record = json.loads(str(fitted["record"]))
        else:
            record = records.get(name, {})
        (working if record.get("working", True) else broken).append(name)
    return working, broken


def build_datasets(library_path: str | Path, experts_dir: str | Path, out_dir: str | Path, *, names: list[str] | None = None,
                   config: DatasetConfig = DatasetConfig(), workers: int = 1, progress: bool = True,
                   nominal_dir: str | Path | None = None, experts_summary: str | Path | None = None) -> tuple[list[str], list[str]]:
    """BC and LFPC files for every working expert (or ``names``); returns (done, skipped). With
    ``nominal_dir`` (the shipped ``assets/experts``), clips without a run in ``experts_dir``
    use their shipped nominal and the record in ``experts_summary``."""
    records = shipped_records(experts_summary)
    working, broken = working_experts(experts_dir, names, nominal_dir=nominal_dir, records=records)
    jobs = [(str(library_path), str(experts_dir), str(out_dir), name, config, None if nominal_dir is None else str(nominal_dir), records.get(name))
            for name in working]
    run_jobs(_job, jobs, workers=workers, desc="rollouts", unit="expert", progress=progress)
    return working, broken
