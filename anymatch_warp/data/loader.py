"""Training data from an anymatch-warp OUT folder: a torch ``Dataset`` with LoFTR's MegaDepth keys.

    from torch.utils.data import DataLoader
    from anymatch_warp.data.loader import AnymatchPairs, LoaderConfig, PairFilter

    ds = AnymatchPairs("OUT", LoaderConfig(modalities={"rgb": 0.5, "ir": 0.5}, resize=320, crop=(256, 256)))
    for epoch in range(n_epochs):
        ds.set_epoch(epoch)                      # before the epoch's iterator is made
        for batch in DataLoader(ds, batch_size=8, shuffle=True, num_workers=4): ...

Every sample (``AnymatchPairs.__getitem__``) is a dict of:

    image0:   (C, H0, W0) float32 in [0, 1], view 0 in modality ``modality0``; C = 3 (RGB; a
              grey file is replicated) or 1 with ``grayscale`` (BT.601 luma, as cv2's RGB2GRAY).
    image1:   (C, H1, W1) float32 in [0, 1], the RGB of view 1 (after inpainting).
    depth0:   (H0, W0) float32 z-depth of view 0, 0 = no value.
    depth1:   (H1, W1) float32 z-depth of view 1, 0 = no value (in holes).
    valid0:   (H0, W0) bool, depth0 > 0.
    valid1:   (H1, W1) bool, True where image1 is reprojected from view 0, False where inpainted.
    K0, K1:   (3, 3) float32 intrinsics in pixels of the *returned* images (resize/crop applied),
              OpenCV convention: pixel (row i, column j) is centred at (x = j, y = i).
    T_0to1:   (4, 4) float32, X1 = R·X0 + t (camera-0 points to camera 1, OpenCV axes).
    T_1to0:   (4, 4) float32, its inverse.
    pair_names: (str, str), the image files of view 0 and view 1 relative to OUT.
    modality0: str, one of MODALITIES.
    pair_id:  str.
    pck:      float, the verification PCK stored in the manifest; NaN where it was null.
    overlap0: float, visible view-0 pixels over view-0 pixels with depth.
    with ``corr=True`` also:
    corr1to0: (H1, W1, 2) float32, for each view-1 pixel its source (x, y) in the returned image0's
              pixel frame (may lie outside image0 after a crop); NaN where none.
    corr0to1: (H0, W0, 2) float32, where each view-0 pixel lands in the returned image1's frame;
              NaN where none.

A pair of the homography-synthesis baseline (``render --synthesis homography``; its record's
``synthesis`` is "homography") has no depth, intrinsics or pose: its sample has no ``depth0``,
``depth1``, ``K0``, ``K1``, ``T_0to1``, ``T_1to0`` and instead:

    H_0to1:   (3, 3) float32 homography, pixels of the returned image0 → pixels of the returned
              image1 (resize/crop applied: A1·H·A0⁻¹).
    valid0:   (H0, W0) bool, True where H sends the pixel in front (w > 0): every view-0 pixel
              has its ground truth H·p.
    synthesis: "homography".

The other keys are as above. One OUT holds one synthesis; to mix both in a batch, collate them apart.

Resizing scales by (sx, sy) = (W'/W, H'/H) around pixel centres, so a point (x, y) maps to
(sx·(x + 0.5) − 0.5, sy·(y + 0.5) − 0.5); cropping at (top, left) subtracts (left, top). Both are a
3×3 matrix A with K' = A·K. Images are resampled with cv2 (area when shrinking, bilinear when
enlarging); depth, masks and correspondences by the nearest source pixel (no blending across
depth edges). docs/LOADER.md describes the same, with the exporters of ``anymatch_warp.data.export``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from anymatch_warp.config import config_from_dict
from anymatch_warp.data.codec import meta_matrices, read_pair
from anymatch_warp.data.format import MODALITIES, MODALITY_FILES, PairRecord, read_pairs
from anymatch_warp.errors import ConfigError, InputError

# ---------------------------------------------------------------------------------------------
# Choosing pairs


def _range(name: str, value: Any) -> tuple[float, float] | None:
    if value is None:
        return None
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: expected a range (low, high) or null, got {value!r}") from None
    if math.isnan(lo) or math.isnan(hi) or lo > hi:
        raise ConfigError(f"{name}: expected low ≤ high, got {value!r}")
    return lo, hi


@dataclass(frozen=True)
class PairFilter:
    """Which manifest rows to use. Ranges are inclusive (low, high); None means no bound.

    kept: True = only pairs that passed verification, False = only rejected ones, None = all.
    pck: range of the stored PCK; a pair whose pck is null fails any pck range.
    overlap0, overlap1: ranges of the two overlap ratios.
    """

    kept: bool | None = True
    pck: tuple[float, float] | None = None
    overlap0: tuple[float, float] | None = None
    overlap1: tuple[float, float] | None = None

    def __post_init__(self):
        if self.kept not in (True, False, None):
            raise ConfigError(f"kept: expected true, false or null, got {self.kept!r}")
        for name in ("pck", "overlap0", "overlap1"):
            object.__setattr__(self, name, _range(name, getattr(self, name)))

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "PairFilter":
        """Build from a mapping, rejecting unknown keys (ConfigError)."""
        return config_from_dict(cls, values, "filter")

    def accepts(self, record: PairRecord) -> bool:
        if self.kept is not None and record.kept != self.kept:
            return False
        if self.pck is not None and (record.pck is None or not self.pck[0] <= record.pck <= self.pck[1]):
            return False
        for name in ("overlap0", "overlap1"):
            bounds = getattr(self, name)
            if bounds is not None and not bounds[0] <= getattr(record, name) <= bounds[1]:
                return False
        return True


def select_pairs(records: Sequence[PairRecord], pair_filter: PairFilter = PairFilter(),
                 modalities: Sequence[str] = ()) -> list[PairRecord]:
    """The records ``pair_filter`` accepts that have a view-0 file for every one of ``modalities``."""
    return [r for r in records if pair_filter.accepts(r) and all(MODALITY_FILES[m] in r.files for m in modalities)]


# ---------------------------------------------------------------------------------------------
# Geometry of resize and crop


def resize_matrix(size_in: tuple[int, int], size_out: tuple[int, int]) -> np.ndarray:
    """A (3, 3) float64 mapping pixel coordinates of an (H, W) image to those of its resize to
    (H', W') with pixel centres kept: x' = sx·(x + 0.5) − 0.5, sx = W'/W (same for y)."""
    (h, w), (h2, w2) = size_in, size_out
    sx, sy = w2 / w, h2 / h
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def crop_matrix(top: int, left: int) -> np.ndarray:
    """A (3, 3) float64 mapping pixel coordinates to those of a crop starting at (top, left)."""
    return np.array([[1.0, 0.0, -float(left)], [0.0, 1.0, -float(top)], [0.0, 0.0, 1.0]])


def nearest_indices(size_in: tuple[int, int], size_out: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Row and column source indices, (H',) and (W',) int64, of the pixel nearest to each output
    pixel centre under ``resize_matrix`` (cv2's INTER_NEAREST is off by half a pixel)."""
    (h, w), (h2, w2) = size_in, size_out
    rows = np.minimum(np.floor((np.arange(h2) + 0.5) * h / h2).astype(np.int64), h - 1)
    cols = np.minimum(np.floor((np.arange(w2) + 0.5) * w / w2).astype(np.int64), w - 1)
    return rows, cols


def transform_points(A: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(…, 2) pixel coordinates through the affine (3, 3) ``A``; NaN stays NaN."""
    return points @ A[:2, :2].T.astype(points.dtype) + A[:2, 2].astype(points.dtype)


@dataclass
class ViewTransform:
    """The resize then crop of one view: ``A`` (3, 3) float64 with K' = A·K, and the nearest-pixel
    indices that resample per-pixel maps (depth, masks, correspondences)."""

    size_in: tuple[int, int]
    resized: tuple[int, int]
    top: int
    left: int
    size_out: tuple[int, int]

    @property
    def A(self) -> np.ndarray:
        return crop_matrix(self.top, self.left) @ resize_matrix(self.size_in, self.resized)

    def image(self, image: np.ndarray) -> np.ndarray:
        """(H, W[, C]) uint8 → (H', W'[, C]) uint8."""
        if self.resized != self.size_in:
            shrink = self.resized[0] * self.resized[1] < self.size_in[0] * self.size_in[1]
            image = cv2.resize(image, self.resized[::-1], interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        return self._crop(image)

    def nearest(self, values: np.ndarray) -> np.ndarray:
        """(H, W, ...) any dtype → (H', W', ...) by the nearest source pixel."""
        if self.resized != self.size_in:
            rows, cols = nearest_indices(self.size_in, self.resized)
            values = values[rows[:, None], cols[None, :]]
        return self._crop(values)

    def _crop(self, a: np.ndarray) -> np.ndarray:
        (h, w) = self.size_out
        return np.ascontiguousarray(a[self.top : self.top + h, self.left : self.left + w])


# ---------------------------------------------------------------------------------------------
# The dataset


def _size(name: str, value: Any) -> tuple[int, int] | None:
    if value is None:
        return None
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        value = (value, value)
    try:
        h, w = value
        if isinstance(h, bool) or isinstance(w, bool) or int(h) != h or int(w) != w:
            raise ValueError
        h, w = int(h), int(w)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: expected an int or (height, width), got {value!r}") from None
    if h < 1 or w < 1:
        raise ConfigError(f"{name}: expected sizes ≥ 1, got {value!r}")
    return h, w


@dataclass(frozen=True)
class LoaderConfig:
    """Options of ``AnymatchPairs``.

    modalities: the view-0 modalities to sample (view 1 is always RGB): a sequence (equal
        weights) or a mapping name → weight (relative, ≥ 0, summing > 0). Each sample's modality is
        drawn from the weights by a generator seeded from (seed, epoch, index), so a run is the
        same for any worker count or order. Pairs lacking a file of any listed modality are left out.
    resize: None, an int (square) or (height, width): both views are resized to it first.
    crop: None or (height, width): then cropped to it (must fit in the resized size).
    crop_mode: "center", or "random" (an offset per view, drawn from the same generator).
    grayscale: 1-channel images (BT.601 luma) instead of 3-channel RGB.
    corr: also return ``corr1to0`` and ``corr0to1``.
    filter: a PairFilter (or a mapping of its keys).
    seed: the run seed of the modality and crop draws.
    """

    modalities: Any = ("rgb",)
    resize: Any = None
    crop: Any = None
    crop_mode: str = "center"
    grayscale: bool = False
    corr: bool = False
    filter: Any = PairFilter()
    seed: int = 0

    def __post_init__(self):
        m = self.modalities
        if isinstance(m, str):
            m = (m,)
        weights = dict(m) if isinstance(m, Mapping) else {name: 1.0 for name in m}
        unknown = sorted(set(weights) - set(MODALITIES))
        if not weights or unknown:
            raise ConfigError(f"modalities: expected some of {list(MODALITIES)}, got {self.modalities!r}")
        try:
            values = [float(w) for w in weights.values()]
        except (TypeError, ValueError):
            raise ConfigError(f"modalities: weights must be numbers, got {self.modalities!r}") from None
        if any(not math.isfinite(w) or w < 0 for w in values) or sum(values) <= 0:
            raise ConfigError(f"modalities: weights must be finite, ≥ 0 and not all 0, got {self.modalities!r}")
        ordered = tuple((name, float(weights[name])) for name in MODALITIES if name in weights)
        object.__setattr__(self, "modalities", ordered)
        object.__setattr__(self, "resize", _size("resize", self.resize))
        object.__setattr__(self, "crop", _size("crop", self.crop))
        if self.crop_mode not in ("center", "random"):
            raise ConfigError(f"crop_mode: expected 'center' or 'random', got {self.crop_mode!r}")
        if isinstance(self.filter, Mapping):
            object.__setattr__(self, "filter", PairFilter.from_dict(self.filter))
        elif not isinstance(self.filter, PairFilter):
            raise ConfigError(f"filter: expected a PairFilter or a mapping, got {type(self.filter).__name__}")
        if self.resize is not None and self.crop is not None and (self.crop[0] > self.resize[0]
                                                                  or self.crop[1] > self.resize[1]):
            raise ConfigError(f"crop {self.crop} does not fit in resize {self.resize}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ConfigError(f"seed: expected an integer ≥ 0, got {self.seed!r}")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "LoaderConfig":
        """Build from a mapping (e.g. parsed YAML), rejecting unknown keys (ConfigError)."""
        return config_from_dict(cls, values, "loader")


def _gray(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB → (H, W) uint8 BT.601 luma (cv2's RGB2GRAY)."""
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def read_meta(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K0, K1 (3, 3) and T_0to1 (4, 4), float64, from a pair's meta.json file."""
    try:
        meta = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise InputError(path, f"not a readable meta.json with K0, K1, T_0to1 ({type(e).__name__}: {e})") from None
    return meta_matrices(meta, path)


def meta_homography(meta: Mapping[str, Any], where: Any) -> np.ndarray:
    """H_0to1 (3, 3) float64 from a homography pair's meta.json content."""
    try:
        H = np.asarray(meta["H_0to1"], np.float64)
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(where, f"not a readable meta.json with H_0to1 ({type(e).__name__}: {e})") from None
    if H.shape != (3, 3) or not np.all(np.isfinite(H)):
        raise InputError(where, f"expected a finite (3, 3) H_0to1, got shape {H.shape}")
    return H


def _image1_file(record: PairRecord) -> str:
    """image1's file (format 1), or the member it is derived with (format 2's image1_fill)."""
    return record.files.get("image1", record.files.get("image1_fill"))


def _to_chw(image: np.ndarray) -> torch.Tensor:
    """(H, W[, C]) uint8 → (C, H, W) float32 in [0, 1] (x / 255), contiguous."""
    if image.ndim == 2:
        return torch.from_numpy(image).float().div_(255.0)[None]
    # each channel converted straight into its plane: one pass, no float (H, W, C) to transpose
    out = torch.empty((image.shape[2], *image.shape[:2]), dtype=torch.float32)
    for k, plane in enumerate(cv2.split(image)):
        out[k].copy_(torch.from_numpy(plane))
    return out.div_(255.0)


class AnymatchPairs(Dataset):
    """A map-style torch Dataset over an anymatch-warp OUT folder (see the module docstring for
    every key of a sample). ``len`` is the number of pairs the filter and modalities keep;
    ``records`` lists them; ``skipped`` counts the manifest rows left out."""

    def __init__(self, root: str | Path, config: LoaderConfig | Mapping[str, Any] = LoaderConfig()):
        self.root = Path(root)
        self.config = config if isinstance(config, LoaderConfig) else LoaderConfig.from_dict(config)
        names = [m for m, _ in self.config.modalities]
        weights = np.array([w for _, w in self.config.modalities])
        # A zero weight never draws its modality, so its files are not required.
        required = [m for m, w in self.config.modalities if w > 0]
        every = read_pairs(self.root)
        self.records = select_pairs(every, self.config.filter, required)
        self.skipped = len(every) - len(self.records)
        self._names = names
        self._cdf = np.cumsum(weights / weights.sum())
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Use ``epoch``'s draws (modality, random crop). Call before creating the epoch's
        DataLoader iterator: workers copy the dataset when the iterator starts."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.records)

    def generator(self, index: int) -> np.random.Generator:
        """The generator of sample ``index`` in the current epoch."""
        return np.random.default_rng([self.config.seed, self.epoch, index])

    def modality_of(self, index: int) -> str:
        """The view-0 modality sample ``index`` gets in the current epoch (the first draw of its generator)."""
        return self._draw(self.generator(index))

    def _draw(self, rng: np.random.Generator) -> str:
        k = int(np.searchsorted(self._cdf, rng.random() * self._cdf[-1], side="right"))
        return self._names[min(k, len(self._names) - 1)]

    def _view_transform(self, size_in: tuple[int, int], rng: np.random.Generator) -> ViewTransform:
        resized = self.config.resize or size_in
        crop = self.config.crop
        if crop is None:
            return ViewTransform(size_in, resized, 0, 0, resized)
        if crop[0] > resized[0] or crop[1] > resized[1]:
            raise InputError(self.root, f"crop {crop} does not fit in images of size {resized}")
        if self.config.crop_mode == "random":
            top, left = int(rng.integers(0, resized[0] - crop[0] + 1)), int(rng.integers(0, resized[1] - crop[1] + 1))
        else:
            top, left = (resized[0] - crop[0]) // 2, (resized[1] - crop[1]) // 2
        return ViewTransform(size_in, resized, top, left, crop)

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} pairs")
        index %= len(self)
        record = self.records[index]
        rng = self.generator(index)
        modality = self._draw(rng)
        gray = self.config.grayscale
        image_name = MODALITY_FILES[modality]
        homography = record.synthesis == "homography"  # no depth, intrinsics or pose: H_0to1
        wanted = [image_name, "image1", "valid1", "meta"] + ([] if homography else ["depth0", "depth1"])
        if self.config.corr:
            wanted += ["corr1to0", "corr0to1"]
        a = read_pair(self.root, record, wanted)  # either format: the files, or format 2's derivation
        image0, image1 = (_gray(a[n]) if gray else a[n] for n in (image_name, "image1"))
        s0, s1 = image0.shape[:2], image1.shape[:2]
        where = f"{self.root / 'pairs' / record.pair_id}"
        shapes = [("valid1", s1)] + ([] if homography else [("depth0", s0), ("depth1", s1)])
        if self.config.corr:
            shapes += [("corr1to0", (*s1, 2)), ("corr0to1", (*s0, 2))]
        for name, want in shapes:
            if a[name].shape != want:
                raise InputError(where, f"pair {record.pair_id}: {name} has shape {a[name].shape}, expected {want}")
        if homography:
            return self._homography_sample(record, rng, modality, image0, image1, a, where)
        depth0, depth1, valid1 = a["depth0"], a["depth1"], a["valid1"]
        K0, K1, T_0to1 = meta_matrices(a["meta"], where)

        v0, v1 = self._view_transform(s0, rng), self._view_transform(s1, rng)
        A0, A1 = v0.A, v1.A
        depth0 = v0.nearest(depth0)
        sample = {
            "image0": _to_chw(v0.image(image0)),
            "image1": _to_chw(v1.image(image1)),
            "depth0": torch.from_numpy(depth0),
            "depth1": torch.from_numpy(v1.nearest(depth1)),
            "valid0": torch.from_numpy(depth0 > 0),
            "valid1": torch.from_numpy(v1.nearest(valid1)),
            "K0": torch.from_numpy((A0 @ K0).astype(np.float32)),
            "K1": torch.from_numpy((A1 @ K1).astype(np.float32)),
            "T_0to1": torch.from_numpy(T_0to1.astype(np.float32)),
            "T_1to0": torch.from_numpy(np.linalg.inv(T_0to1).astype(np.float32)),
            "pair_names": (record.files[image_name], _image1_file(record)),
            "modality0": modality,
            "pair_id": record.pair_id,
            "pck": float("nan") if record.pck is None else record.pck,
            "overlap0": record.overlap0,
        }
        if self.config.corr:
            corr1to0, corr0to1 = a["corr1to0"], a["corr0to1"]
            sample["corr1to0"] = torch.from_numpy(transform_points(A0, v1.nearest(corr1to0)))
            sample["corr0to1"] = torch.from_numpy(transform_points(A1, v0.nearest(corr0to1)))
        return sample

    def _homography_sample(self, record: PairRecord, rng: np.random.Generator, modality: str, image0: np.ndarray,
                           image1: np.ndarray, a: Mapping[str, Any], where: str) -> dict[str, Any]:
        """The sample of a homography pair (the module docstring's keys) from its arrays ``a``."""
        s0, s1 = image0.shape[:2], image1.shape[:2]
        valid1 = a["valid1"]
        H = meta_homography(a["meta"], where)
        v0, v1 = self._view_transform(s0, rng), self._view_transform(s1, rng)
        A0, A1 = v0.A, v1.A
        H_out = A1 @ H @ np.linalg.inv(A0)
        h0, w0 = v0.size_out
        ys, xs = np.mgrid[0:h0, 0:w0]
        valid0 = H_out[2, 0] * xs + H_out[2, 1] * ys + H_out[2, 2] > 0
        sample = {
            "image0": _to_chw(v0.image(image0)),
            "image1": _to_chw(v1.image(image1)),
            "valid0": torch.from_numpy(valid0),
            "valid1": torch.from_numpy(v1.nearest(valid1)),
            "H_0to1": torch.from_numpy((H_out / H_out[2, 2]).astype(np.float32)),
            "pair_names": (record.files[MODALITY_FILES[modality]], _image1_file(record)),
            "modality0": modality,
            "pair_id": record.pair_id,
            "pck": float("nan") if record.pck is None else record.pck,
            "overlap0": record.overlap0,
            "synthesis": "homography",
        }
        if self.config.corr:
            corr1to0, corr0to1 = a["corr1to0"], a["corr0to1"]
            sample["corr1to0"] = torch.from_numpy(transform_points(A0, v1.nearest(corr1to0)))
            sample["corr0to1"] = torch.from_numpy(transform_points(A1, v0.nearest(corr0to1)))
        return sample
