"""Leakage guard: exclude lists at discovery, and a perceptual-hash check across splits.

The paper builds its train and test splits from different photo collections; a photo (or a
resized, recompressed copy of it) in both would leak test scenes into training. Two tools:

* ``--exclude FILE``: one entry a line, ``#`` comments and blank lines ignored. An entry is
  ``sha256:HEX`` (or 64 bare hex digits): the sha256 of the photo file's bytes; ``phash:HEX``
  (or 16 bare hex digits): a perceptual hash, matching photos within ``PHASH_THRESHOLD`` bits;
  anything else is a path: relative to INPUT (with or without suffix: ``sub/a.jpg``, ``sub/a``),
  absolute, or a sample id (``demo/scene-001``). Excluded inputs are recorded in failures.jsonl
  with stage ``exclude`` and counted apart (provenance ``counts.excluded``).
* :func:`check_leakage` (``anymatch-warp leakage A B``): pHashes of the source images of A and
  B (datasets: each sample's image0.png; folders: each photo's centre square crop, the region
  a render keeps) compared pairwise; pairs within the threshold are collisions.

pHash (the ``imagehash.phash`` recipe): grey (ITU-R 601 luma) → 32×32 (area resampling) →
2D DCT-II → the 8×8 lowest frequencies (DC included) → bit = coefficient > their median: 64
bits, the first row's first coefficient in the top bit. Two copies of one photo (resized,
JPEG-recompressed) land within a few bits; unrelated photos differ in about 32. The default
threshold, 10 bits of 64, is the usual near-duplicate cut-off for this hash.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from anymatch_warp.data.codec import read_pair
from anymatch_warp.data.format import MANIFEST, read_manifest
from anymatch_warp.data.shards import SHARDS_DIR, is_shard_layout
from anymatch_warp.errors import InputError, ShapeError
from anymatch_warp.hashing import file_sha256
from anymatch_warp.stages.sources import find_inputs, read_image

PHASH_THRESHOLD = 10
_HEX64 = re.compile(r"^(sha256:)?([0-9a-fA-F]{64})$")
_HEX16 = re.compile(r"^(phash:)?([0-9a-fA-F]{16})$")


def _dct_matrix(n: int) -> np.ndarray:
    """(n, n) float64 unnormalised DCT-II basis: C[k, i] = cos(π k (2i + 1) / 2n)."""
    k, i = np.mgrid[:n, :n]
    return np.cos(np.pi * k * (2 * i + 1) / (2 * n))


_DCT32 = _dct_matrix(32)


def phash(image: np.ndarray) -> int:
    """The 64-bit perceptual hash of an image (module docstring).

    Args:
        image: (H, W, 3) uint8 RGB or (H, W) uint8 grey, H, W >= 1.

    Returns:
        an int in [0, 2**64).
    """
    import cv2

    a = np.asarray(image)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)) or 0 in a.shape:
        raise ShapeError("image", "(H, W, 3) or (H, W) uint8", f"{a.shape} {a.dtype}")
    grey = a.astype(np.float64) if a.ndim == 2 else a.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    small = cv2.resize(grey.astype(np.float32), (32, 32), interpolation=cv2.INTER_AREA).astype(np.float64)
    low = (_DCT32 @ small @ _DCT32.T)[:8, :8]
    bits = (low > np.median(low)).ravel()
    return sum(1 << (63 - int(i)) for i in np.flatnonzero(bits))  # Python ints: bit 63 must not overflow


def hamming(a: int, b: int) -> int:
    """Number of differing bits of two hashes."""
    return (int(a) ^ int(b)).bit_count()


def centre_square(image: np.ndarray) -> np.ndarray:
    """The centre square crop (side = the shorter side) of (H, W[, 3]) image, as the renderer crops."""
    h, w = image.shape[:2]
    s = min(h, w)
    y0, x0 = (h - s) // 2, (w - s) // 2
    return image[y0 : y0 + s, x0 : x0 + s]


# ---- exclude lists ---------------------------------------------------------------------------


@dataclass
class ExcludeList:
    """A parsed exclude file: ``paths`` (entries as written), ``sha256`` (hex digests) and
    ``phashes`` (64-bit ints), each mapped to its line number for the record."""

    source: str
    paths: dict[str, int] = field(default_factory=dict)
    sha256: dict[str, int] = field(default_factory=dict)
    phashes: dict[int, int] = field(default_factory=dict)


def read_exclude_list(path: str | Path) -> ExcludeList:
    """Parse an exclude file (module docstring). Raises InputError when it cannot be read."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(p, f"cannot read the exclude list ({getattr(exc, 'strerror', None) or exc})") from None
    ex = ExcludeList(str(p))
    for number, raw in enumerate(text.splitlines(), 1):
        line = re.sub(r"(^|\s)#.*$", "", raw).strip()  # a comment starts at a '#' after a space
        if not line:
            continue
        if m := _HEX64.match(line):
            ex.sha256.setdefault(m.group(2).lower(), number)
        elif m := _HEX16.match(line):
            ex.phashes.setdefault(int(m.group(2), 16), number)
        else:
            ex.paths.setdefault(line, number)
    return ex


def apply_exclusions(items: Sequence, exclude: ExcludeList, input_spec: str, *, max_pixels: int = 100_000_000,
                     threshold: int = PHASH_THRESHOLD) -> tuple[list, list[tuple]]:
    """Split render work items into (kept, excluded) by an exclude list.

    Args:
        items: ``render.WorkItem``s (``key``, ``source``; files have ``item.image_path``).
        exclude: :func:`read_exclude_list`'s result. input_spec: INPUT (relative paths are under it).
        max_pixels: decoding limit for pHash entries. threshold: pHash Hamming distance.

    Returns:
        (kept items, [(item, reason)]). Hashes are computed only when the list has hash entries;
        a photo that cannot be read is kept (the render reports it).
    """
    from anymatch_warp.stages.sources import read_image

    root = Path(input_spec) if Path(input_spec).is_dir() else Path(input_spec).parent
    wanted_paths = {}
    for entry, number in exclude.paths.items():
        wanted_paths.setdefault(entry, number)
        p = Path(entry) if Path(entry).is_absolute() else root / entry
        wanted_paths.setdefault(str(p.resolve()), number)
    kept, excluded = [], []
    for w in items:
        image_path = getattr(w.item, "image_path", None)
        names = [w.key, w.source]
        if image_path is not None:
            rel = Path(image_path).resolve()
            names += [str(rel)]
            try:
                names.append(Path(image_path).relative_to(root).as_posix())
            except ValueError:
                pass
        hit = next((n for n in names if n in wanted_paths), None)
        reason = f"on the exclude list {exclude.source} line {wanted_paths[hit]} (path)" if hit else None
        if reason is None and image_path is not None and exclude.sha256:
            try:
                digest = file_sha256(image_path)
            except OSError:
                digest = None
            if digest in exclude.sha256:
                reason = f"on the exclude list {exclude.source} line {exclude.sha256[digest]} (sha256)"
        if reason is None and image_path is not None and exclude.phashes:
            try:
                h = phash(centre_square(read_image(image_path, max_pixels=max_pixels)))
            except (InputError, OSError):
                h = None
            if h is not None:
                near = [(hamming(h, e), n) for e, n in exclude.phashes.items() if hamming(h, e) <= threshold]
                if near:
                    d, number = min(near)
                    reason = f"on the exclude list {exclude.source} line {number} (pHash, {d} bits apart)"
        if reason is None:
            kept.append(w)
        else:
            excluded.append((w, reason))
    return kept, excluded


# ---- the cross-split check --------------------------------------------------------------------


@dataclass
class HashedImage:
    """One source image of a split: ``name`` (sample id or file), ``path`` hashed, ``phash``."""

    name: str
    path: str
    phash: int


@dataclass
class Collision:
    """Image ``a`` of split A and ``b`` of split B within ``distance`` bits."""

    a: HashedImage
    b: HashedImage
    distance: int


def split_images(location: str | Path, *, max_pixels: int = 100_000_000) -> tuple[list[HashedImage], list[InputError]]:
    """pHash every source image of a split.

    Args:
        location: a dataset folder (has manifest.jsonl: each sample's image0.png, the crop it
            was rendered from), a folder of photos (searched recursively) or one photo.

    Returns:
        (hashed images, unreadable files).
    """
    loc = Path(location)
    out, failures = [], []
    if (loc / MANIFEST).is_file():
        seen, shards = set(), is_shard_layout(loc)
        for row in sorted(read_manifest(loc), key=lambda r: r["pair_id"]):
            sample = row.get("sample_id", row["pair_id"])
            if sample in seen or "image0" not in row.get("files", {}):
                continue
            seen.add(sample)
            # in the shard layout, files name members of a shard: read_pair finds them
            path = loc / SHARDS_DIR / f"{row['pair_id']}.image0.png" if shards else loc / row["files"]["image0"]
            try:
                out.append(HashedImage(sample, str(path), phash(read_pair(loc, row, ["image0"])["image0"])))
            except InputError as exc:
                failures.append(exc)
        return out, failures
    items, failures = find_inputs(loc, rgbd=False)
    for it in items:
        try:
            out.append(HashedImage(it.key, str(it.image_path),
                                   phash(centre_square(read_image(it.image_path, max_pixels=max_pixels)))))
        except InputError as exc:
            failures.append(exc)
    return out, failures


def find_collisions(a: Sequence[HashedImage], b: Sequence[HashedImage], *, threshold: int = PHASH_THRESHOLD,
                    chunk: int = 4096) -> list[Collision]:
    """Every (a, b) pair whose pHashes are within ``threshold`` bits, sorted by distance.

    Exhaustive (|A|·|B| XOR + popcount in numpy, ``chunk`` rows of A at a time), ≈ 1e8
    comparisons/s (docs/SCALING.md §4).
    """
    if not a or not b:
        return []
    ha = np.array([x.phash for x in a], np.uint64)
    hb = np.array([x.phash for x in b], np.uint64)
    found = []
    for start in range(0, len(ha), chunk):
        d = np.bitwise_count(ha[start : start + chunk, None] ^ hb[None, :])
        for i, j in zip(*np.nonzero(d <= threshold)):
            found.append(Collision(a[start + i], b[j], int(d[i, j])))
    return sorted(found, key=lambda c: (c.distance, c.a.name, c.b.name))


def check_leakage(split_a: str | Path, split_b: str | Path, *, threshold: int = PHASH_THRESHOLD,
                  max_pixels: int = 100_000_000) -> tuple[list[Collision], list[InputError], tuple[int, int]]:
    """Collisions between two splits (:func:`split_images` of each, :func:`find_collisions`).

    Returns:
        (collisions, unreadable files of either split, (images in A, images in B)).
    """
    a, fa = split_images(split_a, max_pixels=max_pixels)
    b, fb = split_images(split_b, max_pixels=max_pixels)
    return find_collisions(a, b, threshold=threshold), fa + fb, (len(a), len(b))


def exclude_lines(collisions: Iterable[Collision]) -> list[str]:
    """Exclude-list lines (``phash:HEX  # name``) for split B's side of the collisions."""
    seen, lines = set(), []
    for c in collisions:
        if c.b.phash not in seen:
            seen.add(c.b.phash)
            lines.append(f"phash:{c.b.phash:016x}  # {c.b.name} ~ {c.a.name} ({c.distance} bits)")
    return lines
