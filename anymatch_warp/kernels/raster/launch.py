"""The rasteriser's host functions: shape checks, workspaces, the choice of kernels, and the launches.

The kernels take flat arrays (a (B, H, W) grid as B·H·W elements) bundled in structs
(``GridMesh``, ``KeyImage``, …): Warp indexes a 3-D array with a negative-index wrap and a 64-bit
stride product per dimension, which made integer arithmetic most of these kernels' instructions;
one int32 flat index serves every array of a grid. The launch functions take and return
(B, H, W) arrays.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp

from anymatch_warp.errors import InvalidValueError, ShapeError
from anymatch_warp.kernels.arrays import check_shape, flat_launch_size, output, same_device, to_warp
from anymatch_warp.kernels.grid_index import GridIndex, grid_index
from anymatch_warp.kernels.raster.constants import (
    DEFAULT_QUEUE_CAPACITY,
    DIRECT_PIXELS,
    EMPTY_KEY,
    LANES,
    LARGE_PIXELS,
    OVERFLOW_THREADS,
    PASS_MAX_REGISTERS,
    RASTER_GROUPS,
    RASTER_LANES,
    RASTER_ROUNDS,
)
from anymatch_warp.kernels.raster.keys import CountingKeyImage, KeyImage
from anymatch_warp.kernels.raster.lanes import CPU_LANE_SLOTS, lane_count_on
from anymatch_warp.kernels.raster.large import (
    LargeQueue,
    rasterize_large_counting_kernel,
    rasterize_large_kernel,
    rasterize_overflow_counting_kernel,
    rasterize_overflow_kernel,
)
from anymatch_warp.kernels.raster.overlap import COUNTS_PER_VIEW, count_view_pixels_kernel, overlap_fractions_kernel
from anymatch_warp.kernels.raster.resolve import (
    AttributeMap,
    ResolvedPixelArrays,
    SourceVisibilityArrays,
    resolve_pixels_kernel,
    resolve_source_visibility_kernel,
)
from anymatch_warp.kernels.raster.small import DrawSchedule, drawing_kernel


def _vertices(vertices: Any, device, sizes: dict) -> wp.array:
    v = to_warp(vertices, "vertices", wp.vec4, device)
    check_shape("vertices", v, ("B", "H", "W"), sizes)
    return v


def _vertices_and_mask(vertices: Any, cell_keep: Any, device, sizes: dict) -> tuple[wp.array, wp.array]:
    v = _vertices(vertices, device, sizes)
    m = to_warp(cell_keep, "cell_keep", wp.uint8, device)
    check_shape("cell_keep", m, ("B", sizes["H"] - 1, sizes["W"] - 1), sizes)
    return v, m


def _inverse_near(near: float) -> float:
    """1/near, as the kernels test corners against it (``in_front``)."""
    if not near > 0:
        raise InvalidValueError("near", f"must be a positive number, got {near!r}")
    return float(np.float32(1.0) / np.float32(near))


# Structs made per launch cost host time (some 6 µs for a GridIndex, set field by field), and a
# launch only reads them, so those that depend on sizes alone are made once per size.


@functools.lru_cache(maxsize=64)
def _grid(rows: int, cols: int) -> GridIndex:
    """``grid_index(rows, cols)``, made once per size."""
    return grid_index(rows, cols)


@functools.lru_cache(maxsize=64)
def _schedule(triangles: int, rounds: int, direct_pixels: int, large_pixels: int) -> DrawSchedule:
    """The ``DrawSchedule`` of these numbers, made once per set."""
    schedule = DrawSchedule()
    schedule.triangles = triangles
    schedule.rounds = rounds
    schedule.direct_pixels = direct_pixels
    schedule.large_pixels = large_pixels
    return schedule


def _mesh_inputs(vertices: wp.array, cell_keep: wp.array, inv_near: float) -> list:
    """A kernel's mesh parameters (``GridMesh``'s fields) for (B, H, W) ``vertices`` and their
    (B, H−1, W−1) ``cell_keep``."""
    return [vertices.flatten(), cell_keep.flatten(), _grid(*cell_keep.shape[1:]), inv_near]


def _key_image(keys: wp.array, hits: wp.array | None = None) -> KeyImage | CountingKeyImage:
    """The ``KeyImage`` of (B, H1, W1) ``keys``, a ``CountingKeyImage`` with (B, H1, W1) ``hits``."""
    image = KeyImage() if hits is None else CountingKeyImage()
    image.keys = keys.flatten()
    if hits is not None:
        image.hits = hits.flatten()
    image.grid = _grid(*keys.shape[1:])
    return image


@dataclass
class RasterWorkspace:
    """Scratch buffers of ``rasterize_grid`` for one (B, H, W) grid; a caller that rasterises in a
    loop makes one with ``make_raster_workspace`` and passes it each time (no allocation).

    cells: (B, H−1, W−1), the cell grid it is for. large: (capacity,) wp.vec4i (view, i, j, k) of
    the queued large triangles; large_count: (1,) int32.
    """

    cells: tuple[int, int, int]
    large: wp.array
    large_count: wp.array


_CAN_CAP_REGISTERS = "cuda_max_registers" in inspect.signature(wp.kernel).parameters


def _default_direct_pixels(device: Any, large_pixels: int) -> int:
    """``rasterize_grid``'s ``direct_pixels`` default (its docstring says why)."""
    return int(large_pixels) if lane_count_on(device) == 1 else DIRECT_PIXELS


# Whether the plain CPU draws with the row kernel by default (``rasterize_grid``'s ``cpu_rows``).
CPU_ROWS = True


def _draws_rows(device: Any, cpu_rows: bool | None) -> bool:
    """Whether ``rasterize_grid`` launches the row kernel on ``device``: on the plain CPU (one-lane
    groups) where ``cpu_rows`` (None: ``CPU_ROWS``) says so."""
    return lane_count_on(device) == 1 and (CPU_ROWS if cpu_rows is None else bool(cpu_rows))


def _register_cap(device: Any, max_registers: int | None) -> int | None:
    """The cap ``rasterize_grid`` compiles its drawing kernel with on ``device`` (None: none)."""
    if device.is_cpu or max_registers == 0 or (max_registers is None and not _CAN_CAP_REGISTERS):
        return None  # the compiler's choice
    return PASS_MAX_REGISTERS if max_registers is None else int(max_registers)


def default_drawing_kernel(device: Any = None) -> wp.Kernel:
    """The drawing kernel that ``rasterize_grid`` launches first with its defaults on ``device``. A
    register-capped kernel lives in a module of its own, which loading the drawing kernel's module
    does not load: ``kernels.load_kernels`` loads it too. On the plain CPU, the row kernel."""
    device = wp.get_device(device)
    return drawing_kernel(max_registers=_register_cap(device, None), rows=_draws_rows(device, None))


def make_raster_workspace(
    shape: tuple[int, int, int], *, large_capacity: int = DEFAULT_QUEUE_CAPACITY, device: Any = None
) -> RasterWorkspace:
    """A workspace for grids of ``shape`` (B, H, W) (the ``vertices`` of ``rasterize_grid``), queueing
    up to ``large_capacity`` large triangles per call (0: none; the overflow launch draws them)."""
    if large_capacity < 0:
        raise InvalidValueError("large_capacity", f"must be ≥ 0, got {large_capacity!r}")
    b, h, w = (int(v) for v in shape)
    if b < 1 or h < 2 or w < 2:
        raise ShapeError("shape", "(B, H, W) with B ≥ 1, H, W ≥ 2", shape)
    device = same_device({}, device)
    return RasterWorkspace(
        cells=(b, h - 1, w - 1),
        large=wp.empty(int(large_capacity), dtype=wp.vec4i, device=device),
        large_count=wp.zeros(1, dtype=wp.int32, device=device),
    )


def rasterize_grid(
    vertices: Any,
    cell_keep: Any,
    *,
    size1: tuple[int, int],
    near: float = 1e-3,
    direct_pixels: int | None = None,
    large_pixels: int = LARGE_PIXELS,
    rounds: int = RASTER_ROUNDS,
    workspace: RasterWorkspace | None = None,
    max_registers: int | None = None,
    cpu_rows: bool | None = None,
    device: Any = None,
    out: wp.array | None = None,
    out_hits: wp.array | None = None,
) -> wp.array:
    """Rasterise the grid mesh into view 1, nearest surface wins.

    No host synchronisation. One launch: each lane group (a CUDA warp) frames ``rounds`` × 32
    triangles (their pixel boxes), gathers those whose box holds a pixel centre into its lanes,
    sets each up once, 32 at a time, and its 32 lanes test their triangles' box pixels together,
    one pixel per lane per round, after each lane has tested its first ``direct_pixels`` (on the
    plain CPU a group is one thread, which draws its own, and by default the row kernel draws
    instead: ``cpu_rows``), in int32. Triangles whose box exceeds
    ``large_pixels`` or whose corners span ``SMALL_EXTENT_PX`` or more (surfaces magnified near
    the camera can span the whole view) are queued instead for a launch with ``RASTER_LANES``
    threads each, which test only the rows' spans; if the queue overflows, a last launch draws
    them all instead (it leaves at once otherwise). The result does not depend on who draws what
    (an atomic min on keys that every pass computes alike), bit for bit.

    Args:
        vertices: (B, H, W) wp.vec4 (u, v, 1/z1, z0) of every view-0 pixel (``project_grid_vertices``).
        cell_keep: (B, H-1, W-1) uint8, 1 = cell drawn (``cull_depth_edges``).
        size1: (H1, W1) of view 1; pixel centres of view 1 are sampled at integer (x, y).
        near: triangles with a corner nearer than the near plane z = near (1/z > 1/near, in
            float32) or behind camera 1 are rejected.
        direct_pixels: how many of its box pixels each lane tests itself before the lane group
            pools the rest (0: all pooled). Default ``DIRECT_PIXELS`` where lane groups are 32
            lanes (CUDA, and the CPU with ``wp.config.enable_cpu_blocks``: ``lane_count_on``), as
            most boxes hold one pixel, and ``large_pixels`` on the plain CPU, which gains nothing
            from the pool (its group is one lane).
        large_pixels: bounding-box size (pixels) above which a triangle is queued.
        rounds: how many rounds of 32 triangles (one per lane) a lane group frames, gathering
            those whose box holds a pixel centre and drawing them 32 at a time.
        workspace: scratch buffers (``make_raster_workspace``); default: allocated for this call.
        max_registers: a CUDA register cap (``__maxnreg__``) for the drawing kernel, which is
            then compiled on first use in a module of its own; 0: the compiler's
            choice; None: ``PASS_MAX_REGISTERS`` on CUDA where Warp can set a cap
            (``cuda_max_registers``, Warp 1.17 or later), else the compiler's choice. The CPU
            ignores it.
        cpu_rows: on the plain CPU (one-lane groups), draw with the row kernel (``small.py``: one
            thread per row of cells, walking it; the small triangles drawn, the large ones queued,
            as the lane groups do; ``rounds`` and ``direct_pixels`` play no part) instead of the
            lane-group kernel, about twice as fast there; None: ``CPU_ROWS`` (True). Ignored
            where lane groups have 32 lanes.

        The schedule (``direct_pixels``, ``large_pixels``, ``rounds``, ``max_registers``, ``cpu_rows``,
        the workspace's queue capacity) changes the speed only, never the result.

    Returns:
        (B, H1, W1) uint64 keys: ``(float32 bits of z ≪ 32) | tri`` of the nearest covering
        triangle, ``EMPTY_KEY`` (all ones) where no triangle covers the pixel centre. ``out``, if
        given, is reset to ``EMPTY_KEY`` first. ``out_hits``, if given ((B, H1, W1) int32), is
        reset and receives the number of triangles covering each pixel centre (a diagnostic of
        the fill rule: 1 everywhere inside one unoccluded surface); the kernels that count them
        are compiled apart from those that do not.
    """
    inv_near = _inverse_near(near)
    if not isinstance(large_pixels, (int, np.integer)) or large_pixels < 1:
        raise InvalidValueError("large_pixels", f"must be a positive integer, got {large_pixels!r}")
    device = same_device({"vertices": vertices}, device)
    if direct_pixels is None:
        direct_pixels = _default_direct_pixels(device, large_pixels)
    if not isinstance(direct_pixels, (int, np.integer)) or direct_pixels < 0:
        raise InvalidValueError("direct_pixels", f"must be an integer ≥ 0, got {direct_pixels!r}")
    if not isinstance(rounds, (int, np.integer)) or not 1 <= rounds <= 64:
        raise InvalidValueError("rounds", f"must be an integer in [1, 64], got {rounds!r}")
    if max_registers is not None and (
        not isinstance(max_registers, (int, np.integer)) or not (max_registers == 0 or 16 <= max_registers <= 255)
    ):
        raise InvalidValueError("max_registers", f"must be None, 0 or an integer in [16, 255], got {max_registers!r}")
    sizes: dict[str, int] = {}
    s, m = _vertices_and_mask(vertices, cell_keep, device, sizes)
    h1, w1 = (int(v) for v in size1)
    if h1 < 1 or w1 < 1:
        raise ShapeError("size1", "(H1, W1) with H1, W1 ≥ 1", size1)
    if sizes["H"] * sizes["W"] > 2**31 // 2:
        raise ShapeError("vertices", "at most 2^30 pixels per view (triangle ids are 32-bit)", tuple(s.shape))
    out = output(out, "out", (sizes["B"], h1, w1), wp.uint64, device)
    out.fill_(EMPTY_KEY)
    if out_hits is None:
        hits = None
    else:
        hits = output(out_hits, "out_hits", tuple(out.shape), wp.int32, device)
        hits.zero_()
    if workspace is None:
        workspace = make_raster_workspace(tuple(s.shape), device=device)
    ws = workspace
    if ws.large.device != device:
        raise ShapeError("workspace", f"a RasterWorkspace on {device}", f"one on {ws.large.device}")
    if tuple(ws.cells) != tuple(m.shape):
        raise ShapeError("workspace", f"a RasterWorkspace for cells {tuple(m.shape)}", tuple(ws.cells))
    ws.large_count.zero_()
    counting = hits is not None
    rows = _draws_rows(device, cpu_rows)
    kernel = drawing_kernel(counting, _register_cap(device, max_registers), rows=rows)
    flat_launch_size("out", tuple(out.shape))  # the kernels index keys in int32
    flat_launch_size("vertices", tuple(s.shape))
    mesh = _mesh_inputs(s, m, inv_near)
    image = _key_image(out, hits)
    queue = LargeQueue()
    queue.triangles = ws.large
    queue.count = ws.large_count
    n_triangles = flat_launch_size("cell_keep", (2, *m.shape))
    schedule = _schedule(n_triangles, int(rounds), int(direct_pixels), int(large_pixels))
    lanes = lane_count_on(device)
    if rows:
        threads = m.shape[0] * m.shape[1]  # one per row of cells
    else:  # whole lane groups (the kernel's lane functions need every lane), of rounds × 32 triangles each
        threads = -(-n_triangles // (lanes * rounds)) * lanes
        flat_launch_size("cell_keep", (threads * rounds + lanes,))  # the kernel's triangle indices, in int32
    cpu_lanes = device.is_cpu and lanes > 1  # a CPU block of 32 fibers is one lane group
    with CPU_LANE_SLOTS if cpu_lanes else contextlib.nullcontext():
        wp.launch(
            kernel,
            dim=threads,
            inputs=[*mesh, schedule, queue, image],
            device=device,
            **({"block_dim": lanes} if cpu_lanes else {}),
        )
    overflow_threads = 1 if device.is_cpu else min(m.size, OVERFLOW_THREADS)
    wp.launch(
        rasterize_overflow_counting_kernel if counting else rasterize_overflow_kernel,
        dim=overflow_threads,
        inputs=[*mesh, int(large_pixels), queue, overflow_threads, image],
        device=device,
    )
    capacity = ws.large.shape[0]
    if capacity > 0:
        groups, threads_per_triangle = (1, 1) if device.is_cpu else (min(capacity, RASTER_GROUPS), RASTER_LANES)
        wp.launch(
            rasterize_large_counting_kernel if counting else rasterize_large_kernel,
            dim=(groups, threads_per_triangle),
            inputs=[*mesh, queue, groups, threads_per_triangle, image],
            device=device,
        )
    return out


@dataclass
class ResolvedPixels:
    """Per-pixel outputs of ``resolve_pixels`` (``wp.array``s on the launch device).

    valid: (B, H1, W1) uint8, 1 where a triangle covers the pixel, 0 in holes.
    depth: (B, H1, W1) float32 z-depth in camera 1, 0 in holes.
    corr: (B, H1, W1) wp.vec2 source pixel (x, y) in view 0 of the surface point seen; NaN in holes.
    attributes: (B, H1, W1, C) float32 attributes interpolated at that point; 0 in holes.
    """

    valid: wp.array
    depth: wp.array
    corr: wp.array
    attributes: wp.array


def resolve_pixels(
    keys: Any,
    vertices: Any,
    attributes: Any = None,
    *,
    attributes_dtype: Any = wp.float32,
    device: Any = None,
    out: ResolvedPixels | None = None,
) -> ResolvedPixels:
    """For every pixel of view 1, recompute the winning triangle's perspective-correct barycentrics
    and interpolate depth, source-pixel coordinates and any number of attribute channels.

    Args:
        keys: (B, H1, W1) uint64 from ``rasterize_grid``.
        vertices: (B, H, W) wp.vec4 (u, v, 1/z1, z0) of the mesh vertices (``project_grid_vertices``).
        attributes: None, or (H, W, C) / (1, H, W, C) / (B, H, W, C) float32 per-vertex attributes
            (e.g. the source image); one map is shared by all views. They are interpolated linearly
            in the source image plane (where a source image is piecewise linear), i.e. with the
            barycentrics of the surface point's projection into view 0.
        attributes_dtype: ``wp.float32``, or ``wp.uint8`` for the interpolated attributes rounded
            half to even and clamped to [0, 255] in the kernel, bit for bit
            ``np.clip(np.rint(a), 0, 255).astype(np.uint8)`` of the float32 result (an 8-bit
            image's view written as 8 bits). With ``out``, the dtype of ``out.attributes`` decides.

    Returns:
        ResolvedPixels.
    """
    device = same_device({"keys": keys, "vertices": vertices}, device)
    sizes: dict[str, int] = {}
    k = to_warp(keys, "keys", wp.uint64, device)
    check_shape("keys", k, ("B", "H1", "W1"), sizes)
    s = _vertices(vertices, device, sizes)
    if attributes is None:
        attr = None  # a null array: never read with 0 channels
        n_channels = 0
    else:
        attr = to_warp(attributes, "attributes", wp.float32, device)
        if attr.ndim == 3:
            attr = attr.reshape((1, *attr.shape))
        if attr.ndim != 4 or attr.shape[0] not in (1, sizes["B"]) or tuple(attr.shape[1:3]) != (sizes["H"], sizes["W"]):
            raise ShapeError(
                "attributes",
                f"shape (H, W, C) or (1|B, H, W, C) with B={sizes['B']}, H={sizes['H']}, W={sizes['W']}",
                tuple(attr.shape),
            )
        n_channels = attr.shape[3]
    b, h1, w1 = sizes["B"], sizes["H1"], sizes["W1"]
    if out is None:
        if attributes_dtype not in (wp.float32, wp.uint8):
            raise InvalidValueError("attributes_dtype", f"must be wp.float32 or wp.uint8, got {attributes_dtype!r}")
        out = ResolvedPixels(
            valid=wp.empty((b, h1, w1), dtype=wp.uint8, device=device),
            depth=wp.empty((b, h1, w1), dtype=wp.float32, device=device),
            corr=wp.empty((b, h1, w1), dtype=wp.vec2, device=device),
            attributes=wp.empty((b, h1, w1, n_channels), dtype=attributes_dtype, device=device),
        )
    else:
        output(out.valid, "out.valid", (b, h1, w1), wp.uint8, device)
        output(out.depth, "out.depth", (b, h1, w1), wp.float32, device)
        output(out.corr, "out.corr", (b, h1, w1), wp.vec2, device)
        dtype = wp.uint8 if isinstance(out.attributes, wp.array) and out.attributes.dtype == wp.uint8 else wp.float32
        output(out.attributes, "out.attributes", (b, h1, w1, n_channels), dtype, device)
    rounded = out.attributes.dtype == wp.uint8
    shared = attr is not None and attr.shape[0] == 1 and b > 1
    flat_launch_size("out.attributes", (b, h1, w1, max(n_channels, 1)))  # int32 flat indices
    flat_launch_size("vertices", tuple(s.shape))
    if attr is not None:
        flat_launch_size("attributes", tuple(attr.shape))
    attribute_map = AttributeMap()
    attribute_map.values = None if attr is None else attr.flatten()
    attribute_map.channels = n_channels
    attribute_map.shared_view_size = sizes["H"] * sizes["W"] if shared else 0
    arrays = ResolvedPixelArrays()
    arrays.valid, arrays.depth, arrays.corr = (a.flatten() for a in (out.valid, out.depth, out.corr))
    if rounded:
        arrays.attributes, arrays.attributes_uint8 = None, out.attributes.flatten()
    else:
        arrays.attributes, arrays.attributes_uint8 = out.attributes.flatten(), None
    arrays.rounded = int(rounded)
    wp.launch(
        resolve_pixels_kernel,
        dim=b * h1 * w1,
        inputs=[_key_image(k), s.flatten(), _grid(sizes["H"] - 1, sizes["W"] - 1), attribute_map, arrays],
        device=device,
    )
    return out


def resolve_source_visibility(
    keys: Any,
    vertices: Any,
    cell_keep: Any,
    *,
    near: float = 1e-3,
    rtol: float = 1e-2,
    device: Any = None,
    out: tuple[wp.array, wp.array] | None = None,
) -> tuple[wp.array, wp.array]:
    """Where each pixel of view 0 lands in view 1, and whether it is seen there.

    A view-0 pixel is visible when its vertex belongs to a drawn cell, lands inside view 1, and the
    surface that wins the nearest view-1 pixel, evaluated at the vertex's exact position, has the
    vertex's depth within ``rtol`` (relative).

    Args:
        keys: (B, H1, W1) uint64 from ``rasterize_grid``.
        vertices: (B, H, W) wp.vec4 (u, v, 1/z1, z0) of the mesh vertices (``project_grid_vertices``).
        cell_keep: (B, H-1, W-1) uint8 drawn cells.

    Returns:
        corr0to1: (B, H, W) wp.vec2 (u, v) in view 1, NaN where z0 = 0 or z1 < near (may lie
        outside view 1); visible0: (B, H, W) uint8, 1 = visible in view 1.
    """
    inv_near = _inverse_near(near)
    device = same_device({"keys": keys, "vertices": vertices}, device)
    sizes: dict[str, int] = {}
    k = to_warp(keys, "keys", wp.uint64, device)
    check_shape("keys", k, ("B", "H1", "W1"), sizes)
    s, m = _vertices_and_mask(vertices, cell_keep, device, sizes)
    shape = (sizes["B"], sizes["H"], sizes["W"])
    corr = output(None if out is None else out[0], "out[0]", shape, wp.vec2, device)
    visible = output(None if out is None else out[1], "out[1]", shape, wp.uint8, device)
    flat_launch_size("vertices", shape)  # int32 flat indices
    flat_launch_size("keys", tuple(k.shape))
    arrays = SourceVisibilityArrays()
    arrays.corr = corr.flatten()
    arrays.visible = visible.flatten()
    wp.launch(
        resolve_source_visibility_kernel,
        dim=int(np.prod(shape)),
        inputs=[_key_image(k), *_mesh_inputs(s, m, inv_near), _grid(sizes["H"], sizes["W"]), float(rtol), arrays],
        device=device,
    )
    return corr, visible


def view_overlaps(
    valid1: Any,
    visible0: Any,
    depth0: Any,
    *,
    counts: wp.array | None = None,
    device: Any = None,
    out: tuple[wp.array, wp.array] | None = None,
) -> tuple[wp.array, wp.array]:
    """Each view's overlap fractions, counted on the device (no host synchronisation, no float
    copy of a mask): overlap0 = visible0 pixels over pixels with depth0 > 0 (over 1 where there are
    none), overlap1 = valid1 pixels over all view-1 pixels, divided in float64 as numpy divides the
    counts.

    Args:
        valid1: (B, H1, W1) uint8 0/1, ``resolve_pixels``' ``valid``.
        visible0: (B, H, W) uint8 0/1, ``resolve_source_visibility``'s second output.
        depth0: (B, H, W) float32 z-depth of view 0, 0 = no value.
        counts: optional (B, 3) int32 scratch for the counts (valid1, visible0, depth0 > 0 per view);
            default: allocated for this call. It holds them afterwards.
        out: optional (overlap0, overlap1), each (B,) float64, to write into.

    Returns:
        (overlap0, overlap1): (B,) float64 each.
    """
    device = same_device({"valid1": valid1, "visible0": visible0}, device)
    sizes: dict[str, int] = {}
    v1 = to_warp(valid1, "valid1", wp.uint8, device)
    check_shape("valid1", v1, ("B", "H1", "W1"), sizes)
    vis = to_warp(visible0, "visible0", wp.uint8, device)
    check_shape("visible0", vis, ("B", "H", "W"), sizes)
    d = to_warp(depth0, "depth0", wp.float32, device)
    check_shape("depth0", d, ("B", "H", "W"), sizes)
    if not d.is_contiguous:
        d = d.contiguous()
    b = sizes["B"]
    size1, size0 = sizes["H1"] * sizes["W1"], sizes["H"] * sizes["W"]
    flat_launch_size("valid1", tuple(v1.shape))  # int32 flat indices
    flat_launch_size("visible0", tuple(vis.shape))
    counts = output(counts, "counts", (b, COUNTS_PER_VIEW), wp.int32, device)
    counts.zero_()
    overlap0 = output(None if out is None else out[0], "out[0]", (b,), wp.float64, device)
    overlap1 = output(None if out is None else out[1], "out[1]", (b,), wp.float64, device)
    if device.is_cpu:
        threads_per_view = 1  # the CPU runs one thread at a time: one per view, no atomics contended
    else:  # each thread at least 16 pixels, at most 4096 threads a view, whole lane groups
        groups = -(-max(size0, size1) // (16 * LANES))
        threads_per_view = LANES * max(1, min(128, groups))
    flat_launch_size("valid1", (b, threads_per_view))
    wp.launch(
        count_view_pixels_kernel,
        dim=b * threads_per_view,
        inputs=[v1.flatten(), size1, vis.flatten(), d.flatten(), size0, threads_per_view],
        outputs=[counts.flatten()],
        device=device,
    )
    wp.launch(overlap_fractions_kernel, dim=b, inputs=[counts.flatten(), size1], outputs=[overlap0, overlap1],
              device=device)
    return overlap0, overlap1
