"""Sharding a render run without Ray (e.g. SLURM job arrays), and merging the shards.

Assignment (fixed; docs/SCALING.md): sample ``key`` belongs to shard
``stable_hash("shard:" + key) % N`` (``render.stable_hash``: the first 8 bytes, little endian,
of sha256). It depends on the key alone, so adding or removing inputs never moves the others,
and every machine computes the same split. Shard i (0-based) writes ``OUT/shard-i-of-N/``, an
ordinary dataset folder; ``merge_datasets`` gathers shards into one dataset whose files equal,
byte for byte, those of one unsharded run (the per-sample generators make pairs independent
of which process drew them).

Merge rules: every shard's ``config.json`` must hold the same output-shaping ``config`` (and
the destination's, if it has one); shards recording a shard spec must share N, cover
distinct indices and the same whole-input hash; a pair id found twice is the same pair
(skipped) only when its ``meta.json`` is byte-identical, else the merge refuses before moving
anything. Each pair folder is moved (or copied / hard-linked) into the destination and then its
manifest row appended before its folder moves, so a killed merge can simply be run again.

Shard layouts (``output.layout: shards``) merge by repacking: the sources' pairs (from their
shards, or staged) and the destination's are packed into the destination's shards in pair-id
order, so the merged shards equal, byte for byte, those one unsharded run writes. ``move``
deletes the sources' shards once the pack is complete; ``link`` is refused (a repacked tar
cannot be a link). Rows are appended before the pack, so a killed merge is run again as above.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

from anymatch_warp.config import changed_keys
from anymatch_warp.data import format as fmt
from anymatch_warp.data.shards import ShardReader, ShardStore
from anymatch_warp.data.writer import DatasetWriter, OutputConfig
from anymatch_warp.errors import ConfigError, InputError
from anymatch_warp.hashing import stable_hash
from anymatch_warp.run.provenance import (
    merge_provenance,
    read_provenance,
    write_provenance,
)

SHARD_DIR_PATTERN = re.compile(r"^shard-(\d+)-of-(\d+)$")
MERGE_MODES = ("move", "copy", "link")
META_MEMBER = fmt.file_name(fmt.META)


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/N"`` → (i, N) with 0 <= i < N (i is 0-based, as ``$SLURM_ARRAY_TASK_ID`` with ``--array=0-(N-1)``)."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if not m:
        raise ConfigError(f"shard: expected i/N (e.g. 0/8), got {text!r}")
    i, n = int(m.group(1)), int(m.group(2))
    if n < 1 or not 0 <= i < n:
        raise ConfigError(f"shard: expected 0 <= i < N, got {i}/{n}")
    return i, n


def shard_of(key: str, n: int) -> int:
    """The shard (0..n-1) of sample ``key`` among ``n``."""
    return stable_hash("shard:" + key) % n


def select_shard(items: Sequence, index: int, n: int) -> list:
    """The work items (anything with a ``key``) of shard ``index`` of ``n``, in input order."""
    return [w for w in items if shard_of(w.key, n) == index]


def shard_folder(out: str | Path, index: int, n: int) -> Path:
    """Where shard ``index`` of ``n`` writes: ``out/shard-index-of-n``."""
    return Path(out) / f"shard-{index}-of-{n}"


def find_shard_folders(out: str | Path) -> list[Path]:
    """The ``shard-i-of-N`` folders directly inside ``out``, sorted by i."""
    out = Path(out)
    found = [p for p in out.iterdir() if p.is_dir() and SHARD_DIR_PATTERN.match(p.name)] if out.is_dir() else []
    return sorted(found, key=lambda p: int(SHARD_DIR_PATTERN.match(p.name).group(1)))


@dataclass
class MergeResult:
    """What a merge did. pairs: rows moved in; duplicates: identical pairs found twice (kept
    once); discarded / failures: rows carried over; missing_shards: shard indices of N absent."""

    pairs: int = 0
    duplicates: int = 0
    discarded: int = 0
    failures: int = 0
    sources: list[str] = field(default_factory=list)
    missing_shards: list[int] = field(default_factory=list)


def _read_config(folder: Path) -> dict:
    path = folder / fmt.CONFIG
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(str(folder), "not a dataset folder (no config.json)") from None
    except (OSError, ValueError) as exc:
        raise InputError(str(path), f"unreadable ({exc})") from None


def _pair_folder(out: Path, row: dict) -> Path:
    return out / fmt.pair_folder(row)


def _transfer(src: Path, dst: Path, mode: str) -> None:
    """Put folder ``src`` at ``dst`` (via a temporary name beside it, so ``dst`` appears whole)."""
    tmp = dst.with_name(".merge-" + dst.name)
    shutil.rmtree(tmp, ignore_errors=True)
    if mode == "move":
        shutil.move(str(src), str(tmp))  # a rename on one file system
    elif mode == "copy":
        shutil.copytree(src, tmp)
    else:
        shutil.copytree(src, tmp, copy_function=os.link)  # hard links: no second copy of the bytes
    shutil.rmtree(dst, ignore_errors=True)
    os.replace(tmp, dst)


def merge_datasets(dest: str | Path, sources: Iterable[str | Path], *, mode: str = "move") -> MergeResult:
    """Merge the dataset folders ``sources`` (shards) into ``dest``.

    Args:
        dest: the merged dataset folder (created; may already hold a dataset of the same config,
            and may be the parent of the shard folders).
        sources: shard dataset folders (``render --shard`` outputs or any runs of one config).
        mode: ``move`` (rename the pair folders; the shards are left without them), ``copy`` or
            ``link`` (hard-link the files; same file system).

    Returns:
        a :class:`MergeResult`. Writes dest's config.json, manifest.jsonl (rows sorted by
        pair id), discarded.jsonl, failures.jsonl (the shards' rows, with a ``shard`` field)
        and provenance.json / PROVENANCE.md.

    Raises:
        ConfigError: mixed configs or shard specs, conflicting duplicates, a bad mode.
        InputError: a source that is not a dataset folder.
    """
    if mode not in MERGE_MODES:
        raise ConfigError(f"mode: expected one of {list(MERGE_MODES)}, got {mode!r}")
    dest = Path(dest)
    sources = [Path(s) for s in sources]
    if not sources:
        raise ConfigError(f"{dest}: nothing to merge (no shard folders given or found in it)")
    if any(s.resolve() == dest.resolve() for s in sources):
        raise ConfigError(f"{dest}: the destination cannot be one of the sources")
    records = [_read_config(s) for s in sources]
    base = records[0]
    for s, r in zip(sources[1:], records[1:]):
        if r.get("config") != base.get("config") or r.get("format_version") != base.get("format_version"):
            changed = changed_keys(base.get("config", {}), r.get("config", {}))
            raise ConfigError(f"{s}: made with a different config than {sources[0]} (changed: "
                              f"{', '.join(changed) or 'format_version'}); refusing to mix them")
    provs = [read_provenance(s) for s in sources]
    result = MergeResult(sources=[str(s) for s in sources])
    specs = [tuple(r.get("run", {}).get("shard") or ()) for r in records]
    if all(specs):
        ns = {n for _, n in specs}
        if len(ns) != 1:
            raise ConfigError(f"shards of different N: {sorted(ns)}; refusing to mix them")
        indices = [i for i, _ in specs]
        twice = sorted({i for i in indices if indices.count(i) > 1})
        if twice:
            raise ConfigError(f"shard {twice[0]} given twice "
                              f"({', '.join(str(s) for s, sp in zip(sources, specs) if sp[0] == twice[0])})")
        result.missing_shards = sorted(set(range(ns.pop())) - set(indices))
        hashes = {p["inputs"]["sha256"] for p in provs if p and p.get("inputs", {}).get("sha256")}
        if len(hashes) > 1:
            raise ConfigError("shards were cut from different input lists (inputs.sha256 differ); refusing to mix them")

    output = _output_config(base)
    if output.layout == "shards" and mode == "link":
        raise ConfigError("mode link: the shard layout's pairs are repacked into the destination's shards, "
                          "not linked; use move or copy")
    writer = DatasetWriter(dest, output)
    dest_record = json.loads((dest / fmt.CONFIG).read_text()) if (dest / fmt.CONFIG).is_file() else None
    if dest_record is not None and dest_record.get("config") != base.get("config"):
        raise ConfigError(f"{dest}: holds a dataset made with a different config; refusing to merge into it")
    writer.open(base["config"])
    if output.layout == "shards":
        _merge_shards(writer, sources, mode, result)
    else:
        _merge_folders(writer, sources, mode, result)
    _merge_rows_and_records(writer, sources, records, provs, specs, base, mode, result)
    return result


def _output_config(record: dict) -> OutputConfig:
    """The output section of a config.json record (folders where it has none: an earlier version)."""
    section = (record.get("config") or {}).get("output") or {}
    try:
        return OutputConfig(**section)
    except (TypeError, ConfigError):
        raise ConfigError(f"config.output: not a valid output section: {section!r}") from None


def _merge_shards(writer: DatasetWriter, sources: list[Path], mode: str, result: MergeResult) -> None:
    """Repack the sources' pairs with the destination's into the destination's shards (pair-id
    order, as one run of the whole set packs them). Rows first, then the pack: a killed merge
    leaves rows whose pair is in no complete shard, which the next open() drops, while the
    sources are untouched until the pack is done."""
    dest = writer.out
    have = {r["pair_id"]: r for r in fmt.read_manifest(dest)}
    dest_reader = ShardReader(dest)
    seen: dict[str, tuple[ShardReader, Path]] = {pid: (dest_reader, dest) for pid in have}
    plan: list[tuple[ShardReader, dict]] = []
    for s in sources:
        reader = ShardReader(s)
        for row in fmt.read_manifest(s):
            pid = row["pair_id"]
            if pid not in reader:
                continue  # a row whose pair is gone (a killed run, or a merge that moved it)
            if pid in seen:
                other, where = seen[pid]
                if other.members(pid, [META_MEMBER]) == reader.members(pid, [META_MEMBER]):
                    result.duplicates += 1
                    continue
                raise ConfigError(f"pair {pid} is in {where} and in {s} with different content; refusing to merge")
            seen[pid] = (reader, s)
            plan.append((reader, row))
    plan.sort(key=lambda rr: rr[1]["pair_id"])
    for _, row in plan:
        writer.append_row(fmt.MANIFEST, row)
    extra = {row["pair_id"]: (fmt.PAIRS_DIR if row.get("kept", True) else fmt.REJECTED_DIR,
                              lambda r=reader, pid=row["pair_id"]: r.members(pid)) for reader, row in plan}
    writer.store.pack(extra)
    result.pairs += len(plan)
    if mode == "move":
        for s in sources:
            ShardStore(s).remove_all()
    writer.rewrite_rows(dest / fmt.MANIFEST, sorted(fmt.read_manifest(dest), key=lambda r: r["pair_id"]))


def _merge_folders(writer: DatasetWriter, sources: list[Path], mode: str, result: MergeResult) -> None:
    """Move (copy, link) the sources' pair folders into the destination (module docstring)."""
    dest = writer.out
    have = {r["pair_id"]: r for r in fmt.read_manifest(dest)}
    # Plan everything first: a conflict must stop the merge before anything moves.
    plan: list[tuple[Path, dict]] = []
    seen: dict[str, Path] = {pid: _pair_folder(dest, r) for pid, r in have.items()}
    for s in sources:
        for row in fmt.read_manifest(s):
            pid, folder = row["pair_id"], _pair_folder(s, row)
            if pid in seen:
                other = seen[pid]
                if not folder.is_dir() or (other / "meta.json").read_bytes() == (folder / "meta.json").read_bytes():
                    result.duplicates += folder.is_dir()  # a moved-away folder: an earlier, killed merge
                    continue
                raise ConfigError(f"pair {pid} is in {other.parent.parent} and in {s} with different content; "
                                  "refusing to merge")
            if not folder.is_dir():
                continue  # a row whose folder is gone (a killed shard run; its next run redoes it)
            seen[pid] = folder
            plan.append((folder, row))
    for folder, row in sorted(plan, key=lambda fr: fr[1]["pair_id"]):
        # Row first, then the folder: a merge killed between the two leaves a row without its
        # folder, which the next open() drops, while the folder is still in the shard to move again.
        writer.append_row(fmt.MANIFEST, row)
        _transfer(folder, _pair_folder(dest, row), mode)
        result.pairs += 1
    writer.rewrite_rows(dest / fmt.MANIFEST, sorted(fmt.read_manifest(dest), key=lambda r: r["pair_id"]))


def _merge_rows_and_records(writer, sources, records, provs, specs, base, mode, result) -> None:
    """The discarded and failure rows, config.json and provenance of the merged destination."""
    dest = writer.out
    discarded = {r["pair_id"]: r for r in fmt.read_rows(dest / fmt.DISCARDED, repair=False) if "pair_id" in r}
    for s in sources:
        for r in fmt.read_rows(s / fmt.DISCARDED, repair=False):
            if "pair_id" in r and r["pair_id"] not in discarded:
                discarded[r["pair_id"]] = r
                result.discarded += 1
    writer.rewrite_rows(dest / fmt.DISCARDED, [discarded[k] for k in sorted(discarded)])
    failures = []
    for s in sources:
        failures += [r | {"shard": s.name} for r in fmt.read_rows(s / fmt.FAILURES, repair=False)]
    result.failures = len(failures)
    writer.rewrite_rows(dest / fmt.FAILURES, failures)
    record = dict(base)
    record["run"] = {"merged_from": [str(s) for s in sources], "merge_mode": mode,
                     "shards": [list(sp) if sp else None for sp in specs]}
    record["input"] = sorted({r.get("input") for r in records if r.get("input")})
    writer.write_config(record)
    write_provenance(dest, merge_provenance(dest, record, [p for p in provs if p],
                                            missing_shards=result.missing_shards))
