"""The dataset writer: the on-disk contract of a render run (documented in docs/DATASET.md).

The layout of OUT and the file names are defined in :mod:`anymatch_warp.data.format`.

Crash safety: a pair's files are written into ``.tmp/<pair_id>/`` and the folder is renamed
into place (atomic on one file system); only then is its manifest row appended, as one
``write`` of one line. A pair is finished when its folder exists *and* its row is present.
:meth:`DatasetWriter.open` cleans up after a killed run: it empties ``.tmp/``, drops a trailing
half-written manifest line, and removes pair folders that never got their row.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Mapping

import cv2
import numpy as np

from anymatch_warp.config import changed_keys
from anymatch_warp.data import events_file
from anymatch_warp.data.codec import encode_pair, png_bytes, to_json
from anymatch_warp.data.format import (
    CONFIG,
    DISCARDED,
    EVENTS,
    FAILURES,
    FORMAT_VERSION,
    FORMAT_VERSIONS,
    MANIFEST,
    META,
    PAIRS_DIR,
    REJECTED_DIR,
    SHARED_MEMBERS,
    TMP_DIR,
    file_name,
    read_rows,
)
from anymatch_warp.data.shards import ShardStore
from anymatch_warp.errors import ConfigError, ShapeError
from anymatch_warp.hashing import content_digest


def write_png(path: Path, image: np.ndarray) -> None:
    """Write (H, W, 3) uint8 RGB or (H, W) uint8 grey as PNG (``codec.png_bytes``)."""
    a = np.asarray(image)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise ShapeError(path.name, "(H, W, 3) or (H, W) uint8", f"{a.shape} {a.dtype}")
    path.write_bytes(png_bytes(a, path.name))


def write_member(path: Path, data: bytes) -> None:
    """Write one format-2 member's bytes as the file ``path``."""
    path.write_bytes(data)


def npy_bytes(array: np.ndarray) -> bytes:
    """An array as the bytes ``np.save`` writes (C order, no pickle)."""
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def read_png(path: str | Path) -> np.ndarray:
    """Read a PNG written by :func:`write_png` back: (H, W, 3) uint8 RGB or (H, W) uint8."""
    a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if a is None:
        raise OSError(f"{path}: not a readable PNG")
    return np.ascontiguousarray(a[..., ::-1]) if a.ndim == 3 else a


@dataclass
class PairFiles:
    """Everything written for one pair (arrays as the contract in docs/DATASET.md).

    images: name → (S, S, 3) uint8 RGB or (S, S) uint8 mask, written as ``<name>.png``.
    arrays: name → array written as ``<name>.npy``.
    events: the raw event stream for ``events0.npz`` (``(EventStream, params)``) or None.
    meta: extra fields of ``meta.json`` (K0, K1, T_0to1, ...), merged with the manifest row.
    depth_rel: (S, S) float32 relative depth the views were sampled from (format 2 stores it
        once per image and derives depth0 from it), or None (format 2 then stores depth0).
    render: the view renderer's settings (eps, edge_rtol, near, visibility_rtol), for format 2.
    """

    images: dict[str, np.ndarray] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    events: tuple | None = None
    meta: dict = field(default_factory=dict)
    depth_rel: np.ndarray | None = None
    render: dict = field(default_factory=dict)


LAYOUTS = ("folders", "shards")


@dataclass(frozen=True)
class OutputConfig:
    """How the pairs lie in OUT (docs/DATASET.md). The layout changes which files hold a pair,
    not the pair's content; a rerun into OUT keeps the layout it was started with.

    Attributes:
        layout: folders: one folder of files per pair (pairs/<pair_id>/); shards: the pairs packed
            in pair-id order into tar files of at most shard_bytes with an index each (shards/),
            for file systems that limit the number of files and for streaming to trainers.
        shard_bytes: with layout shards, the largest shard file in bytes (a pair larger than this
            gets a shard of its own).
    """

    layout: Literal["folders", "shards"] = "folders"
    shard_bytes: int = 1_000_000_000

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            raise ConfigError(f"output.layout: expected one of {list(LAYOUTS)}, got {self.layout!r}")
        if isinstance(self.shard_bytes, bool) or not isinstance(self.shard_bytes, (int, np.integer)) \
                or self.shard_bytes < 1:
            raise ConfigError(f"output.shard_bytes: expected an integer >= 1 (bytes), got {self.shard_bytes!r}")


class DatasetWriter:
    """Writes one dataset folder; thread-safe (pairs may be written from a worker pool).

    Usage: ``w = DatasetWriter(out)``; ``w.open(config, overwrite=...)`` (checks a previous run's
    config and cleans up after a kill); ``w.write_config(record)``; then ``w.write_pair`` /
    ``w.discard`` / ``w.record_failure`` as work finishes; ``w.finished`` holds the pair ids done;
    ``w.complete()`` once every pair is done.

    With ``output.layout == "shards"`` a pair is staged as one file (``data.shards``) instead of
    a folder, and :meth:`complete` packs the staged pairs into shards.
    """

    LINKED_RECENT = 64  # files remembered for hard-linking (a source's pairs finish close together)

    def __init__(self, out: str | Path, output: OutputConfig | None = None, *, format_version: int = FORMAT_VERSION):
        if format_version not in FORMAT_VERSIONS:
            raise ConfigError(f"format_version: expected one of {list(FORMAT_VERSIONS)}, got {format_version!r}")
        self.out = Path(out)
        self.format_version = format_version
        self.overrides = 0  # format-2 pairs that stored a derived array as it is (should stay 0)
        self.output = output if output is not None else OutputConfig()
        self.store = ShardStore(self.out, self.output.shard_bytes) if self.output.layout == "shards" else None
        self._lock = threading.Lock()
        self.finished: set[str] = set()
        # content digest → (pair id, file name) of a written file of that content: the pairs of one
        # source share image0, its IR and event images and its event stream, which are hard-linked
        # rather than written again
        self._written: OrderedDict[bytes, tuple[str, str]] = OrderedDict()
        self._writing: dict[bytes, threading.Event] = {}  # digests being written by some thread

    # ---- run start ------------------------------------------------------------------------

    def open(self, config: Mapping[str, Any], *, overwrite: bool = False,
             upgrade: Callable[[Any], Any] | None = None) -> set[str]:
        """Prepare OUT for a run of ``config`` (the options that change the output).

        A previous run's config.json must hold the same ``config`` section (read through
        ``upgrade`` when given: an earlier version's layout in today's), else ConfigError naming
        the changed options (unless ``overwrite``, which deletes the previous dataset first).
        Returns the ids of the pairs already finished (written with their row, or discarded).
        """
        out = self.out
        if out.exists() and not out.is_dir():
            raise ConfigError(f"{out}: OUT exists and is not a folder")
        previous = out / CONFIG
        if previous.is_file() and not overwrite:
            try:
                old = json.loads(previous.read_text())["config"]
            except (ValueError, KeyError, TypeError):
                raise ConfigError(f"{previous}: unreadable config of an earlier run; "
                                  "pass --overwrite to replace it") from None
            new = json.loads(to_json(config))
            if upgrade is not None:
                old = json.loads(to_json(upgrade(old)))
            if old != new:
                changed = changed_keys(old, new)
                raise ConfigError(
                    f"{out}: holds a dataset made with a different config (changed: {', '.join(changed)}); "
                    "pass --overwrite to replace it, or choose another OUT"
                )
        if overwrite:
            for name in (PAIRS_DIR, REJECTED_DIR, TMP_DIR):
                shutil.rmtree(out / name, ignore_errors=True)
            for name in (MANIFEST, DISCARDED, FAILURES, CONFIG):
                (out / name).unlink(missing_ok=True)
            ShardStore(out).remove_all()
        if self.store is not None:
            return self._open_shards()
        for name in (PAIRS_DIR, REJECTED_DIR, TMP_DIR):
            (out / name).mkdir(parents=True, exist_ok=True)
        for stale in (out / TMP_DIR).iterdir():  # a killed run's half-written pairs
            shutil.rmtree(stale, ignore_errors=True) if stale.is_dir() else stale.unlink()
        rows = read_rows(out / MANIFEST, repair=True)
        with_row = {r["pair_id"]: r for r in rows if "pair_id" in r}
        done = set()
        for pair_id, row in with_row.items():
            folder = out / (REJECTED_DIR if not row.get("kept", True) else PAIRS_DIR) / pair_id
            if folder.is_dir():
                done.add(pair_id)
        for parent in (PAIRS_DIR, REJECTED_DIR):
            for folder in (out / parent).iterdir():
                if folder.name not in done:  # renamed but killed before its row: redo it
                    shutil.rmtree(folder, ignore_errors=True)
        if len(done) != len(with_row):  # rows whose folder vanished: rewrite the manifest without them
            self.rewrite_rows(out / MANIFEST, [r for r in rows if r.get("pair_id") in done])
        done |= {r["pair_id"] for r in read_rows(out / DISCARDED, repair=True) if "pair_id" in r}
        (out / FAILURES).write_text("")  # failures describe the latest run (failed inputs are retried)
        self.finished = done
        return set(done)

    def _open_shards(self) -> set[str]:
        """:meth:`open`'s clean-up for the shard layout: a pair is finished when it is staged or
        in a complete shard and its manifest row is present."""
        out = self.out
        out.mkdir(parents=True, exist_ok=True)
        held = self.store.recover()
        rows = read_rows(out / MANIFEST, repair=True)
        with_row = {r["pair_id"]: r for r in rows if "pair_id" in r}
        done = {pid for pid in with_row if pid in held}
        self.store.drop_staged(set(held) - done)  # staged but killed before its row: redo it
        if len(done) != len(with_row):  # rows whose pair is in no shard nor staged
            self.rewrite_rows(out / MANIFEST, [r for r in rows if r.get("pair_id") in done])
        done |= {r["pair_id"] for r in read_rows(out / DISCARDED, repair=True) if "pair_id" in r}
        (out / FAILURES).write_text("")
        self.finished = done
        return set(done)

    def complete(self) -> None:
        """After a complete run: sort the rows (:meth:`sort_rows`) and, in the shard layout, pack
        the staged pairs into shards."""
        self.sort_rows()
        if self.store is not None:
            self.store.pack()

    @staticmethod
    def rewrite_rows(path: Path, rows: list[dict]) -> None:
        """Replace a JSONL file's rows atomically (merges and resume repairs)."""
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(to_json(r) + "\n" for r in rows))
        os.replace(tmp, path)

    def sort_rows(self) -> None:
        """Rewrite the manifest and the discarded rows in ``pair_id`` order (after a complete
        run), so that a dataset's files do not depend on the order its pairs finished in, and
        a run's rows read as a merge of its shards' do."""
        for name in (MANIFEST, DISCARDED):
            path = self.out / name
            if path.is_file():
                rows = read_rows(path, repair=False)
                self.rewrite_rows(path, sorted(rows, key=lambda r: str(r.get("pair_id"))))

    def write_config(self, record: Mapping[str, Any]) -> None:
        """Write OUT/config.json (atomically); ``record["config"]`` is what reruns compare."""
        path = self.out / CONFIG
        tmp = path.with_name(CONFIG + ".tmp")
        tmp.write_text(to_json(record, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, path)

    # ---- during the run -------------------------------------------------------------------

    def append_row(self, name: str, row: Mapping[str, Any]) -> None:
        """Append one row to OUT/``name`` (manifest, discarded or failures), thread-safely."""
        line = (to_json(row) + "\n").encode("utf-8")
        with self._lock, open(self.out / name, "ab") as f:
            f.write(line)  # one write of one line: a kill leaves at most a torn last line

    def write_pair(self, row: dict, files: PairFiles) -> dict:
        """Write one pair atomically and append its manifest row.

        Args:
            row: the manifest row without ``files`` and ``format_version`` (added here);
                ``row["kept"]`` chooses ``pairs/`` or ``rejected/``.
            files: the pair's content.

        Returns:
            the manifest row as written.
        """
        if self.format_version == 2:
            encoded = encode_pair(row, files)
            return self.write_members(row, encoded.members, overrides=bool(encoded.overrides))
        pair_id = row["pair_id"]
        parent = PAIRS_DIR if row.get("kept", True) else REJECTED_DIR
        if self.store is not None:
            return self._stage(parent, *format1_members(row, files))
        tmp = self.out / TMP_DIR / pair_id
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        names: dict[str, str] = {}
        for name, image in files.images.items():
            names[name] = file_name(name)
            self._write_shared(content_digest("png", image), pair_id, tmp / names[name],
                               lambda p, a=image: write_png(p, a))
        for name, array in files.arrays.items():
            names[name] = file_name(name)
            np.save(tmp / names[name], np.ascontiguousarray(array), allow_pickle=False)
        if files.events is not None:
            stream, params = files.events
            digest = content_digest(
                "events", stream.x, stream.y, stream.t, stream.p, np.array([stream.height, stream.width]),
                to_json({k: v for k, v in params.items() if not isinstance(v, np.ndarray)}, sort_keys=True),
                *(params[k] for k in sorted(params) if isinstance(params[k], np.ndarray)))
            names[EVENTS] = file_name(EVENTS)
            self._write_shared(digest, pair_id, tmp / names[EVENTS],
                               lambda p: events_file.save_events(p, stream, params))
        names[META] = file_name(META)
        full = {"pair_id": pair_id, "format_version": 1,
                **{k: v for k, v in row.items() if k != "pair_id"}}
        full["files"] = {k: f"{parent}/{pair_id}/{v}" for k, v in sorted(names.items())}
        (tmp / names[META]).write_text(to_json({**full, **files.meta}, indent=2) + "\n")
        return self._publish(tmp, parent, full)

    def write_members(self, row: dict, members: Mapping[str, bytes], *, overrides: bool = False) -> dict:
        """Write one format-2 pair given as its members atomically and append its manifest row.

        Args:
            row: as :meth:`write_pair`'s.
            members: member name → bytes: ``codec.encode_pair``'s, or a format-2 pair's members
                read from another dataset (``convert`` copies them). The members the pairs of a
                source share (``format.SHARED_MEMBERS``) are stored once: hard-linked to an
                earlier pair's file of the same bytes in the folder layout, staged once in the
                shard layout.
            overrides: whether a derived array is stored as it is (counted in ``overrides``).

        Returns:
            the manifest row as written.
        """
        if self.format_version != 2:
            raise ValueError(f"write_members writes format-2 pairs; this writer writes format {self.format_version}")
        pair_id = row["pair_id"]
        parent = PAIRS_DIR if row.get("kept", True) else REJECTED_DIR
        full = {"pair_id": pair_id, "format_version": 2,
                **{k: v for k, v in row.items() if k not in ("pair_id", "format_version", "files")}}
        if self.store is not None:
            full["files"] = {Path(name).stem: name for name in members}
            return self._stage(parent, full, members, overrides=overrides)
        tmp = self.out / TMP_DIR / pair_id
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for name, data in members.items():
            if name in SHARED_MEMBERS:
                self._write_shared(content_digest("member", name, np.frombuffer(data, np.uint8)), pair_id, tmp / name,
                                   lambda p, d=data: write_member(p, d))
            else:
                write_member(tmp / name, data)
        full["files"] = {Path(name).stem: f"{parent}/{pair_id}/{name}" for name in members}
        return self._publish(tmp, parent, full, overrides=overrides)

    def _stage(self, parent: str, full: dict, members: Mapping[str, bytes], *, overrides: bool = False) -> dict:
        """The shard layout: stage a pair's members (``ShardStore.stage``), then append its row."""
        self.store.stage(full["pair_id"], members, series=parent, shared=SHARED_MEMBERS + FORMAT1_SHARED)
        self.append_row(MANIFEST, full)
        with self._lock:
            self.finished.add(full["pair_id"])
            self.overrides += overrides
        return full

    def _publish(self, tmp: Path, parent: str, full: dict, *, overrides: int = 0) -> dict:
        """Rename a pair's finished ``.tmp`` folder into place, then append its manifest row (the
        order that makes a pair finished only when both exist)."""
        final = self.out / parent / full["pair_id"]
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        self.append_row(MANIFEST, full)
        with self._lock:
            self.finished.add(full["pair_id"])
            self.overrides += overrides
        return full

    def _write_shared(self, digest: bytes, pair_id: str, path: Path, write) -> None:
        """``write(path)``, unless a file of the same content (``digest``) was written before, in
        its pair's temporary or final folder: then a hard link to it. A write of that content in
        progress on another thread is waited for, so a source's shared files are stored once."""
        with self._lock:
            earlier, pending = self._written.get(digest), self._writing.get(digest)
            mine = earlier is None and pending is None
            if mine:
                self._writing[digest] = threading.Event()
        if pending is not None:
            pending.wait()
            with self._lock:
                earlier = self._written.get(digest)
        try:
            if not mine and earlier is not None and self._link(earlier, path):
                return
            write(path)  # first of its content, or its earlier file is gone, or links fail here
            with self._lock:
                self._written[digest] = (pair_id, path.name)
                self._written.move_to_end(digest)
                while len(self._written) > self.LINKED_RECENT:
                    self._written.popitem(last=False)
        finally:
            if mine:
                with self._lock:
                    self._writing.pop(digest).set()

    def _link(self, earlier: tuple[str, str], path: Path) -> bool:
        pair_id, file_name = earlier
        for parent in (TMP_DIR, PAIRS_DIR, REJECTED_DIR):  # in that order: the folder is renamed once
            try:
                os.link(self.out / parent / pair_id / file_name, path)
                return True
            except OSError:
                continue
        return False

    def discard(self, row: Mapping[str, Any]) -> None:
        """Record a pair that was computed but not written (``reason``: overlap or verify)."""
        self.append_row(DISCARDED, {"format_version": self.format_version, **row})
        with self._lock:
            self.finished.add(row["pair_id"])

    def record_failure(self, source: str, stage: str, reason: str) -> None:
        """Append a failure row: which input, at which stage, why (one line)."""
        self.append_row(FAILURES, {"source": str(source), "stage": stage, "reason": reason})




# The format-1 files every pair of a source image has with the same bytes (the folder layout
# hard-links them); format 2's are format.SHARED_MEMBERS.
FORMAT1_SHARED = ("image0.png", "image0_ir.png", "image0_event.png", "events0.npz")


def format1_members(row: Mapping[str, Any], files: PairFiles) -> tuple[dict, dict[str, bytes]]:
    """A format-1 pair as the shard layout stores it: (its manifest row, member name → bytes).
    The members are the files of its folder in the folder layout, byte for byte, but for
    meta.json, whose ``files`` give the member names rather than paths (the shard's index says
    where they are). Format 2's members are ``codec.encode_pair``'s, the same in both layouts."""
    members: dict[str, bytes] = {}
    for name, image in files.images.items():
        members[file_name(name)] = png_bytes(image, file_name(name))
    for name, array in files.arrays.items():
        members[file_name(name)] = npy_bytes(array)
    if files.events is not None:
        members[file_name(EVENTS)] = events_file.events_bytes(*files.events)
    names = {Path(n).stem: n for n in members} | {META: file_name(META)}
    full = {"pair_id": row["pair_id"], "format_version": 1,
            **{k: v for k, v in row.items() if k != "pair_id"}}
    full["files"] = dict(sorted(names.items()))
    members[file_name(META)] = (to_json({**full, **files.meta}, indent=2) + "\n").encode("utf-8")
    return full, members
