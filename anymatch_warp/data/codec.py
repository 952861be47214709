"""Pair codec: a pair as members (name → bytes), both formats' decoding, format 2's derivation.

A pair is a mapping of member names to bytes; the names work as WebDataset member suffixes
(``KEY.image0.png``, ``KEY.meta.json``), so a pair folder and a tar shard hold the same members.

- :func:`encode_pair` turns what the render job computed (``PairFiles``) into format-2 members
  and says which of them every pair of the source image shares (:data:`format.SHARED_MEMBERS`).
- :func:`pair_arrays` returns a pair's arrays by name from either format, from members given
  as bytes or as paths: the one place every reader (loader, ``verify``, ``preview``/``stats``,
  ``eval``, the exporters, a shard reader) gets a pair's content from.
- Format 2 stores the depth the views were rendered from, the camera and the renderer's
  settings, and derives ``image1_raw``, ``valid1``, ``visible0``, ``depth1``, ``corr1to0`` and
  ``corr0to1`` on load by re-running the view synthesis on Warp's CPU device: the renderer is
  deterministic, so these are bit-identical to what the writer had (the writer checks this and
  stores an array as it is wherever the derivation would differ). A homography-synthesis pair
  stores no depth: its maps, masks and ``image1_raw`` are derived from image0 and ``H_0to1`` by
  ``stages.homography`` (float64 numpy, deterministic). Both mask the inpainted pixels out with
  ``stages.inpaint.masked_ground_truth``, the function the render job uses.

Codecs (docs/DATASET.md gives the layout of each member):

- images and masks: PNG (lossless; 8-bit photos and network outputs have no cheaper exact form);
- float32 maps (depth) and the event stream: ``.amz`` — a small JSON header, then per array its
  unsigned-integer view, delta-coded along rows where that helps (neighbouring depths and sorted
  event times have close bit patterns), split into byte planes (the high bytes of the deltas are
  nearly constant) and deflated with zlib. Exact for any bits, NaN payloads included.
"""

from __future__ import annotations

import io
import json
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import cv2
import numpy as np

from anymatch_warp.data.format import (
    EVENTS_MEMBER,
    FILL_MEMBER,
    META_MEMBER,
    MODALITY_FILES,
    OVERRIDE_MEMBERS,
    SHARED_MEMBERS,
    SUFFIXES,
    file_name,
)
from anymatch_warp.data.shards import SHARDS_DIR, is_shard_layout, shard_reader
from anymatch_warp.errors import InputError, ShapeError

AMZ_MAGIC = b"AMZ1"
# zlib level of .amz sections: on a 512² demo pair level 3 was within 1.5 % of level 6's size on
# event streams and depth maps at half its time (and faster than level 1 there)
AMZ_LEVEL = 3
PNG_LEVEL = 1  # as format 1's PNGs (the writer's write_png): shared files keep their bytes

# Every array a reader may ask for, by name (the format-1 file stems), and what it is.
IMAGE_NAMES = ("image0", *list(MODALITY_FILES.values())[1:], "image1", "image1_raw")  # (S, S, 3) uint8 RGB
MASK_NAMES = ("valid1", "visible0")  # (S, S) bool
DEPTH_NAMES = ("depth0", "depth1")  # (S, S) float32, 0 = none
CORR_NAMES = ("corr1to0", "corr0to1")  # (S, S, 2) float32, NaN = none
ARRAY_NAMES = (*IMAGE_NAMES, *MASK_NAMES, *DEPTH_NAMES, *CORR_NAMES, "events0", "meta")
DERIVED_NAMES = ("image1", "image1_raw", "valid1", "visible0", "depth0", "depth1", "corr1to0", "corr0to1")


# ---------------------------------------------------------------------------------------------
# Bytes ↔ arrays


def png_bytes(image: np.ndarray, name: str = "image") -> bytes:
    """PNG of (H, W, 3) uint8 RGB, (H, W, 4) uint8 RGBA or (H, W) uint8 grey."""
    a = np.asarray(image)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (3, 4))):
        raise ShapeError(name, "(H, W, 3|4) or (H, W) uint8", f"{a.shape} {a.dtype}")
    bgr = a if a.ndim == 2 else a[..., [2, 1, 0, 3][: a.shape[2]]]
    ok, data = cv2.imencode(".png", np.ascontiguousarray(bgr), [cv2.IMWRITE_PNG_COMPRESSION, PNG_LEVEL])
    if not ok:
        raise OSError(f"{name}: PNG encoding failed")
    return data.tobytes()


def png_array(data: bytes, where: str) -> np.ndarray:
    """PNG bytes → (H, W, 3|4) uint8 RGB(A) or (H, W) uint8; InputError naming ``where``."""
    a = _png_decoded(data, where)
    if a.ndim == 3 and a.shape[2] in (3, 4):  # OpenCV's channel order is BGR(A); one SIMD pass
        return cv2.cvtColor(a, cv2.COLOR_BGR2RGB if a.shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
    return np.ascontiguousarray(a)


def _png_decoded(data: bytes, where: str) -> np.ndarray:
    """PNG bytes → the uint8 array as OpenCV decodes it (channels B, G, R[, A])."""
    a = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if a is None:
        raise InputError(where, "not a readable PNG")
    if a.dtype != np.uint8:
        raise InputError(where, f"expected an 8-bit PNG, got {a.dtype}")
    return a


def _planes(values: np.ndarray) -> bytes:
    """(N,) unsigned ints → their bytes plane by plane (all low bytes, then the next, ...)."""
    b = values.view(np.uint8).reshape(len(values), values.itemsize)
    return np.ascontiguousarray(b.T).tobytes()


def _unplanes(data: bytes, dtype: np.dtype, n: int) -> np.ndarray:
    """:func:`_planes`' inverse: (N,) ``dtype`` items, a fresh writable array."""
    b = np.frombuffer(data, np.uint8).reshape(dtype.itemsize, n)
    if dtype.itemsize == 1 or n == 0 or n >= 2**31:
        return np.array(b.T, order="C").view(dtype).reshape(n)
    # interleaving byte planes is what cv2.merge does, some 30 times faster than numpy's transpose
    return cv2.merge(list(b)).reshape(n, dtype.itemsize).view(dtype).reshape(n)


_UINT = {1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}


def _section(a: np.ndarray, delta: bool) -> tuple[dict, bytes]:
    a = np.ascontiguousarray(a)
    if a.dtype.itemsize not in _UINT or a.dtype.kind not in "fiub":
        raise ShapeError("array", "a numeric array of 1, 2, 4 or 8-byte items", a.dtype)
    u = a.view(_UINT[a.dtype.itemsize]).reshape(a.shape[0] if a.ndim > 1 else 1, -1) if a.size else a.view(
        _UINT[a.dtype.itemsize]).reshape(1, 0)
    if delta:  # along rows, modulo 2^bits: exact for any bit patterns
        u = np.diff(u, axis=1, prepend=np.zeros((u.shape[0], 1), u.dtype))
    data = zlib.compress(_planes(u.reshape(-1)), AMZ_LEVEL)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "delta": bool(delta), "bytes": len(data)}, data


def _unsection(spec: dict, data: bytes, where: str) -> np.ndarray:
    dtype = np.dtype(spec["dtype"])
    shape = tuple(int(v) for v in spec["shape"])
    n = int(np.prod(shape, dtype=np.int64))
    # the expected size as the first buffer (half the time of growing one), within what deflate
    # can expand these bytes to (at most 1032:1), so a bad header cannot ask for any amount
    raw = zlib.decompress(data, bufsize=max(1, min(n * dtype.itemsize, 1032 * len(data) + 1024)))
    if len(raw) != n * dtype.itemsize:
        raise InputError(where, f"section of {len(raw)} bytes, expected {n * dtype.itemsize}")
    u = _unplanes(raw, np.dtype(_UINT[dtype.itemsize]), n)
    if spec["delta"] and n:
        rows = u.reshape(shape[0] if len(shape) > 1 else 1, -1)
        np.cumsum(rows, axis=1, dtype=u.dtype, out=rows)  # in place: u is fresh
    return u.reshape(shape).view(dtype)


def amz_bytes(arrays: Mapping[str, np.ndarray], header: Mapping[str, Any] | None = None,
              delta: Iterable[str] = ()) -> bytes:
    """An ``.amz`` member: ``AMZ1``, a uint32 (little-endian) header length, the JSON header
    (``sections``: name, dtype, shape, delta, bytes of each array, in order, and ``header``'s
    keys), then each array's zlib stream. ``delta``: the arrays delta-coded along their rows."""
    delta = set(delta)
    specs, payload = [], []
    for name, a in arrays.items():
        spec, data = _section(np.asarray(a), name in delta)
        specs.append({"name": name, **spec})
        payload.append(data)
    head = json.dumps({**(header or {}), "sections": specs}, sort_keys=True, allow_nan=False).encode()
    return AMZ_MAGIC + struct.pack("<I", len(head)) + head + b"".join(payload)


def amz_arrays(data: bytes, where: str) -> tuple[dict[str, np.ndarray], dict]:
    """An ``.amz`` member → (name → array, the header); InputError naming ``where`` if unusable."""
    try:
        if data[:4] != AMZ_MAGIC:
            raise ValueError("not an .amz member (bad magic)")
        (n,) = struct.unpack("<I", data[4:8])
        header = json.loads(data[8 : 8 + n])
        arrays, at = {}, 8 + n
        for spec in header["sections"]:
            end = at + int(spec["bytes"])
            if end > len(data):
                raise ValueError("truncated")
            arrays[spec["name"]] = _unsection(spec, data[at:end], where)
            at = end
        if at != len(data):
            raise ValueError(f"{len(data) - at} bytes after the last section")
    except InputError:
        raise
    except (ValueError, KeyError, TypeError, struct.error, zlib.error) as exc:
        raise InputError(where, f"not a readable .amz member ({type(exc).__name__}: {exc})") from None
    return arrays, header


def float_map_bytes(a: np.ndarray) -> bytes:
    """A float32 map ((H, W) depth or (H, W, 2) correspondences) as an ``.amz`` member, delta-coded."""
    a = np.asarray(a)
    if a.dtype != np.float32:
        raise ShapeError("map", "float32", a.dtype)
    return amz_bytes({"values": a}, {"kind": "map"}, delta=("values",))


def float_map(data: bytes, where: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
    arrays, _ = amz_arrays(data, where)
    a = arrays.get("values")
    if a is None or a.dtype != np.float32 or (shape is not None and a.shape != tuple(shape)):
        raise InputError(where, f"expected a float32 map{'' if shape is None else f' of shape {shape}'}, got "
                                f"{None if a is None else (a.shape, str(a.dtype))}")
    return a


def events_bytes(stream: Any, params: Mapping[str, Any] | None = None) -> bytes:
    """A raw event stream (``kernels.events.EventStream``) and its parameters as ``events0.amz``:
    kept in the stream's order (by time); ``t`` as float64 bits delta-coded (sorted times have
    close bit patterns: ~4.6 bytes an event instead of 8), the pixel as one uint32 y·W + x (or
    ``x``, ``y`` apart if one lies outside the sensor), ``p`` as int8; JSON-able parameters in the
    header, array parameters as sections ``param.NAME``. Lossless for any stream."""
    params = dict(params or {})
    x, y = np.asarray(stream.x, np.int32), np.asarray(stream.y, np.int32)
    h, w = int(stream.height), int(stream.width)
    arrays: dict[str, np.ndarray] = {"t": np.asarray(stream.t, np.float64)}
    if len(x) == 0 or (x.min() >= 0 and y.min() >= 0 and x.max() < w and y.max() < h and h * w < 2**32):
        arrays["pixel"] = y.astype(np.uint32) * np.uint32(w) + x.astype(np.uint32)
    else:
        arrays["x"], arrays["y"] = x, y
    arrays["p"] = np.asarray(stream.p, np.int8)
    arrays.update({f"param.{k}": np.asarray(v) for k, v in params.items() if isinstance(v, np.ndarray)})
    plain = {k: v for k, v in params.items() if not isinstance(v, np.ndarray)}
    return amz_bytes(arrays, {"kind": "events", "height": h, "width": w, "params": plain}, delta=("t",))


def events_stream(data: bytes, where: str) -> tuple[Any, dict]:
    """``events0.amz`` bytes → (EventStream, params), as :func:`events_bytes` was given them."""
    from anymatch_warp.kernels.events import EventStream

    arrays, header = amz_arrays(data, where)
    if header.get("kind") != "events" or "t" not in arrays or "p" not in arrays:
        raise InputError(where, "not an event-stream member")
    h, w = int(header["height"]), int(header["width"])
    if "pixel" in arrays:
        pixel = arrays["pixel"].astype(np.int64)
        y, x = (pixel // w).astype(np.int32), (pixel % w).astype(np.int32)
    else:
        x, y = arrays["x"], arrays["y"]
    n = len(arrays["t"])
    if not (len(x) == len(y) == len(arrays["p"]) == n):
        raise InputError(where, "x, y, t, p of different lengths")
    params = dict(header.get("params", {}))
    params.update({k[len("param."):]: v for k, v in arrays.items() if k.startswith("param.")})
    return EventStream(x, y, arrays["t"], arrays["p"], h, w), params


# ---------------------------------------------------------------------------------------------
# Ground truth as written


def fill_image(image1: np.ndarray, inpainted: np.ndarray) -> np.ndarray:
    """``image1_fill.png``'s content: (S, S, 4) uint8 RGBA, the inpainted pixels of image1 with
    alpha 255, zero elsewhere (so the mostly empty image deflates to a few kB)."""
    out = np.zeros((*inpainted.shape, 4), np.uint8)
    out[inpainted, :3] = image1[inpainted]
    out[inpainted, 3] = 255
    return out


# ---------------------------------------------------------------------------------------------
# Format 2: encoding


@dataclass
class EncodedPair:
    """A pair's format-2 members: name → bytes; ``shared``: the names of the members every pair
    of the source image has with these bytes (a store may keep them once per image);
    ``overrides``: the derived arrays that had to be stored as they are (normally none)."""

    members: dict[str, bytes]
    shared: frozenset[str]
    overrides: tuple[str, ...] = ()


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def to_json(value: Any, **options: Any) -> str:
    """JSON text; numpy arrays/scalars become lists/numbers, NaN becomes null (strict JSON)."""
    return json.dumps(_nan_to_none(value), default=_json_default, allow_nan=False, **options)


def _nan_to_none(value: Any) -> Any:
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {str(k): _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_nan_to_none(v) for v in value]
    if isinstance(value, np.ndarray) and value.dtype.kind == "f":
        return [_nan_to_none(v) for v in value.tolist()]
    return value


def encode_pair(row: Mapping[str, Any], files: Any, *, check: bool = True) -> EncodedPair:
    """A pair as format-2 members.

    Args:
        row: the pair's manifest row without ``files`` (its fields go into meta.json).
        files: the job's ``PairFiles`` (every array as format 1 writes it), with ``depth_rel``
            ((S, S) float32, the relative depth the views were sampled from, or None: then
            depth0 is stored) and ``render`` (the renderer's settings: eps, edge_rtol, near,
            visibility_rtol).
        check: derive the ground truth from the members and compare it with ``files`` bit for
            bit; an array that differs is stored as it is (an override member), so nothing is lost.

    Returns:
        EncodedPair.
    """
    images, arrays = files.images, files.arrays
    members: dict[str, bytes] = {}
    for name in (MODALITY_FILES["rgb"], *list(MODALITY_FILES.values())[1:]):
        if name in images:
            members[file_name(name)] = png_bytes(images[name], name)
    inpainted = np.asarray(images["valid1"]) == 0
    members[FILL_MEMBER] = png_bytes(fill_image(np.asarray(images["image1"]), inpainted), FILL_MEMBER)
    depth_rel = getattr(files, "depth_rel", None)
    render = dict(getattr(files, "render", None) or {})
    params = dict(row.get("params") or {})
    derive: dict[str, Any] = {**render}
    if row.get("synthesis") == "homography":  # no depth: everything derives from image0 and H_0to1
        derive = {"source": "homography"}  # (no renderer: its settings play no part)
    elif depth_rel is not None:
        members["depth_rel.amz"] = float_map_bytes(np.asarray(depth_rel, np.float32))
        derive.update(source="depth_rel", alpha=params["alpha"], beta=params["beta"])
    else:
        members["depth0.amz"] = float_map_bytes(np.asarray(arrays["depth0"], np.float32))
        derive.update(source="depth0")
    if files.events is not None:
        members[EVENTS_MEMBER] = events_bytes(*files.events)
    meta = {"pair_id": row["pair_id"], **{k: v for k, v in row.items() if k != "pair_id"}, **files.meta}
    meta.update(format_version=2, derive=derive)
    meta.pop("files", None)
    overrides: list[str] = []
    if check:
        members[META_MEMBER] = to_json(meta).encode()
        names = [n for n in DERIVED_NAMES if n in arrays or n not in (*DEPTH_NAMES, *CORR_NAMES)]
        derived = pair_arrays(members, names, version=2, pair_id=str(row["pair_id"]))
        expected = {"image1": images["image1"], "image1_raw": images["image1_raw"],
                    "valid1": np.asarray(images["valid1"]) > 0, "visible0": np.asarray(images["visible0"]) > 0,
                    **{k: arrays[k] for k in (*DEPTH_NAMES, *CORR_NAMES) if k in arrays}}
        for name, want in expected.items():
            want = np.asarray(want)
            got = derived[name]
            if got.shape != want.shape or got.dtype != want.dtype or not np.array_equal(
                    got, want, equal_nan=want.dtype.kind == "f"):
                overrides.append(name)
                member = OVERRIDE_MEMBERS[name]
                if name in MASK_NAMES:
                    members[member] = png_bytes(want.astype(np.uint8) * 255, member)
                elif member.endswith(".png"):
                    members[member] = png_bytes(want, member)
                else:
                    members[member] = float_map_bytes(want.astype(np.float32))
        if overrides:
            meta["stored"] = overrides
    members[META_MEMBER] = (to_json(meta, indent=1) + "\n").encode()
    shared = frozenset(m for m in members if m in SHARED_MEMBERS)
    return EncodedPair(dict(sorted(members.items())), shared, tuple(overrides))


# ---------------------------------------------------------------------------------------------
# Both formats: decoding


class PairMembers:
    """A pair's members by name (``image0.png``), each as bytes, as a path read on first use, or
    as a function returning the bytes on first use (a shard's member); a missing or unreadable
    member is an InputError naming its file (or member) and the pair."""

    def __init__(self, members: Mapping[str, bytes | Path | Callable[[], bytes]], *, pair_id: str, where: str = ""):
        self._members = {str(k): v for k, v in members.items()}
        self.pair_id, self.where = pair_id, where

    def __contains__(self, name: str) -> bool:
        return name in self._members

    def names(self) -> list[str]:
        return sorted(self._members)

    def place(self, name: str) -> str:
        """Where member ``name`` is: its file, or ``WHERE:name``."""
        value = self._members.get(name)
        if isinstance(value, Path):
            return str(value)
        return f"{self.where}:{name}" if self.where else name

    def error(self, name: str, reason: str) -> InputError:
        return InputError(self.place(name), f"pair {self.pair_id}: {reason}")

    def bytes(self, name: str) -> bytes:
        value = self._members.get(name)
        if value is None:
            raise self.error(name, f"no member {name!r}")
        if isinstance(value, Path):
            try:
                return value.read_bytes()
            except OSError as exc:
                raise self.error(name, f"missing or unreadable ({type(exc).__name__})") from None
        if callable(value):
            return value()  # its InputError names the shard and the pair
        return bytes(value)

    def decode(self, name: str, decoder: Callable[[bytes, str], Any]) -> Any:
        """``decoder(bytes, where)`` with any InputError it raises naming this pair."""
        try:
            return decoder(self.bytes(name), self.place(name))
        except InputError as exc:
            if f"pair {self.pair_id}:" in exc.reason:
                raise
            raise self.error(name, exc.reason) from None


def members_of_row(root: str | Path, row: Mapping[str, Any]) -> PairMembers:
    """The members of a pair from its manifest row: in the folder layout its files (``files``:
    stem → path relative to OUT), in the shard layout its members in a shard (``files``: stem →
    member name), read through the shards' index on first use."""
    root = Path(root)
    files = row.get("files") or {}
    pair_id = str(row.get("pair_id", "?"))
    shards = shard_reader(root) if is_shard_layout(root) else None
    members: dict[str, Any] = {}
    for key, rel in files.items():
        stem = Path(key).stem
        # format 1 names a file by its key (its stem), whatever the path's file name
        name = file_name(stem) if int(row.get("format_version", 1)) == 1 and stem in SUFFIXES else Path(rel).name
        if shards is None:
            members[name] = root / rel
        else:
            members[name] = lambda n=name: shards.members(pair_id, [n])[n]
    where = root / SHARDS_DIR if shards is not None else root / "pairs" / pair_id
    return PairMembers(members, pair_id=pair_id, where=str(where))


def _meta(data: bytes, where: str) -> dict:
    try:
        meta = json.loads(data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(where, f"not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise InputError(where, "expected a JSON object")
    return meta


def _npy(data: bytes, where: str) -> np.ndarray:
    try:
        return np.load(io.BytesIO(data), allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(where, f"not a readable .npy file ({exc})") from None


def _rgb(image: np.ndarray, where: str) -> np.ndarray:
    if image.ndim == 2:
        return np.repeat(image[..., None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise InputError(where, f"expected an RGB image, got shape {image.shape}")
    return np.ascontiguousarray(image[..., :3])


def _mask(image: np.ndarray, where: str) -> np.ndarray:
    if image.ndim != 2:
        raise InputError(where, f"expected a grey mask, got shape {image.shape}")
    return image > 127


def meta_matrices(meta: Mapping[str, Any], where: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K0, K1 (3, 3) and T_0to1 (4, 4), float64, from a pair's meta.json content (InputError naming
    ``where`` otherwise)."""
    try:
        K0, K1, T = (np.asarray(meta[k], np.float64) for k in ("K0", "K1", "T_0to1"))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(where, f"not a readable meta.json with K0, K1, T_0to1 ({type(exc).__name__}: {exc})") from None
    if K0.shape != (3, 3) or K1.shape != (3, 3) or T.shape != (4, 4):
        raise InputError(where, f"expected K0, K1 (3, 3) and T_0to1 (4, 4), got {K0.shape}, {K1.shape}, {T.shape}")
    return K0, K1, T


def pair_arrays(members: PairMembers | Mapping[str, bytes | Path], names: Iterable[str], *, version: int,
                pair_id: str = "?") -> dict[str, Any]:
    """A pair's arrays by name, from format 1 or 2 (the one reader of pair content).

    Args:
        members: the pair's members (PairMembers, or a mapping name → bytes or path).
        names: any of :data:`ARRAY_NAMES`: images (S, S, 3) uint8 RGB (a grey file replicated);
            ``valid1``, ``visible0`` (S, S) bool; ``depth0``, ``depth1`` (S, S) float32 z, 0 =
            none; ``corr1to0``, ``corr0to1`` (S, S, 2) float32 pixel (x, y), NaN = none;
            ``events0`` (EventStream, params); ``meta`` the dict of meta.json.
        version: the pair's ``format_version``.

    Returns:
        name → value, the same values for a pair in either format.

    Raises:
        InputError: a member is missing or unreadable; names its file and the pair.
    """
    m = members if isinstance(members, PairMembers) else PairMembers(members, pair_id=pair_id)
    names = list(names)
    unknown = [n for n in names if n not in ARRAY_NAMES]
    if unknown:
        raise ValueError(f"unknown pair arrays {unknown}; known: {list(ARRAY_NAMES)}")
    if version == 1:
        return {n: _read_v1(m, n) for n in names}
    if version != 2:
        raise m.error(META_MEMBER, f"format_version {version!r} is not supported")
    stored = {n for n in names if OVERRIDE_MEMBERS.get(n) in m}  # the writer's check found a difference
    to_derive = [n for n in dict.fromkeys(names) if n in DERIVED_NAMES and n not in stored]
    # meta.json and image0 are decoded once where both the caller and the derivation need them
    meta = m.decode(META_MEMBER, _meta) if "meta" in names or to_derive else None
    image0 = _read_image(m, "image0") if "image0" in names and to_derive else None
    derived = derive_pair(m, to_derive, meta=meta, image0=image0) if to_derive else {}
    out: dict[str, Any] = {}
    for n in names:
        if n == "meta":
            out[n] = meta
        elif n == "events0":
            out[n] = m.decode(EVENTS_MEMBER, events_stream)
        elif n in stored:
            out[n] = _read_member(m, OVERRIDE_MEMBERS[n], n)
        elif n in DERIVED_NAMES:
            if n not in derived:
                raise m.error(META_MEMBER, f"a homography pair has no {n}")
            out[n] = derived[n]
        elif n == "image0" and image0 is not None:
            out[n] = image0
        else:
            out[n] = _read_image(m, n)
    return out


def _read_image(m: PairMembers, name: str) -> np.ndarray:
    """Image ``name`` of the pair's members: (S, S, 3) uint8 RGB (a grey file replicated)."""
    return m.decode(file_name(name), lambda b, w: _rgb(png_array(b, w), w))


def _read_member(m: PairMembers, member: str, name: str) -> Any:
    if name in MASK_NAMES:
        return m.decode(member, lambda b, w: _mask(png_array(b, w), w))
    if member.endswith(".png"):
        return m.decode(member, lambda b, w: _rgb(png_array(b, w), w))
    return m.decode(member, float_map)


def _read_v1(m: PairMembers, name: str) -> Any:
    member = file_name(name)
    if name == "meta":
        return m.decode(member, _meta)
    if name == "events0":
        from anymatch_warp.data.events_file import load_events

        return m.decode(member, lambda b, w: load_events(io.BytesIO(b), where=w))
    if name in MASK_NAMES:
        return m.decode(member, lambda b, w: _mask(png_array(b, w), w))
    if name in IMAGE_NAMES:
        return m.decode(member, lambda b, w: _rgb(png_array(b, w), w))
    want = 3 if name in CORR_NAMES else 2

    def array(b: bytes, where: str) -> np.ndarray:
        a = _npy(b, where)
        if a.ndim != want or a.dtype.kind != "f" or (want == 3 and a.shape[2] != 2):
            raise InputError(where, f"expected a float {'(S, S, 2)' if want == 3 else '(S, S)'} array, got "
                                    f"{a.shape} {a.dtype}")
        return np.asarray(a, np.float32)

    return m.decode(member, array)


def derive_pair(m: PairMembers, names: Iterable[str] = DERIVED_NAMES, *, meta: Mapping[str, Any] | None = None,
                image0: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Format 2's derived arrays (:data:`DERIVED_NAMES`), by re-running the view synthesis of
    ``stages.views`` on Warp's CPU device from the stored depth, camera and settings, or for a
    homography pair (``derive.source`` "homography") ``stages.homography``'s float64 warp of
    image0 by the stored ``H_0to1`` (no depth0/depth1: a homography pair has none).

    Args:
        m: the pair's members.
        names: the derived arrays wanted (default all); only the work they need is done (the
            renderer's view-0 pass only for corr0to1 or visible0, the masking only of the
            masked arrays wanted), and each is the same bits as when all are derived.
        meta, image0: the pair's meta.json content and its image0 ((S, S, 3) uint8 RGB), where
            the caller has decoded them already.

    Returns:
        name → array, for ``names`` (a homography pair: without depth0 and depth1).
    """
    from anymatch_warp.stages.inpaint import masked_ground_truth

    names = list(dict.fromkeys(names))
    want = set(names)
    if want - set(DERIVED_NAMES):
        raise ValueError(f"not derived arrays: {sorted(want - set(DERIVED_NAMES))}; derived: {list(DERIVED_NAMES)}")
    if meta is None:
        meta = m.decode(META_MEMBER, _meta)
    settings = meta.get("derive")
    if not isinstance(settings, dict) or settings.get("source") not in ("depth_rel", "depth0", "homography"):
        raise m.error(META_MEMBER, "no 'derive' object with source depth_rel, depth0 or homography")
    if image0 is None:
        image0 = _read_image(m, "image0")
    fill = m.decode(FILL_MEMBER, _png_decoded)  # B, G, R, A: its channels are reordered only where used
    size = image0.shape[:2]
    if fill.shape != (*size, 4):
        raise m.error(FILL_MEMBER, f"expected an RGBA image of {size}, got shape {fill.shape}")
    depth0 = None
    if settings["source"] == "homography":
        view = _homography_view(m, meta, image0)
    else:
        view, depth0 = _rendered_view(m, meta, settings, image0, view0_maps=bool(want & {"corr0to1", "visible0"}))
    alpha = cv2.extractChannel(fill, 3)
    inpainted = alpha > 0

    def wanted(name: str, a: Any) -> np.ndarray | None:  # a batch of one, where ``name`` needs it
        return None if a is None or name not in want else np.asarray(a)[None]

    valid1, depth1, corr1to0, visible0 = (None if a is None else a[0] for a in masked_ground_truth(
        np.asarray(view.valid1)[None], inpainted[None], wanted("depth1", view.depth1),
        wanted("corr1to0", view.corr1to0), wanted("visible0", view.corr0to1), wanted("visible0", view.visible0)))
    out = {"valid1": valid1, "depth1": depth1, "corr1to0": corr1to0, "visible0": visible0, "image1_raw": view.image1}
    if "image1" in want:  # image1_raw with the fill's pixels where its alpha is > 0 (the inpainted ones)
        image1 = np.array(view.image1, np.uint8, order="C")
        out["image1"] = cv2.copyTo(cv2.cvtColor(fill, cv2.COLOR_BGRA2RGB), alpha, image1)
    if "corr0to1" in want:
        out["corr0to1"] = np.asarray(view.corr0to1, np.float32)
    if depth0 is not None:
        out["depth0"] = np.asarray(depth0, np.float32)
    return {n: out[n] for n in names if out.get(n) is not None}


def _rendered_view(m: PairMembers, meta: Mapping[str, Any], settings: Mapping[str, Any],
                   image0: np.ndarray, *, view0_maps: bool = True) -> tuple[Any, np.ndarray]:
    """(the ViewSynthesis of view 0, depth0 (S, S) float32) re-rendered on the CPU, without its
    overlaps (no pair array needs them); without ``view0_maps``, without corr0to1 and visible0
    either (the renderer skips that pass)."""
    from anymatch_warp.stages.views import renderer_for

    K0, K1, T = meta_matrices(meta, m.place(META_MEMBER))
    size = image0.shape[:2]
    try:
        options = {k: float(settings[k]) for k in ("edge_rtol", "near", "visibility_rtol")}
        renderer = renderer_for("cpu")
        if settings["source"] == "depth_rel":
            depth_rel = m.decode("depth_rel.amz", lambda b, w: float_map(b, w, size))
            alpha = np.array([settings["alpha"]], np.float32)
            beta = np.array([settings["beta"]], np.float32)
            depth0, views = renderer.sample(image0, depth_rel, alpha, beta, K0[None], T[None],
                                            eps=float(settings["eps"]), view0_maps=view0_maps, overlaps=False,
                                            **options)
            depth0 = depth0[0]
        else:
            depth0 = m.decode("depth0.amz", lambda b, w: float_map(b, w, size))
            views = renderer.synthesize(image0, depth0[None], K0, K1, T, view0_maps=view0_maps, overlaps=False,
                                        **options)
    except (KeyError, TypeError, ValueError) as exc:
        raise m.error(META_MEMBER, f"unusable 'derive' settings ({type(exc).__name__}: {exc})") from None
    return views.view(0), depth0


def _homography_view(m: PairMembers, meta: Mapping[str, Any], image0: np.ndarray) -> Any:
    """The HomographySynthesis of image0 by meta's H_0to1 (deterministic float64 numpy)."""
    from anymatch_warp.stages.homography import synthesize_homography

    try:
        H = np.asarray(meta["H_0to1"], np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise m.error(META_MEMBER, f"no usable H_0to1 ({type(exc).__name__}: {exc})") from None
    if H.shape != (3, 3) or not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-12:
        raise m.error(META_MEMBER, f"expected a finite invertible (3, 3) H_0to1, got shape {H.shape}")
    return synthesize_homography(image0, H)


def pair_names(row: Any) -> set[str]:
    """The :data:`ARRAY_NAMES` a pair has, from its manifest row (dict or ``PairRecord``): in
    format 1 its files; in format 2 its stored members and every derived array."""
    row = getattr(row, "row", row)
    stems = {Path(rel).stem for rel in (row.get("files") or {}).values()} | set(row.get("files") or {})
    have = {n for n in ARRAY_NAMES if n in stems}
    if int(row.get("format_version", 1)) == 2:
        have |= set(DERIVED_NAMES) - (set(DEPTH_NAMES) if row.get("synthesis") == "homography" else set())
    return have


def read_pair(root: str | Path, row: Any, names: Iterable[str]) -> dict[str, Any]:
    """:func:`pair_arrays` of a pair folder, from its manifest row (a dict or a ``PairRecord``)."""
    row = getattr(row, "row", row)
    return pair_arrays(members_of_row(root, row), names, version=int(row.get("format_version", 1)))
