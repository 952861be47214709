"""The view transformation (paper section 3.1, supplementary A): source image + depth → novel
views with exact ground truth, and the paper's random sampling of those views.

``synthesize_views`` chains the Warp kernels (project → cull → rasterise → resolve → visibility)
for B views in one batch; ``sample_views`` draws the paper's random depth perturbation,
intrinsics and extrinsics first. Conventions are the README's: OpenCV camera axes, z-depth with
0 = no value, pixel (row i, column j) centred at (x = j, y = i), ``T_0to1`` maps camera-0 points
to camera 1.
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import warp as wp

from anymatch_warp.errors import ConfigError, InvalidValueError, ShapeError
from anymatch_warp.kernels import geometry, raster
from anymatch_warp.kernels.arrays import check_intrinsics_values, is_torch, resolve_device, to_numpy, to_warp

# ---------------------------------------------------------------------------------------------
# Array-library neutrality: numpy in → numpy out, torch in → torch out.


def _host64(x: Any, name: str) -> np.ndarray:
    """A small argument (K, T) as float64 numpy, for validation."""
    try:
        return np.asarray(to_numpy(x), dtype=np.float64)
    except (TypeError, ValueError):
        raise ShapeError(name, "a numeric array", type(x).__name__) from None


def _batched(m: np.ndarray, name: str, trailing: tuple[int, int], n_views: int | None) -> np.ndarray:
    if m.shape == trailing:
        m = m[None]
    if m.ndim != 3 or m.shape[1:] != trailing:
        raise ShapeError(name, f"shape {trailing} or (B, {trailing[0]}, {trailing[1]})", m.shape)
    if n_views is not None and m.shape[0] != n_views:
        if m.shape[0] == 1:
            return np.repeat(m, n_views, axis=0)
        raise ShapeError(name, f"batch 1 or B={n_views}", m.shape)
    return m


def check_intrinsics(K: Any, name: str, n_views: int | None = None) -> np.ndarray:
    """Validate pinhole intrinsics: (3, 3) or (B, 3, 3), finite, fx, fy > 0, zero skew, last row
    (0, 0, 1). Returns (B, 3, 3) float64."""
    m = _batched(_host64(K, name), name, (3, 3), n_views)
    check_intrinsics_values(m, name)
    return m


def check_pose(T: Any, name: str, n_views: int | None = None, atol: float = 1e-4) -> np.ndarray:
    """Validate rigid poses: (4, 4) or (B, 4, 4), finite, bottom row (0, 0, 0, 1), R orthonormal
    with det +1 (to ``atol``). Returns (B, 4, 4) float64."""
    m = _batched(_host64(T, name), name, (4, 4), n_views)
    if not np.all(np.isfinite(m)):
        raise InvalidValueError(name, "contains non-finite values")
    if np.any(np.abs(m[:, 3] - [0, 0, 0, 1]) > 0):
        raise InvalidValueError(name, "bottom row must be (0, 0, 0, 1)")
    R = m[:, :3, :3]
    ortho = np.abs(np.einsum("bji,bjk->bik", R, R) - np.eye(3)).max(axis=(1, 2))
    if np.any(ortho > atol) or np.any(np.linalg.det(R) < 0):
        raise InvalidValueError(name, f"is not rigid: R must be a rotation (max |RᵀR − I| = {ortho.max():.2e}, "
                                      f"det R = {np.linalg.det(R).min():+.3f})")
    return m


# The renderer's settings as the render job uses them (the defaults below): format-2 datasets
# record them and re-render their views with them on load.
RENDER_SETTINGS = {"eps": 1e-6, "edge_rtol": 0.04, "near": 1e-3, "visibility_rtol": 1e-2}

# ---------------------------------------------------------------------------------------------
# synthesize_views


@dataclass
class ViewSynthesis:
    """Novel views and their exact ground truth (numpy arrays, or torch tensors for torch input).

    image1:   (B, H1, W1, C) the novel view, the source image's dtype (uint8 rounded); holes 0.
    valid1:   (B, H1, W1) bool, True where view 1 is reprojected from view 0, False in holes.
    depth1:   (B, H1, W1) float32 z-depth in camera 1; 0 in holes.
    corr1to0: (B, H1, W1, 2) float32 for each pixel of view 1 its source pixel (x, y) in view 0; NaN in holes.
    corr0to1: (B, H, W, 2) float32 where each pixel of view 0 projects in view 1 (may be outside
              the image); NaN where depth0 = 0 or the point is behind camera 1's near plane.
    visible0: (B, H, W) bool, True where the view-0 pixel lands in view 1 and is the surface seen there.
    overlap0: (B,) float64, visible0 pixels over pixels with depth0 > 0.
    overlap1: (B,) float64, valid1 pixels over all view-1 pixels.

    A renderer call with ``view0_maps=False`` skips the view-0 pass: corr0to1, visible0 and the
    overlaps are then None; with ``overlaps=False``, the overlaps alone.
    """

    image1: Any
    valid1: Any
    depth1: Any
    corr1to0: Any
    corr0to1: Any
    visible0: Any
    overlap0: Any
    overlap1: Any

    def view(self, k: int) -> "ViewSynthesis":
        """The k-th view, without the batch axis (overlaps become Python floats)."""
        fields = {f.name: None if getattr(self, f.name) is None else getattr(self, f.name)[k]
                  for f in dataclasses.fields(self)}
        for name in ("overlap0", "overlap1"):
            fields[name] = None if fields[name] is None else float(fields[name])
        return ViewSynthesis(**fields)


def _depth_range(depth: Any) -> Any:
    """The (min, max) of a torch depth tensor as a (2,) tensor on its device, one reduction
    (NaN propagates into both): what ``_check_depth_range`` reads back, once, on the host."""
    import torch

    return torch.stack(torch.aminmax(depth.detach()))


def _check_depth_range(low_high: Any, name: str, *, at_most: float | None = None) -> None:
    """Raise unless ``low_high`` = (min, max) of a depth map is finite, ≥ 0 (and ≤ ``at_most``)."""
    low, high = (float(v) for v in low_high)
    if not (low >= 0 and np.isfinite(high) and (at_most is None or high <= at_most)):
        raise InvalidValueError(name, _depth_rule(at_most))


def _deferred_depth_check(low_high: Any, name: str, *, at_most: float | None = None) -> Any:
    """A callable that reads ``low_high`` (``_depth_range``'s tensor, or None: nothing to check)
    and raises as ``_check_depth_range`` does. The renderer calls it once every launch is
    queued: the read waits for the device, and the kernels bear any depth values."""
    if low_high is None:
        return lambda: None
    return lambda: _check_depth_range(low_high.tolist(), name, at_most=at_most)


def _check_depth(depth0: Any, name: str, *, at_most: float | None = None) -> Any:
    """Depth values must be finite and ≥ 0 (and ≤ ``at_most`` where given); for a device tensor,
    one reduction and one host synchronisation."""
    if is_torch(depth0):
        if depth0.numel():
            _check_depth_range(_depth_range(depth0).tolist(), name, at_most=at_most)
        return depth0
    d = np.asarray(depth0)
    if d.dtype.kind not in "fiu":
        raise ShapeError(name, "a float32 array", d.dtype)
    if not np.all(np.isfinite(d)) or np.any(d < 0) or (at_most is not None and np.any(d > at_most)):
        raise InvalidValueError(name, _depth_rule(at_most))
    return d


def _depth_rule(at_most: float | None) -> str:
    if at_most is None:
        return "must be finite and ≥ 0 (0 = no value)"
    return f"relative depth must be normalised to (0, {at_most:g}] (0 = no value)"


# The small per-view parameters go to the device in one copy, packed as float32: K0 (B·9), T_0to1
# (B·16), K1 (B·9), alpha (B), beta (B).
_PARAMETER_LAYOUT = ((wp.mat33, 9), (wp.mat44, 16), (wp.mat33, 9), (wp.float32, 1), (wp.float32, 1))


class _Parameters:
    """The device buffer of B views' parameters, its typed views (K0, T_0to1, K1, alpha, beta)
    and the host array they are packed in (on the CPU, the device buffer itself)."""

    def __init__(self, n_views: int, device: Any):
        self.n_views = n_views
        self.buffer = wp.empty(n_views * sum(n for _, n in _PARAMETER_LAYOUT), dtype=wp.float32, device=device)
        if device.is_cpu:
            self.host, self.host_array = self.buffer.numpy(), None
        else:  # pageable: a copy stages it at once, so the next call may refill it
            self.host = np.empty(self.buffer.shape[0], np.float32)
            self.host_array = wp.array(self.host, dtype=wp.float32, device="cpu", copy=False)
        self.views, self.segments, start = [], [], 0
        for dtype, n in _PARAMETER_LAYOUT:
            stop = start + n * n_views
            self.views.append(wp.array(ptr=self.buffer.ptr + 4 * start, dtype=dtype, shape=(n_views,), device=device))
            self.segments.append(self.host[start:stop])
            start = stop

    def upload(self, *values: np.ndarray | None) -> list[wp.array]:
        """Pack ``values`` (K0 (B, 3, 3), T_0to1 (B, 4, 4), K1, alpha (B,), beta (B,); None: left as
        it is) as float32 and copy them to the device in one copy; their device arrays."""
        for segment, value in zip(self.segments, values):
            if value is not None:
                np.copyto(segment, np.reshape(value, -1), casting="same_kind")
        if self.host_array is not None:
            wp.copy(self.buffer, self.host_array)
        return self.views


class ViewRenderer:
    """The view transformation's renderer: B novel views with exact ground truth per call, through
    the fused launches, reusing its device buffers (mesh vertices, cell flags, raster keys, the
    rasteriser's queue, the overlap counters, the per-view parameters and the float copy of an
    8-bit image) from call to call. The outputs are fresh arrays each call, or ``out``'s:
    numpy in → numpy out; torch in → torch out on the device, written in place by the kernels
    (zero-copy; an 8-bit image's view is rounded to uint8 in the resolve kernel, the overlaps are
    counted on the device). A torch call synchronises with the device once, at its end, to check
    the depth's values (one reduction, queued before the launches and read after them all, so
    the host never waits while it still has launches to make): the kernels bear any values
    (NaN, ±inf and negative depths give triangles that are rejected or clipped to view 1, so the
    work stays bounded), and a call with bad depth raises ``InvalidValueError`` after them,
    returning nothing (``out``'s arrays are then overwritten with meaningless values); nothing
    else goes to the host.

    One renderer serves one thread at a time; :func:`synthesize_views` and :func:`sample_views`
    use one per thread and device. Its buffers are sized for the last shape it rendered.

        renderer = ViewRenderer("cuda:0")
        views = renderer.synthesize(image, depth0, K0, K1, T_0to1)           # any depth
        depth0, views = renderer.sample(image, depth_rel, alpha, beta, K, T)  # eq. 1 fused in
        renderer.sample(image, depth_rel, alpha, beta, K, T, out=views, out_depth0=depth0)  # reuse
    """

    def __init__(self, device: Any = "auto", *, raster_options: dict | None = None):
        """``raster_options``: ``rasterize_grid``'s schedule options (``direct_pixels``,
        ``large_pixels``, ``rounds``, ``max_registers``, ``cpu_rows``) instead of its defaults; they
        change the speed only, never the result."""
        self.device = resolve_device(device)
        self.raster_options = dict(raster_options or {})
        self._shape: tuple | None = None
        self._vertices = self._cells = self._keys = self._workspace = self._counts = None
        self._parameters: _Parameters | None = None
        self._image_float = None  # a torch image's float32 copy, reused while its shape stays

    def _buffers(self, n_views: int, height: int, width: int, size1: tuple[int, int]) -> None:
        shape = (n_views, height, width, *size1)
        if shape != self._shape:
            d = self.device
            self._vertices = wp.empty((n_views, height, width), dtype=wp.vec4, device=d)
            self._cells = wp.empty((n_views, height - 1, width - 1), dtype=wp.uint8, device=d)
            self._keys = wp.empty((n_views, *size1), dtype=wp.uint64, device=d)
            self._workspace = raster.make_raster_workspace((n_views, height, width), device=d)
            self._counts = wp.empty((n_views, 3), dtype=wp.int32, device=d)
            self._shape = shape

    @property
    def buffers(self) -> dict[str, Any]:
        """The last call's internal device buffers, for diagnostics: ``vertices`` (B, H, W) wp.vec4,
        ``cells`` (B, H−1, W−1) uint8, ``keys`` (B, H1, W1) uint64, ``workspace`` (the
        rasteriser's), ``counts`` (B, 3) int32 (valid1, visible0, depth0 > 0 per view); None
        before the first call. A later call overwrites them."""
        return {"vertices": self._vertices, "cells": self._cells, "keys": self._keys, "workspace": self._workspace,
                "counts": self._counts}

    def _upload(self, n_views: int, *values: np.ndarray | None) -> list[wp.array]:
        if self._parameters is None or self._parameters.n_views != n_views:
            self._parameters = _Parameters(n_views, self.device)
        return self._parameters.upload(*values)

    def synthesize(self, image: Any, depth0: Any, K0: Any, K1: Any, T_0to1: Any, *,
                   size1: tuple[int, int] | None = None, edge_rtol: float = 0.04, near: float = 1e-3,
                   visibility_rtol: float = 1e-2, out: ViewSynthesis | None = None,
                   view0_maps: bool = True, overlaps: bool = True) -> ViewSynthesis:
        """Render B novel views of one source view's mesh (:func:`synthesize_views` documents the
        arguments and the result). ``out``: a ViewSynthesis of this call's shapes and kinds (say
        an earlier result) to write into and return, instead of fresh arrays. ``view0_maps``:
        False skips the view-0 pass (corr0to1, visible0 and the overlaps are then None; the
        other fields are the same bits), for a caller that needs view 1's maps alone;
        ``overlaps``: False leaves the overlaps uncounted (None)."""
        as_torch = is_torch(image) or is_torch(depth0)
        if not is_torch(depth0):
            depth0 = _check_depth(depth0, "depth0")
        if depth0.ndim != 3:
            raise ShapeError("depth0", "shape (B, H, W)", tuple(depth0.shape))
        n_views, height, width = (int(v) for v in depth0.shape)
        if height < 2 or width < 2:
            raise ShapeError("depth0", "H ≥ 2 and W ≥ 2", tuple(depth0.shape))
        # a device tensor's values are checked on the device while the host checks the rest
        depth_range = _depth_range(depth0) if is_torch(depth0) and depth0.numel() else None
        k0, k1 = check_intrinsics(K0, "K0", n_views), check_intrinsics(K1, "K1", n_views)
        pose = check_pose(T_0to1, "T_0to1", n_views)
        size1 = (height, width) if size1 is None else (int(size1[0]), int(size1[1]))
        image, is_uint8 = _check_image(image, n_views, height, width)
        k0_w, pose_w, k1_w, _, _ = self._upload(n_views, k0, pose, k1, None, None)
        attributes, depth_in = self._device_inputs(image, depth0, as_torch)
        outputs = _Outputs(self.device, as_torch, out, view0_maps=view0_maps, overlaps=overlaps)
        self._buffers(n_views, height, width, size1)
        geometry.grid_from_depth(depth_in, k0_w, pose_w, k1_w, rtol=edge_rtol, device=self.device,
                                 out=(self._vertices, self._cells))
        views = self._render(attributes, depth_in, (height, width), size1, near, visibility_rtol, is_uint8, outputs)
        _deferred_depth_check(depth_range, "depth0")()
        return views

    def sample(self, image: Any, depth_rel: Any, alpha: Any, beta: Any, K: Any, T_0to1: Any, *,
               eps: float = 1e-6, edge_rtol: float = 0.04, near: float = 1e-3,
               visibility_rtol: float = 1e-2, out: ViewSynthesis | None = None,
               out_depth0: Any = None, view0_maps: bool = True, overlaps: bool = True) -> tuple[Any, ViewSynthesis]:
        """The paper's view transformation with the depth perturbation (eq. 1) fused into the mesh
        launch: B views of one relative depth map, each with its own α, β, K (= K0 = K1) and pose.

        Args:
            image: (H, W, C) or (B, H, W, C) uint8 or float source image(s).
            depth_rel: (H, W) or (B, H, W) float32 relative depth in (0, 1], 0 = no value.
            alpha, beta: (B,) disparity scale and shift per view; K: (B, 3, 3) intrinsics in
                pixels; T_0to1: (B, 4, 4) poses.
            out, out_depth0: optional arrays to write the views and the perturbed depth into
                (the kinds and shapes this call returns: say an earlier call's results).
            view0_maps, overlaps: False skips the view-0 pass, or the overlaps alone (as in ``synthesize``).

        Returns:
            (depth0, views): (B, H, W) float32 perturbed z-depth of view 0 (numpy, or torch for
            torch input), and the ViewSynthesis, bit-identical to
            ``synthesize(image, depth0, K, K, T_0to1)``.
        """
        depth0, views, check = self._sample(image, depth_rel, alpha, beta, K, T_0to1, eps=eps, edge_rtol=edge_rtol,
                                            near=near, visibility_rtol=visibility_rtol, out=out, out_depth0=out_depth0,
                                            view0_maps=view0_maps, overlaps=overlaps)
        check()
        return depth0, views

    def _sample(self, image: Any, depth_rel: Any, alpha: Any, beta: Any, K: Any, T_0to1: Any, *, eps: float,
                edge_rtol: float, near: float, visibility_rtol: float, out: ViewSynthesis | None = None,
                out_depth0: Any = None, drawn: bool = False, view0_maps: bool = True,
                overlaps: bool = True) -> tuple[Any, ViewSynthesis, Any]:
        """``sample`` but for the depth check, returned as a callable to call once the caller's host
        work is done (it waits for the device and raises for bad depth); ``drawn``: K (B, 3, 3)
        and T_0to1 (B, 4, 4) are float64 arrays that ``_draw_view_arrays`` made (valid by
        construction: ``ViewRanges`` checks its ranges), so their checks, host time before the
        first launch, are skipped."""
        as_torch = is_torch(image) or is_torch(depth_rel)
        d_rel = depth_rel if is_torch(depth_rel) else _check_depth(depth_rel, "depth_rel", at_most=1.0)
        if d_rel.ndim == 2:
            d_rel = d_rel[None]
        if d_rel.ndim != 3:
            raise ShapeError("depth_rel", "shape (H, W) or (B, H, W)", tuple(d_rel.shape))
        depth_range = _depth_range(d_rel) if is_torch(d_rel) and d_rel.numel() else None
        a = np.asarray(to_numpy(alpha), np.float32).reshape(-1)
        b = np.asarray(to_numpy(beta), np.float32).reshape(-1)
        n_views = len(a)
        if len(b) != n_views or n_views < 1 or d_rel.shape[0] not in (1, n_views):
            raise ShapeError("alpha, beta, depth_rel", f"B views each (alpha: {len(a)}, beta: {len(b)})",
                             tuple(d_rel.shape))
        height, width = (int(v) for v in d_rel.shape[1:])
        if height < 2 or width < 2:
            raise ShapeError("depth_rel", "H ≥ 2 and W ≥ 2", tuple(d_rel.shape))
        if drawn:
            k, pose = K, T_0to1
        else:
            k, pose = check_intrinsics(K, "K", n_views), check_pose(T_0to1, "T_0to1", n_views)
        image, is_uint8 = _check_image(image, n_views, height, width)
        k_w, pose_w, _, alpha_w, beta_w = self._upload(n_views, k, pose, None, a, b)
        attributes, rel_in = self._device_inputs(image, d_rel, as_torch)
        outputs = _Outputs(self.device, as_torch, out, out_depth0, view0_maps=view0_maps, overlaps=overlaps)
        depth0 = outputs.make_depth0((n_views, height, width))
        self._buffers(n_views, height, width, (height, width))
        geometry.grid_from_relative_depth(rel_in, alpha_w, beta_w, k_w, pose_w, k_w, eps=eps, rtol=edge_rtol,
                                          device=self.device, out=(self._vertices, self._cells), out_depth=depth0)
        views = self._render(attributes, depth0, (height, width), (height, width), near, visibility_rtol, is_uint8,
                             outputs)
        return outputs.depth0(), views, _deferred_depth_check(depth_range, "depth_rel", at_most=1.0)

    def _device_inputs(self, image: Any, depth: Any, as_torch: bool) -> tuple[Any, wp.array]:
        """The image as float32 attributes (a torch tensor, or numpy) and the depth as a float32
        ``wp.array`` on the device."""
        d = self.device
        if as_torch:
            import torch

            tdev = wp.device_to_torch(d)
            if not is_torch(image):
                attributes = torch.as_tensor(np.asarray(image, np.float32), device=tdev)
            elif image.dtype == torch.float32 and image.device == torch.device(tdev):
                attributes = image
            else:  # converted into a buffer kept for the next call (uint8 → float32 is exact)
                if self._image_float is None or self._image_float.shape != image.shape:
                    self._image_float = torch.empty(image.shape, dtype=torch.float32, device=tdev)
                attributes = self._image_float.copy_(image.detach())
            depth = depth.to(tdev, torch.float32) if is_torch(depth) else \
                torch.as_tensor(np.asarray(depth, np.float32), device=tdev)
        else:
            attributes, depth = np.asarray(image, np.float32), np.asarray(depth, np.float32)
        return attributes, to_warp(depth, "depth", wp.float32, d)

    def _render(self, attributes: Any, depth_in: wp.array, size0: tuple[int, int], size1: tuple[int, int],
                near: float, visibility_rtol: float, is_uint8: bool, outputs: "_Outputs") -> ViewSynthesis:
        d = self.device
        raster.rasterize_grid(self._vertices, self._cells, size1=size1, near=near, workspace=self._workspace,
                              device=d, out=self._keys, **self.raster_options)
        # the outputs are made while the device rasterises
        outputs.make_views(int(depth_in.shape[0]), size0, size1, int(attributes.shape[-1]), is_uint8)
        raster.resolve_pixels(self._keys, self._vertices, attributes, device=d, out=outputs.pixels)
        if outputs.view0_maps:
            raster.resolve_source_visibility(self._keys, self._vertices, self._cells, near=near, rtol=visibility_rtol,
                                             device=d, out=outputs.source)
        if outputs.overlaps_counted:
            raster.view_overlaps(outputs.pixels.valid, outputs.source[1], depth_in, counts=self._counts, device=d,
                                 out=outputs.overlaps)
        return outputs.result()


class _Outputs:
    """One call's output arrays: the ``wp.array``s the kernels write (``pixels``, ``source``,
    ``overlaps``, ``depth0_array``) and the caller's arrays they are (torch: the same memory) or
    become (numpy: host copies, or ``out``'s arrays filled). Made in two steps, the perturbed
    depth before the mesh launch and the views' arrays while the device rasterises. Without
    ``view0_maps``, the view-0 pass's arrays (corr0to1, visible0, the overlaps) are not made and
    the result has None for them (``out``'s are left as they are); without ``overlaps``, the
    overlaps alone."""

    _FIELDS = ("image1", "valid1", "depth1", "corr1to0", "corr0to1", "visible0", "overlap0", "overlap1")
    _VIEW0_FIELDS = ("corr0to1", "visible0")
    _OVERLAP_FIELDS = ("overlap0", "overlap1")

    def __init__(self, device: Any, as_torch: bool, out: ViewSynthesis | None = None, out_depth0: Any = None, *,
                 view0_maps: bool = True, overlaps: bool = True):
        if out is not None and not isinstance(out, ViewSynthesis):
            raise ShapeError("out", "a ViewSynthesis", type(out).__name__)
        self.device, self.as_torch, self.out, self.out_depth0 = device, as_torch, out, out_depth0
        self.view0_maps = bool(view0_maps)
        self.overlaps_counted = self.view0_maps and bool(overlaps)  # visible0 counts into overlap0
        self.tensors: dict[str, Any] = {}
        self.arrays: dict[str, wp.array] = {}
        self.depth0_array: wp.array | None = None

    def _make(self, name: str, shape: tuple, np_dtype: Any, wp_dtype: Any, given: Any) -> wp.array:
        label = "out_depth0" if name == "depth0" else f"out.{name}"
        if self.as_torch:
            import torch

            tdev = torch.device(wp.device_to_torch(self.device))
            t_dtype = torch.bool if np_dtype is np.bool_ else getattr(torch, np.dtype(np_dtype).name)
            if given is None:
                given = torch.empty(shape, dtype=t_dtype, device=tdev)
            elif not (is_torch(given) and tuple(given.shape) == shape and given.dtype == t_dtype
                      and given.device == tdev and given.is_contiguous()):
                raise ShapeError(label, f"a contiguous {t_dtype} tensor of shape {shape} on {tdev}", _describe(given))
            self.tensors[name] = given
            array = wp.from_torch(given.view(torch.uint8) if t_dtype == torch.bool else given, dtype=wp_dtype)
        else:
            if given is not None and not (isinstance(given, np.ndarray) and given.shape == shape
                                          and given.dtype == np_dtype):
                raise ShapeError(label, f"a {np.dtype(np_dtype).name} numpy array of shape {shape}", _describe(given))
            array = wp.empty(shape[:-1] if wp_dtype == wp.vec2 else shape, dtype=wp_dtype, device=self.device)
        self.arrays[name] = array
        return array

    def make_depth0(self, shape0: tuple[int, int, int]) -> wp.array:
        """sample's perturbed depth (B, H, W) float32."""
        self.depth0_array = self._make("depth0", shape0, np.float32, wp.float32, self.out_depth0)
        return self.depth0_array

    def make_views(self, n_views: int, size0: tuple[int, int], size1: tuple[int, int], channels: int,
                   is_uint8: bool) -> None:
        """The ViewSynthesis' arrays (the image1 of an 8-bit image as uint8)."""
        shape1, shape0 = (n_views, *size1), (n_views, *size0)
        specs = {  # name: shape, numpy dtype, warp dtype of the kernels' view
            "image1": ((*shape1, channels), np.uint8 if is_uint8 else np.float32, wp.uint8 if is_uint8 else wp.float32),
            "valid1": (shape1, np.bool_, wp.uint8),
            "depth1": (shape1, np.float32, wp.float32),
            "corr1to0": ((*shape1, 2), np.float32, wp.vec2),
            "corr0to1": ((*shape0, 2), np.float32, wp.vec2),
            "visible0": (shape0, np.bool_, wp.uint8),
            "overlap0": ((n_views,), np.float64, wp.float64),
            "overlap1": ((n_views,), np.float64, wp.float64),
        }
        a = {name: self._make(name, *spec, None if self.out is None else getattr(self.out, name))
             for name, spec in specs.items()
             if (self.view0_maps or name not in self._VIEW0_FIELDS)
             and (self.overlaps_counted or name not in self._OVERLAP_FIELDS)}
        self.pixels = raster.ResolvedPixels(valid=a["valid1"], depth=a["depth1"], corr=a["corr1to0"],
                                            attributes=a["image1"])
        self.source = (a.get("corr0to1"), a.get("visible0"))
        self.overlaps = (a.get("overlap0"), a.get("overlap1"))

    def _host(self, name: str) -> Any:
        if self.as_torch:
            return self.tensors[name]
        value = self.arrays[name].numpy()  # on the CPU a view of the fresh array, else a host copy
        if value.dtype == np.uint8 and name in ("valid1", "visible0"):
            value = value.view(np.bool_)  # the kernels write 0 or 1
        given = self.out_depth0 if name == "depth0" else None if self.out is None else getattr(self.out, name)
        if given is not None:
            np.copyto(given, value)
            return given
        return value

    def depth0(self) -> Any:
        return self._host("depth0")

    def result(self) -> ViewSynthesis:
        views = ViewSynthesis(*(self._host(name) if name in self.arrays else None for name in self._FIELDS))
        return self.out if self.out is not None else views


def _describe(x: Any) -> str:
    """A short description of an array argument, for errors."""
    if x is None:
        return "None"
    return f"{type(x).__name__} {getattr(x, 'dtype', '')} {tuple(getattr(x, 'shape', ()))} " \
           f"{getattr(x, 'device', '')}".strip()


_RENDERERS = threading.local()  # one ViewRenderer per thread and device, for the functions below


def renderer_for(device: Any = "auto") -> ViewRenderer:
    """This thread's :class:`ViewRenderer` on ``device`` (made on first use)."""
    dev = resolve_device(device)
    renderers = _RENDERERS.__dict__.setdefault("by_device", {})
    if str(dev) not in renderers:
        renderers[str(dev)] = ViewRenderer(dev)
    return renderers[str(dev)]


def _check_image(image: Any, n_views: int, height: int, width: int) -> tuple[Any, bool]:
    image_shape = tuple(image.shape)
    if len(image_shape) == 2:
        image = image[..., None]
        image_shape = tuple(image.shape)
    if len(image_shape) == 3:
        spatial, batch_ok = image_shape[:2], True
    elif len(image_shape) == 4:
        spatial, batch_ok = image_shape[1:3], image_shape[0] in (1, n_views)
    else:
        spatial, batch_ok = (), False
    if spatial != (height, width) or not batch_ok:
        raise ShapeError("image", f"shape (H, W, C) or (1|B, H, W, C) with B={n_views}, H={height}, W={width}",
                         image_shape)
    return image, str(image.dtype) in ("uint8", "torch.uint8")


def synthesize_views(
    image: Any,
    depth0: Any,
    K0: Any,
    K1: Any,
    T_0to1: Any,
    *,
    size1: tuple[int, int] | None = None,
    edge_rtol: float = 0.04,
    near: float = 1e-3,
    visibility_rtol: float = 1e-2,
    device: Any = "auto",
) -> ViewSynthesis:
    """Render B novel views of one source view's mesh, with exact ground truth, in one batch.

    Args:
        image: (H, W, C) or (B, H, W, C) uint8 or float source image(s); (H, W) is one channel.
            One image is shared by all views.
        depth0: (B, H, W) float32 z-depth of view 0 (one map per view: perturbed depths differ), 0 = no value.
        K0, K1: (3, 3) or (B, 3, 3) intrinsics of views 0 and 1, pixels, zero skew.
        T_0to1: (4, 4) or (B, 4, 4) rigid poses, X1 = R·X0 + t.
        size1: (H1, W1) of view 1, default (H, W).
        edge_rtol: depth-edge culling threshold (``cull_depth_edges``).
        near: near plane of camera 1, in depth units; triangles reaching closer are rejected.
        visibility_rtol: relative depth tolerance of ``visible0``.
        device: "auto", "cpu" or "cuda:N".

    Returns:
        ViewSynthesis (deterministic: the same inputs give bit-identical outputs), rendered by this
        thread's :class:`ViewRenderer` on ``device``.
    """
    return renderer_for(device).synthesize(image, depth0, K0, K1, T_0to1, size1=size1, edge_rtol=edge_rtol,
                                           near=near, visibility_rtol=visibility_rtol)


def synthesize_view(image: Any, depth: Any, K0: Any, K1: Any, T_0to1: Any, **options: Any) -> ViewSynthesis:
    """``synthesize_views`` for one view: image (H, W, C), depth (H, W), K0, K1 (3, 3), T_0to1 (4, 4);
    the result's fields have no batch axis (see ``ViewSynthesis``)."""
    if tuple(getattr(depth, "shape", ())) and len(depth.shape) != 2:
        raise ShapeError("depth", "shape (H, W)", tuple(depth.shape))
    if len(tuple(getattr(image, "shape", ()))) not in (2, 3):
        raise ShapeError("image", "shape (H, W) or (H, W, C)", tuple(getattr(image, "shape", ())))
    for name, value, shape in (("K0", K0, (3, 3)), ("K1", K1, (3, 3)), ("T_0to1", T_0to1, (4, 4))):
        if tuple(np.shape(value) if not is_torch(value) else value.shape) != shape:
            raise ShapeError(name, f"shape {shape}", tuple(np.shape(value) if not is_torch(value) else value.shape))
    return synthesize_views(image, depth[None], K0, K1, T_0to1, **options).view(0)


# ---------------------------------------------------------------------------------------------
# The paper's random view transformation


def _pair(name: str, value: Any) -> tuple[float, float]:
    lo, hi = (float(v) for v in value)
    if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
        raise ConfigError(f"{name}: expected a range (low, high) with low ≤ high, got {value!r}")
    return lo, hi


@dataclass(frozen=True)
class ViewRanges:
    """Ranges the random view transformation draws from, uniformly (defaults: the paper's, §3.1).

    Attributes:
        f: focal length in units of the image width (fx = fy = f·W, principal point at the centre).
        alpha, beta: disparity scale α and shift β of eq. 1, D = 1/(α/D_r + β).
        rotation_deg: ranges of the rotation angles about camera x, y, z (R = Rz·Ry·Rx), degrees.
        t: ranges of t_x, t_y, t_z, in the units of the perturbed depth.
    """

    f: tuple[float, float] = (0.58, 0.88)
    alpha: tuple[float, float] = (0.5, 2.0)
    beta: tuple[float, float] = (0.0, 0.3)
    rotation_deg: tuple[tuple[float, float], ...] = ((-7.5, 7.5), (-7.5, 7.5), (-7.5, 7.5))
    t: tuple[tuple[float, float], ...] = ((-0.3, 0.3), (-0.3, 0.3), (-0.5, 0.5))

    def __post_init__(self):
        for name in ("f", "alpha", "beta"):
            object.__setattr__(self, name, _pair(name, getattr(self, name)))
        for name in ("rotation_deg", "t"):
            value = tuple(_pair(f"{name}[{i}]", r) for i, r in enumerate(getattr(self, name)))
            if len(value) != 3:
                raise ConfigError(f"{name}: expected three ranges (x, y, z), got {len(value)}")
            object.__setattr__(self, name, value)
        if self.f[0] <= 0 or self.alpha[0] <= 0:
            raise ConfigError(f"f and alpha must be positive, got f={self.f}, alpha={self.alpha}")

    def scaled(self, factor: float) -> "ViewRanges":
        """The same ranges with the extrinsic ones (rotation, translation) scaled by ``factor``
        (the paper's difficulty knob)."""
        scale = lambda rs: tuple((lo * factor, hi * factor) for lo, hi in rs)  # noqa: E731
        return dataclasses.replace(self, rotation_deg=scale(self.rotation_deg), t=scale(self.t))


DIFFICULTY_SCALE = {"easy": 0.5, "paper": 1.0, "hard": 1.5}


def intrinsics_from_focal(f: float, height: int, width: int) -> np.ndarray:
    """The paper's normalised intrinsics in pixels: fx = fy = f·W, cx = W/2 − 0.5, cy = H/2 − 0.5."""
    return np.array([[f * width, 0.0, 0.5 * width - 0.5], [0.0, f * width, 0.5 * height - 0.5], [0.0, 0.0, 1.0]])


def rotation_from_angles(angles_deg: Any) -> np.ndarray:
    """R = Rz(γ)·Ry(β)·Rx(α) for angles (α, β, γ) in degrees about the camera's x, y, z axes."""
    ax, ay, az = np.deg2rad(np.asarray(angles_deg, dtype=np.float64))
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def rotations_from_angles(angles_deg: Any) -> np.ndarray:
    """``rotation_from_angles`` of n angle triples at once: (n, 3) degrees → (n, 3, 3) float64,
    the same matrices bit for bit (the same operations, elementwise, and the same 3×3 products)."""
    a = np.deg2rad(np.asarray(angles_deg, dtype=np.float64).reshape(-1, 3))
    cos, sin = np.cos(a), np.sin(a)
    n = len(a)
    rx, ry, rz = np.zeros((n, 3, 3)), np.zeros((n, 3, 3)), np.zeros((n, 3, 3))
    rx[:, 0, 0], rx[:, 1, 1], rx[:, 1, 2], rx[:, 2, 1], rx[:, 2, 2] = 1, cos[:, 0], -sin[:, 0], sin[:, 0], cos[:, 0]
    ry[:, 0, 0], ry[:, 0, 2], ry[:, 1, 1], ry[:, 2, 0], ry[:, 2, 2] = cos[:, 1], sin[:, 1], 1, -sin[:, 1], cos[:, 1]
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = cos[:, 2], -sin[:, 2], sin[:, 2], cos[:, 2], 1
    return np.matmul(np.matmul(rz, ry), rx)


@dataclass
class ViewParams:
    """The random parameters of one view (as written to a dataset's manifest)."""

    f: float
    alpha: float
    beta: float
    rotation_deg: tuple[float, float, float]
    t: tuple[float, float, float]

    def as_dict(self) -> dict:
        return {"f": self.f, "alpha": self.alpha, "beta": self.beta, "rotation_deg": list(self.rotation_deg),
                "t": list(self.t)}


def draw_views_params(rng: np.random.Generator, n: int, ranges: ViewRanges = ViewRanges()) -> np.ndarray:
    """n views' parameters at once: (n, 9) float64 rows (f, α, β, 3 angles in degrees, 3 t), each
    drawn as ``draw_view_params`` draws one (nine uniform draws in that order; n rows from one
    generator are n successive single draws, bit for bit)."""
    lo = np.array([ranges.f[0], ranges.alpha[0], ranges.beta[0], *(r[0] for r in ranges.rotation_deg),
                   *(r[0] for r in ranges.t)])
    hi = np.array([ranges.f[1], ranges.alpha[1], ranges.beta[1], *(r[1] for r in ranges.rotation_deg),
                   *(r[1] for r in ranges.t)])
    return lo + (hi - lo) * rng.random((n, 9))


def _view_params(row: list[float]) -> ViewParams:
    return ViewParams(f=row[0], alpha=row[1], beta=row[2], rotation_deg=tuple(row[3:6]), t=tuple(row[6:9]))


def draw_view_params(rng: np.random.Generator, ranges: ViewRanges = ViewRanges()) -> ViewParams:
    """One view's parameters: nine uniform draws in a fixed order (f, α, β, 3 angles, 3 t), so n
    views from one generator equal n successive single draws."""
    return _view_params(draw_views_params(rng, 1, ranges)[0].tolist())


@dataclass
class ViewSamples:
    """``sample_views``' output for n views of one source image.

    depth0: (n, H, W) float32 perturbed z-depth D of view 0 (eq. 1), 0 = no value.
    K0, K1: (n, 3, 3) float64 intrinsics in pixels (K1 = K0: the paper keeps the camera).
    T_0to1: (n, 4, 4) float64 poses.
    params: the n drawn ViewParams.
    views: the ViewSynthesis of the n views (fields batched over n).
    """

    depth0: Any
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray
    params: list[ViewParams] = field(default_factory=list)
    views: ViewSynthesis | None = None


@dataclass
class ViewDraws:
    """The random part of ``sample_views`` for n views of one image, before rendering.

    params: the n ViewParams; K: (n, 3, 3) float64 intrinsics in pixels (K0 = K1); T_0to1: (n, 4, 4)
    float64 poses; alpha, beta: (n,) float32 disparity scale and shift of eq. 1.
    """

    params: list[ViewParams]
    K: np.ndarray
    T_0to1: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray


def draw_views(rng: np.random.Generator, n: int, height: int, width: int,
               ranges: ViewRanges = ViewRanges()) -> ViewDraws:
    """n views' parameters from ``rng`` (``draw_view_params`` n times), their K
    (``intrinsics_from_focal``) and T_0to1 (R from ``rotation_from_angles``, t) for an H×W image."""
    drawn, K, T, alpha, beta = _draw_view_arrays(rng, n, height, width, ranges)
    return ViewDraws([_view_params(row) for row in drawn.tolist()], K, T, alpha, beta)


def _draw_view_arrays(rng: np.random.Generator, n: int, height: int, width: int,
                      ranges: ViewRanges) -> tuple[np.ndarray, ...]:
    """``draw_views``' arrays without its ViewParams: the (n, 9) drawn rows
    (``draw_views_params``), K (n, 3, 3), T_0to1 (n, 4, 4) float64, alpha, beta (n,) float32."""
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise InvalidValueError("n", f"must be a positive integer, got {n!r}")
    drawn = draw_views_params(rng, int(n), ranges)  # all views at once, as n single draws
    K = np.zeros((n, 3, 3))  # intrinsics_from_focal, per view
    K[:, 0, 0] = K[:, 1, 1] = drawn[:, 0] * width
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = 0.5 * width - 0.5, 0.5 * height - 0.5, 1.0
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = rotations_from_angles(drawn[:, 3:6])
    T[:, :3, 3] = drawn[:, 6:9]
    alpha, beta = drawn[:, 1].astype(np.float32), drawn[:, 2].astype(np.float32)
    return drawn, K, T, alpha, beta


def sample_views_batch(
    images: Any,
    depth_rels: Any,
    draws: list[ViewDraws],
    *,
    eps: float = 1e-6,
    edge_rtol: float = 0.04,
    near: float = 1e-3,
    visibility_rtol: float = 1e-2,
    device: Any = "auto",
    renderer: ViewRenderer | None = None,
) -> ViewSamples:
    """``sample_views`` for many images in one renderer call: image i gets the views of ``draws[i]``.

    Args:
        images: (N, H, W, C) uint8 or float source images (numpy or torch).
        depth_rels: (N, H, W) float32 relative depths in (0, 1], 0 = no value.
        draws: N ViewDraws (``draw_views``), n_i views each.
        renderer: the ViewRenderer to use (default: this thread's on ``device``).

    Returns:
        ViewSamples over the Σ n_i views, image 0's first; each view bit-identical to what
        ``sample_views`` gives for its image alone with the same draws.
    """
    d = depth_rels if is_torch(depth_rels) else np.asarray(depth_rels)  # its values: checked by the renderer
    if d.ndim != 3 or len(d) != len(draws) or len(draws) < 1:
        raise ShapeError("depth_rels", f"shape (N, H, W) with N = {len(draws)} (one per draws)", tuple(d.shape))
    if len(tuple(images.shape)) != 4 or images.shape[0] != len(draws):
        raise ShapeError("images", f"shape (N, H, W, C) with N = {len(draws)}", tuple(images.shape))
    counts = [len(dr.params) for dr in draws]
    if is_torch(d):
        import torch

        depth_in = d.float()
        if len(draws) > 1:  # one image and depth map are broadcast over its views by the renderer
            repeats = torch.as_tensor(counts, device=d.device)
            depth_in = depth_in.repeat_interleave(repeats, 0)
            images = images.repeat_interleave(repeats.to(images.device), 0)
    else:
        depth_in = np.asarray(d, np.float32)
        if len(draws) > 1:
            depth_in, images = np.repeat(depth_in, counts, 0), np.repeat(np.asarray(images), counts, 0)
    K = np.concatenate([dr.K for dr in draws])
    T = np.concatenate([dr.T_0to1 for dr in draws])
    alpha, beta = np.concatenate([dr.alpha for dr in draws]), np.concatenate([dr.beta for dr in draws])
    renderer = renderer if renderer is not None else renderer_for(device)
    depth0, views = renderer.sample(images, depth_in, alpha, beta, K, T, eps=eps, edge_rtol=edge_rtol,
                                    near=near, visibility_rtol=visibility_rtol)
    params = [p for dr in draws for p in dr.params]
    return ViewSamples(depth0=depth0, K0=K, K1=K.copy(), T_0to1=T, params=params, views=views)


def sample_views(
    image: Any,
    depth_rel: Any,
    n: int,
    *,
    rng: np.random.Generator,
    ranges: ViewRanges = ViewRanges(),
    eps: float = 1e-6,
    edge_rtol: float = 0.04,
    near: float = 1e-3,
    visibility_rtol: float = 1e-2,
    device: Any = "auto",
) -> ViewSamples:
    """The paper's random view transformation for n views of one image, in one batched launch.

    Draws α, β, f, R, t per view from ``ranges`` (``draw_views``), perturbs the depth
    (eq. 1, on the device), builds K (``intrinsics_from_focal``) and T_0to1, and renders the n views.

    Args:
        image: (H, W, C) uint8 or float source image.
        depth_rel: (H, W) float32 relative depth in (0, 1], 0 = no value.
        n: number of views.
        rng: the sample's own generator (the render job seeds it from the run seed and the
            sample id, so a sample's views do not depend on which others run with it).

    Returns:
        ViewSamples.
    """
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise InvalidValueError("n", f"must be a positive integer, got {n!r}")
    d = depth_rel if is_torch(depth_rel) else np.asarray(depth_rel)  # its values: checked by the renderer
    if d.ndim != 2:
        raise ShapeError("depth_rel", "shape (H, W)", tuple(d.shape))
    height, width = (int(v) for v in d.shape)
    drawn, K, T, alpha, beta = _draw_view_arrays(rng, n, height, width, ranges)  # draw_views' draws
    depth_in = d.float() if is_torch(d) else np.asarray(d, np.float32)
    depth0, views, check = renderer_for(device)._sample(image, depth_in, alpha, beta, K, T, eps=eps,
                                                        edge_rtol=edge_rtol, near=near,
                                                        visibility_rtol=visibility_rtol, drawn=True)
    params = [_view_params(row) for row in drawn.tolist()]  # made while the device renders
    check()  # waits for the device (a torch depth's check), raises for bad depth
    return ViewSamples(depth0=depth0, K0=K, K1=K.copy(), T_0to1=T, params=params, views=views)
