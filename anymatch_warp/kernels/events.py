"""Event-camera simulation (ESIM's model) as Warp kernels: count → scan → fill → sort.

The model is ESIM's (``rpg_esim/event_camera_simulator/esim/src/event_simulator.cpp``), one thread
per pixel:

- the pixel keeps one reference level ``ref``, set to the first frame's log intensity;
- between two samples ``(t0, L0)`` and ``(t1, L1)`` the log intensity moves linearly in time;
  a step with ``|L1 − L0| ≤ 1e-6`` is skipped (ESIM's tolerance);
- the step's polarity is ``p = +1`` if ``L1 ≥ L0`` else ``−1`` and its threshold ``C = c_pos`` or
  ``c_neg``; while ``cross = ref + p·C`` lies strictly beyond ``L0`` and at most ``L1`` (in the
  direction of ``p``), one event is due at ``t = t0 + (cross − L0)·(t1 − t0)/(L1 − L0)`` and
  ``ref = cross`` (so one step can emit several events);
- refractory period: a due event sooner than ``refractory`` after the pixel's last *emitted* event
  is dropped, and the dropped event still moves ``ref`` (ESIM's rule).

Optional noise, all off by default and drawn only from ``seed`` (counter-based per pixel, so the
stream is the same on CPU and CUDA):

- ``sigma_c``: ESIM's threshold noise, ``C += N(0, sigma_c)`` drawn anew for every pixel and step,
  clamped to ≥ 0.01;
- ``leak_rate`` (Hz): v2e's leak, the reference sinks by ``leak_rate·c_pos`` log units per second.
  It is simulated as the equivalent rise ``leak_rate·c_pos·(t − t_first)`` of the signal, which
  keeps the signal piecewise linear, so leak events get exact interpolated timestamps;
- ``shot_rate`` (Hz): spurious events; in each step a pixel fires one with probability
  ``shot_rate·(t1 − t0)`` (a Bernoulli approximation of a Poisson process, valid while that
  product is ≪ 1), of either polarity with equal chance, at a uniform time inside the step. Shot
  events come from the readout, not the photoreceptor: they neither move ``ref`` nor start or
  obey the refractory period.

Timestamps are float64 seconds: the interpolation is done in float64 throughout (log levels are
promoted from float32), so two streams agree with a float64 reference to rounding, and float64
keeps sub-nanosecond resolution even for absolute times of hours (float32 has only ~60 ns at
t = 1 s and ~1 ms at t = 10⁴ s).

Output order: events are sorted by ``t``, ties broken by pixel ``(y, x)`` and then by the pixel's
own event index ``k`` (chronological), i.e. by the key ``(t, y, x, k)``. The fill writes events
pixel-major in chronological order, and a stable radix sort on ``t`` keeps that order for equal
times, so the result is exact and identical on CPU and CUDA.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import warp as wp

from anymatch_warp.errors import InvalidValueError, ShapeError
from anymatch_warp.kernels._host import check_shape, output, same_device, to_warp

# fuse_fp off: no FMA contraction, so CPU and CUDA round every operation alike (bit-identical results)
wp.set_module_options({"enable_backward": False, "fuse_fp": False})

MIN_THRESHOLD = 0.01  # ESIM's minimum contrast threshold; thresholds below it are rejected
CHANGE_TOLERANCE = 1e-6  # ESIM skips steps whose log change is at most this
MAX_PIXELS = 1 << 30  # pixel index and polarity are packed into one int32 sort value
# Bound on |log level| (leak included): the crossing loop of a step runs |ΔL| / C times, so a
# finite but absurd level (1e30) would never finish. ln of any float64 lies within ±745.
MAX_LEVEL = 1000.0

TWO_PI = 6.283185307179586  # a float64 literal: wp.pi is float32

# Slots of the status array the count kernel fills.
_BAD_FRAMES, _BAD_THRESHOLDS, _TOTAL = 0, 1, 2


@wp.struct
class EventModel:
    """Simulator parameters that travel together (units: seconds, log units, Hz)."""

    refractory: wp.float64
    sigma_c: wp.float64
    leak_rate: wp.float64
    shot_rate: wp.float64
    seed: wp.int32


@wp.struct
class PixelCursor:
    """One pixel's simulator state plus the event ``next_event`` returned last.

    ``step`` is the index of the sample that ends the current interval; ``in_step`` says whether
    crossings may remain in it. After ``next_event``: ``done`` (no more events), else one event at
    ``event_t`` with polarity ``event_p``, ``emitted`` = 0 when the refractory period dropped it.
    """

    c_pos: wp.float64
    c_neg: wp.float64
    ref: wp.float64
    t_last: wp.float64
    has_last: wp.int32
    step: wp.int32
    in_step: wp.int32
    l0: wp.float64
    l1: wp.float64
    t0: wp.float64
    t1: wp.float64
    pol: wp.float64
    c: wp.float64
    shot_pending: wp.int32
    shot_t: wp.float64
    shot_p: wp.int32
    rng_c: wp.uint32
    rng_s: wp.uint32
    done: wp.int32
    bad: wp.int32
    event_t: wp.float64
    event_p: wp.int32
    emitted: wp.int32


@wp.func
def leaky_level(
    log_frames: wp.array3d(dtype=wp.float32),
    times: wp.array(dtype=wp.float64),
    model: EventModel,
    c_pos: wp.float64,
    k: wp.int32,
    y: wp.int32,
    x: wp.int32,
) -> wp.float64:
    """Log level of sample ``k`` plus the leak ramp (the signal the pixel compares with ``ref``)."""
    return wp.float64(log_frames[k, y, x]) + model.leak_rate * c_pos * (times[k] - times[0])


@wp.func
def is_valid_level(level: wp.float64) -> wp.bool:
    return wp.isfinite(level) and wp.abs(level) <= wp.float64(MAX_LEVEL)


@wp.func
def is_valid_threshold(c: wp.float64) -> wp.bool:
    return wp.isfinite(c) and c >= wp.float64(MIN_THRESHOLD)


@wp.func
def start_pixel(
    log_frames: wp.array3d(dtype=wp.float32),
    times: wp.array(dtype=wp.float64),
    c_pos: wp.array2d(dtype=wp.float32),
    c_neg: wp.array2d(dtype=wp.float32),
    model: EventModel,
    y: wp.int32,
    x: wp.int32,
) -> PixelCursor:
    """A cursor before the first event: ``ref`` at the first frame, no event emitted yet."""
    cur = PixelCursor()
    cur.c_pos = wp.float64(c_pos[y, x])
    cur.c_neg = wp.float64(c_neg[y, x])
    cur.ref = leaky_level(log_frames, times, model, cur.c_pos, 0, y, x)
    cur.t_last = wp.float64(0.0)
    cur.has_last = 0
    cur.step = 0
    cur.in_step = 0
    cur.l0 = cur.ref
    cur.l1 = cur.ref
    cur.t0 = times[0]
    cur.t1 = times[0]
    cur.pol = wp.float64(1.0)
    cur.c = cur.c_pos
    cur.shot_pending = 0
    cur.shot_t = wp.float64(0.0)
    cur.shot_p = 0
    pixel = y * log_frames.shape[2] + x
    # Two independent streams per pixel, so enabling shot noise leaves the threshold draws alone.
    cur.rng_c = wp.rand_init(model.seed, 2 * pixel)
    cur.rng_s = wp.rand_init(model.seed, 2 * pixel + 1)
    cur.done = 0
    cur.bad = 0
    if not (is_valid_threshold(cur.c_pos) and is_valid_threshold(cur.c_neg)):
        cur.bad = 2
        cur.done = 1
    if not is_valid_level(cur.ref):
        cur.bad = 1
        cur.done = 1
    cur.event_t = wp.float64(0.0)
    cur.event_p = 0
    cur.emitted = 0
    return cur


@wp.func
def begin_step(
    cur: PixelCursor,
    log_frames: wp.array3d(dtype=wp.float32),
    times: wp.array(dtype=wp.float64),
    model: EventModel,
    y: wp.int32,
    x: wp.int32,
) -> PixelCursor:
    """Move the cursor to the next interval: its levels, polarity, (noisy) threshold and shot."""
    out = cur
    out.step = cur.step + 1
    out.l0 = cur.l1
    out.t0 = cur.t1
    out.l1 = leaky_level(log_frames, times, model, cur.c_pos, out.step, y, x)
    out.t1 = times[out.step]
    if not is_valid_level(out.l1):
        out.bad = 1
        out.done = 1
        return out
    dl = out.l1 - out.l0
    out.in_step = wp.where(wp.abs(dl) > wp.float64(CHANGE_TOLERANCE), 1, 0)
    out.pol = wp.where(dl >= wp.float64(0.0), wp.float64(1.0), wp.float64(-1.0))
    out.c = wp.where(dl >= wp.float64(0.0), cur.c_pos, cur.c_neg)
    if model.sigma_c > wp.float64(0.0):
        # Box-Muller with the two draws in a fixed order (Warp's randn leaves it to the compiler).
        rng = out.rng_c
        u1 = wp.float64(wp.randf(rng))
        u2 = wp.float64(wp.randf(rng))
        out.rng_c = rng
        g = wp.sqrt(wp.float64(-2.0) * wp.log(wp.float64(1.0) - u1)) * wp.cos(wp.float64(TWO_PI) * u2)
        out.c = wp.max(wp.float64(MIN_THRESHOLD), out.c + model.sigma_c * g)
    if model.shot_rate > wp.float64(0.0):
        rng = out.rng_s
        u1 = wp.float64(wp.randf(rng))
        u2 = wp.float64(wp.randf(rng))
        out.rng_s = rng
        prob = model.shot_rate * (out.t1 - out.t0)
        if u1 < prob:
            out.shot_pending = 1
            out.shot_p = wp.where(u1 < wp.float64(0.5) * prob, 1, -1)
            out.shot_t = out.t0 + u2 * (out.t1 - out.t0)
    return out


@wp.func
def next_event(
    cur: PixelCursor,
    log_frames: wp.array3d(dtype=wp.float32),
    times: wp.array(dtype=wp.float64),
    model: EventModel,
    y: wp.int32,
    x: wp.int32,
) -> PixelCursor:
    """Advance to the pixel's next due event (emitted or dropped), in time order, or to ``done``."""
    out = cur
    while out.done == 0:
        if out.in_step == 1:
            cross = out.ref + out.pol * out.c
            inside = False
            if out.pol > wp.float64(0.0):
                inside = cross > out.l0 and cross <= out.l1
            else:
                inside = cross < out.l0 and cross >= out.l1
            if inside:
                t = out.t0 + (cross - out.l0) * (out.t1 - out.t0) / (out.l1 - out.l0)
                if out.shot_pending == 1 and out.shot_t < t:
                    out.shot_pending = 0
                    out.event_t = out.shot_t
                    out.event_p = out.shot_p
                    out.emitted = 1
                    return out
                out.ref = cross  # moves even when the event is dropped (ESIM)
                out.emitted = 0
                if out.has_last == 0 or t - out.t_last >= model.refractory:
                    out.emitted = 1
                    out.t_last = t
                    out.has_last = 1
                out.event_t = t
                out.event_p = wp.where(out.pol > wp.float64(0.0), 1, -1)
                return out
            out.in_step = 0
        if out.shot_pending == 1:
            out.shot_pending = 0
            out.event_t = out.shot_t
            out.event_p = out.shot_p
            out.emitted = 1
            return out
        if out.step + 1 >= log_frames.shape[0]:
            out.done = 1
        else:
            out = begin_step(out, log_frames, times, model, y, x)
    return out


@wp.kernel
def count_pixel_events(
    log_frames: wp.array3d(dtype=wp.float32),
    times: wp.array(dtype=wp.float64),
    c_pos: wp.array2d(dtype=wp.float32),
    c_neg: wp.array2d(dtype=wp.float32),
    mask: wp.array2d(dtype=wp.bool),
    model: EventModel,
    out_count: wp.array2d(dtype=wp.int32),
    out_net: wp.array2d(dtype=wp.int32),
    out_last: wp.array2d(dtype=wp.int8),
    out_status: wp.array(dtype=wp.int64),
):
    y, x = wp.tid()
    count = int(0)
    net = int(0)
    last = int(0)
    if mask[y, x]:
        cur = start_pixel(log_frames, times, c_pos, c_neg, model, y, x)
        cur = next_event(cur, log_frames, times, model, y, x)
        while cur.done == 0:
            if cur.emitted == 1:
                count += 1
                net += cur.event_p
                last = cur.event_p
            cur = next_event(cur, log_frames, times, model, y, x)
        if cur.bad == 1:
            wp.atomic_add(out_status, _BAD_FRAMES, wp.int64(1))
        if cur.bad == 2:
            wp.atomic_add(out_status, _BAD_THRESHOLDS, wp.int64(1))
    if count > 0:
        wp.atomic_add(out_status, _TOTAL, wp.int64(count))
    out_count[y, x] = count
    out_net[y, x] = net
    out_last[y, x] = wp.int8(last)


@wp.kernel
def fill_pixel_events(
    log_frames: wp.array3d(dtype=wp.float32),
    times: wp.array(dtype=wp.float64),
    c_pos: wp.array2d(dtype=wp.float32),
    c_neg: wp.array2d(dtype=wp.float32),
    mask: wp.array2d(dtype=wp.bool),
    model: EventModel,
    offsets: wp.array(dtype=wp.int32),
    out_keys: wp.array(dtype=wp.float64),
    out_values: wp.array(dtype=wp.int32),
):
    y, x = wp.tid()
    if not mask[y, x]:
        return
    pixel = y * log_frames.shape[2] + x
    i = offsets[pixel]
    cur = start_pixel(log_frames, times, c_pos, c_neg, model, y, x)
    cur = next_event(cur, log_frames, times, model, y, x)
    while cur.done == 0:
        if cur.emitted == 1:
            out_keys[i] = cur.event_t
            out_values[i] = 2 * pixel + wp.where(cur.event_p > 0, 1, 0)
            i += 1
        cur = next_event(cur, log_frames, times, model, y, x)


@wp.kernel
def decode_events(
    keys: wp.array(dtype=wp.float64),
    values: wp.array(dtype=wp.int32),
    width: wp.int32,
    out_x: wp.array(dtype=wp.int32),
    out_y: wp.array(dtype=wp.int32),
    out_t: wp.array(dtype=wp.float64),
    out_p: wp.array(dtype=wp.int8),
):
    event = wp.tid()
    v = values[event]
    pixel = v >> 1
    out_x[event] = pixel % width
    out_y[event] = pixel / width
    out_t[event] = keys[event]
    out_p[event] = wp.int8(wp.where((v & 1) == 1, 1, -1))


class Events(NamedTuple):
    """An event stream sorted by ``(t, y, x, k)``; ``N`` events, all arrays on one device.

    x: (N,) int32, column; y: (N,) int32, row; t: (N,) float64, seconds (the ``times`` axis);
    p: (N,) int8, polarity +1 (brighter) or −1 (darker).
    """

    x: wp.array
    y: wp.array
    t: wp.array
    p: wp.array


class EventCounts(NamedTuple):
    """Per-pixel summary of the emitted events, from ``count_events``.

    count: (H, W) int32, number of events; net: (H, W) int32, (#positive − #negative);
    last: (H, W) int8, polarity of the pixel's last event (+1 / −1), 0 where it has none;
    total: the number of events over the image (a Python int).
    """

    count: wp.array
    net: wp.array
    last: wp.array
    total: int


def _nonneg(name: str, value: float) -> float:
    v = float(value)
    if not np.isfinite(v) or v < 0:
        raise InvalidValueError(name, f"must be finite and ≥ 0, got {value!r}")
    return v


def _thresholds(c: Any, name: str, sizes: dict, device: wp.context.Device) -> wp.array:
    """A scalar threshold becomes a full (H, W) array so the kernel has one code path."""
    if np.ndim(c) == 0 and not isinstance(c, wp.array):
        return wp.full((sizes["H"], sizes["W"]), float(c), dtype=wp.float32, device=device)
    arr = to_warp(c, name, wp.float32, device)
    check_shape(name, arr, ("H", "W"), sizes)
    return arr


def _prepare(log_frames, times, c_pos, c_neg, mask, refractory, sigma_c, leak_rate, shot_rate, seed, device):
    dev = same_device({"log_frames": log_frames, "times": times}, device)
    frames = to_warp(log_frames, "log_frames", wp.float32, dev)
    sizes: dict[str, int] = {}
    check_shape("log_frames", frames, ("T", "H", "W"), sizes)
    if sizes["T"] < 1 or sizes["H"] < 1 or sizes["W"] < 1:
        raise ShapeError("log_frames", "shape (T, H, W) with T, H, W ≥ 1", tuple(frames.shape))
    if sizes["H"] * sizes["W"] > MAX_PIXELS:
        raise ShapeError("log_frames", f"at most {MAX_PIXELS} pixels per frame", tuple(frames.shape))
    t = to_warp(times, "times", wp.float64, dev)
    check_shape("times", t, ("T",), sizes)
    t_host = t.numpy()
    if not np.all(np.isfinite(t_host)) or np.any(np.diff(t_host) <= 0):
        raise InvalidValueError("times", "must be finite and strictly increasing")
    cp = _thresholds(c_pos, "c_pos", sizes, dev)
    cn = _thresholds(c_neg, "c_neg", sizes, dev)
    if mask is None:
        m = wp.full((sizes["H"], sizes["W"]), True, dtype=wp.bool, device=dev)
    else:
        m = to_warp(mask, "mask", wp.bool, dev)
        check_shape("mask", m, ("H", "W"), sizes)
    model = EventModel()
    model.refractory = _nonneg("refractory", refractory)
    model.sigma_c = _nonneg("sigma_c", sigma_c)
    model.leak_rate = _nonneg("leak_rate", leak_rate)
    model.shot_rate = _nonneg("shot_rate", shot_rate)
    if not (isinstance(seed, (int, np.integer)) and 0 <= int(seed) < 2**31):
        raise InvalidValueError("seed", f"must be an integer in [0, 2**31), got {seed!r}")
    model.seed = int(seed)
    return dev, frames, t, cp, cn, m, model, sizes


def _count_prepared(prepared: tuple, out_count, out_net, out_last) -> EventCounts:
    """The count launch on ``_prepare``'s checked arrays (shared by both launch functions, so
    ``simulate_events`` checks its inputs and reads ``times`` back once)."""
    dev, frames, t, cp, cn, m, model, sizes = prepared
    shape = (sizes["H"], sizes["W"])
    count = output(out_count, "out_count", shape, wp.int32, dev)
    net = output(out_net, "out_net", shape, wp.int32, dev)
    last = output(out_last, "out_last", shape, wp.int8, dev)
    status = wp.zeros(3, dtype=wp.int64, device=dev)
    wp.launch(
        count_pixel_events,
        dim=shape,
        inputs=[frames, t, cp, cn, m, model],
        outputs=[count, net, last, status],
        device=dev,
    )
    bad_frames, bad_thresholds, total = (int(v) for v in status.numpy())
    if bad_frames:
        raise InvalidValueError(
            "log_frames", f"{bad_frames} pixels have non-finite values or |level| > {MAX_LEVEL} (leak included)"
        )
    if bad_thresholds:
        raise InvalidValueError(
            "c_pos/c_neg", f"{bad_thresholds} pixels have a threshold below {MIN_THRESHOLD} or non-finite"
        )
    return EventCounts(count, net, last, total)


def count_events(
    log_frames: Any,
    times: Any,
    c_pos: Any,
    c_neg: Any,
    *,
    refractory: float = 0.0,
    sigma_c: float = 0.0,
    leak_rate: float = 0.0,
    shot_rate: float = 0.0,
    seed: int = 0,
    mask: Any = None,
    device: Any = "auto",
    out_count: wp.array | None = None,
    out_net: wp.array | None = None,
    out_last: wp.array | None = None,
) -> EventCounts:
    """Per-pixel event counts, net polarity and last polarity, without building the event list.

    Runs the same per-pixel simulation as ``simulate_events`` (so an event frame made from
    ``last`` equals one made from the list, last event winning), but writes only three numbers
    per pixel.

    Args:
        log_frames: (T, H, W) float32, log intensity of each sample (any log base/offset; the
            thresholds are in the same units), finite with |L| ≤ ``MAX_LEVEL`` (also after
            adding the leak ramp). T ≥ 1; T = 1 gives no events.
        times: (T,) float64, seconds, strictly increasing.
        c_pos, c_neg: positive / negative contrast thresholds, scalars or (H, W) float32, log
            units, each ≥ ``MIN_THRESHOLD``.
        refractory: seconds, ≥ 0. sigma_c: log units, ≥ 0. leak_rate, shot_rate: Hz, ≥ 0.
        seed: int in [0, 2³¹), the only source of noise.
        mask: (H, W) bool or None; pixels where it is False emit no events.
        device: Warp device; "auto" takes the device of the inputs, else cuda:0 / cpu.
        out_count, out_net: optional (H, W) int32 outputs; out_last: optional (H, W) int8.

    Returns:
        EventCounts(count, net, last, total) on the device.

    Raises:
        ShapeError: wrong shapes or dtypes. InvalidValueError: log levels non-finite or beyond
        ``MAX_LEVEL``, thresholds below ``MIN_THRESHOLD`` or non-finite, times not increasing,
        negative noise parameters.
    """
    prepared = _prepare(log_frames, times, c_pos, c_neg, mask, refractory, sigma_c, leak_rate, shot_rate, seed, device)
    return _count_prepared(prepared, out_count, out_net, out_last)


def simulate_events(
    log_frames: Any,
    times: Any,
    c_pos: Any,
    c_neg: Any,
    *,
    refractory: float = 0.0,
    sigma_c: float = 0.0,
    leak_rate: float = 0.0,
    shot_rate: float = 0.0,
    seed: int = 0,
    mask: Any = None,
    device: Any = "auto",
) -> Events:
    """Simulate an event camera over T log-intensity samples (ESIM's model, see the module doc).

    Counts the events of every pixel, prefix-sums the counts into write offsets, fills each
    pixel's events in chronological order, then stable-sorts all events by time, so the output is
    exact, ordered by ``(t, y, x, k)`` and bit-identical across runs and devices. The output size
    is known only after counting, so there is no ``out=``.

    Args: as ``count_events`` (``log_frames`` (T, H, W) float32; ``times`` (T,) float64 seconds;
        ``c_pos``/``c_neg`` scalars or (H, W) float32; noise parameters; ``mask`` (H, W) bool).

    Returns:
        Events(x, y, t, p): (N,) int32, int32, float64 seconds, int8 ±1, sorted by time.

    Raises:
        ShapeError, InvalidValueError: as ``count_events``; InvalidValueError also when the
        stream would exceed 2³¹ − 1 events.
    """
    prepared = _prepare(log_frames, times, c_pos, c_neg, mask, refractory, sigma_c, leak_rate, shot_rate, seed, device)
    dev, frames, t, cp, cn, m, model, sizes = prepared
    counts = _count_prepared(prepared, None, None, None)
    n = counts.total
    if n > np.iinfo(np.int32).max:
        raise InvalidValueError("log_frames", f"{n} events exceed the int32 index of one stream")
    offsets = wp.empty(sizes["H"] * sizes["W"], dtype=wp.int32, device=dev)
    wp.utils.array_scan(counts.count.flatten(), offsets, inclusive=False)
    # radix_sort_pairs needs room for 2·N keys and values.
    keys = wp.empty(max(2 * n, 1), dtype=wp.float64, device=dev)
    values = wp.empty(max(2 * n, 1), dtype=wp.int32, device=dev)
    wp.launch(
        fill_pixel_events,
        dim=(sizes["H"], sizes["W"]),
        inputs=[frames, t, cp, cn, m, model, offsets],
        outputs=[keys, values],
        device=dev,
    )
    wp.utils.radix_sort_pairs(keys, values, n)
    out = Events(
        wp.empty(n, dtype=wp.int32, device=dev),
        wp.empty(n, dtype=wp.int32, device=dev),
        wp.empty(n, dtype=wp.float64, device=dev),
        wp.empty(n, dtype=wp.int8, device=dev),
    )
    if n > 0:
        wp.launch(decode_events, dim=n, inputs=[keys, values, sizes["W"]], outputs=list(out), device=dev)
    return out
