import zlib

import numpy as np
import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no start-up or module-load lines
wp.init()

_DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])


@pytest.fixture(params=_DEVICES)
def device(request):
    """Every Warp test runs on ``cpu``, and on ``cuda:0`` where a GPU is present."""
    return request.param


@pytest.fixture
def rng(request):
    """A generator seeded from the test function's name (not its parameters), so each test draws
    its own reproducible inputs, the same on every device."""
    return np.random.default_rng(zlib.crc32(request.node.originalname.encode()))
