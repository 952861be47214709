"""``convert SRC DEST`` (data/convert.py) into either layout: format 1 → format 2 folders or
shards, format 2 folders ↔ shards (a repack); every pair reads the same from DEST as from SRC, a
repack gives the render's own files, and a killed convert resumes to the same bytes.

Format 1 → format 2 folders, and a derived array that would differ, are tested in test_codec.py."""

import shutil

import pytest

from anymatch_warp.data import shards as shards_module
from anymatch_warp.data.convert import convert_dataset
from anymatch_warp.data.format import read_manifest
from anymatch_warp.data.shards import ShardStore, is_shard_layout
from anymatch_warp.data.writer import DatasetWriter, OutputConfig
from anymatch_warp.errors import ConfigError, InputError
from tests.data.same_pairs import assert_same_pairs
from tests.helpers import file_contents, invoke, layout_files

SHARDS = OutputConfig(layout="shards")
SMALL_SHARDS = OutputConfig(layout="shards", shard_bytes=100_000)  # 1 to 2 pairs of 64² a shard


@pytest.mark.parametrize("source, output", [("demo_dataset_v1", SHARDS), ("demo_dataset", SHARDS),
                                            ("demo_dataset_shards", OutputConfig()),
                                            ("demo_dataset_shards", SMALL_SHARDS)],
                         ids=["v1-to-shards", "v2-folders-to-shards", "v2-shards-to-folders", "v2-reshard"])
def test_every_direction_is_lossless(source, output, request, tmp_path):
    src = request.getfixturevalue(source)
    dest = tmp_path / "dest"
    result = convert_dataset(src, dest, output=output)
    n = len(read_manifest(src))
    assert (result.pairs, result.skipped, result.overrides) == (n, 0, 0)
    assert is_shard_layout(dest) == (output.layout == "shards")
    assert (dest / "pairs").is_dir() != (output.layout == "shards")
    if output.layout == "shards":
        assert not (dest / ".staging").exists() and len(list((dest / "shards").glob("*.tar"))) >= 1
    assert_same_pairs(src, dest, min_pairs=4)
    again = convert_dataset(src, dest, output=output)  # a rerun converts what is missing: nothing
    assert (again.pairs, again.skipped) == (0, n)


def test_a_repack_gives_the_renders_own_files(demo_dataset, demo_dataset_shards, demo_dataset_v1, tmp_path):
    # format-2 folders → shards: the shards and rows of a render with --output.layout shards
    convert_dataset(demo_dataset, tmp_path / "s", output=SHARDS)
    assert layout_files(tmp_path / "s") == layout_files(demo_dataset_shards)
    assert (tmp_path / "s" / "manifest.jsonl").read_bytes() == (demo_dataset_shards / "manifest.jsonl").read_bytes()
    # ... and shards → folders: the render's pair folders and rows
    convert_dataset(demo_dataset_shards, tmp_path / "f")
    assert file_contents(tmp_path / "f") == file_contents(demo_dataset)
    assert (tmp_path / "f" / "manifest.jsonl").read_bytes() == (demo_dataset / "manifest.jsonl").read_bytes()
    # format 1 → shards directly, or through format-2 folders: the same shards
    convert_dataset(demo_dataset_v1, tmp_path / "v1s", output=SHARDS)
    convert_dataset(demo_dataset_v1, tmp_path / "v1f")
    convert_dataset(tmp_path / "v1f", tmp_path / "v1fs", output=SHARDS)
    assert layout_files(tmp_path / "v1s") == layout_files(tmp_path / "v1fs")


def test_a_killed_convert_resumes_to_the_same_bytes(demo_dataset_v1, tmp_path, monkeypatch):
    whole = tmp_path / "whole"
    convert_dataset(demo_dataset_v1, whole, output=SMALL_SHARDS)
    assert len(list((whole / "shards").glob("*.tar"))) >= 2
    n = len(read_manifest(demo_dataset_v1))

    # killed while converting: two pairs staged, no shard yet
    original_stage = ShardStore.stage
    calls = {"n": 0}

    def dying_stage(self, pair_id, members, **kw):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return original_stage(self, pair_id, members, **kw)

    out = tmp_path / "killed"
    monkeypatch.setattr(ShardStore, "stage", dying_stage)
    with pytest.raises(KeyboardInterrupt):
        convert_dataset(demo_dataset_v1, out, output=SMALL_SHARDS)
    monkeypatch.setattr(ShardStore, "stage", original_stage)
    assert len(read_manifest(out)) == 2 and not (out / "shards").exists()
    result = convert_dataset(demo_dataset_v1, out, output=SMALL_SHARDS)
    assert (result.pairs, result.skipped) == (n - 2, 2)
    assert layout_files(out) == layout_files(whole)
    assert (out / "manifest.jsonl").read_bytes() == (whole / "manifest.jsonl").read_bytes()

    # killed while packing: the 2nd shard renamed into place, its index not written
    original_write = shards_module.write_atomically
    seen = {"index": 0}

    def dying_write(path, chunks, **kw):
        if path.name.endswith(".index.json"):
            seen["index"] += 1
            if seen["index"] == 2:
                raise KeyboardInterrupt
        original_write(path, chunks, **kw)

    out = tmp_path / "killed-packing"
    monkeypatch.setattr(shards_module, "write_atomically", dying_write)
    with pytest.raises(KeyboardInterrupt):
        convert_dataset(demo_dataset_v1, out, output=SMALL_SHARDS)
    monkeypatch.setattr(shards_module, "write_atomically", original_write)
    assert (out / "shards" / "pairs-000001.tar").is_file() and not (out / "shards" / "pairs-000001.index.json").exists()
    result = convert_dataset(demo_dataset_v1, out, output=SMALL_SHARDS)
    assert (result.pairs, result.skipped) == (0, n)
    assert layout_files(out) == layout_files(whole)
    assert (out / "manifest.jsonl").read_bytes() == (whole / "manifest.jsonl").read_bytes()


def test_a_killed_repack_into_folders_resumes(demo_dataset_shards, tmp_path, monkeypatch):
    original = DatasetWriter.write_members
    calls = {"n": 0}

    def dying(self, row, members, **kw):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return original(self, row, members, **kw)

    out = tmp_path / "f"
    monkeypatch.setattr(DatasetWriter, "write_members", dying)
    with pytest.raises(KeyboardInterrupt):
        convert_dataset(demo_dataset_shards, out)
    monkeypatch.setattr(DatasetWriter, "write_members", original)
    result = convert_dataset(demo_dataset_shards, out)
    assert (result.pairs, result.skipped) == (len(read_manifest(demo_dataset_shards)) - 2, 2)
    convert_dataset(demo_dataset_shards, tmp_path / "whole")
    assert file_contents(out) == file_contents(tmp_path / "whole")
    assert (out / "manifest.jsonl").read_bytes() == (tmp_path / "whole" / "manifest.jsonl").read_bytes()


def test_bad_input_is_one_line_naming_the_file_and_the_pair(demo_dataset, demo_dataset_shards, tmp_path):
    src = tmp_path / "src"
    shutil.copytree(demo_dataset, src)
    with pytest.raises(InputError, match="DEST is SRC"):
        convert_dataset(src, src, output=SHARDS)
    row = read_manifest(src)[1]
    gone = src / row["files"]["image1_fill"]
    gone.unlink()
    with pytest.raises(InputError) as info:
        convert_dataset(src, tmp_path / "d", output=SHARDS)
    message = str(info.value)
    assert "\n" not in message and str(gone) in message and f"pair {row['pair_id']}" in message, message
    # a truncated shard: its name and the pair
    shards = tmp_path / "shards"
    shutil.copytree(demo_dataset_shards, shards)
    tar = next((shards / "shards").glob("*.tar"))
    tar.write_bytes(tar.read_bytes()[:4096])
    r = invoke("convert", shards, tmp_path / "d2")
    assert r.exit_code == 2 and "Traceback" not in r.output
    line = r.output.strip().splitlines()[-1]
    assert line.startswith("error: ") and tar.name in line and "pair demo__" in line, r.output
    # the layout is DEST's config: a rerun into DEST with another layout is refused, naming it
    r = invoke("convert", demo_dataset, tmp_path / "f")
    assert r.exit_code == 0 and "(folders): 4 pairs converted" in r.output, r.output
    r = invoke("convert", demo_dataset, tmp_path / "f", "--output.layout", "shards")
    assert r.exit_code == 2 and "changed: output.layout" in r.output, r.output
    with pytest.raises(ConfigError, match="changed: output.layout"):
        convert_dataset(demo_dataset, tmp_path / "f", output=SHARDS)
    # --overwrite, which the refusal names, replaces DEST's dataset with the new layout
    r = invoke("convert", demo_dataset, tmp_path / "f", "--output.layout", "shards", "--overwrite")
    assert r.exit_code == 0 and "(shards): 4 pairs converted, 0 already there" in r.output, r.output
    assert not (tmp_path / "f" / "pairs").exists() and list((tmp_path / "f" / "shards").glob("*.tar"))
    r = invoke("convert", demo_dataset, tmp_path / "z", "--output.layout", "shards", "--output.shard-bytes", "0")
    assert r.exit_code == 2 and "output.shard_bytes: expected an integer >= 1 (bytes), got 0" in r.output, r.output
    assert not (tmp_path / "z").exists()


def test_the_convert_command_writes_shards(demo_dataset_v1, tmp_path):
    r = invoke("convert", demo_dataset_v1, tmp_path / "s", "--output.layout", "shards", "--output.shard-bytes",
               "100000")
    assert r.exit_code == 0 and "(shards): 4 pairs converted, 0 already there" in r.output, r.output
    assert len(list((tmp_path / "s" / "shards").glob("*.tar"))) >= 2
    import json

    config = json.loads((tmp_path / "s" / "config.json").read_text())
    assert config["format_version"] == 2 and config["config"]["format_version"] == 2
    assert config["config"]["output"] == {"layout": "shards", "shard_bytes": 100_000}
    r = invoke("verify", tmp_path / "s")
    assert r.exit_code == 0, r.output
