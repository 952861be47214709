"""Rasterisation of the implicit grid mesh, and per-pixel resolve of the nearest surface.

The mesh is the pixel grid of view 0, two triangles per 2×2 cell of pixel centres, so it needs no
face array (``mesh.py``). Coverage is decided exactly, in integers, with a fill rule that claims
every sample point of a watertight region exactly once (``triangle.py``); the nearest surface wins
by an atomic min on keys that every pass computes alike (``keys.py``), which leaves the schedule
free. One stage per module, each module one Warp compilation unit:

- ``constants.py``: sub-pixel precision, guard band, path thresholds, key encoding, schedule defaults.
- ``mesh.py``: the grid mesh's triangles and cells; ``GridMesh``, its arrays as one struct.
- ``triangle.py``: triangle set-up (snapped corners, box, orientation, boundary edges), the fill
  rule's edge functions, the depth plane.
- ``keys.py``: the key image of view 1 (``KeyImage``, ``CountingKeyImage``) and ``offer_depth``.
- ``lanes.py``: the lane-group intrinsics (shuffles, inclusive sum) of the drawing kernel.
- ``small.py``: the drawing kernel: lane groups frame every triangle, draw the small ones box
  pixel by box pixel in int32 and queue the large ones; and the plain CPU's row kernel, one thread
  per row of cells drawing and queueing them alike.
- ``large.py``: the large-triangle path (many threads per queued triangle, rows' spans) and the
  overflow kernel.
- ``resolve.py``: the resolve passes (view-1 pixels, view-0 visibility).
- ``overlap.py``: the views' overlap fractions, counted from the resolve passes' masks.
- ``launch.py``: the host functions: shape checks, workspaces, kernel choice, launches.

The mesh's vertices come as ``project_grid_vertices`` makes them, one ``wp.vec4`` (u, v, 1/z1,
z0) each: the corners of a triangle are three aligned 128-bit loads, and no kernel divides by a
corner's depth (a triangle's depth plane, its perspective-correct weights and the near-plane test
all work on the inverse depths).
"""

from anymatch_warp.kernels.raster import large, overlap, resolve, small
from anymatch_warp.kernels.raster.constants import (
    DEFAULT_QUEUE_CAPACITY,
    DIRECT_PIXELS,
    EMPTY_KEY,
    GUARD_PX,
    LANES,
    LARGE_PIXELS,
    NARROW_COLUMNS,
    OVERFLOW_THREADS,
    PASS_MAX_REGISTERS,
    RASTER_GROUPS,
    RASTER_LANES,
    RASTER_ROUNDS,
    SMALL_EXTENT_PX,
    SUBPIXEL_BITS,
    SUBPIXEL_ROUND_UP,
    SUBPIXEL_SCALE,
)
from anymatch_warp.kernels.raster.keys import CountingKeyImage, KeyImage
from anymatch_warp.kernels.raster.lanes import (
    lane_count,
    lane_count_on,
    lane_inclusive_sum,
    lane_index,
    lane_of_item,
    lane_read_float,
    lane_read_int,
)
from anymatch_warp.kernels.raster.large import (
    LargeQueue,
    rasterize_large_counting_kernel,
    rasterize_large_kernel,
    rasterize_overflow_counting_kernel,
    rasterize_overflow_kernel,
)
from anymatch_warp.kernels.raster.launch import (
    CPU_ROWS,
    RasterWorkspace,
    ResolvedPixels,
    default_drawing_kernel,
    make_raster_workspace,
    rasterize_grid,
    resolve_pixels,
    resolve_source_visibility,
    view_overlaps,
)
from anymatch_warp.kernels.raster.mesh import GridMesh
from anymatch_warp.kernels.raster.resolve import resolve_pixels_kernel, resolve_source_visibility_kernel
from anymatch_warp.kernels.raster.small import (
    DrawSchedule,
    drawing_kernel,
    rasterize_rows_counting_kernel,
    rasterize_rows_kernel,
    rasterize_triangles_counting_kernel,
    rasterize_triangles_kernel,
)

# The modules that hold kernels (the others hold only functions and structs, which Warp compiles
# into the modules that use them): what ``kernels.load_kernels`` loads.
KERNEL_MODULES = (small, large, resolve, overlap)

__all__ = [
    "CPU_ROWS",
    "DEFAULT_QUEUE_CAPACITY",
    "DIRECT_PIXELS",
    "EMPTY_KEY",
    "GUARD_PX",
    "KERNEL_MODULES",
    "LANES",
    "LARGE_PIXELS",
    "NARROW_COLUMNS",
    "OVERFLOW_THREADS",
    "PASS_MAX_REGISTERS",
    "RASTER_GROUPS",
    "RASTER_LANES",
    "RASTER_ROUNDS",
    "SMALL_EXTENT_PX",
    "SUBPIXEL_BITS",
    "SUBPIXEL_ROUND_UP",
    "SUBPIXEL_SCALE",
    "CountingKeyImage",
    "DrawSchedule",
    "GridMesh",
    "KeyImage",
    "LargeQueue",
    "RasterWorkspace",
    "ResolvedPixels",
    "default_drawing_kernel",
    "drawing_kernel",
    "lane_count",
    "lane_count_on",
    "lane_inclusive_sum",
    "lane_index",
    "lane_of_item",
    "lane_read_float",
    "lane_read_int",
    "make_raster_workspace",
    "rasterize_grid",
    "rasterize_large_counting_kernel",
    "rasterize_large_kernel",
    "rasterize_overflow_counting_kernel",
    "rasterize_overflow_kernel",
    "rasterize_rows_counting_kernel",
    "rasterize_rows_kernel",
    "rasterize_triangles_counting_kernel",
    "rasterize_triangles_kernel",
    "resolve_pixels",
    "resolve_pixels_kernel",
    "resolve_source_visibility",
    "resolve_source_visibility_kernel",
    "view_overlaps",
]
