"""The embedded ``demo:N`` INPUT: N procedural scenes with exact depth, needing no files or weights.

Scene k (the same whatever N, size or run seed: it is drawn from ``default_rng([DEMO_SEED, k])``)
is a room seen from a random camera: a back wall, a floor and one to three boxes standing on it,
every face textured with one of scikit-image's bundled sample photographs. Each textured face
is a planar grid mesh rendered into the scene camera by the project's own rasteriser, all faces
of a scene in one :func:`~anymatch_warp.stages.views.synthesize_views` call: the photo is a "texture view" of a
fronto-parallel plane at depth d with intrinsics K_t, and a rigid pose carries that plane onto
the face. The faces are composited by their rendered z-depth (nearest wins), so the scene's depth
is the exact z-depth of the planes, and every pixel has a surface (the wall fills the background).

Camera: OpenCV axes, eye 1 unit above the floor (the floor is the plane y = +1), focal length
f·S with f ~ U(0.6, 0.9), small random pitch/yaw/roll; the back wall 3.5–4.5 ahead.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from anymatch_warp.errors import ConfigError
from anymatch_warp.stages.views import intrinsics_from_focal, rotation_from_angles, synthesize_views

DEMO_PREFIX = "demo:"
DEMO_SEED = 20240611  # fixes the scenes; not the run seed, so demo:N scenes never change
_TEXTURES = ("astronaut", "coffee", "chelsea", "rocket", "brick", "grass", "gravel", "camera", "immunohistochemistry",
             "cat")
_TEXTURE_SIDE = 384  # texels along a texture's longer side: plenty for 512² views, cheap to rasterise


@dataclass
class DemoScene:
    """One demo scene.

    key: ``"demo/scene-KKK"``; image: (S, S, 3) uint8 RGB; depth: (S, S) float32 exact z-depth
    (scene units, floor 1 below the eye), no zeros; K: (3, 3) float64 intrinsics in pixels.
    """

    key: str
    image: np.ndarray
    depth: np.ndarray
    K: np.ndarray


def parse_demo(spec: str) -> int | None:
    """``"demo:N"`` → N (ConfigError for a bad N); any other string → None."""
    if not spec.startswith(DEMO_PREFIX):
        return None
    text = spec[len(DEMO_PREFIX):]
    if not text.isdigit() or int(text) < 1:
        raise ConfigError(f"INPUT {spec!r}: expected demo:N with N a positive integer")
    return int(text)


def demo_keys(n: int) -> list[str]:
    """The sample keys of ``demo:n``."""
    return [f"demo/scene-{k:03d}" for k in range(n)]


_texture_cache: dict[str, np.ndarray] = {}


def _texture(name: str) -> np.ndarray:
    """A scikit-image sample photo as (h, w, 3) uint8 RGB, longer side ``_TEXTURE_SIDE``."""
    if name not in _texture_cache:
        import cv2
        import skimage.data

        a = np.asarray(getattr(skimage.data, name)())
        if a.ndim == 2:
            a = np.repeat(a[..., None], 3, axis=2)
        a = a[..., :3].astype(np.uint8)
        s = _TEXTURE_SIDE / max(a.shape[:2])
        a = cv2.resize(a, (max(2, round(a.shape[1] * s)), max(2, round(a.shape[0] * s))), interpolation=cv2.INTER_AREA)
        _texture_cache[name] = np.ascontiguousarray(a)
    return _texture_cache[name]


def _fit_texture(tex: np.ndarray, aspect: float) -> np.ndarray:
    """Centre-crop (or tile) ``tex`` to width/height = ``aspect``."""
    h, w = tex.shape[:2]
    if w / h > aspect:
        nw = max(2, round(h * aspect))
        return tex[:, (w - nw) // 2 : (w - nw) // 2 + nw]
    nh = max(2, round(w / aspect))
    if nh > h:  # a long strip (floor): repeat the photo, mirrored, to keep the texel density
        reps = int(np.ceil(nh / h))
        tex = np.concatenate([tex if i % 2 == 0 else tex[::-1] for i in range(reps)], axis=0)
        return tex[:nh]
    return tex[(h - nh) // 2 : (h - nh) // 2 + nh]


def _face_pose(centre: np.ndarray, u: np.ndarray, v: np.ndarray, depth: float) -> np.ndarray:
    """T (4, 4) carrying the texture plane z = ``depth`` (texture x along u, y along v, centred)
    onto the face centred at ``centre`` in the scene camera."""
    u_hat, v_hat = u / np.linalg.norm(u), v / np.linalg.norm(v)
    R = np.stack([u_hat, v_hat, np.cross(u_hat, v_hat)], axis=1)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = centre - R @ np.array([0.0, 0.0, depth])
    return T


def _scene_faces(rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, str]]:
    """Faces (centre, u edge, v edge, texture name) in the world frame (camera at the origin
    before its random rotation; x right, y down, floor at y = 1)."""
    names = list(rng.permutation(_TEXTURES))
    wall_z = float(rng.uniform(3.5, 4.5))  # a shallow room: the paper's ranges move the camera far in depth units
    faces = [
        # wall, top at y = -11
        (np.array([0.0, 1.0 - 6.0, wall_z]), np.array([16.0, 0, 0]), np.array([0, 12.0, 0]), names[0]),
        # floor
        (np.array([0.0, 1.0, (0.3 + wall_z) / 2]), np.array([16.0, 0, 0]), np.array([0, 0, -(wall_z - 0.3)]), names[1]),
    ]
    for b in range(int(rng.integers(1, 4))):
        size = rng.uniform(0.4, 0.9, size=3)  # width (x), height (y), depth (z)
        cx, cz = rng.uniform(-1.2, 1.2), rng.uniform(2.0, wall_z - 0.8)
        yaw = np.deg2rad(rng.uniform(-40, 40))
        ax = np.array([np.cos(yaw), 0, -np.sin(yaw)])  # box x axis after the yaw about y
        az = np.array([np.sin(yaw), 0, np.cos(yaw)])
        down = np.array([0.0, 1.0, 0.0])
        centre = np.array([cx, 1.0 - size[1] / 2, cz])
        hx, hy, hz = ax * size[0] / 2, down * size[1] / 2, az * size[2] / 2
        tex = names[2 + b % (len(names) - 2)]
        faces += [
            (centre - hz, ax * size[0], down * size[1], tex),  # front
            (centre + hz, -ax * size[0], down * size[1], tex),  # back
            (centre - hx, -az * size[2], down * size[1], tex),  # left
            (centre + hx, az * size[2], down * size[1], tex),  # right
            (centre - hy, ax * size[0], az * size[2], tex),  # top
        ]
    return faces


def demo_scene_geometry(index: int) -> tuple[list, float, np.ndarray]:
    """Scene ``index``'s faces [(centre, u, v, texture name)] in the world frame, its focal
    length f (units of S) and camera rotation R_cam (3, 3): X_cam = R_camᵀ · X_world."""
    rng = np.random.default_rng([DEMO_SEED, int(index)])
    faces = _scene_faces(rng)
    f = float(rng.uniform(0.6, 0.9))
    R_cam = rotation_from_angles((rng.uniform(-5, 3), rng.uniform(-8, 8), rng.uniform(-3, 3)))
    return faces, f, R_cam


def render_demo_scene(index: int, size: int, *, device: Any = "auto") -> DemoScene:
    """Render demo scene ``index`` at ``size`` × ``size`` (see the module docstring)."""
    if int(index) < 0 or int(size) < 2:
        raise ConfigError(f"demo scene: expected index >= 0 and size >= 2, got {index!r}, {size!r}")
    faces, f, R_cam = demo_scene_geometry(index)
    K = intrinsics_from_focal(f, size, size)
    T_cam = np.eye(4)
    T_cam[:3, :3] = R_cam.T  # camera rotated by R_cam in the world: X_cam = R_camᵀ X_world
    textures = [_fit_texture(_texture(name), float(np.linalg.norm(u) / np.linalg.norm(v))) for _, u, v, name in faces]
    # All faces in one call: each texture view is padded to the largest texture with depth 0 (no
    # value), so the padding's cells are culled and every face renders the triangles it has alone.
    h_max, w_max = max(t.shape[0] for t in textures), max(t.shape[1] for t in textures)
    n = len(faces)
    images = np.zeros((n, h_max, w_max, 3), np.uint8)
    depths = np.zeros((n, h_max, w_max), np.float32)
    K_t, T = np.zeros((n, 3, 3)), np.zeros((n, 4, 4))
    for k, ((centre, u, v, _), tex) in enumerate(zip(faces, textures)):
        h, w = tex.shape[:2]
        # Texture plane at depth d = |u| with fx = fy = w - 1: its w texels span exactly |u|, and
        # its height (h - 1)/(w - 1)·|u| matches |v| up to the crop's rounding (a rigid map needs fx = fy).
        d = float(np.linalg.norm(u))
        images[k, :h, :w], depths[k, :h, :w] = tex, d
        K_t[k] = [[w - 1.0, 0, (w - 1) / 2], [0, w - 1.0, (h - 1) / 2], [0, 0, 1]]
        T[k] = T_cam @ _face_pose(centre, u, v, d)
    r = synthesize_views(images, depths, K_t, np.broadcast_to(K, (n, 3, 3)), T, size1=(size, size), device=device)
    # the faces composited by their rendered z-depth: the nearest wins, the earlier face on a tie
    z = np.where(r.valid1 & (r.depth1 > 0), r.depth1, np.inf)
    nearest = np.argmin(z, axis=0)[None]
    depth = np.take_along_axis(z, nearest, axis=0)[0]
    covered = np.isfinite(depth)
    image = np.take_along_axis(r.image1, nearest[..., None], axis=0)[0]
    image = np.where(covered[..., None], image, 0).astype(np.uint8)
    depth = np.where(covered, depth, 0.0).astype(np.float32)
    return DemoScene(demo_keys(index + 1)[index], image, depth, K)
