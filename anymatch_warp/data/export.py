"""Scene-info indices over an anymatch-warp OUT folder, in the formats LoFTR/EfficientLoFTR and
RoMa/DKM training read, so their unmodified MegaDepth training code runs on the pairs.

Every pair is two images of its own little world: camera 0 at the identity and camera 1 at
``T_0to1`` (poses are world-to-camera 4×4, as MegaDepth's), so both readers' relative pose
``poses[j] @ inv(poses[i])`` gives back ``T_0to1``. Pairs are grouped into "scenes" of at most
``pairs_per_scene`` pairs and one view-0 modality each (both trainers sample scenes in a balanced
way, so scene size sets how often a pair is seen). A pair's overlap score is
min(overlap0, overlap1). Depth maps are written beside the pair's files as ``depth0.h5`` /
``depth1.h5`` (``depth0_x{scale}.h5``, … at a ``depth_scale`` other than the default) with one
``depth`` dataset, (S, S) float32 z-depth, 0 = no value (both trainers read
depth through h5py; h5py is needed here too: ``pip install h5py``, or the ``h5`` extra).

The trainers read image and depth files by path relative to a data root. In the folder layout
that is OUT and the files are the pair folders' own (a format-2 pair's derived image1 is written
there as ``image1.png``). A shard-layout dataset has no pair folders: DEST gets a mirror of
them, ``DEST/pairs/<pair_id>/`` (``rejected/`` for rejected pairs) with the images the index
names as PNG (a stored member's bytes as they are) and the depth .h5 files, and the data root
defaults to DEST. The paths are relative to the data root in both, so the two layouts of one
render give the same index, byte for byte (``_IndexFiles``).

Depth units: the trainers' projection divides by z + 1e-4 (a guard against z = 0), which moves a
projected pixel (x, y) by about (x, y)·1e-4/z. The rendered depth is in the depth stage's
normalised units (view 0's largest depth is 1; about 0.1–1.5 on the demo), where that is up to a
pixel; so the exports scale the whole world by ``depth_scale`` (default ``DEPTH_SCALE`` = 1000):
depth and the translation of ``T_0to1`` are multiplied by it (intrinsics, images and
correspondences are unchanged, the geometry is the same), and the guard's shift falls below
0.002 px at 512². Every index records the factor under ``depth_scale`` and every depth file as
its ``depth_scale`` attribute; divide by it to get the dataset's units back.

Both indices are pickles whose arrays are rebuilt through ``numpy.array`` (``_PortablePickler``),
so numpy 1.x and 2.x read them alike.

- ``export_loftr``: ``DEST/scene_info/<scene>.npz`` and ``DEST/train_list.txt`` naming the
  scenes. Like LoFTR's own MegaDepth indices, a scene file is a *pickled dict* under the .npz
  name (``np.load(path, allow_pickle=True)`` unpickles it, and ``MegaDepthDataset`` then does
  ``del scene_info['pair_infos']``, which a real npz refuses): ``image_paths``, ``depth_paths``
  (object arrays of str, relative to the data root), ``intrinsics`` (N, 3, 3) float64, ``poses``
  (N, 4, 4) float64, ``depth_scale`` (float) and ``pair_infos``, a list of
  ``(array([i, j]), overlap, central_matches)`` as ``src/datasets/megadepth.py`` unpacks it.
  ``central_matches`` (LoFTR does not read it) is (1, 4) float32: (x0, y0, x1, y1) of the
  ground-truth match whose view-1 pixel is nearest the centroid of view 1's reprojected pixels
  (NaN if none). Intrinsics keep the project's convention (pixel centre of column j at x = j).
- ``export_roma``: ``DEST/prep_scene_info/<scene>.npy``, a pickled dict with ``image_paths``,
  ``depth_paths``, ``intrinsics``, ``poses``, ``pairs`` (M, 2) int64, ``overlaps`` (M,) float64
  and ``depth_scale``, as ``romatch/datasets/megadepth.py`` reads it. RoMa places pixel centres
  at j + 0.5 (its ``warp_kpts`` maps normalised coordinates to [0.5, W − 0.5]), so its intrinsics
  are shifted by +0.5 px in cx and cy.

- ``export_webdataset``: ``DEST/<prefix>-000000.tar``, … WebDataset shards of ``pairs_per_shard``
  pairs each, in manifest order: every file of a pair under the sample key (the pair id with
  ``.`` made ``_``, since WebDataset's key ends at the first dot), named as in the pair folder
  (``KEY.image0.png``, ``KEY.corr1to0.npy``, ``KEY.meta.json``, …), plus ``KEY.manifest.json``,
  the pair's manifest row. ``DEST/shards.json`` lists the shards. The tar members carry fixed
  dates and owners, so the same pairs give the same bytes.

Pairs of the homography-synthesis baseline (``synthesis: homography``) have no depth, intrinsics
or pose, which LoFTR's and RoMa's MegaDepth readers need: ``export_loftr``/``export_roma`` refuse
them with a one-line InputError naming the first one; ``export_webdataset`` packs them like any
pair (their meta.json holds ``H_0to1``).

docs/LOADER.md says how to point the trainers' configs at the result.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import tarfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from anymatch_warp.data.codec import members_of_row, meta_matrices, pair_arrays, png_bytes
from anymatch_warp.data.format import (
    MANIFEST,
    META_MEMBER,
    MODALITIES,
    MODALITY_FILES,
    PairRecord,
    file_name,
    pair_folder,
)
from anymatch_warp.data.format import read_pairs as read_manifest
from anymatch_warp.data.loader import AnymatchPairs, LoaderConfig, PairFilter, select_pairs
from anymatch_warp.data.shards import is_shard_layout, sample_key, shard_reader, tar_member, write_atomically
from anymatch_warp.errors import ConfigError, InputError

# RoMa's pixel frame has pixel (i, j) centred at (j + 0.5, i + 0.5).
_CORNER_FRAME = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
# The factor depth and translation are exported in (module doc: the trainers' z + 1e-4 guard).
DEPTH_SCALE = 1000.0


@dataclass
class ExportResult:
    """What an exporter wrote.

    scenes: the index files, in order.
    list_path: LoFTR's scene list (``train_list.txt``), None for RoMa.
    pairs_per_modality: number of pairs exported per view-0 modality.
    depth_files: number of .h5 depth files (re)written.
    """

    dest: Path
    scenes: list[Path] = field(default_factory=list)
    list_path: Path | None = None
    pairs_per_modality: dict[str, int] = field(default_factory=dict)
    depth_files: int = 0
    depth_scale: float = 1.0  # the factor exported depth and translation carry (module doc)
    kind: str = "scene"  # what ``scenes`` holds: "scene" index files or WebDataset "shard"s


def _h5py():
    try:
        import h5py
    except ImportError:
        raise ConfigError("exporting depth for LoFTR/RoMa needs h5py (both trainers read depth as .h5): "
                          "pip install h5py") from None
    return h5py


def _check_depth_scale(depth_scale: float) -> float:
    if isinstance(depth_scale, bool) or not isinstance(depth_scale, (int, float, np.floating, np.integer)) \
            or not math.isfinite(depth_scale) or depth_scale <= 0:
        raise ConfigError(f"depth_scale: expected a finite number > 0, got {depth_scale!r}")
    return float(depth_scale)


class _IndexFiles:
    """The files an index names, relative to ``base``, made where the dataset has none.

    The folder layout: ``base`` is OUT; a pair's image files are its own, and what is not a file
    there (a format-2 pair's derived image1, the depth .h5 files) is written into the pair's
    folder. The shard layout: ``base`` is DEST, which gets a mirror of the folder layout's pair
    folders (``pairs/<pair_id>/`` or ``rejected/<pair_id>/``) holding the files the index names:
    the images as PNG (a stored member's bytes as they are, a derived image1 encoded as the
    folder layout's) and the depth .h5 files. So the paths relative to ``base``, and the index,
    are the same for both layouts of a dataset.

    A file made before is reused while it is newer than the pair's source (its files; its shard or
    staged file) and, for depth, has the same ``depth_scale``.
    """

    def __init__(self, root: Path, dest: Path):
        self.root = root
        self.shards = shard_reader(root) if is_shard_layout(root) else None
        self.base = dest if self.shards is not None else root

    def folder(self, record: PairRecord) -> Path:
        """The pair's folder, relative to ``base`` (in the folder layout the folder of its meta.json)."""
        return Path(record.files["meta"]).parent if self.shards is None else Path(pair_folder(record.row))

    def _source_mtime(self, record: PairRecord) -> int | None:
        """When the pair's stored bytes last changed (ns), or None if they cannot be found."""
        if self.shards is None:
            return max((f.stat().st_mtime_ns for f in (self.root / r for r in set(record.files.values()))
                        if f.is_file()), default=0)
        index = self.shards.where.get(record.pair_id)
        path = index.path if index is not None else self.shards.staged.get(record.pair_id, (None, None))[1]
        try:
            return path.stat().st_mtime_ns if path is not None else None
        except OSError:
            return None

    def _current(self, path: Path, record: PairRecord) -> bool:
        newest = self._source_mtime(record)
        return newest is not None and path.is_file() and path.stat().st_mtime_ns >= newest

    def image(self, record: PairRecord, stem: str) -> str:
        """The PNG of image ``stem`` (``image0``, ``image0_ir``, ``image1``, ...) of the pair,
        relative to ``base``, written first where the dataset has no such file."""
        if self.shards is None and stem in record.files:
            return record.files[stem]
        name = file_name(stem)
        rel = (self.folder(record) / name).as_posix()
        path = self.base / rel
        if not self._current(path, record):
            members = members_of_row(self.root, record.row)
            if stem in record.files:  # a stored member: its bytes as they are
                data = members.bytes(name)
            else:  # derived (format 2's image1): encoded as the folder layout's image1.png
                data = png_bytes(pair_arrays(members, [stem], version=record.format_version)[stem], name)
            path.parent.mkdir(parents=True, exist_ok=True)
            write_atomically(path, [data], durable=False)
        return rel

    def depth(self, record: PairRecord, view: str, depth_scale: float) -> str:
        """The depth file of ``view`` at ``depth_scale`` in the pair's folder, relative to
        ``base``: ``depth{view}.h5`` at DEPTH_SCALE, ``depth{view}_x{scale}.h5`` at another
        scale, so exports at different scales never overwrite each other's depth."""
        name = f"depth{view}.h5" if depth_scale == DEPTH_SCALE else f"depth{view}_x{depth_scale:g}.h5"
        return (self.folder(record) / name).as_posix()

    def depth_current(self, record: PairRecord, rel: str, depth_scale: float, h5py) -> bool:
        """Whether ``rel`` holds this pair's depth at ``depth_scale``: written after the pair's
        source and with the same scale attribute."""
        h5 = self.base / rel
        if not self._current(h5, record):
            return False
        try:
            with h5py.File(h5, "r") as f:
                return float(f["depth"].attrs.get("depth_scale", 1.0)) == depth_scale
        except (OSError, KeyError):
            return False

    def write_depth(self, rel: str, depth: np.ndarray, depth_scale: float, h5py) -> None:
        """Write (H, W) z-depth times ``depth_scale`` as float32 dataset ``depth`` (0 stays 0)."""
        h5 = self.base / rel
        h5.parent.mkdir(parents=True, exist_ok=True)
        tmp = h5.with_name(h5.name + ".tmp")
        with h5py.File(tmp, "w") as f:
            dataset = f.create_dataset("depth", data=(np.asarray(depth, np.float64) * depth_scale).astype(np.float32))
            dataset.attrs["depth_scale"] = depth_scale
        os.replace(tmp, h5)  # a killed export leaves no half-written file under the real name

    def matrices(self, record: PairRecord) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """K0, K1 (3, 3) and T_0to1 (4, 4) float64 of the pair, from its meta.json (either layout)."""
        members = members_of_row(self.root, record.row)
        meta = pair_arrays(members, ["meta"], version=record.format_version)["meta"]
        try:
            return meta_matrices(meta, members.place(META_MEMBER))
        except InputError as exc:
            raise members.error(META_MEMBER, exc.reason) from None


def _central_match(corr1to0: np.ndarray) -> np.ndarray:
    """(1, 4) float32 (x0, y0, x1, y1): the match at view 1's valid pixel nearest the centroid of
    the valid pixels of ``corr1to0`` ((H, W, 2) float32, NaN where none); NaN where there is none."""
    match = np.full((1, 4), np.nan, np.float32)
    ok = np.isfinite(corr1to0).all(-1)
    ys, xs = np.nonzero(ok)
    if len(xs):
        k = int(np.argmin((xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2))
        match[0] = (*corr1to0[ys[k], xs[k]], xs[k], ys[k])
    return match


def _scaled_pose(T_0to1: np.ndarray, depth_scale: float) -> np.ndarray:
    """(4, 4) float64: ``T_0to1`` with its translation times ``depth_scale``."""
    T = np.array(T_0to1, np.float64)
    T[:3, 3] *= depth_scale
    return T


@dataclass
class _Scene:
    name: str
    modality: str
    image_paths: list[str] = field(default_factory=list)
    depth_paths: list[str] = field(default_factory=list)
    intrinsics: list[np.ndarray] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    overlaps: list[float] = field(default_factory=list)
    central_matches: list[np.ndarray] = field(default_factory=list)

    @property
    def pairs(self) -> np.ndarray:
        n = len(self.overlaps)
        return np.stack([np.arange(n) * 2, np.arange(n) * 2 + 1], 1).astype(np.int64).reshape(n, 2)

    def arrays(self) -> dict[str, np.ndarray]:
        return {  # paths as object arrays of str, like MegaDepth's own indices
            "image_paths": np.array(self.image_paths, dtype=object),
            "depth_paths": np.array(self.depth_paths, dtype=object),
            "intrinsics": np.array(self.intrinsics, np.float64).reshape(-1, 3, 3),
            "poses": np.array(self.poses, np.float64).reshape(-1, 4, 4),
        }


def _check_options(modalities: Sequence[str], pairs_per_scene: int, scene_prefix: str) -> tuple[str, ...]:
    if isinstance(modalities, str):
        modalities = (modalities,)
    modalities = tuple(modalities)
    if not modalities or any(m not in MODALITIES for m in modalities) or len(set(modalities)) != len(modalities):
        raise ConfigError(f"modalities: expected distinct names from {list(MODALITIES)}, got {list(modalities)}")
    if isinstance(pairs_per_scene, bool) or not isinstance(pairs_per_scene, (int, np.integer)) or pairs_per_scene < 1:
        raise ConfigError(f"pairs_per_scene: expected an integer ≥ 1, got {pairs_per_scene!r}")
    if not scene_prefix or any(c in scene_prefix for c in "/\\. \t\n"):
        raise ConfigError(f"scene_prefix: expected a plain name without '/', '.' or spaces, got {scene_prefix!r}")
    return modalities


def _build_scenes(root: Path, files: _IndexFiles, pair_filter: PairFilter, modalities: tuple[str, ...],
                  pairs_per_scene: int, scene_prefix: str, data_root: Path, depth_scale: float,
                  with_central_matches: bool) -> tuple[list[_Scene], int]:
    """The scenes of each modality, reading each pair's arrays through ``AnymatchPairs`` (so every
    format and layout the loader reads exports the same way); writes the files ``files`` makes
    (depth .h5, and images where the dataset has no file) that are not current. Returns the
    scenes and the number of depth files written."""
    h5py = _h5py()
    rel_to_data = lambda rel: Path(os.path.relpath(files.base / rel, data_root)).as_posix()  # noqa: E731
    depth_done: dict[str, tuple[str, str]] = {}
    central: dict[str, np.ndarray] = {}
    written = 0
    scenes: list[_Scene] = []
    for modality in modalities:
        # corr only where a central match is wanted; resize/crop off: the arrays as stored
        pairs = AnymatchPairs(root, LoaderConfig(modalities=modality, filter=pair_filter, corr=with_central_matches))
        for start in range(0, len(pairs), pairs_per_scene):
            scene = _Scene(f"{scene_prefix}_{modality}_{start // pairs_per_scene:04d}", modality)
            for index in range(start, min(start + pairs_per_scene, len(pairs))):
                record = pairs.records[index]
                K0, K1, T_0to1 = files.matrices(record)
                rels = (files.depth(record, "0", depth_scale), files.depth(record, "1", depth_scale))
                needs_depth = record.pair_id not in depth_done and not all(
                    files.depth_current(record, rel, depth_scale, h5py) for rel in rels)
                if needs_depth or (with_central_matches and record.pair_id not in central):
                    sample = pairs[index]
                    if needs_depth:
                        for view, rel in zip("01", rels):
                            files.write_depth(rel, sample[f"depth{view}"].numpy(), depth_scale, h5py)
                        written += 2
                    if with_central_matches:
                        central[record.pair_id] = _central_match(sample["corr1to0"].numpy())
                depth_done[record.pair_id] = rels
                scene.image_paths += [rel_to_data(files.image(record, MODALITY_FILES[modality])),
                                      rel_to_data(files.image(record, "image1"))]
                scene.depth_paths += [rel_to_data(rel) for rel in rels]
                scene.intrinsics += [K0, K1]
                scene.poses += [np.eye(4), _scaled_pose(T_0to1, depth_scale)]
                scene.overlaps.append(record.overlap)
                if with_central_matches:
                    scene.central_matches.append(central[record.pair_id])
            scenes.append(scene)
    return scenes, written


def _prepare(root, dest, default_dest, modalities, pair_filter, pairs_per_scene, scene_prefix, data_root,
             depth_scale):
    """Checked options; ``default_dest``: (for the folder layout, for the shard layout), relative to root."""
    root = Path(root)
    modalities = _check_options(modalities, pairs_per_scene, scene_prefix)
    depth_scale = _check_depth_scale(depth_scale)
    if not isinstance(pair_filter, PairFilter):
        pair_filter = PairFilter.from_dict(pair_filter)
    # InputError for a folder without a manifest, before any file is written
    records = select_pairs(read_manifest(root), pair_filter)
    homography = [r for r in records if r.synthesis == "homography"]
    if homography:
        raise InputError(root / MANIFEST, f"{len(homography)} pair(s), e.g. {homography[0].pair_id}, are "
                                          "homography-synthesis pairs: they have no depth, intrinsics or pose for a "
                                          "MegaDepth-style index; export them with --format wds or read them with "
                                          "AnymatchPairs (H_0to1)")
    dest = Path(dest) if dest is not None else root / default_dest[is_shard_layout(root)]
    files = _IndexFiles(root, dest)
    data_root = Path(data_root) if data_root is not None else files.base
    return root, dest, files, data_root, modalities, pair_filter, depth_scale


def _save_atomically(path: Path, save) -> None:
    """``save(file)`` into a temporary file beside ``path``, then rename it to ``path``. The
    temporary name ends in ``.tmp``, so no reader that lists ``*.npy`` / ``*.npz`` picks it up."""
    tmp = path.with_name(path.name + ".tmp")
    save(tmp)
    os.replace(tmp, path)


class _PortablePickler(pickle.Pickler):
    """Pickles numpy arrays as ``numpy.array(list, dtype)`` and numpy scalars as Python numbers, so
    the file names no numpy-internal module (numpy 2 pickles arrays through ``numpy._core``,
    which numpy < 1.26 cannot import, and LoFTR's documented environment is Python 3.8, where
    numpy stops at 1.24). The arrays come back with the same dtype, shape and values."""

    def reducer_override(self, obj):
        if isinstance(obj, np.ndarray):
            return np.array, (obj.tolist(), "O" if obj.dtype == object else obj.dtype.str)
        if isinstance(obj, np.generic):
            return type(obj.item()), (obj.item(),)
        return NotImplemented


def _pickle_to(path: Path, info: dict) -> None:
    """``info`` as a bare pickle (what LoFTR's indices are; ``np.load(allow_pickle=True)`` reads it)."""
    with open(path, "wb") as f:
        _PortablePickler(f, protocol=2).dump(info)


def _save_object_npy(path: Path, info: dict) -> None:
    """``info`` as a .npy file of a 0-d object array, as ``np.save(path, info)`` writes it, with
    the payload pickled portably (``np.load(path, allow_pickle=True).item()`` reads it)."""
    holder = np.empty((), dtype=object)
    holder[()] = info
    with open(path, "wb") as f:  # a file object: np.save would add .npy to a temporary name
        np.lib.format.write_array_header_1_0(f, np.lib.format.header_data_from_array_1_0(holder))
        _PortablePickler(f, protocol=2).dump(holder)


def export_loftr(
    root: str | Path,
    dest: str | Path | None = None,
    *,
    modalities: Sequence[str] = ("rgb",),
    pair_filter: PairFilter | dict = PairFilter(),
    pairs_per_scene: int = 100,
    scene_prefix: str = "anymatch",
    data_root: str | Path | None = None,
    depth_scale: float = DEPTH_SCALE,
) -> ExportResult:
    """Write LoFTR/EfficientLoFTR MegaDepth scene infos for the pairs of OUT folder ``root``.

    Args:
        root: the OUT folder (with manifest.jsonl).
        dest: where to write ``scene_info/*.npz`` and ``train_list.txt``; default ``root/index/loftr``.
        modalities: view-0 modalities; each gets its own scenes (view 1 is RGB). A pair lacking a
            modality's file is left out of that modality's scenes.
        pair_filter: which manifest rows (default: kept pairs).
        pairs_per_scene: scene size (LoFTR samples ``TRAINER.N_SAMPLES_PER_SUBSET`` pairs per scene per epoch).
        scene_prefix: scene names are ``{prefix}_{modality}_{k:04d}``.
        data_root: the folder the trainer's ``TRAIN_DATA_ROOT`` will name; paths are relative to it. Default
            ``root``; for a shard-layout dataset ``dest``, which then holds the files the index names (module doc).
        depth_scale: factor of the exported depth and translation (module doc); > 0.

    Returns:
        ExportResult.
    """
    loftr = Path("index") / "loftr"
    root, dest, files, data_root, modalities, pair_filter, depth_scale = _prepare(
        root, dest, (loftr, loftr), modalities, pair_filter, pairs_per_scene, scene_prefix, data_root, depth_scale)
    scenes, written = _build_scenes(root, files, pair_filter, modalities, pairs_per_scene, scene_prefix, data_root,
                                    depth_scale, with_central_matches=True)
    (dest / "scene_info").mkdir(parents=True, exist_ok=True)
    result = ExportResult(dest, depth_files=written, depth_scale=depth_scale,
                          pairs_per_modality={m: 0 for m in modalities})
    for scene in scenes:
        # a list of tuples, as in LoFTR's own indices (MegaDepthDataset copies and filters it)
        pair_infos = [(np.array([i, j], np.int64), float(scene.overlaps[k]), scene.central_matches[k])
                      for k, (i, j) in enumerate(scene.pairs)]
        info = {**scene.arrays(), "pair_infos": pair_infos, "depth_scale": depth_scale}
        path = dest / "scene_info" / f"{scene.name}.npz"
        _save_atomically(path, lambda p, info=info: _pickle_to(p, info))
        result.scenes.append(path)
        result.pairs_per_modality[scene.modality] += len(scene.overlaps)
    result.list_path = dest / "train_list.txt"
    result.list_path.write_text("".join(f"{s.name}\n" for s in scenes))
    return result


def export_roma(
    root: str | Path,
    dest: str | Path | None = None,
    *,
    modalities: Sequence[str] = ("rgb",),
    pair_filter: PairFilter | dict = PairFilter(),
    pairs_per_scene: int = 100,
    scene_prefix: str = "anymatch",
    data_root: str | Path | None = None,
    depth_scale: float = DEPTH_SCALE,
) -> ExportResult:
    """Write RoMa/DKM ``prep_scene_info`` files for the pairs of OUT folder ``root``.

    Args:
        root: the OUT folder.
        dest: the folder that gets ``prep_scene_info/*.npy``; default ``root`` (RoMa's
            ``MegadepthBuilder(data_root=...)`` looks for ``data_root/prep_scene_info``), and
            ``root/index/roma`` for a shard-layout dataset (which gets the files there too).
        data_root: the folder RoMa's ``data_root`` will name; paths are relative to it. Default ``root``;
            for a shard-layout dataset ``dest``.
        modalities, pair_filter, pairs_per_scene, scene_prefix, depth_scale: as ``export_loftr``.
            Scene names never equal RoMa's hard-coded MegaDepth test/ignore scene names (those are
            digits only).

    Returns:
        ExportResult (list_path None: RoMa lists ``prep_scene_info`` itself).
    """
    root, dest, files, data_root, modalities, pair_filter, depth_scale = _prepare(
        root, dest, (Path("."), Path("index") / "roma"), modalities, pair_filter, pairs_per_scene, scene_prefix,
        data_root, depth_scale)
    scenes, written = _build_scenes(root, files, pair_filter, modalities, pairs_per_scene, scene_prefix, data_root,
                                    depth_scale, with_central_matches=False)
    (dest / "prep_scene_info").mkdir(parents=True, exist_ok=True)
    result = ExportResult(dest, depth_files=written, depth_scale=depth_scale,
                          pairs_per_modality={m: 0 for m in modalities})
    for scene in scenes:
        info: dict[str, Any] = scene.arrays()
        info["intrinsics"] = _CORNER_FRAME @ info["intrinsics"]
        info["pairs"] = scene.pairs
        info["overlaps"] = np.array(scene.overlaps, np.float64)
        info["depth_scale"] = depth_scale
        path = dest / "prep_scene_info" / f"{scene.name}.npy"
        _save_atomically(path, lambda p, info=info: _save_object_npy(p, info))
        result.scenes.append(path)
        result.pairs_per_modality[scene.modality] += len(scene.overlaps)
    return result


def export_webdataset(
    root: str | Path,
    dest: str | Path | None = None,
    *,
    pair_filter: PairFilter | dict = PairFilter(),
    pairs_per_shard: int = 1000,
    shard_prefix: str = "anymatch",
) -> ExportResult:
    """Pack the pairs of OUT folder ``root`` into WebDataset tar shards (module doc).

    Args:
        root: the OUT folder.
        dest: the folder of the shards; default ``root/index/wds``.
        pair_filter: which manifest rows (default: kept pairs).
        pairs_per_shard: pairs (samples) per tar file.
        shard_prefix: shard names are ``{prefix}-{k:06d}.tar``.

    Returns:
        ExportResult with ``kind`` "shard": ``scenes`` the tar files, ``list_path`` shards.json,
        ``pairs_per_modality`` the pairs per view-0 modality present.

    Raises:
        ConfigError: bad options. InputError: no manifest, or a file a row names is missing.
    """
    root = Path(root)
    if isinstance(pairs_per_shard, bool) or not isinstance(pairs_per_shard, (int, np.integer)) or pairs_per_shard < 1:
        raise ConfigError(f"pairs_per_shard: expected an integer ≥ 1, got {pairs_per_shard!r}")
    _check_options(("rgb",), 1, shard_prefix)
    if not isinstance(pair_filter, PairFilter):
        pair_filter = PairFilter.from_dict(pair_filter)
    records = select_pairs(read_manifest(root), pair_filter)
    dest = Path(dest) if dest is not None else root / "index" / "wds"
    dest.mkdir(parents=True, exist_ok=True)
    keys = [sample_key(r.pair_id) for r in records]
    if len(set(keys)) != len(keys):
        raise InputError(root / "manifest.jsonl",
                         "two pair ids map to one WebDataset key (they differ only in '.' vs '_')")
    result = ExportResult(dest, kind="shard", pairs_per_modality={m: 0 for m in MODALITIES})
    shards = shard_reader(root) if is_shard_layout(root) else None
    listing = []
    for k, start in enumerate(range(0, len(records), pairs_per_shard)):
        chunk = records[start : start + pairs_per_shard]
        path = dest / f"{shard_prefix}-{k:06d}.tar"

        def save(tmp: Path, chunk=chunk) -> None:
            with tarfile.open(tmp, "w", format=tarfile.PAX_FORMAT) as archive:
                for record in chunk:
                    key = sample_key(record.pair_id)
                    for rel in sorted(set(record.row.get("files", {}).values())):
                        name = Path(rel).name
                        if shards is not None:  # the shard layout: a member of a shard (InputError naming it)
                            tar_member(archive, f"{key}.{name}", shards.members(record.pair_id, [name])[name])
                            continue
                        file = root / rel
                        if not file.is_file():
                            raise InputError(file, f"named by pair {record.pair_id} in the manifest but missing")
                        tar_member(archive, f"{key}.{name}", file.read_bytes())
                    tar_member(archive, f"{key}.manifest.json", json.dumps(record.row, sort_keys=True).encode())

        _save_atomically(path, save)
        result.scenes.append(path)
        listing.append({"shard": path.name, "pairs": len(chunk), "first": chunk[0].pair_id, "last": chunk[-1].pair_id})
        for record in chunk:
            for m in MODALITIES:
                result.pairs_per_modality[m] += MODALITY_FILES[m] in record.files
    result.pairs_per_modality = {m: n for m, n in result.pairs_per_modality.items() if n}
    result.list_path = dest / "shards.json"
    result.list_path.write_text(json.dumps({"format_version": 1, "pairs": len(records), "shards": listing},
                                           indent=1) + "\n")
    return result


def describe_export(result: ExportResult) -> str:
    """One line describing an export, for a CLI to print."""
    counts = ", ".join(f"{m}: {n}" for m, n in result.pairs_per_modality.items())
    if result.kind == "shard":
        return f"{len(result.scenes)} shard(s) in {result.dest} (pairs with each view-0 modality: {counts or 'none'})"
    return (f"{len(result.scenes)} scene(s) in {result.dest} ({counts} pairs; {result.depth_files} depth .h5 written; "
            f"depth and translation ×{result.depth_scale:g})")


__all__ = ["DEPTH_SCALE", "ExportResult", "describe_export", "export_loftr", "export_roma", "export_webdataset"]
