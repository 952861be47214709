"""``anymatch-warp convert SRC DEST``: a dataset folder rewritten in format 2, in either layout,
losslessly.

SRC is format 1 or 2 (a pair's row says which), in the folder or the shard layout; DEST gets
format 2 in the layout ``output`` names (``OutputConfig``: folders, or shards of at most
``shard_bytes``; the render's ``--output.layout`` / ``--output.shard-bytes``), written by the
dataset writer (atomic per pair, shared members stored once).

- A format-1 pair's files are read (:func:`codec.read_pair`), encoded as format-2 members with
  depth0 stored per pair (format 1 has no relative depth) and the renderer's settings the render
  job uses (``stages.views.RENDER_SETTINGS``). ``encode_pair`` re-derives every derivable array
  and compares it bit for bit with the format-1 file; an array that differs (a dataset made by
  another renderer version, say) is stored as it is, so format 1 → 2 → any reader gives the
  arrays format 1 held.
- A format-2 pair's members are copied as they are (their bytes do not depend on the layout):
  format-2 folders → shards is a repack, shards → folders an unpack.

A killed convert resumes as a killed render does: a rerun converts only the pairs DEST lacks
(and, in the shard layout, packs what is staged).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from anymatch_warp.data import format as fmt
from anymatch_warp.data.codec import CORR_NAMES, DEPTH_NAMES, IMAGE_NAMES, MASK_NAMES, members_of_row, pair_arrays
from anymatch_warp.data.writer import DatasetWriter, OutputConfig, PairFiles, to_json
from anymatch_warp.errors import InputError


@dataclass
class ConvertResult:
    """pairs: converted now; skipped: already in DEST; overrides: pairs that kept a derived array
    as it is (their derivation differed from the format-1 file)."""

    pairs: int = 0
    skipped: int = 0
    overrides: int = 0


def convert_dataset(src: str | Path, dest: str | Path, *, output: OutputConfig | None = None,
                    overwrite: bool = False, on_pair: Callable[[int, int], None] | None = None) -> ConvertResult:
    """Convert dataset folder ``src`` (format 1 or 2, either layout) into ``dest``: format 2, in
    ``output``'s layout (default: folders). Format-1 pairs are re-encoded, format-2 pairs copied
    member for member (module doc).

    Raises:
        InputError: ``src`` is not a dataset, ``dest`` is ``src``, or a pair's file or member is
            missing or unreadable (named with the pair).
        ConfigError: ``dest`` holds a dataset of another config (another layout, say), unless
            ``overwrite``, which deletes it first.
    """
    from anymatch_warp.stages.views import RENDER_SETTINGS

    src, dest = Path(src), Path(dest)
    output = output if output is not None else OutputConfig()
    records = fmt.read_pairs(src)
    if dest.resolve() == src.resolve():
        raise InputError(dest, "DEST is SRC: convert writes a new dataset folder")
    config_path = src / fmt.CONFIG
    record = json.loads(config_path.read_text()) if config_path.is_file() else {"config": {}}
    record["format_version"] = 2
    config = record.get("config")
    if isinstance(config, dict):
        config["format_version"] = 2
        # the layout is part of the output config (a rerun into DEST, a merge read it); a record
        # without an output section reads as the folder layout
        if "output" in config or output.layout != "folders":
            config["output"] = {"layout": output.layout, "shard_bytes": output.shard_bytes}
    writer = DatasetWriter(dest, output, format_version=2)
    done = writer.open(record.get("config", {}), overwrite=overwrite)
    writer.write_config(record)
    result = ConvertResult()
    names = (*IMAGE_NAMES, *MASK_NAMES, *DEPTH_NAMES, *CORR_NAMES, "events0", "meta")
    for i, rec in enumerate(records):
        if rec.pair_id in done:
            result.skipped += 1
            continue
        members = members_of_row(src, rec.row)
        row = {k: v for k, v in rec.row.items() if k not in ("files", "format_version")}
        if rec.format_version == 2:  # the members as they are, whatever the layouts
            data = {name: members.bytes(name) for name in members.names()}
            overrides = bool(pair_arrays(data, ["meta"], version=2, pair_id=rec.pair_id)["meta"].get("stored"))
            writer.write_members(row, data, overrides=overrides)
            result.pairs += 1
            result.overrides += overrides
        else:
            arrays = pair_arrays(members, [n for n in names if n in rec.files], version=1)
            meta = arrays["meta"]
            files = PairFiles(render=dict(RENDER_SETTINGS))
            files.images = {n: arrays[n] for n in IMAGE_NAMES if n in arrays}
            for n in MASK_NAMES:
                files.images[n] = arrays[n].astype("uint8") * 255
            files.arrays = {n: arrays[n] for n in (*DEPTH_NAMES, *CORR_NAMES) if n in arrays}  # homography: no depth
            files.events = arrays.get("events0")
            files.meta = {k: v for k, v in meta.items() if k not in row and k not in ("files", "format_version")}
            before = writer.overrides
            writer.write_pair(row, files)
            result.pairs += 1
            result.overrides += writer.overrides - before
        if on_pair is not None:
            on_pair(i + 1, len(records))
    for name in (fmt.DISCARDED, fmt.FAILURES):
        rows = fmt.read_rows(src / name, repair=False)
        if name == fmt.DISCARDED:
            rows = [{**r, "format_version": 2} for r in rows]
        DatasetWriter.rewrite_rows(dest / name, rows)
    for name in ("provenance.json", "PROVENANCE.md"):
        if (src / name).is_file():
            shutil.copyfile(src / name, dest / name)
    writer.complete()  # the rows in pair-id order; in the shard layout, the staged pairs packed
    (dest / fmt.CONFIG).write_text(to_json(record, indent=2, sort_keys=True) + "\n")
    return result
