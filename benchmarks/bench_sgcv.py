"""SGCV verdicts of the GPU matcher against OpenCV SIFT's: agreement and speed.

Renders two datasets with SIFT verification and η = 0 (every pair is kept and its SIFT PCK@τ
recorded): ``demo:N`` and a folder of scikit-image photos, each with a smooth synthetic depth
file beside it (the motorcycle photo with its stereo disparity as depth). Then, on the written
pairs (image0, the inpainted image1, corr0to1 and the visible0 that SGCV scored against), it
runs both matchers and compares the verdicts PCK@τ ≥ η (paper: τ = 5 px, η = 0.6): SIFT one
pair at a time on the host, as the render job calls it, and ``kornia-sift`` through
``sgcv_batch`` (``--batch`` pairs per call, on ``--device``). It prints one table: per run
the pairs, each matcher's kept count, the agreement and the confusion counts, and each
matcher's pairs/s (matching and scoring only; the first batch is a warm-up and not timed).
The SIFT PCK recomputed here must equal the manifest's (checked).

    python benchmarks/bench_sgcv.py --demo 24 --pairs-per-image 4 --size 512 --device auto
    python benchmarks/bench_sgcv.py --work /tmp/sgcv --ratio 0.75 --max-keypoints 8000   # reuse renders, tune

The renders go into ``--work`` (default: a temporary folder, removed at the end); a rerun
with the same ``--work`` and settings reuses them (the render job resumes).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

# scikit-image photos of the photo run (all ship with scikit-image; no download)
PHOTOS = ("astronaut", "camera", "chelsea", "coffee", "rocket", "immunohistochemistry", "moon", "coins", "clock",
          "grass", "gravel", "brick", "hubble_deep_field", "retina", "page", "colorwheel")


def smooth_depth(height: int, width: int, seed: int) -> np.ndarray:
    """(H, W) float32 z-depth around 2: a random tilted plane plus four Gaussian bumps."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width] / max(height, width)
    z = 2.0 + rng.uniform(-0.8, 0.8) * (x - 0.5) + rng.uniform(-0.8, 0.8) * (y - 0.5)
    for _ in range(4):
        cx, cy, s, a = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.1, 0.3), rng.uniform(-0.5, 0.5)
        z += a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
    return z.astype(np.float32)


def write_photo_folder(folder: Path) -> Path:
    """The photo run's input: NAME.png and NAME.depth.npy for each of PHOTOS and the motorcycle."""
    import skimage.data

    folder.mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(PHOTOS):
        image = getattr(skimage.data, name)()
        if image.ndim == 2:
            image = np.repeat(image[..., None], 3, axis=2)
        cv2.imwrite(str(folder / f"{name}.png"), cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2BGR))
        np.save(folder / f"{name}.depth.npy", smooth_depth(*image.shape[:2], seed=i))
    left, _, disparity = skimage.data.stereo_motorcycle()
    depth = np.where(np.isfinite(disparity) & (disparity > 0), 100.0 / np.maximum(disparity, 1e-6), 0.0)
    cv2.imwrite(str(folder / "motorcycle.png"), cv2.cvtColor(left, cv2.COLOR_RGB2BGR))
    np.save(folder / "motorcycle.depth.npy", depth.astype(np.float32))
    return folder


def render_with_sift(input_spec: str, out: Path, args: argparse.Namespace) -> None:
    from anymatch_warp.run.config import RenderConfig
    from anymatch_warp.run.job import render

    config = RenderConfig.from_dict({
        "size": args.size, "pairs_per_image": args.pairs_per_image, "modalities": [], "seed": args.seed,
        "write_rejected": True, "sgcv": {"matcher": "sift", "tau": args.tau, "eta": 0.0},
        "run": {"device": args.device},
    })
    t = time.perf_counter()
    result = render(input_spec, out, config)
    rows = len((out / "manifest.jsonl").read_text().splitlines())
    print(f"rendered {input_spec} → {out} in {time.perf_counter() - t:.0f} s "
          f"({result.stats.pairs_written} pairs written, {rows} in all)", flush=True)


def load_pairs(out: Path) -> list[dict]:
    """Every manifest row with its arrays: image0, image1 (H, W, 3) uint8, corr0to1 (H, W, 2), visible0 (H, W) bool
    (through ``read_pair``: either format, either layout)."""
    from anymatch_warp.data.codec import read_pair
    from anymatch_warp.data.format import read_manifest

    pairs = []
    for row in read_manifest(out):
        a = read_pair(out, row, ["image0", "image1", "corr0to1", "visible0"])
        pairs.append({"row": row, **a})
    pairs.sort(key=lambda p: p["row"]["pair_id"])  # the views of a source together, as the job verifies them
    return pairs


def synchronize(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize(device)


def score_run(name: str, pairs: list[dict], sift, gpu, args: argparse.Namespace) -> dict:
    from anymatch_warp.stages.sgcv import SgcvConfig, sgcv_batch, sgcv_pair

    cfg = SgcvConfig(tau=args.tau, eta=args.eta)
    t = time.perf_counter()
    sift_verdicts = [sgcv_pair(p["image0"], p["image1"], p["corr0to1"], p["visible0"], sift, cfg) for p in pairs]
    sift_s = time.perf_counter() - t
    drift = sum(abs(v.pck - p["row"]["pck"]) > 1e-12 for v, p in zip(sift_verdicts, pairs))

    chunks = [pairs[i:i + args.batch] for i in range(0, len(pairs), args.batch)]
    gpu_verdicts, gpu_s, timed = [], 0.0, 0
    for k, chunk in enumerate([chunks[0]] + chunks):  # the first chunk twice: a warm-up, then timed
        stack = {key: np.stack([p[key] for p in chunk]) for key in ("image0", "image1", "corr0to1", "visible0")}
        synchronize(gpu.device)
        t = time.perf_counter()
        verdicts = sgcv_batch(stack["image0"], stack["image1"], stack["corr0to1"], stack["visible0"], gpu, cfg)
        synchronize(gpu.device)
        if k > 0:
            gpu_s += time.perf_counter() - t
            timed += len(chunk)
            gpu_verdicts += verdicts

    confusion = np.zeros((2, 2), int)  # [SIFT kept][kornia-sift kept]
    disagree = []
    for p, s, g in zip(pairs, sift_verdicts, gpu_verdicts):
        confusion[int(s.kept), int(g.kept)] += 1
        if s.kept != g.kept:
            disagree.append((p["row"]["pair_id"], s.pck, s.n_matches, g.pck, g.n_matches))
    return {"run": name, "pairs": len(pairs), "confusion": confusion, "disagree": disagree, "drift": drift,
            "sift_pps": len(pairs) / sift_s, "gpu_pps": timed / gpu_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", type=int, default=24, help="demo scenes of the demo run (0: no demo run)")
    ap.add_argument("--no-photos", action="store_true", help="skip the photo run")
    ap.add_argument("--size", type=int, default=512, help="image side S of the renders")
    ap.add_argument("--pairs-per-image", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0, help="render seed")
    ap.add_argument("--device", default="auto", help="render and kornia-sift device: auto, cpu, cuda:N")
    ap.add_argument("--batch", type=int, default=16, help="pairs per sgcv_batch call")
    ap.add_argument("--tau", type=float, default=5.0)
    ap.add_argument("--eta", type=float, default=0.6)
    ap.add_argument("--ratio", type=float, default=None, help="kornia-sift ratio (default: the matcher's)")
    ap.add_argument("--no-mutual", action="store_true", help="kornia-sift without the mutual check")
    ap.add_argument("--max-keypoints", type=int, default=None, help="kornia-sift keypoints (default: the matcher's)")
    ap.add_argument("--descriptor-backend", default=None, choices=["pyramid", "patch"])
    ap.add_argument("--work", type=Path, default=None, help="folder of the renders (kept); default: temporary")
    args = ap.parse_args()

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from anymatch_warp.kernels.arrays import device_name
    from anymatch_warp.models.matchers import make_matcher

    args.device = device_name(args.device)
    options = {"device": args.device, "batch_size": args.batch}
    for key in ("ratio", "max_keypoints", "descriptor_backend"):
        if getattr(args, key) is not None:
            options[key] = getattr(args, key)
    if args.no_mutual:
        options["mutual"] = False
    sift, gpu = make_matcher("sift"), make_matcher("kornia-sift", **options)

    work = args.work or Path(tempfile.mkdtemp(prefix="bench-sgcv-"))
    runs = []
    try:
        tag = f"{args.size}-p{args.pairs_per_image}-s{args.seed}"
        if args.demo > 0:
            out = work / f"demo{args.demo}-{tag}"
            render_with_sift(f"demo:{args.demo}", out, args)
            runs.append((f"demo:{args.demo}", out))
        if not args.no_photos:
            out = work / f"photos-{tag}"
            render_with_sift(str(write_photo_folder(work / "photos")), out, args)
            runs.append((f"photos ({len(PHOTOS) + 1})", out))
        results = [score_run(name, load_pairs(out), sift, gpu, args) for name, out in runs]
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)

    print(f"\nSGCV verdict PCK@{args.tau:g} >= {args.eta:g}: sift (OpenCV, host, one pair a call) vs kornia-sift "
          f"({args.device}, {args.batch} pairs a call; {', '.join(f'{k}={v}' for k, v in options.items())}), "
          f"{args.size}², {args.pairs_per_image} pairs per image")
    header = (f"{'run':<14} {'pairs':>5} {'sift kept':>9} {'new kept':>8} {'agree':>7}  {'both keep':>9} "
              f"{'sift only':>9} {'new only':>8} {'both rej':>8}  {'sift pairs/s':>12} {'new pairs/s':>11}")
    print(header)
    print("-" * len(header))
    total = np.zeros((2, 2), int)
    for r in results:
        c = r["confusion"]
        total += c
        print(f"{r['run']:<14} {r['pairs']:>5} {c[1].sum():>9} {c[:, 1].sum():>8} "
              f"{100 * np.trace(c) / c.sum():>6.1f}%  {c[1, 1]:>9} {c[1, 0]:>9} {c[0, 1]:>8} {c[0, 0]:>8}  "
              f"{r['sift_pps']:>12.2f} {r['gpu_pps']:>11.2f}")
    if len(results) > 1:
        print(f"{'all':<14} {total.sum():>5} {total[1].sum():>9} {total[:, 1].sum():>8} "
              f"{100 * np.trace(total) / total.sum():>6.1f}%  {total[1, 1]:>9} {total[1, 0]:>9} {total[0, 1]:>8} "
              f"{total[0, 0]:>8}")
    for r in results:
        if r["drift"]:
            print(f"WARNING {r['run']}: the recomputed SIFT PCK differs from the manifest's on {r['drift']} pairs")
        for pair_id, s_pck, s_n, g_pck, g_n in r["disagree"]:
            print(f"  differs {pair_id}: sift PCK {s_pck:.3f} ({s_n} matches), "
                  f"kornia-sift PCK {g_pck:.3f} ({g_n} matches)")


if __name__ == "__main__":
    main()
