"""Image matchers behind one small protocol, for the SGCV filter and for evaluation.

    matcher = make_matcher("sift")               # or "kornia-sift", "dis", "loftr", "roma", "command"
    m = matcher.match(image0, image1)           # Matches(kpts0, kpts1, confidence)

Every backend returns :class:`Matches` in the project's pixel convention: the centre of the
pixel at row i, column j is (x=j, y=i), in the pixel frame of the image as it was passed in
(backends that resize or crop map their coordinates back). ``matcher.name`` is recorded in
metadata beside each verdict.

Backends:
    - ``"sift"`` (:class:`SiftMatcher`), the SGCV default: OpenCV SIFT with Lowe's ratio test
      (and a mutual check). It needs no weights and, being a global feature matcher, finds the
      correspondences of the paper's view ranges (tens to hundreds of pixels of motion, zoom up
      to ~3×); on the demo scenes at 512² it judges 15 of 16 pairs consistent (PCK@5 0.80–1.0)
      where DIS judges 6.
    - ``"kornia-sift"`` (:class:`KorniaSiftMatcher`): SIFT on torch through kornia, with the
      same ratio test and mutual check, no weights; :meth:`KorniaSiftMatcher.match_batch` matches
      B pairs per call on the CPU or a GPU (``stages.sgcv.sgcv_batch`` scores them there too).
      Its SGCV verdicts agree with ``"sift"``'s on most pairs (``benchmarks/bench_sgcv.py``).
    - ``"dis"`` (:class:`DisFlowMatcher`): OpenCV's dense DIS optical flow sampled on a grid,
      kept where forward and backward flow agree. Dense like RoMa, but an optical flow: it
      fails on large displacements (its PCK is then ~0 whatever the pair's quality), so it
      suits only small motions (``--difficulty easy``).
    - ``"loftr"`` (:class:`LoftrMatcher`): kornia's LoFTR with weights from a local file;
      :meth:`LoftrMatcher.match_batch` matches B pairs per network call.
    - ``"roma"`` (:class:`RomaMatcher`): RoMa through the optional ``romatch`` package, with
      weights from local files.
    - ``"command"`` (:class:`CommandMatcher`): any external program, run on two image files,
      writing a matches file.

Networks are imported lazily, weights come only from paths the user gives or from hub references
(``hf:ORG/NAME[@REV][:FILE]``) already in the Hugging Face cache (``models.hub``; never downloaded
here), and a missing or unusable weights file is a one-line :class:`~anymatch_warp.errors.ModelError`.
"""

from __future__ import annotations

import inspect
import shlex
import subprocess
import tempfile
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from anymatch_warp.errors import ConfigError, InvalidValueError, ModelError, ShapeError, one_line_reason
from anymatch_warp.hashing import content_digest
from anymatch_warp.kernels.arrays import as_rgb_uint8, device_name, is_torch, to_numpy
from anymatch_warp.models.hub import file_kind, local_weights
from anymatch_warp.models.networks import load_state_dict_file, load_torch_module, register_architecture

LOFTR_WEIGHTS = file_kind(".ckpt", ".pt", ".pth", ".safetensors")
ROMA_WEIGHTS = file_kind(".pth", ".pt", ".safetensors")


@dataclass(frozen=True)
class Matches:
    """Putative correspondences between two images.

    Attributes:
        kpts0: (N, 2) float32, pixel (x, y) in image 0; pixel centres at integer coordinates.
        kpts1: (N, 2) float32, pixel (x, y) in image 1, same convention; row k matches row k of kpts0.
        confidence: (N,) float32, the backend's score, higher is better (range backend-specific).
    """

    kpts0: np.ndarray
    kpts1: np.ndarray
    confidence: np.ndarray

    def __post_init__(self) -> None:
        # Accept empty inputs of any shape as "no match"; everything else must be exact.
        for name in ("kpts0", "kpts1"):
            a = np.asarray(getattr(self, name))
            if a.size == 0:
                a = np.zeros((0, 2), np.float32)
            if a.ndim != 2 or a.shape[1] != 2:
                raise ShapeError(name, "(N, 2)", a.shape)
            object.__setattr__(self, name, np.ascontiguousarray(a, dtype=np.float32))
        c = np.asarray(self.confidence)
        if c.size == 0:
            c = np.zeros((0,), np.float32)
        n = self.kpts0.shape[0]
        if self.kpts1.shape[0] != n:
            raise ShapeError("kpts1", f"({n}, 2) as kpts0", self.kpts1.shape)
        if c.shape != (n,):
            raise ShapeError("confidence", f"({n},) as kpts0", c.shape)
        object.__setattr__(self, "confidence", np.ascontiguousarray(c, dtype=np.float32))

    def __len__(self) -> int:
        return int(self.kpts0.shape[0])


@runtime_checkable
class Matcher(Protocol):
    """Two images in, :class:`Matches` out; ``name`` goes into metadata."""

    name: str

    def match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        """image0: (H0, W0, 3) uint8 RGB (or (H, W) gray), image1: (H1, W1, 3) → Matches."""
        ...


# ---- image intake ------------------------------------------------------------------------------


def _gray(image_rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image_rgb, cv2.COLOR_RGB2GRAY)


def _rescale_points(points: np.ndarray, scale_x: float, scale_y: float) -> np.ndarray:
    """Map pixel-centre coordinates of a resized image back to the original: x = (x' + ½)·s − ½."""
    out = np.empty_like(points, dtype=np.float32)
    out[:, 0] = (points[:, 0] + 0.5) * scale_x - 0.5
    out[:, 1] = (points[:, 1] + 0.5) * scale_y - 0.5
    return out


# ---- SIFT --------------------------------------------------------------------------------------


class SiftMatcher:
    """OpenCV SIFT keypoints, brute-force L2 descriptor matching, Lowe's ratio test.

    A match i → j is kept when the nearest descriptor distance is below ``ratio`` times the
    second nearest (Lowe 2004 suggests 0.8; lower is stricter) and, with ``mutual``, when i is
    also j's nearest neighbour in image 0. ``confidence`` = 1 − d1/d2, in (0, 1 − ratio].
    Keypoint positions are OpenCV's, whose pixel centres are at integer coordinates.

    Args:
        ratio: Lowe's ratio threshold, in (0, 1].
        mutual: also require the match to be the nearest neighbour from image 1 to image 0.
        max_keypoints: most keypoints per image (SIFT's strongest), 0 = no limit.
        contrast_threshold: SIFT's DoG contrast threshold (OpenCV default 0.04).
    """

    name = "sift"

    def __init__(self, *, ratio: float = 0.8, mutual: bool = True, max_keypoints: int = 8000,
                 contrast_threshold: float = 0.04):
        if not 0.0 < float(ratio) <= 1.0:
            raise ConfigError(f"sift ratio: expected a value in (0, 1], got {ratio!r}")
        if int(max_keypoints) < 0:
            raise ConfigError(f"sift max_keypoints: expected >= 0, got {max_keypoints!r}")
        self.ratio, self.mutual, self.max_keypoints = float(ratio), bool(mutual), int(max_keypoints)
        self._sift = cv2.SIFT_create(nfeatures=self.max_keypoints, contrastThreshold=float(contrast_threshold))
        # image0's features by content digest: the render verifies every novel view of a source
        # against the same image0, and detection is ~half of a match
        self._features0: OrderedDict[bytes, tuple] = OrderedDict()
        self._features0_lock = threading.Lock()

    FEATURES0_CACHED = 8  # image0s whose features are kept (a pool works on a few sources at once)

    def _image0_features(self, gray: np.ndarray) -> tuple:
        key = content_digest("sift-gray", gray)
        with self._features0_lock:
            if key in self._features0:
                self._features0.move_to_end(key)
                return self._features0[key]
        features = self._sift.detectAndCompute(gray, None)
        with self._features0_lock:
            self._features0[key] = features
            while len(self._features0) > self.FEATURES0_CACHED:
                self._features0.popitem(last=False)
        return features

    def match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        """image0, image1: (H, W, 3) uint8 RGB (or gray) → Matches (empty when either has < 2 keypoints)."""
        g0, g1 = _gray(as_rgb_uint8(image0, "image0")), _gray(as_rgb_uint8(image1, "image1"))
        kp0, d0 = self._image0_features(g0)
        kp1, d1 = self._sift.detectAndCompute(g1, None)
        if d0 is None or d1 is None or len(kp0) < 2 or len(kp1) < 2:
            return Matches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        bf = cv2.BFMatcher(cv2.NORM_L2)
        knn = bf.knnMatch(d0, d1, k=2)
        back = {m.queryIdx: m.trainIdx for m, in bf.knnMatch(d1, d0, k=1)} if self.mutual else None
        rows = []
        for pair in knn:
            if len(pair) < 2:
                continue
            best, second = pair
            if best.distance >= self.ratio * second.distance:
                continue
            if back is not None and back.get(best.trainIdx) != best.queryIdx:
                continue
            conf = 1.0 - best.distance / max(second.distance, 1e-12)
            rows.append((*kp0[best.queryIdx].pt, *kp1[best.trainIdx].pt, conf))
        if not rows:
            return Matches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        r = np.asarray(rows, np.float64)
        order = np.argsort(-r[:, 4], kind="stable")
        r = r[order]
        return Matches(r[:, 0:2], r[:, 2:4], r[:, 4])


# ---- SIFT on torch (kornia), batched ------------------------------------------------------------


@dataclass(frozen=True)
class BatchMatches:
    """Putative correspondences of B image pairs, padded to one tensor, on the matcher's device.

    Row k of pair b is a match when ``valid[b, k]``; other rows are padding (their values are
    unspecified). Coordinates follow :class:`Matches` (pixel centres at integer coordinates).

    Attributes:
        kpts0: (B, N, 2) float32 torch tensor, pixel (x, y) in image 0 of each pair.
        kpts1: (B, N, 2) float32 torch tensor, pixel (x, y) in image 1.
        confidence: (B, N) float32 torch tensor, higher is better.
        valid: (B, N) bool torch tensor, the rows that are matches.
    """

    kpts0: Any
    kpts1: Any
    confidence: Any
    valid: Any

    def __len__(self) -> int:
        """The number of pairs B."""
        return int(self.valid.shape[0])

    def pair(self, b: int) -> Matches:
        """Pair b's matches on the host, most confident first (ties in row order)."""
        v = self.valid[b].cpu().numpy()
        k0, k1 = self.kpts0[b].cpu().numpy()[v], self.kpts1[b].cpu().numpy()[v]
        conf = self.confidence[b].cpu().numpy()[v]
        order = np.argsort(-conf, kind="stable")
        return Matches(k0[order], k1[order], conf[order])


def _gray_batch(images: Any, name: str, device: str):
    """(B, H, W, 3) / (B, H, W, 1) / (B, H, W) uint8 or float [0, 1] (numpy or torch) →
    (B, 1, H, W) float32 gray in [0, 1] on ``device`` (BT.601 luma, as cv2's RGB2GRAY before rounding)."""
    import torch

    x = images if is_torch(images) else torch.from_numpy(np.ascontiguousarray(to_numpy(images)))
    if x.ndim == 4 and x.shape[-1] == 1:
        x = x[..., 0]
    if not (x.ndim == 3 or (x.ndim == 4 and x.shape[-1] == 3)) or min(x.shape[1:3]) < 2:
        raise ShapeError(name, "(B, H, W, 3), (B, H, W, 1) or (B, H, W) with H, W >= 2", tuple(x.shape))
    if x.dtype == torch.uint8:
        x = x.to(device).float().div_(255.0)
    elif x.is_floating_point():
        x = x.to(device=device, dtype=torch.float32)
        if not bool(torch.isfinite(x).all()):
            raise InvalidValueError(name, "float image has non-finite values")
        x = x.clamp(0.0, 1.0)
    else:
        raise ShapeError(name, "dtype uint8 or float in [0, 1]", x.dtype)
    if x.ndim == 4:
        x = x[..., 0] * 0.299 + x[..., 1] * 0.587 + x[..., 2] * 0.114
    return x[:, None].contiguous()


_SIFT_LAYERS = 3  # DoG layers per octave of kornia's SIFT scale space, as OpenCV's default nOctaveLayers


def _filled_slots(filled: Any) -> int:
    """Slots up to the last filled one of any image in the batch (B, N) bool; at least 2, so the
    ratio test's second neighbour always exists."""
    import torch

    slot = torch.arange(1, filled.shape[1] + 1, device=filled.device)
    return max(2, int((filled * slot).max()))


class KorniaSiftMatcher:
    """SIFT through kornia on torch, batched: B pairs per call, on the CPU or a GPU, no weights.

    kornia's ``SIFTFeatureScaleSpace`` (a DoG scale space with sub-pixel refinement, one
    orientation per keypoint, RootSIFT descriptors) detects up to ``max_keypoints`` keypoints
    per image, the strongest DoG responses; matching is :class:`SiftMatcher`'s rule on the
    device: a match i → j is kept when the nearest descriptor distance is below ``ratio`` times
    the second nearest and, with ``mutual``, when i is also j's nearest neighbour in image 0.
    ``confidence`` = 1 − d1/d2. Keypoints are in kornia's frame, pixel centres at integer
    coordinates, as this project's.

    On the CPU its matches are the same bits from run to run for the same batch, but not across
    batch sizes: torch's convolutions and kornia's blur pick their kernels by the size of the
    whole batch, which changes the Gaussian pyramid in the last float32 bit (keypoints move by
    ~1e-3 px, and a near-tie in the ratio test can flip). On CUDA they are not reproducible:
    from run to run 3–14% of the keypoints moved by more than 0.01 px on an H100, so a verdict
    near the threshold can change, and a dataset verified with it on a GPU is not byte-identical
    from run to run. ``sift`` (the default) is.

    :meth:`match_batch` takes B pairs of same-sized images (or one image 0 shared by all pairs,
    described once) and returns :class:`BatchMatches` on the device; :meth:`match` is the
    one-pair :class:`Matcher` call.

    Args:
        ratio: Lowe's ratio threshold, in (0, 1].
        mutual: also require the match to be the nearest neighbour from image 1 to image 0.
        max_keypoints: keypoint slots per image (the strongest responses fill them), >= 2.
        contrast_threshold: OpenCV SIFT's ``contrastThreshold``: keypoints whose refined |DoG|
            (image in [0, 1]) is below it / 3 (the layers per octave) are dropped. kornia's
            detector has no such test of its own; with it the two SIFTs fail on the same
            low-contrast images (0 = keep every extremum).
        rootsift: RootSIFT descriptors (kornia's default) instead of plain SIFT.
        descriptor_backend: kornia's ``"pyramid"`` (describes from the detector's Gaussian
            images) or ``"patch"`` (41 × 41 patches); see ``kornia.feature.SIFTFeatureScaleSpace``.
        batch_size: pairs detected and matched at once inside :meth:`match_batch` (GPU memory).
        device: ``"auto"``, ``"cpu"`` or ``"cuda:N"``.
    """

    name = "kornia-sift"

    def __init__(self, *, ratio: float = 0.8, mutual: bool = True, max_keypoints: int = 8000,
                 contrast_threshold: float = 0.04, rootsift: bool = True, descriptor_backend: str = "pyramid",
                 batch_size: int = 16, device: Any = "auto"):
        import kornia
        import kornia.feature

        if not 0.0 < float(ratio) <= 1.0:
            raise ConfigError(f"kornia-sift ratio: expected a value in (0, 1], got {ratio!r}")
        if int(max_keypoints) < 2:
            raise ConfigError(f"kornia-sift max_keypoints: expected >= 2, got {max_keypoints!r}")
        if not (np.isfinite(contrast_threshold) and float(contrast_threshold) >= 0):
            raise ConfigError(f"kornia-sift contrast_threshold: expected a value >= 0, got {contrast_threshold!r}")
        if descriptor_backend not in ("pyramid", "patch"):
            raise ConfigError("kornia-sift descriptor_backend: expected 'pyramid' or 'patch', "
                              f"got {descriptor_backend!r}")
        if int(batch_size) < 1:
            raise ConfigError(f"kornia-sift batch_size: expected >= 1, got {batch_size!r}")
        self.ratio, self.mutual, self.max_keypoints = float(ratio), bool(mutual), int(max_keypoints)
        self.contrast_threshold, self.batch_size = float(contrast_threshold), int(batch_size)
        self.device = device_name(device)
        try:
            self._features = kornia.feature.SIFTFeatureScaleSpace(
                self.max_keypoints, rootsift=bool(rootsift), device=self.device, descriptor_backend=descriptor_backend,
            ).eval()
        except TypeError:
            raise ModelError("kornia", f"kornia-sift needs kornia's SIFTFeatureScaleSpace with descriptor_backend "
                             f"(kornia 0.9 or later); installed: kornia {kornia.__version__}") from None
        detector = self._features.detector
        # kornia's pyramid backend describes every detected slot; where its parts are there, describe only
        # the keypoints that pass the contrast test (the same descriptors, fewer of them)
        self._describe_strong_only = descriptor_backend == "pyramid" and hasattr(detector, "_detect_with_pyramid")

    def detect(self, gray: Any) -> tuple[Any, Any, Any]:
        """Keypoints of a batch of gray images.

        Args:
            gray: (B, 1, H, W) float32 torch tensor in [0, 1] on the matcher's device.

        Returns:
            (xy, descriptors, filled): (B, N, 2) float32 pixel (x, y), (B, N, 128) float32,
            (B, N) bool (slots holding a keypoint); N ≤ ``max_keypoints``, the slots up to the
            last one filled in the batch.
        """
        import kornia.feature
        import torch

        threshold = self.contrast_threshold / _SIFT_LAYERS
        features = self._features
        with torch.inference_mode():
            if not self._describe_strong_only:
                lafs, responses, desc = features(gray)
                filled = kornia.feature.laf_is_filled(lafs) & (responses.abs() >= threshold)
                n = _filled_slots(filled)
                return kornia.feature.get_laf_center(lafs)[:, :n].contiguous(), desc[:, :n], filled[:, :n]
            # SIFTFeatureScaleSpace.forward's pyramid path, describing only the keypoints that pass the
            # contrast test (kornia describes every slot; most fail the test): a zero LAF is skipped
            responses, lafs, filled, pyramid, octaves, levels = features.detector._detect_with_pyramid(
                gray, features.detector.num_features, None)
            filled &= responses.abs() >= threshold
            n = _filled_slots(filled)
            filled = filled[:, :n]
            lafs = kornia.feature.scale_laf(lafs[:, :n], features.scaling_coef) * filled[:, :, None, None]
            lafs, desc = features.descriptor(pyramid, lafs, octaves[:, :n], levels[:, :n], upright=features.upright)
            return kornia.feature.get_laf_center(lafs).contiguous(), desc.to(gray.dtype), filled

    def match_features(self, desc0: Any, filled0: Any, desc1: Any, filled1: Any) -> tuple[Any, Any, Any]:
        """Ratio test and mutual check for B pairs of descriptor sets.

        Args:
            desc0: (B, N0, D) float32; filled0: (B, N0) bool (slots holding a keypoint).
            desc1: (B, N1, D) float32; filled1: (B, N1) bool.

        Returns:
            (index1, confidence, valid): (B, N0) int64 row of image 1 matched by each row of image
            0, (B, N0) float32 1 − d1/d2, (B, N0) bool where the row is a match.
        """
        import torch

        with torch.inference_mode():
            dist = torch.cdist(desc0, desc1)
            dist.masked_fill_(~(filled0[:, :, None] & filled1[:, None, :]), float("inf"))
            best2, index1 = dist.topk(2, dim=2, largest=False)  # N1 = max_keypoints >= 2 slots
            d1, d2, index1 = best2[..., 0], best2[..., 1], index1[..., 0]
            valid = filled0 & torch.isfinite(d2) & (d1 < self.ratio * d2)
            if self.mutual:
                back = dist.argmin(dim=1)  # (B, N1): nearest image-0 row of each image-1 row
                rows = torch.arange(dist.shape[1], device=dist.device)
                valid &= torch.gather(back, 1, index1) == rows[None, :]
            confidence = torch.where(valid, 1.0 - d1 / d2.clamp_min(1e-12), torch.zeros_like(d1))
            return index1, confidence.float(), valid

    def match_batch(self, images0: Any, images1: Any) -> BatchMatches:
        """Match B pairs in one call.

        Args:
            images0: (B, H0, W0, 3) uint8 RGB or float in [0, 1] (also (B, H0, W0) or (B, H0, W0, 1)
                gray), numpy or torch; or one image (H0, W0, 3) / (1, H0, W0, 3) shared by all pairs.
            images1: (B, H1, W1, 3), same dtypes.

        Returns:
            :class:`BatchMatches` on the matcher's device, N ≤ ``max_keypoints`` rows per pair.
        """
        import torch

        b = images1 if is_torch(images1) else to_numpy(images1)
        g1 = _gray_batch(b, "images1", self.device)
        n = g1.shape[0]
        a = images0 if is_torch(images0) else to_numpy(images0)
        single = a.ndim == b.ndim - 1  # one image 0 without a batch axis
        g0 = _gray_batch(a[None] if single else a, "images0", self.device)
        shared = g0.shape[0] == 1
        if not shared and g0.shape[0] != n:
            raise ShapeError("images0", f"(B, H0, W0, 3) with B={n}, or one image", tuple(a.shape))
        if shared:
            xy0_one, desc0_one, filled0_one = self.detect(g0)
        out = []
        for start in range(0, n, self.batch_size):
            stop = min(n, start + self.batch_size)
            if shared:
                m = stop - start
                xy0, desc0, filled0 = (t.expand(m, *t.shape[1:]) for t in (xy0_one, desc0_one, filled0_one))
            else:
                xy0, desc0, filled0 = self.detect(g0[start:stop])
            xy1, desc1, filled1 = self.detect(g1[start:stop])
            index1, confidence, valid = self.match_features(desc0, filled0, desc1, filled1)
            kpts1 = torch.gather(xy1, 1, index1[..., None].expand(-1, -1, 2))
            out.append((xy0, kpts1, confidence, valid))
        n0 = max(o[0].shape[1] for o in out)  # chunks keep different numbers of keypoint slots

        def padded(t):
            return torch.nn.functional.pad(t, (0, 0, 0, n0 - t.shape[1]) if t.ndim == 3 else (0, n0 - t.shape[1]))
        return BatchMatches(*(torch.cat([padded(o[k]) for o in out]) for k in range(4)))

    def match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        """image0, image1: (H, W, 3) uint8 RGB (or gray, or float in [0, 1]) → Matches, most confident first."""
        a, b = as_rgb_uint8(image0, "image0"), as_rgb_uint8(image1, "image1")
        return self.match_batch(a[None], b[None]).pair(0)


# ---- DIS optical flow --------------------------------------------------------------------------

_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


class DisFlowMatcher:
    """Dense matches from OpenCV's DIS optical flow, with a forward–backward consistency check.

    The forward flow F01 (image 0 → 1) is read at grid points p of image 0 (every ``grid_step``
    pixels, starting at ``grid_step // 2``), giving q = p + F01(p). The backward flow F10
    (image 1 → 0) is sampled bilinearly at q; the match is kept when q lies inside image 1 and
    ‖q + F10(q) − p‖ < ``fb_threshold`` px. ``confidence`` = 1 − that error / ``fb_threshold``.

    DIS needs equal sizes: a differently sized image 1 is resized to image 0's size first and its
    coordinates are mapped back.

    Args:
        preset: ``"medium"`` (default: OpenCV's most accurate preset, coarse-to-fine with more
            patch iterations and variational refinement), ``"fast"`` or ``"ultrafast"``.
        grid_step: spacing of the sampling grid in pixels (4 → 16 384 candidates on 512 × 512).
        fb_threshold: forward–backward error in pixels above which a match is dropped.
        max_matches: keep at most this many, the most consistent first; None = all.
    """

    name = "dis"

    def __init__(self, *, preset: str = "medium", grid_step: int = 4, fb_threshold: float = 1.0,
                 max_matches: int | None = None):
        if preset not in _DIS_PRESETS:
            raise ConfigError(f"dis preset: expected one of {sorted(_DIS_PRESETS)}, got {preset!r}")
        if int(grid_step) < 1:
            raise ConfigError(f"dis grid_step: expected >= 1, got {grid_step!r}")
        if not float(fb_threshold) > 0:
            raise ConfigError(f"dis fb_threshold: expected > 0, got {fb_threshold!r}")
        if max_matches is not None and int(max_matches) < 1:
            raise ConfigError(f"dis max_matches: expected None or >= 1, got {max_matches!r}")
        self.preset, self.grid_step, self.fb_threshold = preset, int(grid_step), float(fb_threshold)
        self.max_matches = None if max_matches is None else int(max_matches)

    def match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        """image0: (H0, W0, 3) uint8 RGB, image1: (H1, W1, 3) → Matches on image 0's grid."""
        g0, g1 = _gray(as_rgb_uint8(image0, "image0")), _gray(as_rgb_uint8(image1, "image1"))
        h0, w0 = g0.shape
        h1, w1 = g1.shape
        if (h1, w1) != (h0, w0):
            g1 = cv2.resize(g1, (w0, h0), interpolation=cv2.INTER_AREA if h1 * w1 > h0 * w0 else cv2.INTER_LINEAR)
        dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[self.preset])
        flow01 = dis.calc(g0, g1, None)
        flow10 = dis.calc(g1, g0, None)
        s = self.grid_step
        ys, xs = np.meshgrid(np.arange(s // 2, h0, s), np.arange(s // 2, w0, s), indexing="ij")
        p = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)
        q = p + flow01[ys.ravel(), xs.ravel()]
        inside = (q[:, 0] >= 0) & (q[:, 0] <= w0 - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h0 - 1)
        back = cv2.remap(flow10, q[:, 0:1].copy(), q[:, 1:2].copy(), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE).reshape(-1, 2)
        err = np.linalg.norm(q + back - p, axis=1)
        keep = inside & (err < self.fb_threshold)
        p, q, err = p[keep], q[keep], err[keep]
        order = np.argsort(err, kind="stable")
        if self.max_matches is not None:
            order = order[: self.max_matches]
        p, q, err = p[order], q[order], err[order]
        if (h1, w1) != (h0, w0):
            q = _rescale_points(q, w1 / w0, h1 / h0)
        return Matches(p, q, 1.0 - err / self.fb_threshold)


# ---- LoFTR (kornia) ----------------------------------------------------------------------------


def _kornia_loftr():
    import kornia.feature

    return kornia.feature.LoFTR(pretrained=None)


def load_loftr(weights: str | Path, *, device: Any = "cpu"):
    """Build kornia's LoFTR and load a local state dict into it (``torch.load(weights_only=True)``).

    Args:
        weights: a ``.pt/.pth/.ckpt/.safetensors`` file holding a kornia LoFTR state dict, bare or
            under a ``"state_dict"`` key (as kornia's own released checkpoints are), or a hub
            reference ``hf:ORG/NAME[@REV][:FILE]`` to one in the Hugging Face cache. kornia's own
            ``pretrained=`` download is never used.
        device: ``"auto"``, ``"cpu"`` or ``"cuda:N"``.

    Returns:
        the ``kornia.feature.LoFTR`` module in eval mode on ``device``.

    Raises:
        ModelError: the file is missing, not a torch file, or not LoFTR weights.
    """
    p, _, _ = local_weights(weights, LOFTR_WEIGHTS)
    if not p.is_file():
        raise ModelError(p, "no such LoFTR weights file")
    register_architecture("kornia.LoFTR", _kornia_loftr)
    return load_torch_module(p, "kornia.LoFTR", {}, device_name(device))


class LoftrMatcher:
    """LoFTR (Sun et al. 2021) through kornia, on grayscale images.

    The images are converted to gray [0, 1], optionally resized so their longer side is
    ``long_side``, then cropped at the bottom/right to multiples of 8 (LoFTR's coarse stride; the
    crop leaves coordinates unchanged). kornia returns coordinates in the reference frame where
    pixel centres sit at +0.5 (see ``kornia.feature.LoFTR``'s Convention), so 0.5 is subtracted,
    then resized coordinates are mapped back to the input image.

    Args:
        weights: local LoFTR state dict or hub reference (see :func:`load_loftr`); a hub model's
            ``hf:ORG/NAME@COMMIT:FILE`` goes into ``name``.
        long_side: resize each image so its longer side has this many pixels (LoFTR's MegaDepth
            test uses 840 for image pairs of about that size); None = native size.
        match_threshold: minimum coarse dual-softmax confidence of a match, in [0, 1) (LoFTR's
            ``match_coarse.thr``, 0.2 in its released configs).
        device: ``"auto"``, ``"cpu"`` or ``"cuda:N"``.
    """

    name = "loftr"

    def __init__(self, weights: str | Path, *, long_side: int | None = None, match_threshold: float = 0.2,
                 device: Any = "auto"):
        if long_side is not None and int(long_side) < 8:
            raise ConfigError(f"loftr long_side: expected None or >= 8, got {long_side!r}")
        if not 0.0 <= float(match_threshold) < 1.0:
            raise ConfigError(f"loftr match_threshold: expected a value in [0, 1), got {match_threshold!r}")
        self.long_side = None if long_side is None else int(long_side)
        self.device = device_name(device)
        self.weights, label, model = local_weights(weights, LOFTR_WEIGHTS)
        if model is not None:
            self.name = f"loftr:{label}"
        self.model = load_loftr(weights, device=self.device)
        self.model.coarse_matching.thr = float(match_threshold)

    def _prepare(self, images: np.ndarray, name: str):
        """(B, 1, h, w) float32 gray [0, 1] on the device, and the scales (x, y) back to the input
        frame: each image converted, resized and cropped on the host as one image alone."""
        import torch

        grays = []
        for image in images:
            g = _gray(as_rgb_uint8(image, name))
            h, w = g.shape
            scale = 1.0 if self.long_side is None else self.long_side / max(h, w)
            nh, nw = max(8, int(round(h * scale))), max(8, int(round(w * scale)))
            if (nh, nw) != (h, w):
                g = cv2.resize(g, (nw, nh), interpolation=cv2.INTER_AREA if nh * nw < h * w else cv2.INTER_LINEAR)
            grays.append(g[: nh - nh % 8, : nw - nw % 8])
        t = torch.from_numpy(np.ascontiguousarray(np.stack(grays))).float().div_(255.0)[:, None]
        return t.to(self.device), w / nw, h / nh

    def match_batch(self, images0: Any, images1: Any) -> BatchMatches:
        """Match B pairs in one LoFTR call on the matcher's device.

        Args:
            images0: (B, H0, W0, 3) uint8 RGB (or (B, H0, W0) gray, or float in [0, 1]), numpy or
                torch; or one image (H0, W0, 3) shared by all pairs. At least 8 × 8.
            images1: (B, H1, W1, 3), same dtypes.

        Returns:
            :class:`BatchMatches` on the matcher's device; pair b's rows in LoFTR's order, its
            matches first. On the CPU pair b's matches are the ones :meth:`match` gives it alone
            up to float32 rounding: torch picks its convolution and matrix kernels by the batch
            size, so scores and sub-pixel positions may differ in the last bits, and a coarse match
            whose score ties the threshold may come or go.
        """
        import torch

        b = to_numpy(images1)
        if b.ndim not in (3, 4) or b.shape[0] == 0:
            raise ShapeError("images1", "(B, H1, W1, 3) or (B, H1, W1) with B >= 1", b.shape)
        n = b.shape[0]
        a = to_numpy(images0)
        if a.ndim == b.ndim - 1:  # one image 0 without a batch axis
            a = a[None]
        if a.ndim != b.ndim or a.shape[0] not in (1, n):
            raise ShapeError("images0", f"(B, H0, W0, 3) with B={n}, or one image", a.shape)
        t0, sx0, sy0 = self._prepare(a, "images0")
        t1, sx1, sy1 = self._prepare(b, "images1")
        with torch.inference_mode():
            try:
                out = self.model({"image0": t0.expand(n, -1, -1, -1), "image1": t1})
            except Exception as exc:
                raise ModelError(self.weights, f"LoFTR inference failed ({one_line_reason(exc)})") from None
        ids = out["batch_indexes"].long()
        order = torch.argsort(ids, stable=True)
        ids = ids[order]
        counts = torch.bincount(ids, minlength=n)
        slot = torch.arange(len(ids), device=ids.device) - (torch.cumsum(counts, 0) - counts)[ids]
        rows = int(counts.max()) if n else 0

        def padded(values, shape=()):
            t = torch.zeros((n, rows, *shape), dtype=values.dtype, device=values.device)
            t[ids, slot] = values[order]
            return t

        def to_input(kpts, sx, sy):  # kornia's frame (pixel centres at +0.5) → the input image's pixels
            k = kpts.float() - 0.5
            return torch.stack([(k[:, 0] + 0.5) * sx - 0.5, (k[:, 1] + 0.5) * sy - 0.5], dim=1)

        valid = padded(torch.ones(len(ids), dtype=torch.bool, device=ids.device))
        return BatchMatches(padded(to_input(out["keypoints0"], sx0, sy0), (2,)),
                            padded(to_input(out["keypoints1"], sx1, sy1), (2,)),
                            padded(out["confidence"].float()), valid)

    def match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        """image0, image1: (H, W, 3) uint8 RGB (or gray), at least 8 × 8 → Matches in LoFTR's
        order (the batch of one of :meth:`match_batch`)."""
        a, b = as_rgb_uint8(image0, "image0"), as_rgb_uint8(image1, "image1")
        m = self.match_batch(a[None], b[None])
        return Matches(*(t[0].cpu().numpy() for t in (m.kpts0, m.kpts1, m.confidence)))


# ---- RoMa (romatch) ----------------------------------------------------------------------------


def _write_png(image_rgb: np.ndarray, path: Path) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR)):
        raise ModelError(path, "could not write the temporary image for the matcher")


ROMA_VARIANTS = ("outdoor", "indoor", "tiny-outdoor")

# romatch's own requirements are for training and benchmarks (wandb, poselib, albumentations,
# timm, matplotlib, opencv-python beside our opencv-python-headless), and its unpinned torchvision
# resolves to the newest, which pins the newest torch: so it goes in with --no-deps, and only what
# its matchers import comes with it.
ROMATCH_INSTALL = "pip install --no-deps romatch einops loguru, with the torchvision built for your torch"


def import_romatch():
    """The ``romatch`` module; a one-line ModelError when it is missing or does not import (e.g. a
    torchvision whose C++ ops were built for another torch: PyPI's CUDA wheel beside a CPU torch)."""
    try:
        import romatch
    except ImportError as exc:
        raise ModelError("romatch", f"the RoMa matcher needs the romatch package ({one_line_reason(exc)}): "
                         f"{ROMATCH_INSTALL}") from None
    except Exception as exc:
        import torch

        raise ModelError("romatch", f"romatch does not import ({one_line_reason(exc)}); is torchvision the "
                         f"build made for torch {torch.__version__}?") from None
    return romatch


def _xfeat_model():
    """XFeat's network (Potje et al. 2024) at random initialisation, for tiny RoMa: romatch takes it
    from torch.hub (a download that runs the repo's code); kornia's ``XFeatModel`` is the same
    architecture with the same parameter names, and the tiny RoMa weights overwrite it."""
    import kornia.feature

    if not hasattr(kornia.feature, "XFeatModel"):
        raise ModelError("kornia", "tiny RoMa needs kornia.feature.XFeatModel, which this kornia lacks; "
                         "upgrade kornia")
    return kornia.feature.XFeatModel()


def build_roma(variant: str, weights: dict, dinov2_weights: dict | None, *, device: str, coarse_res: int = 560,
               upsample_res: int = 864):
    """romatch's model of ``variant`` with the given state dicts, on ``device``, in eval mode.

    Args:
        variant: ``"outdoor"`` / ``"indoor"`` (``romatch.roma_outdoor`` / ``roma_indoor``: VGG19-BN
            and DINOv2 ViT-L/14 encoders, the GP and refiner decoder) or ``"tiny-outdoor"``
            (``romatch.tiny_roma_v1_outdoor``: XFeat's backbone and two small refiners).
        weights: RoMa's state dict (``roma_outdoor.pth``'s keys: DINOv2 is not in it; tiny RoMa's
            includes its XFeat backbone).
        dinov2_weights: DINOv2 ViT-L/14's state dict (``dinov2_vitl14_pretrain.pth``'s keys) for
            outdoor/indoor; None for tiny RoMa.
        device: ``"cpu"`` or ``"cuda:N"``.
        coarse_res, upsample_res: outdoor/indoor's resolutions (coarse_res a multiple of 14).

    Passing both state dicts keeps romatch from downloading anything. romatch's fused local
    correlation (the ``local_corr`` CUDA extension, package ``fused-local-corr``) is used only on
    CUDA where it imports; otherwise its plain-torch correlation (the same quantity).
    """
    import importlib.util

    romatch = import_romatch()
    if variant == "tiny-outdoor":
        model = romatch.tiny_roma_v1_outdoor(device=device, weights=weights, xfeat=_xfeat_model())
    else:
        build = romatch.roma_outdoor if variant == "outdoor" else romatch.roma_indoor
        fused = device.startswith("cuda") and importlib.util.find_spec("local_corr") is not None
        model = build(device=device, weights=weights, dinov2_weights=dinov2_weights, coarse_res=int(coarse_res),
                      upsample_res=int(upsample_res), use_custom_corr=fused)
    return model.eval()


class RomaMatcher:
    """RoMa (Edstedt et al. 2024), the paper's SGCV verifier, through the optional ``romatch``.

    The weight files are required and read with :func:`~anymatch_warp.models.networks.load_state_dict_file`
    (safetensors, or ``torch.load(weights_only=True)``): ``romatch`` would otherwise download
    them mid-run. ``num_matches`` matches are drawn with RoMa's certainty-balanced sampler under a
    fixed torch seed (``seed``) inside a forked RNG, so the result is reproducible and the caller's
    RNG state is untouched. RoMa's pixel coordinates (pixel centres at +0.5) are shifted by −0.5,
    as its HPatches benchmark does.

    Variants: ``"outdoor"`` / ``"indoor"`` resize both images to ``coarse_res``² for the coarse
    pass and ``upsample_res``² for the refinement; ``"tiny-outdoor"`` (tiny RoMa v1, 2.8M
    parameters with its XFeat backbone) runs at each image's own size floored to a multiple of 32
    (at least 32 × 32), needs no DINOv2, and ignores the two resolutions.

    Args:
        weights: local ``roma_outdoor.pth`` / ``roma_indoor.pth`` / ``tiny_roma_v1_outdoor.pth``
            (or ``.safetensors``), or a hub reference ``hf:ORG/NAME[@REV]:FILE`` to one in the cache.
        dinov2_weights: local ``dinov2_vitl14_pretrain.pth`` or a hub reference to one (outdoor and
            indoor); None for ``"tiny-outdoor"``.
        variant: one of ``"outdoor"``, ``"indoor"``, ``"tiny-outdoor"`` (which romatch constructor
            builds the model).
        coarse_res: coarse resolution, a multiple of 14 (romatch default 560).
        upsample_res: upsampling resolution (romatch default 864).
        num_matches: matches sampled per pair (5000 as in RoMa's benchmarks).
        seed: torch seed for the sampler.
        device: ``"auto"``, ``"cpu"`` or ``"cuda:N"``.
    """

    name = "roma"

    def __init__(self, weights: str | Path, dinov2_weights: str | Path | None = None, *, variant: str = "outdoor",
                 coarse_res: int = 560, upsample_res: int = 864, num_matches: int = 5000, seed: int = 0,
                 device: Any = "auto"):
        import_romatch()
        if variant not in ROMA_VARIANTS:
            raise ConfigError(f"roma variant: expected one of {list(ROMA_VARIANTS)}, got {variant!r}")
        tiny = variant == "tiny-outdoor"
        if tiny and dinov2_weights is not None:
            raise ConfigError("roma dinov2_weights: tiny RoMa has no DINOv2 encoder; leave it out")
        if not tiny and dinov2_weights is None:
            raise ConfigError(f"roma dinov2_weights: RoMa {variant} needs DINOv2 ViT-L/14's weights "
                              "(dinov2_vitl14_pretrain.pth, local or hf:ORG/NAME:FILE)")
        if int(coarse_res) % 14 != 0 or int(coarse_res) <= 0:
            raise ConfigError(f"roma coarse_res: expected a positive multiple of 14, got {coarse_res!r}")
        if int(num_matches) < 1:
            raise ConfigError(f"roma num_matches: expected >= 1, got {num_matches!r}")
        self.device = device_name(device)
        self.variant, self.num_matches, self.seed = variant, int(num_matches), int(seed)
        states, labels = [], []
        for value in (weights,) if tiny else (weights, dinov2_weights):
            p, label, model = local_weights(value, ROMA_WEIGHTS)
            labels.append(label if model is not None else None)
            if not p.is_file():
                raise ModelError(p, "no such RoMa weights file")
            state = load_state_dict_file(p, map_location=self.device)
            if not isinstance(state, dict):
                raise ModelError(p, "the file holds no state dict")
            states.append(state)
        try:
            self.model = build_roma(variant, states[0], None if tiny else states[1], device=self.device,
                                    coarse_res=int(coarse_res), upsample_res=int(upsample_res))
        except ModelError:
            raise
        except Exception as exc:
            reason = f"weights do not fit RoMa {variant} ({one_line_reason(exc)})"
            raise ModelError(labels[0] or weights, reason) from None
        self.weights = local_weights(weights, ROMA_WEIGHTS)[0]
        if any(labels):
            self.name = "roma:" + "+".join(label or "local" for label in labels)

    def match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        """image0: (H0, W0, 3) uint8 RGB, image1: (H1, W1, 3) → ``num_matches`` sampled Matches
        (tiny RoMa: each side at least 32 px)."""
        import torch
        from PIL import Image

        a, b = as_rgb_uint8(image0, "image0"), as_rgb_uint8(image1, "image1")
        if self.variant == "tiny-outdoor" and min(*a.shape[:2], *b.shape[:2]) < 32:
            raise ShapeError("image0/image1", "(H, W, 3) with H, W >= 32 for tiny RoMa",
                             (a.shape, b.shape))
        # PIL images: romatch resizes them itself for both passes (as it does the files it opens)
        pa, pb = Image.fromarray(a), Image.fromarray(b)
        devices = [torch.device(self.device).index or 0] if self.device.startswith("cuda") else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(self.seed)
            try:
                if self.variant == "tiny-outdoor":
                    warp, certainty = self.model.match(pa, pb)
                else:
                    warp, certainty = self.model.match(pa, pb, device=self.device)
                matches, conf = self.model.sample(warp, certainty, num=self.num_matches)
            except Exception as exc:
                raise ModelError(self.weights, f"RoMa inference failed ({one_line_reason(exc)})") from None
        k0, k1 = self.model.to_pixel_coordinates(matches, a.shape[0], a.shape[1], b.shape[0], b.shape[1])
        return Matches(k0.float().cpu().numpy() - 0.5, k1.float().cpu().numpy() - 0.5,
                       conf.float().cpu().numpy())


# ---- external command --------------------------------------------------------------------------

_OUTPUT_FORMATS = ("npz", "npy", "txt")


def read_matches_file(path: str | Path) -> Matches:
    """Read matches written by an external matcher.

    Formats (chosen by suffix), coordinates in this project's pixel convention:
        - ``.npz``: arrays ``kpts0`` (N, 2) and ``kpts1`` (N, 2), optional ``confidence`` (N,)
          (default 1).
        - ``.npy``: one (N, 4) or (N, 5) array, rows ``x0 y0 x1 y1 [confidence]``.
        - ``.txt``: the same rows as text, whitespace-separated, ``#`` comments; an empty file
          means no matches.

    Raises:
        ModelError: missing file, unknown suffix, unreadable or malformed content (naming the file).
    """
    p = Path(path)
    if not p.is_file():
        raise ModelError(p, "the matcher command wrote no matches file")
    suffix = p.suffix.lower().lstrip(".")
    try:
        if suffix == "npz":
            with np.load(p, allow_pickle=False) as z:
                if "kpts0" not in z or "kpts1" not in z:
                    raise ModelError(p, f"expected arrays 'kpts0' and 'kpts1', found {sorted(z.files)}")
                k0, k1 = np.asarray(z["kpts0"], np.float64), np.asarray(z["kpts1"], np.float64)
                conf = np.asarray(z["confidence"], np.float64) if "confidence" in z else np.ones(len(k0))
            rows = None
        elif suffix in ("npy", "txt"):
            rows = np.load(p, allow_pickle=False) if suffix == "npy" else np.loadtxt(p, ndmin=2)
            rows = np.asarray(rows, np.float64)
            if rows.size == 0:
                rows = np.zeros((0, 4))
            if rows.ndim != 2 or rows.shape[1] not in (4, 5):
                raise ModelError(p, f"expected rows 'x0 y0 x1 y1 [confidence]' (N, 4|5), got shape {rows.shape}")
            k0, k1 = rows[:, 0:2], rows[:, 2:4]
            conf = rows[:, 4] if rows.shape[1] == 5 else np.ones(len(rows))
        else:
            raise ModelError(p, f"unknown matches file type {p.suffix!r}; expected .npz, .npy or .txt")
    except ModelError:
        raise
    except Exception as exc:
        raise ModelError(p, f"unreadable matches file ({one_line_reason(exc)})") from None
    try:
        m = Matches(k0, k1, conf)
    except ShapeError as exc:
        raise ModelError(p, f"malformed matches ({exc})") from None
    if not (np.all(np.isfinite(m.kpts0)) and np.all(np.isfinite(m.kpts1))):
        raise ModelError(p, "matches hold non-finite coordinates")
    return m


class CommandMatcher:
    """Run an external matcher program on two image files and read the matches it writes.

    ``command`` is a template split like a shell line (``shlex``) and run without a shell; the
    fields ``{image0}``, ``{image1}`` (PNG files, RGB) and ``{output}`` (the matches file
    to write, see :func:`read_matches_file`) are substituted in each word, e.g.
    ``"python my_matcher.py --a {image0} --b {image1} --out {output}"``.

    Args:
        command: the template; must contain all three fields.
        output_format: ``"npz"``, ``"npy"`` or ``"txt"``: the suffix of ``{output}``.
        timeout: seconds before the program is killed (a ModelError).
        name: the name recorded in metadata.
    """

    def __init__(self, command: str, *, output_format: str = "npz", timeout: float = 600.0, name: str = "command"):
        try:
            words = shlex.split(command)
        except ValueError as exc:
            raise ConfigError(f"matcher command: cannot parse {command!r} ({exc})") from None
        missing = [k for k in ("{image0}", "{image1}", "{output}") if k not in command]
        if not words or missing:
            raise ConfigError(f"matcher command: the template must contain {missing or ['a program']}, got {command!r}")
        if output_format not in _OUTPUT_FORMATS:
            raise ConfigError(f"matcher output_format: expected one of {list(_OUTPUT_FORMATS)}, got {output_format!r}")
        if not float(timeout) > 0:
            raise ConfigError(f"matcher timeout: expected > 0 seconds, got {timeout!r}")
        self.command, self.words = command, words
        self.output_format, self.timeout, self.name = output_format, float(timeout), str(name)

    def match(self, image0: np.ndarray, image1: np.ndarray) -> Matches:
        """image0, image1: (H, W, 3) uint8 RGB (or gray) → the Matches the program wrote."""
        a, b = as_rgb_uint8(image0, "image0"), as_rgb_uint8(image1, "image1")
        with tempfile.TemporaryDirectory(prefix="anymatch-match-") as tmp:
            paths = {"image0": Path(tmp) / "image0.png", "image1": Path(tmp) / "image1.png",
                     "output": Path(tmp) / f"matches.{self.output_format}"}
            _write_png(a, paths["image0"])
            _write_png(b, paths["image1"])
            # Substitute by plain replacement so braces elsewhere in the template stay literal.
            args = []
            for w in self.words:
                for key, p in paths.items():
                    w = w.replace("{" + key + "}", str(p))
                args.append(w)
            try:
                proc = subprocess.run(args, capture_output=True, text=True, timeout=self.timeout)
            except FileNotFoundError:
                raise ModelError(args[0], "matcher program not found") from None
            except subprocess.TimeoutExpired:
                raise ModelError(args[0], f"matcher command timed out after {self.timeout:g} s") from None
            if proc.returncode != 0:
                tail = (proc.stderr or proc.stdout).strip().splitlines()
                raise ModelError(args[0], f"matcher command exited with status {proc.returncode}"
                                 + (f" ({tail[-1][:200]})" if tail else ""))
            return read_matches_file(paths["output"])


# ---- registry ----------------------------------------------------------------------------------

MATCHERS: dict[str, type] = {
    "dis": DisFlowMatcher,
    "sift": SiftMatcher,
    "loftr": LoftrMatcher,
    "roma": RomaMatcher,
    "command": CommandMatcher,
    "kornia-sift": KorniaSiftMatcher,
}

DEFAULT_SGCV_MATCHER = "sift"


def make_matcher(name: str = DEFAULT_SGCV_MATCHER, /, **options: Any) -> Matcher:
    """Build a matcher by name with its options (the keyword arguments of its class).

    Raises:
        ConfigError: an unknown name or option (the message lists the known ones).
        ModelError: a backend's weights are missing or unusable.
    """
    if name not in MATCHERS:
        raise ConfigError(f"matcher: unknown name {name!r}; known: {sorted(MATCHERS)}")
    cls = MATCHERS[name]
    try:
        inspect.signature(cls).bind(**options)
    except TypeError as exc:
        params = [p for p in inspect.signature(cls).parameters]
        raise ConfigError(f"matcher {name!r}: {exc}; options: {params}") from None
    return cls(**options)
