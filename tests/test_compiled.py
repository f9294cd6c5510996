"""The compiled-kernel cache: keyed by machine and compiler, usable without a compiler, never half-written."""

import platform

import casadi as ca
import numpy as np
import pytest

from dmpc import compiled
from dmpc.compiled import Compiled
from services.common.environment import configure_core


def _fn(name="k_test"):
    x = ca.SX.sym("x", 3)
    return ca.Function(name, [x], [ca.sumsqr(x) * ca.sin(x[0]), ca.jacobian(ca.sin(x) * x[2], x)])


@pytest.fixture
def cache(tmp_path):
    before = compiled.build_cache()
    compiled.configure(compiled.BuildCache(folder=tmp_path))
    compiled._compiler_id.cache_clear()
    yield tmp_path / "casadi"
    compiled.configure(before)
    compiled._compiler_id.cache_clear()


def _check(kernel):
    x = np.array([0.3, -1.2, 2.0])
    value, jac = kernel(x)
    assert value[0, 0] == pytest.approx(np.sum(x**2) * np.sin(x[0]), rel=1e-14)
    assert np.allclose(jac, np.diag(np.cos(x) * x[2]) + np.outer(np.sin(x), [0, 0, 1]), rtol=1e-14)


def test_the_cached_object_names_the_machine_and_the_compiler(cache):
    kernel = Compiled(_fn())
    assert kernel.native
    _check(kernel)
    (path,) = cache.glob("*.so")
    name, machine, compiler, _ = path.name.rsplit(".", 3)
    assert name.startswith("k_test_") and machine == platform.machine() and len(compiler) == 8
    assert not list(cache.glob("*.tmp")), "a temporary file was left behind"


def test_without_a_compiler_a_precompiled_object_is_loaded(cache):
    Compiled(_fn())
    configure_core({"DMPC_CACHE_DIR": str(cache.parent), "CC": "/nonexistent/cc"})
    kernel = Compiled(_fn())
    assert kernel.native
    _check(kernel)


def test_an_object_of_another_machine_is_never_loaded(cache):
    Compiled(_fn())
    (path,) = cache.glob("*.so")
    path.rename(path.with_name(path.name.replace(f".{platform.machine()}.", ".othermachine.")))
    configure_core({"DMPC_CACHE_DIR": str(cache.parent), "CC": "/nonexistent/cc"})
    kernel = Compiled(_fn())
    assert not kernel.native  # CasADi's virtual machine, same results
    _check(kernel)


def test_another_compiler_compiles_its_own_object(cache, tmp_path):
    Compiled(_fn())
    wrapper = tmp_path / "cc-wrapper"
    wrapper.write_text('#!/bin/sh\n[ "$1" = --version ] && { echo "wrapper 1.0"; exit 0; }\nexec gcc "$@"\n')
    wrapper.chmod(0o755)
    compiled.configure(compiled.BuildCache(folder=cache.parent, cc=str(wrapper)))
    _check(Compiled(_fn()))
    assert len({p.name.rsplit(".", 3)[2] for p in cache.glob("*.so")}) == 2


def test_dmpc_jit_0_runs_the_virtual_machine(cache):
    configure_core({"DMPC_CACHE_DIR": str(cache.parent), "DMPC_JIT": "0"})
    kernel = Compiled(_fn())
    assert not kernel.native and not list(cache.glob("*.so"))
    _check(kernel)


_CONCURRENT = """
import sys, numpy as np, casadi as ca
from dmpc.compiled import Compiled
from services.common.environment import configure_core
configure_core()
x = ca.SX.sym("x", 3)
k = Compiled(ca.Function("k_race", [x], [ca.sumsqr(x) * ca.sin(x[0]), ca.jacobian(ca.sin(x) * x[2], x)]))
print(k.native, float(k(np.array([0.3, -1.2, 2.0]))[0][0, 0]))
"""


def test_concurrent_builders_share_one_cache_without_loading_a_half_written_object(cache):
    import os
    import subprocess
    import sys

    env = {**os.environ, "DMPC_CACHE_DIR": str(cache.parent)}
    procs = [subprocess.Popen([sys.executable, "-c", _CONCURRENT], env=env, stdout=subprocess.PIPE, text=True)
             for _ in range(4)]
    outs = [p.communicate(timeout=120)[0].split() for p in procs]
    assert all(p.returncode == 0 for p in procs)
    expected = float(np.sum(np.array([0.3, -1.2, 2.0]) ** 2) * np.sin(0.3))
    assert all(o[0] == "True" and float(o[1]) == pytest.approx(expected, rel=1e-14) for o in outs), outs
    assert len(list(cache.glob("k_race_*.so"))) == 1 and not list(cache.glob("*.tmp"))
