"""Format 2 (data/codec.py): lossless member codecs, ground truth derived on load bit-identical to
what the render job computed, format 1 → 2 conversion, and bad members named with their pair."""

import json
import shutil

import numpy as np
import pytest

from anymatch_warp.data import codec
from anymatch_warp.data.checks import check_dataset
from anymatch_warp.data.convert import convert_dataset
from anymatch_warp.data.format import SHARED_MEMBERS, read_manifest, read_pairs
from anymatch_warp.data.loader import AnymatchPairs, LoaderConfig
from anymatch_warp.errors import InputError
from anymatch_warp.stages import events as ev
from tests.data.same_pairs import EVERY_ARRAY, assert_same_pairs, same_array, same_stream


@pytest.fixture
def demo_v1(demo_dataset_v1):
    return demo_dataset_v1


def test_float_maps_round_trip_every_bit(rng):
    a = rng.standard_normal((33, 17, 2)).astype(np.float32)
    a[3, 4] = np.nan
    a[5, 6, 0] = -0.0
    a[7, 8, 1] = np.inf
    a.view(np.uint32)[9, 9, 0] = 0x7FC00123  # a NaN with a payload
    b = codec.float_map(codec.float_map_bytes(a), "test")
    assert b.dtype == np.float32 and b.tobytes() == a.tobytes()
    assert codec.float_map(codec.float_map_bytes(np.zeros((0, 4), np.float32)), "empty").shape == (0, 4)
    with pytest.raises(InputError, match="cut.amz"):
        codec.float_map(codec.float_map_bytes(a)[:-10], "cut.amz")


def test_events_round_trip_a_real_stream_losslessly_and_smaller_than_npz(demo_v1, rng):
    row = read_manifest(demo_v1)[0]
    stream, params = codec.read_pair(demo_v1, row, ["events0"])["events0"]
    assert len(stream) > 1000
    data = codec.events_bytes(stream, params)
    back, back_params = codec.events_stream(data, "events0.amz")
    assert same_stream(back, stream)
    assert json.dumps(back_params, sort_keys=True, default=str) == json.dumps(params, sort_keys=True, default=str)
    npz = (demo_v1 / row["files"]["events0"]).stat().st_size
    assert len(data) < 0.85 * npz
    # array parameters and a pixel outside the sensor are kept too
    cfg = ev.EventConfig(steps=4, threshold_sigma=0.02, shot_rate=10.0)
    sample = ev.make_events(rng.integers(0, 256, (24, 24, 3), dtype=np.uint8), rng, cfg, device="cpu")
    back, back_params = codec.events_stream(codec.events_bytes(sample.stream, sample.params), "e")
    assert same_stream(back, sample.stream)
    np.testing.assert_array_equal(back_params["c_pos"], sample.thresholds.c_pos)
    odd = type(sample.stream)(sample.stream.x - 1, sample.stream.y, sample.stream.t, sample.stream.p, 24, 24)
    assert same_stream(codec.events_stream(codec.events_bytes(odd, {}), "e")[0], odd)


def test_format_2_derives_exactly_what_the_render_job_wrote(demo_dataset, demo_v1):
    """The same render in format 1 (every array as the job computed it) and format 2 (derived
    on load by re-running the view synthesis on the CPU): bit-identical arrays, NaNs in place."""
    rows1 = {r["pair_id"]: r for r in read_manifest(demo_v1)}
    rows2 = {r["pair_id"]: r for r in read_manifest(demo_dataset)}
    assert rows1.keys() == rows2.keys() and len(rows2) >= 2
    for pid, row2 in rows2.items():
        assert row2["format_version"] == 2 and rows1[pid]["format_version"] == 1
        a = codec.read_pair(demo_v1, rows1[pid], [*EVERY_ARRAY, "events0"])
        b = codec.read_pair(demo_dataset, row2, [*EVERY_ARRAY, "events0"])
        for name in EVERY_ARRAY:
            assert same_array(a[name], b[name]), (pid, name)
        assert same_stream(a["events0"][0], b["events0"][0])
        meta = codec.read_pair(demo_dataset, row2, ["meta"])["meta"]
        assert "stored" not in meta  # the writer's check found nothing to store as it is
        assert not any(n.endswith(".npy") for n in row2["files"].values())


@pytest.mark.parametrize("names", [
    ["image1", "valid1", "depth0", "depth1"],  # the loader's, without corr
    ["image1", "valid1", "depth0", "depth1", "corr1to0", "corr0to1", "image0", "meta"],  # with corr
    ["visible0"], ["corr0to1", "image1_raw"], ["image1_raw", "image1", "image0_ir"], ["depth1", "depth1"],
])
def test_format_2_derives_a_subset_as_the_same_bits(demo_dataset, demo_v1, names):
    """Asked for some arrays, the reader does only their work (no view-0 pass without corr0to1 or
    visible0, image0 decoded once) and gives each the bits it has among all of them."""
    from collections import Counter

    rows1 = {r["pair_id"]: r for r in read_manifest(demo_v1)}
    for row in read_manifest(demo_dataset)[:3]:
        whole = codec.read_pair(demo_v1, rows1[row["pair_id"]], [*EVERY_ARRAY, "meta"])
        reads = Counter()
        paths = {p.name: p for p in (demo_dataset / rel for rel in row["files"].values())}
        members = codec.PairMembers({name: lambda n=name, p=p: reads.update([n]) or p.read_bytes()
                                     for name, p in paths.items()}, pair_id=row["pair_id"])
        part = codec.pair_arrays(members, names, version=2)
        assert list(part) == list(dict.fromkeys(names))
        assert max(reads.values()) == 1, reads  # image0 and meta.json too, wanted by both
        for name in names:
            if name == "meta":
                assert part[name]["pair_id"] == row["pair_id"]
            else:
                assert same_array(part[name], whole[name]), (row["pair_id"], name)
    members = codec.members_of_row(demo_dataset, read_manifest(demo_dataset)[0])
    with pytest.raises(ValueError, match="image0"):
        codec.derive_pair(members, ["image0"])


def test_amz_sections_of_every_width_round_trip(rng):
    """Byte planes of 1, 2, 4 and 8-byte items, delta-coded or not, odd lengths and none."""
    for dtype in (np.int8, np.uint16, np.float32, np.float64):
        for shape in ((0,), (1,), (3,), (5, 7), (2, 3, 4), (4, 0)):
            a = rng.integers(0, 256, (*shape, np.dtype(dtype).itemsize), dtype=np.uint8).view(dtype).reshape(shape)
            for delta in ((), ("a",)):
                back, _ = codec.amz_arrays(codec.amz_bytes({"a": a}, delta=delta), "t.amz")
                assert back["a"].dtype == a.dtype and back["a"].tobytes() == a.tobytes(), (dtype, shape, delta)


def test_format_2_stores_shared_members_once(demo_dataset):
    rows = read_manifest(demo_dataset)
    by_source: dict = {}
    for row in rows:
        by_source.setdefault(row["source"], []).append(row)
    pairs = next(v for v in by_source.values() if len(v) >= 2)
    for name in SHARED_MEMBERS:
        paths = [demo_dataset / r["files"][name.split(".")[0]] for r in pairs if name.split(".")[0] in r["files"]]
        assert len({p.stat().st_ino for p in paths}) == 1, name


def test_convert_is_lossless(demo_v1, tmp_path):
    dest = tmp_path / "v2"
    result = convert_dataset(demo_v1, dest)
    assert result.pairs == len(read_manifest(demo_v1)) and result.overrides == 0
    rows1 = read_manifest(demo_v1)
    assert_same_pairs(demo_v1, dest, min_pairs=2)
    assert all(c.passed() for c in check_dataset(dest))
    again = convert_dataset(demo_v1, dest)  # a rerun converts what is missing: nothing
    assert (again.pairs, again.skipped) == (0, len(rows1))


def test_a_derived_array_that_would_differ_is_stored_as_it_is(demo_v1):
    from anymatch_warp.data.writer import PairFiles
    from anymatch_warp.stages.views import RENDER_SETTINGS

    row = read_manifest(demo_v1)[0]
    a = codec.read_pair(demo_v1, row, [*EVERY_ARRAY, "meta"])
    files = PairFiles(render=dict(RENDER_SETTINGS))
    files.images = {n: a[n] for n in codec.IMAGE_NAMES if n in a}
    files.images.update({n: a[n].astype(np.uint8) * 255 for n in codec.MASK_NAMES})
    files.arrays = {n: a[n].copy() for n in (*codec.DEPTH_NAMES, *codec.CORR_NAMES)}
    files.arrays["corr0to1"][0, 0] += 0.25  # not what the renderer gives
    files.meta = {k: a["meta"][k] for k in ("K0", "K1", "T_0to1")}
    encoded = codec.encode_pair({k: v for k, v in row.items() if k != "files"}, files)
    assert encoded.overrides == ("corr0to1",) and "corr0to1.amz" in encoded.members
    back = codec.pair_arrays(encoded.members, ["corr0to1", "corr1to0"], version=2)
    assert same_array(back["corr0to1"], files.arrays["corr0to1"]) and same_array(back["corr1to0"], a["corr1to0"])


def test_a_missing_or_corrupt_member_names_the_file_and_the_pair(demo_dataset, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(demo_dataset, out)
    records = read_pairs(out)
    gone, broken = records[0], records[1]
    (out / gone.files["depth_rel"]).unlink()  # this pair's link only: its neighbour keeps the file
    fill = out / broken.files["image1_fill"]
    fill.write_bytes(fill.read_bytes()[:200])
    ds = AnymatchPairs(out, LoaderConfig(corr=True))
    for record, name in ((gone, "depth_rel.amz"), (broken, "image1_fill.png")):
        i = [r.pair_id for r in ds.records].index(record.pair_id)
        with pytest.raises(InputError) as info:
            ds[i]
        message = str(info.value)
        assert "\n" not in message and name in message and record.pair_id in message, message
    for i, r in enumerate(ds.records):
        if r.pair_id not in (gone.pair_id, broken.pair_id):
            assert ds[i]["depth1"].shape == (64, 64)
    checks = {c.pair_id: c for c in check_dataset(out)}
    assert checks[gone.pair_id].problems and checks[broken.pair_id].problems
    assert all(c.passed() for pid, c in checks.items() if pid not in (gone.pair_id, broken.pair_id))


def test_export_reads_format_2_as_format_1(demo_dataset, demo_dataset_v1, tmp_path):
    """The RoMa exporter over format 2 writes the depths (scaled by the export's depth scale) and
    image1 the trainers read, equal to format 1's files."""
    h5py = pytest.importorskip("h5py")
    from anymatch_warp.data.export import DEPTH_SCALE, export_roma

    out = tmp_path / "v2"
    shutil.copytree(demo_dataset, out)
    export_roma(out, None)
    rows1 = {r["pair_id"]: r for r in read_manifest(demo_dataset_v1)}
    for row in read_manifest(out):
        folder = out / "pairs" / row["pair_id"]
        a = codec.read_pair(demo_dataset_v1, rows1[row["pair_id"]], ["depth0", "depth1", "image1"])
        for view in ("0", "1"):
            with h5py.File(folder / f"depth{view}.h5") as f:
                scaled = (a[f"depth{view}"].astype(np.float64) * DEPTH_SCALE).astype(np.float32)
                assert same_array(f["depth"][()], scaled)
        from anymatch_warp.data.writer import read_png

        assert same_array(read_png(folder / "image1.png"), a["image1"])
