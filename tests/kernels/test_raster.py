"""The raster kernels (kernels/raster/): drawing, resolving and source visibility against the
float64 brute-force reference, on the CPU (its row kernel, and "cpu-lanes": its lane-group kernel),
the CPU with 32-lane warps ("cpu-warps") and CUDA; the lane functions, pooling, gathering, the
large-triangle queue and its overflow."""

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import warp as wp

from anymatch_warp.errors import InvalidValueError, ShapeError
from anymatch_warp.kernels import geometry, raster
from tests.helpers import CUDA
from tests.kernels import mesh_reference as ref
from tests.kernels.scenes import random_intrinsics, random_poses, smooth_depth

# The drawing kernel's tests also run on the CPU with 32-lane warps (conftest's "cpu-warps") and
# with the lane-group kernel in one-lane groups instead of the plain CPU's row kernel ("cpu-lanes").
on_warp_lane_devices = pytest.mark.parametrize("device", ["cpu", "cpu-lanes", "cpu-warps", CUDA], indirect=True)


def _random_scene(rng, b=2, h=9, w=11, h1=12, w1=10):
    depth = smooth_depth(rng, b, h, w, 1.5, 1.65)  # gentle enough that most cells are drawn
    depth[0, 2:5, 3:7] *= 0.6  # an occluder with depth edges
    K0 = random_intrinsics(rng, b, h, w, f=(0.9, 1.1), c=(0.45, 0.55))
    K1 = random_intrinsics(rng, b, h1, w1, f=(1.0, 1.3), c=(0.45, 0.55))  # the mesh covers most of view 1
    T = random_poses(rng, b, angle=0.1, trans=0.1)
    return depth, K0, K1, T, (h1, w1)


@on_warp_lane_devices
def test_rasterize_matches_brute_force_reference(device, rng):
    depth, K0, K1, T, size1 = _random_scene(rng)
    vertices = geometry.project_grid_vertices(depth, K0.astype(np.float32), T.astype(np.float32), K1.astype(np.float32),
                                              device=device)
    cells = geometry.cull_depth_edges(depth, rtol=0.04, device=device)
    hits = wp.zeros((depth.shape[0], *size1), dtype=wp.int32, device=device)
    keys = raster.rasterize_grid(vertices, cells, size1=size1, near=1e-3, device=device, out_hits=hits).numpy()
    s_np, c_np = ref.screen_of(vertices.numpy()), cells.numpy()
    winner, zbuf, ref_hits = ref.rasterize(s_np, c_np, size1, 1e-3)
    empty = keys == raster.EMPTY_KEY
    np.testing.assert_array_equal(empty, winner < 0)  # exact coverage
    np.testing.assert_array_equal(hits.numpy(), ref_hits)
    got_tri = (keys & np.uint64(0xFFFFFFFF)).astype(np.int64)
    got_z = (keys >> np.uint64(32)).astype(np.uint32).view(np.float32)
    np.testing.assert_allclose(got_z[~empty], zbuf[~empty], rtol=1e-5)
    # winners agree wherever the depth test is not a float32 near-tie
    same = got_tri[~empty] == winner[~empty]
    assert same.mean() > 0.99
    assert (~empty).sum() > 0.5 * empty.size


@on_warp_lane_devices
@pytest.mark.parametrize("queued", [False, True])
def test_rasterize_magnified_matches_brute_force_reference(device, rng, queued):
    """Triangles magnified ~6× (boxes many columns wide, so their rows are narrowed to the edges'
    span, by one thread or, queued, by many) cover exactly the reference's pixels."""
    h, w, size1 = 8, 9, (40, 44)
    depth = smooth_depth(rng, 2, h, w, 1.0, 1.3)
    K0 = random_intrinsics(rng, 2, h, w, f=(0.9, 1.1), c=(0.45, 0.55))
    K1 = random_intrinsics(rng, 2, *size1, f=(5.0, 6.0), c=(0.45, 0.55))
    T = random_poses(rng, 2, angle=0.3, trans=0.05)  # slanted: thin triangles across many rows
    vertices = geometry.project_grid_vertices(depth, K0.astype(np.float32), T.astype(np.float32), K1.astype(np.float32),
                                              device=device)
    cells = geometry.cull_depth_edges(depth, rtol=0.5, device=device)
    hits = wp.zeros((2, *size1), dtype=wp.int32, device=device)
    ws = raster.make_raster_workspace(vertices.shape, large_capacity=1 << 10 if queued else 0, device=device)
    keys = raster.rasterize_grid(vertices, cells, size1=size1, large_pixels=8, workspace=ws, device=device,
                                 out_hits=hits).numpy()
    s_np = ref.screen_of(vertices.numpy())
    widths = np.ptp(s_np[..., 0], axis=2)  # the view-1 span of each grid row: ~6 px per cell
    assert np.median(widths) > 5 * (w - 1)
    winner, zbuf, ref_hits = ref.rasterize(s_np, cells.numpy(), size1, 1e-3)
    np.testing.assert_array_equal(keys == raster.EMPTY_KEY, winner < 0)
    np.testing.assert_array_equal(hits.numpy(), ref_hits)
    assert int(ws.large_count.numpy()[0]) > 0 if queued else True
    assert (ref_hits > 0).mean() > 0.3


def _largest_pixel_pass_box(vertices: np.ndarray, size1: tuple[int, int]) -> int:
    """The most box pixels of a triangle 0 (corners (i, j), (i, j+1), (i+1, j)) that the pixel pass
    draws (corners spanning < SMALL_EXTENT_PX), from the snapped corners as the kernels box them."""
    snapped = np.round(vertices[..., :2].astype(np.float64) * raster.SUBPIXEL_SCALE).astype(np.int64)
    corners = np.stack([snapped[:, :-1, :-1], snapped[:, :-1, 1:], snapped[:, 1:, :-1]])
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    first = np.maximum(0, (lo + raster.SUBPIXEL_ROUND_UP) >> raster.SUBPIXEL_BITS)
    last = np.minimum(np.array(size1[::-1]) - 1, hi >> raster.SUBPIXEL_BITS)
    pixels = np.prod(np.maximum(last - first + 1, 0), axis=-1)
    small = ((hi - lo) < raster.SMALL_EXTENT_PX * raster.SUBPIXEL_SCALE).all(axis=-1)
    return int(pixels[small].max())


@on_warp_lane_devices
def test_pixel_pass_at_its_int32_limit_matches_brute_force_reference(device, rng):
    """Triangles magnified ~60× (corners up to just under SMALL_EXTENT_PX apart, boxes up to
    64×64 pixels) go to the pixel pass, whose int32 edge values are then near their bound, or,
    spanning more, to the queue; both cover exactly the reference's pixels, pooled by the warp
    or tested by each lane itself."""
    h, w, size1 = 4, 5, (190, 230)
    depth = smooth_depth(rng, 2, h, w, 1.0, 1.2)
    K0 = random_intrinsics(rng, 2, h, w, f=(0.9, 1.1), c=(0.45, 0.55))
    K1 = random_intrinsics(rng, 2, *size1, f=(1.1, 1.5), c=(0.45, 0.55))  # cells ~60 px wide
    T = random_poses(rng, 2, angle=0.3, trans=0.02)
    vertices = geometry.project_grid_vertices(depth, K0.astype(np.float32), T.astype(np.float32), K1.astype(np.float32),
                                              device=device)
    cells = geometry.cull_depth_edges(depth, rtol=0.5, device=device)
    assert _largest_pixel_pass_box(vertices.numpy(), size1) > 1000  # a box of over 1,000 pixels in the pixel pass
    winner, _, ref_hits = ref.rasterize(ref.screen_of(vertices.numpy()), cells.numpy(), size1, 1e-3)
    assert (ref_hits > 0).mean() > 0.3
    ws = raster.make_raster_workspace(vertices.shape, device=device)
    runs = []
    for direct in (0, 1 << 16):  # all pooled; each lane its own
        hits = wp.zeros((2, *size1), dtype=wp.int32, device=device)
        keys = raster.rasterize_grid(vertices, cells, size1=size1, direct_pixels=direct, large_pixels=1 << 16,
                                     workspace=ws, device=device,
                                     out_hits=hits).numpy()
        assert int(ws.large_count.numpy()[0]) > 0  # the queue drew too
        np.testing.assert_array_equal(keys == raster.EMPTY_KEY, winner < 0)
        np.testing.assert_array_equal(hits.numpy(), ref_hits)
        runs.append(keys)
    np.testing.assert_array_equal(runs[1], runs[0])


@pytest.mark.parametrize("n_channels", [4, 9])
def test_resolve_matches_reference(device, rng, n_channels):
    """Nine channels take three rounds of the kernel's four-channel gathers, the last one short."""
    depth, K0, K1, T, size1 = _random_scene(rng)
    attributes = rng.uniform(0, 255, (depth.shape[1], depth.shape[2], n_channels)).astype(np.float32)
    vertices = geometry.project_grid_vertices(depth, K0.astype(np.float32), T.astype(np.float32), K1.astype(np.float32),
                                              device=device)
    cells = geometry.cull_depth_edges(depth, device=device)
    keys = raster.rasterize_grid(vertices, cells, size1=size1, device=device)
    out = raster.resolve_pixels(keys, vertices, attributes, device=device)
    k = keys.numpy()
    winner = np.where(k == raster.EMPTY_KEY, -1, (k & np.uint64(0xFFFFFFFF)).astype(np.int64))
    d1, corr, attr = ref.resolve(winner, ref.screen_of(vertices.numpy()), depth, attributes[None])
    valid = winner >= 0
    np.testing.assert_array_equal(out.valid.numpy().astype(bool), valid)
    np.testing.assert_allclose(out.depth.numpy(), d1, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(out.corr.numpy()[valid], corr[valid], atol=2e-4)
    assert np.isnan(out.corr.numpy()[~valid]).all()
    np.testing.assert_allclose(out.attributes.numpy(), attr, rtol=1e-4, atol=2e-3)


@pytest.mark.parametrize("n_channels", [3, 9])
def test_resolve_rounds_to_uint8_as_numpy_rounds_its_float_result(device, rng, n_channels):
    """attributes_dtype=wp.uint8 writes np.clip(np.rint(a), 0, 255) of the float32 result ``a``,
    bit for bit, holes 0; values beyond [0, 255] clamp (the source need not be 8-bit)."""
    depth, K0, K1, T, size1 = _random_scene(rng)
    attributes = rng.uniform(-40, 300, (depth.shape[1], depth.shape[2], n_channels)).astype(np.float32)
    attributes[::2] = np.floor(attributes[::2]) + 0.5  # ties where a vertex's own value is drawn
    vertices = geometry.project_grid_vertices(depth, K0.astype(np.float32), T.astype(np.float32), K1.astype(np.float32),
                                              device=device)
    cells = geometry.cull_depth_edges(depth, device=device)
    keys = raster.rasterize_grid(vertices, cells, size1=size1, device=device)
    as_float = raster.resolve_pixels(keys, vertices, attributes, device=device)
    as_uint8 = raster.resolve_pixels(keys, vertices, attributes, attributes_dtype=wp.uint8, device=device)
    assert as_uint8.attributes.dtype == wp.uint8
    expected = np.clip(np.rint(as_float.attributes.numpy()), 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(as_uint8.attributes.numpy(), expected)
    for name in ("valid", "depth", "corr"):
        np.testing.assert_array_equal(getattr(as_uint8, name).numpy(), getattr(as_float, name).numpy())
    with pytest.raises(InvalidValueError, match="^attributes_dtype"):
        raster.resolve_pixels(keys, vertices, attributes, attributes_dtype=wp.float64, device=device)


@wp.kernel
def _round_to_uint8_kernel(values: wp.array(dtype=float), out: wp.array(dtype=wp.uint8)):
    i = wp.tid()
    out[i] = raster.resolve.round_to_uint8(values[i])


def test_round_to_uint8_rounds_half_to_even_and_clamps(device):
    values = np.array([-np.inf, -300.0, -0.5, -0.4, 0.0, 0.5, 1.5, 2.5, 3.49999, 127.5, 128.5, 254.5, 255.0, 255.5,
                       1e9, np.inf], np.float32)
    values_nan = wp.array(np.append(values, np.float32(np.nan)), dtype=wp.float32, device=device)
    out = wp.empty(len(values) + 1, dtype=wp.uint8, device=device)
    wp.launch(_round_to_uint8_kernel, len(values) + 1, inputs=[values_nan], outputs=[out], device=device)
    got = out.numpy()
    np.testing.assert_array_equal(got[:-1], np.clip(np.rint(values), 0, 255).astype(np.uint8))
    assert got[-1] == 0  # NaN


@pytest.mark.parametrize("device", ["cpu", "cpu-warps", CUDA], indirect=True)
@pytest.mark.parametrize("shape", [(3, 7, 9, 5, 11), (2, 64, 64, 64, 64), (1, 2, 2, 3, 3)])
def test_view_overlaps_count_as_numpy(device, rng, shape):
    """Counted on the device, divided in float64: numpy's fractions bit for bit, a view without
    depth gives 0 (over 1), and the counts stay in the scratch array."""
    b, h, w, h1, w1 = shape
    valid1 = (rng.random((b, h1, w1)) < 0.6).astype(np.uint8)
    visible0 = (rng.random((b, h, w)) < 0.3).astype(np.uint8)
    depth0 = np.where(rng.random((b, h, w)) < 0.8, rng.random((b, h, w)), 0).astype(np.float32)
    depth0[-1] = 0
    counts = wp.empty((b, 3), dtype=wp.int32, device=device)
    overlap0, overlap1 = raster.view_overlaps(valid1, visible0, depth0, counts=counts, device=device)
    n_depth = (depth0 > 0).reshape(b, -1).sum(1)
    n_visible = visible0.view(bool).reshape(b, -1).sum(1)
    assert np.array_equal(overlap0.numpy(), n_visible / np.maximum(n_depth, 1))
    assert np.array_equal(overlap1.numpy(), valid1.view(bool).reshape(b, -1).mean(1))
    np.testing.assert_array_equal(counts.numpy(), np.stack([valid1.reshape(b, -1).sum(1), n_visible, n_depth], 1))
    with pytest.raises(ShapeError, match="^depth0"):
        raster.view_overlaps(valid1, visible0, depth0[:, 1:], device=device)


def test_launch_functions_reject_bad_shapes(device):
    with pytest.raises(ShapeError, match=r"^cell_keep: expected shape \(B, 3, 3\), got \(1, 4, 4\)"):
        raster.rasterize_grid(np.zeros((1, 4, 4, 4), np.float32), np.ones((1, 4, 4), np.uint8), size1=(4, 4),
                              device=device)
    with pytest.raises(InvalidValueError, match="^near: must be a positive number, got 0"):
        raster.rasterize_grid(np.zeros((1, 4, 4, 4), np.float32), np.ones((1, 3, 3), np.uint8), size1=(4, 4), near=0,
                              device=device)
    # (u, v, z) without the inverse depth and z0
    with pytest.raises(ShapeError, match=r"^vertices: expected trailing dimensions \(4,\)"):
        raster.rasterize_grid(np.zeros((1, 4, 4, 3), np.float32), np.ones((1, 3, 3), np.uint8), size1=(4, 4),
                              device=device)


def test_source_visibility_matches_reference(device, rng):
    depth, K0, K1, T, size1 = _random_scene(rng)
    vertices = geometry.project_grid_vertices(depth, K0.astype(np.float32), T.astype(np.float32), K1.astype(np.float32),
                                              device=device)
    cells = geometry.cull_depth_edges(depth, device=device)
    keys = raster.rasterize_grid(vertices, cells, size1=size1, device=device)
    corr, visible = raster.resolve_source_visibility(keys, vertices, cells, rtol=1e-2, device=device)
    k = keys.numpy()
    winner = np.where(k == raster.EMPTY_KEY, -1, (k & np.uint64(0xFFFFFFFF)).astype(np.int64))
    want_corr, want_visible = ref.source_visibility(winner, ref.screen_of(vertices.numpy()), depth, cells.numpy(),
                                                    1e-3, 1e-2)
    np.testing.assert_allclose(corr.numpy(), want_corr, atol=1e-4)
    np.testing.assert_array_equal(visible.numpy().astype(bool), want_visible)
    assert want_visible.any() and not want_visible.all()


@pytest.mark.gpu
def test_cpu_and_cuda_results_are_bit_identical():
    rng = np.random.default_rng(3)
    depth, K0, K1, T, size1 = _random_scene(rng, b=3, h=40, w=48, h1=44, w1=40)
    image = rng.uniform(0, 255, (40, 48, 3)).astype(np.float32)
    outs = {}
    for dev in ("cpu", "cuda:0"):
        vertices = geometry.project_grid_vertices(depth, K0.astype(np.float32), T.astype(np.float32),
                                                  K1.astype(np.float32), device=dev)
        cells = geometry.cull_depth_edges(depth, device=dev)
        keys = raster.rasterize_grid(vertices, cells, size1=size1, device=dev)
        px = raster.resolve_pixels(keys, vertices, image, device=dev)
        corr0, vis0 = raster.resolve_source_visibility(keys, vertices, cells, device=dev)
        outs[dev] = [a.numpy() for a in (vertices, keys, px.depth, px.corr, px.attributes, corr0, vis0)]
    for a, b in zip(outs["cpu"], outs["cuda:0"]):
        np.testing.assert_array_equal(a, b)


def _scene_of_uneven_triangles(rng, device):
    """3 views of a 20×22 grid into 48×52, zoomed 1–4×: triangles of 1 to ~100 box pixels."""
    h, w, size1 = 20, 22, (48, 52)
    depth = smooth_depth(rng, 3, h, w, 1.0, 1.4)
    K0 = random_intrinsics(rng, 3, h, w, f=(0.9, 1.1), c=(0.45, 0.55))
    K1 = random_intrinsics(rng, 3, *size1, f=(1.0, 4.0), c=(0.45, 0.55))
    T = random_poses(rng, 3, angle=0.3, trans=0.1)
    vertices = geometry.project_grid_vertices(depth, K0.astype(np.float32), T.astype(np.float32), K1.astype(np.float32),
                                              device=device)
    return vertices, geometry.cull_depth_edges(depth, rtol=0.5, device=device), size1


@wp.kernel
def _warp_functions_kernel(
    values: wp.array(dtype=wp.int32),
    sources: wp.array(dtype=wp.int32),
    items: wp.array(dtype=wp.int32),
    sums: wp.array(dtype=wp.int32),
    reads: wp.array(dtype=wp.int32),
    float_reads: wp.array(dtype=wp.float32),
    owners: wp.array(dtype=wp.int32),
    lanes: wp.array(dtype=wp.vec2i),
):
    i = wp.tid()
    x = values[i]
    ends = raster.lane_inclusive_sum(x)
    sums[i] = ends
    reads[i] = raster.lane_read_int(x, sources[i])
    float_reads[i] = raster.lane_read_float(float(x) * 0.25, sources[i])
    owners[i] = raster.lane_of_item(ends, items[i])
    lanes[i] = wp.vec2i(raster.lane_index(), raster.lane_count())


@on_warp_lane_devices
def test_warp_functions_match_numpy(device, rng, request):
    """The drawing kernel's warp functions against numpy, per warp of ``lane_count_on(device)``
    lanes (one on the plain CPU, where each is the identity): the inclusive sum over lanes, a read
    of another lane's int and float (source lanes taken mod the warp, as CUDA's shuffles do), and
    the lane whose items hold a given item of the warp's list."""
    n_warps, width = 6, raster.lane_count_on(device)
    assert width == (1 if request.node.callspec.params["device"] in ("cpu", "cpu-lanes") else 32)
    n = 32 * n_warps
    values = rng.integers(0, 5, n).astype(np.int32)
    sources = rng.integers(0, 64, n).astype(np.int32)
    ends = values.reshape(-1, width).cumsum(axis=1)
    items = rng.integers(0, ends[:, -1:].max() + 3, n).astype(np.int32)  # some past every lane's end
    # Warp arrays on the device: a CUDA launch cannot read numpy arrays (the CPU reads them in place)
    inputs = [wp.array(a, dtype=wp.int32, device=device) for a in (values, sources, items)]
    outs = [wp.empty(n, dtype=dtype, device=device) for dtype in (wp.int32, wp.int32, wp.float32, wp.int32, wp.vec2i)]
    wp.launch(_warp_functions_kernel, dim=n, inputs=inputs, outputs=outs, device=device, block_dim=32)
    sums, reads, float_reads, owners, lanes = (a.numpy() for a in outs)
    warp_of = np.arange(n) // width
    read = values.reshape(-1, width)[warp_of, sources % width]
    np.testing.assert_array_equal(sums, ends.ravel())
    np.testing.assert_array_equal(reads, read)
    np.testing.assert_array_equal(float_reads, read * np.float32(0.25))
    want_owner = [min(np.searchsorted(ends[w], item, side="right"), width - 1) for w, item in zip(warp_of, items)]
    np.testing.assert_array_equal(owners, want_owner)
    np.testing.assert_array_equal(lanes, np.stack([np.arange(n) % width, np.full(n, width)], axis=1))


@wp.kernel
def _early_return_kernel(values: wp.array(dtype=wp.int32), reads: wp.array(dtype=wp.int32)):
    i = wp.tid()
    reads[i] = -1
    if i % 32 == 5:
        return  # a bug: the other lanes then shuffle without lane 5
    reads[i] = raster.lane_read_int(values[i], 0)


@pytest.mark.parametrize("device", ["cpu-warps"], indirect=True)
def test_cpu_warps_report_a_lane_missing_from_a_shuffle(device, capfd):
    """On the CPU with 32-lane warps, a shuffle that a lane of the warp no longer reaches (undefined
    on CUDA) prints what happened and hands back a poisoned value, so a drawing kernel with such a
    bug gives results that fail the tests above instead of passing by chance."""
    values = wp.array(np.arange(64, dtype=np.int32), device=device)
    reads = wp.empty(64, dtype=wp.int32, device=device)
    wp.launch(_early_return_kernel, dim=64, inputs=[values], outputs=[reads], device=device, block_dim=32)
    got = reads.numpy()
    assert got[5] == got[37] == -1
    assert np.all(np.delete(got, [5, 37]) == 0x7EAD)
    assert "31 of 32 lanes reached the shuffle" in capfd.readouterr().out


@pytest.mark.parametrize("device", ["cpu-warps"], indirect=True)
def test_cpu_warps_draw_alike_from_several_threads(device, rng):
    """The CPU's 32-lane warps exchange values through slots shared by the process, so
    ``rasterize_grid`` runs one such launch at a time: threads drawing at once all get the keys
    of a lone call."""
    vertices, cells, size1 = _scene_of_uneven_triangles(rng, device)
    want = raster.rasterize_grid(vertices, cells, size1=size1, device=device).numpy()
    with ThreadPoolExecutor(4) as pool:
        outs = list(pool.map(lambda _: raster.rasterize_grid(vertices, cells, size1=size1, device=device).numpy(),
                             range(8)))
    for out in outs:
        np.testing.assert_array_equal(out, want)


@on_warp_lane_devices
@pytest.mark.parametrize("direct_pixels, max_registers",
                         [(0, None), (0, 64), (1, None), (2, None), (4, 64), (1 << 10, None)])
def test_pooling_and_register_caps_do_not_change_the_result(device, rng, direct_pixels, max_registers):
    """Each lane drawing its first ``direct_pixels`` box pixels, then the warp's lanes pooling
    the rest (all, some or none of them), with or without a register cap (a module of its own,
    compiled with the same options), gives the keys and hits of all pooled without a cap and the
    fill rule's hit counts of the brute-force reference, on a scene of 1 to ~100-pixel triangles,
    some of them queued. On the plain CPU a warp is one lane, which draws its own pixels whatever
    the setting."""
    vertices, cells, size1 = _scene_of_uneven_triangles(rng, device)
    ws = raster.make_raster_workspace(vertices.shape, device=device)
    runs = []
    for direct, regs in ((0, 0), (direct_pixels, max_registers)):
        hits = wp.zeros((3, *size1), dtype=wp.int32, device=device)
        keys = raster.rasterize_grid(vertices, cells, size1=size1, direct_pixels=direct, large_pixels=32,
                                     max_registers=regs, workspace=ws, device=device,
                                     out_hits=hits)
        runs.append((keys.numpy(), hits.numpy(), int(ws.large_count.numpy()[0])))
    np.testing.assert_array_equal(runs[1][0], runs[0][0])
    np.testing.assert_array_equal(runs[1][1], runs[0][1])
    assert runs[1][2] == runs[0][2] > 0
    _, _, ref_hits = ref.rasterize(ref.screen_of(vertices.numpy()), cells.numpy(), size1, 1e-3)
    np.testing.assert_array_equal(runs[1][1], ref_hits)


@on_warp_lane_devices
@pytest.mark.parametrize("rounds", [1, 3, 8])
def test_gathering_rounds_do_not_change_the_result(device, rng, rounds):
    """However many rounds of 32 triangles a warp frames before drawing the ones whose box holds
    a pixel centre (gathered 32 at a time, the rest of a round carried to the next draw), the
    keys and hits are those of one triangle per lane, and the hits are the brute-force
    reference's fill rule. The scene's triangle count is no multiple of 32 · rounds, so the last
    warp frames past the end."""
    vertices, cells, size1 = _scene_of_uneven_triangles(rng, device)
    assert (2 * cells.size) % (32 * 8) != 0
    ws = raster.make_raster_workspace(vertices.shape, device=device)
    runs = []
    for r in (1, rounds):
        hits = wp.zeros((3, *size1), dtype=wp.int32, device=device)
        keys = raster.rasterize_grid(vertices, cells, size1=size1, rounds=r, large_pixels=32, workspace=ws,
                                     device=device, out_hits=hits)
        runs.append((keys.numpy(), hits.numpy()))
    np.testing.assert_array_equal(runs[1][0], runs[0][0])
    np.testing.assert_array_equal(runs[1][1], runs[0][1])
    _, _, ref_hits = ref.rasterize(ref.screen_of(vertices.numpy()), cells.numpy(), size1, 1e-3)
    np.testing.assert_array_equal(runs[1][1], ref_hits)
    with pytest.raises(InvalidValueError, match="rounds"):
        raster.rasterize_grid(vertices, cells, size1=size1, rounds=0, device=device)


@pytest.mark.parametrize("large_pixels, capacity", [(256, 1 << 12), (8, 1 << 12), (8, 2)])
def test_cpu_row_kernel_gives_the_lane_groups_keys_and_hits(rng, large_pixels, capacity, monkeypatch):
    """The plain CPU's row kernel and its lane-group kernel: the same keys, hit counts and queued
    triangles, on 3 views of triangles of 1 to ~100 box pixels, some queued and, with a queue of
    2, most of those drawn by the overflow launch."""
    vertices, cells, size1 = _scene_of_uneven_triangles(rng, "cpu")
    assert raster.lane_count_on("cpu") == 1 and raster.default_drawing_kernel("cpu") is raster.rasterize_rows_kernel
    launched = []
    real_launch = wp.launch
    monkeypatch.setattr(wp, "launch",
                        lambda kernel, *a, **k: (launched.append(kernel), real_launch(kernel, *a, **k))[1])
    runs = []
    for rows in (False, True):
        ws = raster.make_raster_workspace(vertices.shape, large_capacity=capacity, device="cpu")
        hits = wp.zeros((3, *size1), dtype=wp.int32, device="cpu")
        keys = raster.rasterize_grid(vertices, cells, size1=size1, large_pixels=large_pixels, workspace=ws,
                                     cpu_rows=rows, device="cpu", out_hits=hits)
        plain = raster.rasterize_grid(vertices, cells, size1=size1, large_pixels=large_pixels, workspace=ws,
                                      cpu_rows=rows, device="cpu")
        runs.append((keys.numpy(), hits.numpy(), plain.numpy(), int(ws.large_count.numpy()[0])))
    assert launched[::3] == [raster.rasterize_triangles_counting_kernel, raster.rasterize_triangles_kernel,
                             raster.rasterize_rows_counting_kernel, raster.rasterize_rows_kernel]
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)
    assert np.array_equal(runs[1][0], runs[1][2]) and (runs[1][0] != raster.EMPTY_KEY).mean() > 0.3
    assert runs[1][3] > (0 if large_pixels < 256 else -1) and (runs[1][3] > capacity) == (capacity == 2)


def test_load_kernels_loads_the_drawing_kernel_the_defaults_launch(device, rng, monkeypatch):
    """``load_kernels`` must load every module the defaults launch before a thread pool starts;
    on CUDA the default register cap puts the drawing kernel in a module of its own."""
    from anymatch_warp.kernels import load_kernels

    load_kernels(device)
    expected = raster.default_drawing_kernel(device)
    assert expected.module.execs  # compiled and loaded before any launch
    vertices, cells, size1 = _scene_of_uneven_triangles(rng, device)
    launched = []
    real_launch = wp.launch
    monkeypatch.setattr(wp, "launch",
                        lambda kernel, *a, **k: (launched.append(kernel), real_launch(kernel, *a, **k))[1])
    raster.rasterize_grid(vertices, cells, size1=size1, device=device)
    assert launched[0] is expected


@on_warp_lane_devices
def test_overflow_draws_no_triangle_twice_when_direct_pixels_exceed_large_pixels(device, rng):
    """A triangle too large for the pixel pass is queued even when its lane could draw it
    (direct_pixels > large_pixels), so when the queue overflows, the overflow launch,
    which draws every such triangle, draws none a second time: the hits stay the fill rule's."""
    vertices, cells, size1 = _scene_of_uneven_triangles(rng, device)
    ws = raster.make_raster_workspace(vertices.shape, large_capacity=1, device=device)
    hits = wp.zeros((3, *size1), dtype=wp.int32, device=device)
    raster.rasterize_grid(vertices, cells, size1=size1, direct_pixels=1 << 20, large_pixels=4, workspace=ws,
                          device=device, out_hits=hits)
    assert int(ws.large_count.numpy()[0]) > 1  # the queue overflowed
    _, _, ref_hits = ref.rasterize(ref.screen_of(vertices.numpy()), cells.numpy(), size1, 1e-3)
    np.testing.assert_array_equal(hits.numpy(), ref_hits)


@on_warp_lane_devices
@pytest.mark.parametrize("large_pixels, capacity, size",
                         [(1, 1 << 12, 24), (4, 10, 24), (256, 1 << 12, 24), (1, 1 << 15, 160)])
def test_large_triangle_pass_gives_identical_results(device, rng, large_pixels, capacity, size):
    """Queued triangles (drawn by many threads) and overflow (drawn by the overflow launch) give the
    same keys and hit counts as the one-thread-per-triangle pass, on a scene whose camera moves
    close to the surface so that some triangles cover many pixels. At 160², 2× magnified, more
    triangles are queued than the second launch has groups, so its groups stride over the queue."""
    h = w = size
    depth = smooth_depth(rng, 2, h, w, 1.0, 1.02)
    K = random_intrinsics(rng, 2, h, w, f=(0.9, 1.0), c=(0.5, 0.5))
    T = random_poses(rng, 2, angle=0.05, trans=0.0)
    T[:, 2, 3] = -0.92 if size < 100 else -0.5  # towards the surface: ~10× (boxes of 100+ pixels > RASTER_LANES) or 2×
    vertices = geometry.project_grid_vertices(depth, K.astype(np.float32), T.astype(np.float32), K.astype(np.float32),
                                              device=device)
    cells = geometry.cull_depth_edges(depth, device=device)
    plain_hits = wp.zeros((2, h, w), dtype=wp.int32, device=device)
    no_queue = raster.make_raster_workspace(vertices.shape, large_capacity=0, device=device)
    plain = raster.rasterize_grid(vertices, cells, size1=(h, w), workspace=no_queue, device=device, out_hits=plain_hits)
    ws = raster.make_raster_workspace(vertices.shape, large_capacity=capacity, device=device)
    split_hits = wp.zeros((2, h, w), dtype=wp.int32, device=device)
    split = raster.rasterize_grid(vertices, cells, size1=(h, w), direct_pixels=0, large_pixels=large_pixels,
                                  workspace=ws, device=device, out_hits=split_hits)
    np.testing.assert_array_equal(split.numpy(), plain.numpy())
    np.testing.assert_array_equal(split_hits.numpy(), plain_hits.numpy())
    queued = int(ws.large_count.numpy()[0])
    assert queued > 0 if large_pixels < 256 else True
    if large_pixels == 4:
        assert queued > capacity  # some triangles overflowed the queue and were drawn by their own thread
    assert (plain.numpy() != raster.EMPTY_KEY).mean() > 0.9
    if size > 100:
        assert raster.RASTER_GROUPS < queued <= capacity
        return
    s_np = vertices.numpy()
    assert np.ptp(s_np[0, :2, :2, 0]) > 8  # neighbouring vertices ≥ 8 px apart: boxes beyond the lane count
