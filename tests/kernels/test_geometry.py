"""Geometry kernels (kernels/geometry.py) against float64 numpy references on random inputs, and the
flat launches' 32-bit index limit (kernels/arrays.py)."""

import numpy as np
import pytest
import warp as wp

from anymatch_warp.errors import InvalidValueError, ShapeError
from anymatch_warp.kernels import geometry
from tests.kernels import mesh_reference as ref
from tests.kernels.scenes import random_intrinsics, random_poses, smooth_depth


def test_perturb_depth_matches_reference(device, rng):
    depth_rel = rng.uniform(0, 1, (3, 17, 23)).astype(np.float32)
    depth_rel[rng.random(depth_rel.shape) < 0.1] = 0
    alpha, beta = rng.uniform(0.5, 2, 3).astype(np.float32), rng.uniform(0, 0.3, 3).astype(np.float32)
    out = geometry.perturb_depth(depth_rel, alpha, beta, eps=1e-6, device=device).numpy()
    want = ref.perturb(depth_rel, alpha.astype(np.float64), beta.astype(np.float64), 1e-6)
    np.testing.assert_allclose(out, want, rtol=2e-6)
    assert np.all((out == 0) == (depth_rel == 0))


def test_perturb_depth_shares_one_map(device, rng):
    depth_rel = rng.uniform(0.01, 1, (9, 11)).astype(np.float32)
    alpha, beta = np.array([0.5, 2.0], np.float32), np.array([0.0, 0.3], np.float32)
    out = geometry.perturb_depth(depth_rel, alpha, beta, device=device).numpy()
    for k in range(2):
        np.testing.assert_allclose(out[k], ref.perturb(depth_rel[None], alpha[k : k + 1], beta[k : k + 1], 1e-6)[0],
                                   rtol=2e-6)


def test_unproject_transform_project_match_reference(device, rng):
    b, h, w = 4, 13, 19
    depth = rng.uniform(0.2, 5, (b, h, w)).astype(np.float32)
    K0, K1 = random_intrinsics(rng, b, h, w), random_intrinsics(rng, b, h, w)
    T = random_poses(rng, b)
    p0 = geometry.unproject_depth(depth, K0.astype(np.float32), device=device)
    np.testing.assert_allclose(p0.numpy(), ref.unproject(depth, K0), rtol=1e-5, atol=1e-6)
    p1 = geometry.transform_points(p0, T.astype(np.float32), device=device)
    want1 = ref.transform(ref.unproject(depth, K0), T)
    np.testing.assert_allclose(p1.numpy(), want1, rtol=1e-5, atol=1e-5)
    s = geometry.project_points(p1, K1.astype(np.float32), device=device).numpy()
    want = ref.project(want1, K1)
    np.testing.assert_allclose(s, want, rtol=1e-5, atol=1e-3)
    fused = geometry.project_grid_vertices(depth, K0.astype(np.float32), T.astype(np.float32), K1.astype(np.float32),
                                           device=device).numpy()
    np.testing.assert_array_equal(fused[..., :2], s[..., :2])  # the same (u, v) as the three launches
    np.testing.assert_allclose(fused[..., 2], 1 / want[..., 2], rtol=1e-5)
    np.testing.assert_array_equal(fused[..., 3], depth)


def test_grid_vertices_behind_the_camera_have_zero_inverse_depth(device):
    depth = np.array([[[1.0, 2.0, 0.5]]], np.float32)
    K = np.eye(3, dtype=np.float32)[None]
    T = np.eye(4, dtype=np.float32)[None]
    T[0, 2, 3] = -1.5  # camera 1 between the vertices' depths: z1 = -0.5, 0.5, -1
    v = geometry.project_grid_vertices(depth, K, T, K, device=device).numpy()[0, 0]
    np.testing.assert_array_equal(v[[0, 2]], [[0, 0, 0, 1], [0, 0, 0, 0.5]])
    np.testing.assert_allclose(v[1], [4, 0, 2, 2], rtol=1e-6)  # (2, 0, 0.5) in camera 1


def test_project_behind_camera_gives_finite_placeholder(device):
    p = np.array([[[[1.0, 2.0, -1.0], [0.0, 0.0, 0.0]]]], np.float32)
    K = np.eye(3, dtype=np.float32)[None]
    s = geometry.project_points(p, K, device=device).numpy()
    assert np.all(np.isfinite(s)) and s[0, 0, 0, 2] == -1 and s[0, 0, 1, 2] == 0


def test_cull_depth_edges_matches_reference(device, rng):
    depth = rng.uniform(1, 1.1, (2, 20, 30)).astype(np.float32)
    depth[:, :, 15:] *= 2  # a step: a depth edge down the middle
    depth[0, 5, 5] = 0
    out = geometry.cull_depth_edges(depth, rtol=0.05, device=device).numpy()
    np.testing.assert_array_equal(out, ref.cull(depth, 0.05))
    assert out[:, :, 14].sum() == 0 and out[0, 4:6, 4:6].sum() == 0


@pytest.mark.parametrize("cpu_rows", [True, False])
@pytest.mark.parametrize("per_view_depth", [False, True])
def test_grid_from_relative_depth_equals_the_three_launches(device, rng, per_view_depth, cpu_rows, monkeypatch):
    """The fused launch gives perturb → project → cull's results bit for bit, holes included; on
    the CPU by its row kernel (the default there) and by the per-vertex kernel CUDA launches."""
    b, h, w = 3, 13, 17
    depth_rel = smooth_depth(rng, b if per_view_depth else 1, h, w, 0.5, 0.6).astype(np.float32)
    depth_rel[:, 4:6, 5:8] = 0.0  # no value: culled cells, zero depth
    depth_rel[:, 9:, :] *= 0.5  # a depth step: culled cells along it
    alpha = rng.uniform(0.5, 2.0, b).astype(np.float32)
    beta = rng.uniform(0.0, 0.3, b).astype(np.float32)
    K0 = random_intrinsics(rng, b, h, w).astype(np.float32)
    K1 = random_intrinsics(rng, b, h, w).astype(np.float32)
    T = random_poses(rng, b).astype(np.float32)
    src = depth_rel if per_view_depth else depth_rel[0]
    depth0 = geometry.perturb_depth(src, alpha, beta, device=device)
    want = (geometry.project_grid_vertices(depth0, K0, T, K1, device=device),
            geometry.cull_depth_edges(depth0, rtol=0.1, device=device))
    launched = []
    real_launch = wp.launch
    monkeypatch.setattr(wp, "launch",
                        lambda kernel, *a, **k: (launched.append(kernel), real_launch(kernel, *a, **k))[1])
    got = geometry.grid_from_relative_depth(src, alpha, beta, K0, T, K1, rtol=0.1, device=device, cpu_rows=cpu_rows)
    rows = cpu_rows and wp.get_device(device).is_cpu
    kernel = geometry.grid_from_relative_depth_rows_kernel if rows else geometry.grid_from_relative_depth_kernel
    assert launched == [kernel]
    for g, e in zip(got, want):
        np.testing.assert_array_equal(g.numpy(), e.numpy())
    np.testing.assert_array_equal(got[0].numpy()[..., 3], depth0.numpy())
    cells = got[1].numpy()
    assert 0 < cells.mean() < 1
    with pytest.raises(ShapeError, match="K1"):
        geometry.grid_from_relative_depth(src, alpha, beta, K0, T, K1[:2], device=device)


def test_grid_from_depth_equals_the_two_launches(device, rng):
    """The fused launch gives project → cull's results bit for bit, holes and steps included."""
    b, h, w = 3, 14, 19
    depth = (1.0 + smooth_depth(rng, b, h, w, 0.5, 0.6)).astype(np.float32)
    depth[:, 3:6, 4:9] = 0.0  # no value
    depth[:, 10:, :] *= 2.0  # a depth step
    K0 = random_intrinsics(rng, b, h, w).astype(np.float32)
    K1 = random_intrinsics(rng, b, h, w).astype(np.float32)
    T = random_poses(rng, b).astype(np.float32)
    want = (geometry.project_grid_vertices(depth, K0, T, K1, device=device),
            geometry.cull_depth_edges(depth, rtol=0.05, device=device))
    got = geometry.grid_from_depth(depth, K0, T, K1, rtol=0.05, device=device)
    for g, e in zip(got, want):
        np.testing.assert_array_equal(g.numpy(), e.numpy())
    np.testing.assert_array_equal(got[1].numpy(), ref.cull(depth, 0.05))
    assert 0 < got[1].numpy().mean() < 1
    with pytest.raises(ShapeError, match="T_0to1"):
        geometry.grid_from_depth(depth, K0, T[:1], K1, device=device)
    with pytest.raises(InvalidValueError, match="rtol"):
        geometry.grid_from_depth(depth, K0, T, K1, rtol=0.0, device=device)


def test_launch_functions_reject_bad_shapes(device):
    with pytest.raises(ShapeError, match=r"^K: expected shape \(B\) with B=2"):
        geometry.unproject_depth(np.ones((2, 4, 4), np.float32), np.ones((3, 3, 3), np.float32), device=device)
    with pytest.raises(ShapeError, match=r"^depth: expected shape \(B, H, W\), got \(4, 4\)"):
        geometry.unproject_depth(np.ones((4, 4), np.float32), np.ones((1, 3, 3), np.float32), device=device)
    with pytest.raises(ShapeError, match=r"^K: expected trailing dimensions \(3, 3\)"):
        geometry.unproject_depth(np.ones((1, 4, 4), np.float32), np.ones((1, 4, 4), np.float32), device=device)
    with pytest.raises(ShapeError, match="^out: "):
        geometry.unproject_depth(np.ones((1, 4, 4), np.float32), np.eye(3, dtype=np.float32)[None], device=device,
                                 out=wp.empty((1, 4, 5), dtype=wp.vec3, device=device))


def test_flat_launches_reject_index_overflow():
    """Kernels launched flat unravel a 32-bit index: a grid of 2^31 elements or more is refused
    by name before anything is allocated or launched."""
    from anymatch_warp.kernels.arrays import flat_launch_size

    assert flat_launch_size("keys", (64, 512, 512)) == 64 * 512 * 512
    with pytest.raises(ShapeError, match="keys.*2\\^31"):
        flat_launch_size("keys", (2048, 1024, 1024))


@pytest.mark.parametrize("cpu_rows", [True, False])
def test_grid_from_relative_depth_writes_the_perturbed_depth(device, rng, cpu_rows):
    h, w, n = 9, 13, 3
    depth_rel = rng.uniform(0.1, 1.0, (h, w)).astype(np.float32)
    depth_rel[0, :3] = 0
    alpha, beta = rng.uniform(0.5, 2, n).astype(np.float32), rng.uniform(0, 0.3, n).astype(np.float32)
    K = np.stack([np.array([[0.7 * w, 0, w / 2 - 0.5], [0, 0.7 * w, h / 2 - 0.5], [0, 0, 1]])] * n).astype(np.float32)
    T = np.tile(np.eye(4, dtype=np.float32), (n, 1, 1))
    depth0 = wp.empty((n, h, w), dtype=wp.float32, device=device)
    vertices, _ = geometry.grid_from_relative_depth(depth_rel, alpha, beta, K, T, K, device=device, out_depth=depth0,
                                                    cpu_rows=cpu_rows)
    expected = geometry.perturb_depth(depth_rel, alpha, beta, device=device).numpy()
    assert np.array_equal(depth0.numpy(), expected) and np.array_equal(vertices.numpy()[..., 3], expected)
