"""Dataset formats 1 and 2 side by side: bytes and files per pair, write and load rates.

Renders ``demo:N`` at 512² with every modality (the defaults of ``anymatch-warp render``) once per
format on the CPU, then loads every pair with ``AnymatchPairs`` on one thread (torch, OpenCV
and Warp's CPU kernels each on one core), timing each load in CPU seconds of this process (a
busy machine slows the wall clock, not this). ``derive`` is format 2's re-rendering of the
views alone (``codec.derive_pair``); the ``#`` lines split it into its parts. Before timing,
format 2's derived arrays are compared with format 1's files bit for bit (NaNs in place).

Columns: MB/pair (bytes on disk, a hard-linked file once, over the pairs), files/1k pairs
(directory entries, links included: what a file system's quota counts), write s/pair (wall time
of the render over the pairs written, this machine), load ms/pair without and with ``corr``
(median over pairs × repeats), derive ms/pair (median).

    python benchmarks/bench_dataset.py --images 4 --repeats 3
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path


def tree_size(root: Path) -> tuple[int, int]:
    """(bytes of the distinct inodes, directory entries) of the files under root."""
    seen, size, entries = set(), 0, 0
    for p in root.rglob("*"):
        if p.is_file():
            entries += 1
            st = p.stat()
            if st.st_ino not in seen:
                seen.add(st.st_ino)
                size += st.st_size
    return size, entries


def cpu_ms(fn, *args) -> tuple[float, object]:
    t = time.process_time()
    out = fn(*args)
    return (time.process_time() - t) * 1e3, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=4, help="demo scenes (demo:N); 4 pairs each are drawn")
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=3, help="loads of each pair")
    parser.add_argument("--keep", type=Path, default=None, help="render into this folder and keep it")
    args = parser.parse_args()

    import cv2
    import numpy as np
    import torch
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.config.quiet = True
    torch.set_num_threads(1)
    cv2.setNumThreads(1)

    from anymatch_warp.data import codec
    from anymatch_warp.data.format import read_pairs
    from anymatch_warp.data.loader import AnymatchPairs, LoaderConfig
    from anymatch_warp.run.config import RenderConfig
    from anymatch_warp.run.job import Renderer

    base = args.keep or Path(tempfile.mkdtemp(prefix="bench_dataset_"))
    rows = []
    outs = {}
    for version in (1, 2):
        out = base / f"format{version}"
        shutil.rmtree(out, ignore_errors=True)
        config = RenderConfig.from_dict({"size": args.size, "format_version": version, "run": {"device": "cpu"}})
        t = time.perf_counter()
        result = Renderer(f"demo:{args.images}", out, config).run()
        wall = time.perf_counter() - t
        n = result.stats.pairs_written
        size, entries = tree_size(out / "pairs")
        outs[version] = out
        rows.append({"format": version, "pairs": n, "mb": size / n / 1e6, "files": entries / n * 1000,
                     "write": wall / n})

    # format 2's derived arrays against format 1's files, bit for bit
    names = [n for n in codec.ARRAY_NAMES if n not in ("events0", "meta")]
    r1 = {r.pair_id: r for r in read_pairs(outs[1])}
    identical = True
    for r in read_pairs(outs[2]):
        a, b = codec.read_pair(outs[1], r1[r.pair_id], names), codec.read_pair(outs[2], r, names)
        identical &= all(np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f") for k in names)

    parts: dict[str, list[float]] = {}
    for row, version in zip(rows, (1, 2)):
        for corr in (False, True):
            ds = AnymatchPairs(outs[version], LoaderConfig(corr=corr))
            ds[0]  # warm-up: kernel modules, buffers
            times = [cpu_ms(ds.__getitem__, i)[0] for _ in range(args.repeats) for i in range(len(ds))]
            row["load_corr" if corr else "load"] = statistics.median(times)
        if version == 2:
            derive = []
            for _ in range(args.repeats):
                for r in ds.records:
                    m = codec.members_of_row(outs[2], r.row)
                    derive.append(cpu_ms(codec.derive_pair, m)[0])
            row["derive"] = statistics.median(derive)
            parts = derive_parts(outs[2], ds.records, args.repeats)
        else:
            row["derive"] = float("nan")

    print(f"# {time.strftime('%Y-%m-%d %H:%M')} · Python {platform.python_version()} · numpy {np.__version__} · "
          f"warp {wp.__version__} · torch {torch.__version__} · {os.cpu_count()} CPUs, one used")
    print(f"# demo:{args.images} at {args.size}² with every modality, rendered on the CPU; loads on one thread, "
          f"CPU ms, median of {args.repeats} × each pair")
    print(f"# format 2 derived arrays vs format 1 files: {'bit-identical' if identical else 'DIFFER'}")
    print("# format 2 derive, median ms: " + ", ".join(f"{k} {statistics.median(v):.1f}" for k, v in parts.items()))
    header = ("format", "pairs", "MB/pair", "files/1k pairs", "write s/pair", "load ms", "load ms (corr)",
              "derive ms")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for r in rows:
        print(f"| {r['format']} | {r['pairs']} | {r['mb']:.2f} | {r['files']:.0f} | {r['write']:.2f} | "
              f"{r['load']:.1f} | {r['load_corr']:.1f} | {r['derive']:.1f} |")
    if args.keep is None:
        shutil.rmtree(base, ignore_errors=True)


def derive_parts(out: Path, records, repeats: int) -> dict[str, list[float]]:
    """The parts of ``derive_pair`` deriving every array, step by step as it does them: member
    decoding, each launch of the view renderer (timed one by one on the CPU, where a launch
    returns when done; the depth perturbation is fused into the mesh launch), the ground truth
    as written, and image1's composition (no overlaps: no pair array needs them). The loader
    without ``corr`` skips the view-0 pass (``visibility``) and masks only valid1 and depth1."""
    import cv2
    import numpy as np
    import warp as wp

    from anymatch_warp.data import codec
    from anymatch_warp.kernels import geometry, raster
    from anymatch_warp.stages.inpaint import masked_ground_truth
    from anymatch_warp.stages.views import renderer_for

    parts: dict[str, list[float]] = {}

    def timed(name, fn, *args, **kwargs):
        t = time.process_time()
        value = fn(*args, **kwargs)
        parts.setdefault(name, []).append((time.process_time() - t) * 1e3)
        return value

    r = renderer_for("cpu")
    for _ in range(repeats):
        for rec in records:
            m = codec.members_of_row(out, rec.row)
            meta = timed("meta", m.decode, "meta.json", codec._meta)
            image0 = timed("image0 png", m.decode, "image0.png", codec.png_array)
            fill = timed("fill png", m.decode, "image1_fill.png", codec._png_decoded)
            depth_rel = timed("depth_rel amz", m.decode, "depth_rel.amz", codec.float_map)
            d = meta["derive"]
            K = np.asarray(meta["K0"], np.float32)[None]
            T = np.asarray(meta["T_0to1"], np.float32)[None]
            a, b = np.float32([d["alpha"]]), np.float32([d["beta"]])
            h, w = depth_rel.shape
            r._buffers(1, h, w, (h, w))
            depth0 = wp.empty((1, h, w), dtype=wp.float32, device="cpu")
            timed("grid", geometry.grid_from_relative_depth, depth_rel[None], a, b, K, T, K, eps=d["eps"],
                  rtol=d["edge_rtol"], device="cpu", out=(r._vertices, r._cells), out_depth=depth0)
            timed("raster", raster.rasterize_grid, r._vertices, r._cells, size1=(h, w), near=d["near"],
                  workspace=r._workspace, device="cpu", out=r._keys)
            px = timed("resolve", raster.resolve_pixels, r._keys, r._vertices, image0.astype(np.float32)[None],
                       attributes_dtype=wp.uint8, device="cpu")
            corr0, vis0 = timed("visibility", raster.resolve_source_visibility, r._keys, r._vertices, r._cells,
                                near=d["near"], rtol=d["visibility_rtol"], device="cpu")
            valid, depth, corr, corr0, vis0 = (px.valid.numpy().view(bool), px.depth.numpy(), px.corr.numpy(),
                                               corr0.numpy(), vis0.numpy().view(bool))
            alpha = cv2.extractChannel(fill, 3)
            timed("masked gt", masked_ground_truth, valid, (alpha > 0)[None], depth, corr, corr0, vis0)
            timed("image1", lambda: cv2.copyTo(cv2.cvtColor(fill, cv2.COLOR_BGRA2RGB), alpha, px.attributes.numpy()[0]))
    return parts


if __name__ == "__main__":
    main()
