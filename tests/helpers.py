"""Helpers that tests in several folders share: the CUDA device case, the CLI run in-process, and
two dataset folders compared file for file.

Elsewhere: fixtures in tests/conftest.py; the float64 mesh reference and the random cameras of
the kernel tests in tests/kernels/ (mesh_reference.py, scenes.py); the synthetic format-1 dataset
in tests/data/pair_dataset.py."""

import json
import zipfile
from pathlib import Path

import pytest
from click.testing import CliRunner

from anymatch_warp.cli import cli

# The CUDA case of a device parametrisation (conftest's ``device`` has it): marked ``gpu``, so
# skipped where there is no CUDA device.
CUDA = pytest.param("cuda:0", marks=pytest.mark.gpu)

# The session's demo dataset (conftest's ``demo_dataset``): 2 scenes × 2 pairs of 64², every
# modality, SIFT verification, η = 0 so every pair is kept.
DEMO_RENDER_ARGS = ["--size", "64", "--pairs-per-image", "2", "--eta", "0", "--workers", "1", "--batch-size", "1"]


def invoke(*args, **kwargs):
    """``anymatch-warp ARGS...`` in this process (arguments turned to strings); an exception
    the command does not turn into an exit status propagates, so the test shows its traceback."""
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False, **kwargs)


def file_contents(out: Path) -> dict:
    """Every file under pairs/ and rejected/: raw bytes, except .npz members (zip headers hold
    the write time) compared member by member."""
    got = {}
    for parent in ("pairs", "rejected"):
        for f in sorted((out / parent).rglob("*")):
            if f.is_file():
                key = f.relative_to(out).as_posix()
                if f.suffix == ".npz":
                    with zipfile.ZipFile(f) as z:
                        got[key] = {n: z.read(n) for n in z.namelist()}
                else:
                    got[key] = f.read_bytes()
    return got


def layout_files(out: Path) -> dict:
    """Every file a shard layout holds besides the row files: shards, indices, staged pairs (and
    any pair folder, which a shard layout should not have), as raw bytes."""
    got = {}
    for parent in ("shards", ".staging", "pairs", "rejected"):
        for f in sorted((out / parent).rglob("*")):
            if f.is_file():
                got[f.relative_to(out).as_posix()] = f.read_bytes()
    return got


def sorted_rows(out: Path, name: str = "manifest.jsonl") -> list[str]:
    """The rows of ``out/name`` as sorted JSON strings: a manifest compared as a set of rows."""
    from anymatch_warp.data.format import read_rows

    return sorted(json.dumps(r, sort_keys=True) for r in read_rows(out / name, repair=False))
