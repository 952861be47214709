"""Flat indices of a (B, rows, cols) grid, unravelled without a division.

A kernel launched over B·rows·cols threads finds its (view, row, col) from its flat index. Integer
division by a number known only at launch is a long instruction sequence on a GPU (about 20
instructions, twice per thread for a 3-D ``wp.tid()``), so the divisions here are a multiply
and a shift by constants the host computes once per launch: for 0 ≤ n < 2^31 and d ≥ 1, with
l = ⌈log2 d⌉ and m = ⌊2^(31+l) / d⌋ + 1 < 2^32, ⌊n / d⌋ = ⌊n·m / 2^(31+l)⌋ (Granlund and
Montgomery, "Division by invariant integers using multiplication", 1994, theorem 4.2). The
product of two 32-bit values is one wide multiply, exact in uint64.
"""

from __future__ import annotations

import warp as wp

from anymatch_warp.errors import InvalidValueError

wp.set_module_options({"enable_backward": False, "fuse_fp": False})


@wp.struct
class GridIndex:
    """A (B, rows, cols) grid's sizes and the multipliers that divide by rows·cols and by cols
    (``grid_index`` makes one)."""

    rows: int
    cols: int
    plane_magic: wp.uint32
    plane_shift: wp.uint32
    col_magic: wp.uint32
    col_shift: wp.uint32


@wp.func
def divide_by_invariant(n: int, magic: wp.uint32, shift: wp.uint32) -> int:
    """⌊n / d⌋ for 0 ≤ n < 2^31, given d's ``division_magic``."""
    return int((wp.uint64(wp.uint32(n)) * wp.uint64(magic)) >> wp.uint64(shift))


@wp.func
def unravel_grid_index(grid: GridIndex, index: int) -> wp.vec3i:
    """(view, row, col) of the flat row-major ``index`` (0 ≤ index < 2^31) into ``grid``."""
    view = divide_by_invariant(index, grid.plane_magic, grid.plane_shift)
    rest = index - view * grid.rows * grid.cols
    row = divide_by_invariant(rest, grid.col_magic, grid.col_shift)
    return wp.vec3i(view, row, rest - row * grid.cols)


@wp.func
def flat_grid_index(view: int, row: int, col: int, rows: int, cols: int) -> int:
    """The flat row-major index of (view, row, col) in a (B, rows, cols) grid (the inverse of
    ``unravel_grid_index``)."""
    return (view * rows + row) * cols + col


def division_magic(divisor: int) -> tuple[int, int]:
    """(m, s) with ⌊n / divisor⌋ = (n·m) >> s for every 0 ≤ n < 2^31, m < 2^32 (the module says why)."""
    d = int(divisor)
    if not 1 <= d < 2**31:
        raise InvalidValueError("divisor", f"must be in [1, 2^31), got {divisor!r}")
    log = (d - 1).bit_length()  # ⌈log2 d⌉
    return (1 << (31 + log)) // d + 1, 31 + log


def grid_index(rows: int, cols: int) -> GridIndex:
    """The ``GridIndex`` of a (B, rows, cols) grid."""
    g = GridIndex()
    g.rows, g.cols = int(rows), int(cols)
    g.plane_magic, g.plane_shift = division_magic(g.rows * g.cols)
    g.col_magic, g.col_shift = division_magic(g.cols)
    return g
