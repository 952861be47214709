"""``render --output.layout shards``: the pairs' members equal the folder layout's files, the
shards do not depend on workers or batch size, a run killed while rendering or while packing
resumes to the same bytes, ``--shard i/N`` runs merge into one run's shards, and Ray writes them
too."""

import json
import tarfile

import numpy as np
import pytest

from anymatch_warp.data import shards as shards_module
from anymatch_warp.data.format import read_manifest
from anymatch_warp.data.shards import PairReader, ShardReader, ShardStore
from anymatch_warp.errors import ConfigError
from anymatch_warp.run.partition import find_shard_folders, merge_datasets
from tests.helpers import invoke, layout_files, sorted_rows

BASE = ["--size", "48", "--pairs-per-image", "2", "--eta", "0", "--workers", "1", "--batch-size", "1",
        "--modalities", "ir,depth,event", "--overlap-min", "0.2"]
SHARD_BYTES = 120_000  # a few pairs of 48² per shard: several shards, sources cut across them
SHARDED = [*BASE, "--output.layout", "shards", "--output.shard-bytes", SHARD_BYTES]
N_DEMO = 4


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    out = tmp_path_factory.mktemp("whole") / "out"
    r = invoke("render", f"demo:{N_DEMO}", out, *SHARDED)
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    out = tmp_path_factory.mktemp("folders") / "out"
    r = invoke("render", f"demo:{N_DEMO}", out, *BASE)
    assert r.exit_code == 0, r.output
    return out


def test_shards_hold_the_folder_layouts_files(whole, folders):
    assert sorted(p.name for p in whole.iterdir()) == ["PROVENANCE.md", "config.json", "discarded.jsonl",
                                                       "failures.jsonl", "manifest.jsonl", "provenance.json",
                                                       "shards"]
    tars = sorted((whole / "shards").glob("*.tar"))
    assert len(tars) >= 2
    rows = read_manifest(whole)
    folder_rows = {r["pair_id"]: r for r in read_manifest(folders)}
    assert [r["pair_id"] for r in rows] == sorted(folder_rows)
    shard_pairs, folder_pairs = PairReader(whole), PairReader(folders)
    assert shard_pairs.shards is not None and folder_pairs.shards is None
    for row in rows:
        pid = row["pair_id"]
        # the rows agree but for files: member names here, paths in the folder layout
        assert {k: v for k, v in row.items() if k != "files"} == \
            {k: v for k, v in folder_rows[pid].items() if k != "files"}
        assert row["files"] == {k: v.rsplit("/", 1)[1] for k, v in folder_rows[pid]["files"].items()}
        got, want = shard_pairs.members(pid, row["files"]), folder_pairs.members(pid, folder_rows[pid]["files"])
        assert sorted(got) == sorted(want)
        assert got == want, pid  # format 2's meta.json names no files: every member is the same
    prov = json.loads((whole / "provenance.json").read_text())
    assert prov["counts"]["pairs"] == len(rows) and prov["status"] == "complete"


def test_every_reader_reads_the_shards_as_the_folders(whole, folders, tmp_path):
    """The loader (ground truth derived on load), verify and stats read through codec.read_pair;
    the WebDataset export through the shard reader."""
    from anymatch_warp.data.export import export_webdataset
    from anymatch_warp.data.loader import AnymatchPairs, LoaderConfig

    config = LoaderConfig(modalities=("rgb", "ir", "depth", "event"), corr=True)
    a, b = AnymatchPairs(whole, config), AnymatchPairs(folders, config)
    assert len(a) == len(b) == len(read_manifest(whole))
    for i in range(len(a)):
        x, y = a[i], b[i]
        assert x.keys() == y.keys()
        for key in x:
            if key == "pair_names":
                continue  # member names here, paths there
            if hasattr(x[key], "numpy"):
                np.testing.assert_array_equal(x[key].numpy(), y[key].numpy(), err_msg=key)
            else:
                assert x[key] == y[key] or (x[key] != x[key] and y[key] != y[key]), key
    for command in ("verify", "stats"):
        r = invoke(command, whole)
        assert r.exit_code == 0, r.output
    # the WebDataset export: the same members (its manifest.json holds the row, whose files differ)
    got = []
    for root, dest in ((whole, tmp_path / "a"), (folders, tmp_path / "b")):
        members = {}
        for tar in export_webdataset(root, dest).scenes:
            with tarfile.open(tar) as archive:
                members |= {i.name: archive.extractfile(i).read() for i in archive if "manifest" not in i.name}
        got.append(members)
    assert got[0] == got[1] and len(got[0]) > len(read_manifest(whole))


def test_homography_pairs_shard_and_read_as_their_folders(tmp_path):
    """A homography pair in the shard layout: no depth member, the loader's samples and verify
    as the folder layout's; the MegaDepth-style exports refuse it in one line, as in folders."""
    from anymatch_warp.data.loader import AnymatchPairs, LoaderConfig

    args = [*BASE, "--synthesis", "homography"]
    assert invoke("render", "demo:1", tmp_path / "f", *args).exit_code == 0
    assert invoke("render", "demo:1", tmp_path / "s", *args, "--output.layout", "shards").exit_code == 0
    rows = read_manifest(tmp_path / "s")
    assert rows and all(r["synthesis"] == "homography" and not {"depth_rel", "depth0"} & set(r["files"])
                        for r in rows)
    config = LoaderConfig(modalities=("rgb", "ir", "depth", "event"), corr=True)
    a, b = AnymatchPairs(tmp_path / "s", config), AnymatchPairs(tmp_path / "f", config)
    assert len(a) == len(b) == len(rows)
    for i in range(len(a)):
        x, y = a[i], b[i]
        assert x.keys() == y.keys() and "H_0to1" in x
        for key in x:
            if hasattr(x[key], "numpy"):
                np.testing.assert_array_equal(x[key].numpy(), y[key].numpy(), err_msg=key)
    r = invoke("verify", tmp_path / "s")
    assert r.exit_code == 0, r.output
    r = invoke("export", tmp_path / "s", "--format", "roma", "--dest", tmp_path / "roma")
    assert r.exit_code == 2 and "homography-synthesis pairs" in r.output and "Traceback" not in r.output


def test_format_1_pairs_shard_as_their_folder_files(tmp_path):
    args = [*BASE, "--format-version", "1"]
    assert invoke("render", "demo:1", tmp_path / "f", *args).exit_code == 0
    assert invoke("render", "demo:1", tmp_path / "s", *args, "--output.layout", "shards").exit_code == 0
    folder_rows = {r["pair_id"]: r for r in read_manifest(tmp_path / "f")}
    shards, folders = PairReader(tmp_path / "s"), PairReader(tmp_path / "f")
    for row in read_manifest(tmp_path / "s"):
        pid = row["pair_id"]
        assert row["format_version"] == 1
        got, want = shards.members(pid, row["files"]), folders.members(pid, folder_rows[pid]["files"])
        assert sorted(got) == sorted(want)
        for name in want:
            if name == "meta.json":  # its files: member names here, paths there
                a, b = json.loads(got[name]), json.loads(want[name])
                assert a.pop("files") == row["files"] and b.pop("files") == folder_rows[pid]["files"]
                assert a == b
            else:
                assert got[name] == want[name], (pid, name)


def test_the_shards_do_not_depend_on_workers_or_batch_size(whole, tmp_path):
    args = list(SHARDED)
    args[args.index("--workers") + 1] = "3"
    args[args.index("--batch-size") + 1] = "3"
    r = invoke("render", f"demo:{N_DEMO}", tmp_path / "b", *args)
    assert r.exit_code == 0, r.output
    assert layout_files(tmp_path / "b") == layout_files(whole)
    assert (tmp_path / "b" / "manifest.jsonl").read_bytes() == (whole / "manifest.jsonl").read_bytes()


def test_a_run_killed_while_rendering_resumes_to_the_same_bytes(whole, tmp_path, monkeypatch):
    out = tmp_path / "k"
    calls = {"n": 0}
    original = ShardStore.stage

    def dying_stage(self, pair_id, members, **kw):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return original(self, pair_id, members, **kw)

    monkeypatch.setattr(ShardStore, "stage", dying_stage)
    r = invoke("render", f"demo:{N_DEMO}", out, *SHARDED)
    assert r.exit_code == 130
    done = {r["pair_id"] for r in read_manifest(out)}
    assert 2 <= len(done) < len(read_manifest(whole)) and not (out / "shards").exists()
    # the finished pairs staged, nothing half written (a pair in flight on the pool may finish)
    assert {f.name[: -len(".tar")] for f in (out / ".staging" / "pairs").iterdir()} == done
    monkeypatch.setattr(ShardStore, "stage", original)
    staged_before = {f.name: f.stat().st_mtime_ns for f in (out / ".staging" / "pairs").iterdir()}
    written = []
    monkeypatch.setattr(ShardStore, "stage", lambda self, pid, m, **kw: written.append(pid) or original(
        self, pid, m, **kw))
    r = invoke("render", f"demo:{N_DEMO}", out, *SHARDED)
    assert r.exit_code == 0, r.output
    assert not set(written) & {n[: -len(".tar")] for n in staged_before}  # only what was missing
    assert layout_files(out) == layout_files(whole)
    assert sorted_rows(out) == sorted_rows(whole)
    assert (out / "manifest.jsonl").read_bytes() == (whole / "manifest.jsonl").read_bytes()


def test_a_run_killed_while_packing_resumes_to_the_same_bytes(whole, tmp_path, monkeypatch):
    out = tmp_path / "p"
    original = shards_module.write_atomically
    seen = {"index": 0}

    def dying(path, chunks, **kw):
        if path.name.endswith(".index.json"):
            seen["index"] += 1
            if seen["index"] == 2:  # the 2nd shard renamed into place, its index not written
                raise KeyboardInterrupt
        original(path, chunks, **kw)

    monkeypatch.setattr(shards_module, "write_atomically", dying)
    r = invoke("render", f"demo:{N_DEMO}", out, *SHARDED)
    assert r.exit_code == 130
    assert (out / "shards" / "pairs-000001.tar").is_file()  # renamed, but not complete: no index
    assert not (out / "shards" / "pairs-000001.index.json").exists()
    assert ShardReader(out).pair_ids() == [r["pair_id"] for r in read_manifest(whole)]  # nothing lost
    monkeypatch.setattr(shards_module, "write_atomically", original)
    r = invoke("render", f"demo:{N_DEMO}", out, *SHARDED)
    assert r.exit_code == 0, r.output
    assert layout_files(out) == layout_files(whole)
    assert (out / "manifest.jsonl").read_bytes() == (whole / "manifest.jsonl").read_bytes()


def test_sharded_runs_merge_into_one_runs_shards(whole, tmp_path):
    out = tmp_path / "sharded"
    for i in range(3):
        r = invoke("render", f"demo:{N_DEMO}", out, *SHARDED, "--shard", f"{i}/3")
        assert r.exit_code == 0, r.output
    with pytest.raises(ConfigError, match="mode link"):
        merge_datasets(tmp_path / "linked", find_shard_folders(out), mode="link")
    copied = merge_datasets(tmp_path / "copy", find_shard_folders(out), mode="copy")
    assert copied.pairs == len(read_manifest(whole))
    assert layout_files(tmp_path / "copy") == layout_files(whole)
    r = invoke("merge", out)
    assert r.exit_code == 0, r.output
    assert layout_files(out) == layout_files(whole)
    assert sorted_rows(out) == sorted_rows(whole)
    assert sorted_rows(out, "discarded.jsonl") == sorted_rows(whole, "discarded.jsonl")
    assert all(not (s / "shards").exists() for s in find_shard_folders(out))  # moved
    r = invoke("merge", out)  # again: nothing left to move, nothing changes
    assert r.exit_code == 0 and layout_files(out) == layout_files(whole)
    # the same shards merged into a destination holding them: identical duplicates, skipped
    again = merge_datasets(tmp_path / "copy", [whole], mode="copy")
    assert again.pairs == 0 and again.duplicates == len(read_manifest(whole))
    assert layout_files(tmp_path / "copy") == layout_files(whole)


def test_a_shard_layout_refuses_a_rerun_as_folders(whole, tmp_path):
    r = invoke("render", f"demo:{N_DEMO}", whole, *BASE)
    assert r.exit_code != 0 and "output.layout" in r.output and "output.shard_bytes" in r.output


@pytest.mark.ray
@pytest.mark.slow
def test_ray_workers_write_the_same_shards(whole, tmp_path):
    import ray

    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    try:
        r = invoke("render", f"demo:{N_DEMO}", tmp_path / "ray", *SHARDED, "--executor", "ray", "--ray-workers", 2)
    finally:
        ray.shutdown()
    assert r.exit_code == 0, r.output
    assert layout_files(tmp_path / "ray") == layout_files(whole)
    assert (tmp_path / "ray" / "manifest.jsonl").read_bytes() == (whole / "manifest.jsonl").read_bytes()
