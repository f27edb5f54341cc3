"""Import many files into a library: per-file errors reported, good files still imported."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from npmp_studio.atomic import write_json
from npmp_studio.clips.catalog import assign_splits, cut_snippets, mirrored_copy
from npmp_studio.clips.importers import ImportOptions, import_file
from npmp_studio.clips.library import ClipLibrary, write_library
from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.errors import NpmpStudioError

MOTION_SUFFIXES = (".bvh", ".amc", ".txt", ".json", ".h5", ".hdf5")


@dataclass
class ImportResult:
    clips: list[ReferenceTrajectory] = field(default_factory=list)
    errors: list[dict[str, str]] = field(default_factory=list)

    def report(self) -> dict:
        """``{"clips": [...], "errors": [{"file", "error"}]}`` as the CLI writes it."""
        records = []
        for clip in self.clips:
            report = clip.info.report.as_dict() if clip.info.report else {}
            notes = report.pop("notes", {})
            records.append(
                {
                    "name": clip.name,
                    "source": clip.info.source,
                    "format": clip.info.format,
                    "frames": clip.num_frames,
                    "duration_s": round(clip.duration_s, 3),
                    "category": clip.info.category,
                    "split": clip.info.split,
                    "parent": clip.info.parent,
                    "mirrored": clip.info.mirrored,
                    **report,
                    "notes": notes,
                }
            )
        return {"clips": records, "errors": self.errors}


def import_files(
    paths: list[str | Path],
    options: ImportOptions = ImportOptions(),
    *,
    snippets: bool = True,
    mirror: bool = False,
    progress: bool = True,
) -> ImportResult:
    """Import each file; a bad file becomes an error record and the rest go on."""
    result = ImportResult()
    imported: list[ReferenceTrajectory] = []
    for path in tqdm(paths, desc="import", unit="file", disable=not progress):
        try:
            imported.extend(import_file(path, options))
        except (NpmpStudioError, OSError) as error:
            result.errors.append({"file": str(path), "error": str(error)})
    for clip in imported:
        pieces = cut_snippets(clip) if snippets else [clip]
        result.clips.extend(pieces)
        if mirror and not clip.info.mirrored:
            result.clips.extend(mirrored_copy(piece) for piece in pieces)
    result.clips = assign_splits(result.clips)
    return result


def import_into_library(
    paths: list[str | Path],
    library_path: str | Path,
    options: ImportOptions = ImportOptions(),
    *,
    snippets: bool = True,
    mirror: bool = False,
    progress: bool = True,
) -> ImportResult:
    """Import and append to (or create) a library; the file is replaced only when complete."""
    result = import_files(paths, options, snippets=snippets, mirror=mirror, progress=progress)
    if result.clips:
        write_library(library_path, result.clips, append=True)
    return result


def write_json_atomic(path: str | Path, payload: dict) -> None:
    write_json(path, payload)


def shared_data_files(data_dir: str | Path) -> list[Path]:
    """Every motion file of ``../shared/data`` (the DeepMimic skeleton file excluded)."""
    data_dir = Path(data_dir)
    files = sorted((data_dir / "cmu_bvh_iclone").glob("*.bvh"))
    files += sorted((data_dir / "amc").glob("*.amc"))
    files += sorted(p for p in (data_dir / "deepmimic").glob("humanoid3d_*.txt") if p.stem != "humanoid3d_character")
    return files


__all__ = ["ImportResult", "import_files", "import_into_library", "shared_data_files", "write_json_atomic", "ClipLibrary"]
