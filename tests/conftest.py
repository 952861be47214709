"""Fixtures and markers every test folder shares.

Markers (registered in pyproject.toml): ``gpu`` tests need a CUDA device and are skipped without
one (every ``device`` test has a ``cuda:0`` case so marked); ``ray`` tests need the optional
``ray`` package and are skipped without it; ``slow`` tests take seconds each
(``-m "not slow"`` leaves them out)."""

import importlib.util
import zlib

import numpy as np
import pytest
import warp as wp

from tests.helpers import CUDA, DEMO_RENDER_ARGS, invoke

wp.config.log_level = wp.LOG_WARNING  # no start-up or module-load lines
wp.init()

HAS_CUDA = wp.get_cuda_device_count() > 0
HAS_RAY = importlib.util.find_spec("ray") is not None


def pytest_runtest_setup(item):
    # skipped here rather than by a skipif mark, so the summary gives one line per reason
    if item.get_closest_marker("gpu") and not HAS_CUDA:
        pytest.skip("needs a CUDA device")
    if item.get_closest_marker("ray") and not HAS_RAY:
        pytest.skip("ray is not installed (pip install 'anymatch-warp[ray]')")


@pytest.fixture(params=["cpu", CUDA])
def device(request, monkeypatch):
    """Every Warp test runs on ``cpu``, and on ``cuda:0`` (marked ``gpu``: skipped without a
    GPU). A test may also ask for "cpu-warps" (indirect parametrisation): the CPU with Warp's
    cooperative blocks (``wp.config.enable_cpu_blocks``, Warp 1.20 or later), where the drawing
    kernel's warps are 32 lanes as on CUDA, so its CUDA schedule (the gathering, the pool's
    shuffles) is tested wherever the suite runs; or "cpu-lanes": the plain CPU drawing with the
    lane-group kernel (one-lane groups) instead of its default, the row kernel."""
    if request.param == "cpu-lanes":
        from anymatch_warp.kernels.raster import launch

        monkeypatch.setattr(launch, "CPU_ROWS", False)
        return "cpu"
    if request.param != "cpu-warps":
        return request.param
    if not hasattr(wp.config, "enable_cpu_blocks"):
        pytest.skip(f"Warp {wp.__version__} has no cooperative CPU blocks (1.20 or later)")
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    return "cpu"


@pytest.fixture
def rng(request):
    """A generator seeded from the test function's name (not its parameters), so each test draws
    its own reproducible inputs, the same on every device."""
    return np.random.default_rng(zlib.crc32(request.node.originalname.encode()))


@pytest.fixture(autouse=True)
def _offline_empty_hub_cache(monkeypatch, tmp_path_factory):
    """No test reaches the Hugging Face hub or reads the user's cache: HF_HUB_OFFLINE=1 and an
    empty cache folder (tests that need models build their own cache and point HF_HUB_CACHE at it)."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path_factory.getbasetemp() / "empty-hf-cache"))


@pytest.fixture(scope="session")
def demo_dataset(tmp_path_factory):
    """``render demo:2 OUT`` with ``DEMO_RENDER_ARGS``, rendered once for the session: 4 kept
    pairs of 64² with every modality. Read it, never change it (copy it first)."""
    out = tmp_path_factory.mktemp("demo") / "out"
    r = invoke("render", "demo:2", out, *DEMO_RENDER_ARGS)
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture(scope="session")
def demo_dataset_v1(tmp_path_factory):
    """``demo_dataset`` rendered with ``--format-version 1`` (every array as a file). Read it,
    never change it (copy it first)."""
    out = tmp_path_factory.mktemp("demo-v1") / "out"
    r = invoke("render", "demo:2", out, *DEMO_RENDER_ARGS, "--format-version", "1")
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture(scope="session")
def demo_dataset_shards(tmp_path_factory):
    """``demo_dataset`` rendered with ``--output.layout shards`` (the same pairs, packed in tar
    shards). Read it, never change it (copy it first)."""
    out = tmp_path_factory.mktemp("demo-shards") / "out"
    r = invoke("render", "demo:2", out, *DEMO_RENDER_ARGS, "--output.layout", "shards")
    assert r.exit_code == 0, r.output
    return out
