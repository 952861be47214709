"""The inpainting stage: OpenCV on a real photo, LaMa ONNX in both layouts and batches, SD2 batched on a
tiny random pipeline, SD2's missing-extra error."""

import sys

import cv2
import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper
from skimage import data

from anymatch_warp.errors import ConfigError, ModelError, ShapeError
from anymatch_warp.stages.inpaint import InpaintConfig, dilate_holes, inpaint, make_inpainter
from tests.helpers import export_onnx, save_tiny_sd2_inpainting


@pytest.fixture(scope="module")
def photo():
    return cv2.resize(data.astronaut(), (96, 96), interpolation=cv2.INTER_AREA)


def _rendered_with_hole(photo, cy=40, cx=50, r=9):
    yy, xx = np.mgrid[0 : photo.shape[0], 0 : photo.shape[1]]
    holes = (yy - cy) ** 2 + (xx - cx) ** 2 <= r * r
    rendered = photo.copy()
    rendered[holes] = 0  # the renderer leaves holes black
    return rendered[None], holes[None]


def _dilation_reference(holes, m):
    """Brute force: within Manhattan distance m of a hole ⊆ cv2's ellipse ⊆ within Chebyshev m."""
    ys, xs = np.nonzero(holes)
    yy, xx = np.mgrid[0 : holes.shape[0], 0 : holes.shape[1]]
    dy = np.abs(yy[..., None] - ys)
    dx = np.abs(xx[..., None] - xs)
    return ((dy + dx) <= m).any(-1), (np.maximum(dy, dx) <= m).any(-1)


def test_opencv_fills_hole_and_keeps_the_rest(photo):
    rendered, holes = _rendered_with_hole(photo)
    result = inpaint(rendered, holes, make_inpainter(InpaintConfig(backend="opencv")), dilate=2)
    assert result.backend == "opencv-telea-r3" and result.weights_sha256 is None
    mask = result.masks[0]
    inner, outer = _dilation_reference(holes[0], 2)
    assert (inner <= mask).all() and (mask <= outer).all() and mask.sum() > holes.sum()
    assert np.array_equal(result.images[0][~mask], rendered[0][~mask])  # bit-identical outside
    filled = result.images[0][mask].astype(int)
    truth = photo[mask].astype(int)
    # Filled from the surroundings: within the colour range of the known ring around the mask,
    # and far closer to the photo than the black the renderer left (Telea is blurry, so no more).
    ring = (cv2.dilate(mask.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0) & ~mask
    known = rendered[0][ring].astype(int)
    assert (filled >= known.min(0)).all() and (filled <= known.max(0)).all()
    assert np.abs(filled - truth).mean() < 0.6 * truth.mean()


def test_dilation_zero_and_ns(photo):
    rendered, holes = _rendered_with_hole(photo, r=4)
    result = inpaint(rendered, holes, make_inpainter(InpaintConfig(backend="opencv", method="ns", radius=5)), dilate=0)
    assert np.array_equal(result.masks, holes) and result.backend == "opencv-ns-r5"
    assert np.array_equal(result.images[~holes], rendered[~holes])
    assert np.array_equal(dilate_holes(holes, 0), holes)


class _Recording:
    name = "recording"

    def __init__(self):
        self.calls = 0

    def __call__(self, image, mask, seed):
        self.calls += 1
        self.seed = seed
        return np.full_like(image, 7)  # changes every pixel: paste-back must undo that outside


def test_paste_back_and_images_without_holes(photo, rng):
    rendered, holes = _rendered_with_hole(photo)
    images = np.concatenate([rendered, photo[None]])
    holes2 = np.concatenate([holes, np.zeros_like(holes)])
    rec = _Recording()
    result = inpaint(images, holes2, rec, dilate=1, seeds=np.array([11, 12]))
    assert rec.calls == 1 and rec.seed == 11  # the hole-free view never reaches the model
    assert np.array_equal(result.images[1], photo) and not result.masks[1].any()
    assert (result.images[0][result.masks[0]] == 7).all()
    assert np.array_equal(result.images[0][~result.masks[0]], rendered[0][~result.masks[0]])


class _TwoInputLama(torch.nn.Module):
    """(mask, image) order on purpose: the backend must find them by name. Fills 0.5, scales ×255."""

    def forward(self, mask, image):
        return (image * (1 - mask) + 0.5 * mask) * 255.0


class _FourChannelLama(torch.nn.Module):
    """RGB with the hole zeroed + mask → fill 0.25 inside the hole, [0, 1] output."""

    def forward(self, x):
        return x[:, :3] + 0.25 * x[:, 3:4]


def test_lama_two_input_fixed_512_style(tmp_path, photo):
    path = export_onnx(_TwoInputLama(), (torch.zeros(1, 1, 64, 64), torch.zeros(1, 3, 64, 64)), ["mask", "image"],
                   tmp_path / "lama2.onnx")
    inpainter = make_inpainter(InpaintConfig(backend="lama", weights=str(path), device="cpu"))
    assert inpainter.layout == "image+mask" and inpainter.fixed == (64, 64)
    rendered, holes = _rendered_with_hole(photo, r=12)
    result = inpaint(rendered, holes, inpainter, dilate=2)
    assert result.backend == "lama:lama2.onnx" and len(result.weights_sha256) == 64
    m = result.masks[0]
    assert np.array_equal(result.images[0][~m], rendered[0][~m])
    core = cv2.erode(holes[0].astype(np.uint8), np.ones((7, 7), np.uint8)) > 0  # away from resize blur
    assert np.abs(result.images[0][core].astype(int) - 128).max() <= 1


def test_lama_single_four_channel_dynamic(tmp_path, photo):
    path = export_onnx(_FourChannelLama(), (torch.zeros(1, 4, 64, 64),), ["input"], tmp_path / "lama4.onnx",
                   dynamic={"input": {2: "h", 3: "w"}, "out": {2: "h", 3: "w"}})
    inpainter = make_inpainter(InpaintConfig(backend="lama", weights=str(path), device="cpu"))
    assert inpainter.layout == "rgbm" and inpainter.fixed is None
    rendered, holes = _rendered_with_hole(photo[:40, :44], cy=20, cx=20, r=6)  # padded to 64×64
    result = inpaint(rendered, holes, inpainter, dilate=1)
    m = result.masks[0]
    assert (result.images[0][m] == 64).all()  # rint(0.25 · 255), no resizing anywhere
    assert np.array_equal(result.images[0][~m], rendered[0][~m])


class _CountingSession:
    """An onnxruntime session that records the batch size of every ``run``."""

    def __init__(self, session):
        self.session, self.batches = session, []

    def __getattr__(self, name):
        return getattr(self.session, name)

    def run(self, outputs, feeds):
        self.batches.append({name: x.shape[0] for name, x in feeds.items()})
        return self.session.run(outputs, feeds)


def _views(photo, rng, n):
    """n views of the photo (crops 40×44, shifted) with random disc holes."""
    images = np.stack([photo[4 * j : 4 * j + 40, 2 * j : 2 * j + 44] for j in range(n)])
    holes = np.stack([_rendered_with_hole(im, cy=int(rng.integers(8, 32)), cx=int(rng.integers(8, 36)),
                                          r=int(rng.integers(3, 8)))[1][0] for im in images])
    return images, holes


NCHW_BATCH = {0: "n"}
NCHW_DYNAMIC = {0: "n", 2: "h", 3: "w"}


@pytest.mark.parametrize("layout", ["image+mask", "rgbm"])
def test_lama_fill_many_is_one_run_on_a_dynamic_batch_and_equals_the_views_alone(tmp_path, photo, rng, layout):
    """Fixed 64×64 (two inputs, resized) or dynamic H×W (4 channels, padded), batch dynamic: the
    N views are one ``session.run`` and give the bytes of the views one by one (the math of these
    exports is per view, so on the CPU the bits do not depend on the batch)."""
    if layout == "image+mask":
        path = export_onnx(_TwoInputLama(), (torch.zeros(2, 1, 64, 64), torch.zeros(2, 3, 64, 64)), ["mask", "image"],
                           tmp_path / "lama.onnx", {"mask": NCHW_BATCH, "image": NCHW_BATCH, "out": NCHW_BATCH})
    else:
        path = export_onnx(_FourChannelLama(), (torch.zeros(2, 4, 64, 64),), ["input"], tmp_path / "lama.onnx",
                           {"input": NCHW_DYNAMIC, "out": NCHW_DYNAMIC})
    lama = make_inpainter(InpaintConfig(backend="lama", weights=str(path), device="cpu"))
    assert lama.layout == layout and lama.batched
    lama.session = _CountingSession(lama.session)
    images, holes = _views(photo, rng, 3)
    many = lama.fill_many(images, holes, np.array([5, 6, 7]))
    assert many.shape == images.shape and many.dtype == np.uint8
    assert lama.session.batches == [dict.fromkeys(lama.session.batches[0], 3)]
    alone = np.stack([lama(im, h, 0) for im, h in zip(images, holes)])
    assert lama.session.batches[1:] == [dict.fromkeys(lama.session.batches[0], 1)] * 3
    assert np.array_equal(many, alone)
    # inpaint: the views with holes in one call, pasted back
    holes[1] = False
    lama.session.batches.clear()
    result = inpaint(images, holes, lama, dilate=1)
    assert lama.session.batches == [dict.fromkeys(lama.session.batches[0], 2)]
    assert np.array_equal(result.images[1], images[1])
    for j in (0, 2):
        m = result.masks[j]
        assert np.array_equal(result.images[j][m], lama(images[j], m, 0)[m])
        assert np.array_equal(result.images[j][~m], images[j][~m])


def test_lama_fixed_batch_of_one_runs_view_by_view(tmp_path, photo, rng):
    path = export_onnx(_FourChannelLama(), (torch.zeros(1, 4, 64, 64),), ["input"], tmp_path / "lama.onnx",
                       {"input": {2: "h", 3: "w"}, "out": {2: "h", 3: "w"}})
    lama = make_inpainter(InpaintConfig(backend="lama", weights=str(path), device="cpu"))
    assert not lama.batched
    lama.session = _CountingSession(lama.session)
    images, holes = _views(photo, rng, 3)
    many = lama.fill_many(images, holes, np.zeros(3, int))
    assert lama.session.batches == [{"input": 1}] * 3
    for im, h, out in zip(images, holes, many):
        assert (out[h] == 64).all() and np.array_equal(out[~h], im[~h])  # rint(0.25 · 255) in the hole
    with pytest.raises(ShapeError, match="seeds"):
        lama.fill_many(images, holes, np.zeros(2, int))
    with pytest.raises(ShapeError, match="masks"):
        lama.fill_many(images, holes.astype(np.uint8), np.zeros(3, int))


def test_lama_with_a_batch_fixed_above_one_is_refused(tmp_path):
    path = export_onnx(_FourChannelLama(), (torch.zeros(2, 4, 64, 64),), ["input"], tmp_path / "lama.onnx")
    with pytest.raises(ModelError, match="batch dimension fixed at") as e:
        make_inpainter(InpaintConfig(backend="lama", weights=str(path), device="cpu"))
    assert "lama.onnx" in str(e.value) and "\n" not in str(e.value)


def _graph(path, inputs):
    vis = [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in inputs]
    out = helper.make_tensor_value_info("y", TensorProto.FLOAT, inputs[0][1])
    nodes = [helper.make_node("Identity", [inputs[0][0]], ["y"])]
    model = helper.make_model(helper.make_graph(nodes, "g", vis, [out]), opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def test_lama_bad_files(tmp_path):
    three = _graph(tmp_path / "three.onnx", [("a", [1, 3, 8, 8]), ("b", [1, 1, 8, 8]), ("c", [1, 1, 8, 8])])
    with pytest.raises(ModelError, match="3 inputs") as e:
        make_inpainter(InpaintConfig(backend="lama", weights=str(three), device="cpu"))
    assert "three.onnx" in str(e.value) and "\n" not in str(e.value)
    rgb_only = _graph(tmp_path / "rgb.onnx", [("x", [1, 3, 8, 8])])
    with pytest.raises(ModelError, match="4 channels"):
        make_inpainter(InpaintConfig(backend="lama", weights=str(rgb_only), device="cpu"))
    ambiguous = _graph(tmp_path / "amb.onnx", [("a", [1, 3, 8, 8]), ("b", [1, 3, 8, 8])])
    with pytest.raises(ModelError, match="cannot tell the mask input"):
        make_inpainter(InpaintConfig(backend="lama", weights=str(ambiguous), device="cpu"))
    text = tmp_path / "lama.onnx"
    text.write_text("weights? no")
    with pytest.raises(ModelError, match="not a loadable ONNX model"):
        make_inpainter(InpaintConfig(backend="lama", weights=str(text), device="cpu"))
    with pytest.raises(ModelError, match="no such model file"):
        make_inpainter(InpaintConfig(backend="lama", weights=str(tmp_path / "none.onnx"), device="cpu"))


def test_sd2_without_diffusers_is_one_clear_line(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "diffusers", None)  # as if the extra were not installed
    with pytest.raises(ModelError, match="needs diffusers") as e:
        make_inpainter(InpaintConfig(backend="sd2", weights=str(tmp_path / "sd2-inpainting")))
    assert "sd2-inpainting" in str(e.value) and "\n" not in str(e.value)


class _RecordingPipe:
    """Passes calls through to a diffusers pipeline, keeping their arguments."""

    def __init__(self, pipe):
        self.pipe, self.calls = pipe, []

    def __call__(self, **kwargs):
        self.calls.append(kwargs)
        return self.pipe(**kwargs)


def test_sd2_fill_many_is_one_pipeline_call_with_a_generator_per_view(tmp_path, photo, rng):
    """A tiny random SD2 inpainting pipeline (diffusers, CPU, float32): N views in one call, each
    view's noise from a generator seeded by its seed, so a view's output follows its own seed only
    and is the one it gets alone up to the last bits of the batched networks."""
    pytest.importorskip("diffusers")
    from anymatch_warp.stages.inpaint import Sd2Inpainter

    sd = Sd2Inpainter(save_tiny_sd2_inpainting(tmp_path), device="cpu", steps=2, prompt="a photo")
    sd.pipe = _RecordingPipe(sd.pipe)
    images, holes = _views(photo, rng, 3)  # 40×44: rounded to 40×48 for the latents, resized back
    seeds = np.array([3, 4, 5])
    many = sd.fill_many(images, holes, seeds)
    assert many.shape == images.shape and many.dtype == np.uint8
    (call,) = sd.pipe.calls
    assert call["prompt"] == ["a photo"] * 3 and len(call["image"]) == len(call["mask_image"]) == 3
    assert (call["height"], call["width"]) == (40, 48)
    assert [g.initial_seed() for g in call["generator"]] == [3, 4, 5]
    assert np.array_equal(sd.fill_many(images, holes, seeds), many)  # the same bytes again
    other = sd.fill_many(images, holes, np.array([9, 4, 5]))
    assert not np.array_equal(other[0], many[0]) and np.array_equal(other[1:], many[1:])
    alone = np.stack([sd(im, h, s) for im, h, s in zip(images, holes, seeds)])
    assert len(sd.pipe.calls) == 6 and all(len(c["generator"]) == 1 for c in sd.pipe.calls[3:])
    assert np.abs(alone.astype(int) - many).max() <= 2  # another seed's noise would differ by far more
    assert np.abs(other[0].astype(int) - many[0]).max() > 20


def test_bad_inputs_and_config(photo):
    rendered, holes = _rendered_with_hole(photo)
    op = make_inpainter(InpaintConfig())
    with pytest.raises(ShapeError, match="holes"):
        inpaint(rendered, holes.astype(np.uint8), op)
    with pytest.raises(ShapeError, match="holes"):
        inpaint(rendered, holes[:, :10], op)
    with pytest.raises(ShapeError, match="images"):
        inpaint(rendered[0], holes, op)
    with pytest.raises(ShapeError, match="seeds"):
        inpaint(rendered, holes, op, seeds=np.array([1, 2]))
    with pytest.raises(ConfigError, match="needs a local model path"):
        InpaintConfig(backend="lama")
    with pytest.raises(ConfigError, match="unknown keys"):
        InpaintConfig.from_dict({"radiu": 3})
    with pytest.raises(ConfigError, match="method"):
        InpaintConfig(method="fast")
