"""``Studio``: the one façade the CLI, the app and the tests call."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from npmp_studio.clips.build import ImportResult, import_into_library, shared_data_files, write_json_atomic
from npmp_studio.clips.catalog import read_cmu_index
from npmp_studio.clips.importers import ImportOptions, load_bone_map
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.clips.trajectory import ClipInfo, ReferenceTrajectory

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_LIBRARY = REPO_ROOT / "assets" / "library.h5"
DEFAULT_REFERENCES = REPO_ROOT / "assets" / "references.h5"
DEFAULT_REFERENCES_WORK = REPO_ROOT / "runs" / "references"
DEFAULT_MODEL = REPO_ROOT / "models" / "npmp.pt"
DEFAULT_EXPERTS_SUMMARY = REPO_ROOT / "assets" / "experts.json"
DEFAULT_EXPERT_NOMINALS = REPO_ROOT / "assets" / "experts"
"""The shipped experts' nominal trajectories (states, controls), one ``<clip>.npz`` each."""
DEFAULT_HL_POLICIES = {task: REPO_ROOT / "models" / f"hl_{task}.pt" for task in ("go_to_target", "speed")}
"""The shipped high-level policies of the reuse tasks (``npmp-studio train-reuse``), by task."""
def find_data_dir() -> Path:
    """The raw motion data: ``$NPMP_STUDIO_DATA``, else the nearest ``shared/data`` beside the
    project or one of its parent folders (the layout is ``<workspace>/shared/data``)."""
    override = os.environ.get("NPMP_STUDIO_DATA")
    if override:
        return Path(override)
    for folder in REPO_ROOT.parents:
        candidate = folder / "shared" / "data"
        if candidate.is_dir():
            return candidate
    return REPO_ROOT.parent / "shared" / "data"


DEFAULT_DATA_DIR = find_data_dir()


@dataclass(frozen=True)
class LibraryBuildConfig:
    """How the shipped library is built from ``../shared/data``."""

    data_dir: Path = DEFAULT_DATA_DIR
    out: Path = DEFAULT_LIBRARY
    report: Path = REPO_ROOT / "assets" / "library_report.json"
    snippets: bool = True
    """Cut clips longer than 6 s into 2-6 s snippets (the paper)."""
    mirror: bool = False
    """Also store a mirrored copy of every snippet. Off for the shipped library to keep it small:
    the datasets stage mirrors the experts' rollouts for training (``bc_mirrored/``), so a
    mirrored clip needs no expert of its own."""


class Studio:
    """Open a clip library and work with it.

    Usage::

        studio = Studio()                       # the shipped assets/library.h5
        [c.name for c in studio.clips()]
        clip = studio.reference("cmu_002_01")   # ReferenceTrajectory, qpos (T, 63)
    """

    def __init__(self, library_path: str | Path = DEFAULT_LIBRARY):
        self.library_path = Path(library_path)
        self._library: ClipLibrary | None = None

    @property
    def library(self) -> ClipLibrary:
        if self._library is None:
            self._library = ClipLibrary(self.library_path)
        return self._library

    def clips(self) -> list[ClipInfo]:
        return self.library.infos()

    def categories(self) -> list[str]:
        return sorted({info.category for info in self.clips()})

    def reference(self, name: str) -> ReferenceTrajectory:
        return self.library.load(name)

    def import_files(
        self,
        paths: list[str | Path],
        *,
        bone_map: str | Path | None = None,
        cmu_index: str | Path | None = None,
        snippets: bool = True,
        mirror: bool = False,
        report_path: str | Path | None = None,
        progress: bool = True,
    ) -> ImportResult:
        """Import motion files into this studio's library (created if missing)."""
        options = ImportOptions(
            bone_map=load_bone_map(bone_map) if bone_map else None,
            descriptions=read_cmu_index(cmu_index) if cmu_index else _default_descriptions(),
        )
        result = import_into_library(
            paths, self.library_path, options, snippets=snippets, mirror=mirror, progress=progress
        )
        if report_path is not None:
            write_json_atomic(report_path, result.report())
        self._library = None  # re-read on next access
        return result

    @classmethod
    def build_library(cls, config: LibraryBuildConfig = LibraryBuildConfig(), *, progress: bool = True) -> tuple["Studio", ImportResult]:
        """Build a fresh library from every clip of the shared data folder."""
        files = shared_data_files(config.data_dir)
        if not files:
            raise FileNotFoundError(f"{config.data_dir}: no motion files found")
        temporary = config.out.with_name(config.out.name + ".building")
        temporary.unlink(missing_ok=True)
        studio = cls(temporary)
        result = studio.import_files(
            files,
            cmu_index=config.data_dir / "cmu_bvh_iclone" / "cmu_index.csv",
            snippets=config.snippets,
            mirror=config.mirror,
            report_path=config.report,
            progress=progress,
        )
        temporary.replace(config.out)
        return cls(config.out), result


def build_references(
    library: str | Path = DEFAULT_LIBRARY,
    out: str | Path = DEFAULT_REFERENCES,
    *,
    work_dir: str | Path = DEFAULT_REFERENCES_WORK,
    report: str | Path | None = None,
    names: list[str] | None = None,
    workers: int = 1,
    progress: bool = True,
    config=None,
    first_from: str | Path | None = None,
    merge: bool = False,
) -> dict[str, dict]:
    """The references stage (contacts, repair, dynamics-aware optimisation, feed-forward) over
    a library; resumable through ``work_dir``; returns ``{clip: report}``. ``config``: a
    :class:`npmp_studio.references.stage.ReferenceConfig` (default: the shipped settings).
    ``first_from``: a references library whose stored references are each clip's first try
    (only clips that miss the targets are optimised again). ``merge``: the clips made replace
    their namesakes in ``out`` and in ``report``, the other clips and entries kept."""
    from npmp_studio.references.stage import ReferenceConfig
    from npmp_studio.references.stage import build_references as run_stage

    if merge and report is not None and Path(report).is_file():
        try:  # read before the stage runs, so a bad report fails before any work or write
            earlier = json.loads(Path(report).read_text())["clips"]
        except (ValueError, KeyError, TypeError) as error:
            raise ValueError(f"{report}: not a references report to merge into ({error!r})") from None
    else:
        earlier = {}
    reports = run_stage(library, out, work_dir=work_dir, names=names, workers=workers, progress=progress,
                        config=config or ReferenceConfig(), first_from=first_from, merge=merge)
    if report is not None:
        write_json_atomic(report, {"clips": {**earlier, **reports}})
    return reports


def _default_descriptions():
    index = DEFAULT_DATA_DIR / "cmu_bvh_iclone" / "cmu_index.csv"
    return read_cmu_index(index) if index.is_file() else None
