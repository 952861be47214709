"""The render job: INPUT (photos, RGB-D, or ``demo:N``) → a verified multi-modal matching dataset.

Per batch of ``run.batch_size`` source images (B = images × ``pairs_per_image`` views), each
stage one call for the whole batch, in this order:

1. sources: decode, EXIF, resize + centre crop to S×S (``sources.load_batch``), or a demo scene.
2. depth: relative depth D_r in (0, 1] (``depth.estimate_depth``; demo scenes: their exact depth).
3. views: every view of every image in one renderer call (``views.sample_views_batch``, this
   thread's ``ViewRenderer``), each image's parameters drawn from its own generator (``draw_views``);
   with ``synthesis`` homography, random homographies of the photo instead (``stages.homography``:
   no depth0/depth1, K or T_0to1 written; meta.json and the row carry ``H_0to1``).
4. overlap filter: pairs with overlap0 or overlap1 outside [overlap_min, overlap_max] are discarded.
5. modalities of view 0: IR (per image), depth and normal images (per view: the perturbed depth
   and K differ), events (per image, homography source; per view for ``mesh``; one simulator
   call in the pool, overlapping with the stages after it).
6. inpaint: the holes of view 1, dilated by ``inpaint.dilate`` (``inpaint.inpaint_batch``: one
   device call for the harmonic fill; a network backend (LaMa, SD2) one ``fill_many`` call per
   source image, on all of its views in the overlap range, the images in parallel in the pool;
   OpenCV the views one by one in the pool).
7. SGCV: the matcher on (image0, inpainted image1), PCK@τ ≥ η keeps the pair: a batched matcher
   (kornia-sift, LoFTR) one ``sgcv_batch`` call per source image, on all of its views in the
   overlap range; the others (SIFT, RoMa) per pair in the pool.
8. writer: atomic per-pair folders + manifest rows (``writer.DatasetWriter``), in the pool; with
   ``output.layout = shards`` staged pairs, packed into tar shards when the run completes.

Steps 1 and 8 run in the thread pool (``run.workers``): the next batch decodes while this one
computes, and the pool encodes and writes a batch's pairs while this thread computes the next
(one batch of pairs waits for the pool at a time, so memory stays bounded). On CUDA the batch
stays on the device (torch tensors) from step 3 to one host copy of its pairs. A batch whose
stages raise is redone image by image, so bad input fails only its own image (one line in
failures.jsonl) and the rest of the batch is written as it would have been.

The options: ``RenderConfig`` (``run/config.py``), a section per stage.

Randomness: every image draws from its own generator ``default_rng([seed, stable_hash(key)])``
in a fixed order (view parameters, then events, then inpainting seeds), and every batched stage
computes each view as it would alone, so the dataset does not depend on batch size, worker count
or order (on a given device). The network inpainters and the batched matchers run per source
image for that reason: the group a network computes is part of its result, so it is all of the
image's views in the overlap range, and a resumed image computes its finished views again (their
fills, and their matches for a batched matcher) to verify the rest within the same group. The
exceptions are the backends' own: the network backends of depth, normals and IR, which run on the
whole batch and may give other bits in another batch, and ``kornia-sift`` on CUDA, whose matches
are not reproducible from run to run (``KorniaSiftMatcher``).

Where it runs: ``Renderer.start`` (discovery, the hub models fetched and verified (``model_refs``),
``exclude`` list, ``shard``, OUT, config.json),
then ``Renderer.execute`` in this process, or the same ``execute`` inside Ray worker actors
(``executor="ray"``, ``ray_executor.py``), then ``Renderer.finish`` (provenance.json).

Ground truth as written: ``valid1`` is the rendered mask minus the inpainted (dilated) holes;
``corr1to0`` is NaN and ``depth1`` is 0 outside ``valid1``; ``visible0`` is cleared where the
view-0 pixel lands on an inpainted view-1 pixel. The renderer's geometric overlaps are written.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import importlib.metadata
import importlib.util
import platform
import sys
import threading
import traceback
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from anymatch_warp.data.writer import DatasetWriter, PairFiles
from anymatch_warp.errors import AnymatchError, ConfigError, InputError, InvalidValueError, ModelError, one_line_reason
from anymatch_warp.kernels.arrays import device_name, is_torch, to_numpy
from anymatch_warp.run.config import RenderConfig, parse_modalities, upgrade_recorded_config
from anymatch_warp.run.ray_executor import RayExecutor, import_ray
from anymatch_warp.run.work import Prepared, RunStats, WorkItem, pair_id, timed_stage
from anymatch_warp.seeding import sample_rng
from anymatch_warp.stages.inpaint import masked_ground_truth

__all__ = ["RenderConfig", "Renderer", "parse_modalities", "render"]  # RenderConfig and parse_modalities: run/config.py

# ---------------------------------------------------------------------------------------------
# Inputs


class NoDepthSource(ConfigError):
    """A folder of plain photos and no depth backend: the run cannot start."""


def discover(input_spec: str, config: RenderConfig) -> tuple[list[WorkItem], list[InputError], str]:
    """Find the work items of INPUT.

    Returns:
        (items, failures, depth_mode) with depth_mode ``"demo"``, ``"file"`` or ``"model"``.

    Raises:
        InputError: INPUT does not exist.

    Plain photos (none with a depth file beside it) with ``depth.backend`` ``auto`` and no
    ``depth.weights`` get the mode ``"model"``: the default depth model (``model_refs``).
    """
    from anymatch_warp.stages.demo import demo_keys, parse_demo
    from anymatch_warp.stages.sources import find_inputs

    n_demo = parse_demo(input_spec)
    if n_demo is not None:
        items = [WorkItem(k, f"demo:{k.split('/')[-1]}", demo_index=i) for i, k in enumerate(demo_keys(n_demo))]
        return items, [], "demo"
    backend = config.depth.resolved_backend
    use_model = backend in ("onnx", "moge", "transformers")
    probe = None
    if not use_model:
        probe, probe_failures = find_inputs(input_spec, rgbd=False)
        # plain photos (none with a depth file beside it): the default depth model
        use_model = (config.depth.backend == "auto" and bool(probe)
                     and not any(it.depth_path is not None for it in probe))
    if use_model:
        found, failures = (probe, probe_failures) if probe is not None else find_inputs(input_spec, rgbd=False)
        mode = "model"
    else:
        found, failures = find_inputs(input_spec, rgbd=True)
        mode = "file"
    items = [WorkItem(it.key, str(it.image_path), item=it) for it in found]
    return items, failures, mode


def prepare(work: WorkItem, config: RenderConfig, *, device: str) -> Prepared:
    """Decode and preprocess one item (thread-safe; runs in the pool). Raises InputError."""
    if work.demo_index is not None:
        from anymatch_warp.stages.demo import render_demo_scene
        from anymatch_warp.stages.depth import normalise_depth

        scene = render_demo_scene(work.demo_index, config.size, device=device)
        depth_rel, scale = normalise_depth(scene.depth[None])
        return Prepared(work, scene.image, depth_rel=depth_rel[0], depth_backend="demo-exact",
                        info={"depth_scale": float(scale[0]), "K_scene": scene.K})
    from anymatch_warp.stages.sources import load_batch

    sources = dataclasses.replace(config.sources, rgbd=work.item.depth_path is not None)
    batch, failures = load_batch([work.item], sources)
    if batch is None:
        raise failures[0]
    info = {"crop_transform": batch.crop_transforms[0], "original_size": batch.original_sizes[0]}
    if work.item.depth_path is not None:
        info["depth_file"] = str(work.item.depth_path)
    return Prepared(work, batch.images[0], file_depth=None if batch.depths is None else batch.depths[0], info=info)


# ---------------------------------------------------------------------------------------------
# Backends


@dataclass
class Backends:
    """Every stage's loaded backend (loaded once per run) and their names for metadata."""

    depth: Any
    inpainter: Any
    matcher: Any
    normal: Any
    infrared: Any
    names: dict[str, str | None]


def load_backends(config: RenderConfig, depth_mode: str) -> Backends:
    """Load every backend the config names (ModelError / ConfigError on a bad one)."""
    from anymatch_warp.models.matchers import make_matcher
    from anymatch_warp.stages.depth import make_depth_backend
    from anymatch_warp.stages.inpaint import make_inpainter
    from anymatch_warp.stages.modalities import load_infrared_backend, load_normal_backend

    depth = None
    if depth_mode == "file":
        depth = make_depth_backend(dataclasses.replace(config.depth, backend="file"))
    elif depth_mode == "model":
        from anymatch_warp.run.model_refs import depth_backend_of, depth_model_ref

        ref = depth_model_ref(config, depth_mode)
        depth = make_depth_backend(dataclasses.replace(config.depth, backend=depth_backend_of(config, ref),
                                                       weights=ref))
    inpainter = make_inpainter(config.inpaint)
    matcher = None
    if config.verify:
        sgcv = config.sgcv
        options = dict(sgcv.matcher_options)
        if sgcv.matcher_weights:
            options["weights"] = sgcv.matcher_weights
        if sgcv.matcher in ("loftr", "roma", "kornia-sift"):
            options.setdefault("device", device_name(config.run.device))
        matcher = make_matcher(sgcv.matcher, **options)
    normal = load_normal_backend(config.normal) if "normal" in config.modalities else None
    infrared = load_infrared_backend(config.infrared) if "ir" in config.modalities else None
    names = {
        "depth": "demo-exact" if depth_mode == "demo" else depth.name,
        "inpaint": inpainter.name,
        "ir": infrared.name if infrared is not None else None,
        "normal": normal.name if normal is not None else None,
        "depth_image": config.depth_image.backend_name if "depth" in config.modalities else None,
        "event": f"esim-{config.events.source}" if "event" in config.modalities else None,
        "verify": matcher.name if matcher is not None else None,
    }
    return Backends(depth, inpainter, matcher, normal, infrared, names)


# distribution → the module it installs, whose ``__version__`` stands in where the distribution's
# metadata is missing (a package copied or unpacked onto the path rather than pip-installed)
_VERSIONED = {"anymatch-warp": "anymatch_warp", "warp-lang": "warp", "numpy": "numpy", "opencv-python-headless": "cv2",
              "torch": "torch", "kornia": "kornia", "onnxruntime": "onnxruntime", "pillow": "PIL",
              "scikit-image": "skimage"}


def package_versions() -> dict[str, str | None]:
    """Versions of this package and the libraries that shape its output (None: not installed)."""
    out = {"python": platform.python_version()}
    for dist, module in _VERSIONED.items():
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            # the module's own __version__ (imported here if no stage has imported it yet)
            found = sys.modules.get(module)
            if found is None and importlib.util.find_spec(module) is not None:
                found = importlib.import_module(module)
            out[dist] = getattr(found, "__version__", None)
    return out


# ---------------------------------------------------------------------------------------------
# Statistics


# ---------------------------------------------------------------------------------------------
# The job


@dataclass
class Job:
    """A started run (:meth:`Renderer.start`): what is left to do and with what.

    items: every work item of this run (after exclusion and sharding); inputs_total: the
    number of inputs before sharding; todo: the items with an unfinished pair; depth_mode: as
    :func:`discover`; record: the config.json record; inputs_sha256 / shard_inputs_sha256:
    hashes of the sorted sample ids of the whole input list and of this shard's
    (``provenance.input_list_sha256``); weights: ``provenance.weights_records``.
    """

    items: list[WorkItem]
    inputs_total: int
    todo: list[WorkItem]
    backends: "Backends"
    depth_mode: str
    record: dict
    inputs_sha256: str
    shard_inputs_sha256: str
    weights: dict
    models: dict = field(default_factory=dict)  # hub ref → models.hub.ResolvedModel (model_refs.resolve_models)


@dataclass
class RenderResult:
    """What a run did: its stats, the failures (source, stage, reason), the config record and
    the number of inputs before sharding (``stats.images_total`` counts this shard's)."""

    stats: RunStats
    failures: list[tuple[str, str, str]]
    record: dict
    inputs_total: int = 0


class Renderer:
    """Runs the render job into ``out`` (see the module docstring).

    Args:
        input_spec: a folder, an image file, or ``demo:N``.
        out: the dataset folder.
        config: the options.
        overwrite: replace a dataset made with another config.
        on_progress: called with the RunStats after every image (from the main thread).
        on_failure: called with (source, stage, reason) for every failure, as it happens.
        on_notice: called with a line about each hub model the run uses (id@commit, licence).
        verbose: failures keep their traceback (passed to ``on_failure`` reasons).
        writer: the writer of the pairs (default ``DatasetWriter(out)``; a Ray worker passes one
            that writes pair folders and hands the rows back to the driver).

    With ``config.run.shard = "i/N"`` the run writes into ``out/shard-i-of-N/`` (``self.out``).
    """

    load_backends = staticmethod(load_backends)  # what each Ray worker calls, through the class

    def __init__(self, input_spec: str, out: str | Path, config: RenderConfig, *, overwrite: bool = False,
                 on_progress: Callable[[RunStats], None] | None = None,
                 on_failure: Callable[[str, str, str], None] | None = None, verbose: bool = False,
                 writer: DatasetWriter | None = None, on_notice: Callable[[str], None] | None = None):
        from anymatch_warp.run.partition import parse_shard, shard_folder

        self.input_spec, self.config, self.overwrite = str(input_spec), config, overwrite
        self.shard = parse_shard(config.run.shard) if config.run.shard else None
        self.out = shard_folder(out, *self.shard) if self.shard else Path(out)
        self.writer = writer if writer is not None else DatasetWriter(self.out, config.output,
                                                                      format_version=config.format_version)
        self.on_progress = on_progress or (lambda s: None)
        self.on_failure = on_failure or (lambda *a: None)
        self.on_notice = on_notice
        self.verbose = verbose
        self.stats = RunStats()
        self.failures: list[tuple[str, str, str]] = []
        self._fail_lock = threading.Lock()
        self.device = device_name(config.run.device)
        # the batch's arrays stay on the device from the views to the host copy of its pairs
        self.device_arrays = self.device.startswith("cuda")

    def _fail(self, source: str, stage: str, exc: BaseException) -> None:
        if isinstance(exc, AnymatchError):
            reason = one_line_reason(exc)
        else:  # a bug, not bad input: keep the type (and with -v the traceback) to report it
            reason = f"internal error {type(exc).__name__}: {one_line_reason(exc)}"
            if self.verbose:
                reason += "\n" + "".join(traceback.format_exception(exc))
        first_line = reason.splitlines()[0]
        self.writer.record_failure(source, stage, first_line)
        with self._fail_lock:
            self.failures.append((source, stage, first_line))
        self.stats.bump(failures=1)
        self.on_failure(source, stage, reason)

    def run(self) -> RenderResult:
        """Do the job: :meth:`start`, :meth:`execute` (here or on Ray), :meth:`finish`. Raises
        ConfigError/NoDepthSource/InputError (bad INPUT or options) and ModelError (a backend's
        model file), after logging the latter in failures.jsonl. provenance.json is written at
        the end, also when the run is interrupted."""
        if self.config.run.executor == "ray":
            import_ray()  # no Ray: say so before OUT is touched
        job = self.start()
        status = "interrupted"
        try:
            if self.config.run.executor == "ray":
                RayExecutor(self).execute(job)
            else:
                self.execute(job.todo, job.backends)
            status = "complete"
        finally:
            self.finish(job, status)
        return RenderResult(self.stats, list(self.failures), job.record, job.inputs_total)

    def start(self) -> Job:
        """Discover INPUT, fetch and verify the hub models it needs (before OUT is touched: no
        download once work has started), apply the exclude list and the shard, open OUT (resume or
        refuse), load the backends, write config.json. Raises as :meth:`run`."""
        from anymatch_warp.run.leakage import apply_exclusions, read_exclude_list
        from anymatch_warp.run.model_refs import model_needs, pin_config, resolve_models
        from anymatch_warp.run.partition import select_shard
        from anymatch_warp.run.provenance import input_list_sha256, weights_records

        cfg = self.config
        items, discovery_failures, depth_mode = discover(self.input_spec, cfg)
        models = resolve_models(model_needs(cfg, depth_mode), on_notice=self.on_notice) if items else {}
        excluded = []
        if cfg.run.exclude:
            items, excluded = apply_exclusions(items, read_exclude_list(cfg.run.exclude), self.input_spec,
                                               max_pixels=cfg.sources.max_pixels)
        inputs_sha256 = input_list_sha256(w.key for w in items)
        n_inputs = len(items)
        if self.shard:
            items = select_shard(items, *self.shard)
        # hub models by commit: a rerun after `models fetch` moved a branch is another config
        pinned = pin_config(cfg, models)
        done = self.writer.open(pinned.output_options(), overwrite=self.overwrite, upgrade=upgrade_recorded_config)
        try:
            backends = load_backends(pinned, depth_mode)
        except ModelError as exc:
            self._fail(exc.path, "load-model", exc)
            raise
        record = {
            "format_version": cfg.format_version,
            "input": self.input_spec,
            "config": pinned.output_options(),
            "run": cfg.run_options() | {"device": self.device},  # the device it resolved to
            "backends": backends.names,
            "versions": package_versions(),
        }
        self.writer.write_config(record)
        for exc in discovery_failures:
            self._fail(exc.path, "discover", exc)
        for work, reason in excluded:  # not failures: the user asked for it (counted apart)
            self.writer.record_failure(work.source, "exclude", reason)
            self.stats.bump(excluded=1)
        n = cfg.pairs_per_image
        todo = [w for w in items if any(pair_id(w.key, v) not in done for v in range(n))]
        self.stats.images_total = len(items)
        self.stats.images_done = self.stats.images_resumed = len(items) - len(todo)
        self.stats.skipped = sum(1 for w in items for v in range(n) if pair_id(w.key, v) in done)
        return Job(items, n_inputs, todo, backends, depth_mode, record, inputs_sha256,
                   input_list_sha256(w.key for w in items), weights_records(cfg, depth_mode, models), models)

    def execute(self, todo: list[WorkItem], backends: Backends) -> None:
        """Render ``todo`` with this process's thread pool (the batched engine of the module
        docstring); pairs are written as they finish, failures logged."""
        cfg = self.config
        from anymatch_warp.kernels import load_kernels

        load_kernels(self.device)  # on this thread, before the pool's threads launch kernels
        with ThreadPoolExecutor(max_workers=cfg.run.workers, thread_name_prefix="anymatch") as pool:
            writing: list[Future] = []  # the previous batch's pair jobs
            try:
                for batch in self._prepared_batches(todo, pool):
                    jobs = self._compute_batch(self._depth(batch, backends), backends, pool)
                    # one batch of pairs waits for the pool at a time: memory stays bounded, and the
                    # pool finishes batch k while this thread computes batch k + 1
                    self._wait(writing)
                    writing = [pool.submit(job) for job in jobs]
                self._wait(writing)
            except BaseException:
                for f in writing:
                    f.cancel()
                raise

    def finish(self, job: Job, status: str) -> dict:
        """Sort OUT's rows by pair id (and pack the shards, in the shard layout) when the run is
        complete, then write OUT/provenance.json and OUT/PROVENANCE.md (counts read from OUT's files)."""
        from anymatch_warp.run.provenance import build_provenance, write_provenance

        if status == "complete":
            self.writer.complete()
        prov = build_provenance(self.out, job.record, job.weights, self.config.run.licences,
                                inputs_sha256=job.inputs_sha256, shard_inputs_sha256=job.shard_inputs_sha256,
                                status=status, exclude=self.config.run.exclude)
        write_provenance(self.out, prov)
        return prov

    def _wait(self, pending: list[Future]) -> None:
        """Wait for pair jobs; re-raise a kill (pair jobs log their own failures)."""
        for f in pending:
            f.result()
        self.on_progress(self.stats)

    def _prepared_batches(self, todo: list[WorkItem], pool: ThreadPoolExecutor) -> Iterator[list[Prepared]]:
        """Batches of prepared items; the next batch decodes in the pool while this one computes."""
        size = self.config.run.batch_size
        chunks = [todo[i : i + size] for i in range(0, len(todo), size)]

        def submit(chunk):
            return [(w, pool.submit(self._prepare_timed, w)) for w in chunk]

        ahead = submit(chunks[0]) if chunks else []
        for i in range(len(chunks)):
            current = ahead
            ahead = submit(chunks[i + 1]) if i + 1 < len(chunks) else []
            batch = []
            for work, fut in current:
                try:
                    batch.append(fut.result())
                except Exception as exc:
                    # the file at fault (a depth file, say)
                    self._fail(getattr(exc, "path", work.source), "decode", exc)
                    self.stats.bump(images_done=1)
            if batch:
                yield batch
            else:
                self.on_progress(self.stats)

    def _prepare_timed(self, work: WorkItem) -> Prepared:
        with timed_stage(self.stats, "decode"):
            return prepare(work, self.config, device=self.device)

    def _depth(self, batch: list[Prepared], backends: Backends) -> list[Prepared]:
        """Fill ``depth_rel`` of the batch (one backend call; per image again if the batch fails)."""
        from anymatch_warp.stages.depth import estimate_depth

        need = [p for p in batch if p.depth_rel is None]
        if not need:
            return batch
        with timed_stage(self.stats, "depth"):
            images = np.stack([p.image for p in need])
            files = np.stack([p.file_depth for p in need]) if all(p.file_depth is not None for p in need) else None
            try:
                res = estimate_depth(images, backends.depth, file_depths=files)
                groups = [(need, res)]
            except (InvalidValueError, ModelError):
                groups = []
                for p in need:  # find which image spoiled the batch
                    try:
                        groups.append(([p], estimate_depth(p.image[None], backends.depth,
                                                           file_depths=None if p.file_depth is None
                                                           else p.file_depth[None])))
                    except AnymatchError as exc:
                        self._fail(p.work.source, "depth", exc)
                        self.stats.bump(images_done=1)
                        p.depth_rel = None
                        p.depth_backend = "failed"
        for group, res in groups:
            for i, p in enumerate(group):
                p.depth_rel, p.depth_backend = res.depth[i], res.backend
                p.info["depth_scale"] = float(res.scale[i])
                if res.intrinsics is not None:
                    p.info["K_estimated"] = res.intrinsics[i]
        return [p for p in batch if p.depth_rel is not None]

    # ---- the batched engine: each stage one call for all views of all images of a batch -------

    def _compute_batch(self, batch: list[Prepared], backends: Backends, pool: ThreadPoolExecutor) -> list[Callable]:
        """The device stages of a batch on this thread (:meth:`_compute`); returns its pair jobs
        for the pool. A batch that fails is redone image by image with the same draws, so bad
        input fails only its own image and the others get the bytes the batch would have given."""
        try:
            drawn = [d for d in (self._draw(p) for p in batch) if d.todo]
            if not drawn:
                return []
            try:
                computed = [self._compute(drawn, backends, pool)]
            except _StageFailure as failure:
                if len(drawn) == 1:
                    self._fail(drawn[0].p.work.source, failure.stage, failure.__cause__)
                    return []
                computed = []
                for d in drawn:
                    try:
                        computed.append(self._compute([d], backends, pool))
                    except _StageFailure as image_failure:
                        self._fail(d.p.work.source, image_failure.stage, image_failure.__cause__)
            return [job for c in computed for job in self._pair_jobs(c, backends)]
        finally:
            self.stats.bump(images_done=len(batch))

    def _draw(self, p: Prepared) -> "_Drawn":
        """Image p's random draws from its own generator, in this order: view parameters, event
        seeds, inpainting seeds (the order is part of the dataset's definition)."""
        from anymatch_warp.stages.homography import draw_homographies
        from anymatch_warp.stages.views import draw_views

        cfg, n = self.config, self.config.pairs_per_image
        rng = sample_rng(cfg.seed, p.work.key)
        height, width = p.image.shape[:2]
        if cfg.synthesis == "homography":
            views = draw_homographies(rng, n, height, width, cfg.homography)
        else:
            views = draw_views(rng, n, height, width, cfg.view_ranges())
        event_seeds = rng.integers(0, 2**63, size=n if cfg.events.source == "mesh" else 1)
        inpaint_seeds = rng.integers(0, 2**31, size=n)
        todo = [v for v in range(n) if pair_id(p.work.key, v) not in self.writer.finished]
        return _Drawn(p, views, event_seeds, inpaint_seeds, todo)

    def _compute(self, drawn: list["_Drawn"], backends: Backends, pool: ThreadPoolExecutor) -> "_Computed":
        """Every batched stage of ``drawn`` (no side effect on OUT or the counters but the stage
        times, so a failed batch can be redone per image); raises _StageFailure naming the stage."""
        at = ["views"]
        try:
            return self._compute_stages(drawn, backends, pool, at)
        except Exception as exc:
            raise _StageFailure(at[0]) from exc

    def _compute_stages(self, drawn: list["_Drawn"], backends: Backends, pool: ThreadPoolExecutor,
                        at: list[str]) -> "_Computed":
        from anymatch_warp.stages.modalities import (
            PseudoThermal,
            render_depth_images,
            render_infrared_images,
            render_normal_images,
        )
        from anymatch_warp.stages.views import RENDER_SETTINGS, renderer_for, sample_views_batch

        cfg, n, modalities = self.config, self.config.pairs_per_image, self.config.modalities
        with timed_stage(self.stats, "views"):
            images = np.stack([d.p.image for d in drawn])
            depths = np.stack([np.asarray(d.p.depth_rel, np.float32) for d in drawn])
            if self.device_arrays:
                import torch
                import warp as wp

                tdev = wp.device_to_torch(self.device)
                images_in, depths_in = torch.from_numpy(images).to(tdev), torch.from_numpy(depths).to(tdev)
            else:
                images_in, depths_in = images, depths
            if cfg.synthesis == "homography":
                s = self._homographies(drawn, images, depths)
                if self.device_arrays:  # the batch's arrays where the views' would be
                    s.views = dataclasses.replace(s.views, **{
                        name: torch.from_numpy(np.ascontiguousarray(getattr(s.views, name))).to(tdev)
                        for name in ("image1", "valid1", "corr1to0", "corr0to1", "visible0")})
            else:
                s = sample_views_batch(images_in, depths_in, [d.views for d in drawn],
                                       renderer=renderer_for(self.device), **RENDER_SETTINGS)
            overlap0, overlap1 = to_numpy(s.views.overlap0), to_numpy(s.views.overlap1)
        c = _Computed(drawn, s, overlap0, overlap1)
        in_range = [cfg.overlap_min <= float(o0) <= cfg.overlap_max and cfg.overlap_min <= float(o1) <= cfg.overlap_max
                    for o0, o1 in zip(overlap0, overlap1)]  # per row i·n + v
        for i, d in enumerate(drawn):
            for v in d.todo:
                if in_range[i * n + v]:
                    c.pairs.append((i, v))
                else:
                    c.discards.append({"pair_id": pair_id(d.p.work.key, v), "source": d.p.work.source,
                                       "reason": "overlap", "overlap0": float(overlap0[i * n + v]),
                                       "overlap1": float(overlap1[i * n + v]), "pck": None})
        if not c.pairs:
            return c
        c.rows = [i * n + v for i, v in c.pairs]
        image_of_pair = [i for i, _ in c.pairs]
        with_pairs = sorted(set(image_of_pair))  # the images with a pair to finish
        c.image_slot = {i: j for j, i in enumerate(with_pairs)}
        batch_matcher = hasattr(backends.matcher, "match_batch")
        # the rows inpainted and verified: the pairs', or where a network computes per source image
        # (a network inpainter, a batched matcher) each image's group (:meth:`_image_groups`)
        if batch_matcher or hasattr(backends.inpainter, "fill_many"):
            group_rows, groups = self._image_groups(c, in_range)
        else:
            group_rows, groups = c.rows, None
        # the pairs' places among the group rows (all of them but in a resumed image)
        pick = None if group_rows == c.rows else [group_rows.index(r) for r in c.rows]
        rows, computed, picked = np.asarray(c.rows), np.asarray(group_rows), pick
        if self.device_arrays:
            import torch

            rows, computed = (torch.as_tensor(x, device=images_in.device) for x in (rows, computed))
            picked = None if pick is None else torch.as_tensor(pick, device=images_in.device)
        image1, valid1 = s.views.image1[computed], s.views.valid1[computed]
        depth1 = None if s.views.depth1 is None else s.views.depth1[computed]
        corr1to0, corr0to1 = s.views.corr1to0[computed], s.views.corr0to1[computed]
        visible0 = s.views.visible0[computed]
        if cfg.synthesis == "homography":  # view 0's modalities: the photo's depth, a nominal camera
            c.depth0, c.K0 = s.modality_depth0[c.rows], s.modality_K0[c.rows]
        else:
            c.depth0, c.K0 = to_numpy(s.depth0[rows]), s.K0[c.rows]

        at[0] = "modalities"
        if "event" in modalities:
            # simulated in the pool (one batched call), overlapping with the stages below
            if cfg.events.source == "homography":
                c.events = pool.submit(self._events, images[with_pairs],
                                       [drawn[i].event_seeds[0] for i in with_pairs], None, None)
            else:  # one motion per view, from the view's perturbed depth
                c.events = pool.submit(self._events, images[image_of_pair],
                                       [drawn[i].event_seeds[v] for i, v in c.pairs], list(c.depth0), list(c.K0))
        # IR and depth images: CPU work (numpy, OpenCV) in the pool, one task per image so the
        # pool's threads share it; a network IR backend takes the batch in one call
        if "ir" in modalities:
            slots = [[j] for j in range(len(with_pairs))]
            if not isinstance(backends.infrared, PseudoThermal):
                slots = [list(range(len(with_pairs)))]
            ir_images = images[with_pairs]
            c.modal["ir"] = self._in_pool(pool, lambda js: render_infrared_images(
                ir_images[js], cfg.infrared, backend=backends.infrared).images, slots)
        if "depth" in modalities:
            per_image = [[k for k, i in enumerate(image_of_pair) if i == image] for image in with_pairs]
            c.modal["depth"] = self._in_pool(pool, lambda ks: render_depth_images(c.depth0[ks], cfg.depth_image).images,
                                             per_image)
        if "normal" in modalities:  # a device kernel
            with timed_stage(self.stats, "modalities"):
                c.modal["normal"] = render_normal_images(cfg.normal, depth=c.depth0, K=c.K0.astype(np.float32),
                                                         backend=backends.normal).images

        at[0] = "inpaint"
        with timed_stage(self.stats, "inpaint"):
            seeds = np.array([drawn[r // n].inpaint_seeds[r % n] for r in group_rows])
            fill_groups = groups if hasattr(backends.inpainter, "fill_many") else [[k] for k in range(len(group_rows))]
            filled, inpainted = self._inpaint(image1, ~valid1, seeds, fill_groups, backends, pool)
        # the ground truth without the inpainted pixels: here for the whole batch on the device, or
        # per pair in the pool on the host (CPU work that the pool's threads share)
        c.masked = self.device_arrays or batch_matcher
        if c.masked:
            valid1, depth1, corr1to0, visible0 = masked_ground_truth(valid1, inpainted, depth1, corr1to0, corr0to1,
                                                                     visible0)
        if batch_matcher:
            from anymatch_warp.stages.sgcv import sgcv_batch

            at[0] = "verify"
            with timed_stage(self.stats, "verify"):
                verdicts = [v for i, g in zip(with_pairs, groups)
                            for v in sgcv_batch(images_in[i], filled[g], corr0to1[g], visible0[g], backends.matcher,
                                                cfg.sgcv)]
            c.verdicts = verdicts if pick is None else [verdicts[k] for k in pick]
        arrays = {"image1": image1, "valid1": valid1, "depth1": depth1, "corr1to0": corr1to0, "corr0to1": corr0to1,
                  "visible0": visible0, "filled": filled, "inpainted": inpainted}
        c.host = {name: None if x is None else to_numpy(x if picked is None else x[picked])
                  for name, x in arrays.items()}
        return c

    def _homographies(self, drawn: list["_Drawn"], images: np.ndarray, depths: np.ndarray):
        """The homography synthesis of the batch (host, float64; ``stages.homography``), laid out
        as ``sample_views_batch``'s output; the photo's depth and a nominal camera (the middle of
        ``views.f``) stand in for view 0's depth and K in the depth/normal images."""
        from anymatch_warp.stages.homography import concat_homography_samples, homography_samples
        from anymatch_warp.stages.views import intrinsics_from_focal

        K_nominal = intrinsics_from_focal(float(np.mean(self.config.views.f)), *depths.shape[1:])
        return concat_homography_samples([homography_samples(images[i], d.views, depth_rel=depths[i], K0=K_nominal)
                                          for i, d in enumerate(drawn)])

    def _in_pool(self, pool: ThreadPoolExecutor, run: Callable[[list[int]], Any],
                 groups: list[list[int]]) -> dict[int, tuple[Future, int]]:
        """``run(group)`` for each group of indices in the pool (under the ``modalities`` time);
        returns for each index its group's future and its place in that group's result."""
        def timed(group):
            with timed_stage(self.stats, "modalities"):
                return run(group)

        return {index: (future, place) for group in groups
                for future in [pool.submit(timed, group)] for place, index in enumerate(group)}

    def _image_groups(self, c: "_Computed", in_range: list[bool]) -> tuple[list[int], list[slice]]:
        """The rows (i·n + v) of every view in the overlap range of the batch's images with a pair
        to finish, image by image, and each image's slice of them: the group a network inpainter
        fills (``fill_many``) and a batched matcher verifies (``match_batch``) in one call. A
        network's bits may change with the batch it computes; this group is every view of the
        image that reaches these stages in an uninterrupted run (the views an earlier run
        finished are computed again for it), so it is the same whatever the batch size, the
        workers, a failed batch redone image by image or a resumed run."""
        n = self.config.pairs_per_image
        group_rows: list[int] = []
        groups = []
        for i in sorted({i for i, _ in c.pairs}):
            start = len(group_rows)
            group_rows += [i * n + v for v in range(n) if in_range[i * n + v]]
            groups.append(slice(start, len(group_rows)))
        return group_rows, groups

    def _inpaint(self, images: Any, holes: Any, seeds: np.ndarray, groups: list[list[int]], backends: Backends,
                 pool: ThreadPoolExecutor) -> tuple[Any, Any]:
        """(filled images, inpainted masks) of ``images``: one device call for a batched backend
        (``fill_batch``), else the pool's threads fill each group of indices in one
        :func:`~anymatch_warp.stages.inpaint.inpaint` call."""
        from anymatch_warp.stages.inpaint import inpaint, inpaint_batch

        cfg, on = self.config.inpaint, images.device if is_torch(images) else None
        if hasattr(backends.inpainter, "fill_batch"):
            if on is not None and str(backends.inpainter.device) != self.device:  # another device: through the host
                images, holes = to_numpy(images), to_numpy(holes)
            res = inpaint_batch(images, holes, backends.inpainter, dilate=cfg.dilate, seeds=seeds)
            filled, masks = res.images, res.masks
        else:
            images, holes = to_numpy(images), to_numpy(holes)
            one = lambda g: inpaint(images[g], holes[g], backends.inpainter,  # noqa: E731
                                    dilate=cfg.dilate, seeds=seeds[g])
            filled, masks = np.empty_like(images), np.empty_like(holes)
            for g, r in zip(groups, pool.map(one, groups)):
                filled[g], masks[g] = r.images, r.masks
        if on is not None and not is_torch(filled):  # back where the batch's other arrays are
            import torch

            filled, masks = torch.from_numpy(filled).to(on), torch.from_numpy(masks).to(on)
        return filled, masks

    def _events(self, images: np.ndarray, seeds: list, depths: list | None, Ks: list | None) -> list:
        """The event samples of a batch, one simulator call (runs in the pool); an image whose
        simulation fails gets its exception in its place (raised by its pairs)."""
        from anymatch_warp.stages.events import make_events_batch

        def simulate(ks):
            return make_events_batch(images[ks], [np.random.default_rng(int(seeds[k])) for k in ks], self.config.events,
                                     depths=None if depths is None else [depths[k] for k in ks],
                                     Ks=None if Ks is None else [Ks[k] for k in ks], device=self.device)

        with timed_stage(self.stats, "modalities"):
            try:
                return simulate(list(range(len(images))))
            except Exception:
                out = []
                for k in range(len(images)):  # the same draws: each sample is the one it had in the batch
                    try:
                        out.append(simulate([k])[0])
                    except Exception as exc:
                        out.append(exc)
                return out

    def _pair_jobs(self, c: "_Computed", backends: Backends) -> list[Callable]:
        """Record the batch's overlap discards; the jobs that finish its pairs in the pool."""
        for row in c.discards:
            self.writer.discard(row)
        self.stats.bump(filtered=len(c.discards))
        return [functools.partial(self._finish_pair, c, k, backends) for k in range(len(c.pairs))]

    def _finish_pair(self, c: "_Computed", k: int, backends: Backends) -> None:
        """Verify (per-pair matchers), encode and write pair k of a batch (runs in the pool;
        failures are logged)."""
        i, v = c.pairs[k]
        try:
            self._finish_pair_unsafe(c, k, backends)
        except Exception as exc:
            self._fail(c.drawn[i].p.work.source, f"pair {pair_id(c.drawn[i].p.work.key, v)}", exc)

    def _finish_pair_unsafe(self, c: "_Computed", k: int, backends: Backends) -> None:
        from anymatch_warp.stages.events import polarity_frame
        from anymatch_warp.stages.sgcv import sgcv_pair

        cfg, (i, v), h = self.config, c.pairs[k], c.host
        p, r = c.drawn[i].p, c.rows[k]
        pid = pair_id(p.work.key, v)
        filled, inpainted, corr0to1 = h["filled"][k], h["inpainted"][k], h["corr0to1"][k]
        if c.masked:
            valid1, corr1to0, visible0 = h["valid1"][k], h["corr1to0"][k], h["visible0"][k]
            depth1 = None if h["depth1"] is None else h["depth1"][k]
        else:
            valid1, depth1, corr1to0, visible0 = (None if x is None else x[0] for x in masked_ground_truth(
                *(None if h[name] is None else h[name][k : k + 1]
                  for name in ("valid1", "inpainted", "depth1", "corr1to0", "corr0to1", "visible0"))))
        verdict = None
        if c.verdicts is not None:
            verdict = c.verdicts[k]
        elif backends.matcher is not None:
            with timed_stage(self.stats, "verify"):
                verdict = sgcv_pair(p.image, filled, corr0to1, visible0, backends.matcher, cfg.sgcv)
        kept = verdict is None or verdict.kept
        row = {
            "pair_id": pid,
            "source": p.work.source,
            "kept": kept,
            "pck": None if verdict is None else verdict.pck,
            "overlap0": float(c.overlap0[r]),
            "overlap1": float(c.overlap1[r]),
            "params": c.samples.params[r].as_dict(),
            "backends": {name: self._stage_name(name, p, backends)
                         for name in ("depth", "inpaint", "ir", "normal", "event", "verify")},
            "sample_id": p.work.key,
            "view_index": v,
            "size": cfg.size,
        }
        homography = cfg.synthesis == "homography"
        if homography:
            row["synthesis"] = "homography"
        if not kept:
            self.stats.bump(rejected=1)
            if not cfg.write_rejected:
                self.writer.discard({name: row[name] for name in ("pair_id", "source", "pck", "overlap0",
                                                                  "overlap1")} | {"reason": "verify"})
                return
        from anymatch_warp.stages.views import RENDER_SETTINGS

        # format 2 derives the ground truth on load: from the relative depth and the renderer's
        # settings (views), or from image0 and H_0to1 (homography)
        files = PairFiles(depth_rel=None if homography else np.asarray(p.depth_rel, np.float32),
                          render={} if homography else dict(RENDER_SETTINGS))
        files.images = {"image0": p.image, "image1": filled, "image1_raw": h["image1"][k],
                        "valid1": valid1.astype(np.uint8) * 255, "visible0": visible0.astype(np.uint8) * 255}
        if "ir" in c.modal:
            future, place = c.modal["ir"][c.image_slot[i]]
            files.images["image0_ir"] = future.result()[place]
        if "depth" in c.modal:
            future, place = c.modal["depth"][k]
            files.images["image0_depth"] = future.result()[place]
        if "normal" in c.modal:
            files.images["image0_normal"] = c.modal["normal"][k]
        files.arrays = {} if homography else {"depth0": np.asarray(c.depth0[k], np.float32), "depth1": depth1}
        files.arrays |= {"corr1to0": corr1to0, "corr0to1": np.asarray(corr0to1, np.float32)}
        if c.events is not None:
            ev = c.events.result()[c.image_slot[i] if cfg.events.source == "homography" else k]
            if isinstance(ev, BaseException):
                raise ev
            files.images["image0_event"] = polarity_frame(ev.last)
            files.events = (ev.stream, ev.params)
        camera = ({"H_0to1": c.samples.H_0to1[r]} if homography
                  else {"K0": c.samples.K0[r], "K1": c.samples.K1[r], "T_0to1": c.samples.T_0to1[r]})
        files.meta = {
            **camera,
            "verify": None if verdict is None else verdict.to_dict(),
            "source_info": p.info,
            "depth_image_backend": backends.names.get("depth_image"),
            "seed": cfg.seed,
            "inpaint_seed": int(c.drawn[i].inpaint_seeds[v]),
            "inpainted_pixels": int(inpainted.sum()),
        }
        with timed_stage(self.stats, "write"):
            self.writer.write_pair(row, files)
        self.stats.bump(pairs_written=1, kept=int(kept))

    def _stage_name(self, stage: str, p: Prepared, backends: Backends) -> str | None:
        if stage == "depth":
            return p.depth_backend
        return backends.names.get(stage)



class _StageFailure(Exception):
    """A batched stage raised (the cause): ``stage`` names it in the failure log."""

    def __init__(self, stage: str):
        super().__init__(stage)
        self.stage = stage


@dataclass
class _Drawn:
    """One image of a batch and its random draws (``Renderer._draw``); todo: its views not
    finished by an earlier run."""

    p: Prepared
    views: Any  # stages.views.ViewDraws
    event_seeds: np.ndarray
    inpaint_seeds: np.ndarray
    todo: list[int]


@dataclass
class _Computed:
    """A batch after its device stages (``Renderer._compute``), what its pair jobs read.

    samples: the ViewSamples of all views (row i·n + v is view v of image i); overlap0/1: (rows,)
    on the host. pairs: (image, view) of the pairs to finish, k-th pair at row ``rows[k]``;
    discards: overlap-filtered rows. host: per-pair (k) numpy arrays: image1 (raw render),
    valid1, depth1, corr1to0, corr0to1, visible0 (with the inpainted pixels taken out when
    ``masked``), filled, inpainted; depth0, K0 per pair. modal: "ir" per image (slot
    ``image_slot[i]``) and "depth" per pair as (future, place) (``Renderer._in_pool``), "normal"
    (K, S, S, 3) uint8 per pair; events: a future of the event samples (per
    image slot for the homography source, per pair for mesh); verdicts: per pair from a batched
    matcher, else None.
    """

    drawn: list[_Drawn]
    samples: Any
    overlap0: np.ndarray
    overlap1: np.ndarray
    pairs: list[tuple[int, int]] = field(default_factory=list)
    discards: list[dict] = field(default_factory=list)
    rows: list[int] = field(default_factory=list)
    image_slot: dict[int, int] = field(default_factory=dict)
    host: dict[str, np.ndarray] = field(default_factory=dict)
    depth0: Any = None
    K0: Any = None
    masked: bool = False
    modal: dict[str, Any] = field(default_factory=dict)
    events: Future | None = None
    verdicts: list | None = None


def render(input_spec: str, out: str | Path, config: RenderConfig = RenderConfig(), **options: Any) -> RenderResult:
    """Run the render job (``Renderer(...).run()``); see :class:`Renderer` for ``options``."""
    return Renderer(input_spec, out, config, **options).run()
