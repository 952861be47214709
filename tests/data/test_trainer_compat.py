"""The trainers' own, unmodified MegaDepth dataset classes (LoFTR, EfficientLoFTR, RoMa; vendored
in tests/third_party, README.md there) load every pair ``export`` indexes, and the ground truth
they compute from it with their own warp agrees with our correspondences.

The data is what ``anymatch-warp render`` writes by default (format and layout), at 256² so the
trainers' projection guard is visible at the unscaled depth units; and the session's demo render
in both layouts, whose exports the classes read alike."""

from __future__ import annotations

import importlib
import importlib.util
import shutil
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch

from anymatch_warp.data import AnymatchPairs
from anymatch_warp.data.export import DEPTH_SCALE, export_loftr, export_roma
from tests.helpers import DEMO_RENDER_ARGS, invoke

h5py = pytest.importorskip("h5py")
pytest.importorskip("loguru")  # LoFTR's dataset module logs through it

THIRD_PARTY = Path(__file__).resolve().parents[1] / "third_party"
SIZE = 256
GUARD = 1e-4  # the trainers' projection: x = (K X)_xy / ((K X)_z + 1e-4)
TOLERANCE_PX = 0.05  # p99 of |their warp - our correspondence|

pytestmark = pytest.mark.slow


@contextmanager
def vendored(tree: str):
    """Import from tests/third_party/<tree> (and the torchvision stub where torchvision is
    missing); the modules imported are forgotten afterwards, so the trees (two of them are
    named ``src``) never meet in ``sys.modules``. Yields ``importlib.import_module``."""
    import kornia.augmentation  # noqa: F401  (imported before a torchvision stub can be on the path)

    roots = {"src", "romatch"}
    paths = [str(THIRD_PARTY / tree)]
    if importlib.util.find_spec("torchvision") is None:
        roots.add("torchvision")
        paths.append(str(THIRD_PARTY / "stubs"))
    saved = {n: m for n, m in sys.modules.items() if n.split(".")[0] in roots}
    for name in saved:
        del sys.modules[name]
    sys.path[:0] = paths
    try:
        yield importlib.import_module
    finally:
        del sys.path[: len(paths)]
        for name in [n for n in sys.modules if n.split(".")[0] in roots]:
            del sys.modules[name]
        sys.modules.update(saved)


def their_warp(points: np.ndarray, depth: np.ndarray, T: np.ndarray, K0: np.ndarray, K1: np.ndarray,
               guard: float = GUARD) -> np.ndarray:
    """The trainers' ground-truth warp in float64, as LoFTR's ``warp_kpts`` (and RoMa's, which
    adapts it) computes it: for a point p0 = (x0, y0) of depth d (LoFTR: depth at the rounded
    pixel; at integer points, and at pixel centres in RoMa's frame, the stored value),
    X1 = R · d · K0⁻¹ [x0, y0, 1]ᵀ + t and p1 = (K1 X1)_xy / ((K1 X1)_z + 1e-4).

    points: (N, 2) pixel coordinates; depth: (N,) their z-depth; T: (4, 4) view 0 → 1;
    K0, K1: (3, 3). Returns (N, 2) pixel coordinates in view 1.
    """
    rays = np.linalg.inv(K0) @ np.c_[points, np.ones(len(points))].T * depth
    X1 = T[:3, :3] @ rays + T[:3, 3:]
    p = K1 @ X1
    return (p[:2] / (p[2] + guard)).T


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """A default-format render of demo:2 at SIZE², its loader samples with correspondences by
    pair id, and its LoFTR exports at the default depth scale and at 1 (the dataset's units)."""
    out = tmp_path_factory.mktemp("compat") / "out"
    args = list(DEMO_RENDER_ARGS)
    args[args.index("--size") + 1] = str(SIZE)
    r = invoke("render", "demo:2", out, *args)
    assert r.exit_code == 0, r.output
    pairs = AnymatchPairs(out, {"corr": True})
    samples = {pairs.records[i].pair_id: pairs[i] for i in range(len(pairs))}
    assert len(samples) >= 3
    loftr = export_loftr(out, out / "index" / "loftr", modalities=("rgb", "ir"), pairs_per_scene=3)
    unscaled = export_loftr(out, out / "index" / "loftr_x1", depth_scale=1.0)
    return out, samples, loftr, unscaled


def _pair_id(image_path: str) -> str:
    return Path(image_path).parent.name


def _loftr_datasets(tree: str, out: Path, export, modality: str | None = None, **options) -> list:
    """MegaDepthDataset of ``tree`` over every scene of ``export`` (of one view-0 modality if
    given), as LoFTR's data module builds them; and ``tree``'s ``warp_kpts``."""
    with vendored(tree) as load:
        MegaDepthDataset = load("src.datasets.megadepth").MegaDepthDataset
        warp_kpts = load("src.loftr.utils.geometry").warp_kpts
    names = [n for n in export.list_path.read_text().split() if modality is None or f"_{modality}_" in n]
    scene_dir = export.dest / "scene_info"
    return [MegaDepthDataset(str(out), str(scene_dir / f"{n}.npz"), **options) for n in names], warp_kpts


def _lands_inside(corr: np.ndarray) -> np.ndarray:
    """(N,) bool: our correspondence ((N, 2) px, NaN where none) lies in the other image, where the
    trainers' supervision uses a warp (LoFTR's covisibility test: 0 < x < W − 1, 0 < y < H − 1)."""
    with np.errstate(invalid="ignore"):
        return ((corr > 0) & (corr < SIZE - 1)).all(1)


def _errors(errors: list[np.ndarray]) -> np.ndarray:
    e = np.concatenate(errors)
    assert len(e) > 10_000
    return e


@pytest.mark.parametrize("tree", ["loftr", "efficientloftr"])
def test_loftr_megadepth_dataset_loads_every_pair_for_training(tree, rendered):
    out, samples, loftr, _ = rendered
    # LoFTR's training settings (its default config: resize 640, df 8, pad image and depth to 2000)
    datasets, _ = _loftr_datasets(tree, out, loftr, mode="train", min_overlap_score=0.0, img_resize=640, df=8,
                                  img_padding=True, depth_padding=True)
    assert sum(len(d) for d in datasets) == sum(loftr.pairs_per_modality.values()) == 2 * len(samples)
    seen = set()
    for dataset in datasets:
        for k in range(len(dataset)):
            data = dataset[k]
            assert data["image0"].shape == data["image1"].shape == (1, 640, 640)
            assert data["depth0"].shape == data["depth1"].shape == (2000, 2000)
            assert data["mask0"].shape == (80, 80) and bool(data["mask0"].all())
            np.testing.assert_allclose(data["scale0"].numpy(), [SIZE / 640] * 2)
            pid = _pair_id(data["pair_names"][1])
            ours = samples[pid]
            np.testing.assert_allclose(data["T_0to1"][:3, :3], ours["T_0to1"][:3, :3], atol=1e-6)
            np.testing.assert_allclose(data["T_0to1"][:3, 3], ours["T_0to1"][:3, 3] * DEPTH_SCALE, rtol=1e-5)
            np.testing.assert_allclose(data["depth0"][:SIZE, :SIZE], ours["depth0"] * DEPTH_SCALE, rtol=1e-6)
            seen.add((pid, data["pair_names"][0].rsplit("/", 1)[1]))
    assert len(seen) == 2 * len(samples)  # every pair, in RGB and in IR


def _loftr_warp_errors(tree: str, out: Path, samples: dict, export) -> tuple[np.ndarray, np.ndarray, float]:
    """|their warp − our correspondence| in px over every view-0 pixel whose correspondence lands
    in view 1 and every view-1 pixel with one (both directions, as LoFTR's coarse supervision warps), from the
    samples of their dataset class (val mode: depth as stored); also the largest difference (px,
    points within a frame's width of the image) between our float64 formula and their ``warp_kpts``."""
    # the RGB scenes: the other modalities' scenes hold the same pairs with the same geometry
    datasets, warp_kpts = _loftr_datasets(tree, out, export, "rgb", mode="val", min_overlap_score=0.0,
                                          img_resize=None, img_padding=True, depth_padding=False)
    forward, backward, formula = [], [], 0.0
    ys, xs = np.mgrid[:SIZE, :SIZE]
    grid = np.c_[xs.ravel(), ys.ravel()].astype(np.float64)
    for dataset in datasets:
        for k in range(len(dataset)):
            data = dataset[k]
            ours = samples[_pair_id(data["pair_names"][1])]
            for v, w, T, corr, errors in ((0, 1, data["T_0to1"], ours["corr0to1"], forward),
                                          (1, 0, data["T_1to0"], ours["corr1to0"], backward)):
                depth = data[f"depth{v}"].numpy().ravel().astype(np.float64)
                K, K_other = data[f"K{v}"].numpy().astype(np.float64), data[f"K{w}"].numpy().astype(np.float64)
                theirs = their_warp(grid, depth, T.numpy().astype(np.float64), K, K_other)
                corr = corr.numpy().reshape(-1, 2)
                ok = _lands_inside(corr) & (depth > 0)
                errors.append(np.linalg.norm(theirs[ok] - corr[ok], axis=1))
                _, w_kpts = warp_kpts(torch.from_numpy(grid).float()[None], data[f"depth{v}"][None],
                                      data[f"depth{w}"][None], T[None], data[f"K{v}"][None], data[f"K{w}"][None])
                inside = ok & (np.abs(theirs - SIZE / 2) < SIZE).all(1)  # off-image points grow without bound
                formula = max(formula, float(np.abs(w_kpts[0].numpy()[inside] - theirs[inside]).max()))
    return _errors(forward), _errors(backward), formula


@pytest.mark.parametrize("tree", ["loftr", "efficientloftr"])
def test_loftr_warp_agrees_with_our_correspondences(tree, rendered):
    out, samples, loftr, unscaled = rendered
    forward, backward, formula = _loftr_warp_errors(tree, out, samples, loftr)
    assert formula < 1e-3  # px: our float64 formula is theirs (their float32 rounding apart)
    assert np.percentile(forward, 99) < TOLERANCE_PX and np.percentile(backward, 99) < TOLERANCE_PX
    if tree == "loftr":  # (the same warp_kpts in both trees)
        # in the dataset's own units the guard term shows (what the depth scale is for)
        forward, backward, _ = _loftr_warp_errors(tree, out, samples, unscaled)
        assert np.percentile(np.r_[forward, backward], 99) > TOLERANCE_PX


def test_roma_megadepth_scenes_load_every_pair_and_warp_as_ours(rendered):
    out, samples, _, _ = rendered
    roma = export_roma(out, modalities=("rgb", "ir"), pairs_per_scene=3)
    with vendored("romatch") as load:
        MegadepthBuilder = load("romatch.datasets.megadepth").MegadepthBuilder
        get_gt_warp = load("romatch.utils.utils").get_gt_warp
    # RoMa's training call (train_roma_outdoor builds "train_loftr" scenes so), at the native size
    scenes = MegadepthBuilder(data_root=str(out)).build_scenes(split="train_loftr", min_overlap=0.0,
                                                                ht=SIZE, wt=SIZE, shake_t=0)
    assert sum(len(s) for s in scenes) == sum(roma.pairs_per_modality.values()) == 2 * len(samples)
    errors = []
    for scene in scenes:
        for k in range(len(scene)):
            data = scene[k]
            ours = samples[_pair_id(data["im_B_path"])]
            assert data["im_A"].shape == (3, SIZE, SIZE) and data["im_A_depth"].shape == (SIZE, SIZE)
            # their dense ground truth: warp of every pixel centre of A, normalised to (-1, 1)
            warp, prob = get_gt_warp(data["im_A_depth"][None], data["im_B_depth"][None], data["T_1to2"][None],
                                     data["K1"][None], data["K2"][None], H=SIZE, W=SIZE)
            theirs = ((warp[0].numpy() + 1) * SIZE / 2 - 0.5).reshape(-1, 2)  # RoMa's frame → ours
            corr = ours["corr0to1"].numpy().reshape(-1, 2)
            ok = _lands_inside(corr) & (data["im_A_depth"].numpy().ravel() > 0)
            errors.append(np.linalg.norm(theirs[ok] - corr[ok], axis=1))
            # their validity (covisible, depth-consistent) lies inside our visible set
            visible = (prob[0].numpy().ravel() > 0) & ok
            assert visible.sum() > 0.2 * ok.sum()
    assert np.percentile(_errors(errors), 99) < TOLERANCE_PX


@pytest.fixture(scope="module")
def both_layouts(demo_dataset, demo_dataset_shards, tmp_path_factory):
    """The session's demo render in the folder and the shard layout (copies: the folder layout's
    export writes into its pair folders), each exported for LoFTR and RoMa with the default
    destinations and data roots: layout → (the loader's samples by pair id, LoFTR's data root
    and export, RoMa's data root, OUT)."""
    base = tmp_path_factory.mktemp("layouts")
    out = {}
    for layout, source in (("folders", demo_dataset), ("shards", demo_dataset_shards)):
        root = base / layout
        shutil.copytree(source, root)
        pairs = AnymatchPairs(root, {"corr": True})
        samples = {pairs.records[i].pair_id: pairs[i] for i in range(len(pairs))}
        loftr = export_loftr(root, modalities=("rgb", "ir"), pairs_per_scene=3)
        roma = export_roma(root, modalities=("rgb", "ir"), pairs_per_scene=3)
        # the data roots: OUT for the folder layout, DEST (which holds the files) for shards
        assert (loftr.dest, roma.dest) == ((root / "index" / "loftr", root / "index" / "roma") if layout == "shards"
                                           else (root / "index" / "loftr", root))
        out[layout] = samples, (loftr.dest if layout == "shards" else root), loftr, roma.dest, root
    return out


def _assert_same_sample(a: dict, b: dict, roots: tuple[Path, Path], where: str) -> None:
    """Every tensor equal, dtype included, and every other value, a path under the dataset taken
    relative to it (the index file a sample names lies in each dataset's own folder)."""
    assert a.keys() == b.keys(), where
    for key in a:
        if isinstance(a[key], torch.Tensor):
            assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), (where, key)
        else:
            assert str(a[key]).replace(str(roots[0]), "OUT") == str(b[key]).replace(str(roots[1]), "OUT"), (where, key)


@pytest.mark.parametrize("tree", ["loftr", "efficientloftr"])
def test_loftr_reads_a_shard_layouts_export_as_the_folder_layouts(tree, both_layouts):
    loaded = {}
    for layout, (samples, data_root, loftr, _, _) in both_layouts.items():
        datasets, _ = _loftr_datasets(tree, data_root, loftr, mode="train", min_overlap_score=0.0, img_resize=640,
                                      df=8, img_padding=True, depth_padding=True)
        loaded[layout] = [d[k] for d in datasets for k in range(len(d))]
    samples = both_layouts["shards"][0]
    assert len(loaded["shards"]) == len(loaded["folders"]) == 2 * len(samples) >= 8  # every pair, RGB and IR
    roots = both_layouts["folders"][-1], both_layouts["shards"][-1]
    for a, b in zip(loaded["folders"], loaded["shards"]):
        _assert_same_sample(a, b, roots, a["pair_names"][1])
        ours = samples[_pair_id(b["pair_names"][1])]
        np.testing.assert_allclose(b["depth0"][:64, :64], ours["depth0"] * DEPTH_SCALE, rtol=1e-6)
        np.testing.assert_allclose(b["T_0to1"][:3, 3], ours["T_0to1"][:3, 3] * DEPTH_SCALE, rtol=1e-5)


def test_roma_reads_a_shard_layouts_export_as_the_folder_layouts(both_layouts):
    with vendored("romatch") as load:
        MegadepthBuilder = load("romatch.datasets.megadepth").MegadepthBuilder
    loaded = {}
    for layout, (_, _, _, data_root, _) in both_layouts.items():
        scenes = MegadepthBuilder(data_root=str(data_root)).build_scenes(split="train_loftr", min_overlap=0.0,
                                                                          ht=64, wt=64, shake_t=0)
        loaded[layout] = {(s.scene_name, k): s[k] for s in scenes for k in range(len(s))}
    samples = both_layouts["shards"][0]
    assert loaded["shards"].keys() == loaded["folders"].keys() and len(loaded["shards"]) == 2 * len(samples)
    roots = both_layouts["folders"][-1], both_layouts["shards"][-1] / "index" / "roma"
    for key, a in loaded["folders"].items():
        b = loaded["shards"][key]
        _assert_same_sample(a, b, roots, str(key))
        np.testing.assert_allclose(b["im_A_depth"], samples[_pair_id(b["im_B_path"])]["depth0"] * DEPTH_SCALE,
                                   rtol=1e-6)
