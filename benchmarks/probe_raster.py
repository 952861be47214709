"""Where rasterize_grid's time goes at 512² (a CUDA diagnostic, not a benchmark table): each CUDA
activity of one call (fills, the counting launch that also draws the smallest triangles, the
scan, the balanced launch, the large-triangle launch) from Warp's activity timing; the whole
call against its schedule (the direct-draw and large-triangle thresholds, pixels per chunk,
threads); and floors of the same launch shape: a kernel that
only reads each cell's corners, and a device-wide fill of the keys.

    PYTHONPATH=.:benchmarks python benchmarks/probe_raster.py [--views 64] [--baseline MODULE]

``--baseline`` names a module with an older ``rasterize_grid(..., queue=...)`` and
``make_large_triangle_queue`` (e.g. a copy of a previous raster.py), timed on the same inputs and
checked for identical keys, for an A/B on one card.
"""

from __future__ import annotations

import argparse
import importlib

import numpy as np
import warp as wp

from anymatch_warp.kernels import raster
from bench_geometry import WarpStage, make_inputs, time_it


@wp.kernel
def read_corners_kernel(screen: wp.array3d(dtype=wp.vec3), cell_keep: wp.array3d(dtype=wp.uint8), out: wp.array3d(dtype=wp.float32)):
    view, i, j = wp.tid()
    if cell_keep[view, i, j] == wp.uint8(0):
        return
    s = screen[view, i, j] + screen[view, i, j + 1] + screen[view, i + 1, j] + screen[view, i + 1, j + 1]
    out[view, i, j] = s[0] + s[1] + s[2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--views", type=int, nargs="+", default=[64])
    ap.add_argument("--baseline", default=None)
    ap.add_argument("--device", default="cuda:0", help="cpu for a smoke run")
    args = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    size = args.size
    for b in args.views:
        stage = WarpStage(args.device, *make_inputs(size, b))
        stage.run()
        d, ws = stage.device, stage.workspace
        call = dict(size1=(size, size), workspace=ws, device=d, out=stage.keys)
        reference = raster.rasterize_grid(stage.screen, stage.cells, **call).numpy()
        print(f"B={b}: box pixels in the balanced pass {int(ws.cell_ends.numpy()[-1]):,}, queued large triangles "
              f"{int(ws.large_count.numpy()[0]):,} (capacity {ws.large.shape[0]:,})")
        for _ in range(3 if not d.is_cpu else 0):  # the last of three calls, after warm-up
            with wp.ScopedTimer("rasterize_grid", print=False, synchronize=True, cuda_filter=wp.TIMING_ALL) as timer:
                raster.rasterize_grid(stage.screen, stage.cells, **call)
        for r in timer.timing_results if not d.is_cpu else []:
            print(f"  {r.name:<60} {r.elapsed:8.3f} ms")
        floor = wp.zeros(tuple(stage.cells.shape), dtype=wp.float32, device=d)
        rows = [
            ("floor: read each cell's corners", lambda: wp.launch(read_corners_kernel, tuple(stage.cells.shape), inputs=[stage.screen, stage.cells], outputs=[floor], device=d)),
            ("floor: fill the keys", lambda: stage.keys.fill_(raster.EMPTY_KEY)),
            ("rasterize_grid, defaults", lambda: raster.rasterize_grid(stage.screen, stage.cells, **call)),
        ]
        if args.baseline:
            old = importlib.import_module(args.baseline)
            queue = old.make_large_triangle_queue(old.DEFAULT_QUEUE_CAPACITY, device=d)
            old_keys = wp.empty_like(stage.keys)
            old.rasterize_grid(stage.screen, stage.cells, size1=(size, size), queue=queue, device=d, out=old_keys)
            # the depth formula changed since some baselines (one inverse-depth plane): compare the
            # triangle at each pixel exactly and the depth as a relative difference
            base = old_keys.numpy()
            covered = reference != raster.EMPTY_KEY
            z_new, z_old = (np.uint32(reference >> 32).view(np.float32), np.uint32(base >> 32).view(np.float32))
            rel = np.abs(z_new[covered].astype(np.float64) - z_old[covered]) / z_old[covered]
            print(f"  baseline: keys identical {np.array_equal(base, reference)}, same triangle everywhere "
                  f"{np.array_equal(base & 0xFFFFFFFF, reference & 0xFFFFFFFF)}, depth max rel diff {rel.max(initial=0):.2e}")
            rows.append((f"baseline {args.baseline}", lambda: old.rasterize_grid(stage.screen, stage.cells, size1=(size, size), queue=queue, device=d, out=old_keys)))
        timed = {}
        for name, fn in rows:
            timed[name] = time_it(fn, args.device, 3, 20)
            print(f"  {name:<44} {timed[name]:8.3f} ms")
        swept = []  # (ms, schedule) of every configuration whose keys were identical
        print(f"  {'direct_pixels':>13} {'large_pixels':>12} {'chunk':>6} {'threads':>8} {'ms':>8}  {'listed':>11}  keys")
        for direct in (0, 4, 64) if d.is_cpu else (0, 4, 16):
            for large in (64,) if d.is_cpu else (128, 256, 512, 1024):
                for chunk in (8, 16, 32)[: 1 if d.is_cpu else 3]:
                    for threads in (1 << 18, 1 << 20)[: 1 if d.is_cpu else 2]:
                        fn = lambda: raster.rasterize_grid(stage.screen, stage.cells, direct_pixels=direct, large_pixels=large,  # noqa: E731
                                                           pixel_chunk=chunk, pixel_threads=threads, **call)
                        ms = time_it(fn, args.device, 2, 10)
                        same = np.array_equal(stage.keys.numpy(), reference)
                        listed = int(ws.cell_ends.numpy()[-1])  # box pixels left to the balanced pass
                        print(f"  {direct:>13} {large:>12} {chunk:>6} {threads:>8} {ms:8.3f}  {listed:>11,}  "
                              f"{'identical' if same else 'DIFFER'}")
                        if same:
                            swept.append((ms, dict(direct_pixels=direct, large_pixels=large, pixel_chunk=chunk, pixel_threads=threads)))
        if not d.is_cpu and b == args.views[0]:
            # the register cap of the first two passes (0: the compiler's choice, ~100 registers
            # and 25% occupancy), defaults otherwise; for the first batch size only (each cap
            # compiles two modules)
            print(f"  {'direct_pixels':>13} {'max_registers':>13} {'ms':>8}  keys")
            for direct in (0, 4):
                for regs in (0, 64, 72, 80, 96):  # 2, 4, 3, 3 and 2 blocks of 256 threads per SM
                    fn = lambda: raster.rasterize_grid(stage.screen, stage.cells, direct_pixels=direct, max_registers=regs, **call)  # noqa: E731
                    ms = time_it(fn, args.device, 2, 10)
                    same = np.array_equal(stage.keys.numpy(), reference)
                    print(f"  {direct:>13} {str(regs):>13} {ms:8.3f}  {'identical' if same else 'DIFFER'}")
                    if same:
                        swept.append((ms, dict(direct_pixels=direct, max_registers=regs)))
        if swept:
            ms, best = min(swept, key=lambda r: r[0])
            options = ", ".join(f"{k}={v}" for k, v in best.items())
            print(f"  fastest with identical keys: {options}: {ms:.3f} ms (defaults {timed['rasterize_grid, defaults']:.3f} ms)")


if __name__ == "__main__":
    main()
