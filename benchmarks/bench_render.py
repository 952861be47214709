"""End-to-end throughput of the render job with the classical defaults.

Runs ``Renderer`` on ``demo:N`` at 512² with all modalities, OpenCV inpainting and SIFT
verification (the defaults of ``anymatch-warp render``), after one warm-up image so Warp's kernel
compilation and scikit-image's texture loading are not counted, and prints pairs/s (pairs
processed, i.e. kept + rejected, and pairs written) and the time per stage.

    python benchmarks/bench_render.py --images 8 --device cpu
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import warp as wp


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=8)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--pairs-per-image", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--device", default="auto")
    args = parser.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    from anymatch_warp.pipeline.render import RenderConfig, Renderer

    config = RenderConfig(size=args.size, pairs_per_image=args.pairs_per_image, workers=args.workers, device=args.device)
    tmp = Path(tempfile.mkdtemp(prefix="bench-render-"))
    try:
        Renderer("demo:1", tmp / "warmup", config).run()
        t = time.perf_counter()
        result = Renderer(f"demo:{args.images}", tmp / "out", config).run()
        wall = time.perf_counter() - t
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    s = result.stats
    processed = s.kept + s.rejected + s.filtered
    print(f"device {result.record['run']['device']}  size {args.size}²  images {args.images}  "
          f"pairs/image {args.pairs_per_image}  workers {args.workers}")
    print(f"wall {wall:.2f} s   pairs processed {processed} ({processed / wall:.2f}/s)   "
          f"pairs written {s.pairs_written} ({s.pairs_written / wall:.2f}/s)   failures {s.failures}")
    total = sum(s.stage_seconds.values())
    print(f"{'stage':<12}{'seconds':>9}{'share':>8}{'s/pair':>9}   (summed over threads)")
    for stage, sec in s.stage_seconds.items():
        print(f"{stage:<12}{sec:>9.2f}{sec / total:>8.1%}{sec / max(processed, 1):>9.3f}")


if __name__ == "__main__":
    main()
