"""Per-pixel geometry of the view transformation: depth perturbation, unprojection, the rigid
transform into the novel camera, projection, and the depth-edge culling of the grid mesh.

Conventions (the README's): OpenCV camera axes (x right, y down, z forward), z-depth with 0 = no
value, the centre of pixel (row i, column j) at (x = j, y = i), ``K`` 3×3 in pixels with zero skew,
``T_0to1`` maps camera-0 points to camera 1: X1 = R·X0 + t.

The grid mesh's vertices are handed to the rasteriser as one ``wp.vec4`` each, ``(u, v, 1/z1,
z0)``: the vertex's pixel in view 1, its inverse depth there (what perspective-correct
interpolation and the depth plane need, so no kernel divides by a corner's depth), and its depth
in view 0. Sixteen bytes load and store as one aligned 128-bit access on CUDA; a ``vec3`` and a
separate depth were four 32-bit accesses in two arrays.

Every launch function takes ``wp.array``s, torch tensors (zero-copy) or numpy arrays, batched over
B views, and returns ``wp.array``s on the launch device.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from anymatch_warp.errors import InvalidValueError, ShapeError
from anymatch_warp.kernels.arrays import check_shape, flat_launch_size, output, same_device, to_warp
from anymatch_warp.kernels.grid_index import GridIndex, flat_grid_index, grid_index, unravel_grid_index

# fuse_fp off: no FMA contraction, so CPU and CUDA round every operation alike (bit-identical results)
wp.set_module_options({"enable_backward": False, "fuse_fp": False})


# --------------------------------------------------------------------------------------------
# Building blocks (reusable from other Warp code)


@wp.func
def perturb_depth_value(depth_rel: float, alpha: float, beta: float, eps: float) -> float:
    """Paper eq. 1: D = 1 / (α·(1/D_r) + β + ε), as D_r / (α + (β + ε)·D_r) (one division, not
    two); 0 (no value) stays 0."""
    if depth_rel <= 0.0:
        return 0.0
    return depth_rel / (alpha + (beta + eps) * depth_rel)


@wp.func
def unproject_pixel(x: float, y: float, depth: float, K: wp.mat33) -> wp.vec3:
    """Paper eq. 2: P = depth · K⁻¹ [x, y, 1]ᵀ for a zero-skew K."""
    return wp.vec3((x - K[0, 2]) / K[0, 0] * depth, (y - K[1, 2]) / K[1, 1] * depth, depth)


@wp.func
def transform_point(T: wp.mat44, p: wp.vec3) -> wp.vec3:
    """X1 = R·X0 + t with R, t the upper 3×4 block of ``T``."""
    return wp.vec3(
        T[0, 0] * p[0] + T[0, 1] * p[1] + T[0, 2] * p[2] + T[0, 3],
        T[1, 0] * p[0] + T[1, 1] * p[1] + T[1, 2] * p[2] + T[1, 3],
        T[2, 0] * p[0] + T[2, 1] * p[1] + T[2, 2] * p[2] + T[2, 3],
    )


@wp.func
def project_vertex(p: wp.vec3, K: wp.mat33, depth0: float) -> wp.vec4:
    """Camera-1 point of a grid vertex → (u, v, 1/z, depth0): its pixel coordinates, its inverse
    depth and its view-0 depth. Points with z ≤ 0 give (0, 0, 0, depth0): an inverse depth of 0
    marks a vertex behind camera 1."""
    if p[2] <= 0.0:
        return wp.vec4(0.0, 0.0, 0.0, depth0)
    inv_z = 1.0 / p[2]  # one division for u and v
    return wp.vec4(K[0, 0] * p[0] * inv_z + K[0, 2], K[1, 1] * p[1] * inv_z + K[1, 2], inv_z, depth0)


@wp.func
def project_point(p: wp.vec3, K: wp.mat33) -> wp.vec3:
    """Camera point → (u, v, z): pixel coordinates and z-depth. Points with z ≤ 0 give (0, 0, z),
    so no inf/NaN follows them (``project_vertex``'s u and v)."""
    q = project_vertex(p, K, 0.0)
    return wp.vec3(q[0], q[1], p[2])


@wp.func
def is_depth_edge(d00: float, d01: float, d10: float, d11: float, rtol: float) -> bool:
    """A grid cell is a depth edge when a corner has no depth, or when its corners' depths differ
    by more than a factor 1 + rtol (equivalently, the relative disparity gradient exceeds rtol)."""
    lo = wp.min(wp.min(d00, d01), wp.min(d10, d11))
    hi = wp.max(wp.max(d00, d01), wp.max(d10, d11))
    if lo <= 0.0:
        return True
    return hi > lo * (1.0 + rtol)


# --------------------------------------------------------------------------------------------
# Kernels


@wp.kernel
def perturb_depth_kernel(
    depth_rel: wp.array3d(dtype=float),
    shared: int,
    alpha: wp.array(dtype=float),
    beta: wp.array(dtype=float),
    eps: float,
    out_depth: wp.array3d(dtype=float),
):
    view, y, x = wp.tid()
    src = view * (1 - shared)
    out_depth[view, y, x] = perturb_depth_value(depth_rel[src, y, x], alpha[view], beta[view], eps)


@wp.kernel
def unproject_depth_kernel(
    depth: wp.array3d(dtype=float), K: wp.array(dtype=wp.mat33), out_points: wp.array3d(dtype=wp.vec3)
):
    view, y, x = wp.tid()
    out_points[view, y, x] = unproject_pixel(float(x), float(y), depth[view, y, x], K[view])


@wp.kernel
def transform_points_kernel(
    points: wp.array3d(dtype=wp.vec3), T: wp.array(dtype=wp.mat44), out_points: wp.array3d(dtype=wp.vec3)
):
    view, y, x = wp.tid()
    out_points[view, y, x] = transform_point(T[view], points[view, y, x])


@wp.kernel
def project_points_kernel(
    points: wp.array3d(dtype=wp.vec3), K: wp.array(dtype=wp.mat33), out_screen: wp.array3d(dtype=wp.vec3)
):
    view, y, x = wp.tid()
    out_screen[view, y, x] = project_point(points[view, y, x], K[view])


@wp.kernel
def project_grid_vertices_kernel(
    depth: wp.array3d(dtype=float),
    K0: wp.array(dtype=wp.mat33),
    T_0to1: wp.array(dtype=wp.mat44),
    K1: wp.array(dtype=wp.mat33),
    out_vertices: wp.array3d(dtype=wp.vec4),
):
    # unproject → transform → project fused: one read of depth, one write of (u, v, 1/z, depth)
    view, y, x = wp.tid()
    d = depth[view, y, x]
    p0 = unproject_pixel(float(x), float(y), d, K0[view])
    out_vertices[view, y, x] = project_vertex(transform_point(T_0to1[view], p0), K1[view], d)


@wp.kernel
def cull_depth_edges_kernel(depth: wp.array3d(dtype=float), rtol: float, out_cell_keep: wp.array3d(dtype=wp.uint8)):
    view, i, j = wp.tid()
    edge = is_depth_edge(depth[view, i, j], depth[view, i, j + 1], depth[view, i + 1, j], depth[view, i + 1, j + 1],
                         rtol)
    out_cell_keep[view, i, j] = wp.uint8(0) if edge else wp.uint8(1)


@wp.kernel
def grid_from_relative_depth_kernel(
    depth_rel: wp.array(dtype=float),
    grid: GridIndex,
    shared: int,
    alpha: wp.array(dtype=float),
    beta: wp.array(dtype=float),
    eps: float,
    K0: wp.array(dtype=wp.mat33),
    T_0to1: wp.array(dtype=wp.mat44),
    K1: wp.array(dtype=wp.mat33),
    rtol: float,
    out_vertices: wp.array(dtype=wp.vec4),
    out_cell_keep: wp.array(dtype=wp.uint8),
    write_depth: int,
    out_depth: wp.array(dtype=float),
):
    # perturb → project → cull fused, one thread per vertex: the depth is written once (in the
    # vertex, and in out_depth where write_depth is 1: the perturbed depth map a caller keeps,
    # without a launch of its own) and never read back; the cell at the vertex's lower right recomputes its three
    # other corners' depths (the relative depth, shared by all views, stays in cache), so each
    # view moves 17 bytes a vertex instead of the three launches' 25. One thread per vertex of
    # ``grid`` (B, H, W), on flat arrays: depth_rel (1 or B)·H·W, the outputs B·H·W and
    # B·(H−1)·(W−1) (an index into a 3-D array costs three wraps and three 64-bit stride
    # products per access).
    vertex = wp.tid()
    vyx = unravel_grid_index(grid, vertex)
    view = vyx[0]
    y = vyx[1]
    x = vyx[2]
    height = grid.rows
    width = grid.cols
    src = vertex - view * shared * height * width  # a shared map is view 0's
    a = alpha[view]
    b = beta[view]
    d00 = perturb_depth_value(depth_rel[src], a, b, eps)
    p0 = unproject_pixel(float(x), float(y), d00, K0[view])
    out_vertices[vertex] = project_vertex(transform_point(T_0to1[view], p0), K1[view], d00)
    if write_depth != 0:
        out_depth[vertex] = d00
    if y < height - 1 and x < width - 1:
        d01 = perturb_depth_value(depth_rel[src + 1], a, b, eps)
        d10 = perturb_depth_value(depth_rel[src + width], a, b, eps)
        d11 = perturb_depth_value(depth_rel[src + width + 1], a, b, eps)
        edge = is_depth_edge(d00, d01, d10, d11, rtol)
        out_cell_keep[flat_grid_index(view, y, x, height - 1, width - 1)] = wp.uint8(0) if edge else wp.uint8(1)


@wp.kernel
def grid_from_relative_depth_rows_kernel(
    depth_rel: wp.array(dtype=float),
    grid: GridIndex,
    shared: int,
    alpha: wp.array(dtype=float),
    beta: wp.array(dtype=float),
    eps: float,
    K0: wp.array(dtype=wp.mat33),
    T_0to1: wp.array(dtype=wp.mat44),
    K1: wp.array(dtype=wp.mat33),
    rtol: float,
    out_vertices: wp.array(dtype=wp.vec4),
    out_cell_keep: wp.array(dtype=wp.uint8),
    write_depth: int,
    out_depth: wp.array(dtype=float),
):
    # grid_from_relative_depth_kernel for the CPU, one thread per row of vertices (view · H + y)
    # walking it left to right: each perturbed depth is computed once, not once for its own vertex
    # and again for up to three cells, and nothing is unravelled per vertex; the same functions,
    # so the same bits.
    row = wp.tid()
    height = grid.rows
    width = grid.cols
    first = row * width
    vyx = unravel_grid_index(grid, first)
    view = vyx[0]
    y = vyx[1]
    src = first - view * shared * height * width  # a shared map is view 0's
    a = alpha[view]
    b = beta[view]
    k0 = K0[view]
    pose = T_0to1[view]
    k1 = K1[view]
    below = y < height - 1
    d00 = perturb_depth_value(depth_rel[src], a, b, eps)
    d10 = float(0.0)
    if below:
        d10 = perturb_depth_value(depth_rel[src + width], a, b, eps)
    for x in range(width):
        vertex = first + x
        p0 = unproject_pixel(float(x), float(y), d00, k0)
        out_vertices[vertex] = project_vertex(transform_point(pose, p0), k1, d00)
        if write_depth != 0:
            out_depth[vertex] = d00
        if x < width - 1:
            d01 = perturb_depth_value(depth_rel[src + x + 1], a, b, eps)
            if below:
                d11 = perturb_depth_value(depth_rel[src + width + x + 1], a, b, eps)
                edge = is_depth_edge(d00, d01, d10, d11, rtol)
                out_cell_keep[flat_grid_index(view, y, x, height - 1, width - 1)] = wp.uint8(0) if edge else wp.uint8(1)
                d10 = d11
            d00 = d01


@wp.kernel
def grid_from_depth_kernel(
    depth: wp.array(dtype=float),
    grid: GridIndex,
    K0: wp.array(dtype=wp.mat33),
    T_0to1: wp.array(dtype=wp.mat44),
    K1: wp.array(dtype=wp.mat33),
    rtol: float,
    out_vertices: wp.array(dtype=wp.vec4),
    out_cell_keep: wp.array(dtype=wp.uint8),
):
    # project → cull fused, one thread per vertex, as grid_from_relative_depth_kernel without the
    # perturbation: the cell at the vertex's lower right reads its three other corners' depths
    vertex = wp.tid()
    vyx = unravel_grid_index(grid, vertex)
    view = vyx[0]
    y = vyx[1]
    x = vyx[2]
    height = grid.rows
    width = grid.cols
    d00 = depth[vertex]
    p0 = unproject_pixel(float(x), float(y), d00, K0[view])
    out_vertices[vertex] = project_vertex(transform_point(T_0to1[view], p0), K1[view], d00)
    if y < height - 1 and x < width - 1:
        edge = is_depth_edge(d00, depth[vertex + 1], depth[vertex + width], depth[vertex + width + 1], rtol)
        out_cell_keep[flat_grid_index(view, y, x, height - 1, width - 1)] = wp.uint8(0) if edge else wp.uint8(1)


# --------------------------------------------------------------------------------------------
# Launch functions


def _views(x: Any, name: str, device, sizes: dict, dims=("B", "H", "W")) -> wp.array:
    a = to_warp(x, name, wp.float32, device)
    check_shape(name, a, dims, sizes)
    return a


def perturb_depth(depth_rel: Any, alpha: Any, beta: Any, *, eps: float = 1e-6, device: Any = None,
                  out: wp.array | None = None) -> wp.array:
    """Random affine perturbation of relative depth in disparity space (paper eq. 1).

    Args:
        depth_rel: (H, W) or (B, H, W) float32 relative depth in (0, 1], 0 = no value; an (H, W)
            map is shared by all B views.
        alpha: (B,) float32 scale of the disparity, one per view (paper: α ∈ (0.5, 2)).
        beta: (B,) float32 shift of the disparity, one per view (paper: β ∈ (0, 0.3)).
        eps: ε of eq. 1, for numerical stability.

    Returns:
        (B, H, W) float32 z-depth D = 1 / (α / D_r + β + ε), 0 where D_r = 0.
    """
    device = same_device({"depth_rel": depth_rel, "alpha": alpha}, device)
    d = to_warp(depth_rel, "depth_rel", wp.float32, device)
    if d.ndim == 2:
        d = d.reshape((1, *d.shape))
    if d.ndim != 3:
        raise ShapeError("depth_rel", "shape (H, W) or (B, H, W)", tuple(d.shape))
    a = to_warp(alpha, "alpha", wp.float32, device)
    b = to_warp(beta, "beta", wp.float32, device)
    sizes: dict[str, int] = {}
    check_shape("alpha", a, ("B",), sizes)
    check_shape("beta", b, ("B",), sizes)
    n_views = sizes["B"]
    if d.shape[0] not in (1, n_views):
        raise ShapeError("depth_rel", f"batch 1 or B={n_views}", tuple(d.shape))
    shape = (n_views, d.shape[1], d.shape[2])
    out = output(out, "out", shape, wp.float32, device)
    wp.launch(perturb_depth_kernel, dim=shape, inputs=[d, int(d.shape[0] == 1 and n_views > 1), a, b, float(eps)],
              outputs=[out], device=device)
    return out


def unproject_depth(depth: Any, K: Any, *, device: Any = None, out: wp.array | None = None) -> wp.array:
    """Lift every pixel to a camera-space point (paper eq. 2).

    Args:
        depth: (B, H, W) float32 z-depth, 0 = no value.
        K: (B, 3, 3) float32 intrinsics in pixels, zero skew.

    Returns:
        (B, H, W) wp.vec3 camera-frame points; (0, 0, 0) where depth = 0.
    """
    device = same_device({"depth": depth, "K": K}, device)
    sizes: dict[str, int] = {}
    d = _views(depth, "depth", device, sizes)
    k = to_warp(K, "K", wp.mat33, device)
    check_shape("K", k, ("B",), sizes)
    out = output(out, "out", tuple(d.shape), wp.vec3, device)
    wp.launch(unproject_depth_kernel, dim=d.shape, inputs=[d, k], outputs=[out], device=device)
    return out


def transform_points(points: Any, T_0to1: Any, *, device: Any = None, out: wp.array | None = None) -> wp.array:
    """Rigid transform into the novel camera: P' = R·P + t per view.

    Args:
        points: (B, H, W) wp.vec3 (or (B, H, W, 3) float32) camera-0 points.
        T_0to1: (B, 4, 4) float32 poses; only the upper 3×4 block [R | t] is read.

    Returns:
        (B, H, W) wp.vec3 camera-1 points.
    """
    device = same_device({"points": points, "T_0to1": T_0to1}, device)
    sizes: dict[str, int] = {}
    p = to_warp(points, "points", wp.vec3, device)
    check_shape("points", p, ("B", "H", "W"), sizes)
    t = to_warp(T_0to1, "T_0to1", wp.mat44, device)
    check_shape("T_0to1", t, ("B",), sizes)
    out = output(out, "out", tuple(p.shape), wp.vec3, device)
    wp.launch(transform_points_kernel, dim=p.shape, inputs=[p, t], outputs=[out], device=device)
    return out


def project_points(points: Any, K: Any, *, device: Any = None, out: wp.array | None = None) -> wp.array:
    """Perspective projection of camera points to pixels.

    Args:
        points: (B, H, W) wp.vec3 camera-frame points.
        K: (B, 3, 3) float32 intrinsics of that camera, in pixels.

    Returns:
        (B, H, W) wp.vec3 (u, v, z): pixel coordinates and z-depth; (0, 0, z) where z ≤ 0.
    """
    device = same_device({"points": points, "K": K}, device)
    sizes: dict[str, int] = {}
    p = to_warp(points, "points", wp.vec3, device)
    check_shape("points", p, ("B", "H", "W"), sizes)
    k = to_warp(K, "K", wp.mat33, device)
    check_shape("K", k, ("B",), sizes)
    out = output(out, "out", tuple(p.shape), wp.vec3, device)
    wp.launch(project_points_kernel, dim=p.shape, inputs=[p, k], outputs=[out], device=device)
    return out


def project_grid_vertices(depth: Any, K0: Any, T_0to1: Any, K1: Any, *, device: Any = None,
                          out: wp.array | None = None) -> wp.array:
    """unproject_depth → transform_points → project_points in one pass: the grid mesh's vertices
    as the rasteriser and the resolve kernels read them.

    Args:
        depth: (B, H, W) float32 z-depth of view 0, 0 = no value.
        K0, K1: (B, 3, 3) float32 intrinsics of views 0 and 1.
        T_0to1: (B, 4, 4) float32 poses.

    Returns:
        (B, H, W) wp.vec4 (u, v, 1/z1, z0) of every view-0 pixel: its pixel coordinates (u, v) in
        view 1 (``project_points``' values), its inverse z-depth in view 1 (0 where z1 ≤ 0:
        behind camera 1, with u = v = 0) and its view-0 depth ``depth``.
    """
    device = same_device({"depth": depth, "K0": K0}, device)
    sizes: dict[str, int] = {}
    d = _views(depth, "depth", device, sizes)
    arrays = []
    for name, value, dtype in (("K0", K0, wp.mat33), ("T_0to1", T_0to1, wp.mat44), ("K1", K1, wp.mat33)):
        a = to_warp(value, name, dtype, device)
        check_shape(name, a, ("B",), sizes)
        arrays.append(a)
    out = output(out, "out", tuple(d.shape), wp.vec4, device)
    wp.launch(project_grid_vertices_kernel, dim=d.shape, inputs=[d, *arrays], outputs=[out], device=device)
    return out


def cull_depth_edges(depth: Any, *, rtol: float = 0.04, device: Any = None, out: wp.array | None = None) -> wp.array:
    """The grid mesh's visibility mask (supplementary A): which 2×2 cells of pixel centres are drawn.

    Args:
        depth: (B, H, W) float32 z-depth, 0 = no value.
        rtol: a cell is culled when max/min of its four corner depths exceeds 1 + rtol (a relative
            disparity gradient above rtol), or when a corner has depth 0.

    Returns:
        (B, H-1, W-1) uint8: 1 = the cell's two triangles are drawn, 0 = culled.
    """
    if not rtol > 0:
        raise InvalidValueError("rtol", f"must be a positive number, got {rtol!r}")
    device = same_device({"depth": depth}, device)
    d = _views(depth, "depth", device, {})
    if d.shape[1] < 2 or d.shape[2] < 2:
        raise ShapeError("depth", "H ≥ 2 and W ≥ 2", tuple(d.shape))
    shape = (d.shape[0], d.shape[1] - 1, d.shape[2] - 1)
    out = output(out, "out", shape, wp.uint8, device)
    wp.launch(cull_depth_edges_kernel, dim=shape, inputs=[d, float(rtol)], outputs=[out], device=device)
    return out


def grid_from_relative_depth(
    depth_rel: Any,
    alpha: Any,
    beta: Any,
    K0: Any,
    T_0to1: Any,
    K1: Any,
    *,
    eps: float = 1e-6,
    rtol: float = 0.04,
    device: Any = None,
    out: tuple[wp.array, wp.array] | None = None,
    out_depth: wp.array | None = None,
    cpu_rows: bool = True,
) -> tuple[wp.array, wp.array]:
    """``perturb_depth`` → ``project_grid_vertices`` → ``cull_depth_edges`` in one launch, with the
    same results bit for bit: B views' meshes from one relative depth map.

    Args:
        depth_rel: (H, W) or (B, H, W) float32 relative depth in (0, 1], 0 = no value.
        alpha, beta: (B,) float32 disparity scale and shift per view (``perturb_depth``).
        K0, K1: (B, 3, 3) float32 intrinsics of views 0 and 1; T_0to1: (B, 4, 4) float32 poses.
        eps: ε of eq. 1; rtol: the depth-edge threshold of ``cull_depth_edges``.
        out: optional (vertices, cell_keep) to write into.
        out_depth: optional (B, H, W) float32 array that receives the perturbed depth z0 as well
            (``perturb_depth``'s result, bit for bit, in the same launch).
        cpu_rows: on the CPU, launch one thread per row of vertices, which perturbs each depth
            once (``grid_from_relative_depth_rows_kernel``: about two thirds of the per-vertex
            kernel's time there); False: the per-vertex kernel, as on CUDA. The same bits.

    Returns:
        (vertices (B, H, W) wp.vec4 (u, v, 1/z1, z0) as ``project_grid_vertices`` gives them, the
        perturbed depth z0 of view 0 in their last component; cell_keep (B, H-1, W-1) uint8).
    """
    if not rtol > 0:
        raise InvalidValueError("rtol", f"must be a positive number, got {rtol!r}")
    device = same_device({"depth_rel": depth_rel, "alpha": alpha}, device)
    d = to_warp(depth_rel, "depth_rel", wp.float32, device)
    if d.ndim == 2:
        d = d.reshape((1, *d.shape))
    if d.ndim != 3:
        raise ShapeError("depth_rel", "shape (H, W) or (B, H, W)", tuple(d.shape))
    if d.shape[1] < 2 or d.shape[2] < 2:
        raise ShapeError("depth_rel", "H ≥ 2 and W ≥ 2", tuple(d.shape))
    sizes: dict[str, int] = {}
    arrays = []
    for name, value, dtype in (("alpha", alpha, wp.float32), ("beta", beta, wp.float32), ("K0", K0, wp.mat33),
                               ("T_0to1", T_0to1, wp.mat44), ("K1", K1, wp.mat33)):
        a = to_warp(value, name, dtype, device)
        check_shape(name, a, ("B",), sizes)
        arrays.append(a)
    n_views = sizes["B"]
    if d.shape[0] not in (1, n_views):
        raise ShapeError("depth_rel", f"batch 1 or B={n_views}", tuple(d.shape))
    shape = (n_views, d.shape[1], d.shape[2])
    vertices, cells = out if out is not None else (None, None)
    vertices = output(vertices, "out[0]", shape, wp.vec4, device)
    cells = output(cells, "out[1]", (n_views, shape[1] - 1, shape[2] - 1), wp.uint8, device)
    if out_depth is not None:
        out_depth = output(out_depth, "out_depth", shape, wp.float32, device).flatten()
    alpha_w, beta_w, k0, t01, k1 = arrays
    if not d.is_contiguous:
        d = d.contiguous()
    rows = device.is_cpu and cpu_rows
    size = flat_launch_size("depth_rel", shape)
    wp.launch(
        grid_from_relative_depth_rows_kernel if rows else grid_from_relative_depth_kernel,
        dim=size // shape[2] if rows else size,
        inputs=[d.flatten(), grid_index(shape[1], shape[2]), int(d.shape[0] == 1 and n_views > 1), alpha_w, beta_w,
                float(eps), k0, t01, k1, float(rtol)],
        outputs=[vertices.flatten(), cells.flatten(), int(out_depth is not None), out_depth],
        device=device,
    )
    return vertices, cells


def grid_from_depth(
    depth: Any,
    K0: Any,
    T_0to1: Any,
    K1: Any,
    *,
    rtol: float = 0.04,
    device: Any = None,
    out: tuple[wp.array, wp.array] | None = None,
) -> tuple[wp.array, wp.array]:
    """``project_grid_vertices`` and ``cull_depth_edges`` in one launch, with the same results bit
    for bit: B views' meshes from their z-depth maps.

    Args:
        depth: (B, H, W) float32 z-depth of view 0, 0 = no value.
        K0, K1: (B, 3, 3) float32 intrinsics of views 0 and 1; T_0to1: (B, 4, 4) float32 poses.
        rtol: the depth-edge threshold of ``cull_depth_edges``.
        out: optional (vertices, cell_keep) to write into.

    Returns:
        (vertices (B, H, W) wp.vec4 (u, v, 1/z1, z0) as ``project_grid_vertices`` gives them;
        cell_keep (B, H-1, W-1) uint8 as ``cull_depth_edges`` gives it).
    """
    if not rtol > 0:
        raise InvalidValueError("rtol", f"must be a positive number, got {rtol!r}")
    device = same_device({"depth": depth, "K0": K0}, device)
    sizes: dict[str, int] = {}
    d = _views(depth, "depth", device, sizes)
    if d.shape[1] < 2 or d.shape[2] < 2:
        raise ShapeError("depth", "H ≥ 2 and W ≥ 2", tuple(d.shape))
    arrays = []
    for name, value, dtype in (("K0", K0, wp.mat33), ("T_0to1", T_0to1, wp.mat44), ("K1", K1, wp.mat33)):
        a = to_warp(value, name, dtype, device)
        check_shape(name, a, ("B",), sizes)
        arrays.append(a)
    shape = tuple(d.shape)
    vertices, cells = out if out is not None else (None, None)
    vertices = output(vertices, "out[0]", shape, wp.vec4, device)
    cells = output(cells, "out[1]", (shape[0], shape[1] - 1, shape[2] - 1), wp.uint8, device)
    if not d.is_contiguous:
        d = d.contiguous()
    wp.launch(
        grid_from_depth_kernel,
        dim=flat_launch_size("depth", shape),
        inputs=[d.flatten(), grid_index(shape[1], shape[2]), *arrays, float(rtol)],
        outputs=[vertices.flatten(), cells.flatten()],
        device=device,
    )
    return vertices, cells
