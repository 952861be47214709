"""Where rasterize_grid's time goes at 512², B = 64 (a CUDA diagnostic, not a benchmark table):
each CUDA activity of one call (memsets, the per-cell launch, the large-triangle launch) from
Warp's activity timing, the queue's use against ``large_pixels`` and its capacity, and the
spread of the cost over the views (each view rasterised alone).

    PYTHONPATH=benchmarks python benchmarks/probe_raster.py
"""

from __future__ import annotations

import numpy as np
import warp as wp

from anymatch_warp.kernels import raster
from bench_geometry import WarpStage, make_inputs, time_it


def main() -> None:
    wp.config.log_level = wp.LOG_WARNING
    size, b = 512, 64
    stage = WarpStage("cuda:0", *make_inputs(size, b))
    stage.run()
    d = stage.device
    print(f"queued large triangles: {int(stage.queue.count.numpy()[0])} (capacity {stage.queue.entries.shape[0]})")
    for _ in range(3):  # the last of three calls, after warm-up
        with wp.ScopedTimer("rasterize_grid", print=False, synchronize=True, cuda_filter=wp.TIMING_ALL) as timer:
            raster.rasterize_grid(stage.screen, stage.cells, size1=(size, size), queue=stage.queue, device=d, out=stage.keys)
    for r in timer.timing_results:
        print(f"  {r.name:<60} {r.elapsed:8.3f} ms")
    for capacity in (1 << 16, 1 << 20):
        queue = raster.make_large_triangle_queue(capacity, device=d)
        for large in (16, 32, 64, 128, 256, 1024):
            ms = time_it(lambda: raster.rasterize_grid(stage.screen, stage.cells, size1=(size, size), large_pixels=large,
                                                       queue=queue, device=d, out=stage.keys), "cuda:0", 2, 10)
            print(f"capacity {capacity:>8} large_pixels {large:>6}: {ms:7.2f} ms  queued {int(queue.count.numpy()[0])}")
    # per view: each view alone
    costs = []
    for v in range(b):
        sub = WarpStage("cuda:0", *[a if i < 2 else a[v:v + 1] for i, a in enumerate(make_inputs(size, b))])
        sub.run()
        ms = time_it(lambda: raster.rasterize_grid(sub.screen, sub.cells, size1=(size, size), queue=sub.queue,
                                                   device=d, out=sub.keys), "cuda:0", 1, 5)
        costs.append(ms)
    costs = np.array(costs)
    order = np.argsort(costs)[::-1]
    print("per-view rasterize ms: sum %.2f, median %.3f, max %.3f (views %s)" % (
        costs.sum(), np.median(costs), costs.max(), order[:5].tolist()))


if __name__ == "__main__":
    main()
