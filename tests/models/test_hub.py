"""Models by name (``hf:ORG/NAME[@REV][:FILE]``) with no network: tiny random-initialised models of
the real architectures saved in the Hugging Face cache layout (blobs named by the hub's hashes,
refs, snapshots of symlinks) in a temporary cache, loaded offline through the product code."""

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from anymatch_warp.cli import cli
from anymatch_warp.data.format import read_manifest
from anymatch_warp.errors import ConfigError, ModelError
from anymatch_warp.models import hub
from anymatch_warp.models.hub import (
    DEFAULT_DEPTH_MODEL,
    TRANSFORMERS,
    CorruptModel,
    HubRef,
    ModelNotCached,
    cached_model,
    card_licence,
    check_files,
    ensure_cached,
    file_kind,
    parse_hub_ref,
)
from tests.helpers import save_tiny_sd2_inpainting

LFS_SUFFIXES = (".safetensors", ".onnx", ".pt", ".pth", ".ckpt", ".bin")
COMMIT_A = "a" * 40
COMMIT_B = "b" * 40


def git_blob_sha1(data: bytes) -> str:
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def put_repo(cache: Path, repo_id: str, files: dict, *, commit: str = COMMIT_A, refs=("main",),
             licence: str | None = "apache-2.0") -> Path:
    """Lay ``files`` (relative path → bytes) out as huggingface_hub does: blobs named by sha256
    (LFS files) or git sha1 (small files), relative symlinks under snapshots/<commit>, refs."""
    folder = cache / ("models--" + repo_id.replace("/", "--"))
    if licence is not None:
        files = {"README.md": f"---\nlicense: {licence}\ntags: [depth]\n---\n# a tiny test model\n".encode(), **files}
    (folder / "blobs").mkdir(parents=True, exist_ok=True)
    for rel, data in files.items():
        blob = hashlib.sha256(data).hexdigest() if Path(rel).suffix in LFS_SUFFIXES else git_blob_sha1(data)
        (folder / "blobs" / blob).write_bytes(data)
        link = folder / "snapshots" / commit / rel
        link.parent.mkdir(parents=True, exist_ok=True)
        if not link.is_symlink():
            os.symlink(os.path.relpath(folder / "blobs" / blob, link.parent), link)
    (folder / "refs").mkdir(exist_ok=True)
    for name in refs:
        (folder / "refs" / name).write_text(commit)
    return folder / "snapshots" / commit


def folder_files(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


PREPROCESSOR = {"do_normalize": True, "do_pad": False, "do_rescale": True, "do_resize": True, "ensure_multiple_of": 14,
                "image_mean": [0.485, 0.456, 0.406], "image_processor_type": "DPTImageProcessor",
                "image_std": [0.229, 0.224, 0.225], "keep_aspect_ratio": True, "resample": 3,
                "rescale_factor": 0.00392156862745098, "size": {"height": 56, "width": 56}}


@pytest.fixture(scope="module")
def tiny_depth_anything(tmp_path_factory) -> dict:
    """The files of a Depth Anything (V2 architecture: DINOv2 backbone + DPT head) model at random
    initialisation, tiny: hidden size 32, 4 layers, 56 × 56 input; weights drawn with std 0.2 (not
    0.02) so the map varies, the last convolution made positive so every pixel has a disparity."""
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    backbone = Dinov2Config(image_size=56, patch_size=14, hidden_size=32, num_hidden_layers=4, num_attention_heads=2,
                            intermediate_size=64, out_indices=[1, 2, 3, 4], reshape_hidden_states=False,
                            initializer_range=0.2)
    config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32],
                                 fusion_hidden_size=16, head_hidden_size=8, initializer_range=0.2)
    torch.manual_seed(0)
    model = DepthAnythingForDepthEstimation(config).eval()
    with torch.no_grad():
        model.head.conv3.weight.abs_()
        model.head.conv3.bias.fill_(1.0)
    folder = tmp_path_factory.mktemp("tiny-da")
    model.save_pretrained(folder)
    (folder / "preprocessor_config.json").write_text(json.dumps(PREPROCESSOR))
    return folder_files(folder)


def photos(n: int, size: int) -> np.ndarray:
    import cv2
    import skimage.data

    ims = [skimage.data.astronaut(), skimage.data.chelsea(), skimage.data.coffee()]
    return np.stack([cv2.resize(ims[i % 3], (size, size), interpolation=cv2.INTER_AREA) for i in range(n)])


def one_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    return lines[0]


# ---- references --------------------------------------------------------------------------------


def test_references_parse_and_bad_ones_are_one_line_errors():
    assert parse_hub_ref("hf:depth-anything/Depth-Anything-V2-Small-hf") == HubRef(
        "depth-anything/Depth-Anything-V2-Small-hf", None, None)
    assert parse_hub_ref("hf:org/name@v1.0") == HubRef("org/name", "v1.0", None)
    assert parse_hub_ref("hf:org/name@refs/pr/3:sub/model.onnx") == HubRef("org/name", "refs/pr/3", "sub/model.onnx")
    assert parse_hub_ref("hf:org/name:model.onnx").text == "hf:org/name:model.onnx"
    for bad, why in [("hf:org", "ORG/NAME"), ("hf:org/na--me", "ORG/NAME"), ("hf:a/b/c", "ORG/NAME"),
                     ("hf:org/name@", "empty revision"), ("hf:org/name:", "empty file"),
                     ("hf:org/name:../x.onnx", "relative path"), ("hf:org/name:/abs.onnx", "relative path")]:
        with pytest.raises(ConfigError, match=why) as e:
            parse_hub_ref(bad)
        assert bad in str(e.value) and "\n" not in str(e.value)


def test_the_cache_location_follows_the_environment(monkeypatch, tmp_path):
    for var in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE", "HF_HOME", "XDG_CACHE_HOME"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert hub.hub_cache_dir() == tmp_path / ".cache" / "huggingface" / "hub"
    monkeypatch.setenv("HF_HOME", str(tmp_path / "home"))
    assert hub.hub_cache_dir() == tmp_path / "home" / "hub"
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "c"))
    assert hub.hub_cache_dir() == tmp_path / "c"
    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    assert not hub.hub_offline()
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert hub.hub_offline()


# ---- the cache ---------------------------------------------------------------------------------


def test_revisions_resolve_to_cached_commits(cache):
    kind = file_kind(".onnx")
    put_repo(cache, "org/net", {"model.onnx": b"onnx-a"}, commit=COMMIT_A, refs=("main",))
    put_repo(cache, "org/net", {"model.onnx": b"onnx-b"}, commit=COMMIT_B, refs=("v2",), licence=None)
    m = cached_model("hf:org/net", kind)
    assert m.commit == COMMIT_A and m.ref.filename == "model.onnx"  # the one .onnx file, picked
    assert m.path.read_bytes() == b"onnx-a" and m.label == f"hf:org/net@{COMMIT_A}:model.onnx"
    assert m.licence == "Apache-2.0"
    assert cached_model("hf:org/net@v2", kind).path.read_bytes() == b"onnx-b"
    assert cached_model(f"hf:org/net@{COMMIT_B}", kind).commit == COMMIT_B
    assert cached_model("hf:org/net@bbbbbbb", kind).commit == COMMIT_B  # a unique prefix
    assert cached_model("hf:org/net@v2", kind).licence is None


def test_a_revision_the_cache_does_not_hold_names_what_it_holds(cache):
    put_repo(cache, "org/net", {"model.onnx": b"x"}, commit=COMMIT_A)
    asked = "c" * 40
    with pytest.raises(ModelNotCached) as e:
        cached_model(f"hf:org/net@{asked}", file_kind(".onnx"))
    text = str(e.value)
    assert "\n" not in text and asked in text and f"main → {COMMIT_A[:12]}" in text
    assert f"anymatch-warp models fetch hf:org/net@{asked}" in text


def test_missing_and_offline_is_one_line_naming_the_model_and_the_fetch_command(cache):
    with pytest.raises(ModelNotCached) as e:
        ensure_cached("hf:org/absent", TRANSFORMERS)
    text = str(e.value)
    assert "\n" not in text and "hf:org/absent" in text and "anymatch-warp models fetch hf:org/absent" in text
    assert "HF_HUB_OFFLINE" in text


def test_a_snapshot_lacking_the_weights_is_not_cached(cache):
    put_repo(cache, "org/depth", {"config.json": b"{}"})
    with pytest.raises(ModelNotCached, match="lacks model.safetensors or model.safetensors.index.json"):
        cached_model("hf:org/depth", TRANSFORMERS)


def test_verification_finds_a_corrupt_file_and_names_it(cache):
    put_repo(cache, "org/net", {"model.onnx": b"good bytes", "notes.txt": b"small"})
    m = cached_model("hf:org/net:model.onnx", file_kind(".onnx"))
    assert [c.ok for c in check_files(m, include_card=True)] == [True, True]
    want = [{"path": "model.onnx", "size": 10, "sha256": hashlib.sha256(b"good bytes").hexdigest()}]
    assert m.record()["files"] == want
    blob = Path(os.path.realpath(m.path))
    blob.write_bytes(b"evil bytes")  # same size, other bytes
    (bad,) = [c for c in check_files(m) if not c.ok]
    assert bad.path == "model.onnx" and "does not match the hub's recorded" in bad.reason
    with pytest.raises(CorruptModel) as e:
        m.record()
    assert "model.onnx" in str(e.value) and "models fetch hf:org/net:model.onnx" in str(e.value)
    r = CliRunner().invoke(cli, ["models", "verify", "hf:org/net:model.onnx"])
    assert r.exit_code == 1 and "FAIL" in r.output and "model.onnx" in r.output


def test_git_sha1_blobs_of_small_files_are_checked_too(cache):
    snap = put_repo(cache, "org/depth", {"config.json": b'{"model_type": "dpt"}', "model.safetensors": b"w"})
    m = cached_model("hf:org/depth", TRANSFORMERS)
    checks = {c.path: c for c in check_files(m)}
    assert checks["config.json"].ok and len(checks["config.json"].blob) == 40
    Path(os.path.realpath(snap / "config.json")).write_bytes(b'{"model_type": "zoe"}')
    assert check_files(m)[0].ok is False


def test_licences_come_from_the_model_card(tmp_path):
    card = tmp_path / "README.md"
    for front, want in [("license: apache-2.0", "Apache-2.0"), ("license: cc-by-nc-4.0", "CC-BY-NC-4.0"),
                        ("license: other\nlicense_name: tiny-licence", "LicenseRef-tiny-licence"),
                        ("license: [mit, apache-2.0]", "MIT OR Apache-2.0"), ("tags: [x]", None)]:
        card.write_text(f"---\n{front}\n---\ntext\n")
        assert card_licence(card) == want
    assert hub.is_noncommercial("CC-BY-NC-4.0") and not hub.is_noncommercial("Apache-2.0")
    card.write_text("no front matter")
    assert card_licence(card) is None


def test_fetch_downloads_through_huggingface_hub_and_repairs_a_corrupt_blob(cache, monkeypatch):
    import huggingface_hub

    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    calls = []

    def fake_snapshot_download(repo_id, *, revision=None, cache_dir=None, allow_patterns=None, ignore_patterns=None):
        calls.append((repo_id, revision, list(allow_patterns)))
        folder = Path(cache_dir) / ("models--" + repo_id.replace("/", "--"))
        snap = folder / "snapshots" / COMMIT_A
        if not (snap / "model.onnx").exists():  # a fresh (or repaired) download
            return str(put_repo(Path(cache_dir), repo_id, {"model.onnx": b"weights"}))
        return str(snap)

    monkeypatch.setattr(huggingface_hub, "snapshot_download", fake_snapshot_download)
    monkeypatch.setattr(hub, "_remote_files", lambda ref: ["README.md", "model.onnx", "x.json"])
    m = ensure_cached("hf:org/net", file_kind(".onnx"))
    assert m.commit == COMMIT_A and m.ref.filename == "model.onnx" and m.licence == "Apache-2.0"
    assert calls == [("org/net", None, ["model.onnx", "README.md"])]
    Path(os.path.realpath(m.path)).write_bytes(b"damaged")
    m2 = hub.fetch("hf:org/net", file_kind(".onnx"))  # finds the bad blob, drops it, downloads again
    assert m2.path.read_bytes() == b"weights" and len(calls) == 3


def test_a_hub_that_cannot_be_reached_is_one_line_naming_the_fetch_command(cache, monkeypatch):
    import huggingface_hub
    from huggingface_hub.errors import LocalEntryNotFoundError

    def unreachable(*args, **kwargs):
        raise LocalEntryNotFoundError("An error happened while trying to locate the files on the Hub.\nSee details.")

    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    monkeypatch.setattr(huggingface_hub, "snapshot_download", unreachable)
    with pytest.raises(ModelNotCached, match="the hub cannot be reached") as e:
        ensure_cached("hf:org/absent", TRANSFORMERS)
    assert "\n" not in str(e.value) and "anymatch-warp models fetch hf:org/absent" in str(e.value)


def test_fetch_offline_is_refused_in_one_line(cache):
    with pytest.raises(ModelNotCached, match="HF_HUB_OFFLINE is set") as e:
        hub.fetch("hf:org/net", TRANSFORMERS)
    assert "\n" not in str(e.value)
    r = CliRunner().invoke(cli, ["models", "fetch", "hf:org/net"])
    assert r.exit_code == 2 and "anymatch-warp models fetch hf:org/net" in one_line(r.output)


# ---- safe loading ------------------------------------------------------------------------------


class RunsCodeWhenUnpickled:
    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def test_a_pickle_that_would_run_code_is_refused(cache, tmp_path):
    import torch

    from anymatch_warp.models.matchers import load_loftr
    from anymatch_warp.models.networks import InputSpec, load_network, register_architecture

    marker = tmp_path / "code-ran"
    evil = tmp_path / "evil.pt"
    torch.save({"weight": torch.zeros(1), "payload": RunsCodeWhenUnpickled(marker)}, evil)
    put_repo(cache, "org/evil", {"model.pt": evil.read_bytes()})
    register_architecture("test.Linear1", lambda: torch.nn.Linear(1, 1))
    with pytest.raises(ModelError, match="refused, the pickle would build objects other than tensors") as e:
        load_network("hf:org/evil", spec=InputSpec(), architecture="test.Linear1")
    assert "model.pt" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ModelError, match="refused"):
        load_loftr("hf:org/evil:model.pt")
    assert not marker.exists()


def test_repos_that_ship_code_or_only_pickles_are_refused(cache, tiny_depth_anything):
    from anymatch_warp.models.depth_estimation import DepthEstimator

    config = json.loads(tiny_depth_anything["config.json"])
    remote = dict(tiny_depth_anything, **{"config.json": json.dumps(
        dict(config, auto_map={"AutoModelForDepthEstimation": "modeling.Net"})).encode(), "modeling.py": b"import os"})
    put_repo(cache, "org/remote-code", remote)
    with pytest.raises(ModelError, match="ships its own model code.*refused") as e:
        DepthEstimator("hf:org/remote-code", device="cpu")
    assert "\n" not in str(e.value) and "hf:org/remote-code@" in str(e.value)
    pickled = {k: v for k, v in tiny_depth_anything.items() if k != "model.safetensors"}
    pickled["pytorch_model.bin"] = b"a pickle"
    put_repo(cache, "org/pickled", pickled)
    with pytest.raises(ModelNotCached, match="lacks model.safetensors"):
        DepthEstimator("hf:org/pickled", device="cpu")


def test_a_diffusers_pipeline_with_foreign_components_is_refused(tmp_path):
    (tmp_path / "model_index.json").write_text(json.dumps(
        {"_class_name": "StableDiffusionInpaintPipeline", "unet": ["diffusers", "UNet2DConditionModel"],
         "custom": ["my_package.pipes", "Thing"]}))
    with pytest.raises(ModelError, match="'custom' comes from 'my_package.pipes'.*refused"):
        hub.refuse_remote_code(tmp_path, "hf:org/sd")


# ---- Depth Anything by name --------------------------------------------------------------------


def test_depth_anything_by_name_estimates_depth_on_a_photo(cache, tiny_depth_anything):
    from anymatch_warp.stages.depth import DepthConfig, estimate_depth, make_depth_backend

    put_repo(cache, "tiny/depth", tiny_depth_anything)
    config = DepthConfig(backend="transformers", weights="hf:tiny/depth", device="cpu", max_batch=2)
    backend = make_depth_backend(config)
    assert backend.name == f"transformers-disparity:hf:tiny/depth@{COMMIT_A}"
    assert backend.net.dtype.is_floating_point and str(backend.net.dtype) == "torch.float32"  # fp32 on the CPU
    images = photos(3, 48)
    res = estimate_depth(images, backend)
    assert res.depth.shape == (3, 48, 48) and res.depth.dtype == np.float32
    assert np.all(res.depth >= 0) and np.all(res.depth <= 1) and np.allclose(res.depth.reshape(3, -1).max(1), 1)
    # D_r is 1/disparity normalised, disparities under 1% of the image's peak "no value" (0): the
    # network's output converted exactly as the depth stage converts any disparity
    raw = backend.net(images)
    valid = raw > 0.01 * raw.reshape(3, -1).max(1)[:, None, None]
    assert np.array_equal(res.depth > 0, valid) and valid.mean() > 0.5
    np.testing.assert_allclose((res.depth * res.scale[:, None, None])[valid], 1.0 / raw[valid], rtol=1e-5)
    assert len(np.unique(res.depth)) > 100  # a map, not a constant


def test_batched_torch_preprocessing_matches_the_image_processor(cache, tiny_depth_anything):
    import torch
    from transformers.models.dpt.image_processing_pil_dpt import DPTImageProcessorPil

    from anymatch_warp.models.depth_estimation import DepthEstimator

    snap = put_repo(cache, "tiny/depth", tiny_depth_anything)
    net = DepthEstimator("hf:tiny/depth", device="cpu")
    processor = DPTImageProcessorPil.from_pretrained(str(snap))
    for size in (40, 56, 100):
        images = photos(2, size)
        ours = net.preprocess(images)
        ref = processor(images=list(images), return_tensors="pt")["pixel_values"]
        assert ours.shape == ref.shape == (2, 3, 56, 56)
        diff = (ours - ref).abs()
        # one uint8 step is 1/255/0.225 = 0.017 here: the processor rounds its resized image to uint8
        assert diff.mean() < 0.01 and diff.max() < 0.25, (size, diff.mean(), diff.max())
        with torch.inference_mode():
            want = net.model(pixel_values=ref).predicted_depth
            got = net.model(pixel_values=ours).predicted_depth
        rel = ((got - want).abs().mean() / want.abs().mean()).item()
        assert rel < 0.02, (size, rel)  # the (random, so touchy) network's output agrees to 2% on average


def test_render_photos_by_hub_id_records_the_model(cache, tiny_depth_anything, tmp_path):
    put_repo(cache, "tiny/depth", tiny_depth_anything)
    folder = tmp_path / "photos"
    folder.mkdir()
    for i, im in enumerate(photos(2, 80)):
        Image.fromarray(im).save(folder / f"p{i}.jpg", quality=90)
    out = tmp_path / "out"
    r = CliRunner().invoke(cli, ["render", str(folder), str(out), "--size", "48", "--pairs-per-image", "1",
                                 "--eta", "0", "--modalities", "none", "--depth-model", "hf:tiny/depth"])
    assert r.exit_code == 0, r.output
    assert f"model: depth.weights: hf:tiny/depth@{COMMIT_A} (licence Apache-2.0)" in r.output
    rows = read_manifest(out)
    assert len(rows) == 2
    assert {row["backends"]["depth"] for row in rows} == {f"transformers-disparity:hf:tiny/depth@{COMMIT_A}"}
    prov = json.loads((out / "provenance.json").read_text())
    depth = prov["backends"]["depth"]
    assert depth["licence"] == "Apache-2.0" and depth["licence_source"] == "model card"
    (w,) = depth["weights"]
    assert w["model"] == "hf:tiny/depth" and w["commit"] == COMMIT_A and w["revision"] == "main"
    assert {f["path"]: f["sha256"] for f in w["files"]} == {
        name: hashlib.sha256(data).hexdigest() for name, data in tiny_depth_anything.items()}
    md = (out / "PROVENANCE.md").read_text()
    assert f"hf:tiny/depth@{COMMIT_A}" in md and "Apache-2.0 (model card)" in md
    assert hashlib.sha256(tiny_depth_anything["model.safetensors"]).hexdigest() in md


def test_plain_photos_use_the_default_model_from_the_cache(cache, tiny_depth_anything, tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    Image.fromarray(photos(1, 64)[0]).save(folder / "a.jpg")
    out = tmp_path / "out"
    args = ["render", str(folder), str(out), "--size", "32", "--pairs-per-image", "1", "--eta", "0",
            "--modalities", "none"]
    r = CliRunner().invoke(cli, args)  # offline, nothing cached: stops before any work
    assert r.exit_code == 2 and not out.exists()
    line = one_line(r.output)
    assert DEFAULT_DEPTH_MODEL in line and f"anymatch-warp models fetch {DEFAULT_DEPTH_MODEL}" in line
    put_repo(cache, DEFAULT_DEPTH_MODEL[3:], tiny_depth_anything, commit=COMMIT_B)
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    assert "photos without depth files: depth from" in r.output
    assert read_manifest(out)[0]["backends"]["depth"] == f"transformers-disparity:{DEFAULT_DEPTH_MODEL}@{COMMIT_B}"
    assert json.loads((out / "provenance.json").read_text())["backends"]["depth"]["weights"][0]["commit"] == COMMIT_B
    # the config records the commit: a rerun resumes; once main has moved, OUT holds another config's dataset
    config = json.loads((out / "config.json").read_text())["config"]
    assert config["depth"]["weights"] == f"{DEFAULT_DEPTH_MODEL}@{COMMIT_B}"
    assert CliRunner().invoke(cli, args).exit_code == 0
    put_repo(cache, DEFAULT_DEPTH_MODEL[3:], tiny_depth_anything, commit=COMMIT_A)
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 2 and "changed: depth.weights" in r.output.splitlines()[-1]


def test_render_stops_on_a_corrupt_cached_model_before_any_work(cache, tiny_depth_anything, tmp_path):
    snap = put_repo(cache, "tiny/depth", tiny_depth_anything)
    blob = Path(os.path.realpath(snap / "model.safetensors"))
    data = bytearray(blob.read_bytes())
    data[-1] ^= 1
    blob.write_bytes(bytes(data))
    folder = tmp_path / "photos"
    folder.mkdir()
    Image.fromarray(photos(1, 64)[0]).save(folder / "a.png")
    out = tmp_path / "out"
    r = CliRunner().invoke(cli, ["render", str(folder), str(out), "--size", "32", "--depth-model", "hf:tiny/depth"])
    assert r.exit_code == 2 and not out.exists()
    line = one_line(r.output)
    assert "model.safetensors" in line and "does not match the hub's recorded" in line


def test_models_commands_list_and_verify_the_cache(cache, tiny_depth_anything, tmp_path):
    put_repo(cache, DEFAULT_DEPTH_MODEL[3:], tiny_depth_anything)
    put_repo(cache, "org/nc-depth", tiny_depth_anything, licence="cc-by-nc-4.0")
    r = CliRunner().invoke(cli, ["models", "list"])
    assert r.exit_code == 0, r.output
    row = next(line for line in r.output.splitlines() if DEFAULT_DEPTH_MODEL in line)
    assert "Apache-2.0" in row and COMMIT_A[:12] in row and row.split()[-1] == "yes"
    config = tmp_path / "render.yaml"
    config.write_text("depth_model: hf:org/nc-depth\ninpaint: sd2\ninpaint_weights: hf:org/sd2-inpainting\n")
    r = CliRunner().invoke(cli, ["models", "list", "--config", str(config)])
    assert r.exit_code == 0, r.output
    nc = next(line for line in r.output.splitlines() if "hf:org/nc-depth" in line)
    assert "CC-BY-NC-4.0 (non-commercial)" in nc and nc.split()[-1] == "yes"
    assert next(line for line in r.output.splitlines() if "sd2-inpainting" in line).split()[-1] == "no"
    r = CliRunner().invoke(cli, ["models", "verify"])
    assert r.exit_code == 0, r.output
    assert sum(line.endswith(" ok") for line in r.output.splitlines()) == len(tiny_depth_anything) + 1  # + the card
    r = CliRunner().invoke(cli, ["models", "verify", "--config", str(config)])
    assert r.exit_code == 1 and "hf:org/sd2-inpainting" in r.output


def test_pinning_replaces_references_by_their_commits(cache, tiny_depth_anything):
    from anymatch_warp.run.job import RenderConfig
    from anymatch_warp.run.model_refs import model_needs, pin_config, resolve_models

    put_repo(cache, "tiny/depth", tiny_depth_anything)
    put_repo(cache, "org/lama", {"big-lama.onnx": b"graph"})
    config = RenderConfig.from_dict({"depth": {"weights": "hf:tiny/depth"},
                                     "inpaint": {"backend": "lama", "weights": "hf:org/lama"}})
    models = resolve_models(model_needs(config, "model"))
    pinned = pin_config(config, models)
    assert pinned.depth.weights == f"hf:tiny/depth@{COMMIT_A}"
    assert pinned.inpaint.weights == f"hf:org/lama@{COMMIT_A}:big-lama.onnx"
    assert pin_config(RenderConfig(), resolve_models(model_needs(RenderConfig(), "file"))) == RenderConfig()


# ---- the other networks by name ------------------------------------------------------------------


def test_loftr_by_hub_file(cache):
    import kornia.feature
    import torch

    from anymatch_warp.models.matchers import LoftrMatcher

    torch.manual_seed(0)
    ref = kornia.feature.LoFTR(pretrained=None).eval()
    import io

    buf = io.BytesIO()
    torch.save({"state_dict": ref.state_dict()}, buf)
    put_repo(cache, "org/loftr", {"loftr_outdoor.ckpt": buf.getvalue()}, licence="apache-2.0")
    m = LoftrMatcher("hf:org/loftr", device="cpu")
    assert m.name == f"loftr:hf:org/loftr@{COMMIT_A}:loftr_outdoor.ckpt"
    key = next(iter(ref.state_dict()))
    assert torch.equal(m.model.state_dict()[key], ref.state_dict()[key])


def test_lama_onnx_by_hub_id(cache, tmp_path):
    from onnx import TensorProto, helper

    from anymatch_warp.stages.inpaint import LamaInpainter

    x = helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 4, "H", "W"])
    y = helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, 3, "H", "W"])
    graph = helper.make_graph([helper.make_node("Slice", ["input", "s", "e", "a"], ["output"])], "lama", [x], [y], [
        helper.make_tensor("s", TensorProto.INT64, [1], [0]), helper.make_tensor("e", TensorProto.INT64, [1], [3]),
        helper.make_tensor("a", TensorProto.INT64, [1], [1])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    put_repo(cache, "org/lama-onnx", {"lama.onnx": model.SerializeToString()})
    lama = LamaInpainter("hf:org/lama-onnx", device="cpu")
    assert lama.name == f"lama:hf:org/lama-onnx@{COMMIT_A}:lama.onnx"
    image = photos(1, 32)[0]
    mask = np.zeros((32, 32), bool)
    mask[8:16, 8:16] = True
    out = lama(image, mask, 0)
    assert out.shape == image.shape and np.all(out[mask] == 0) and np.array_equal(out[~mask], image[~mask])


def test_sd2_inpainting_pipeline_by_hub_id(cache, tmp_path):
    """A Stable Diffusion inpainting pipeline of the SD2 layout (9-channel UNet, VAE, CLIP text
    encoder and tokenizer, DDIM), tiny and random, saved by diffusers and loaded by hub id."""
    pytest.importorskip("diffusers")
    from anymatch_warp.stages.inpaint import InpaintConfig, inpaint, make_inpainter

    save_tiny_sd2_inpainting(tmp_path)
    put_repo(cache, "tiny/sd2-inpainting", folder_files(tmp_path / "sd2"), licence="openrail++")
    m = cached_model("hf:tiny/sd2-inpainting", hub.DIFFUSERS)
    assert m.licence == "OpenRAIL++" and {"unet/diffusion_pytorch_model.safetensors", "model_index.json"} <= {
        f.path for f in m.files}
    sd = make_inpainter(InpaintConfig(backend="sd2", weights="hf:tiny/sd2-inpainting", sd_steps=1, device="cpu"))
    assert sd.name == f"sd2:hf:tiny/sd2-inpainting@{COMMIT_A}"
    images = photos(1, 32)
    holes = np.zeros((1, 32, 32), bool)
    holes[0, 10:20, 8:24] = True
    res = inpaint(images, holes, sd, dilate=1, seeds=np.array([3]))
    assert res.images.shape == images.shape and np.array_equal(res.images[~res.masks], images[~res.masks])
    assert not np.array_equal(res.images[res.masks], images[res.masks])


def test_roma_weights_by_hub_file_reach_romatch_as_state_dicts(cache, monkeypatch):
    """The full RoMa's wiring, with a stand-in romatch that records what the product code hands
    its constructor (RoMa's own ``weights=`` / ``dinov2_weights=`` state dicts, so romatch
    downloads nothing): the real architecture at random initialisation (VGG19-BN + DINOv2 ViT-L)
    takes minutes on this CPU; tests/models/test_romatch.py runs tiny RoMa through the real romatch."""
    import io
    import sys
    import types

    import torch

    from anymatch_warp.models.matchers import RomaMatcher

    got = {}

    def roma_outdoor(*, device, weights, dinov2_weights, coarse_res, upsample_res, use_custom_corr):
        got.update(weights=weights, dinov2=dinov2_weights, device=device, fused=use_custom_corr)
        return torch.nn.Identity()

    monkeypatch.setitem(sys.modules, "romatch", types.SimpleNamespace(roma_outdoor=roma_outdoor, roma_indoor=None))
    files = {}
    for name, value in (("roma_outdoor.pth", 1.0), ("dinov2_vitl14_pretrain.pth", 2.0)):
        buf = io.BytesIO()
        torch.save({"w": torch.full((2,), value)}, buf)
        files[name] = buf.getvalue()
    put_repo(cache, "org/roma", files, licence="mit")
    m = RomaMatcher("hf:org/roma:roma_outdoor.pth", "hf:org/roma:dinov2_vitl14_pretrain.pth", device="cpu")
    assert torch.equal(got["weights"]["w"], torch.ones(2)) and torch.equal(got["dinov2"]["w"], torch.full((2,), 2.0))
    assert got["device"] == "cpu" and got["fused"] is False  # the fused correlation is CUDA-only
    assert m.name == (f"roma:hf:org/roma@{COMMIT_A}:roma_outdoor.pth+"
                      f"hf:org/roma@{COMMIT_A}:dinov2_vitl14_pretrain.pth")


def test_a_local_transformers_folder_works_as_before_local_files(tiny_depth_anything, tmp_path):
    model = tmp_path / "my-depth-model"
    model.mkdir()
    for name, data in tiny_depth_anything.items():
        (model / name).write_bytes(data)
    folder = tmp_path / "photos"
    folder.mkdir()
    Image.fromarray(photos(1, 64)[0]).save(folder / "a.png")
    out = tmp_path / "out"
    r = CliRunner().invoke(cli, ["render", str(folder), str(out), "--size", "32", "--pairs-per-image", "1",
                                 "--eta", "0", "--modalities", "none", "--depth-model", str(model)])
    assert r.exit_code == 0, r.output
    assert read_manifest(out)[0]["backends"]["depth"] == "transformers-disparity:my-depth-model"
    depth = json.loads((out / "provenance.json").read_text())["backends"]["depth"]
    assert depth["licence"] == "undeclared" and depth["weights"][0]["path"] == str(model)
    assert depth["weights"][0]["sha256"] is not None
