"""Bit-for-bit comparison of two datasets' pairs, as every reader of them sees them: the arrays
of ``read_pair`` (either format, either layout), the event stream, meta.json and the loader's samples."""

import numpy as np

from anymatch_warp.data import codec
from anymatch_warp.data.format import read_manifest
from anymatch_warp.data.loader import AnymatchPairs, LoaderConfig

EVERY_ARRAY = [n for n in codec.ARRAY_NAMES if n not in ("events0", "meta")]


def same_array(a, b) -> bool:
    """Same shape, dtype and values (NaN equal to NaN)."""
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


def same_stream(a, b) -> bool:
    """Two event streams with the same sensor size and the same bytes of x, y, t, p."""
    return (a.height, a.width) == (b.height, b.width) and all(
        getattr(a, k).dtype == getattr(b, k).dtype and getattr(a, k).tobytes() == getattr(b, k).tobytes()
        for k in ("x", "y", "t", "p"))


def assert_same_pairs(src, dest, *, min_pairs: int = 1) -> None:
    """Every pair of ``src`` reads from ``dest`` (format 2) with the same arrays (every array, the
    event stream, meta.json but for its files and version) and the same loader samples, bit for bit."""
    rows = {r["pair_id"]: r for r in read_manifest(src)}
    got = read_manifest(dest)
    assert sorted(r["pair_id"] for r in got) == sorted(rows)
    for row in got:
        assert row["format_version"] == 2
        a = codec.read_pair(src, rows[row["pair_id"]], [*EVERY_ARRAY, "events0", "meta"])
        b = codec.read_pair(dest, row, [*EVERY_ARRAY, "events0", "meta"])
        for name in EVERY_ARRAY:
            assert same_array(a[name], b[name]), (row["pair_id"], name)
        assert same_stream(a["events0"][0], b["events0"][0]), row["pair_id"]
        strip = lambda meta: {k: v for k, v in meta.items() if k not in ("files", "format_version")}  # noqa: E731
        assert strip(a["meta"]).items() <= strip(b["meta"]).items()  # format 2 adds its derivation settings
    config = LoaderConfig(modalities=("rgb", "ir", "depth", "normal", "event"), corr=True)
    ds1, ds2 = AnymatchPairs(src, config), AnymatchPairs(dest, config)
    assert len(ds1) == len(ds2) >= min_pairs
    for i in range(len(ds1)):
        s1, s2 = ds1[i], ds2[i]
        assert s1.keys() == s2.keys()
        for k, v in s1.items():
            if k != "pair_names":  # paths in one layout, member names in the other
                assert same_array(v, s2[k]) if hasattr(v, "shape") else v == s2[k] or (v != v and s2[k] != s2[k]), k
