"""The render job's batched engine (run/job.py): the same bytes whatever the batch size, the
number of threads and where the batch's arrays live (a network inpainter and a batched matcher
too, per source image, and on resume), and bad input in one image of a batch failing that image
only."""

import json
import shutil

import numpy as np
import pytest
import torch

from anymatch_warp.kernels.arrays import to_numpy
from anymatch_warp.models.matchers import BatchMatches, SiftMatcher
from anymatch_warp.run import job as job_module
from anymatch_warp.run.job import RenderConfig, Renderer
from anymatch_warp.stages.inpaint import masked_ground_truth
from tests.helpers import export_onnx, file_contents, sorted_rows

N_DEMO = 6


def config(batch_size: int, workers: int, device: str = "cpu", **options) -> RenderConfig:
    """demo renders of 48², 2 views each, every modality, SIFT verification at the paper's η (so
    some pairs are rejected), --overlap-max 0.95 (so some are filtered)."""
    return RenderConfig.from_dict({"size": 48, "pairs_per_image": 2, "overlap_max": 0.95, **options,
                                   "run": {"batch_size": batch_size, "workers": workers, "device": device}})


def render(out, cfg: RenderConfig, *, device_arrays: bool | None = None, n: int = N_DEMO):
    renderer = Renderer(f"demo:{n}", out, cfg)
    if device_arrays is not None:
        renderer.device_arrays = device_arrays
    result = renderer.run()
    assert result.failures == []
    return result


def same_dataset(a, b) -> None:
    fa, fb = file_contents(a), file_contents(b)
    assert fa and fa.keys() == fb.keys()
    for key in fa:
        assert fa[key] == fb[key], key
    for name in ("manifest.jsonl", "discarded.jsonl"):
        assert sorted_rows(a, name) == sorted_rows(b, name), name


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("batches") / "b1-w1"
    result = render(out, config(1, 1))
    s = result.stats
    assert s.pairs_written > 0 and s.rejected > 0 and s.filtered > 0  # every path of a pair is taken
    return out


@pytest.mark.parametrize(("batch_size", "workers"), [(1, 4), (3, 1), (3, 4), (8, 1), (8, 4)])
def test_the_same_bytes_whatever_the_batch_size_and_workers(reference, tmp_path, batch_size, workers):
    render(tmp_path / "out", config(batch_size, workers))
    same_dataset(reference, tmp_path / "out")


def test_the_same_bytes_with_the_batch_in_torch_tensors(reference, tmp_path):
    """The CUDA path (the batch kept in torch tensors from the views to the host copy), on the CPU."""
    render(tmp_path / "out", config(3, 2), device_arrays=True)
    same_dataset(reference, tmp_path / "out")


def test_mesh_events_and_opencv_inpainting_the_same_bytes_in_batches(tmp_path):
    """The per-view event source and a per-view inpainting backend (filled in the pool)."""
    options = {"events": {"source": "mesh"}, "inpaint": {"backend": "opencv"}, "modalities": ["event"]}
    render(tmp_path / "a", config(1, 1, **options), n=3)
    render(tmp_path / "b", config(3, 2, **options), n=3)
    same_dataset(tmp_path / "a", tmp_path / "b")
    render(tmp_path / "c", config(3, 2, **options), n=3, device_arrays=True)
    same_dataset(tmp_path / "a", tmp_path / "c")


class _BatchMeanLama(torch.nn.Module):
    """A 4-channel LaMa stand-in whose fill is the mean colour of its whole batch: a network whose
    output changes with the batch it computes, by far more than the last bits."""

    def forward(self, x):
        return x[:, :3] + x[:, 3:4] * x[:, :3].mean(dim=(0, 2, 3), keepdim=True)


@pytest.fixture(scope="module")
def lama_reference(tmp_path_factory):
    """A run with ``--inpaint lama`` on the batch-coupled export, batch size 1, one worker: its
    folder and options."""
    folder = tmp_path_factory.mktemp("lama")
    dynamic = {0: "n", 2: "h", 3: "w"}
    weights = export_onnx(_BatchMeanLama(), (torch.zeros(2, 4, 64, 64),), ["input"], folder / "batch-mean.onnx",
                          {"input": dynamic, "out": dynamic})
    options = {"inpaint": {"backend": "lama", "weights": str(weights)}}
    render(folder / "b1-w1", config(1, 1, **options))
    rows = [json.loads(line) for line in (folder / "b1-w1" / "manifest.jsonl").read_text().splitlines()]
    assert {r["backends"]["inpaint"] for r in rows} == {"lama:batch-mean.onnx"}
    # images with both views written: their fill is the mean over two views
    assert any(sum(r["sample_id"] == row["sample_id"] for r in rows) == 2 for row in rows)
    return folder / "b1-w1", options


@pytest.mark.parametrize(("batch_size", "workers", "device_arrays"), [(3, 1, None), (1, 2, None), (3, 2, None),
                                                                       (3, 2, True)])
def test_lama_the_same_bytes_whatever_the_batch_size_and_workers(lama_reference, tmp_path, batch_size, workers,
                                                                 device_arrays):
    """One network call per source image: a batch-coupled network gives the same bytes."""
    reference, options = lama_reference
    render(tmp_path / "out", config(batch_size, workers, **options), device_arrays=device_arrays)
    same_dataset(reference, tmp_path / "out")


def _forget_second_view_of_an_image(out) -> None:
    """Drop the manifest row of view 1 of an image with two written views, as a run killed
    between the two would have left it."""
    lines = (out / "manifest.jsonl").read_text().splitlines()
    rows = [json.loads(line) for line in lines]
    both = next(r["sample_id"] for r in rows if sum(x["sample_id"] == r["sample_id"] for x in rows) == 2)
    drop = next(k for k, r in enumerate(rows) if r["sample_id"] == both and r["view_index"] == 1)
    (out / "manifest.jsonl").write_text("".join(line + "\n" for k, line in enumerate(lines) if k != drop))


def test_lama_the_same_bytes_when_a_resumed_run_redoes_one_view_of_an_image(lama_reference, tmp_path):
    """A run killed after one view of an image was written: the rerun fills the other view with
    the finished one beside it, as the first run did."""
    reference, options = lama_reference
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    _forget_second_view_of_an_image(out)
    result = render(out, config(3, 2, **options))
    assert result.stats.pairs_written == 1
    same_dataset(reference, out)


def test_lama_a_batch_redone_image_by_image_the_same_bytes(lama_reference, tmp_path, monkeypatch):
    """The batch of 6 fails at scene-002's views and is redone image by image: the other images'
    network fills are the ones of a clean run."""
    reference, options = lama_reference
    _spoil_scene_2(monkeypatch)
    result = Renderer(f"demo:{N_DEMO}", tmp_path / "out", config(N_DEMO, 2, **options)).run()
    assert [f[1] for f in result.failures] == ["views"]
    good = {k: v for k, v in file_contents(reference).items() if "scene-002" not in k}
    assert good and file_contents(tmp_path / "out") == good


class _BatchShiftMatcher:
    """A batched matcher stand-in: SIFT's matches of each pair, their view-1 points moved by up to
    4 px in x by the mean colour of its whole batch of views 1: a matcher whose matches change
    with the batch it computes, by far more than the last bits."""

    name = "batch-shift"

    def __init__(self):
        self.sift = SiftMatcher()

    def match_batch(self, images0, images1) -> BatchMatches:
        views1 = to_numpy(images1)
        views0 = np.broadcast_to(to_numpy(images0), views1.shape)
        shift = 4.0 * (views1.mean(dtype=np.float64) / 255.0 * 40.0 % 1.0)
        found = [self.sift.match(a, b) for a, b in zip(views0, views1)]
        kpts0 = np.zeros((len(found), max(len(m) for m in found), 2), np.float32)
        valid = np.zeros(kpts0.shape[:2], bool)
        for b, m in enumerate(found):
            kpts0[b, : len(m)], valid[b, : len(m)] = m.kpts0, True
        kpts1 = kpts0 + np.float32([shift, 0.0])
        confidence = valid.astype(np.float32)
        return BatchMatches(*(torch.from_numpy(x) for x in (kpts0, kpts1, confidence, valid)))


def _use_batch_matcher(monkeypatch) -> None:
    load = job_module.load_backends

    def with_batch_matcher(config, depth_mode):
        backends = load(config, depth_mode)
        backends.matcher = _BatchShiftMatcher()
        backends.names["verify"] = backends.matcher.name
        return backends

    monkeypatch.setattr(job_module, "load_backends", with_batch_matcher)


MATCHER_OPTIONS = {"write_rejected": True}  # every verified pair in the manifest: its verdict compared


@pytest.fixture(scope="module")
def matcher_reference(tmp_path_factory):
    """A run verified by the batch-coupled matcher, batch size 1, one worker: its folder."""
    out = tmp_path_factory.mktemp("batch-matcher") / "b1-w1"
    with pytest.MonkeyPatch.context() as monkeypatch:
        _use_batch_matcher(monkeypatch)
        result = render(out, config(1, 1, **MATCHER_OPTIONS))
    assert result.stats.kept > 0 and result.stats.rejected > 0
    rows = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
    assert {r["backends"]["verify"] for r in rows} == {"batch-shift"}
    # images with both views verified: their matches are those of a batch of two
    assert any(sum(r["sample_id"] == row["sample_id"] for r in rows) == 2 for row in rows)
    return out


@pytest.mark.parametrize(("batch_size", "workers", "device_arrays"), [(3, 1, None), (1, 2, None), (3, 2, None),
                                                                       (3, 2, True)])
def test_batched_matcher_the_same_bytes_whatever_the_batch_size_and_workers(matcher_reference, tmp_path, monkeypatch,
                                                                            batch_size, workers, device_arrays):
    """One matcher call per source image: a batch-coupled matcher gives the same verdicts."""
    _use_batch_matcher(monkeypatch)
    render(tmp_path / "out", config(batch_size, workers, **MATCHER_OPTIONS), device_arrays=device_arrays)
    same_dataset(matcher_reference, tmp_path / "out")


def test_batched_matcher_the_same_bytes_when_a_resumed_run_redoes_one_view_of_an_image(matcher_reference, tmp_path,
                                                                                      monkeypatch):
    """A run killed after one view of an image was written: the rerun verifies the other view
    with the finished one beside it, as the first run did."""
    _use_batch_matcher(monkeypatch)
    out = tmp_path / "out"
    shutil.copytree(matcher_reference, out)
    _forget_second_view_of_an_image(out)
    result = render(out, config(3, 2, **MATCHER_OPTIONS))
    assert result.stats.pairs_written == 1
    same_dataset(matcher_reference, out)


def test_batched_matcher_a_batch_redone_image_by_image_the_same_bytes(matcher_reference, tmp_path, monkeypatch):
    """The batch of 6 fails at scene-002's views and is redone image by image: the other images'
    verdicts are the ones of a clean run."""
    _use_batch_matcher(monkeypatch)
    _spoil_scene_2(monkeypatch)
    result = Renderer(f"demo:{N_DEMO}", tmp_path / "out", config(N_DEMO, 2, **MATCHER_OPTIONS)).run()
    assert [f[1] for f in result.failures] == ["views"]
    good = {k: v for k, v in file_contents(matcher_reference).items() if "scene-002" not in k}
    assert good and file_contents(tmp_path / "out") == good
    assert sorted_rows(tmp_path / "out") == [r for r in sorted_rows(matcher_reference) if "scene-002" not in r]


@pytest.mark.gpu
def test_cuda_the_same_bytes_whatever_the_batch_size(tmp_path):
    render(tmp_path / "a", config(1, 1, device="cuda:0"))
    render(tmp_path / "b", config(4, 3, device="cuda:0"))
    same_dataset(tmp_path / "a", tmp_path / "b")


def _spoil_scene_2(monkeypatch):
    """scene-002's relative depth made NaN: its views fail."""
    prepare = job_module.prepare

    def spoiled(work, cfg, *, device):
        p = prepare(work, cfg, device=device)
        if work.key == "demo/scene-002":
            p.depth_rel = p.depth_rel * np.float32(np.nan)
        return p

    monkeypatch.setattr(job_module, "prepare", spoiled)


def test_bad_input_in_one_image_fails_that_image_only(reference, tmp_path, monkeypatch):
    """A depth map out of range in one image of a batch of 6: that image fails at the views (one
    line in failures.jsonl), the other five are written as in a clean run."""
    _spoil_scene_2(monkeypatch)
    result = Renderer(f"demo:{N_DEMO}", tmp_path / "out", config(N_DEMO, 2)).run()
    assert [(f[1], "\n" in f[2]) for f in result.failures] == [("views", False)]
    assert "depth_rel" in result.failures[0][2] and result.failures[0][0] == "demo:scene-002"
    rows = [json.loads(line) for line in (tmp_path / "out" / "failures.jsonl").read_text().splitlines()]
    assert [r["stage"] for r in rows] == ["views"]
    good = {k: v for k, v in file_contents(reference).items() if "scene-002" not in k}
    assert file_contents(tmp_path / "out") == good
    assert sorted_rows(tmp_path / "out") == [r for r in sorted_rows(reference) if "scene-002" not in r]


def test_masked_ground_truth_numpy_and_torch_agree_with_the_per_pixel_rule():
    import torch

    rng = np.random.default_rng(4)
    b, h, w = 3, 9, 11
    valid1 = rng.random((b, h, w)) < 0.7
    inpainted = rng.random((b, h, w)) < 0.2
    depth1 = rng.random((b, h, w)).astype(np.float32)
    corr1to0 = rng.uniform(-2, 12, (b, h, w, 2)).astype(np.float32)
    corr0to1 = rng.uniform(-3, 13, (b, h, w, 2)).astype(np.float32)
    corr0to1[0, 0, 0] = np.nan
    visible0 = rng.random((b, h, w)) < 0.8
    got = masked_ground_truth(valid1, inpainted, depth1, corr1to0, corr0to1, visible0)
    as_t = [torch.from_numpy(x) for x in (valid1, inpainted, depth1, corr1to0, corr0to1, visible0)]
    for a, t in zip(got, masked_ground_truth(*as_t)):
        np.testing.assert_array_equal(a, t.numpy())
    valid = valid1 & ~inpainted
    np.testing.assert_array_equal(got[0], valid)
    assert np.all(got[1][~valid] == 0) and np.all(got[1][valid] == depth1[valid])
    assert np.all(np.isnan(got[2][~valid])) and np.array_equal(got[2][valid], corr1to0[valid])
    for k, y, x in zip(*np.nonzero(visible0)):
        qx, qy = np.rint(corr0to1[k, y, x])
        expect = bool(0 <= qx < w and 0 <= qy < h and valid[k, int(qy), int(qx)])
        assert got[3][k, y, x] == expect
