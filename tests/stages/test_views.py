"""The view transformation end to end: invariants that need no reference, and the API's contract."""

import cv2
import numpy as np
import pytest
import torch
import warp as wp
from skimage import data

from anymatch_warp import InvalidValueError, ShapeError, ViewRanges, sample_views, synthesize_view, synthesize_views
from anymatch_warp.kernels import geometry, raster
from anymatch_warp.stages.views import intrinsics_from_focal, rotation_from_angles
from tests.kernels import mesh_reference as ref


@pytest.fixture(scope="module")
def photo():
    return np.ascontiguousarray(data.astronaut()[::8, ::8])  # 64 × 64 RGB


def plane_depth(K, h, w, normal, dist):
    """z-depth of the plane n·X = dist seen through K."""
    y, x = np.mgrid[:h, :w].astype(np.float64)
    rays = np.stack([(x - K[0, 2]) / K[0, 0], (y - K[1, 2]) / K[1, 1], np.ones_like(x)], -1)
    return (dist / (rays @ np.asarray(normal, np.float64))).astype(np.float32)


def pose(angles=(0, 0, 0), t=(0, 0, 0)):
    T = np.eye(4)
    T[:3, :3] = rotation_from_angles(angles)
    T[:3, 3] = t
    return T


def test_identity_pose_reproduces_input(device, photo):
    h, w = photo.shape[:2]
    depth = np.random.default_rng(1).uniform(1.0, 1.02, (h, w)).astype(np.float32)
    K = intrinsics_from_focal(0.7, h, w)
    r = synthesize_view(photo, depth, K, K, np.eye(4), device=device)
    np.testing.assert_array_equal(r.image1, photo)
    np.testing.assert_array_equal(r.valid1, True)
    np.testing.assert_allclose(r.depth1, depth, rtol=1e-6)
    y, x = np.mgrid[:h, :w]
    np.testing.assert_allclose(r.corr1to0, np.stack([x, y], -1), atol=1e-4)
    np.testing.assert_allclose(r.corr0to1, np.stack([x, y], -1), atol=1e-4)
    assert r.visible0.all() and r.overlap0 == 1.0 and r.overlap1 == 1.0


def test_fronto_parallel_plane_shifts_by_analytic_amount(device, photo):
    h, w = photo.shape[:2]
    K = intrinsics_from_focal(0.8, h, w)
    z, tx, ty = 2.0, 0.15, -0.05
    r = synthesize_view(photo, np.full((h, w), z, np.float32), K, K, pose(t=(tx, ty, 0)), device=device)
    dx, dy = K[0, 0] * tx / z, K[1, 1] * ty / z  # X1 = X0 + t: a point moves by f·t/z pixels
    y, x = np.mgrid[:h, :w]
    inside = (x - dx >= 0) & (x - dx <= w - 1) & (y - dy >= 0) & (y - dy <= h - 1)
    strict = (x - dx > 0.01) & (x - dx < w - 1.01) & (y - dy > 0.01) & (y - dy < h - 1.01)
    assert r.valid1[strict].all() and not r.valid1[~inside].any()
    np.testing.assert_allclose(r.corr1to0[r.valid1], np.stack([x - dx, y - dy], -1)[r.valid1], atol=1e-4)
    np.testing.assert_allclose(r.depth1[r.valid1], z, rtol=1e-6)
    np.testing.assert_allclose(r.corr0to1[..., 0], x + dx, atol=1e-4)


@pytest.fixture(scope="module")
def paper_views():
    img = np.ascontiguousarray(data.astronaut()[::4, ::4])  # 128 × 128
    h, w = img.shape[:2]
    y, x = np.mgrid[:h, :w] / w
    depth_rel = (0.6 + 0.25 * np.sin(4 * x) * np.cos(3 * y)).astype(np.float32)
    return img, depth_rel, sample_views(img, depth_rel, 6, rng=np.random.default_rng(7), device="cpu")


def test_paper_views_satisfy_epipolar_geometry(paper_views):
    _, _, s = paper_views
    h, w = s.depth0.shape[1:]
    y, x = np.mgrid[:h, :w]
    for k in range(6):
        v = s.views.view(k)
        if v.valid1.sum() < 200:
            continue
        x1 = np.stack([x, y], -1)[v.valid1].astype(np.float64)
        x0 = v.corr1to0[v.valid1].astype(np.float64)
        d = ref.sampson_distance(x0, x1, ref.fundamental(s.K0[k], s.K1[k], s.T_0to1[k]))
        assert d.max() < 1e-3, (k, d.max())
        E, _ = cv2.findEssentialMat(x0, x1, s.K0[k], method=cv2.RANSAC, prob=0.99999, threshold=0.01)
        _, R, t, _ = cv2.recoverPose(E[:3], x0, x1, s.K0[k])
        R_gt, t_gt = s.T_0to1[k, :3, :3], s.T_0to1[k, :3, 3]
        r_err = np.degrees(np.arccos(np.clip((np.trace(R.T @ R_gt) - 1) / 2, -1, 1)))
        t_err = np.degrees(np.arccos(np.clip(t.ravel() @ t_gt / np.linalg.norm(t_gt), -1, 1)))
        assert r_err < 0.05 and t_err < 0.5, (k, r_err, t_err)


def test_paper_views_ground_truth_reprojects_exactly(paper_views):
    """depth1 at a view-1 pixel, lifted through K1 and T_1to0 and projected through K0, lands on
    corr1to0: the view-1 ground truth is one surface point seen from both cameras."""
    _, _, s = paper_views
    h, w = s.depth0.shape[1:]
    y, x = np.mgrid[:h, :w]
    for k in range(6):
        v = s.views.view(k)
        m = v.valid1
        p1 = np.stack([x[m], y[m], np.ones(m.sum())], -1).astype(np.float64)
        X1 = (p1 @ np.linalg.inv(s.K1[k]).T) * v.depth1[m, None]
        R, t = s.T_0to1[k, :3, :3], s.T_0to1[k, :3, 3]
        q = (X1 - t) @ R @ s.K0[k].T
        np.testing.assert_allclose(q[:, :2] / q[:, 2:], v.corr1to0[m], atol=2e-3)
        # visible0: the nearest view-1 pixel maps back to (about) the same source pixel
        p = v.corr0to1[v.visible0]
        if len(p) == 0:
            continue
        assert np.all((p > -0.5) & (p < w - 0.5))
        back = v.corr1to0[np.rint(p[:, 1]).astype(int), np.rint(p[:, 0]).astype(int)]
        assert np.median(np.abs(back - np.stack([x, y], -1)[v.visible0])) < 0.5
        assert abs(v.overlap0 - v.visible0.sum() / (s.depth0[k] > 0).sum()) < 1e-12


def test_tilted_plane_is_covered_once_without_cracks(device):
    h, w = 48, 64
    K0 = intrinsics_from_focal(0.7, h, w)
    n = rotation_from_angles((15, -20, 0)) @ np.array([0, 0, 1.0])
    depth = plane_depth(K0, h, w, n, 2.0)
    K1 = K0.copy()
    K1[0, 0] *= 1.6  # zoom in, so the whole target view is inside the plane's image
    K1[1, 1] *= 1.6
    T = pose((1.0, -1.5, 2.0), (0.02, -0.01, 0.03))
    s32 = lambda a: a[None].astype(np.float32)  # noqa: E731
    vertices = geometry.project_grid_vertices(s32(depth), s32(K0), s32(T), s32(K1), device=device)
    cells = geometry.cull_depth_edges(s32(depth), device=device)
    assert cells.numpy().all()
    hits = wp.zeros((1, h, w), dtype=wp.int32, device=device)
    raster.rasterize_grid(vertices, cells, size1=(h, w), device=device, out_hits=hits)
    np.testing.assert_array_equal(hits.numpy(), 1)


def test_occluder_hides_wall_and_leaves_holes(device):
    h, w = 40, 60
    K = intrinsics_from_focal(0.8, h, w)
    depth = np.full((h, w), 4.0, np.float32)
    depth[12:28, 22:38] = 2.0  # a box in front of a wall
    image = np.zeros((h, w, 3), np.uint8)
    image[..., 0] = 200
    image[12:28, 22:38] = (0, 0, 255)
    r = synthesize_view(image, depth, K, K, pose(t=(-0.3, 0, 0)), device=device)
    # the box moves by f·t/z = 48·0.3/2 = 7.2 px left, the wall only 3.6 px: the box's right edge
    # goes from x = 37 to 29.8 and the wall beside it from 38 to 34.4, a hole in between
    assert not r.valid1[13:27, 30:35].any()
    assert r.valid1[13:27, 35:56].all() and r.valid1[13:27, :30].all()  # x ≥ 56: the wall's own border moved in
    box = r.valid1 & (r.image1[..., 2] == 255)
    np.testing.assert_allclose(r.depth1[box], 2.0, rtol=1e-5)
    wall = r.valid1 & (r.image1[..., 0] == 200)
    np.testing.assert_allclose(r.depth1[wall], 4.0, rtol=1e-5)
    # wall pixels x = 19..21 land at 15.4..17.4, under the box (14.8..29.8) in view 1: hidden
    assert not r.visible0[13:27, 19:22].any() and r.visible0[13:27, 16:18].all()
    assert r.visible0[14:26, 26:34].all()
    # no stretched triangle joins box and wall: no pixel of view 1 has a depth between them
    assert not np.any((r.depth1 > 2.01) & (r.depth1 < 3.99))


def test_target_size_and_intrinsics_may_differ(device, photo):
    h, w = photo.shape[:2]
    K0 = intrinsics_from_focal(0.7, h, w)
    K1 = intrinsics_from_focal(1.1, 30, 50)
    depth = np.full((h, w), 3.0, np.float32)
    r = synthesize_view(photo, depth, K0, K1, np.eye(4), size1=(30, 50), device=device)
    assert r.image1.shape == (30, 50, 3) and r.valid1.all()
    y, x = np.mgrid[:30, :50]
    want = np.stack([(x - K1[0, 2]) / K1[0, 0] * K0[0, 0] + K0[0, 2],
                     (y - K1[1, 2]) / K1[1, 1] * K0[1, 1] + K0[1, 2]], -1)
    np.testing.assert_allclose(r.corr1to0, want, atol=1e-4)


def test_bit_identical_across_runs_and_batch_sizes(paper_views):
    img, depth_rel, s = paper_views
    again = sample_views(img, depth_rel, 6, rng=np.random.default_rng(7), device="cpu")
    rng = np.random.default_rng(7)
    singles = [sample_views(img, depth_rel, 1, rng=rng, device="cpu") for _ in range(6)]
    for name in ("image1", "valid1", "depth1", "corr1to0", "corr0to1", "visible0"):
        a = getattr(s.views, name)
        np.testing.assert_array_equal(a, getattr(again.views, name))
        np.testing.assert_array_equal(a, np.concatenate([getattr(v.views, name) for v in singles]))
    np.testing.assert_array_equal(s.depth0, np.concatenate([v.depth0 for v in singles]))
    np.testing.assert_array_equal(s.T_0to1, np.concatenate([v.T_0to1 for v in singles]))



def test_sample_views_batch_gives_each_image_its_own_views(paper_views):
    """Views of several images in one renderer call equal each image's sample_views, torch too."""
    from anymatch_warp.stages.views import draw_views, sample_views_batch

    img, depth_rel, s = paper_views
    images = np.stack([img, img[::-1].copy(), img[:, ::-1].copy()])
    depths = np.stack([depth_rel, depth_rel[::-1] * np.float32(0.8), depth_rel.T.copy()])
    alone = [sample_views(im, d, n, rng=np.random.default_rng(k), device="cpu")
             for k, (im, d, n) in enumerate(zip(images, depths, (2, 3, 1)))]
    draws = [draw_views(np.random.default_rng(k), n, 128, 128) for k, n in enumerate((2, 3, 1))]
    for batch in (sample_views_batch(images, depths, draws, device="cpu"),
                  sample_views_batch(torch.from_numpy(images), torch.from_numpy(depths), draws, device="cpu")):
        for name in ("image1", "valid1", "depth1", "corr1to0", "corr0to1", "visible0", "overlap0", "overlap1"):
            got = np.asarray(getattr(batch.views, name))
            np.testing.assert_array_equal(got, np.concatenate([np.asarray(getattr(a.views, name)) for a in alone]))
        np.testing.assert_array_equal(np.asarray(batch.depth0), np.concatenate([a.depth0 for a in alone]))
        np.testing.assert_array_equal(batch.T_0to1, np.concatenate([a.T_0to1 for a in alone]))
        assert batch.params == [p for a in alone for p in a.params]
    with pytest.raises(ShapeError, match="depth_rels"):
        sample_views_batch(images, depths[:2], draws, device="cpu")

def test_sample_views_draws_in_the_paper_ranges(paper_views):
    _, depth_rel, s = paper_views
    r = ViewRanges()
    for p, T, K in zip(s.params, s.T_0to1, s.K0):
        assert r.f[0] <= p.f <= r.f[1] and r.alpha[0] <= p.alpha <= r.alpha[1] and r.beta[0] <= p.beta <= r.beta[1]
        assert all(abs(a) <= 7.5 for a in p.rotation_deg) and abs(p.t[0]) <= 0.3 and abs(p.t[2]) <= 0.5
        np.testing.assert_allclose(T[:3, 3], p.t)
        assert K[0, 0] == p.f * depth_rel.shape[1] and K[0, 2] == depth_rel.shape[1] / 2 - 0.5
    np.testing.assert_allclose(s.depth0[0],
                               ref.perturb(depth_rel[None], np.array([s.params[0].alpha]), np.array([s.params[0].beta]),
                                           1e-6)[0], rtol=1e-5)


def test_torch_inputs_give_torch_outputs(photo):
    h, w = photo.shape[:2]
    depth = np.full((1, h, w), 2.0, np.float32)
    K = intrinsics_from_focal(0.7, h, w)
    T = pose((2, 1, 0), (0.05, 0, 0.1))
    a = synthesize_views(photo, depth, K, K, T, device="cpu")
    b = synthesize_views(torch.from_numpy(photo), torch.from_numpy(depth), torch.from_numpy(K), K, T, device="cpu")
    assert isinstance(b.image1, torch.Tensor) and b.valid1.dtype == torch.bool
    np.testing.assert_array_equal(b.image1.numpy(), a.image1)
    np.testing.assert_array_equal(b.corr1to0.numpy(), a.corr1to0)
    np.testing.assert_allclose(b.overlap0.numpy(), a.overlap0)


@pytest.mark.parametrize(
    "change, error, match",
    [
        (dict(depth=np.full((8, 8), np.nan, np.float32)), InvalidValueError, "depth0: must be finite"),
        (dict(depth=-np.ones((8, 8), np.float32)), InvalidValueError, "depth0"),
        (dict(depth=np.ones((8, 8, 2), np.float32)), ShapeError, "depth"),
        (dict(image=np.zeros((8, 9, 3), np.uint8)), ShapeError, "image"),
        (dict(K0=np.eye(4)), ShapeError, "K0"),
        (dict(K1=np.diag([1.0, -1.0, 1.0])), InvalidValueError, "K1: focal"),
        (dict(K0=np.array([[5.0, 1, 3], [0, 5, 3], [0, 0, 1]])), InvalidValueError, "K0: must be a zero-skew"),
        (dict(T=np.diag([2.0, 1, 1, 1])), InvalidValueError, "T_0to1: is not rigid"),
        (dict(T=np.diag([-1.0, 1, 1, 1])), InvalidValueError, "T_0to1: is not rigid"),
        (dict(T=np.eye(3)), ShapeError, "T_0to1"),
    ],
)
def test_bad_input_raises_one_clear_error(change, error, match):
    args = dict(image=np.zeros((8, 8, 3), np.uint8), depth=np.ones((8, 8), np.float32), K0=np.diag([5.0, 5, 1]),
                K1=np.diag([5.0, 5, 1]), T=np.eye(4))
    args.update(change)
    with pytest.raises(error, match=match):
        synthesize_view(args["image"], args["depth"], args["K0"], args["K1"], args["T"], device="cpu")


def test_sample_views_rejects_unnormalised_depth(photo):
    with pytest.raises(InvalidValueError, match="depth_rel"):
        sample_views(photo, np.full(photo.shape[:2], 3.0, np.float32), 2, rng=np.random.default_rng(0), device="cpu")


def test_renderer_fuses_the_perturbation_bit_for_bit(device, rng):
    """ViewRenderer.sample (eq. 1 fused into the mesh launch) = perturb_depth, then synthesize."""
    from anymatch_warp.stages.views import ViewRenderer

    h, w, n = 37, 45, 5
    y, x = np.mgrid[:h, :w] / w
    depth_rel = (0.5 + 0.3 * np.sin(5 * x) * np.cos(4 * y) + 0.1 * rng.random((h, w))).astype(np.float32)
    depth_rel[:4, :6] = 0
    image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    alpha, beta = rng.uniform(0.5, 2, n).astype(np.float32), rng.uniform(0, 0.3, n).astype(np.float32)
    K = np.stack([intrinsics_from_focal(f, h, w) for f in rng.uniform(0.58, 0.88, n)])
    T = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        T[k, :3, :3] = rotation_from_angles(rng.uniform(-7.5, 7.5, 3))
        T[k, :3, 3] = rng.uniform(-0.3, 0.3, 3)
    renderer = ViewRenderer(device)
    depth0, fused = renderer.sample(image, depth_rel, alpha, beta, K, T)
    assert np.array_equal(depth0, geometry.perturb_depth(depth_rel, alpha, beta, device=device).numpy())
    plain = ViewRenderer(device).synthesize(image, depth0, K, K, T)
    for name in ("image1", "valid1", "depth1", "corr1to0", "corr0to1", "visible0", "overlap0", "overlap1"):
        a, b = getattr(plain, name), getattr(fused, name)
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), name
    assert fused.valid1.dtype == np.bool_ and fused.image1.dtype == np.uint8


def test_renderer_without_the_view0_pass_gives_view1_alike(device, rng):
    """``view0_maps=False`` (a reader that needs view 1's maps alone): the same bits of image1,
    valid1, depth1, corr1to0 (and the perturbed depth) as the full call, None for the view-0
    pass's corr0to1, visible0 and overlaps; ``out``'s view-0 arrays are left as they are.
    ``overlaps=False``: every map, no overlaps."""
    from anymatch_warp.stages.views import ViewRenderer

    h, w, n = 29, 33, 3
    depth_rel = rng.uniform(0.3, 1.0, (h, w)).astype(np.float32)
    image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    alpha, beta = np.full(n, 1.2, np.float32), np.full(n, 0.1, np.float32)
    K = np.stack([intrinsics_from_focal(0.7, h, w)] * n)
    T = np.stack([pose((1, -2, 0.5 * k), (0.05 * k, 0, 0.1)) for k in range(n)])
    renderer = ViewRenderer(device)
    depth0, full = renderer.sample(image, depth_rel, alpha, beta, K, T)
    depth0_part, part = renderer.sample(image, depth_rel, alpha, beta, K, T, view0_maps=False)
    plain = renderer.synthesize(image, depth0, K, K, T, view0_maps=False)
    assert np.array_equal(depth0_part, depth0)
    for views in (part, plain):
        for name in ("image1", "valid1", "depth1", "corr1to0"):
            a, b = getattr(full, name), getattr(views, name)
            assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), name
        assert views.corr0to1 is views.visible0 is views.overlap0 is views.overlap1 is None
    one = part.view(1)
    assert np.array_equal(one.depth1, full.depth1[1]) and one.visible0 is None and one.overlap0 is None
    _, counted = renderer.sample(image, depth_rel, alpha, beta, K, T, overlaps=False)
    for name in ("image1", "valid1", "depth1", "corr1to0", "corr0to1", "visible0"):
        assert np.array_equal(getattr(full, name), getattr(counted, name), equal_nan=True), name
    assert counted.overlap0 is counted.overlap1 is None
    kept = full.visible0.copy()
    full.visible0[...] = ~kept
    got = renderer.synthesize(image, depth0, K, K, T, out=full, view0_maps=False)
    assert got is full and np.array_equal(full.visible0, ~kept)


def test_renderer_reuses_its_buffers_across_shapes(device, rng):
    """One renderer over calls of other shapes gives what a fresh renderer gives, and its outputs
    are the caller's (a later call does not overwrite an earlier result)."""
    from anymatch_warp.stages.views import ViewRenderer

    def inputs(h, w, n):
        depth = rng.uniform(1.0, 2.0, (n, h, w)).astype(np.float32)
        image = rng.random((h, w, 3)).astype(np.float32)
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, 0, 3] = rng.uniform(-0.1, 0.1, n)
        return image, depth, intrinsics_from_focal(0.7, h, w), T

    renderer = ViewRenderer(device)
    a_in, b_in = inputs(20, 24, 3), inputs(31, 17, 2)
    a = renderer.synthesize(*a_in[:2], a_in[2], a_in[2], a_in[3])
    kept = a.image1.copy()
    b = renderer.synthesize(*b_in[:2], b_in[2], b_in[2], b_in[3], size1=(12, 40))
    a_again = renderer.synthesize(*a_in[:2], a_in[2], a_in[2], a_in[3])
    fresh = ViewRenderer(device).synthesize(*b_in[:2], b_in[2], b_in[2], b_in[3], size1=(12, 40))
    assert np.array_equal(a.image1, kept) and np.array_equal(a_again.image1, kept)
    assert b.image1.shape == (2, 12, 40, 3)
    assert np.array_equal(b.corr1to0, fresh.corr1to0, equal_nan=True) and np.array_equal(b.valid1, fresh.valid1)


def test_renderer_torch_outputs_stay_on_the_device(device, rng):
    from anymatch_warp.stages.views import ViewRenderer

    h, w, n = 24, 30, 3
    tdev = wp.device_to_torch(device)
    depth = torch.as_tensor(rng.uniform(1.0, 2.0, (n, h, w)).astype(np.float32), device=tdev)
    image = torch.as_tensor(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), device=tdev)
    K = intrinsics_from_focal(0.7, h, w)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = 0.05
    r = ViewRenderer(device).synthesize(image, depth, K, K, T)
    ref = ViewRenderer(device).synthesize(image.cpu().numpy(), depth.cpu().numpy(), K, K, T)
    for name in ("image1", "valid1", "depth1", "corr1to0", "corr0to1", "visible0"):
        t = getattr(r, name)
        assert isinstance(t, torch.Tensor) and t.device == torch.device(tdev), name
        assert np.array_equal(t.cpu().numpy(), getattr(ref, name), equal_nan=True), name
    assert r.valid1.dtype == torch.bool and r.image1.dtype == torch.uint8
    for name in ("overlap0", "overlap1"):  # the overlaps too, bit for bit
        assert np.array_equal(getattr(r, name).cpu().numpy(), getattr(ref, name)), name


def test_many_views_are_drawn_as_successive_single_draws():
    """sample_views draws all views at once; the rows, the matrices and the generator's state
    after are those of n single draws, bit for bit (the render job's datasets depend on it)."""
    from anymatch_warp.stages.views import draw_view_params, draw_views_params, rotations_from_angles

    for ranges, n in ((ViewRanges(), 1), (ViewRanges().scaled(1.5), 64), (ViewRanges(f=(0.3, 1.2)), 7)):
        one, many = np.random.default_rng(n), np.random.default_rng(n)
        singles = [draw_view_params(one, ranges) for _ in range(n)]
        rows = draw_views_params(many, n, ranges)
        assert one.random() == many.random()
        assert rows.tolist() == [[p.f, p.alpha, p.beta, *p.rotation_deg, *p.t] for p in singles]
        R = rotations_from_angles(rows[:, 3:6])
        assert all(np.array_equal(R[k], rotation_from_angles(p.rotation_deg)) for k, p in enumerate(singles))
    angles = np.random.default_rng(1).uniform(-180, 180, (2000, 3))
    R = rotations_from_angles(angles)
    assert all(np.array_equal(R[k], rotation_from_angles(a)) for k, a in enumerate(angles))


def test_sample_views_matrices_are_the_single_view_functions(photo):
    h, w = photo.shape[:2]
    depth_rel = np.full((h, w), 0.5, np.float32)
    s = sample_views(photo, depth_rel, 5, rng=np.random.default_rng(3), device="cpu")
    for p, K, T in zip(s.params, s.K0, s.T_0to1):
        assert np.array_equal(K, intrinsics_from_focal(p.f, h, w))
        assert np.array_equal(T, pose(p.rotation_deg, p.t))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, -1.0])
def test_torch_depth_values_are_checked_on_the_device(photo, bad):
    h, w = photo.shape[:2]
    depth = torch.full((2, h, w), 2.0)
    depth[1, 3, 4] = bad
    K = intrinsics_from_focal(0.7, h, w)
    with pytest.raises(InvalidValueError, match="^depth0: must be finite"):
        synthesize_views(torch.from_numpy(photo), depth, K, K, np.eye(4), device="cpu")
    rel = torch.full((h, w), 0.5)
    rel[2, 2] = bad if bad != np.inf else 1.5  # above 1: not normalised
    with pytest.raises(InvalidValueError, match="^depth_rel: relative depth must be normalised"):
        sample_views(torch.from_numpy(photo), rel, 2, rng=np.random.default_rng(0), device="cpu")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, -1.0, -1e30, 1e30])
def test_renderer_bears_bad_torch_depth_and_checks_it_after_its_launches(device, rng, bad):
    """A torch depth's values are read after every launch is queued: the kernels must bear any
    depth (no crash, no hang, bounded work) and leave the renderer as it was; the call still
    raises the one-line error, and the next call with good depth gives what a fresh renderer
    gives, bit for bit."""
    import dataclasses

    from anymatch_warp.stages.views import ViewRenderer

    h, w, n = 24, 31, 3
    tdev = wp.device_to_torch(device)
    image = torch.as_tensor(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), device=tdev)
    good_rel = torch.as_tensor(rng.uniform(0.3, 1.0, (h, w)).astype(np.float32), device=tdev)
    alpha, beta = np.full(n, 1.0, np.float32), np.full(n, 0.1, np.float32)
    K = np.stack([intrinsics_from_focal(0.7, h, w)] * n)
    T = np.stack([pose((1, -2, 0.5 * k), (0.05 * k, 0, 0.1)) for k in range(n)])
    good_depth0, expected = ViewRenderer(device).sample(image, good_rel, alpha, beta, K, T)
    # the whole map bad, and bad values scattered in a good map (triangles with one bad corner)
    all_bad = torch.full((n, h, w), bad, device=tdev)
    some_bad = good_depth0.clone()
    some_bad[:, ::3, ::2] = bad
    renderer = ViewRenderer(device)
    for depth in (all_bad, some_bad):
        if bad == 1e30:  # a valid z-depth, far away
            renderer.synthesize(image, depth, K, K, T)
        else:
            with pytest.raises(InvalidValueError, match="^depth0: must be finite and ≥ 0"):
                renderer.synthesize(image, depth, K, K, T)
        with pytest.raises(InvalidValueError, match="^depth_rel: relative depth must be normalised"):
            renderer.sample(image, depth[0], alpha, beta, K, T)
    _, got = renderer.sample(image, good_rel, alpha, beta, K, T)
    for f in dataclasses.fields(expected):
        a, b = getattr(got, f.name).cpu().numpy(), getattr(expected, f.name).cpu().numpy()
        assert np.array_equal(a, b, equal_nan=True), f.name


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_renderer_writes_into_given_outputs(device, rng, kind):
    """``out``/``out_depth0``: the same results as fresh outputs, in the given arrays; arrays of
    another shape or kind are refused with the field's name."""
    import dataclasses

    from anymatch_warp.stages.views import ViewRenderer

    h, w, n = 21, 26, 3
    tdev = wp.device_to_torch(device)
    depth_rel = rng.uniform(0.3, 1.0, (h, w)).astype(np.float32)
    image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    if kind == "torch":
        depth_rel, image = torch.as_tensor(depth_rel, device=tdev), torch.as_tensor(image, device=tdev)
    alpha, beta = np.full(n, 1.0, np.float32), np.full(n, 0.1, np.float32)
    K = np.stack([intrinsics_from_focal(0.7, h, w)] * n)
    T = np.stack([pose((1, -2, 0.5 * k), (0.05 * k, 0, 0.1)) for k in range(n)])
    renderer = ViewRenderer(device)
    depth0, views = renderer.sample(image, depth_rel, alpha, beta, K, T)
    expected = {f.name: getattr(views, f.name) for f in dataclasses.fields(views)}
    expected = {k: v.cpu().numpy() if kind == "torch" else v.copy() for k, v in expected.items()}
    expected_depth0 = depth0.cpu().numpy() if kind == "torch" else depth0.copy()
    for field in expected:  # scribble over the outputs, so the next call must write every value
        getattr(views, field)[...] = 7
    depth0[...] = 7
    got_depth0, got = renderer.sample(image, depth_rel, alpha, beta, K, T, out=views, out_depth0=depth0)
    assert got is views and got_depth0 is depth0
    for field, value in expected.items():
        host = getattr(views, field).cpu().numpy() if kind == "torch" else getattr(views, field)
        assert np.array_equal(host, value, equal_nan=True), field
    assert np.array_equal(depth0.cpu().numpy() if kind == "torch" else depth0, expected_depth0)
    again = renderer.synthesize(image, depth0, K, K, T, out=views)
    assert again is views and np.array_equal(np.asarray(views.corr1to0.cpu() if kind == "torch" else views.corr1to0),
                                              expected["corr1to0"], equal_nan=True)
    wrong = dataclasses.replace(views, depth1=views.depth1[:, 1:])
    with pytest.raises(ShapeError, match="^out.depth1"):
        renderer.synthesize(image, depth0, K, K, T, out=wrong)
