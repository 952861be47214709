"""Provenance files, licence declarations, the exclude list and the pHash leakage check."""

import hashlib
import io
import json

import numpy as np
import pytest
from PIL import Image

from anymatch_warp.cli import render, render_config_from_context
from anymatch_warp.data.format import read_manifest
from anymatch_warp.errors import ConfigError, InputError, ShapeError
from anymatch_warp.hashing import path_sha256
from anymatch_warp.run.config import RenderConfig, RunConfig
from anymatch_warp.run.leakage import (
    HashedImage,
    centre_square,
    check_leakage,
    find_collisions,
    hamming,
    phash,
    read_exclude_list,
)
from anymatch_warp.run.provenance import (
    check_licences,
    input_list_sha256,
    provenance_markdown,
    weights_records,
)
from tests.helpers import invoke

TINY = ["--size", "40", "--pairs-per-image", "1", "--eta", "0", "--modalities", "none", "--workers", "1"]


def photo(name: str) -> np.ndarray:
    import skimage.data

    a = np.asarray(getattr(skimage.data, name)())
    return np.repeat(a[..., None], 3, 2) if a.ndim == 2 else a[..., :3]


def resized_jpeg(image: np.ndarray, scale: float, quality: int = 70) -> np.ndarray:
    h, w = image.shape[:2]
    im = Image.fromarray(image).resize((round(w * scale), round(h * scale)), Image.BILINEAR)
    buf = io.BytesIO()
    im.save(buf, "JPEG", quality=quality)
    return np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))


def rgbd_folder(root, photos: dict):
    """Photos with a ramp depth file beside each (NAME.depth.npy), so no depth model is needed."""
    for rel, image in photos.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(image).save(p)
        h, w = image.shape[:2]
        y = np.mgrid[:h, :w][0]
        np.save(p.with_name(p.stem + ".depth.npy"), (2.0 + y / h).astype(np.float32))
    return root


# ---- pHash -------------------------------------------------------------------------------------


def reference_phash(image64: np.ndarray) -> int:
    """float64 pHash of a 64×64 RGB image: luma, 2×2 means (= area resize to 32), DCT-II by its sum."""
    g = image64.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    small = g.reshape(32, 2, 32, 2).mean(axis=(1, 3))
    n = np.arange(32)
    dct = np.zeros((8, 8))
    for u in range(8):
        for v in range(8):
            dct[u, v] = np.sum(small * np.outer(np.cos(np.pi * u * (2 * n + 1) / 64),
                                                np.cos(np.pi * v * (2 * n + 1) / 64)))
    bits = (dct > np.median(dct)).ravel()
    return sum(1 << (63 - i) for i in range(64) if bits[i])


def test_phash_matches_a_float64_reference(rng):
    for _ in range(5):
        image = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
        assert phash(image) == reference_phash(image)
    smooth = np.clip(np.cumsum(rng.normal(size=(64, 64, 3)), axis=0) * 8 + 128, 0, 255).astype(np.uint8)
    assert phash(smooth) == reference_phash(smooth)
    assert 0 <= phash(smooth) < 2**64 and bin(phash(smooth)).count("1") <= 32  # half the bits > median, at most
    assert hamming(0b1011, 0b0110) == 3
    with pytest.raises(ShapeError, match=r"^image: expected \(H, W, 3\) or \(H, W\) uint8, got \(8, 8, 4\) uint8"):
        phash(np.zeros((8, 8, 4), np.uint8))
    with pytest.raises(ShapeError, match=r"^image: expected .* uint8, got \(8, 8, 3\) float32"):
        phash(np.zeros((8, 8, 3), np.float32))


def test_phash_of_a_resized_recompressed_copy_is_near_and_of_another_photo_far():
    a = photo("astronaut")
    copy = resized_jpeg(a, 0.37, quality=60)
    assert hamming(phash(a), phash(copy)) <= 4
    for other in ("coffee", "chelsea", "camera", "rocket"):
        assert hamming(phash(centre_square(a)), phash(centre_square(photo(other)))) > 16, other
    wide = photo("coffee")
    assert centre_square(wide).shape[:2] == (400, 400)
    assert np.array_equal(centre_square(wide), wide[:, 100:500])


# ---- leakage check ----------------------------------------------------------------------------


def test_leakage_between_folders_and_a_dataset(tmp_path):
    split_a = tmp_path / "train"
    split_a.mkdir()
    Image.fromarray(photo("astronaut")).save(split_a / "astronaut.png")
    Image.fromarray(photo("chelsea")).save(split_a / "cat.png")
    split_b = rgbd_folder(tmp_path / "test", {"x/copy.jpg": resized_jpeg(photo("astronaut"), 0.25),
                                               "rocket.png": photo("rocket"),
                                               "coffee.png": resized_jpeg(photo("coffee"), 0.2)})
    collisions, unreadable, sizes = check_leakage(split_a, split_b)
    assert sizes == (2, 3) and unreadable == []
    assert [(c.a.name, c.b.name) for c in collisions] == [("astronaut", "x/copy")]
    # the same check against a rendered dataset of split B (its image0.png crops)
    out = tmp_path / "ds"
    r = invoke("render", split_b, out, *TINY, "--size", "64")
    assert r.exit_code == 0, r.output
    r = invoke("leakage", split_a, out, "--write-exclude", tmp_path / "ex.txt")
    assert r.exit_code == 1 and "1 collisions" in r.output and "x/copy" in r.output
    lines = (tmp_path / "ex.txt").read_text().splitlines()
    assert len(lines) == 1 and lines[0].startswith("phash:")
    # the written list excludes the leaked photo from a rerender of split B
    r = invoke("render", split_b, tmp_path / "ds2", *TINY, "--size", "64", "--exclude", tmp_path / "ex.txt")
    assert r.exit_code == 0, r.output
    assert sorted(row["sample_id"] for row in read_manifest(tmp_path / "ds2")) == ["coffee", "rocket"]
    r = invoke("leakage", split_a, tmp_path / "ds2")
    assert r.exit_code == 0 and "0 collisions" in r.output
    # a shard-layout dataset: its image0 members are read from the shards
    r = invoke("render", split_b, tmp_path / "ds3", *TINY, "--size", "64", "--output.layout", "shards")
    assert r.exit_code == 0, r.output
    r = invoke("leakage", split_a, tmp_path / "ds3")
    assert r.exit_code == 1 and "1 collisions" in r.output and "x/copy" in r.output and "skipped" not in r.output
    assert find_collisions([HashedImage("a", "a", 0)], [HashedImage("b", "b", 2**64 - 1)],
                           threshold=64)[0].distance == 64
    assert find_collisions([], [HashedImage("b", "b", 1)]) == []


# ---- exclude lists ----------------------------------------------------------------------------


def test_exclude_list_by_path_sha256_and_phash(tmp_path):
    src = rgbd_folder(tmp_path / "in", {
        "a.png": resized_jpeg(photo("astronaut"), 0.125, 95), "sub/b.png": resized_jpeg(photo("chelsea"), 0.2, 95),
        "c.png": resized_jpeg(photo("coffee"), 0.15, 95), "d.png": resized_jpeg(photo("rocket"), 0.15, 95),
        "e.png": resized_jpeg(photo("camera"), 0.15, 95),
    })
    c_sha = hashlib.sha256((src / "c.png").read_bytes()).hexdigest()
    d_near = phash(centre_square(resized_jpeg(photo("rocket"), 0.5, 50)))  # a different file of the same photo
    ex = tmp_path / "exclude.txt"
    ex.write_text(f"# leaked from the test split\nsub/b.png\n\nsha256:{c_sha}\n{d_near:016x}  # rocket\n")
    parsed = read_exclude_list(ex)
    assert parsed.paths == {"sub/b.png": 2} and parsed.sha256 == {c_sha: 4} and parsed.phashes == {d_near: 5}
    out = tmp_path / "out"
    r = invoke("render", src, out, *TINY, "--exclude", ex)
    assert r.exit_code == 0, r.output
    assert sorted(row["sample_id"] for row in read_manifest(out)) == ["a", "e"]
    fails = [json.loads(line) for line in (out / "failures.jsonl").read_text().splitlines()]
    want = [("b.png", "exclude"), ("c.png", "exclude"), ("d.png", "exclude")]
    assert sorted((f["source"].split("/")[-1], f["stage"]) for f in fails) == want
    assert any("line 4 (sha256)" in f["reason"] for f in fails) and any("pHash" in f["reason"] for f in fails)
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["counts"]["excluded"] == 3 and prov["counts"]["failed"] == 0
    assert prov["exclude"]["sha256"] == hashlib.sha256(ex.read_bytes()).hexdigest()
    assert prov["inputs"]["sha256"] == input_list_sha256(["a", "e"])
    assert "excluded" in r.output
    # an absolute path and a sample id without suffix work too; a missing list is an input error
    ex.write_text(f"{(src / 'a.png').resolve()}\ne\n")
    r = invoke("render", src, tmp_path / "out2", *TINY, "--exclude", ex)
    assert r.exit_code == 0
    assert sorted(row["sample_id"] for row in read_manifest(tmp_path / "out2")) == ["c", "d", "sub/b"]
    with pytest.raises(InputError, match="cannot read the exclude list"):
        read_exclude_list(tmp_path / "missing.txt")
    r = invoke("render", src, tmp_path / "out3", *TINY, "--exclude", tmp_path / "missing.txt")
    assert r.exit_code == 2 and "exclude list" in r.output


# ---- provenance -------------------------------------------------------------------------------


def tiny_onnx_depth(path):
    """A tiny ONNX 'depth network' built here: disparity = 4 + mean of the normalised input."""
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, 28, 28])
    y = helper.make_tensor_value_info("disparity", TensorProto.FLOAT, ["N", 1, 28, 28])
    four = helper.make_tensor("four", TensorProto.FLOAT, [], [4.0])
    graph = helper.make_graph([helper.make_node("ReduceMean", ["image"], ["m"], axes=[1], keepdims=1),
                               helper.make_node("Add", ["m", "four"], ["disparity"])], "tiny", [x], [y], [four])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, path)
    return path


def licences_of(*options: str) -> dict:
    """The licences the render command's ``--licence`` options declare."""
    ctx = render.make_context("render", ["demo:1", "out", *(w for o in options for w in ("--licence", o))])
    return render_config_from_context(ctx, None).run.licences


def test_licences_are_checked():
    assert licences_of("inpaint=CreativeML-OpenRAIL-M", "depth = Apache-2.0 ") == {
        "inpaint": "CreativeML-OpenRAIL-M", "depth": "Apache-2.0"}
    assert check_licences({"verify": "MIT OR Apache-2.0"}) == {"verify": "MIT OR Apache-2.0"}
    with pytest.raises(ConfigError, match="STAGE=SPDX"):
        licences_of("inpaint")
    with pytest.raises(ConfigError, match="unknown stage 'inpainting'"):
        licences_of("inpainting=MIT")
    with pytest.raises(ConfigError, match="SPDX"):
        check_licences({"depth": "see the website"})
    with pytest.raises(ConfigError, match="licences"):
        RunConfig(licences={"sonar": "MIT"})
    config = RenderConfig(run=RunConfig(licences={"depth": "MIT"}))
    assert "run" not in config.output_options() and config.run_options()["licences"] == {"depth": "MIT"}  # run-only


def test_weights_hash_of_a_file_and_of_a_folder(tmp_path):
    f = tmp_path / "w.bin"
    f.write_bytes(b"weights" * 1000)
    assert path_sha256(f) == hashlib.sha256(f.read_bytes()).hexdigest()
    d = tmp_path / "sd2"
    (d / "unet").mkdir(parents=True)
    (d / "model_index.json").write_text("{}")
    (d / "unet" / "w.bin").write_bytes(b"xyz")
    lines = "".join(f"{rel}\t{hashlib.sha256(data).hexdigest()}\n" for rel, data in
                    (("model_index.json", b"{}"), ("unet/w.bin", b"xyz")))
    assert path_sha256(d) == hashlib.sha256(lines.encode()).hexdigest()
    (d / "unet" / "w.bin").write_bytes(b"xyZ")
    assert path_sha256(d) != hashlib.sha256(lines.encode()).hexdigest()


def test_provenance_of_a_run_with_a_model(tmp_path):
    model = tiny_onnx_depth(tmp_path / "tiny.onnx")
    photos = tmp_path / "photos"
    photos.mkdir()
    Image.fromarray(photo("astronaut")).resize((64, 64)).save(photos / "a.png")
    Image.fromarray(photo("coffee")).resize((96, 64)).save(photos / "b.png")
    out = tmp_path / "out"
    args = [photos, out, *TINY, "--depth-model", model, "--depth-input-size", "28", "--seed", "5"]
    r = invoke("render", *args)
    assert r.exit_code == 0, r.output
    prov = json.loads((out / "provenance.json").read_text())
    depth = prov["backends"]["depth"]
    assert depth["weights"] == [{"path": str(model), "sha256": hashlib.sha256(model.read_bytes()).hexdigest()}]
    assert depth["licence"] == "undeclared" and not depth["licence_declared"]
    assert prov["backends"]["inpaint"]["licence"] == "Apache-2.0" and prov["backends"]["inpaint"]["weights"] == []
    assert prov["seed"] == 5 and prov["status"] == "complete"
    assert prov["inputs"]["sha256"] == input_list_sha256(["a", "b"]) == hashlib.sha256(b"a\nb\n").hexdigest()
    assert prov["counts"] == {"pairs": 2, "kept": 2, "rejected": 0, "filtered": 0, "failed": 0, "excluded": 0}
    assert prov["versions"]["warp-lang"] and "ir" not in prov["backends"]  # stages not run are absent
    md = (out / "PROVENANCE.md").read_text()
    assert "undeclared — declare it with --licence" in md and hashlib.sha256(model.read_bytes()).hexdigest() in md
    assert md == provenance_markdown(prov)
    # a rerun with a declared licence (run-only: resumes) updates the provenance, counts included
    cfg = tmp_path / "c.yaml"
    cfg.write_text("licences: {inpaint: MIT}\n")
    r = invoke("render", *args, "--licence", "depth=Apache-2.0", "--config", cfg)
    assert r.exit_code == 0, r.output
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["backends"]["depth"]["licence"] == "Apache-2.0" and prov["backends"]["depth"]["licence_declared"]
    assert prov["backends"]["inpaint"]["licence"] == "MIT"
    assert prov["counts"]["pairs"] == 2
    r = invoke("render", *args, "--licence", "depth")
    assert r.exit_code == 2 and "STAGE=SPDX" in r.output


def test_versions_without_distribution_metadata(monkeypatch):
    """A library unpacked onto the path (no dist-info) still reports its module's __version__."""
    import importlib.metadata

    import warp as wp

    from anymatch_warp.run.job import package_versions

    real = importlib.metadata.version

    def version(dist):
        if dist in ("warp-lang", "numpy"):
            raise importlib.metadata.PackageNotFoundError(dist)
        return real(dist)

    monkeypatch.setattr(importlib.metadata, "version", version)
    got = package_versions()
    assert got["warp-lang"] == wp.__version__ and got["numpy"] == np.__version__
    assert got["torch"] == real("torch")


def test_weights_records_follow_the_nested_config(tmp_path):
    net = tmp_path / "normals.onnx"
    net.write_bytes(b"net")
    config = RenderConfig.from_dict({"modalities": "normal,ir",
                                     "normal": {"backend": "network", "network": {"path": str(net)}},
                                     "inpaint": {"backend": "opencv", "weights": str(net)},
                                     "depth": {"weights": str(net)}})
    recs = weights_records(config, "model")
    assert recs["normal"] == [{"path": str(net), "sha256": hashlib.sha256(b"net").hexdigest()}]
    assert recs["inpaint"] == [] and recs["ir"] == []  # OpenCV loads no weights; the IR heuristic neither
    assert recs["depth"][0]["path"] == str(net) and weights_records(config, "file")["depth"] == []
