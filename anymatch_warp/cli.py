"""The ``anymatch-warp`` command line: parsing, progress and the summary; the work is in
``anymatch_warp.run.job``.

Exit codes of ``render``:
    0  the run finished and the dataset holds pairs (written now or by an earlier run);
    1  nothing could be written: every input failed, or INPUT holds no image;
    2  bad usage or config: an unknown option or config key, OUT holding another config's
       dataset (without --overwrite), an unusable model file, a hub model neither cached nor
       fetchable (or whose cached files fail their hashes);
    130  interrupted (Ctrl-C); a rerun resumes where it stopped.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import sys
import time
import traceback
import typing
from pathlib import Path
from typing import Any, Callable

import click

from anymatch_warp.config import ConfigLeaf, optional_inner, sections
from anymatch_warp.errors import AnymatchError, ConfigError, InputError, ModelError
from anymatch_warp.models.hub import DEFAULT_DEPTH_MODEL
from anymatch_warp.run.config import LEGACY_KEYS, LEGACY_RANGES, RenderConfig, parse_modalities, set_nested

EXIT_OK, EXIT_NOTHING, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class Console:
    """All output of a run goes to stderr through here: failure lines, the progress bar and the
    summary. The bar redraws in place on a TTY; elsewhere a plain line every ``interval`` s."""

    def __init__(self, *, verbose: bool = False, stream=None, interval: float = 10.0):
        self.stream = stream if stream is not None else sys.stderr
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
        self.line(f"skipped {source} [{stage}]: {text}" if not text.startswith(str(source))
                  else f"skipped [{stage}] {text}")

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
            ("excluded", s.excluded),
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
    """Read a YAML (.yaml/.yml), JSON (.json, read as the YAML it is) or TOML (.toml) config file
    into a mapping of options."""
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
        kind = {".toml": "TOML", ".json": "JSON"}.get(p.suffix.lower(), "YAML")
        raise ConfigError(f"{p}: not a valid {kind} file ({' '.join(str(exc).split())[:200]})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping of options at the top level, got {type(data).__name__}")
    return data


@click.group()
@click.version_option(package_name="anymatch-warp")
def cli() -> None:
    """anymatch-warp: single-view photos → multi-view, multi-modal matching data with exact 3D ground truth."""


# ---- render's options: generated from RenderConfig's dataclasses -----------------------------
#
# Every leaf field of the nested config is an option named by its dotted path (--inpaint.method,
# also --inpaint-method), with the field's type, default and docstring text; the flat options of
# earlier versions (LEGACY_KEYS) are aliases of the same options. Only options given on the
# command line override the config file (their defaults are the dataclasses' own, shown in --help).

_OLD_OPTION_NAMES = {"licences": "--licence"}  # an old key whose option was spelt otherwise
_MODEL = "PATH|hf:ORG/NAME[@REV][:FILE]"  # a local file or folder, or a hub model (models.hub)
_METAVARS = {"run.licences": "STAGE=SPDX", "run.shard": "I/N", "run.exclude": "FILE", "depth.weights": _MODEL,
             "inpaint.weights": _MODEL, "sgcv.matcher_weights": _MODEL, "infrared.network.path": _MODEL,
             "normal.network.path": _MODEL}


def _option_names(path: str) -> list[str]:
    """``"inpaint.method"`` → ["--inpaint.method", "--inpaint-method"]; a top-level name has one."""
    parts = [p.replace("_", "-") for p in path.split(".")]
    return list(dict.fromkeys(["--" + ".".join(parts), "--" + "-".join(parts)]))


def _spell_option(key: str) -> str:
    """A config key (dotted, or an old flat one) as its command-line option."""
    return _OLD_OPTION_NAMES.get(key) or _option_names(key)[0]


def _old_names(path: str) -> list[str]:
    return [_OLD_OPTION_NAMES.get(old) or _option_names(old)[0] for old, new in LEGACY_KEYS.items() if new == path]


class _ListOf(click.ParamType):
    """A comma-separated list of ``item`` values (a variable-length tuple field)."""

    def __init__(self, item: type, path: str):
        self.item, self.path = item, path
        self.name = "LIST"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        if self.path == "modalities":
            return parse_modalities(value)
        try:
            return tuple(self.item(p.strip()) for p in str(value).split(",") if p.strip())
        except ValueError:
            self.fail(f"expected comma-separated {self.item.__name__} values, got {value!r}", param, ctx)


def _key_values(option: str, items: tuple[str, ...], *, metavar: str = "KEY=VALUE", parse: bool = True) -> dict:
    """``("a=1", "b=x")`` → {"a": 1, "b": "x"} (values read as YAML scalars unless ``parse`` is off)."""
    import yaml

    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = str(item).partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"{option}: expected {metavar}, got {item!r}")
        out[key.strip()] = (yaml.safe_load(value) if value.strip() else value) if parse else value.strip()
    return out


@dataclasses.dataclass(frozen=True)
class _LeafOption:
    """How one config leaf is read from the command line: the click option and the converter
    of its parsed value into the config's value."""

    leaf: ConfigLeaf
    option: click.Option
    to_config: Callable[[Any], Any]


def _leaf_option(leaf: ConfigLeaf) -> _LeafOption:
    tp = optional_inner(leaf.type) or leaf.type
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    absent = leaf.default is dataclasses.MISSING or leaf.optional_section is not None
    default = None if absent else leaf.default
    names = _option_names(leaf.path) + [n for n in _old_names(leaf.path) if n not in _option_names(leaf.path)]
    dest = "config__" + leaf.path.replace(".", "__")
    help_text = leaf.help.replace("``", "")
    if not leaf.help.startswith(("``", '"')):  # a sentence, not a value
        help_text = help_text[:1].upper() + help_text[1:]
    kwargs: dict[str, Any] = {"default": default, "show_default": not absent, "help": help_text,
                              "metavar": _METAVARS.get(leaf.path)}
    to_config: Callable[[Any], Any] = lambda v: v  # noqa: E731
    if tp is bool:
        decls = [dest] + [f"{n}/--no-{n[2:]}" for n in names]
        return _LeafOption(leaf, click.Option(decls, is_flag=True, **kwargs), to_config)
    if origin is typing.Literal:
        kwargs["type"] = click.Choice([str(a) for a in args])
    elif tp in (int, float, str):
        kwargs["type"] = tp
    elif origin is tuple and len(args) == 2 and args[1] is Ellipsis and typing.get_origin(args[0]) is tuple:
        # a fixed number of ranges (views.rotation_deg, views.t): all their numbers in a row
        width = len(typing.get_args(args[0]))
        kwargs.update(type=typing.get_args(args[0])[0], nargs=width * len(leaf.default),
                      metavar=" ".join(f"{a}{b}" for a in "XYZ"[:len(leaf.default)] for b in ("LO", "HI")))
        if default is not None:
            kwargs["default"] = tuple(v for r in default for v in r)
        to_config = lambda v: tuple(tuple(v[i:i + width]) for i in range(0, len(v), width))  # noqa: E731
    elif origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        kwargs["type"] = _ListOf(args[0], leaf.path)
        if default is not None:
            kwargs["default"] = ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in default)
    elif origin is tuple:
        kwargs.update(type=args[0], nargs=len(args),
                      metavar={2: "H W" if args[0] is int else "LOW HIGH", 3: "R G B"}.get(len(args)))
    elif origin is collections.abc.Mapping:
        metavar = _METAVARS.get(leaf.path, "KEY=VALUE")
        kwargs.update(multiple=True, metavar=metavar, default=(), show_default=False,
                      help=f"{help_text} Repeatable; merged into the config file's entries.")
        parse = args[1] is not str if args else True
        spelt = "/".join([names[0], *_old_names(leaf.path)])
        to_config = lambda v: _key_values(spelt, v, metavar=metavar, parse=parse)  # noqa: E731
    else:
        raise TypeError(f"{leaf.path}: no command-line form for the type {leaf.type!r}")
    return _LeafOption(leaf, click.Option([dest, *names], **kwargs), to_config)


def _legacy_range_option(old: str) -> click.Option:
    target, indices = LEGACY_RANGES[old]
    axes = ", ".join("xyz"[i] for i in indices)
    option = click.Option([f"legacy__{old}", _option_names(old)[0]], type=float, nargs=2, default=None,
                          metavar="LOW HIGH",
                          help=f"Set the {axes} range{'s' if len(indices) > 1 else ''} of {_spell_option(target)} "
                               f"to LOW HIGH (the old form of that option).")
    option.legacy_key = old
    return option


_LEAF_OPTIONS = [_leaf_option(leaf) for leaf in RenderConfig.leaves()]
for _lo in _LEAF_OPTIONS:
    _lo.option.config_path = _lo.leaf.path
_LEGACY_OPTIONS = [_legacy_range_option(old) for old in LEGACY_RANGES]


def _command_line_layer(ctx: click.Context) -> dict:
    """The options given on the command line as a nested config mapping (old range options
    under their old keys); options left at their defaults are absent."""
    layer: dict = {}
    given = lambda name: ctx.get_parameter_source(name) not in (click.core.ParameterSource.DEFAULT, None)  # noqa: E731
    for lo in _LEAF_OPTIONS:
        if given(lo.option.name):
            set_nested(layer, lo.leaf.path, lo.to_config(ctx.params[lo.option.name]))
    for option in _LEGACY_OPTIONS:
        if given(option.name):
            layer[option.legacy_key] = tuple(ctx.params[option.name])
    return layer


def render_config_from_context(ctx: click.Context, config_file: str | None) -> RenderConfig:
    """``render``'s RenderConfig: the dataclasses' defaults, under the config file's values,
    under the options given on the command line."""
    file_values = _load_config_file(config_file) if config_file else {}
    return RenderConfig.from_layers(file_values, _command_line_layer(ctx), names=_spell_option)


class _RenderCommand(click.Command):
    """``render``: its --help lists the generated options section by section, each under its
    dotted name and its old names (the dashed spelling, --inpaint-method, is said once)."""

    def format_options(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        sections: dict[str, list[tuple[str, str]]] = {}
        for param in self.get_params(ctx):
            record = param.get_help_record(ctx)
            if record is None or not isinstance(param, click.Option):
                continue
            path = getattr(param, "config_path", None)
            if getattr(param, "legacy_key", None):
                path = LEGACY_RANGES[param.legacy_key][0]
            if path is not None:
                dashed = {_option_names(path)[-1]} - set(_old_names(path)) if "." in path else set()
                shown = [o for o in param.opts if o not in dashed]
                off = [o for o in param.secondary_opts if o not in {f"--no-{d[2:]}" for d in dashed}]
                names = ", ".join(shown) + (" / " + ", ".join(off) if off else "")
                if not param.is_flag:
                    names += " " + param.make_metavar(ctx)
                record = (names, record[1])
            section = path.rsplit(".", 1)[0] if path is not None and "." in path else ("job" if path else "")
            sections.setdefault(section, []).append(record)
        titles = {"": "Options", "job": "Job options"}
        with formatter.section(titles[""]):
            formatter.write_dl(sections.pop(""))
        with formatter.section(titles["job"]):
            formatter.write_dl(sections.pop("job"))
        for section, rows in sections.items():
            cls = _SECTION_CLASSES[section]
            summary = " ".join((cls.__doc__ or "").strip().split("\n\n")[0].split()).replace("``", "")
            summary = summary.split(". ")[0].rstrip(".")
            note = "; absent unless its options are given, path first" if section in _OPTIONAL_SECTIONS else ""
            with formatter.section(f"{section} ({cls.__name__}: {summary}{note})"):
                formatter.write_dl(rows)


def _section_classes(cls: type = RenderConfig, prefix: str = "") -> dict[str, type]:
    """Every section below ``cls``, dotted name → its class."""
    out = {}
    for name, sub in sections(cls).items():
        out[prefix + name] = sub
        out.update(_section_classes(sub, f"{prefix}{name}."))
    return out


_SECTION_CLASSES = _section_classes()
_OPTIONAL_SECTIONS = {lo.leaf.optional_section for lo in _LEAF_OPTIONS if lo.leaf.optional_section}


_CONFIG_HELP = (
    "YAML (.yaml/.yml), JSON (.json) or TOML (.toml) file of these options, nested by section as in config.json's "
    "config and run (e.g. inpaint: {backend: opencv, method: ns}; run: {workers: 4}); keys may use dashes or "
    "underscores. "
    "Options given on the command line win over the file, the file over the defaults. The flat keys of earlier "
    "versions (tau, depth_model, inpaint: lama, workers, ...) are still accepted and moved to their section. "
    "Unknown keys are an error."
)


@cli.command(cls=_RenderCommand)
@click.argument("input_spec", metavar="INPUT")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--config", "config_file", type=click.Path(dir_okay=False), help=_CONFIG_HELP)
@click.option("--overwrite", is_flag=True, default=False,
              help="Replace a dataset in OUT made with a different config (default: refuse). A rerun with the same "
                   "config resumes; the run options may change.")
@click.option("-v", "--verbose", is_flag=True, default=False, help="Tracebacks for failures and errors.")
@click.pass_context
def render(ctx: click.Context, input_spec: str, out: Path, config_file: str | None, overwrite: bool, verbose: bool,
           **options: Any) -> None:
    """Render a matching dataset from INPUT into the folder OUT.

    INPUT is a folder of photos (searched recursively; jpg, png, webp, tiff, bmp), an RGB-D
    folder (each photo NAME.EXT with a depth file NAME.depth.npy|npz|png|exr beside it), a
    single photo, or demo:N (N built-in scenes with exact depth: no input, no weights).

    OUT receives manifest.jsonl, config.json, failures.jsonl and pairs/<pair_id>/ folders, or
    with --output.layout shards tar shards with an index each in shards/ (docs/DATASET.md). A
    rerun into the same OUT skips the finished pairs.

    Every option of the config (RenderConfig: the job's options, a section per stage, run) is an
    option here, named by its dotted path (--inpaint.method) or with dashes (--inpaint-method);
    the options of earlier versions (--tau, --depth-model, --workers, ...) still work.

    Exit codes: 0 pairs were written (now or before); 1 nothing could be written; 2 bad usage
    or config; 130 interrupted.
    """
    import warp as wp

    # else Warp prints start-up and module-load lines to stdout
    wp.config.log_level = wp.LOG_INFO if verbose else wp.LOG_WARNING
    from anymatch_warp.run.job import NoDepthSource, Renderer

    console = Console(verbose=verbose)

    def fail(code: int, message: str) -> None:
        console.line(f"error: {message}")
        ctx.exit(code)

    try:
        config = render_config_from_context(ctx, config_file)
        renderer = Renderer(input_spec, out, config, overwrite=overwrite, on_failure=console.failure,
                            on_progress=console.progress, verbose=verbose,
                            on_notice=lambda t: console.line(f"model: {t}"))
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
    out = renderer.out  # OUT/shard-i-of-N with --shard
    console.summary(result, out)
    from anymatch_warp.data.format import read_manifest

    if result.stats.images_total == 0 and result.inputs_total > 0:
        console.line(f"shard {config.run.shard} holds none of the {result.inputs_total} inputs; nothing to do")
        return
    if result.stats.images_total == 0:
        fail(EXIT_NOTHING, f"{input_spec}: no images found")
    if not read_manifest(out) and result.stats.failures:
        fail(EXIT_NOTHING, "no pair was written; see failures.jsonl")


@cli.command()
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.argument("shard_dirs", nargs=-1, type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--mode", type=click.Choice(["move", "copy", "link"]), default="move", show_default=True,
              help="move the pair folders out of the shards (a rename), copy them, or hard-link their files "
                   "(same file system). In the shard layout the pairs are repacked: move deletes the "
                   "shard folders' tar shards afterwards, copy keeps them, link is refused.")
@click.pass_context
def merge(ctx: click.Context, out: Path, shard_dirs: tuple[Path, ...], mode: str) -> None:
    """Merge shard datasets into OUT: manifests, pair folders, discarded and failure rows, provenance.

    SHARD_DIRS default to OUT/shard-*-of-N/ (what render --shard I/N writes). Shards must share one
    config (and N); a pair found twice must be byte-identical. A killed merge can be rerun.
    Exit codes: 0 merged; 1 shards are missing (merged anyway); 2 refused (mixed configs,
    conflicting duplicates, not a dataset).
    """
    from anymatch_warp.run.partition import find_shard_folders, merge_datasets

    console = Console()
    sources = list(shard_dirs) or find_shard_folders(out)
    try:
        res = merge_datasets(out, sources, mode=mode)
    except AnymatchError as exc:
        console.line(f"error: {exc}")
        ctx.exit(EXIT_USAGE)
        return
    console.line(f"anymatch-warp merge → {out}: {res.pairs} pairs from {len(res.sources)} shards "
                 f"({res.duplicates} identical duplicates skipped, {res.discarded} discarded rows, "
                 f"{res.failures} failure rows)")
    if res.missing_shards:
        console.line(f"warning: shards missing: {res.missing_shards}; run them, then merge again")
        ctx.exit(EXIT_NOTHING)


@cli.command()
@click.argument("src", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("dest", type=click.Path(file_okay=False, path_type=Path))
@click.option("--overwrite", is_flag=True, default=False,
              help="Delete a dataset of another config or layout in DEST first (otherwise convert refuses it).")
@click.pass_context
def convert(ctx: click.Context, src: Path, dest: Path, overwrite: bool, **layout: Any) -> None:
    """Rewrite the dataset SRC (format 1 or 2, either layout) in format 2 into DEST, in the layout
    --output.layout names, losslessly (docs/DATASET.md): format-1 pairs are re-encoded, their
    derivable arrays checked against SRC's files bit for bit and kept as they are where they would
    differ; format-2 pairs are copied member for member (folders ↔ shards). A killed convert can
    be rerun; it converts what DEST lacks.

    Exit codes: 0 converted; 2 bad input (SRC not a dataset, a pair's file unreadable, DEST of
    another config or layout).
    """
    from anymatch_warp.data.convert import convert_dataset
    from anymatch_warp.data.writer import OutputConfig

    console = Console()
    try:
        output = OutputConfig(**{lo.leaf.path.split(".", 1)[1]: layout[lo.option.name] for lo in _OUTPUT_OPTIONS})
        res = convert_dataset(src, dest, output=output, overwrite=overwrite)
    except AnymatchError as exc:
        console.line(f"error: {exc}")
        ctx.exit(EXIT_USAGE)
        return
    console.line(f"anymatch-warp convert → {dest} ({output.layout}): {res.pairs} pairs converted, "
                 f"{res.skipped} already there, {res.overrides} with an array stored as it is")


# convert's --output.layout and --output.shard-bytes: render's own options (names, help, checks)
_OUTPUT_OPTIONS = [_leaf_option(lo.leaf) for lo in _LEAF_OPTIONS if lo.leaf.path.startswith("output.")]
convert.params.extend(lo.option for lo in _OUTPUT_OPTIONS)


@cli.command()
@click.argument("split_a", type=click.Path(exists=True, path_type=Path))
@click.argument("split_b", type=click.Path(exists=True, path_type=Path))
@click.option("--threshold", type=click.IntRange(0, 64), default=10, show_default=True,
              help="Largest pHash Hamming distance (bits of 64) counted as the same photo.")
@click.option("--write-exclude", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write split B's colliding images as phash: lines, for render --exclude.")
@click.pass_context
def leakage(ctx: click.Context, split_a: Path, split_b: Path, threshold: int, write_exclude: Path | None) -> None:
    """Report source images of SPLIT_A that also appear in SPLIT_B, by perceptual hash (pHash).

    Each split is a dataset folder (its samples' image0.png) or a folder of photos (their centre
    square crops). Exit codes: 0 no collision; 1 collisions found (listed on stderr); 2 bad input.
    """
    from anymatch_warp.run.leakage import check_leakage, exclude_lines

    console = Console()
    try:
        collisions, unreadable, (na, nb) = check_leakage(split_a, split_b, threshold=threshold)
    except AnymatchError as exc:
        console.line(f"error: {exc}")
        ctx.exit(EXIT_USAGE)
        return
    for exc in unreadable:
        console.line(f"skipped {exc}")
    for c in collisions:
        console.line(f"collision ({c.distance} bits): {c.a.name} [{c.a.path}] ~ {c.b.name} [{c.b.path}]")
    console.line(f"anymatch-warp leakage: {na} images in {split_a}, {nb} in {split_b}, "
                 f"{len(collisions)} collisions within {threshold} bits")
    if write_exclude is not None:
        write_exclude.write_text("".join(line + "\n" for line in exclude_lines(collisions)))
    if collisions:
        ctx.exit(EXIT_NOTHING)


def _every_tenth(console: Console, verb: str):
    """A per-pair callback printing ``verb i/n`` about ten times per run (and at the end)."""

    def report(i: int, n: int, name: str) -> None:
        if i == n or i % max(1, n // 10) == 0:
            console.line(f"{verb} {i}/{n} ({name})")

    return report


def _matcher_options(matcher: str, weights: str | None, command: str | None, pairs: tuple[str, ...]) -> dict:
    options = _key_values("--matcher-option", pairs)
    if weights is not None:
        options["weights"] = weights
    if command is not None:
        if matcher != "command":
            raise ConfigError("--matcher-command is for --matcher command")
        options["command"] = command
    return options


@cli.command("eval")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--pairs", default=None,
              help="Comma-separated groups to evaluate, e.g. ir-rgb,depth-rgb (dataset: MOD-rgb with MOD in rgb, ir, "
                   "depth, normal, event; homography folder: its subfolder names). Default: every group present.")
@click.option("--matcher", type=click.Choice(["sift", "kornia-sift", "dis", "loftr", "roma", "command"]),
              default="sift",
              show_default=True, help="Matcher backend (the same protocol as render's verification).")
@click.option("--matcher-weights", type=click.Path(), default=None, help="Local weights file of loftr/roma.")
@click.option("--matcher-command", default=None,
              help="For --matcher command: a template with {image0}, {image1} and {output} (a matches file, "
                   "see docs/EVALUATION.md).")
@click.option("--matcher-option", "matcher_option", multiple=True, metavar="KEY=VALUE",
              help="Any other matcher option (repeatable), e.g. dinov2_weights=PATH, ratio=0.75, long_side=840.")
@click.option("--ransac-px", type=float, default=1.5, show_default=True,
              help="Essential-matrix RANSAC threshold in pixels (divided by the mean focal length); "
                   "the same for every method.")
@click.option("--ransac-conf", type=float, default=0.99999, show_default=True,
              help="Essential-matrix RANSAC confidence.")
@click.option("--homography-ransac-px", type=float, default=3.0, show_default=True,
              help="cv2.findHomography RANSAC threshold in pixels.")
@click.option("--warp", type=click.Choice(["0", "1"]), default="1", show_default=True,
              help="Homography pairs: which image gets the random homography (1: DIODE protocol, 0: DSEC).")
@click.option("--include-rejected", is_flag=True, default=False, help="Also evaluate dataset pairs with kept=false.")
@click.option("--export", "export_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder of the exported matches (default DATASET/eval/MATCHER for a dataset, "
                   "DATASET-eval/MATCHER beside a homography folder).")
@click.option("--score-only", is_flag=True, default=False,
              help="Do not run the matcher: score the matches already exported.")
@click.option("--rematch", is_flag=True, default=False,
              help="Run the matcher on every pair again, replacing the export (default: reuse finished pairs).")
@click.option("--out", "out_json", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="JSON results file (default EXPORT/results.json).")
@click.option("-v", "--verbose", is_flag=True, default=False, help="Tracebacks for errors.")
@click.pass_context
def eval_command(ctx: click.Context, dataset: Path, pairs: str | None, matcher: str, matcher_weights: str | None,
                 matcher_command: str | None, matcher_option: tuple[str, ...], ransac_px: float, ransac_conf: float,
                 homography_ransac_px: float, warp: str, include_rejected: bool, export_dir: Path | None,
                 score_only: bool, rematch: bool, out_json: Path | None, verbose: bool) -> None:
    """Evaluate a matcher on DATASET with the paper's protocol (docs/EVALUATION.md).

    DATASET is an anymatch-warp dataset folder (pose pairs: image0 of each modality against the
    RGB novel view; AUC of the pose error at 5/10/20 degrees) or a folder of pixel-aligned
    NAME_a/NAME_b images (homography pairs; AUC of the max and the mean corner error at 3/5/10
    px). Both report PCK@1/3/5 px against the dense ground truth. Matches are exported first
    (one .npz per pair), then scored; a table per modality pair goes to stdout, the JSON to --out.

    Exit codes: 0 done; 2 bad usage, input or model.
    """
    from anymatch_warp.data.writer import to_json
    from anymatch_warp.models.matchers import make_matcher
    from anymatch_warp.run.evaluate import (
        EvalConfig,
        export_matches,
        format_table,
        is_dataset,
        parse_pairs,
        score_exports,
    )

    console = Console(verbose=verbose)
    try:
        config = EvalConfig(pairs=parse_pairs(pairs), ransac_px=ransac_px, ransac_conf=ransac_conf,
                            homography_ransac_px=homography_ransac_px, warp=int(warp), kept_only=not include_rejected)
        if export_dir is None:
            export_dir = ((dataset / "eval" / matcher) if is_dataset(dataset)
                          else dataset.parent / f"{dataset.name}-eval" / matcher)
        if not score_only:
            options = _matcher_options(matcher, matcher_weights, matcher_command, matcher_option)
            summary = export_matches(dataset, make_matcher(matcher, **options), export_dir, config,
                                     matcher_options=options, rematch=rematch, on_pair=_every_tenth(console, "matched"))
            console.line(f"exported matches → {export_dir} ({summary.matched} matched, {summary.reused} reused)")
        result = score_exports(dataset, export_dir, config)
    except AnymatchError as exc:
        if verbose:
            console.line(traceback.format_exc().rstrip())
        console.line(f"error: {exc}")
        ctx.exit(EXIT_USAGE)
        return
    out_json = out_json if out_json is not None else export_dir / "results.json"
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(to_json(result.to_dict(), indent=2) + "\n")
    click.echo(format_table(result), nl=False)
    console.line(f"results → {out_json}")


@cli.command()
@click.argument("out", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--rows", type=click.IntRange(1), default=8, show_default=True,
              help="Pairs shown (spread evenly over the dataset).")
@click.option("--tile", type=click.IntRange(16), default=160, show_default=True,
              help="Side of each image tile in pixels.")
@click.option("--lines", type=click.IntRange(0), default=24, show_default=True,
              help="Ground-truth correspondences drawn per pair.")
@click.option("--out", "sheet", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="PNG to write (default OUT/preview.png).")
@click.pass_context
def preview(ctx: click.Context, out: Path, rows: int, tile: int, lines: int, sheet: Path | None) -> None:
    """Write a contact sheet of OUT: one row per pair (input, novel view raw and inpainted, IR,
    normal, depth, event), ground-truth correspondences as lines, PCK and overlap in the label.

    Exit codes: 0 written; 2 bad input.
    """
    from anymatch_warp.data.pictures import write_sheet

    console = Console()
    try:
        path = write_sheet(out, sheet if sheet is not None else out / "preview.png", rows=rows, tile=tile, lines=lines)
    except (AnymatchError, OSError) as exc:
        console.line(f"error: {exc}")
        ctx.exit(EXIT_USAGE)
        return
    console.line(f"preview → {path}")


@cli.command()
@click.argument("out", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", "folder", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder of the PNG plots (default OUT/stats).")
@click.pass_context
def stats(ctx: click.Context, out: Path, folder: Path | None) -> None:
    """Histograms of PCK and overlap (both directions), pair outcomes and kept ratio, pairs per
    backend: PNG plots (pck.png, overlap.png, kept.png, backends.png) and a table on stdout.

    Exit codes: 0 written; 2 bad input.
    """
    from anymatch_warp.data.pictures import dataset_stats, format_stats, write_stat_plots

    console = Console()
    try:
        s = dataset_stats(out)
        paths = write_stat_plots(s, folder if folder is not None else out / "stats")
    except (AnymatchError, OSError) as exc:
        console.line(f"error: {exc}")
        ctx.exit(EXIT_USAGE)
        return
    click.echo(format_stats(s), nl=False)
    console.line(f"plots → {paths[0].parent} ({', '.join(p.name for p in paths)})")


@cli.command()
@click.argument("out", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--tolerance", type=float, default=1e-2, show_default=True,
              help="Largest reprojection error (pixels) a pair may have.")
@click.option("--depth-tolerance", type=float, default=1e-4, show_default=True,
              help="Largest relative disagreement of depth1's points with view 0's surface.")
@click.pass_context
def verify(ctx: click.Context, out: Path, tolerance: float, depth_tolerance: float) -> None:
    """Re-check every pair's ground truth of OUT from its files alone: depth1 reprojected through
    K1, T_1to0, K0 against corr1to0; depth0 projected through K0, T_0to1, K1 against corr0to1;
    depth consistency; masks and NaN patterns. Homography pairs (render --synthesis homography):
    corr1to0 and corr0to1 against meta.json's H_0to1, no depth check ('-'). One line per pair on
    stdout, worst errors overall.

    Exit codes: 0 every pair within tolerance; 1 some pair is not (named on stderr); 2 bad input.
    """
    from anymatch_warp.data.checks import check_dataset, validate_tolerances

    console = Console()
    try:
        validate_tolerances(tolerance, depth_tolerance)
        checks = check_dataset(out)
    except AnymatchError as exc:
        console.line(f"error: {exc}")
        ctx.exit(EXIT_USAGE)
        return
    width = max(len(c.pair_id) for c in checks)
    click.echo(f"{'pair':<{width}}  {'corr1to0 px':>12}  {'corr0to1 px':>12}  {'depth rel':>10}  status")
    failed = []
    for c in checks:
        ok = c.passed(tolerance, depth_tolerance)
        depth = "-" if c.synthesis == "homography" else f"{c.depth_rel:.3g}"  # a homography pair has no depth
        click.echo(f"{c.pair_id:<{width}}  {c.corr1to0_px:>12.3g}  {c.corr0to1_px:>12.3g}  {depth:>10}  "
                   f"{'ok' if ok else 'FAIL'}")
        if not ok:
            failed.append(c)
            why = "; ".join(c.problems) or (f"reprojection error {c.worst_px:.3g} px > {tolerance:g}"
                                            if c.worst_px > tolerance
                                            else f"depth disagreement {c.depth_rel:.3g} > {depth_tolerance:g}")
            console.line(f"FAIL {c.pair_id}: {why}")
    worst = max(checks, key=lambda c: c.worst_px)
    click.echo(f"worst reprojection error {worst.worst_px:.3g} px ({worst.pair_id}); "
               f"worst depth disagreement {max(c.depth_rel for c in checks):.3g}; "
               f"{len(checks) - len(failed)}/{len(checks)} pairs within tolerance")
    if failed:
        ctx.exit(EXIT_NOTHING)


@cli.command()
@click.argument("out", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--format", "fmt", type=click.Choice(["loftr", "roma", "wds"]), required=True,
              help="loftr: LoFTR/EfficientLoFTR MegaDepth scene_info .npz files and train_list.txt; roma: "
                   "RoMa/DKM prep_scene_info .npy files; wds: WebDataset tar shards of every file of each pair.")
@click.option("--dest", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder to write (default OUT/index/loftr, OUT for roma, OUT/index/wds; roma of a shard "
                   "layout: OUT/index/roma). A shard layout's images and depth files go into it too.")
@click.option("--modalities", default="rgb", show_default=True,
              help="loftr/roma: comma-separated view-0 modalities (rgb, ir, depth, normal, event), "
                   "each in scenes of its own.")
@click.option("--pairs-per-scene", type=int, default=100, show_default=True,
              help="loftr/roma: pairs per scene (the trainers sample scenes evenly).")
@click.option("--pairs-per-shard", type=int, default=1000, show_default=True, help="wds: pairs per tar shard.")
@click.option("--data-root", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="loftr/roma: the folder the trainer's data root will name; paths in the index are relative to "
                   "it (default OUT; for a shard layout DEST, which holds the files the index names).")
@click.option("--include-rejected", is_flag=True, default=False,
              help="Export the pairs SGCV rejected too (written with --write-rejected), not only kept ones.")
@click.option("--depth-scale", type=float, default=1000.0, show_default=True,
              help="loftr/roma: factor of the exported depth and translation, so the trainers' z + 1e-4 "
                   "projection guard stays far below a pixel (recorded in every index and depth file).")
@click.pass_context
def export(ctx: click.Context, out: Path, fmt: str, dest: Path | None, modalities: str, pairs_per_scene: int,
           pairs_per_shard: int, data_root: Path | None, include_rejected: bool, depth_scale: float) -> None:
    """Index or pack OUT for training code: LoFTR / RoMa scene infos over the pairs' image and
    depth files (for a shard layout, written under DEST), or WebDataset shards (docs/LOADER.md).
    One line on stdout says what was written.

    Exit codes: 0 written; 2 bad input.
    """
    from anymatch_warp.data.export import describe_export, export_loftr, export_roma, export_webdataset
    from anymatch_warp.data.loader import PairFilter

    console = Console()
    pair_filter = PairFilter(kept=None if include_rejected else True)
    try:
        if fmt == "wds":
            result = export_webdataset(out, dest, pair_filter=pair_filter, pairs_per_shard=pairs_per_shard)
        else:
            run = export_loftr if fmt == "loftr" else export_roma
            result = run(out, dest, modalities=tuple(m.strip() for m in modalities.split(",") if m.strip()),
                         pair_filter=pair_filter, pairs_per_scene=pairs_per_scene, data_root=data_root,
                         depth_scale=depth_scale)
    except (AnymatchError, OSError) as exc:
        console.line(f"error: {exc}")
        ctx.exit(EXIT_USAGE)
        return
    click.echo(describe_export(result))


render.params.extend([lo.option for lo in _LEAF_OPTIONS] + _LEGACY_OPTIONS)


# ---- models: list / fetch / verify the networks a config needs ---------------------------------


def _model_options(f):
    """The options of ``render`` that name models, for the ``models`` commands."""
    options = [
        click.argument("refs", nargs=-1, metavar="[hf:ORG/NAME[@REV][:FILE]]..."),
        click.option("--config", "config_file", type=click.Path(dir_okay=False),
                     help="A render config file (YAML/TOML): the models it names."),
        click.option("--depth-backend", type=click.Choice(["auto", "file", "onnx", "moge", "transformers"]),
                     default="auto", show_default=True, help="As render's; file: no depth model."),
        click.option("--depth-model", default=None,
                     help=f"As render's (default for photos without depth files: {DEFAULT_DEPTH_MODEL})."),
        click.option("--inpaint", type=click.Choice(["harmonic", "opencv", "lama", "sd2"]), default="harmonic",
                     show_default=True, help="As render's."),
        click.option("--inpaint-weights", default=None, help="As render's."),
        click.option("--verify/--no-verify", default=True, show_default=True, help="As render's."),
        click.option("--matcher", type=click.Choice(["sift", "kornia-sift", "dis", "loftr", "roma"]), default="sift",
                     show_default=True, help="As render's."),
        click.option("--matcher-weights", default=None, help="As render's."),
    ]
    for option in reversed(options):
        f = option(f)
    return f


_MODEL_OPTION_FIELDS = ("depth_backend", "depth_model", "inpaint", "inpaint_weights", "verify", "matcher",
                        "matcher_weights")


def _model_needs(ctx: click.Context, refs: tuple[str, ...], config_file: str | None, options: dict) -> list:
    """The models of the config and options (as render would use them), then the REFS given."""
    from anymatch_warp.models.hub import TRANSFORMERS, file_kind, parse_hub_ref
    from anymatch_warp.run.model_refs import ModelNeed, model_needs

    given = {n: options[n] for n in _MODEL_OPTION_FIELDS
             if ctx.get_parameter_source(n) not in (click.core.ParameterSource.DEFAULT, None)}
    file_values = _load_config_file(config_file) if config_file else {}
    # the options given here win over the file's, as in render (old flat names: run.config's legacy keys)
    needs = [] if refs and not config_file and not given else model_needs(RenderConfig.from_layers(file_values, given))
    for text in refs:
        ref = parse_hub_ref(text)
        kind = file_kind(Path(ref.filename).suffix) if ref.filename else TRANSFORMERS
        needs.append(ModelNeed("-", "argument", ref.text, kind))
    return needs


@cli.group()
def models() -> None:
    """The networks a render needs, by name: list them, fetch them into the Hugging Face cache
    (HF_HUB_CACHE / HF_HOME) on a machine with access, verify the cache on one without
    (docs/MODELS.md). Models are named hf:ORG/NAME[@REVISION][:FILE]."""


@models.command("list")
@_model_options
@click.pass_context
def models_list(ctx: click.Context, refs: tuple[str, ...], config_file: str | None, **options: Any) -> None:
    """List the models a render with these options (or --config FILE) needs: id, revision asked,
    commit, licence (from the model card), size, and whether the cache holds it.

    Exit codes: 0 listed; 2 bad usage or config.
    """
    from anymatch_warp.models.hub import describe_model, format_size, is_noncommercial

    console = Console()
    try:
        needs = _model_needs(ctx, refs, config_file, options)
        rows = []
        for need in needs:
            if not need.on_hub:
                p = Path(need.ref)
                size = p.stat().st_size if p.is_file() else None
                rows.append((need.option, need.ref, "-", "-", "declare with --licence", format_size(size),
                             "local" if p.exists() else "missing"))
                continue
            from anymatch_warp.models.hub import parse_hub_ref

            ref, info = parse_hub_ref(need.ref), describe_model(need.ref, need.kind)
            lic = info["licence"] or "?"
            if is_noncommercial(info["licence"]):
                lic += " (non-commercial)"
            option = need.option + (" (photos without depth files)" if need.default else "")
            rows.append((option, ref.text, ref.revision or "main", (info["commit"] or "-")[:12], lic,
                         format_size(info["size"]), info["cached"]))
    except AnymatchError as exc:
        console.line(f"error: {exc}")
        ctx.exit(EXIT_USAGE)
        return
    if not rows:
        click.echo("no models: these options use no network weights")
        return
    head = ("option", "model", "revision", "commit", "licence", "size", "cached")
    widths = [max(len(str(r[i])) for r in rows + [head]) for i in range(len(head))]
    for r in [head] + rows:
        click.echo("  ".join(str(v).ljust(w) for v, w in zip(r, widths)).rstrip())


@models.command("fetch")
@_model_options
@click.pass_context
def models_fetch(ctx: click.Context, refs: tuple[str, ...], config_file: str | None, **options: Any) -> None:
    """Download the hub models these options (or --config FILE, or the REFS given) need into the
    Hugging Face cache, resolving each branch or tag to its current commit, and verify every file
    against the hub's hash. Resumes an interrupted download. Copy the cache folder to a machine
    without access and run there with HF_HUB_OFFLINE=1.

    Exit codes: 0 fetched; 2 bad usage or a model could not be fetched.
    """
    from anymatch_warp.models.hub import fetch, format_size

    console = Console()
    try:
        needs = [n for n in _model_needs(ctx, refs, config_file, options) if n.on_hub]
        for need in needs:
            m = fetch(need.ref, need.kind)
            nc = " — non-commercial" if m.noncommercial else ""
            click.echo(f"{m.label}: {len(m.files)} files, {format_size(m.size)}, licence {m.licence or '?'}{nc}"
                       f" → {m.folder}")
    except AnymatchError as exc:
        console.line(f"error: {exc}")
        ctx.exit(EXIT_USAGE)
        return
    if not needs:
        click.echo("nothing to fetch: these options name no hub model")


@models.command("verify")
@_model_options
@click.pass_context
def models_verify(ctx: click.Context, refs: tuple[str, ...], config_file: str | None, **options: Any) -> None:
    """Check, with no network, that the cache holds every hub model these options need and that
    each file's bytes match the hash the hub recorded for it (the blob's name: sha256 for LFS
    files, git sha1 for small ones). One line per file on stdout; failures on stderr.

    Exit codes: 0 every model cached and intact; 1 one is missing or corrupt; 2 bad usage.
    """
    from anymatch_warp.models.hub import cached_model, check_files

    console = Console()
    try:
        needs = [n for n in _model_needs(ctx, refs, config_file, options) if n.on_hub]
    except AnymatchError as exc:
        console.line(f"error: {exc}")
        ctx.exit(EXIT_USAGE)
        return
    failed = 0
    for need in needs:
        try:
            m = cached_model(need.ref, need.kind)
        except ModelError as exc:
            console.line(f"FAIL {exc}")
            failed += 1
            continue
        for c in check_files(m, include_card=True):
            state = {True: "ok", False: "FAIL", None: "unverified"}[c.ok]
            click.echo(f"{m.label}  {c.path}  {c.sha256 or '-'}  {state}" + (f"  ({c.reason})" if c.reason else ""))
            if c.ok is False:
                console.line(f"FAIL {c.error(m)}")
                failed += 1
    if failed:
        ctx.exit(EXIT_NOTHING)
    if not needs:
        click.echo("nothing to verify: these options name no hub model")


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point (``anymatch-warp``)."""
    cli.main(args=argv, prog_name="anymatch-warp")


if __name__ == "__main__":
    sys.exit(main())
