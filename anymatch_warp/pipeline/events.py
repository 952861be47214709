"""The event modality (paper section 3.2): frames along a small camera motion → events → images.

A sample's events come from T = ``steps + 1`` frames along a short random camera motion that
starts at the source view (frame 0 is the source view itself), at times
``linspace(0, duration, T)`` seconds, simulated by ``anymatch_warp.kernels.events`` (ESIM's model).
Two frame sources:

- ``"homography"`` (the paper's small 2D motion): the four image corners move by a random offset
  of at most ``max_corner_shift`` px, linearly along the path; frame k is the source warped by
  the homography of step k, bilinear, pixel centres at integer coordinates.
- ``"mesh"``: frames rendered exactly by the project's mesh rasteriser (``synthesize_views``) along
  a small 3D path (Euler angles and translation growing linearly from the identity), so events
  carry true parallax. Needs the source's z-depth and intrinsics.

Pixels that are not covered in every frame (sampled outside the source image, or a hole of the
mesh render in any frame, e.g. a culled depth edge or a disocclusion) are masked out: they emit
no events at all, not even noise, since their signal is unknown for part of the path.

Intensity: the sRGB image is decoded to linear light and reduced to Rec.709 luma
Y = 0.2126 R + 0.7152 G + 0.0722 B in [0, 1]; frames warp or render Y (light adds linearly) and
the simulator sees L = ln(Y + log_eps), with ``log_eps`` = 1e-3 by default (ESIM's), which bounds
black pixels at ln(1e-3) ≈ −6.9 so that tiny dark changes do not flood the stream.

Random draws, in this order, from the sample's generator: the motion, the threshold C ~
U(threshold_range) (the paper's [0.05, 0.5], one per image, c_pos = c_neg = C), the per-pixel
fixed-pattern variation if ``threshold_sigma`` > 0, then the simulator's noise seed.

Event images for matchers: ``polarity_frame`` (DSEC/MINIMA look: white background, positive blue
RGB (0, 0, 255), negative red RGB (255, 0, 0), a pixel's last event wins) and ``voxel_grid``
(DSEC ``representations.py``). ``save_events``/``load_events`` store the raw stream losslessly.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import warp as wp

from anymatch_warp.errors import ConfigError, InputError, InvalidValueError, ShapeError
from anymatch_warp.kernels import events as event_kernels
from anymatch_warp.kernels._host import resolve_device
from anymatch_warp.config import config_from_dict
from anymatch_warp.pipeline.view import rotation_from_angles, synthesize_views

FORMAT_VERSION = 1  # of the .npz event-stream file

POSITIVE_RGB = (0, 0, 255)  # blue, as DSEC's events2video.py and MINIMA
NEGATIVE_RGB = (255, 0, 0)  # red
BACKGROUND_RGB = (255, 255, 255)

SOURCES = ("homography", "mesh")


@dataclass(frozen=True)
class EventConfig:
    """Configuration of the event modality.

    Attributes:
        source: "homography" (2D motion) or "mesh" (3D motion rendered from the depth mesh).
        steps: number of simulation steps (T = steps + 1 frames).
        duration: seconds from the first to the last frame.
        threshold_range: (low, high) of the per-image contrast threshold C, log units.
        threshold_sigma: std (log units) of a per-pixel fixed-pattern threshold variation,
            drawn separately for c_pos and c_neg and clamped to ≥ 0.01; 0 = uniform thresholds.
        refractory: refractory period, seconds.
        sigma_c: ESIM's per-pixel per-step threshold jitter std, log units.
        leak_rate, shot_rate: leak and shot-noise event rates, Hz.
        log_eps: ε of L = ln(Y + ε) on linear luminance Y ∈ [0, 1].
        max_corner_shift: homography source: largest corner displacement over the path, px.
        max_rotation_deg: mesh source: largest rotation angle about each axis over the path.
        max_translation: mesh source: largest translation per axis over the path, as a fraction
            of the median valid depth.
        edge_rtol: mesh source: depth-edge culling threshold (``synthesize_views``).
        voxel_bins: time bins of the voxel grid.
        voxel_normalize: normalise the voxel grid's non-zero entries to mean 0, std 1 (DSEC).
    """

    source: str = "homography"
    steps: int = 10
    duration: float = 0.05
    threshold_range: tuple[float, float] = (0.05, 0.5)
    threshold_sigma: float = 0.0
    refractory: float = 0.0
    sigma_c: float = 0.0
    leak_rate: float = 0.0
    shot_rate: float = 0.0
    log_eps: float = 1e-3
    max_corner_shift: float = 3.0
    max_rotation_deg: float = 1.0
    max_translation: float = 0.02
    edge_rtol: float = 0.04
    voxel_bins: int = 5
    voxel_normalize: bool = True

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ConfigError(f"events.source: expected one of {SOURCES}, got {self.source!r}")
        if not isinstance(self.steps, (int, np.integer)) or self.steps < 1:
            raise ConfigError(f"events.steps: expected an integer ≥ 1, got {self.steps!r}")
        if not isinstance(self.voxel_bins, (int, np.integer)) or self.voxel_bins < 1:
            raise ConfigError(f"events.voxel_bins: expected an integer ≥ 1, got {self.voxel_bins!r}")
        lo, hi = (float(v) for v in self.threshold_range)
        if not (event_kernels.MIN_THRESHOLD <= lo <= hi and np.isfinite(hi)):
            raise ConfigError(
                f"events.threshold_range: expected {event_kernels.MIN_THRESHOLD} ≤ low ≤ high, got {self.threshold_range!r}"
            )
        object.__setattr__(self, "threshold_range", (lo, hi))
        for name in ("duration", "log_eps"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"events.{name}: expected a finite value > 0, got {getattr(self, name)!r}")
        for name in ("threshold_sigma", "refractory", "sigma_c", "leak_rate", "shot_rate", "max_corner_shift",
                     "max_rotation_deg", "max_translation", "edge_rtol"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"events.{name}: expected a finite value ≥ 0, got {getattr(self, name)!r}")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "EventConfig":
        """Build from a mapping (e.g. parsed YAML); unknown keys are a ConfigError."""
        return config_from_dict(cls, values, "events")


# ---------------------------------------------------------------------------------------------
# Intensity


def _torch():
    import torch

    return torch


def linear_luminance(image: Any, *, device: Any = "auto"):
    """Rec.709 luma of linear light from an sRGB image.

    Args:
        image: (H, W, 3) uint8 sRGB, or float in [0, 1] (sRGB-encoded); numpy or torch.
        device: Warp device name the result lives on ("auto": cuda:0 if present).

    Returns:
        (H, W) float32 torch tensor, linear luminance Y in [0, 1].
    """
    torch = _torch()
    if len(tuple(image.shape)) != 3 or tuple(image.shape)[2] != 3:
        raise ShapeError("image", "shape (H, W, 3)", tuple(image.shape))
    tdev = wp.device_to_torch(resolve_device(device))
    x = image if isinstance(image, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(image))
    if x.dtype == torch.uint8:
        c = x.to(tdev, torch.float32) / 255.0
    elif x.dtype.is_floating_point:
        c = x.to(tdev, torch.float32)
        if not bool(torch.isfinite(c).all()) or bool((c < 0).any()) or bool((c > 1).any()):
            raise InvalidValueError("image", "float images must be finite and in [0, 1]")
    else:
        raise ShapeError("image", "dtype uint8 or float", x.dtype)
    linear = torch.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    weights = torch.tensor([0.2126, 0.7152, 0.0722], dtype=torch.float32, device=tdev)
    return (linear * weights).sum(-1)


def log_luminance(luminance: Any, eps: float):
    """L = ln(Y + eps): (…) float32 linear luminance → (…) float32 log intensity."""
    torch = _torch()
    return torch.log(luminance + float(eps))


# ---------------------------------------------------------------------------------------------
# Frame sources


@dataclass
class Frames:
    """Log-intensity frames along a camera path starting at the source view.

    log_frames: (T, H, W) float32 torch tensor, ln(Y + log_eps); frame 0 is the source view.
    times: (T,) float64 numpy, seconds, linspace(0, duration, T).
    mask: (H, W) bool torch tensor, True where every frame has a value (others emit nothing).
    motion: the path's parameters (JSON-able), for the sample's record.
    """

    log_frames: Any
    times: np.ndarray
    mask: Any
    motion: dict = field(default_factory=dict)


def homography_from_corners(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The 3×3 homography (float64, H[2, 2] = 1) mapping 4 points ``src`` (4, 2) onto ``dst`` (4, 2)."""
    a = np.zeros((8, 8))
    b = np.zeros(8)
    for i, ((x, y), (u, v)) in enumerate(zip(np.asarray(src, np.float64), np.asarray(dst, np.float64))):
        a[2 * i] = [x, y, 1, 0, 0, 0, -u * x, -u * y]
        a[2 * i + 1] = [0, 0, 0, x, y, 1, -v * x, -v * y]
        b[2 * i], b[2 * i + 1] = u, v
    try:
        h = np.linalg.solve(a, b)
    except np.linalg.LinAlgError:
        raise InvalidValueError("corners", "degenerate: three of the four points are collinear") from None
    return np.append(h, 1.0).reshape(3, 3)


def warp_bilinear(image: Any, H_0tok: np.ndarray):
    """Warp a one-channel image by homographies, bilinear, pixel centres at integer coordinates.

    Args:
        image: (H, W) float torch tensor, H, W ≥ 2.
        H_0tok: (T, 3, 3) float64 homographies mapping source pixels to frame-k pixels.

    Returns:
        (frames (T, H, W) float32, inside (T, H, W) bool): frame k at p is image(H_0tok[k]⁻¹ p);
        ``inside`` is False where that point lies outside [0, W−1] × [0, H−1] (frame value there
        is the clamped border sample and should be masked).
    """
    torch = _torch()
    height, width = image.shape
    if height < 2 or width < 2:
        raise ShapeError("image", "H ≥ 2 and W ≥ 2", tuple(image.shape))
    dev = image.device
    inv = torch.as_tensor(np.linalg.inv(np.asarray(H_0tok, np.float64)), device=dev)
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=torch.float64, device=dev),
        torch.arange(width, dtype=torch.float64, device=dev),
        indexing="ij",
    )
    pts = torch.stack([xs, ys, torch.ones_like(xs)], -1).reshape(-1, 3)  # (HW, 3)
    src = torch.einsum("kij,nj->kni", inv, pts)
    sx, sy = src[..., 0] / src[..., 2], src[..., 1] / src[..., 2]
    inside = (sx >= 0) & (sx <= width - 1) & (sy >= 0) & (sy <= height - 1)
    # x0 clamped to W−2 so x = W−1 is reached with weight 1 (exact at every pixel centre).
    x0 = sx.floor().clamp(0, width - 2)
    y0 = sy.floor().clamp(0, height - 2)
    wx = (sx - x0).clamp(0, 1)
    wy = (sy - y0).clamp(0, 1)
    flat = image.reshape(-1).to(torch.float64)
    i00 = (y0 * width + x0).long()
    v00, v01 = flat[i00], flat[i00 + 1]
    v10, v11 = flat[i00 + width], flat[i00 + width + 1]
    value = (1 - wy) * ((1 - wx) * v00 + wx * v01) + wy * ((1 - wx) * v10 + wx * v11)
    shape = (len(H_0tok), height, width)
    return value.reshape(shape).to(torch.float32), inside.reshape(shape)


def _times(config: EventConfig) -> np.ndarray:
    return np.linspace(0.0, config.duration, config.steps + 1, dtype=np.float64)


def homography_frames(luminance: Any, rng: np.random.Generator, config: EventConfig = EventConfig()) -> Frames:
    """Frames along a random small homography path (the paper's 2D motion).

    Draws 8 corner offsets ~ U(−max_corner_shift, max_corner_shift) px; at step k the corners
    have moved by (k / steps) of them.

    Args:
        luminance: (H, W) float32 torch tensor, linear luminance Y ∈ [0, 1] (``linear_luminance``).
        rng: the sample's generator.

    Returns:
        Frames on the luminance's device; motion = {"corner_shift": (4, 2) list, px}.
    """
    height, width = luminance.shape
    shift = rng.uniform(-config.max_corner_shift, config.max_corner_shift, size=(4, 2))
    corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], np.float64)
    fractions = np.arange(config.steps + 1) / config.steps
    Hs = np.stack([homography_from_corners(corners, corners + s * shift) for s in fractions])
    frames, inside = warp_bilinear(luminance, Hs)
    return Frames(
        log_luminance(frames, config.log_eps), _times(config), inside.all(0),
        {"kind": "homography", "corner_shift": shift.tolist()},
    )


def mesh_frames(
    luminance: Any, depth0: Any, K0: Any, rng: np.random.Generator, config: EventConfig = EventConfig()
) -> Frames:
    """Frames rendered exactly from the source's depth mesh along a small 3D camera path.

    Draws rotation angles ~ U(±max_rotation_deg) about x, y, z and a translation
    ~ U(±max_translation)·median(depth0) per axis; pose k is ``rotation_from_angles(s·angles)``
    with translation s·t, s = k / steps (pose 0 is the identity, K1 = K0).

    Args:
        luminance: (H, W) float32 torch tensor, linear luminance Y ∈ [0, 1].
        depth0: (H, W) float32 z-depth of the source view, 0 = no value (numpy or torch).
        K0: (3, 3) intrinsics of the source view, pixels.
        rng: the sample's generator.

    Returns:
        Frames; mask = pixels that are rendered (not a hole) in every frame.
    """
    torch = _torch()
    height, width = luminance.shape
    depth = depth0 if isinstance(depth0, torch.Tensor) else torch.as_tensor(np.asarray(depth0, np.float32))
    depth = depth.to(luminance.device, torch.float32)
    if tuple(depth.shape) != (height, width):
        raise ShapeError("depth0", f"shape ({height}, {width})", tuple(depth.shape))
    valid = depth[depth > 0]
    if valid.numel() == 0:
        raise InvalidValueError("depth0", "has no valid (> 0) value")
    scale = float(valid.median())
    angles = rng.uniform(-config.max_rotation_deg, config.max_rotation_deg, size=3)
    translation = rng.uniform(-config.max_translation, config.max_translation, size=3) * scale
    n = config.steps + 1
    poses = np.tile(np.eye(4), (n, 1, 1))
    for k, s in enumerate(np.arange(n) / config.steps):
        poses[k, :3, :3] = rotation_from_angles(s * angles)
        poses[k, :3, 3] = s * translation
    device = wp.device_from_torch(luminance.device)
    res = synthesize_views(
        luminance[..., None].contiguous(), depth.expand(n, height, width).contiguous(), K0, K0, poses,
        edge_rtol=config.edge_rtol, device=device,
    )
    frames = res.image1[..., 0]
    return Frames(
        log_luminance(frames, config.log_eps), _times(config), res.valid1.all(0),
        {"kind": "mesh", "rotation_deg": angles.tolist(), "translation": translation.tolist()},
    )


# ---------------------------------------------------------------------------------------------
# Thresholds and the stage


@dataclass
class Thresholds:
    """One image's contrast thresholds: c (the drawn C), c_pos / c_neg (floats, or (H, W) float32
    arrays with per-pixel variation), log units."""

    c: float
    c_pos: Any
    c_neg: Any


def draw_thresholds(rng: np.random.Generator, shape: tuple[int, int], config: EventConfig = EventConfig()) -> Thresholds:
    """C ~ U(threshold_range); with threshold_sigma > 0, c_pos and c_neg get their own per-pixel
    fixed pattern C + N(0, threshold_sigma²), clamped to ≥ MIN_THRESHOLD."""
    c = float(rng.uniform(*config.threshold_range))
    if config.threshold_sigma == 0:
        return Thresholds(c, c, c)
    pattern = c + config.threshold_sigma * rng.standard_normal((2, *shape))
    pattern = np.maximum(pattern, event_kernels.MIN_THRESHOLD).astype(np.float32)
    return Thresholds(c, pattern[0], pattern[1])


@dataclass
class EventStream:
    """A raw event stream of an H×W sensor, sorted by (t, y, x, k).

    x, y: (N,) int32 pixel column / row; t: (N,) float64 seconds; p: (N,) int8 polarity ±1.
    """

    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    p: np.ndarray
    height: int
    width: int

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class EventSample:
    """The event modality of one source image.

    stream: the raw events. last: (H, W) int8 last polarity per pixel (0 = none).
    net: (H, W) int32 #positive − #negative. mask: (H, W) bool, pixels simulated.
    thresholds: the drawn thresholds. params: everything needed to redo it (JSON-able values,
    except per-pixel thresholds ``c_pos``/``c_neg`` as (H, W) arrays), ready for ``save_events``.
    """

    stream: EventStream
    last: np.ndarray
    net: np.ndarray
    mask: np.ndarray
    thresholds: Thresholds
    params: dict


def make_events(
    image: Any,
    rng: np.random.Generator,
    config: EventConfig = EventConfig(),
    *,
    depth0: Any = None,
    K0: Any = None,
    device: Any = "auto",
) -> EventSample:
    """The event modality of one image: frames along a random motion, thresholds, simulation.

    Args:
        image: (H, W, 3) uint8 sRGB (or float in [0, 1]) source image, numpy or torch.
        rng: the sample's own generator (draw order in the module doc).
        config: EventConfig.
        depth0: (H, W) float32 z-depth (0 = no value), and K0: (3, 3) intrinsics in pixels;
            required by the "mesh" source.
        device: Warp device.

    Returns:
        EventSample (numpy arrays).
    """
    dev = resolve_device(device)
    lum = linear_luminance(image, device=dev)
    if config.source == "mesh":
        if depth0 is None or K0 is None:
            raise InvalidValueError("depth0/K0", "the mesh event source needs the source depth and intrinsics")
        frames = mesh_frames(lum, depth0, K0, rng, config)
    else:
        frames = homography_frames(lum, rng, config)
    thresholds = draw_thresholds(rng, tuple(lum.shape), config)
    seed = int(rng.integers(0, 2**31))
    model = dict(refractory=config.refractory, sigma_c=config.sigma_c, leak_rate=config.leak_rate,
                 shot_rate=config.shot_rate, seed=seed)
    args = (frames.log_frames, frames.times, thresholds.c_pos, thresholds.c_neg)
    ev = event_kernels.simulate_events(*args, mask=frames.mask, device=dev, **model)
    counts = event_kernels.count_events(*args, mask=frames.mask, device=dev, **model)
    height, width = (int(v) for v in lum.shape)
    stream = EventStream(ev.x.numpy(), ev.y.numpy(), ev.t.numpy(), ev.p.numpy(), height, width)
    params = {
        "config": asdict(config),
        "threshold": thresholds.c,
        "c_pos": thresholds.c_pos,  # a float, or an (H, W) array with per-pixel variation
        "c_neg": thresholds.c_neg,
        "seed": seed,
        "times": frames.times.tolist(),
        "motion": frames.motion,
        "simulator": "esim",
    }
    return EventSample(stream, counts.last.numpy(), counts.net.numpy(), frames.mask.cpu().numpy(), thresholds, params)


def make_events_batch(
    images: Sequence[Any],
    rngs: Sequence[np.random.Generator],
    config: EventConfig = EventConfig(),
    *,
    depths: Sequence[Any] | None = None,
    Ks: Sequence[Any] | None = None,
    device: Any = "auto",
) -> list[EventSample]:
    """``make_events`` over a batch: images (B, H, W, 3) or a list, one generator per sample (so
    a sample's events do not depend on the batch it is in); depths/Ks per sample for "mesh"."""
    if len(rngs) != len(images):
        raise ShapeError("rngs", f"one generator per image ({len(images)})", len(rngs))
    for name, seq in (("depths", depths), ("Ks", Ks)):
        if seq is not None and len(seq) != len(images):
            raise ShapeError(name, f"one entry per image ({len(images)})", len(seq))
    return [
        make_events(
            image, rng, config,
            depth0=None if depths is None else depths[i], K0=None if Ks is None else Ks[i], device=device,
        )
        for i, (image, rng) in enumerate(zip(images, rngs))
    ]


# ---------------------------------------------------------------------------------------------
# Event images


def polarity_frame(last: Any) -> np.ndarray:
    """DSEC/MINIMA event frame from per-pixel last polarities.

    Args:
        last: (H, W) integer, polarity of each pixel's last event (+1 / −1), 0 = none
            (``EventSample.last``, ``count_events(...).last``).

    Returns:
        (H, W, 3) uint8 RGB: white background, +1 → (0, 0, 255) blue, −1 → (255, 0, 0) red.
    """
    a = last.numpy() if isinstance(last, wp.array) else np.asarray(last)
    if a.ndim != 2 or a.dtype.kind not in "iu":
        raise ShapeError("last", "(H, W) integer array", f"{a.shape} {a.dtype}")
    out = np.empty((*a.shape, 3), np.uint8)
    out[:] = BACKGROUND_RGB
    out[a > 0] = POSITIVE_RGB
    out[a < 0] = NEGATIVE_RGB
    return out


def voxel_grid(
    stream: EventStream, bins: int, *, normalize: bool = True, t_range: tuple[float, float] | None = None
) -> np.ndarray:
    """DSEC's voxel grid (``scripts/dataset/representations.py`` ``VoxelGrid``).

    Each event adds its polarity ±1 (DSEC's 2p − 1) to bins ⌊τ⌋ and ⌊τ⌋ + 1 with weights
    1 − |bin − τ|, τ = (bins − 1)(t − t_first)/(t_last − t_first); events sit on pixel centres,
    so DSEC's trilinear weights in x and y are 1 at the event's pixel. ``t_range`` replaces
    (t_first, t_last) of the stream (DSEC uses the first and last event); when t_last = t_first
    every event goes to bin 0 (DSEC would divide by zero). With ``normalize``, non-zero entries
    become (v − mean)/std (std with N − 1, as torch's; only the mean is removed when std is 0 or
    undefined). Accumulated in float64 on the host, in event order (deterministic).

    Returns:
        (bins, H, W) float32.
    """
    if not isinstance(bins, (int, np.integer)) or bins < 1:
        raise InvalidValueError("bins", f"must be an integer ≥ 1, got {bins!r}")
    grid = np.zeros(bins * stream.height * stream.width, np.float64)
    if len(stream):
        t = np.asarray(stream.t, np.float64)
        t0, t1 = (float(t[0]), float(t[-1])) if t_range is None else (float(t_range[0]), float(t_range[1]))
        tau = (bins - 1) * (t - t0) / (t1 - t0) if t1 > t0 else np.zeros_like(t)
        lower = np.floor(tau).astype(np.int64)
        value = np.asarray(stream.p, np.float64)
        pixel = np.asarray(stream.y, np.int64) * stream.width + np.asarray(stream.x, np.int64)
        for b in (lower, lower + 1):
            keep = (b >= 0) & (b < bins)
            weight = value * (1.0 - np.abs(b - tau))
            grid += np.bincount(b[keep] * stream.height * stream.width + pixel[keep], weight[keep], grid.size)
    if normalize:
        nz = grid != 0
        if nz.any():
            mean = grid[nz].mean()
            std = grid[nz].std(ddof=1) if nz.sum() > 1 else 0.0
            grid[nz] = (grid[nz] - mean) / std if std > 0 else grid[nz] - mean
    return grid.reshape(bins, stream.height, stream.width).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Raw stream files


def save_events(path: str | Path, stream: EventStream, params: Mapping[str, Any] | None = None) -> None:
    """Write a raw event stream losslessly to ``path`` (.npz, readable with numpy alone).

    Keys: ``format_version`` (int), ``height``, ``width`` (int), ``x``, ``y`` (int32), ``t``
    (float64 seconds), ``p`` (int8 ±1), ``params_json`` (str: the JSON-able parameters) and
    ``param.NAME`` for each parameter that is a numpy array (e.g. per-pixel thresholds). Written
    to a temporary name and renamed, so a killed run leaves no partial file.
    """
    path = Path(path)
    params = dict(params or {})
    arrays = {f"param.{k}": v for k, v in params.items() if isinstance(v, np.ndarray)}
    plain = {k: v for k, v in params.items() if not isinstance(v, np.ndarray)}
    members = {
        "format_version": np.int64(FORMAT_VERSION),
        "height": np.int64(stream.height),
        "width": np.int64(stream.width),
        "x": np.asarray(stream.x, np.int32),
        "y": np.asarray(stream.y, np.int32),
        "t": np.asarray(stream.t, np.float64),
        "p": np.asarray(stream.p, np.int8),
        "params_json": np.array(json.dumps(plain, sort_keys=True)),
        **arrays,
    }
    tmp = path.with_name(path.name + ".tmp")
    # np.savez's layout (one .npy member per key, deflated), but with a fixed member date, so the
    # same events give the same bytes (np.savez stamps the write time)
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for key, value in members.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with archive.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
    os.replace(tmp, path)


def load_events(path: str | Path) -> tuple[EventStream, dict]:
    """Read a file written by ``save_events`` → (EventStream, params); InputError if unusable."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except Exception as exc:  # missing, truncated, not a zip, pickled content
        raise InputError(path, f"not a readable event file ({type(exc).__name__}: {exc})") from None
    want = {"format_version": "i", "height": "i", "width": "i", "x": "i", "y": "i", "t": "f", "p": "i", "params_json": "U"}
    for key, kind in want.items():
        if key not in data or data[key].dtype.kind != kind:
            raise InputError(path, f"missing or mistyped key {key!r}")
    if int(data["format_version"]) != FORMAT_VERSION:
        raise InputError(path, f"format_version {int(data['format_version'])} is not {FORMAT_VERSION}")
    n = len(data["t"])
    if any(data[k].shape != (n,) for k in ("x", "y", "t", "p")):
        raise InputError(path, "x, y, t, p must be 1-D arrays of one length")
    try:
        params = json.loads(str(data["params_json"]))
    except json.JSONDecodeError as exc:
        raise InputError(path, f"params_json is not JSON ({exc})") from None
    params.update({k[len("param."):]: v for k, v in data.items() if k.startswith("param.")})
    stream = EventStream(
        data["x"].astype(np.int32), data["y"].astype(np.int32), data["t"].astype(np.float64),
        data["p"].astype(np.int8), int(data["height"]), int(data["width"]),
    )
    return stream, params
