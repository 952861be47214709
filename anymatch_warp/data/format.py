"""The dataset format's one definition: folder layout, file names, version, manifest rows.

Layout of OUT (docs/DATASET.md describes every field)::

    config.json        the resolved run config, package versions, backend of every stage
    manifest.jsonl     one JSON row per written pair, appended as pairs finish
    discarded.jsonl    one row per pair filtered out and not written (overlap, SGCV), for resuming
    failures.jsonl     one row per input or pair that failed in the latest run
    pairs/<pair_id>/   the kept pairs' files
    rejected/<pair_id>/  SGCV-rejected pairs, with --write-rejected
    .tmp/              pairs being written (a pair folder is complete once renamed out of here)

Every writer, reader, checker and exporter takes these names from here. Two pair formats:
format 1 stores every array as a file (PNG/.npy/.npz); format 2 stores what cannot be derived
and derives the rest on load (:mod:`anymatch_warp.data.codec`, docs/DATASET.md).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from anymatch_warp.errors import InputError

FORMAT_VERSION = 2  # what the writer writes by default; every manifest row carries its own
FORMAT_VERSIONS = (1, 2)  # what the readers read

MANIFEST = "manifest.jsonl"
DISCARDED = "discarded.jsonl"
FAILURES = "failures.jsonl"
CONFIG = "config.json"
PAIRS_DIR = "pairs"
REJECTED_DIR = "rejected"
TMP_DIR = ".tmp"

# The modalities of view 0, in this order everywhere; "rgb" is the photo itself, the others are
# rendered from it (RENDERED_MODALITIES). View 1 is always RGB.
MODALITIES = ("rgb", "ir", "depth", "normal", "event")
RENDERED_MODALITIES = MODALITIES[1:]
# The file (by stem) that holds view 0 in each modality.
MODALITY_FILES = {"rgb": "image0", "ir": "image0_ir", "depth": "image0_depth", "normal": "image0_normal",
                  "event": "image0_event"}

# A pair's files by stem, with their suffix: the images and masks (PNG), the ground-truth arrays
# (.npy), the event stream of view 0 (.npz) and meta.json.
PAIR_IMAGES = ("image0", "image1_raw", "image1", "valid1", "visible0", *list(MODALITY_FILES.values())[1:])
PAIR_ARRAYS = ("depth0", "depth1", "corr1to0", "corr0to1")
EVENTS = "events0"
META = "meta"
SUFFIXES = {**{name: ".png" for name in PAIR_IMAGES}, **{name: ".npy" for name in PAIR_ARRAYS},
            EVENTS: ".npz", META: ".json"}
REQUIRED_FILES = ("image1", "valid1", "depth0", "depth1", META)  # every pair of the 3D view transformation has these
# How view 1 was made (a row's ``synthesis``; absent means "views"): the 3D view transformation,
# or the homography-synthesis baseline, whose pairs have no depth, intrinsics or pose (meta.json
# holds ``H_0to1`` instead) and these files.
SYNTHESES = ("views", "homography")
HOMOGRAPHY_REQUIRED_FILES = ("image1", "valid1", "corr1to0", "corr0to1", META)
GROUND_TRUTH_FILES = ("depth0", "depth1", "corr1to0", "corr0to1", "valid1", "visible0", META)  # what `verify` reads
# Format 2: a pair is a set of members (name → bytes), the same in a pair folder and in a shard.
# Members shared by every pair of one source image (stored once per image where the store can):
SHARED_MEMBERS = ("image0.png", "image0_ir.png", "image0_event.png", "events0.amz", "depth_rel.amz")
# Members a format-2 pair may hold: the view-0 images (PNG), the inpainted pixels of view 1 with
# their mask (RGBA PNG), the depth the views are derived from (depth_rel shared, or depth0 per
# pair), the event stream, meta.json; and, only where the writer's check found that a derived
# array would differ from the rendered one, that array stored as it is (OVERRIDE_MEMBERS).
FILL_MEMBER = "image1_fill.png"
DEPTH_MEMBERS = ("depth_rel.amz", "depth0.amz")
EVENTS_MEMBER = "events0.amz"
META_MEMBER = "meta.json"
OVERRIDE_MEMBERS = {"image1_raw": "image1_raw.png", "image1": "image1.png", "valid1": "valid1.png",
                    "visible0": "visible0.png", "depth0": "depth0.amz", "depth1": "depth1.amz",
                    "corr1to0": "corr1to0.amz", "corr0to1": "corr0to1.amz"}
REQUIRED_MEMBERS = ("image0", "image1_fill", META)  # by stem; plus one of DEPTH_MEMBERS but for a homography pair
MANIFEST_KEYS = ("pair_id", "format_version", "kept", "pck", "overlap0", "overlap1", "files")  # every row has these


def file_name(stem: str) -> str:
    """The file name of a pair file by its stem (``"depth0"`` → ``"depth0.npy"``)."""
    try:
        return stem + SUFFIXES[stem]
    except KeyError:
        raise ValueError(f"{stem!r} is not a file of the dataset format; known: {sorted(SUFFIXES)}") from None


def pair_folder(row: Mapping[str, Any]) -> str:
    """The folder of a pair in the folder layout, relative to OUT (``pairs/<pair_id>``, or
    ``rejected/<pair_id>`` for an SGCV-rejected pair), from its manifest row."""
    return f"{PAIRS_DIR if row.get('kept', True) else REJECTED_DIR}/{row['pair_id']}"


def read_rows(path: Path, *, repair: bool) -> list[dict]:
    """Rows of a JSONL file of OUT, for the writer's own bookkeeping: complete lines only (a
    trailing line without newline is a killed append: dropped and, with ``repair``, cut from the
    file); a line that is not JSON is skipped, since only a torn append makes one."""
    if not path.is_file():
        return []
    data = path.read_bytes()
    complete = data[: data.rfind(b"\n") + 1]
    if repair and len(complete) != len(data):
        with open(path, "r+b") as f:
            f.truncate(len(complete))
    rows = []
    for line in complete.decode("utf-8").splitlines():
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return rows


def read_manifest(out: str | Path) -> list[dict]:
    """The manifest rows of a dataset folder, in file order; [] where there is none yet.

    A trailing line without newline (a run killed mid-append) is not a row yet and is left out; a
    complete line that is not a JSON object is an InputError naming the file and line. A pair_id
    written twice (a merge or a repaired resume) counts once: the last row wins, at the first
    row's position.
    """
    path = Path(out) / MANIFEST
    if not path.is_file():
        return []
    data = path.read_bytes()
    complete = data[: data.rfind(b"\n") + 1].decode("utf-8")
    rows: dict[Any, dict] = {}
    for number, line in enumerate(complete.splitlines(), 1):
        if not line.strip():
            continue
        where = f"{path}:{number}"
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            raise InputError(where, f"not valid JSON ({e.msg})") from None
        if not isinstance(row, dict):
            raise InputError(where, f"expected a JSON object, got {type(row).__name__}")
        rows[row.get("pair_id", ("line", number))] = row
    return list(rows.values())


@dataclass(frozen=True)
class PairRecord:
    """One validated row of ``OUT/manifest.jsonl`` (format_version 1 or 2).

    files: file stem (``"image0_ir"``, ``"depth0"``, ``"meta"``, ...) → path relative to OUT. Built
        from the row's ``files`` mapping, keyed by both its names and its paths' stems, so either
        naming of the keys reads the same.
    row: the raw JSON object.
    """

    pair_id: str
    source: str
    kept: bool
    pck: float | None
    overlap0: float
    overlap1: float
    files: Mapping[str, str]
    row: Mapping[str, Any]

    @property
    def format_version(self) -> int:
        return int(self.row["format_version"])

    @property
    def modalities(self) -> tuple[str, ...]:
        """The view-0 modalities this pair has a file for, in MODALITIES order."""
        return tuple(m for m in MODALITIES if MODALITY_FILES[m] in self.files)

    @property
    def synthesis(self) -> str:
        """How view 1 was made: "views" (the 3D view transformation) or "homography"."""
        return synthesis_of(self.row)

    @property
    def overlap(self) -> float:
        """min(overlap0, overlap1): the pair's overlap score in the exported indices."""
        return min(self.overlap0, self.overlap1)


def synthesis_of(row: Mapping[str, Any]) -> str:
    """A manifest row's synthesis (SYNTHESES; rows without the key are "views")."""
    return str(row.get("synthesis", "views"))


def _number(value: Any, name: str, where: str, *, nullable: bool = False) -> float | None:
    if value is None and nullable:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(where, f"{name}: expected a finite number{' or null' if nullable else ''}, got {value!r}")
    return float(value)


def pair_record(row: Any, where: str) -> PairRecord:
    """Validate one manifest row; InputError naming ``where`` (file:line) and the reason."""
    if not isinstance(row, dict):
        raise InputError(where, f"expected a JSON object, got {type(row).__name__}")
    missing = [k for k in MANIFEST_KEYS if k not in row]
    if missing:
        raise InputError(where, f"missing keys {missing}")
    if row["format_version"] not in FORMAT_VERSIONS or isinstance(row["format_version"], bool):
        raise InputError(where, f"format_version {row['format_version']!r} is not supported "
                                f"(this reader reads {', '.join(map(str, FORMAT_VERSIONS))})")
    if not isinstance(row["kept"], bool):
        raise InputError(where, f"kept: expected true or false, got {row['kept']!r}")
    files = row["files"]
    if not isinstance(files, dict) or not all(isinstance(v, str) for v in files.values()):
        raise InputError(where, "files: expected an object of name → relative path")
    by_stem: dict[str, str] = {}
    for name, rel in files.items():
        by_stem[Path(rel).stem] = rel
        by_stem.setdefault(Path(name).stem, rel)
    synthesis = synthesis_of(row)
    if synthesis not in SYNTHESES:
        raise InputError(where, f"synthesis: expected one of {list(SYNTHESES)}, got {synthesis!r}")
    if row["format_version"] == 1:
        required = HOMOGRAPHY_REQUIRED_FILES if synthesis == "homography" else REQUIRED_FILES
        absent = [k for k in required if k not in by_stem]
    else:
        absent = [k for k in REQUIRED_MEMBERS if k not in by_stem]
        # a homography pair derives everything from image0 and meta's H_0to1: it stores no depth
        if synthesis != "homography" and not any(Path(m).stem in by_stem for m in DEPTH_MEMBERS):
            absent.append(" or ".join(Path(m).stem for m in DEPTH_MEMBERS))
    if absent:
        raise InputError(where, f"files: missing {absent}")
    return PairRecord(
        pair_id=str(row["pair_id"]),
        source=str(row.get("source", "")),
        kept=row["kept"],
        pck=_number(row["pck"], "pck", where, nullable=True),
        overlap0=_number(row["overlap0"], "overlap0", where),
        overlap1=_number(row["overlap1"], "overlap1", where),
        files=by_stem,
        row=row,
    )


def read_pairs(root: str | Path) -> list[PairRecord]:
    """The validated pairs of ``root/manifest.jsonl`` (:func:`read_manifest`'s rows, in its order).
    InputError when there is no manifest, or names the file and line of a malformed row."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise InputError(path, f"no {MANIFEST}: not an anymatch-warp OUT folder")
    lines = {}
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if line.strip():
            try:
                lines[json.loads(line).get("pair_id")] = number
            except (json.JSONDecodeError, AttributeError):
                continue
    return [pair_record(row, f"{path}:{lines.get(row.get('pair_id'), '?')}") for row in read_manifest(root)]
