"""Where rasterize_grid's time goes at 512², B = 64: per-view cost, queue use, large_pixels.

    python benchmarks/probe_raster.py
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
    for capacity in (1 << 16, 1 << 20):
        queue = raster.make_large_triangle_queue(capacity, device=d)
        for large in (16, 32, 64, 128, 256, 1024):
            ms = time_it(lambda: raster.rasterize_grid(stage.screen, stage.cells, size1=(size, size), large_pixels=large,
                                                       queue=queue, device=d, out=stage.keys), "cuda:0", 2, 10)
            print(f"capacity {capacity:>8} large_pixels {large:>6}: {ms:7.2f} ms  queued {int(queue.count.numpy()[0])}")
    return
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
