"""The demo scenes (stages/demo.py): ``demo:N`` parsed, the rendered depth exactly the scene's planes."""

import numpy as np
import pytest

from anymatch_warp.errors import ConfigError
from anymatch_warp.stages.demo import demo_scene_geometry, parse_demo, render_demo_scene


def test_parse_demo():
    assert parse_demo("demo:3") == 3 and parse_demo("photos/") is None
    for bad in ("demo:", "demo:0", "demo:x"):
        with pytest.raises(ConfigError, match=f"^INPUT '{bad}': expected demo:N with N a positive integer"):
            parse_demo(bad)


def test_demo_scene_depth_is_exactly_the_planes():
    """Every pixel's lifted point (K⁻¹ · depth) lies on one of the scene's face planes."""
    size = 64
    scene = render_demo_scene(1, size, device="cpu")
    again = render_demo_scene(1, size, device="cpu")
    np.testing.assert_array_equal(scene.image, again.image)
    faces, f, R_cam = demo_scene_geometry(1)
    assert (scene.depth > 0).mean() > 0.99 and scene.image.shape == (size, size, 3)
    y, x = np.mgrid[:size, :size]
    m = scene.depth > 0
    rays = np.stack([x[m], y[m], np.ones(m.sum())], -1) @ np.linalg.inv(scene.K).T
    X_world = (rays * scene.depth[m, None].astype(np.float64)) @ R_cam.T  # X_world = R_cam · X_cam
    dist = np.full(len(X_world), np.inf)
    for centre, u, v, _ in faces:
        n = np.cross(u, v)
        n /= np.linalg.norm(n)
        dist = np.minimum(dist, np.abs((X_world - centre) @ n))
    assert np.max(dist) < 1e-3 * np.max(scene.depth)


@pytest.mark.parametrize("index", [0, 3])
def test_one_call_for_all_faces_equals_each_face_alone(index):
    """The padded batch of faces gives the bytes of rendering each face alone and compositing
    them in order (a nearer face replaces, a tie keeps the earlier one)."""
    from anymatch_warp.stages import demo
    from anymatch_warp.stages.views import intrinsics_from_focal, synthesize_view

    size = 48
    faces, f, R_cam = demo_scene_geometry(index)
    K = intrinsics_from_focal(f, size, size)
    T_cam = np.eye(4)
    T_cam[:3, :3] = R_cam.T
    image, depth = np.zeros((size, size, 3), np.uint8), np.full((size, size), np.inf, np.float32)
    shapes = set()
    for centre, u, v, name in faces:
        tex = demo._fit_texture(demo._texture(name), float(np.linalg.norm(u) / np.linalg.norm(v)))
        shapes.add(tex.shape)
        h, w = tex.shape[:2]
        d = float(np.linalg.norm(u))
        K_t = np.array([[w - 1.0, 0, (w - 1) / 2], [0, w - 1.0, (h - 1) / 2], [0, 0, 1]])
        r = synthesize_view(tex, np.full((h, w), d, np.float32), K_t, K, T_cam @ demo._face_pose(centre, u, v, d),
                            size1=(size, size), device="cpu")
        nearer = r.valid1 & (r.depth1 > 0) & (r.depth1 < depth)
        image[nearer], depth[nearer] = r.image1[nearer], r.depth1[nearer]
    depth[~np.isfinite(depth)] = 0.0
    assert len(shapes) > 2  # textures of several sizes: the padding is exercised
    scene = render_demo_scene(index, size, device="cpu")
    np.testing.assert_array_equal(scene.image, image)
    np.testing.assert_array_equal(scene.depth, depth)
