"""Shared fixtures; one checks that no test leaves global state changed (environment, numpy RNG)."""

import os

import numpy as np
import pytest

from services.common.environment import configure_core

configure_core()  # the core reads no environment: the kernel cache and DMPC_JIT of this test process


@pytest.fixture(autouse=True)
def global_state_unchanged():
    env = {k: v for k, v in os.environ.items() if k != "PYTEST_CURRENT_TEST"}
    rng = np.random.get_state()[1].copy()
    yield
    after = {k: v for k, v in os.environ.items() if k != "PYTEST_CURRENT_TEST"}
    assert after == env, "a test changed os.environ"
    assert np.array_equal(np.random.get_state()[1], rng), "a test used the global numpy RNG"


@pytest.fixture
def session():
    """A Zenoh peer session on loopback (no scouting), for the tests of the node base and the services on it."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    with zenoh.open(conf) as s:
        yield s


def pytest_configure(config):
    # Here, not in pyproject.toml: `soak` tests skip themselves unless selected (`-m soak`), so `make test`'s -m
    # expression needs no change.
    config.addinivalue_line("markers", "soak: a soak of real processes through faults (pytest -m soak; root, minutes)")
