import sys
import textwrap

import cv2
import numpy as np
import pytest
from skimage import data

from anymatch_warp import metrics as ev
from anymatch_warp.errors import ConfigError, ModelError, ShapeError
from anymatch_warp.models import matchers as mm


def _astronaut(size=192):
    return cv2.resize(data.astronaut(), (size, size), interpolation=cv2.INTER_AREA)


_H = np.array([[0.98, -0.05, 8.0], [0.04, 1.01, -5.0], [2e-5, -1e-5, 1.0]])


def _warped_pair(size=192, H=_H):
    img0 = _astronaut(size)
    return img0, cv2.warpPerspective(img0, H, (size, size))


def test_matches_and_image_intake():
    m = mm.Matches(np.zeros((3, 2), np.float64), np.ones((3, 2)), np.ones(3))
    assert len(m) == 3 and m.kpts0.dtype == np.float32 and m.confidence.dtype == np.float32
    assert len(mm.Matches([], [], [])) == 0
    with pytest.raises(ShapeError, match=r"^kpts1: expected \(3, 2\) as kpts0, got \(2, 2\)"):
        mm.Matches(np.zeros((3, 2)), np.zeros((2, 2)), np.ones(3))
    with pytest.raises(ShapeError, match=r"^kpts0: expected \(N, 2\), got \(3, 3\)"):
        mm.Matches(np.zeros((3, 3)), np.zeros((3, 3)), np.ones(3))
    with pytest.raises(ShapeError, match=r"^confidence: expected \(3,\) as kpts0, got \(2,\)"):
        mm.Matches(np.zeros((3, 2)), np.zeros((3, 2)), np.ones(2))
    gray = mm.as_rgb_uint8(np.full((4, 5), 7, np.uint8), "image")
    assert gray.shape == (4, 5, 3) and (gray == 7).all()
    f = mm.as_rgb_uint8(np.full((4, 5, 3), 0.5, np.float32), "image")
    assert f.dtype == np.uint8 and (f == 128).all()
    for bad in (np.zeros((4, 5, 4), np.uint8), np.zeros((1, 5, 3), np.uint8), np.zeros((4, 5, 3), np.int64)):
        with pytest.raises(ShapeError, match="image"):
            mm.as_rgb_uint8(bad, "image")


@pytest.mark.parametrize("name", ["sift", "dis"])
def test_classical_matchers_recover_a_homography(name):
    img0, img1 = _warped_pair()
    corr, vis = ev.homography_correspondence(_H, (192, 192))
    m = mm.make_matcher(name).match(img0, img1)
    assert len(m) > (50 if name == "sift" else 1000)
    r = ev.pck(m.kpts0, m.kpts1, corr, vis)
    assert r.pck_at[3.0] > 0.9 and r.pck_at[5.0] > 0.9
    est = ev.estimate_homography(m.kpts0, m.kpts1)
    assert ev.corner_error(est, _H, (192, 192)).mean < 2.0
    assert np.all(np.diff(m.confidence) <= 1e-6)  # best first


def test_sift_options():
    img0, img1 = _warped_pair()
    loose = mm.SiftMatcher(ratio=0.95, mutual=False).match(img0, img1)
    strict = mm.SiftMatcher(ratio=0.6, mutual=True).match(img0, img1)
    assert len(strict) < len(loose)
    assert np.all(strict.confidence > 0.4 - 1e-6)  # 1 − d1/d2 with d1/d2 < 0.6
    capped = mm.SiftMatcher(max_keypoints=50).match(img0, img1)
    assert len(capped) <= 50
    flat = np.zeros((64, 64, 3), np.uint8)
    assert len(mm.SiftMatcher().match(flat, flat)) == 0
    with pytest.raises(ConfigError, match=r"^sift ratio: expected a value in \(0, 1\], got 1.5"):
        mm.SiftMatcher(ratio=1.5)


def test_sift_reuses_image0_features_and_matches_as_without():
    img0, img1 = _warped_pair()
    img2 = cv2.warpPerspective(img0, np.linalg.inv(_H), (192, 192))
    fresh = [mm.SiftMatcher().match(img0, other) for other in (img1, img2)]

    class CountingSift:  # cv2's SIFT cannot be patched; wrap it to count detections
        def __init__(self, sift):
            self.sift, self.calls = sift, 0

        def detectAndCompute(self, *args):
            self.calls += 1
            return self.sift.detectAndCompute(*args)

    m = mm.SiftMatcher()
    m._sift = CountingSift(m._sift)
    again = [m.match(img0, other) for other in (img1, img2, img1)]
    assert m._sift.calls == 4  # image0 once, then each image1
    for a, b in zip(again, fresh + fresh[:1]):
        assert np.array_equal(a.kpts0, b.kpts0) and np.array_equal(a.kpts1, b.kpts1)
        assert np.array_equal(a.confidence, b.confidence)
    # another image0 (a crop of it, then another image) is detected anew
    m.match(np.ascontiguousarray(img0[:96]), img1)
    m.match(img2, img1)
    assert m._sift.calls == 8
    for k in range(mm.SiftMatcher.FEATURES0_CACHED + 1):  # a bounded cache: the oldest goes
        m.match(np.roll(img0, k + 1, axis=1), img1)
    calls = m._sift.calls
    m.match(img0, img1)
    assert m._sift.calls == calls + 2


def test_dis_sizes_and_consistency():
    img0 = _astronaut(160)
    # image 1 at another size: coordinates come back in its own pixel frame
    S = np.diag([1.25, 1.25, 1.0])
    S[:2, 2] = 0.125  # pixel-centre convention: x' = (x + ½)·1.25 − ½
    H = S @ np.array([[1.0, 0, 4.0], [0, 1.0, -3.0], [0, 0, 1]])
    img1 = cv2.warpPerspective(img0, H, (200, 200))
    corr, vis = ev.homography_correspondence(H, (160, 160), (200, 200))
    m = mm.DisFlowMatcher(grid_step=6).match(img0, img1)
    r = ev.pck(m.kpts0, m.kpts1, corr, vis)
    assert r.pck_at[3.0] > 0.9
    # unrelated images: forward and backward flow disagree, few matches survive
    noise = np.random.default_rng(0).integers(0, 255, (160, 160, 3), dtype=np.uint8)
    assert len(mm.DisFlowMatcher(grid_step=6).match(img0, noise)) < 0.5 * len(m)
    assert len(mm.DisFlowMatcher(max_matches=10).match(img0, img0)) == 10
    with pytest.raises(ConfigError, match="^dis preset: expected one of .*, got 'slow'"):
        mm.DisFlowMatcher(preset="slow")


def test_registry():
    assert isinstance(mm.make_matcher(), mm.SiftMatcher)  # the SGCV default
    assert mm.make_matcher("sift", ratio=0.7).ratio == 0.7
    assert isinstance(mm.make_matcher("sift"), mm.Matcher)
    with pytest.raises(ConfigError, match="unknown name"):
        mm.make_matcher("superglue")
    with pytest.raises(ConfigError, match="sift"):
        mm.make_matcher("sift", ratoi=0.7)


# ---- LoFTR -------------------------------------------------------------------------------------


@pytest.mark.slow
def test_loftr_loads_local_weights_and_matches(tmp_path):
    import kornia.feature
    import torch

    torch.manual_seed(0)
    ref = kornia.feature.LoFTR(pretrained=None).eval()
    path = tmp_path / "loftr.pth"
    torch.save({"state_dict": ref.state_dict()}, path)
    # random weights give flat scores: a zero threshold keeps every mutual nearest neighbour
    matcher = mm.LoftrMatcher(path, match_threshold=0.0, device="cpu")
    ref.coarse_matching.thr = 0.0
    for k, v in ref.state_dict().items():
        assert torch.equal(matcher.model.state_dict()[k], v)
    # 70 × 90: cropped to 64 × 88 for the network; coordinates shifted by −0.5 into our frame
    img0 = _astronaut(96)[:70, :90]
    img1 = np.roll(img0, 2, axis=1)
    m = matcher.match(img0, img1)
    g0 = torch.from_numpy(cv2.cvtColor(img0, cv2.COLOR_RGB2GRAY)[:64, :88]).float()[None, None] / 255
    g1 = torch.from_numpy(cv2.cvtColor(img1, cv2.COLOR_RGB2GRAY)[:64, :88]).float()[None, None] / 255
    with torch.inference_mode():
        out = ref({"image0": g0, "image1": g1})
    np.testing.assert_allclose(m.kpts0, out["keypoints0"].numpy() - 0.5, atol=1e-5)
    np.testing.assert_allclose(m.kpts1, out["keypoints1"].numpy() - 0.5, atol=1e-5)
    assert len(m) > 5 and m.confidence.shape == (len(m),)
    assert m.kpts0[:, 0].max() < 88 and m.kpts0[:, 1].max() < 64


@pytest.fixture(scope="module")
def random_loftr(tmp_path_factory):
    """kornia's LoFTR at a seeded random initialisation, saved and loaded as a local file; a zero
    threshold keeps every mutual nearest neighbour of its flat scores."""
    import kornia.feature
    import torch

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("loftr") / "loftr.pth"
    torch.save({"state_dict": kornia.feature.LoFTR(pretrained=None).state_dict()}, path)
    return mm.LoftrMatcher(path, match_threshold=0.0, device="cpu")


@pytest.mark.slow
def test_loftr_match_batch_pair_b_is_the_pair_matched_alone(random_loftr):
    """Pair b of a batch: the coarse matches of :meth:`match` on that pair alone, in its order
    (kpts0 exactly: they are coarse cells), kpts1 and the scores up to float32 rounding (torch
    picks its CPU kernels by the batch size): kpts1 within 1e-3 px, the scores within 1e-5."""
    import torch

    img0 = _astronaut(96)[:72, :90]  # cropped to 72 × 88 for the network
    views1 = np.stack([np.roll(img0, k, axis=1) for k in (1, 2, 3, 5)])
    got = random_loftr.match_batch(img0, views1)
    assert got.kpts0.shape[:2] == got.valid.shape and len(got) == 4 and got.kpts0.dtype == torch.float32
    # image 0 given once per pair: the same batch
    each = random_loftr.match_batch(np.stack([img0] * 4), torch.from_numpy(views1))
    for a, b in zip((got.kpts0, got.kpts1, got.confidence, got.valid), (each.kpts0, each.kpts1, each.confidence,
                                                                         each.valid)):
        assert torch.equal(a, b)
    for b in range(4):
        alone = random_loftr.match(img0, views1[b])
        v = got.valid[b].numpy()
        assert len(alone) > 5 and v.sum() == len(alone) and v[: len(alone)].all()  # its matches first
        np.testing.assert_array_equal(got.kpts0[b].numpy()[v], alone.kpts0)
        np.testing.assert_allclose(got.kpts1[b].numpy()[v], alone.kpts1, rtol=0, atol=1e-3)
        np.testing.assert_allclose(got.confidence[b].numpy()[v], alone.confidence, rtol=0, atol=1e-5)
        assert alone.kpts0[:, 0].max() < 88 and alone.kpts0[:, 1].max() < 72
    with pytest.raises(ShapeError, match=r"^images0: expected \(B, H0, W0, 3\) with B=4"):
        random_loftr.match_batch(np.stack([img0] * 2), views1)


@pytest.mark.slow
def test_loftr_sgcv_batch_gives_the_verdicts_of_sgcv_pair(random_loftr):
    """sgcv_batch (one LoFTR call, PCK on the device) and sgcv_pair per pair: the same verdicts
    and counts, the mean EPE within 1e-3 px (kpts1 as above)."""
    from anymatch_warp.stages.sgcv import SgcvConfig, sgcv_batch, sgcv_pair

    img0 = _astronaut(96)
    Hs = [np.array([[1.0, 0, dx], [0, 1.0, dy], [0, 0, 1]]) for dx, dy in ((0, 0), (2, 1), (8, 0), (3.5, -2.5))]
    Hs.append(_H)
    views1 = np.stack([cv2.warpPerspective(img0, H, (96, 96)) for H in Hs])
    gts = [ev.homography_correspondence(H, (96, 96)) for H in Hs]
    corr, vis = np.stack([g[0] for g in gts]), np.stack([g[1] for g in gts])
    cfg = SgcvConfig(eta=0.8)  # random weights: PCK@5 between 0.6 and 0.97 on these pairs
    batch = sgcv_batch(img0, views1, corr, vis, random_loftr, cfg)
    alone = [sgcv_pair(img0, views1[b], corr[b], vis[b], random_loftr, cfg) for b in range(len(Hs))]
    assert {v.kept for v in alone} == {True, False}
    for got, want in zip(batch, alone):
        assert (got.kept, got.pck, got.pck_at, got.n_matches, got.n_valid, got.matcher) == (
            want.kept, want.pck, want.pck_at, want.n_matches, want.n_valid, want.matcher)
        assert got.n_valid > 5 and abs(got.mean_epe - want.mean_epe) < 1e-3


def test_loftr_weight_errors(tmp_path):
    import torch

    with pytest.raises(ModelError, match="missing.pth"):
        mm.LoftrMatcher(tmp_path / "missing.pth", device="cpu")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"this is not a checkpoint")
    with pytest.raises(ModelError, match="junk.pth"):
        mm.LoftrMatcher(junk, device="cpu")
    wrong = tmp_path / "wrong.pth"
    torch.save({"conv.weight": torch.zeros(3, 3)}, wrong)
    with pytest.raises(ModelError, match="wrong.pth.*do not fit"):
        mm.LoftrMatcher(wrong, device="cpu")


# ---- RoMa --------------------------------------------------------------------------------------


def test_roma_without_romatch_says_what_to_do(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "romatch", None)  # import romatch raises ImportError
    with pytest.raises(ModelError, match="^romatch: the RoMa matcher needs the romatch package .*: "
                                         "pip install --no-deps romatch einops loguru") as info:
        mm.make_matcher("roma", weights=tmp_path / "roma.pth", dinov2_weights=tmp_path / "dino.pth")
    assert "\n" not in str(info.value)


def test_a_romatch_that_does_not_import_is_one_line(tmp_path, monkeypatch):
    # what PyPI's CUDA torchvision wheel does on import beside a CPU-only torch
    (tmp_path / "romatch.py").write_text('raise RuntimeError("operator torchvision::nms does not exist")\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "romatch", raising=False)
    with pytest.raises(ModelError, match=r"^romatch: romatch does not import \(operator torchvision::nms does not "
                                         r"exist\); is torchvision the build made for torch ") as info:
        mm.make_matcher("roma", weights=tmp_path / "roma.pth", variant="tiny-outdoor")
    assert "\n" not in str(info.value)


# ---- external command --------------------------------------------------------------------------

_SCRIPT = textwrap.dedent("""
    import sys
    import cv2
    import numpy as np
    a, b, out, mode = sys.argv[1:5]
    im0, im1 = cv2.imread(a), cv2.imread(b)
    assert im0 is not None and im1 is not None
    k0 = np.array([[1.0, 2.0], [10.0, 5.0], [3.5, 7.25]])
    k1 = k0 + [float(im1.shape[1] - im0.shape[1]), 0.5]
    conf = np.array([0.9, 0.5, 0.1])
    if mode == "fail":
        sys.stderr.write("matcher exploded\\n")
        sys.exit(3)
    if mode == "none":
        sys.exit(0)
    if out.endswith(".npz"):
        np.savez(out, kpts0=k0, kpts1=k1, confidence=conf)
    elif out.endswith(".npy"):
        np.save(out, np.c_[k0, k1, conf] if mode != "bad" else np.c_[k0, k1[:, :1]])
    else:
        np.savetxt(out, np.c_[k0, k1])
""")


@pytest.fixture
def script(tmp_path):
    p = tmp_path / "my matcher.py"  # a space in the path: the template is not run through a shell
    p.write_text(_SCRIPT)
    return p


@pytest.mark.parametrize("fmt", ["npz", "npy", "txt"])
def test_command_matcher_formats(script, fmt):
    cmd = f'{sys.executable} "{script}" {{image0}} {{image1}} {{output}} ok'
    matcher = mm.make_matcher("command", command=cmd, output_format=fmt, name="mine")
    img0, img1 = _astronaut(32), _astronaut(40)
    m = matcher.match(img0, img1)
    np.testing.assert_allclose(m.kpts0, [[1, 2], [10, 5], [3.5, 7.25]])
    np.testing.assert_allclose(m.kpts1, m.kpts0 + [8.0, 0.5])
    expect = [1.0, 1.0, 1.0] if fmt == "txt" else [0.9, 0.5, 0.1]
    np.testing.assert_allclose(m.confidence, expect, rtol=1e-6)
    assert matcher.name == "mine"


@pytest.mark.parametrize("mode, fmt, message", [("fail", "npz", "status 3.*exploded"),
                                                ("none", "npz", "no matches file"),
                                                ("bad", "npy", "x0 y0 x1 y1")])
def test_command_matcher_errors(script, mode, fmt, message):
    cmd = f'{sys.executable} "{script}" {{image0}} {{image1}} {{output}} {mode}'
    matcher = mm.CommandMatcher(cmd, output_format=fmt)
    with pytest.raises(ModelError, match=message):
        matcher.match(_astronaut(32), _astronaut(32))


def test_command_matcher_config_errors():
    with pytest.raises(ConfigError, match="output"):
        mm.CommandMatcher("prog {image0} {image1}")
    with pytest.raises(ConfigError, match="^matcher output_format: expected one of .*, got 'csv'"):
        mm.CommandMatcher("prog {image0} {image1} {output}", output_format="csv")
    with pytest.raises(ModelError, match="not found"):
        mm.CommandMatcher("/nonexistent/prog {image0} {image1} {output}").match(_astronaut(32), _astronaut(32))
