"""Where a ``ViewRenderer`` call loses time beyond its kernels (a diagnostic, not a benchmark
table): the bare fused launches with buffers of their own (the reference), the same launches
replayed from recorded ``wp.Launch`` objects and from a CUDA graph (the host's share taken out),
each piece of a call alone (the overlap counters, the depth check's reduction and host read, the
8-bit image's float copy, the output tensors, the host checks, the parameter draws and upload),
and the product path with and without the mid-call depth read the renderer used to make, once and
back to back.

    python benchmarks/diagnostics/stage_gaps.py --device cuda:0 [--views 64] [--size 512]
    python benchmarks/diagnostics/stage_gaps.py --device cpu --views 4 --size 64   # a smoke run

Every variant is timed alone, after a device synchronisation, ``--repeat`` times after
``--warmup`` calls; the table gives medians in ms: ``host``, the host's time until the variant
returns (what it costs to queue its work); ``events``, CUDA events on torch's stream around it
(Warp's stream is a blocking one, which the legacy default stream waits for, so the events hold
Warp's launches; the start event is recorded before the host work, so host time before the first
launch shows here too, as idle device time); ``wall``, the host clock from start to the end of
a device synchronisation after it (what a caller waits for). Below the table: the Warp launches
and fills of one product call and the host time of each ``wp.launch``, and whether the product
path's keys equal the bare launches'.

Read it as: ``wall`` of a product row − ``wall`` of ``bare launches (product's)`` = the call's
overhead; ``+ mid-call depth read`` − its plain row = what the read between the mesh launch and
the rasteriser cost; ``events`` of ``graph`` = the device's own time (the floor); ``host`` of a
product row > ``events`` of the graph = the call is bound by Python, not the device.
It imports the package as installed; set ``PYTHONPATH`` to a checkout to time that checkout.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
import warp as wp

import anymatch_warp
from anymatch_warp.kernels import geometry, raster
from anymatch_warp.kernels.arrays import to_warp
from anymatch_warp.stages.views import (
    ViewRenderer,
    _check_image,
    _Outputs,
    check_intrinsics,
    check_pose,
    draw_views,
    sample_views,
    synthesize_views,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: bench_geometry's inputs
from bench_geometry import DEPTHS, make_inputs  # noqa: E402

BACK_TO_BACK = 4  # calls in a row, for the per-call time of calls not synchronised between them


class Timer:
    """Medians of host, device-event and wall-clock milliseconds of a callable."""

    def __init__(self, device: wp.context.Device, warmup: int, repeat: int):
        self.device, self.warmup, self.repeat = device, warmup, repeat
        self.cuda = device.is_cuda

    def sync(self):
        wp.synchronize_device(self.device)
        if self.cuda:
            torch.cuda.synchronize()

    def __call__(self, fn) -> tuple[float, float | None, float]:
        for _ in range(self.warmup):
            fn()
        self.sync()
        host, events, wall = [], [], []
        for _ in range(self.repeat):
            self.sync()
            if self.cuda:
                start, stop = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            t0 = time.perf_counter()
            if self.cuda:
                start.record()
            fn()
            t1 = time.perf_counter()
            if self.cuda:
                stop.record()
            self.sync()
            t2 = time.perf_counter()
            host.append((t1 - t0) * 1e3)
            wall.append((t2 - t0) * 1e3)
            if self.cuda:
                events.append(start.elapsed_time(stop))
        return statistics.median(host), statistics.median(events) if events else None, statistics.median(wall)


class BareLaunches:
    """The stage's fused launches with buffers of their own and no checks: ``old`` as the
    benchmark's stage ran them before the library path went through ``ViewRenderer`` (mesh,
    rasteriser, float32 resolve, visibility), ``product`` what a renderer call launches (the
    perturbed depth written too, an 8-bit image1, the overlap counters)."""

    def __init__(self, device, depth_rel, image, K, T, alpha, beta):
        d = self.device = device
        b, s = len(K), depth_rel.shape[0]
        put = lambda a, dt: wp.array(a, dtype=dt, device=d)  # noqa: E731
        self.depth_rel, self.image = put(depth_rel, wp.float32), put(image[None], wp.float32)
        self.K, self.T = put(K, wp.mat33), put(T, wp.mat44)
        self.alpha, self.beta = put(alpha, wp.float32), put(beta, wp.float32)
        self.vertices = wp.empty((b, s, s), dtype=wp.vec4, device=d)
        self.cells = wp.empty((b, s - 1, s - 1), dtype=wp.uint8, device=d)
        self.keys = wp.empty((b, s, s), dtype=wp.uint64, device=d)
        self.depth0 = wp.empty((b, s, s), dtype=wp.float32, device=d)
        self.workspace = raster.make_raster_workspace((b, s, s), device=d)
        self.counts = wp.empty((b, 3), dtype=wp.int32, device=d)

        def pixels(dtype):
            return raster.ResolvedPixels(
                valid=wp.empty((b, s, s), dtype=wp.uint8, device=d),
                depth=wp.empty((b, s, s), dtype=wp.float32, device=d),
                corr=wp.empty((b, s, s), dtype=wp.vec2, device=d),
                attributes=wp.empty((b, s, s, 3), dtype=dtype, device=d),
            )

        self.pixels, self.pixels_u8 = pixels(wp.float32), pixels(wp.uint8)
        self.source = (wp.empty((b, s, s), dtype=wp.vec2, device=d), wp.empty((b, s, s), dtype=wp.uint8, device=d))
        self.overlaps = (wp.empty(b, dtype=wp.float64, device=d), wp.empty(b, dtype=wp.float64, device=d))

    def old(self):
        d = self.device
        geometry.grid_from_relative_depth(self.depth_rel, self.alpha, self.beta, self.K, self.T, self.K, device=d,
                                          out=(self.vertices, self.cells))
        raster.rasterize_grid(self.vertices, self.cells, size1=self.keys.shape[1:], workspace=self.workspace,
                              device=d, out=self.keys)
        raster.resolve_pixels(self.keys, self.vertices, self.image, device=d, out=self.pixels)
        raster.resolve_source_visibility(self.keys, self.vertices, self.cells, device=d, out=self.source)

    def product(self):
        d = self.device
        geometry.grid_from_relative_depth(self.depth_rel, self.alpha, self.beta, self.K, self.T, self.K, device=d,
                                          out=(self.vertices, self.cells), out_depth=self.depth0)
        raster.rasterize_grid(self.vertices, self.cells, size1=self.keys.shape[1:], workspace=self.workspace,
                              device=d, out=self.keys)
        raster.resolve_pixels(self.keys, self.vertices, self.image, device=d, out=self.pixels_u8)
        raster.resolve_source_visibility(self.keys, self.vertices, self.cells, device=d, out=self.source)
        self.view_overlaps()

    def view_overlaps(self):
        raster.view_overlaps(self.pixels_u8.valid, self.source[1], self.depth0, counts=self.counts,
                             device=self.device, out=self.overlaps)


@contextlib.contextmanager
def _warp_calls_replaced(launch, fill, zero):
    """While active, ``wp.launch``, ``wp.array.fill_`` and ``wp.array.zero_`` are these functions."""
    saved = wp.launch, wp.array.fill_, wp.array.zero_
    wp.launch, wp.array.fill_, wp.array.zero_ = launch, fill, zero
    try:
        yield
    finally:
        wp.launch, wp.array.fill_, wp.array.zero_ = saved


@contextlib.contextmanager
def recording(ops: list):
    """While active, every ``wp.launch`` is recorded as a ``wp.Launch`` (then launched) and every
    ``fill_``/``zero_`` of a ``wp.array`` is kept as a call, in order, into ``ops``: a replay runs
    ``ops`` without the launch functions' argument checks and packing."""
    launch, fill, zero = wp.launch, wp.array.fill_, wp.array.zero_

    def recorded_launch(*args, **kwargs):
        cmd = launch(*args, record_cmd=True, **kwargs)
        cmd.launch()
        ops.append(cmd.launch)

    def recorded_fill(self, value=0):
        fill(self, value)
        ops.append(lambda: fill(self, value))

    def recorded_zero(self):
        zero(self)
        ops.append(lambda: zero(self))

    with _warp_calls_replaced(recorded_launch, recorded_fill, recorded_zero):
        yield ops


@contextlib.contextmanager
def counting(stats: dict):
    """While active, counts ``wp.launch`` calls by kernel with their host time, and fills."""
    launch, fill, zero = wp.launch, wp.array.fill_, wp.array.zero_

    def counted_launch(kernel, *args, **kwargs):
        t0 = time.perf_counter()
        result = launch(kernel, *args, **kwargs)
        stats["launch_s"].append(time.perf_counter() - t0)
        stats["kernels"][kernel.key] += 1
        return result

    def counted_fill(self, value=0):
        stats["fills"] += 1
        return fill(self, value)

    def counted_zero(self):
        stats["fills"] += 1
        return zero(self)

    with _warp_calls_replaced(counted_launch, counted_fill, counted_zero):
        yield stats


@contextlib.contextmanager
def mid_call_depth_read(name: str):
    """``geometry.<name>`` (the renderer's mesh launch) followed by a read of its depth input's
    (min, max) on the host, as the renderer did before the rasteriser: torch's reduction on the
    legacy default stream waits for the mesh launch, and ``tolist`` waits for the reduction."""
    original = getattr(geometry, name)

    def launch_then_read(depth, *args, **kwargs):
        result = original(depth, *args, **kwargs)
        torch.stack(torch.aminmax(wp.to_torch(depth))).tolist()
        return result

    setattr(geometry, name, launch_then_read)
    try:
        yield
    finally:
        setattr(geometry, name, original)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--views", type=int, default=64)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--depth", choices=DEPTHS, default="scene")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--repeat", type=int, default=30)
    args = ap.parse_args()
    wp.init()
    device = wp.get_device(args.device)
    tdev = wp.device_to_torch(device)
    b, s = args.views, args.size
    depth_rel, image, K, T, alpha, beta = make_inputs(s, b, depth=args.depth)
    image_u8 = torch.as_tensor(np.clip(image, 0, 255).astype(np.uint8), device=tdev)  # the product's 8-bit image
    rel = torch.as_tensor(depth_rel, device=tdev)
    timer = Timer(device, args.warmup, args.repeat)

    renderer = ViewRenderer(device)
    depth0, views = renderer.sample(image_u8, rel, alpha, beta, K, T)
    samples = sample_views(image_u8, rel, b, rng=np.random.default_rng(0), device=str(device))
    bare = BareLaunches(device, depth_rel, image, K, T, alpha, beta)
    bare.product()
    image_float = torch.empty(image_u8.shape, dtype=torch.float32, device=tdev)
    k64, pose64 = K.astype(np.float64), T.astype(np.float64)

    rows: list[tuple[str, object, str]] = []  # (variant, callable or None, note)
    rows.append(("bare launches (old WarpStage.run)", bare.old,
                 "the reference: mesh, raster, float resolve, visibility"))
    rows.append(("bare launches (product's)", bare.product, "+ depth0 written, uint8 image1, view_overlaps"))
    ops: list = []
    try:
        with recording(ops):
            bare.product()
        replay = lambda: [op() for op in ops]  # noqa: E731
        rows.append(("  replayed wp.Launch objects", replay, f"{len(ops)} recorded launches and fills"))
    except Exception as exc:  # noqa: BLE001 (a diagnostic: say why the row is missing)
        rows.append(("  replayed wp.Launch objects", None, f"n/a: {type(exc).__name__}: {exc}"))
    if device.is_cuda:
        bare.product()  # modules loaded before capture
        with wp.ScopedCapture(device=device) as capture:
            bare.product()
        graph = capture.graph
        rows.append(("  CUDA graph of them", lambda: wp.capture_launch(graph), "the device's own time: the floor"))
    rows.append(("view_overlaps alone", bare.view_overlaps, "2 launches + 1 fill"))
    rows.append(("aminmax, 1 map, + tolist", lambda: torch.stack(torch.aminmax(rel)).tolist(),
                 "sample's depth check (queued, then read)"))
    rows.append(("aminmax, B maps, + tolist", lambda: torch.stack(torch.aminmax(depth0)).tolist(),
                 "synthesize's depth check"))
    rows.append(("aminmax, B maps, no read", lambda: torch.stack(torch.aminmax(depth0)), "the reduction alone"))
    rows.append(("uint8→float32 image copy_", lambda: image_float.copy_(image_u8), "into the kept buffer"))

    def make_outputs():
        out = _Outputs(device, True)
        out.make_depth0((b, s, s))
        out.make_views(b, (s, s), (s, s), 3, True)

    rows.append(("outputs: torch.empty + wp.from_torch", make_outputs, "9 tensors, as a call without out= makes"))
    rows.append(("host checks: K, T, image",
                 lambda: (check_intrinsics(k64, "K", b), check_pose(pose64, "T", b), _check_image(image_u8, b, s, s)),
                 "before any launch (sample_views skips K, T: its own draws)"))
    rows.append(("draw_views", lambda: draw_views(np.random.default_rng(0), b, s, s),
                 "host; sample_views makes the ViewParams after the launches"))
    rows.append(("parameter upload", lambda: renderer._upload(b, k64, pose64, None, alpha, beta),
                 "pack + one wp.copy"))
    rows.append(("  behind the product's launches",
                 lambda: (bare.product(), renderer._upload(b, k64, pose64, None, alpha, beta)),
                 "host ≈ events: the pageable copy waited for the stream"))
    rows.append(("torch depth → wp.array", lambda: to_warp(depth0, "depth", wp.float32, device), "wp.from_torch"))
    rows.append(("renderer.sample, out= reused", lambda: renderer.sample(image_u8, rel, alpha, beta, K, T, out=views,
                                                                         out_depth0=depth0), "no output allocation"))
    rows.append(("renderer.sample, fresh outputs", lambda: renderer.sample(image_u8, rel, alpha, beta, K, T), ""))

    def sample_with_read():
        with mid_call_depth_read("grid_from_relative_depth"):
            renderer.sample(image_u8, rel, alpha, beta, K, T)

    rows.append(("  + mid-call depth read", sample_with_read, "the read where the renderer made it before"))
    rows.append(("renderer.synthesize, out= reused",
                 lambda: renderer.synthesize(image_u8, depth0, K, K, T, out=views), "no output allocation"))
    api_sample = lambda: sample_views(image_u8, rel, b, rng=np.random.default_rng(0), device=str(device))  # noqa: E731
    api_synth = lambda: synthesize_views(image_u8, samples.depth0, samples.K0, samples.K1,  # noqa: E731
                                         samples.T_0to1, device=str(device))
    rows.append(("sample_views (torch)", api_sample, "the library path: draws, checks, fresh outputs"))

    def api_sample_with_read():
        with mid_call_depth_read("grid_from_relative_depth"):
            api_sample()

    rows.append(("  + mid-call depth read", api_sample_with_read, ""))
    rows.append(("synthesize_views (torch)", api_synth, ""))

    def api_synth_with_read():
        with mid_call_depth_read("grid_from_depth"):
            api_synth()

    rows.append(("  + mid-call depth read", api_synth_with_read, ""))
    rows.append((f"{BACK_TO_BACK} × sample_views, per call", lambda: [api_sample() for _ in range(BACK_TO_BACK)],
                 "no sync between calls but each call's own"))

    print(f"# anymatch_warp from {Path(anymatch_warp.__file__).parent}")
    print(f"# {device} ({device.name}), warp {wp.config.version}, torch {torch.__version__}; B = {b}, {s}², "
          f"depth {args.depth}; medians of {args.repeat} after {args.warmup} warm-up calls")
    width = max(len(r[0]) for r in rows)
    print(f"{'variant':<{width}}  {'host ms':>8}  {'events ms':>9}  {'wall ms':>8}  {'views/s':>8}  note")
    for name, fn, note in rows:
        if fn is None:
            print(f"{name:<{width}}  {'':>8}  {'':>9}  {'':>8}  {'':>8}  {note}")
            continue
        host, events, wall = (None if t is None else t / (BACK_TO_BACK if name.startswith(f"{BACK_TO_BACK} ×") else 1)
                              for t in timer(fn))
        ev = "-" if events is None else f"{events:.3f}"
        print(f"{name:<{width}}  {host:8.3f}  {ev:>9}  {wall:8.3f}  {b / wall * 1e3:8.0f}  {note}")

    for label, fn in (("renderer.sample", lambda: renderer.sample(image_u8, rel, alpha, beta, K, T, out=views,
                                                                   out_depth0=depth0)),
                      ("synthesize_views", api_synth)):
        fn()
        timer.sync()
        stats = {"launch_s": [], "kernels": collections.Counter(), "fills": 0}
        with counting(stats):
            t0 = time.perf_counter()
            fn()
            host = time.perf_counter() - t0
        timer.sync()
        per = [1e6 * t for t in stats["launch_s"]]
        print(f"# one {label} call: {len(per)} wp.launch ({statistics.mean(per):.1f} µs host each, "
              f"{sum(per) / 1e3:.3f} ms in all), {stats['fills']} fills, {host * 1e3:.3f} ms host in all")
    renderer.sample(image_u8, rel, alpha, beta, K, T, out=views, out_depth0=depth0)
    bare.product()
    same = np.array_equal(renderer.buffers["keys"].numpy(), bare.keys.numpy())
    print(f"# product path's keys {'equal' if same else 'DIFFER from'} the bare launches'")


if __name__ == "__main__":
    main()
