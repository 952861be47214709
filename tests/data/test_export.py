"""anymatch_warp.data.export: LoFTR and RoMa scene-info indices, read back the way their training code
reads them (LoFTR ``src/datasets/megadepth.py``, RoMa ``romatch/datasets/megadepth.py``)."""

import json
import os
import sys

import cv2
import numpy as np
import pytest
from PIL import Image

from anymatch_warp.data.export import DEPTH_SCALE, describe_export, export_loftr, export_roma
from anymatch_warp.errors import ConfigError
from tests.data.pair_dataset import write_pair_dataset
from tests.helpers import invoke

h5py = pytest.importorskip("h5py")


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    root = tmp_path_factory.mktemp("out")
    rows = write_pair_dataset(root, np.random.default_rng(11), n_pairs=5,
                              modalities_of=lambda k: ("ir", "event") if k != 2 else ("event",),
                              row_of=lambda k: {"kept": k != 1})
    return root, {r["pair_id"]: r for r in rows}


def _meta(root, row):
    return json.loads((root / row["files"]["meta"]).read_text())


def _loftr_pairs(npz_path, root, min_overlap_score=0.0):
    """What LoFTR's MegaDepthDataset takes from one scene (EfficientLoFTR reads the same keys), read
    as it reads it: np.load, then ``del`` of pair_infos (tests/third_party runs the class itself)."""
    scene_info = np.load(npz_path, allow_pickle=True)
    pair_infos = scene_info["pair_infos"].copy()
    del scene_info["pair_infos"]
    pair_infos = [p for p in pair_infos if p[1] > min_overlap_score]
    for (idx0, idx1), overlap_score, central_matches in pair_infos:
        T0, T1 = scene_info["poses"][idx0], scene_info["poses"][idx1]
        yield {
            "image0": cv2.imread(os.path.join(root, scene_info["image_paths"][idx0]), cv2.IMREAD_GRAYSCALE),
            "depth1": np.array(h5py.File(os.path.join(root, scene_info["depth_paths"][idx1]), "r")["depth"]),
            "depth0": np.array(h5py.File(os.path.join(root, scene_info["depth_paths"][idx0]), "r")["depth"]),
            "K0": scene_info["intrinsics"][idx0].copy().reshape(3, 3),
            "K1": scene_info["intrinsics"][idx1].copy().reshape(3, 3),
            "T_0to1": np.matmul(T1, np.linalg.inv(T0))[:4, :4],
            "pair_names": (scene_info["image_paths"][idx0], scene_info["image_paths"][idx1]),
            "overlap": overlap_score,
            "central_matches": central_matches,
        }


def _pair_id(path):
    return path.split("/")[-2]


def test_loftr_index_agrees_with_manifest(out):
    root, rows = out
    result = export_loftr(root, modalities=("rgb", "ir", "event"), pairs_per_scene=2)
    assert result.list_path == root / "index" / "loftr" / "train_list.txt"
    names = result.list_path.read_text().split()
    assert names == [p.stem for p in result.scenes]
    # kept pairs p000, p002, p003, p004; p002 has no IR
    assert result.pairs_per_modality == {"rgb": 4, "ir": 3, "event": 4}
    assert names == ["anymatch_rgb_0000", "anymatch_rgb_0001", "anymatch_ir_0000", "anymatch_ir_0001",
                     "anymatch_event_0000", "anymatch_event_0001"]
    assert result.depth_files == 8
    seen = {"rgb": [], "ir": [], "event": []}
    for name in names:
        modality = name.split("_")[1]
        for pair in _loftr_pairs(result.dest / "scene_info" / f"{name}.npz", str(root)):
            pid = _pair_id(pair["pair_names"][0])
            seen[modality].append(pid)
            row, meta = rows[pid], _meta(root, rows[pid])
            assert pair["pair_names"] == (row["files"]["image0" if modality == "rgb" else f"image0_{modality}"],
                                          row["files"]["image1"])
            np.testing.assert_allclose(pair["K0"], meta["K0"], rtol=1e-12)
            np.testing.assert_allclose(pair["K1"], meta["K1"], rtol=1e-12)
            # the world scaled by DEPTH_SCALE: rotation kept, translation and depth scaled
            T = np.array(meta["T_0to1"])
            np.testing.assert_allclose(pair["T_0to1"][:3, :3], T[:3, :3], atol=1e-12)
            np.testing.assert_allclose(pair["T_0to1"][:3, 3], T[:3, 3] * DEPTH_SCALE, rtol=1e-12)
            assert pair["overlap"] == pytest.approx(min(row["overlap0"], row["overlap1"]))
            for view in "01":
                depth = np.load(root / row["files"][f"depth{view}"]).astype(np.float64)
                np.testing.assert_array_equal(pair[f"depth{view}"], (depth * DEPTH_SCALE).astype(np.float32))
            assert pair["image0"].shape == pair["depth0"].shape
            # the central match is a ground-truth match: view-1 pixel (x1, y1) has source (x0, y0)
            x0, y0, x1, y1 = pair["central_matches"][0]
            corr = np.load(root / row["files"]["corr1to0"])
            np.testing.assert_allclose(corr[int(y1), int(x1)], (x0, y0))
    assert seen == {"rgb": ["p000", "p002", "p003", "p004"], "ir": ["p000", "p003", "p004"],
                    "event": ["p000", "p002", "p003", "p004"]}
    # LoFTR's overlap filter (strictly greater) applies to our overlap scores
    scene = result.dest / "scene_info" / "anymatch_rgb_0000.npz"
    cut = min(min(rows[p]["overlap0"], rows[p]["overlap1"]) for p in ("p000", "p002"))
    assert len(list(_loftr_pairs(scene, str(root), cut))) == 1
    assert "4 scene" not in describe_export(result) and "6 scene(s)" in describe_export(result)


def test_roma_index_agrees_with_manifest_and_its_pixel_convention(out):
    root, rows = out
    result = export_roma(root, pair_filter={"kept": None}, pairs_per_scene=10)
    assert result.scenes == [root / "prep_scene_info" / "anymatch_rgb_0000.npy"] and result.list_path is None
    info = np.load(result.scenes[0], allow_pickle=True).item()
    assert set(info) == {"image_paths", "depth_paths", "intrinsics", "poses", "pairs", "overlaps", "depth_scale"}
    assert info["depth_scale"] == DEPTH_SCALE
    assert info["pairs"].shape == (5, 2) and info["overlaps"].shape == (5,)
    # RoMa's own filtering and reading
    threshold = (info["overlaps"] > 0.0) & (info["overlaps"] < 1.0)
    assert threshold.all()
    for (idx1, idx2), overlap in zip(info["pairs"], info["overlaps"]):
        T_1to2 = np.matmul(info["poses"][idx2], np.linalg.inv(info["poses"][idx1]))[:4, :4]
        im_A = Image.open(os.path.join(root, info["image_paths"][idx1]))
        depth_B = np.array(h5py.File(os.path.join(root, info["depth_paths"][idx2]), "r")["depth"])
        pid = _pair_id(info["image_paths"][idx1])
        row, meta = rows[pid], _meta(root, rows[pid])
        assert overlap == pytest.approx(min(row["overlap0"], row["overlap1"]))
        np.testing.assert_allclose(T_1to2[:3, :3], np.array(meta["T_0to1"])[:3, :3], atol=1e-12)
        np.testing.assert_allclose(T_1to2[:3, 3], np.array(meta["T_0to1"])[:3, 3] * DEPTH_SCALE, rtol=1e-12)
        assert im_A.size == (depth_B.shape[1], depth_B.shape[0]) and im_A.mode == "RGB"
        K_A, K_B = info["intrinsics"][idx1].reshape(3, 3), info["intrinsics"][idx2].reshape(3, 3)
        np.testing.assert_allclose(K_A[:2, 2], np.array(meta["K0"])[:2, 2] + 0.5)
        # RoMa's frame (pixel (i, j) centred at (j + .5, i + .5)): depth of view B reprojected
        # with its intrinsics lands on the ground-truth source pixel + 0.5 in view A
        corr = np.load(root / row["files"]["corr1to0"])
        ys, xs = np.nonzero(np.isfinite(corr).all(-1) & (depth_B > 0))
        rays = np.linalg.inv(K_B) @ np.c_[xs + 0.5, ys + 0.5, np.ones(len(xs))].T
        X = np.linalg.inv(T_1to2) @ np.r_[rays * depth_B[ys, xs], np.ones((1, len(xs)))]
        p = K_A @ X[:3]
        err = np.linalg.norm((p[:2] / p[2]).T - (corr[ys, xs] + 0.5), axis=1)
        assert len(err) > 300 and np.percentile(err, 99) < 0.05


def test_indices_name_no_numpy_internal_module(out, tmp_path):
    """numpy 2 pickles arrays through numpy._core, which numpy < 1.26 cannot import; the indices
    rebuild their arrays through numpy.array, so they load under either."""
    root, _ = out
    loftr = export_loftr(root, dest=tmp_path / "l")
    roma = export_roma(root, dest=tmp_path / "r")
    for path in (*loftr.scenes, *roma.scenes):
        data = path.read_bytes()
        assert b"_core" not in data and b"numpy.core" not in data and b"cnumpy\narray\n" in data
    info = np.load(roma.scenes[0], allow_pickle=True).item()
    assert info["pairs"].dtype == np.int64 and info["intrinsics"].dtype == np.float64
    assert info["image_paths"].dtype == object and isinstance(info["depth_scale"], float)
    scene = np.load(loftr.scenes[0], allow_pickle=True)
    assert isinstance(scene, dict) and scene["poses"].shape == (8, 4, 4)
    assert scene["pair_infos"][0][0].dtype == np.int64 and scene["pair_infos"][0][2].dtype == np.float32


def test_depth_files_are_reused_and_refreshed(out, tmp_path):
    root, rows = out
    export_loftr(root, dest=tmp_path / "a")
    again = export_loftr(root, dest=tmp_path / "b")
    assert again.depth_files == 0
    npy = root / rows["p003"]["files"]["depth0"]
    h5 = npy.with_suffix(".h5")  # made older than the pair's files: stale
    stat = npy.stat()
    os.utime(h5, ns=(stat.st_atime_ns, stat.st_mtime_ns - 10**9 * 100))
    assert export_roma(root, dest=tmp_path / "c").depth_files == 2  # both views of p003
    assert not list(root.rglob("*.tmp*"))
    # another scale rewrites them all, and records itself in the index and the depth files
    other = export_loftr(root, dest=tmp_path / "d", depth_scale=1.0)
    assert other.depth_files == 8 and other.depth_scale == 1.0 and "×1" in describe_export(other)
    assert np.load(other.scenes[0], allow_pickle=True)["depth_scale"] == 1.0
    with h5py.File(root / rows["p003"]["files"]["depth0"].replace(".npy", "_x1.h5"), "r") as f:
        assert f["depth"].attrs["depth_scale"] == 1.0
        np.testing.assert_array_equal(f["depth"][()], np.load(npy))
    # ... into files of their own: the default scale's files stay current
    assert export_loftr(root, dest=tmp_path / "e").depth_files == 0


def test_paths_relative_to_another_data_root(out, tmp_path):
    root, rows = out
    data_root = tmp_path / "elsewhere"
    data_root.mkdir()
    result = export_loftr(root, dest=tmp_path / "idx", data_root=data_root,
                          pair_filter={"kept": True, "overlap0": (0.0, 1.0)})
    info = np.load(result.scenes[0], allow_pickle=True)
    for rel in info["image_paths"]:
        assert not os.path.isabs(rel) and os.path.isfile(os.path.join(data_root, rel))
    assert (os.path.realpath(os.path.join(data_root, info["image_paths"][0]))
            == os.path.realpath(root / rows["p000"]["files"]["image0"]))


def test_bad_options(out, monkeypatch):
    root, _ = out
    for kwargs, message in (({"modalities": ("thermal",)}, r"^modalities: expected distinct names .*got \['thermal'\]"),
                            ({"modalities": ()}, r"^modalities: .*got \[\]"),
                            ({"modalities": ("ir", "ir")}, r"^modalities: .*got \['ir', 'ir'\]"),
                            ({"pairs_per_scene": 0}, "^pairs_per_scene: .*got 0"),
                            ({"scene_prefix": "a/b"}, "^scene_prefix: .*got 'a/b'"),
                            ({"scene_prefix": ""}, "^scene_prefix: .*got ''"),
                            ({"pair_filter": {"overlap": (0, 1)}}, r"^filter: unknown keys \['overlap'\]"),
                            ({"depth_scale": 0.0}, "^depth_scale: expected a finite number > 0, got 0.0"),
                            ({"depth_scale": float("nan")}, "^depth_scale: .*got nan")):
        with pytest.raises(ConfigError, match=message):
            export_loftr(root, **kwargs)
    monkeypatch.setitem(sys.modules, "h5py", None)
    with pytest.raises(ConfigError, match="h5py"):
        export_roma(root)


def test_webdataset_shards(out, tmp_path):
    import io
    import tarfile

    from anymatch_warp.data.export import export_webdataset

    root, rows = out
    kept = [pid for pid, r in rows.items() if r["kept"]]
    result = export_webdataset(root, tmp_path / "wds", pairs_per_shard=2)
    assert result.kind == "shard" and len(result.scenes) == 2  # 4 kept pairs in shards of 2
    listing = json.loads(result.list_path.read_text())
    assert listing["pairs"] == 4 and [s["pairs"] for s in listing["shards"]] == [2, 2]
    samples = {}
    for shard in result.scenes:
        with tarfile.open(shard) as archive:
            for member in archive.getmembers():
                key, name = member.name.split(".", 1)  # WebDataset's split: the key ends at the first dot
                samples.setdefault(key, {})[name] = archive.extractfile(member).read()
    assert sorted(samples) == sorted(kept)
    for pid in kept:
        row = rows[pid]
        sample = samples[pid]
        assert set(sample) == {os.path.basename(rel) for rel in row["files"].values()} | {"manifest.json"}
        for rel in row["files"].values():
            assert sample[os.path.basename(rel)] == (root / rel).read_bytes()
        assert json.loads(sample["manifest.json"])["pair_id"] == pid
        np.testing.assert_array_equal(np.load(io.BytesIO(sample["corr1to0.npy"])),
                                      np.load(root / row["files"]["corr1to0"]))
    again = export_webdataset(root, tmp_path / "wds2", pairs_per_shard=2)
    assert [p.read_bytes() for p in again.scenes] == [p.read_bytes() for p in result.scenes]
    everything = export_webdataset(root, tmp_path / "all", pair_filter={"kept": None}, pairs_per_shard=100)
    assert json.loads(everything.list_path.read_text())["pairs"] == 5 and "shard(s)" in describe_export(everything)
    with pytest.raises(ConfigError, match="^pairs_per_shard: .*got 0"):
        export_webdataset(root, tmp_path / "bad", pairs_per_shard=0)


def test_export_command(out, tmp_path):
    root, rows = out
    r = invoke("export", root, "--format", "wds", "--dest", tmp_path / "w", "--include-rejected")
    assert r.exit_code == 0, r.output
    assert "1 shard(s)" in r.output and json.loads((tmp_path / "w" / "shards.json").read_text())["pairs"] == 5
    r = invoke("export", root, "--format", "loftr", "--dest", tmp_path / "l", "--modalities", "rgb,ir")
    assert r.exit_code == 0, r.output
    # one scene per modality; kept pairs only: rgb in the 4 kept pairs, ir in the 3 of them that have it
    assert (tmp_path / "l" / "train_list.txt").read_text().split() == ["anymatch_rgb_0000", "anymatch_ir_0000"]
    assert "rgb: 4, ir: 3 pairs" in r.output and "×1000" in r.output
    r = invoke("export", root, "--format", "roma", "--dest", tmp_path / "r", "--depth-scale", "1")
    assert r.exit_code == 0 and "×1)" in r.output, r.output
    assert np.load(tmp_path / "r" / "prep_scene_info" / "anymatch_rgb_0000.npy", allow_pickle=True).item()[
        "depth_scale"] == 1.0
    r = invoke("export", root, "--format", "roma", "--dest", tmp_path / "r0", "--depth-scale", "0")
    assert r.exit_code == 2 and "depth_scale: expected a finite number > 0, got 0.0" in r.output
    r = invoke("export", root, "--format", "loftr", "--modalities", "sonar", "--dest", tmp_path / "x")
    assert r.exit_code == 2 and "modalities: expected distinct names" in r.output and "got ['sonar']" in r.output
    assert not (tmp_path / "x").exists()


def _files_under(folder):
    return {f.relative_to(folder).as_posix(): f for f in sorted(folder.rglob("*")) if f.is_file()}


def test_both_layouts_of_a_render_export_the_same_index(demo_dataset, demo_dataset_shards, tmp_path):
    """A shard layout's export gets the pair folders' files mirrored under DEST and, with the
    default data roots, the index of the folder layout byte for byte; a rerun reuses the files."""
    import shutil

    folders, shards = tmp_path / "folders", tmp_path / "shards"
    shutil.copytree(demo_dataset, folders)  # the folder layout's export writes into the pair folders
    shutil.copytree(demo_dataset_shards, shards)
    before = _files_under(shards)
    options = {"modalities": ("rgb", "ir"), "pairs_per_scene": 3}
    for export, dest, default in ((export_loftr, "index/loftr", "index/loftr"), (export_roma, ".", "index/roma")):
        a = export(folders, **options)
        b = export(shards, **options)
        assert a.dest == folders / dest and b.dest == shards / default
        assert a.pairs_per_modality == b.pairs_per_modality == {"rgb": 4, "ir": 4}
        assert b.depth_files == 8  # 4 pairs × 2 views, once for both modalities
        assert [p.read_bytes() for p in a.scenes] == [p.read_bytes() for p in b.scenes], export.__name__
        if a.list_path is not None:
            assert a.list_path.read_bytes() == b.list_path.read_bytes()
        # every path the index names is a file under DEST, the same file as the folder layout's
        for scene in b.scenes:
            info = np.load(scene, allow_pickle=True)
            info = info.item() if isinstance(info, np.ndarray) else info
            for rel in [*info["image_paths"], *info["depth_paths"]]:
                assert rel.startswith("pairs/") and (b.dest / rel).is_file()
                if rel.endswith(".png"):
                    assert (b.dest / rel).read_bytes() == (folders / rel).read_bytes(), rel
                else:
                    with h5py.File(b.dest / rel) as x, h5py.File(folders / rel) as y:
                        np.testing.assert_array_equal(x["depth"][()], y["depth"][()])
        assert not list(b.dest.rglob("*.tmp"))
        again = export(shards, **options)
        assert again.depth_files == 0 and [p.read_bytes() for p in again.scenes] == [p.read_bytes() for p in b.scenes]
    # the dataset itself is untouched: only DEST (under index/) got files
    after = _files_under(shards)
    assert {k: v.read_bytes() for k, v in before.items()} == {k: after[k].read_bytes() for k in before}
    assert all(k.startswith("index/") for k in set(after) - set(before))


def test_a_shard_layouts_files_are_refreshed_when_its_shards_change(demo_dataset_shards, tmp_path):
    import shutil

    root, dest = tmp_path / "out", tmp_path / "dest"
    shutil.copytree(demo_dataset_shards, root)
    first = export_loftr(root, dest)
    image = next((dest / "pairs").glob("*/image0.png"))
    stamps = {f: f.stat().st_mtime_ns for f in (dest / "pairs").rglob("*")}
    assert export_loftr(root, dest).depth_files == 0
    assert {f: f.stat().st_mtime_ns for f in stamps} == stamps  # current: nothing rewritten
    later = max(stamps.values()) + 10**9
    for shard in (root / "shards").glob("*.tar"):  # a rerender: newer shards
        os.utime(shard, ns=(later, later))
    image.write_bytes(b"stale")
    second = export_loftr(root, dest)
    assert second.depth_files == first.depth_files == 8
    assert image.read_bytes() != b"stale" and image.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_shard_layouts_export_names_a_broken_shard_and_the_pair(demo_dataset_shards, tmp_path):
    import shutil

    root = tmp_path / "out"
    shutil.copytree(demo_dataset_shards, root)
    shard = next((root / "shards").glob("*.tar"))
    shard.write_bytes(shard.read_bytes()[:4096])  # cut short
    r = invoke("export", root, "--format", "loftr", "--dest", tmp_path / "l")
    assert r.exit_code == 2, r.output
    line = r.output.strip().splitlines()[-1]
    assert line.startswith("error: ") and shard.name in line and "pair demo__" in line and "Traceback" not in r.output
