"""The drawing kernel: every triangle is framed here, and the small ones (most of them) drawn, box
pixel by box pixel in int32, by lane groups that pool their triangles' pixels.

Drawing each cell's triangles in its own thread lets the lanes of a CUDA warp walk boxes of
different sizes, so the CUDA warp runs their paths one after another, and it runs a triangle's set-up
for all its lanes even when few need it (about half the boxes hold no pixel centre). So a lane
group (``lanes.py``) first frames ``rounds`` × 32 triangles (their boxes), gathers those whose box
holds a pixel centre into its lanes, and sets them up and draws them 32 at a time. The 32 lanes
pool their triangles' box pixels (after each has tested its first ``direct_pixels`` itself): each
round, every lane tests one pixel of the pool, reading its triangle's set-up from the lane that
made it (register shuffles), so a group runs ⌈pooled pixels / 32⌉ rounds rather than its largest
box. It draws in int32, for triangles whose corners span less than ``SMALL_EXTENT_PX``. Larger
triangles are queued for the large-triangle path (``large.py``). (A schedule that counted every
cell's box pixels, laid them out by a prefix sum and tested them in equal chunks per thread in a
second launch was slower on an H200: docs/PERFORMANCE.md.)

Where a lane group is one lane (the plain CPU), the gathering buys nothing, and the row kernel
draws instead (``rasterize_grid``'s ``cpu_rows``): one thread per row of cells walks it, loading
each vertex once for the two cells beside it, and sets up, draws or queues each triangle as a
lane does (the same functions, so the same keys).
"""

from __future__ import annotations

import functools
from typing import Any

import warp as wp

from anymatch_warp.kernels.grid_index import GridIndex, flat_grid_index, unravel_grid_index
from anymatch_warp.kernels.raster.constants import MODULE_OPTIONS, SUBPIXEL_BITS, SUBPIXEL_SCALE
from anymatch_warp.kernels.raster.keys import CountingKeyImage, KeyImage, offer_depth
from anymatch_warp.kernels.raster.lanes import (
    lane_count,
    lane_inclusive_sum,
    lane_index,
    lane_of_item,
    lane_read_float,
    lane_read_int,
)
from anymatch_warp.kernels.raster.large import LargeQueue, queue_large_triangle
from anymatch_warp.kernels.raster.mesh import GridMesh, grid_mesh
from anymatch_warp.kernels.raster.triangle import (
    TriangleSetup,
    box_pixels,
    edge_ties,
    frame_mesh_triangle,
    is_pixel_pass_triangle,
    setup_grid_triangle,
    setup_mesh_triangle,
)

wp.set_module_options(MODULE_OPTIONS)


@wp.struct
class DrawSchedule:
    """How the drawing kernel shares out the mesh (``rasterize_grid``'s options): triangles, the
    mesh's 2·B·(H−1)·(W−1); rounds of 32 triangles a lane group frames; direct_pixels each lane
    tests itself before the group pools the rest; large_pixels, the box size above which a
    triangle is queued."""

    triangles: int
    rounds: int
    direct_pixels: int
    large_pixels: int


@wp.struct
class PixelSetup:
    """A small triangle as the box-pixel test sees it, in few registers: its oriented edge
    functions as exact int32 planes over its box, E_k(px, py) = at_box[k] + step_x[k]·(px − x0) +
    step_y[k]·(py − y0) (``fits_pixel_pass`` keeps every value below 2^31), the fill rule's
    tie-break per edge (bit k of ``ties``), the box's first pixel and last column, and the depth
    plane of ``offer_depth``."""

    at_box: wp.vec3i
    step_x: wp.vec3i
    step_y: wp.vec3i
    ties: int
    x0: int
    y0: int
    x1: int
    origin: wp.vec2
    inv_depth: wp.vec3
    tri: wp.uint64


@wp.func
def pixel_setup(t: TriangleSetup) -> PixelSetup:
    """``PixelSetup`` of a triangle that ``fits_pixel_pass``: the values of ``edge_values``
    exactly, computed in int32 from the corners relative to the box's first pixel (they lie
    within SMALL_EXTENT_PX + 1 px of it, so every product is below 2^29)."""
    p = PixelSetup()
    bx0 = t.x0 << SUBPIXEL_BITS
    by0 = t.y0 << SUBPIXEL_BITS
    ax = t.ax - bx0
    ay = t.ay - by0
    bx = t.bx - bx0
    by = t.by - by0
    cx = t.cx - bx0
    cy = t.cy - by0
    sign = t.sign
    # edge_function(a, b, p) at p = the box's first pixel, (0, 0) here
    p.at_box = sign * wp.vec3i(
        ax * (by - ay) - ay * (bx - ax), bx * (cy - by) - by * (cx - bx), cx * (ay - cy) - cy * (ax - cx)
    )
    scale = int(SUBPIXEL_SCALE)
    p.step_x = (sign * scale) * wp.vec3i(ay - by, by - cy, cy - ay)
    p.step_y = (sign * scale) * wp.vec3i(bx - ax, cx - bx, ax - cx)
    ties = edge_ties(t)
    p.ties = ties[0] | (ties[1] << 1) | (ties[2] << 2)
    p.x0 = t.x0
    p.y0 = t.y0
    p.x1 = t.x1
    p.origin = t.origin
    p.inv_depth = t.inv_depth
    p.tri = t.tri
    return p


@wp.func
def covers_pixel(p: PixelSetup, px: int, py: int) -> bool:
    """The fill rule at pixel centre (px, py) of the box, in int32 arithmetic."""
    dx = px - p.x0
    dy = py - p.y0
    e0 = p.at_box[0] + p.step_x[0] * dx + p.step_y[0] * dy
    e1 = p.at_box[1] + p.step_x[1] * dx + p.step_y[1] * dy
    e2 = p.at_box[2] + p.step_x[2] * dx + p.step_y[2] * dy
    return (
        (e0 > 0 or (e0 == 0 and (p.ties & 1) != 0))
        and (e1 > 0 or (e1 == 0 and (p.ties & 2) != 0))
        and (e2 > 0 or (e2 == 0 and (p.ties & 4) != 0))
    )


@wp.func
def box_pixel(x0: int, y0: int, width: int, local: int) -> wp.vec2i:
    """(px, py) of pixel ``local`` of a box ``width`` pixels wide from (x0, y0), row by row."""
    row = local // width
    return wp.vec2i(x0 + local - row * width, y0 + row)


@wp.func
def draw_lane_pixels(image: Any, p: PixelSetup, n: int, direct: int, view_first: int):
    """The group's lanes test the ``n`` box pixels of their triangles (row by row): each lane its
    own first ``direct``, in at most ``direct`` steps of the group; then the rest together: lane
    L's remaining pixels follow those of lanes 0 … L−1 in one list, and each round every lane
    takes one pixel of it, reading its triangle from the lane that set it up. So the pool runs
    ⌈Σ rest / 32⌉ rounds, not max n, whatever the mix of box sizes, and a round costs some 25
    shuffles where a direct step costs none; a lane with nothing left still takes part. Every
    lane of the group must call it (``n`` may be 0). ``image``: a ``KeyImage`` or
    ``CountingKeyImage``; ``view_first``: the flat index of this lane's view's first pixel."""
    box_width = p.x1 - p.x0 + 1
    px = p.x0
    py = p.y0
    for _local in range(wp.min(n, direct)):  # row by row, stepping (no division per pixel)
        if covers_pixel(p, px, py):
            offer_depth(image, p.origin, p.inv_depth, p.tri, view_first, px, py)
        px += 1
        if px > p.x1:
            px = p.x0
            py += 1
    n = wp.max(n - direct, 0)
    lanes = lane_count()
    lane = lane_index()
    ends = lane_inclusive_sum(n)
    starts = ends - n
    total = lane_read_int(ends, lanes - 1)
    shape = p.ties | (box_width << 3)  # the fill rule's 3 bits and the box's width
    tri = int(p.tri)
    base = int(0)
    while base < total:  # the same rounds in every lane
        item = base + lane
        owner = lane_of_item(ends, item)  # the lane whose pixels hold ``item``
        local = item - lane_read_int(starts, owner) + direct  # the owner drew its first ``direct`` itself
        # the owner's triangle: first what the fill rule needs, then (once that is no longer
        # live) what the depth test needs, so that fewer registers hold it at a time
        q = PixelSetup()
        owner_shape = lane_read_int(shape, owner)  # a lane without a triangle has a 1-pixel box
        q.ties = owner_shape & 7
        q.x0 = lane_read_int(p.x0, owner)
        q.y0 = lane_read_int(p.y0, owner)
        pixel = box_pixel(q.x0, q.y0, owner_shape >> 3, local)
        q.at_box = wp.vec3i(
            lane_read_int(p.at_box[0], owner), lane_read_int(p.at_box[1], owner), lane_read_int(p.at_box[2], owner)
        )
        q.step_x = wp.vec3i(
            lane_read_int(p.step_x[0], owner), lane_read_int(p.step_x[1], owner), lane_read_int(p.step_x[2], owner)
        )
        q.step_y = wp.vec3i(
            lane_read_int(p.step_y[0], owner), lane_read_int(p.step_y[1], owner), lane_read_int(p.step_y[2], owner)
        )
        covered = item < total and covers_pixel(q, pixel[0], pixel[1])
        q.origin = wp.vec2(lane_read_float(p.origin[0], owner), lane_read_float(p.origin[1], owner))
        q.inv_depth = wp.vec3(
            lane_read_float(p.inv_depth[0], owner),
            lane_read_float(p.inv_depth[1], owner),
            lane_read_float(p.inv_depth[2], owner),
        )
        q.tri = wp.uint64(lane_read_int(tri, owner))
        owner_view_first = lane_read_int(view_first, owner)
        if covered:
            offer_depth(image, q.origin, q.inv_depth, q.tri, owner_view_first, pixel[0], pixel[1])
        base += lanes


@wp.func
def draw_pending_triangle(mesh: GridMesh, schedule: DrawSchedule, queue: LargeQueue, image: Any, tri: int):
    """Set up triangle ``tri`` (2·cell + k; none if negative) and draw it with the group's other
    lanes' (``draw_lane_pixels``), or queue it when it is too large for the pixel pass. The
    gathering hands lanes only triangle indices, so this loads the corners and frames the
    triangle again (``setup_mesh_triangle`` in full). Every lane of the group must call it."""
    height1 = image.grid.rows
    width1 = image.grid.cols
    n = int(0)
    p = PixelSetup()
    view = int(0)
    if tri >= 0:
        k = tri & 1
        vij = unravel_grid_index(mesh.cells, tri >> 1)
        view = vij[0]
        t = setup_mesh_triangle(mesh, height1, width1, view, vij[1], vij[2], k)
        if t.valid != 0:
            if is_pixel_pass_triangle(t, schedule.large_pixels):
                n = int(box_pixels(t))
                p = pixel_setup(t)
            else:
                queue_large_triangle(queue, view, vij[1], vij[2], k)
    draw_lane_pixels(image, p, n, schedule.direct_pixels, view * height1 * width1)


@wp.func
def draw_lane_group(mesh: GridMesh, schedule: DrawSchedule, queue: LargeQueue, image: Any, thread: int):
    """The drawing kernel's work for thread ``thread``, one lane of its group.

    A lane group takes ``rounds`` × 32 consecutive triangles (the two of a cell side by side), 32
    a round, one per lane, and frames each (``frame_grid_triangle``: its box). About half the
    boxes of a photograph's mesh hold no pixel centre, and a group runs the rest of the set-up
    and the drawing once for all its lanes however few need it, so the triangles whose boxes hold
    one are first gathered into the lanes in order (``pending``) and set up and drawn 32 at a time
    (``draw_pending_triangle``): one such pass per 32 drawn triangles instead of one per 32
    framed. The group is the unit throughout (on the plain CPU, one lane, which draws each
    triangle it frames). (An earlier kernel with a thread per cell, looping over its two
    triangles, needed 95 registers: kernel_registers.py.) A triangle whose box exceeds
    ``large_pixels``, or whose corners span SMALL_EXTENT_PX or more, is queued instead (the
    queue's count counts every one, queued or not). The arrays are flat (B·H·W etc.): an index
    into a 3-D array costs three wraps and three 64-bit stride products per access."""
    lanes = lane_count()
    lane = lane_index()
    first = (thread - lane) * schedule.rounds  # the group's first triangle
    pending = int(-1)  # this lane's gathered triangle, -1 for none
    n_pending = int(0)  # lanes 0 … n_pending − 1 hold one (the same in every lane)
    for r in range(schedule.rounds + 1):  # the last round frames nothing and draws what is left
        tri = first + r * lanes + lane
        framed = int(0)
        if r < schedule.rounds and tri < schedule.triangles:
            if lanes == 1:
                framed = 1  # a one-lane group gains nothing by gathering: its draw frames again
            else:
                vij = unravel_grid_index(mesh.cells, tri >> 1)
                framed = frame_mesh_triangle(
                    mesh, image.grid.rows, image.grid.cols, vij[0], vij[1], vij[2], tri & 1
                ).valid
        ends = lane_inclusive_sum(framed)
        total = lane_read_int(ends, lanes - 1)
        # the round's framed triangles, in lane order, go to lanes n_pending, n_pending + 1, …
        take = wp.min(total, lanes - n_pending)
        if take > 0:
            slot = lane - n_pending
            got = lane_read_int(tri, lane_of_item(ends, wp.clamp(slot, 0, lanes - 1)))
            if slot >= 0 and slot < take:
                pending = got
            n_pending += take
        if n_pending == lanes or (r == schedule.rounds and n_pending > 0):  # a full group, or the last
            draw_pending_triangle(mesh, schedule, queue, image, pending)
            pending = -1
            n_pending = total - take  # the round's rest, in lanes 0, 1, …
            if n_pending > 0:
                got = lane_read_int(tri, lane_of_item(ends, wp.min(take + lane, lanes - 1)))
                if lane < n_pending:
                    pending = got


@wp.func
def draw_cell_triangle(mesh: GridMesh, schedule: DrawSchedule, queue: LargeQueue, image: Any, a: wp.vec4,
                       b: wp.vec4, c: wp.vec4, view: int, i: int, j: int, k: int):
    """Set up triangle k of the drawn cell (i, j) of ``view``, whose corners a, b, c are given,
    and draw its box pixels, or queue it when it is too large for the pixel pass: what
    ``draw_pending_triangle`` does with a triangle, for a one-lane group only (its lane draws
    its own pixels)."""
    height1 = image.grid.rows
    width1 = image.grid.cols
    t = setup_grid_triangle(mesh, a, b, c, height1, width1, view, i, j, k)
    if t.valid != 0:
        if is_pixel_pass_triangle(t, schedule.large_pixels):
            n = int(box_pixels(t))
            draw_lane_pixels(image, pixel_setup(t), n, n, view * height1 * width1)
        else:
            queue_large_triangle(queue, view, i, j, k)


@wp.func
def draw_cell_row(mesh: GridMesh, schedule: DrawSchedule, queue: LargeQueue, image: Any, row: int):
    """The row kernel's work for thread ``row`` (view · (H−1) + i): the cells of row i, left to
    right, both triangles of each drawn one. Walking the row, each vertex is loaded once for the
    cell on its left and the one on its right, and nothing is unravelled per triangle: on the
    plain CPU, where a lane group is one lane (``lane_count``), that is about half the
    lane-group kernel's time, for the same keys (the same set-up, fill rule and depth key).
    Corners as ``load_cell_triangle`` takes them: k = 0 (i, j), (i, j+1), (i+1, j); k = 1
    (i, j+1), (i+1, j+1), (i+1, j)."""
    cols = mesh.cells.cols
    vij = unravel_grid_index(mesh.cells, row * cols)
    view = vij[0]
    i = vij[1]
    width = cols + 1
    top = flat_grid_index(view, i, 0, mesh.cells.rows + 1, width)  # vertex (i, 0); (i + 1, 0) is a row below
    top_left = mesh.vertices[top]
    bottom_left = mesh.vertices[top + width]
    for j in range(cols):
        top_right = mesh.vertices[top + j + 1]
        bottom_right = mesh.vertices[top + width + j + 1]
        if mesh.cell_keep[row * cols + j] != wp.uint8(0):
            draw_cell_triangle(mesh, schedule, queue, image, top_left, top_right, bottom_left, view, i, j, 0)
            draw_cell_triangle(mesh, schedule, queue, image, top_right, bottom_right, bottom_left, view, i, j, 1)
        top_left = top_right
        bottom_left = bottom_right


# The drawing kernel, one per key image type (a CountingKeyImage also counts hits). It launches
# whole lane groups (the lane functions need every lane), ⌈triangles / (32 · rounds)⌉ of them. The
# mesh comes as GridMesh's four fields (mesh.py says why).


@wp.kernel(enable_backward=False)
def rasterize_triangles_kernel(
    vertices: wp.array(dtype=wp.vec4),
    cell_keep: wp.array(dtype=wp.uint8),
    cells: GridIndex,
    inv_near: float,
    schedule: DrawSchedule,
    queue: LargeQueue,
    image: KeyImage,
):
    draw_lane_group(grid_mesh(vertices, cell_keep, cells, inv_near), schedule, queue, image, wp.tid())


@wp.kernel(enable_backward=False)
def rasterize_triangles_counting_kernel(
    vertices: wp.array(dtype=wp.vec4),
    cell_keep: wp.array(dtype=wp.uint8),
    cells: GridIndex,
    inv_near: float,
    schedule: DrawSchedule,
    queue: LargeQueue,
    image: CountingKeyImage,
):
    draw_lane_group(grid_mesh(vertices, cell_keep, cells, inv_near), schedule, queue, image, wp.tid())


# The row kernel of one-lane groups (the plain CPU), one per key image type: one thread per row of
# cells, B·(H−1) of them, with the drawing kernel's parameters (``DrawSchedule``'s rounds and
# direct_pixels play no part: a lane draws its own pixels).


@wp.kernel(enable_backward=False)
def rasterize_rows_kernel(
    vertices: wp.array(dtype=wp.vec4),
    cell_keep: wp.array(dtype=wp.uint8),
    cells: GridIndex,
    inv_near: float,
    schedule: DrawSchedule,
    queue: LargeQueue,
    image: KeyImage,
):
    draw_cell_row(grid_mesh(vertices, cell_keep, cells, inv_near), schedule, queue, image, wp.tid())


@wp.kernel(enable_backward=False)
def rasterize_rows_counting_kernel(
    vertices: wp.array(dtype=wp.vec4),
    cell_keep: wp.array(dtype=wp.uint8),
    cells: GridIndex,
    inv_near: float,
    schedule: DrawSchedule,
    queue: LargeQueue,
    image: CountingKeyImage,
):
    draw_cell_row(grid_mesh(vertices, cell_keep, cells, inv_near), schedule, queue, image, wp.tid())


def drawing_kernel(counting: bool = False, max_registers: int | None = None, *, rows: bool = False) -> wp.Kernel:
    """``rasterize_triangles_kernel`` (``rasterize_triangles_counting_kernel`` where ``counting``),
    ``rasterize_rows_kernel`` (or its counting twin) where ``rows`` (for one-lane groups only; no
    register cap applies), or, with ``max_registers``, a copy of the lane-group kernel compiled
    under that CUDA register cap
    (``__maxnreg__``, a kernel option). The copy gets a module of its own (``module="unique"``,
    with this module's options), made once per process and compiled on its first load: a kernel
    added to this module would change it, so a loaded module would be compiled and loaded again
    (unsafe while other threads launch from it) and every later load would compile every cap
    asked for so far."""
    if rows:
        return rasterize_rows_counting_kernel if counting else rasterize_rows_kernel
    kernel = rasterize_triangles_counting_kernel if counting else rasterize_triangles_kernel
    return kernel if max_registers is None else _capped_copy(kernel, int(max_registers))


@functools.lru_cache(maxsize=None)
def _capped_copy(kernel: wp.Kernel, max_registers: int) -> wp.Kernel:
    """``kernel`` under a register cap, in a module of its own (``drawing_kernel``), made once."""
    return wp.kernel(
        kernel.func,
        name=f"{kernel.key}_max{max_registers}regs",
        enable_backward=False,
        cuda_max_registers=max_registers,
        module="unique",
        module_options=dict(MODULE_OPTIONS),
    )
