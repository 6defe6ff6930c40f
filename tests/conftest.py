import os

# Hermetic tests: no persistent compilation cache (in this process and in every command a test
# starts) unless the runner asks for one; tests/test_compile_cache.py names its own folders.
os.environ.setdefault("JAXMOBMAN_COMPILE_CACHE", "off")
# One JAX device in every command and notebook a test starts, unless the runner or the test asks
# for more: with one device per core (the commands' default) each program is compiled once per
# device, and the suite, which keeps every core busy compiling, would pay for each twice. The
# tests of several devices name their count (tests/test_fast_path.py, tests/test_tuning_study.py).
os.environ.setdefault("JAXMOBMAN_HOST_DEVICES", "1")

import jax
import numpy as np
import pytest

jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def key():
    return jax.random.key(1234)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


#: The per-case timeout of the slow group (the default, 300 s, is in pyproject.toml): a slow case
#: runs a study end to end or compiles MJX's forward-mode gradients, minutes on two loaded cores.
SLOW_TIMEOUT_S = 1200


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("slow") and not item.get_closest_marker("timeout"):
            item.add_marker(pytest.mark.timeout(SLOW_TIMEOUT_S))
