"""The ``anymatch-warp`` command line: parsing, progress and the summary; the work is in
``anymatch_warp.pipeline.render``.

Exit codes of ``render``:
    0  the run finished and the dataset holds pairs (written now or by an earlier run);
    1  nothing could be written: every input failed, or INPUT holds no image;
    2  bad usage or config: an unknown option or config key, OUT holding another config's
       dataset (without --overwrite), photos with no depth source, an unusable model file;
    130  interrupted (Ctrl-C); a rerun resumes where it stopped.
"""

from __future__ import annotations

import sys
import time
import traceback
from pathlib import Path
from typing import Any

import click

from anymatch_warp.errors import AnymatchError, ConfigError, InputError, ModelError

EXIT_OK, EXIT_NOTHING, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class Console:
    """All output of a run goes to stderr through here: failure lines, the progress bar and the
    summary. The bar redraws in place on a TTY; elsewhere a plain line every ``interval`` s."""

    def __init__(self, *, verbose: bool = False, stream=None, interval: float = 10.0):
        self.stream = stream if stream is not None else click.get_text_stream("stderr")
        self.verbose = verbose
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval = interval
        self._last = 0.0
        self._bar_shown = False

    def line(self, text: str) -> None:
        if self._bar_shown:
            self.stream.write("\r\033[K")
            self._bar_shown = False
        self.stream.write(text + "\n")
        self.stream.flush()

    def failure(self, source: str, stage: str, reason: str) -> None:
        text = reason if self.verbose else reason.splitlines()[0]
        self.line(f"skipped {source} [{stage}]: {text}" if not text.startswith(str(source)) else f"skipped [{stage}] {text}")

    def progress(self, stats, *, final: bool = False) -> None:
        now = time.perf_counter()
        if not final and not self.tty and now - self._last < self.interval:
            return
        if not final and self.tty and now - self._last < 0.1:
            return
        self._last = now
        el = max(stats.elapsed, 1e-9)
        done, total = stats.images_done, max(stats.images_total, 1)
        judged = stats.kept + stats.rejected
        kept_ratio = f"{stats.kept / judged:.0%}" if judged else "-"
        new_images = max(done - stats.images_resumed, 0)
        rate = new_images / el
        eta = (stats.images_total - done) / rate if rate > 0 else float("nan")
        width = 24
        filled = int(width * done / total)
        text = (
            f"[{'#' * filled}{'.' * (width - filled)}] {done}/{stats.images_total} images "
            f"{rate:.2f} img/s {stats.pairs_written / el:.2f} pairs/s kept {kept_ratio} "
            f"failures {stats.failures} ETA {_duration(eta)}"
        )
        if self.tty and not final:
            self.stream.write("\r\033[K" + text)
            self._bar_shown = True
            self.stream.flush()
        else:
            self.line(text)

    def summary(self, result, out: Path) -> None:
        s = result.stats
        rows = [
            ("pairs written", s.pairs_written),
            ("  kept (SGCV)", s.kept),
            ("  rejected, written", s.pairs_written - s.kept),
            ("rejected (SGCV)", s.rejected),
            ("filtered (overlap)", s.filtered),
            ("already finished", s.skipped),
            ("failures", s.failures),
            ("images", f"{s.images_done}/{s.images_total}"),
            ("wall time", _duration(s.elapsed)),
            ("pairs/s", f"{s.pairs_written / max(s.elapsed, 1e-9):.2f}"),
        ]
        self.line("")
        self.line(f"anymatch-warp render → {out}")
        for name, value in rows:
            self.line(f"  {name:<22}{value:>10}")
        total = sum(s.stage_seconds.values()) or 1.0
        self.line("  time per stage (summed over threads):")
        for stage, sec in s.stage_seconds.items():
            self.line(f"    {stage:<20}{sec:>9.2f} s {sec / total:>6.1%}")
        if s.failures:
            self.line(f"  failures are listed in {out / 'failures.jsonl'}")


def _duration(seconds: float) -> str:
    if seconds != seconds or seconds == float("inf"):
        return "--:--"
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


def _load_config_file(path: str) -> dict:
    """Read a YAML (.yaml/.yml) or TOML (.toml) config file into a mapping of options."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config file ({exc.strerror})") from None
    try:
        if p.suffix.lower() == ".toml":
            import tomllib

            data = tomllib.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as exc:
        raise ConfigError(f"{p}: not a valid {'TOML' if p.suffix.lower() == '.toml' else 'YAML'} file ({' '.join(str(exc).split())[:200]})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping of options at the top level, got {type(data).__name__}")
    return data


class _Modalities(click.ParamType):
    name = "LIST"

    def convert(self, value, param, ctx):
        from anymatch_warp.pipeline.render import parse_modalities

        return value if isinstance(value, tuple) else parse_modalities(value)


# CLI option name → RenderConfig field; every one may also be given in --config.
_OPTION_FIELDS = (
    "size", "pairs_per_image", "difficulty", "overlap_min", "overlap_max", "focal_range", "alpha_range",
    "beta_range", "rotation_range", "txy_range", "tz_range", "depth_backend", "depth_model", "depth_output",
    "depth_input_size", "png_depth_scale", "max_pixels", "inpaint", "inpaint_weights", "hole_margin", "modalities",
    "event_source", "verify", "matcher", "matcher_weights", "tau", "eta", "write_rejected", "device",
    "batch_size", "workers", "seed",
)


@click.group()
@click.version_option(package_name="anymatch-warp")
def cli() -> None:
    """anymatch-warp: single-view photos → multi-view, multi-modal matching data with exact 3D ground truth."""


def _range(name: str, default: tuple[float, float], text: str):
    return click.option(f"--{name}", type=float, nargs=2, default=default, show_default=True, metavar="LOW HIGH", help=text)


@cli.command()
@click.argument("input_spec", metavar="INPUT")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--config", "config_file", type=click.Path(dir_okay=False), help="YAML (.yaml/.yml) or TOML (.toml) file whose keys are these options' names (dashes or underscores); options on the command line win. Unknown keys are an error.")
@click.option("--size", type=int, default=512, show_default=True, help="Side S of the square images: each photo is resized (shorter side S) and centre-cropped to S×S.")
@click.option("--pairs-per-image", type=int, default=4, show_default=True, help="Novel views (pairs) drawn per source image.")
@click.option("--difficulty", type=click.Choice(["easy", "paper", "hard"]), default="paper", show_default=True, help="Scale the rotation and translation ranges by 0.5 / 1 / 1.5 (the paper's curriculum).")
@click.option("--overlap-min", type=float, default=0.0, show_default=True, help="Discard pairs whose overlap (either direction, fraction of pixels) is below this.")
@click.option("--overlap-max", type=float, default=1.0, show_default=True, help="Discard pairs whose overlap (either direction) is above this (e.g. 0.95 drops near-identical views).")
@_range("focal-range", (0.58, 0.88), "Focal length f in units of S (fx = fy = f·S), drawn uniformly.")
@_range("alpha-range", (0.5, 2.0), "Disparity scale α of the depth perturbation D = 1/(α/D_r + β).")
@_range("beta-range", (0.0, 0.3), "Disparity shift β of the depth perturbation.")
@_range("rotation-range", (-7.5, 7.5), "Range of each rotation angle about the camera's x, y, z axes, degrees (before --difficulty).")
@_range("txy-range", (-0.3, 0.3), "Range of the x and y translation, perturbed-depth units (before --difficulty).")
@_range("tz-range", (-0.5, 0.5), "Range of the z translation, perturbed-depth units (before --difficulty).")
@click.option("--depth-backend", type=click.Choice(["auto", "file", "onnx", "moge"]), default="auto", show_default=True, help="auto: depth files beside the photos (NAME.depth.npy|npz|png|exr), else --depth-model; file: require depth files; onnx/moge: the model in --depth-model.")
@click.option("--depth-model", type=click.Path(dir_okay=False), default=None, help="Local monocular depth model: an ONNX network (e.g. a Depth-Anything-V2 export) or a MoGe .pt checkpoint. Never downloaded.")
@click.option("--depth-output", type=click.Choice(["disparity", "depth"]), default="disparity", show_default=True, help="What the ONNX depth model predicts (Depth-Anything: disparity).")
@click.option("--depth-input-size", type=int, default=518, show_default=True, help="Input side of the ONNX depth model (a multiple of 14).")
@click.option("--png-depth-scale", type=float, default=0.001, show_default=True, help="Depth units per step of 16-bit PNG depth files (0.001: millimetres → metres).")
@click.option("--max-pixels", type=int, default=100_000_000, show_default=True, help="Refuse photos with more pixels than this, before decoding (guards against decompression bombs).")
@click.option("--inpaint", type=click.Choice(["opencv", "lama", "sd2"]), default="opencv", show_default=True, help="Hole filling of the novel view: OpenCV Telea (no weights), a LaMa ONNX file, or a Stable Diffusion 2 inpainting directory (diffusers).")
@click.option("--inpaint-weights", type=click.Path(), default=None, help="Local LaMa .onnx file or SD2 model directory.")
@click.option("--hole-margin", type=int, default=2, show_default=True, help="Dilate the holes by this many pixels before inpainting; those pixels leave the ground truth.")
@click.option("--modalities", type=_Modalities(), default="ir,depth,normal,event", show_default=True, help="Comma-separated modalities of view 0 to write: ir, depth, normal, event ('none' for none).")
@click.option("--event-source", type=click.Choice(["homography", "mesh"]), default="homography", show_default=True, help="Event camera motion: a small 2D homography (the paper's) or a small 3D motion rendered from the depth mesh.")
@click.option("--verify/--no-verify", default=True, show_default=True, help="Sample-level geometric consistency verification: keep a pair when the matcher's PCK@tau >= eta.")
@click.option("--matcher", type=click.Choice(["dis", "sift", "loftr", "roma"]), default="dis", show_default=True, help="Matcher of --verify: dis (dense DIS optical flow, no weights), sift, loftr (kornia, local weights), roma (romatch, local weights).")
@click.option("--matcher-weights", type=click.Path(), default=None, help="Local weights file of loftr/roma (roma's DINOv2 weights go in the config file: matcher_options: {dinov2_weights: PATH}).")
@click.option("--tau", type=float, default=5.0, show_default=True, help="SGCV pixel threshold τ of PCK@τ.")
@click.option("--eta", type=float, default=0.6, show_default=True, help="SGCV minimum PCK@τ (fraction) to keep a pair.")
@click.option("--write-rejected", is_flag=True, default=False, help="Also write SGCV-rejected pairs, to OUT/rejected/ (manifest rows with kept=false).")
@click.option("--device", default="auto", show_default=True, help="auto (cuda:0 when present, else cpu), cpu or cuda:N.")
@click.option("--batch-size", type=int, default=4, show_default=True, help="Source images decoded and depth-estimated together. Does not change the output.")
@click.option("--workers", type=int, default=2, show_default=True, help="Threads for decoding, inpainting, verification and writing, overlapped with the GPU/Warp work. Does not change the output.")
@click.option("--seed", type=int, default=0, show_default=True, help="Run seed; each image's draws come from (seed, hash of its id), so the output does not depend on order or batching.")
@click.option("--overwrite", is_flag=True, default=False, help="Replace a dataset in OUT made with a different config (default: refuse). A rerun with the same config resumes.")
@click.option("-v", "--verbose", is_flag=True, default=False, help="Tracebacks for failures and errors.")
@click.pass_context
def render(ctx: click.Context, input_spec: str, out: Path, config_file: str | None, overwrite: bool, verbose: bool, **options: Any) -> None:
    """Render a matching dataset from INPUT into the folder OUT.

    INPUT is a folder of photos (searched recursively; jpg, png, webp, tiff, bmp), an RGB-D
    folder (each photo NAME.EXT with a depth file NAME.depth.npy|npz|png|exr beside it), a
    single photo, or demo:N (N built-in scenes with exact depth: no input, no weights).

    OUT receives manifest.jsonl, config.json, failures.jsonl and pairs/<pair_id>/ folders
    (docs/DATASET.md). A rerun into the same OUT skips the finished pairs.

    Exit codes: 0 pairs were written (now or before); 1 nothing could be written; 2 bad usage
    or config; 130 interrupted.
    """
    import warp as wp

    wp.config.log_level = wp.LOG_INFO if verbose else wp.LOG_WARNING  # else Warp prints start-up and module-load lines to stdout
    from anymatch_warp.pipeline.render import NoDepthSource, RenderConfig, Renderer

    console = Console(verbose=verbose)

    def fail(code: int, message: str) -> None:
        console.line(f"error: {message}")
        ctx.exit(code)

    try:
        values: dict[str, Any] = {}
        if config_file:
            values.update({str(k).replace("-", "_"): v for k, v in _load_config_file(config_file).items()})
        for name in _OPTION_FIELDS:
            given = ctx.get_parameter_source(name) not in (click.core.ParameterSource.DEFAULT, None)
            if given or name not in values:
                values[name] = options[name]
        config = RenderConfig.from_dict(values)
        renderer = Renderer(input_spec, out, config, overwrite=overwrite, on_failure=console.failure,
                            on_progress=console.progress, verbose=verbose)
        result = renderer.run()
    except KeyboardInterrupt:
        fail(EXIT_INTERRUPTED, "interrupted; rerun the same command to resume")
        return
    except (NoDepthSource, ConfigError, ModelError) as exc:
        if verbose:
            console.line(traceback.format_exc().rstrip())
        fail(EXIT_USAGE, str(exc))
        return
    except InputError as exc:
        fail(EXIT_USAGE, str(exc))
        return
    except AnymatchError as exc:
        if verbose:
            console.line(traceback.format_exc().rstrip())
        fail(EXIT_USAGE, str(exc))
        return
    console.progress(result.stats, final=True)
    console.summary(result, out)
    from anymatch_warp.pipeline.writer import read_manifest

    if result.stats.images_total == 0:
        fail(EXIT_NOTHING, f"{input_spec}: no images found")
    if not read_manifest(out) and result.stats.failures:
        fail(EXIT_NOTHING, "no pair was written; see failures.jsonl")


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point (``anymatch-warp``)."""
    cli.main(args=argv, prog_name="anymatch-warp")


if __name__ == "__main__":
    sys.exit(main())
