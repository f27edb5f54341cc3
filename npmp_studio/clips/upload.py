"""A motion file a user uploaded (bytes and a name from a browser), imported safely.

What "safely" means here: the name is reduced to a plain base name (no folders, no odd
characters), the size is capped, the bytes must be text in a format the suffix claims (BVH or
CMU AMC), and they are parsed only by this project's text parsers (``bvh.py``) and dm_control's
``parse_amc``: no pickle, no eval, nothing executed. Long uploads are cut to their first
``max_duration_s`` *before* retargeting, so a big file cannot hold a worker for minutes.

AMC and its skeleton: an AMC holds joint angles only; its bone lengths and axes are in an ASF.
dm_control's ``parse_amc`` (which ``amc.py`` uses) reads the angles in the fixed bone order of
the standard CMU subject skeleton and drives dm_control's CMU humanoid, whose bones are that
skeleton's. So an upload takes the AMC alone, on that default skeleton; its frames must list
exactly the CMU bones in the CMU order (checked here, since ``parse_amc`` reads the numbers by
position and would turn another skeleton's AMC into a wrong motion without a word). An ``.asf``
is refused with a message that says why it is not needed.

Usage::

    clip = import_upload("walk.bvh", data)            # ReferenceTrajectory, clip.info.report
    clip = import_upload("02_01.amc", data, UploadConfig(max_duration_s=3.0))
"""

from __future__ import annotations

import dataclasses
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

from npmp_studio.clips.catalog import categorise
from npmp_studio.clips.importers import ImportOptions, detect_format, import_file
from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.errors import ClipImportError, MalformedFileError, UnknownFormatError

MIB = 1024 * 1024
UPLOAD_PREFIX = "upload_"
"""Imported clips are named ``upload_<file stem>`` so they never shadow a library clip."""
UPLOAD_SPLIT = "uploaded"
"""Split of an uploaded clip: neither the model's training nor its held-out clips."""
CMU_AMC_BONES = (
    "root", "lowerback", "upperback", "thorax", "lowerneck", "upperneck", "head",
    "rclavicle", "rhumerus", "rradius", "rwrist", "rhand", "rfingers", "rthumb",
    "lclavicle", "lhumerus", "lradius", "lwrist", "lhand", "lfingers", "lthumb",
    "rfemur", "rtibia", "rfoot", "rtoes", "lfemur", "ltibia", "lfoot", "ltoes",
)
"""The bones of one frame of a CMU AMC, in the order ``parse_amc`` reads their numbers."""
AMC_FPS = 120.0
"""CMU AMC frame rate, which ``parse_amc`` assumes."""
_SAFE_NAME = re.compile(r"[^A-Za-z0-9_.-]+")
_SUFFIX_FORMAT = {".bvh": "bvh", ".amc": "amc"}


@dataclass(frozen=True)
class UploadConfig:
    """Limits on an uploaded motion file."""

    max_bytes: int = 20 * MIB
    """Larger uploads are refused (the 56 CMU BVH files of the shared data are 0.3-4 MB)."""
    max_duration_s: float = 4.0
    """Longer motions keep only their first this many seconds. Uploads are made physically
    consistent before they are imitated, as library clips are; that costs about 10 s per second
    of motion on 2 cores (``references.stage.process_clip``)."""
    options: ImportOptions = ImportOptions()


def _size(num_bytes: int) -> str:
    return f"{num_bytes / MIB:.1f} MB" if num_bytes >= MIB else f"{num_bytes / 1024:.0f} KB"


def safe_file_name(name: str) -> str:
    """The base name of an uploaded file's name with anything but ``[A-Za-z0-9_.-]`` replaced
    by ``_``; browsers send base names, but a client can send anything."""
    base = re.split(r"[\\/]", name.strip())[-1]
    cleaned = _SAFE_NAME.sub("_", base).strip("._") or "upload"
    return cleaned[:100]


def _decode_text(name: str, content: bytes) -> str:
    if b"\x00" in content[:65536]:
        raise MalformedFileError(name, "binary data: BVH and AMC files are text")
    try:
        return content.decode("utf-8-sig")
    except UnicodeDecodeError:
        return content.decode("latin-1")  # old exporters write Latin-1 comments


def cut_bvh_text(text: str, max_duration_s: float) -> tuple[str, int, int]:
    """The BVH ``text`` with its MOTION section cut to ``max_duration_s``; returns the text and
    the frame counts before and after. The header is kept as is (the parser checks it)."""
    lines = text.splitlines()
    frames_at = next((k for k, line in enumerate(lines) if line.strip().lower().startswith("frames:")), None)
    if frames_at is None or frames_at + 1 >= len(lines):
        return text, -1, -1  # no MOTION header: the parser says what is wrong
    time_line = lines[frames_at + 1]
    try:
        declared = int(lines[frames_at].split(":", 1)[1])
        frame_s = float(time_line.split(":", 1)[1])
    except (IndexError, ValueError):
        return text, -1, -1
    if frame_s <= 0.0:
        return text, declared, declared
    keep = min(declared, max(2, int(max_duration_s / frame_s + 1e-3) + 1))  # frames 0..n span n steps
    if keep >= declared:
        return text, declared, declared
    motion = lines[frames_at + 2 : frames_at + 2 + keep]
    cut = lines[:frames_at] + [f"Frames: {keep}", time_line] + motion
    return "\n".join(cut) + "\n", declared, keep


def check_amc_bones(name: str, text: str) -> int:
    """Number of frames of an AMC whose every frame lists ``CMU_AMC_BONES`` in order; raises
    :class:`MalformedFileError` naming the first frame that does not."""
    frame, bones, frames = None, [], 0

    def finish() -> None:
        if frame is not None and tuple(bones) != CMU_AMC_BONES:
            missing = [b for b in CMU_AMC_BONES if b not in bones]
            extra = [b for b in bones if b not in CMU_AMC_BONES]
            detail = (f"missing {missing[:4]}" if missing else "") + (f" unknown {extra[:4]}" if extra else "")
            raise MalformedFileError(
                name,
                f"frame {frame} does not list the CMU skeleton's bones in order ({detail.strip() or 'order differs'}): "
                "AMC uploads are read on dm_control's CMU skeleton, so only AMC files of CMU subjects work",
            )

    for line in text.splitlines():
        stripped = line.strip()
        if not stripped or stripped.startswith(("#", ":")):
            continue
        if stripped.isdigit():
            finish()
            frame, bones, frames = int(stripped), [], frames + 1
        elif frame is not None:
            bones.append(stripped.split()[0])
    finish()
    if frames == 0:
        raise MalformedFileError(name, "no frame numbers found: not an AMC motion file")
    return frames


def cut_amc_text(text: str, max_frames: int) -> str:
    """The AMC ``text`` up to (not including) frame ``max_frames + 1``."""
    out = []
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.isdigit() and int(stripped) > max_frames:
            break
        out.append(line)
    return "\n".join(out) + "\n"


def import_upload(name: str, content: bytes, config: UploadConfig = UploadConfig()) -> ReferenceTrajectory:
    """One uploaded BVH or AMC file as a retargeted clip named ``upload_<stem>``.

    Raises :class:`ClipImportError` (or a subclass) whose message names the file and the
    problem: too large, wrong kind, not text, not the format its suffix says, broken content.
    """
    file_name = safe_file_name(name)
    suffix = Path(file_name).suffix.lower()
    if suffix == ".asf":
        raise ClipImportError(
            file_name,
            "an ASF skeleton is not needed: AMC motions are read on dm_control's CMU skeleton; upload the .amc file",
        )
    if suffix not in _SUFFIX_FORMAT:
        raise UnknownFormatError(file_name, f"unsupported file type {suffix or '(none)'}: upload a .bvh or .amc file")
    if len(content) > config.max_bytes:
        raise ClipImportError(
            file_name, f"{_size(len(content))} is over the upload limit of {_size(config.max_bytes)}"
        )
    if not content.strip():
        raise MalformedFileError(file_name, "the file is empty")
    text = _decode_text(file_name, content)
    notes: dict[str, object] = {"uploaded_as": file_name, "upload_bytes": len(content)}
    if suffix == ".bvh":
        text, declared, kept = cut_bvh_text(text, config.max_duration_s)
        if kept < declared:
            notes["cut_to_frames"] = f"{kept} of {declared} source frames (first {config.max_duration_s:g} s)"
    else:
        frames = check_amc_bones(file_name, text)
        keep = max(4, int(config.max_duration_s * AMC_FPS) + 1)
        if frames > keep:
            text = cut_amc_text(text, keep)
            notes["cut_to_frames"] = f"{keep} of {frames} source frames (first {config.max_duration_s:g} s)"
    with tempfile.TemporaryDirectory(prefix="npmp_upload_") as folder:
        path = Path(folder) / file_name
        path.write_text(text, encoding="utf-8")
        expected = _SUFFIX_FORMAT[suffix]
        try:
            found = detect_format(path)
        except UnknownFormatError:
            found = None
        if found != expected:
            raise MalformedFileError(file_name, f"named {suffix} but its content is not {expected.upper()}")
        try:
            (clip,) = import_file(path, config.options)
        except ClipImportError as error:  # re-raised with the uploaded name, not the temp path
            raise type(error)(file_name, error.problem) from None
    report = clip.info.report
    if report is not None:
        report = dataclasses.replace(report, notes={**report.notes, **notes})
    stem = Path(file_name).stem
    return clip.with_info(
        name=UPLOAD_PREFIX + stem, source=file_name, split=UPLOAD_SPLIT, category=categorise(stem), report=report,
    )
