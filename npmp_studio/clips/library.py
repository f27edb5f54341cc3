"""The clip library: an HDF5 file in dm_control's mocap layout, plus our metadata.

Layout per clip (what ``dm_control.locomotion.mocap.loader.HDF5TrajectoryLoader`` reads)::

    <clip>/                     attrs: dt, num_steps, year, month, day, npmp_* (our metadata)
    <clip>/walkers/walker_0/    attrs: name, model (CMU_2020 = 4), mass, ...
        <field>  (D, T)         for each of FEATURE_FIELDS
        scaling/, markers/      empty groups
    <clip>/props/               empty group

Our metadata (``ClipInfo``) lives in attributes prefixed ``npmp_``, which dm_control's loader
ignores. Writes never touch an existing file in place: a new file is written beside it and
renamed over it, so an interrupted or failed write leaves the old library byte-identical.
"""

from __future__ import annotations

import datetime
import json
import threading
from collections.abc import Iterable, Mapping
from pathlib import Path

import h5py
import numpy as np

from npmp_studio.atomic import atomic_path
from npmp_studio.clips.features import FEATURE_FIELDS, compute_features
from npmp_studio.clips.trajectory import ClipInfo, ReferenceTrajectory, RetargetReport
from npmp_studio.errors import LibraryError
from npmp_studio.humanoid import Humanoid, load_humanoid

CMU_2020_MODEL_ID = 4
"""``mocap_pb2.Walker.Model.CMU_2020``."""
_META_PREFIX = "npmp_"
STORED_DECIMALS = 6
"""Feature values are stored rounded to 1e-6 (metres, radians, unit quaternions)."""
_INFO_FIELDS = ("source", "format", "description", "category", "split", "parent", "start_frame", "mirrored")


def _write_clip(group: h5py.Group, clip: ReferenceTrajectory, body: Humanoid) -> None:
    features = compute_features(body, clip.qpos, clip.dt_s)
    today = datetime.date.today()
    group.attrs["dt"] = float(clip.dt_s)
    group.attrs["num_steps"] = int(clip.num_frames)
    group.attrs["year"], group.attrs["month"], group.attrs["day"] = today.year, today.month, today.day
    for key in _INFO_FIELDS:
        group.attrs[_META_PREFIX + key] = getattr(clip.info, key)
    if clip.info.report is not None:
        group.attrs[_META_PREFIX + "report"] = json.dumps(clip.info.report.as_dict())
    walker = group.create_group("walkers/walker_0")
    walker.attrs["name"] = np.bytes_("CMU_2020")
    walker.attrs["model"] = CMU_2020_MODEL_ID
    walker.attrs["mass"] = body.mass_kg
    walker.create_group("scaling")
    walker.create_group("markers")
    group.create_group("props")
    for key in FEATURE_FIELDS:
        values = features[key].reshape(clip.num_frames, -1).T  # (D, T) as dm_control stores it
        # Stored to 1e-6 (scale-offset filter) and gzipped: the shipped library stays a few MB,
        # and dm_control's loader reads it like any float array.
        walker.create_dataset(
            key, data=values, dtype=np.float32, scaleoffset=STORED_DECIMALS, compression="gzip", shuffle=True
        )


def _read_info(name: str, group: h5py.Group) -> ClipInfo:
    attrs = group.attrs

    def text(key: str, default: str = "") -> str:
        value = attrs.get(_META_PREFIX + key, default)
        return value.decode() if isinstance(value, bytes) else str(value)

    report = None
    if _META_PREFIX + "report" in attrs:
        report = RetargetReport(**json.loads(text("report")))
    return ClipInfo(
        name=name,
        source=text("source", name),
        format=text("format", "hdf5"),
        description=text("description"),
        category=text("category", "other"),
        split=text("split", "train"),
        parent=text("parent"),
        start_frame=int(attrs.get(_META_PREFIX + "start_frame", 0)),
        mirrored=bool(attrs.get(_META_PREFIX + "mirrored", False)),
        report=report,
    )


def _read_qpos(path: Path, group: h5py.Group, body: Humanoid) -> np.ndarray:
    try:
        walker = group["walkers/walker_0"]
        position = np.asarray(walker["position"]).T
        quaternion = np.asarray(walker["quaternion"]).T
        joints = np.asarray(walker["joints"]).T
    except KeyError as missing:
        raise LibraryError(f"{path}: clip {group.name} lacks {missing} (not dm_control's mocap layout)") from None
    if joints.shape[1] != body.num_joints:
        raise LibraryError(
            f"{path}: clip {group.name} has {joints.shape[1]} joints, the CMU humanoid has {body.num_joints}"
        )
    qpos = np.concatenate([position, quaternion, joints], axis=1).astype(np.float64)
    if not np.all(np.isfinite(qpos)):
        raise LibraryError(f"{path}: clip {group.name} holds NaN or inf values")
    return qpos


class ClipLibrary:
    """Read access to a library file, with a thread-safe cache of loaded clips.

    Usage::

        library = ClipLibrary("assets/library.h5")
        for info in library.infos(): ...
        clip = library.load("CMU_002_01")      # ReferenceTrajectory
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise LibraryError(f"{self.path}: no such library file")
        self._lock = threading.Lock()
        self._cache: dict[str, ReferenceTrajectory] = {}
        try:
            with h5py.File(self.path, "r") as f:
                self._infos = [_read_info(name, f[name]) for name in sorted(f.keys())]
        except OSError as error:
            raise LibraryError(f"{self.path}: not a readable HDF5 file ({error})") from None

    def names(self) -> list[str]:
        return [info.name for info in self._infos]

    def infos(self) -> list[ClipInfo]:
        return list(self._infos)

    def info(self, name: str) -> ClipInfo:
        for info in self._infos:
            if info.name == name:
                return info
        raise KeyError(f"{self.path}: no clip named {name!r}")

    def load(self, name: str) -> ReferenceTrajectory:
        with self._lock:
            if name not in self._cache:
                info = self.info(name)
                with h5py.File(self.path, "r") as f:
                    group = f[name]
                    qpos = _read_qpos(self.path, group, load_humanoid())
                    dt_s = float(group.attrs["dt"])
                    stored = group.get(f"{EXTRAS_GROUP}/mocap_keypoints")
                    keypoints = None if stored is None else np.asarray(stored, dtype=np.float64)
                self._cache[name] = ReferenceTrajectory(qpos=qpos, info=info, dt_s=dt_s, mocap_keypoints_m=keypoints)
            return self._cache[name]

    def load_all(self) -> list[ReferenceTrajectory]:
        return [self.load(name) for name in self.names()]

    def extras(self, name: str) -> dict[str, np.ndarray]:
        """Arrays a later stage stored with clip ``name`` (empty when none)."""
        self.info(name)
        with h5py.File(self.path, "r") as f:
            group = f[name].get(EXTRAS_GROUP)
            return {key: np.asarray(group[key]) for key in group} if group is not None else {}


def read_foreign_hdf5(path: str | Path) -> list[ReferenceTrajectory]:
    """Clips of any file in dm_control's CMU mocap layout (e.g. its ``cmu_2020`` library).

    Only the 2020 walker's 56 joints are accepted; its metadata becomes ``format="hdf5"``.
    """
    path = Path(path)
    body = load_humanoid()
    clips = []
    try:
        with h5py.File(path, "r") as f:
            for name in sorted(f.keys()):
                group = f[name]
                if "walkers" not in group:
                    continue
                model_id = int(group["walkers/walker_0"].attrs.get("model", CMU_2020_MODEL_ID))
                if model_id != CMU_2020_MODEL_ID:
                    raise LibraryError(
                        f"{path}: clip {name} is for walker model id {model_id}, not CMU_2020 ({CMU_2020_MODEL_ID}); "
                        "only the 2020 CMU humanoid is supported"
                    )
                info = _read_info(name, group)
                if _META_PREFIX + "source" not in group.attrs:
                    info = ClipInfo(name=name, source=path.name, format="hdf5")
                qpos = _read_qpos(path, group, body)
                clips.append(ReferenceTrajectory(qpos=qpos, info=info, dt_s=float(group.attrs["dt"])))
    except OSError as error:
        raise LibraryError(f"{path}: not a readable HDF5 file ({error})") from None
    if not clips:
        raise LibraryError(f"{path}: holds no clips in dm_control's mocap layout")
    return clips


EXTRAS_GROUP = "npmp"
"""Per-clip group for later stages' arrays (contact labels, feed-forward controls...), which
dm_control's loader ignores."""


def write_library(
    path: str | Path,
    clips: Iterable[ReferenceTrajectory],
    *,
    append: bool = True,
    extras: Mapping[str, Mapping[str, np.ndarray]] | None = None,
) -> list[str]:
    """Write ``clips`` into the library at ``path`` atomically; returns the names written.

    With ``append`` the existing clips are kept (a clip with the same name is replaced).
    ``extras`` maps a clip name to arrays stored under ``<clip>/npmp/<key>``.
    The new file is complete before it replaces the old one.
    """
    path = Path(path)
    body = load_humanoid()
    clips = list(clips)
    names = [clip.name for clip in clips]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate clip names in one write: {sorted({n for n in names if names.count(n) > 1})}")
    with atomic_path(path) as temp_name, h5py.File(temp_name, "w") as out:
        if append and path.exists():
            try:
                with h5py.File(path, "r") as old:
                    for name in old.keys():
                        if name not in names:
                            old.copy(old[name], out, name=name)
            except OSError as error:
                raise LibraryError(f"{path}: existing library is not readable HDF5 ({error})") from None
        for clip in clips:
            group = out.create_group(clip.name)
            _write_clip(group, clip, body)
            arrays = dict((extras or {}).get(clip.name, {}))
            if clip.mocap_keypoints_m is not None:
                arrays.setdefault("mocap_keypoints", clip.mocap_keypoints_m.astype(np.float32))
            for key, values in arrays.items():
                group.create_dataset(f"{EXTRAS_GROUP}/{key}", data=values, compression="gzip", shuffle=True)
    return names
