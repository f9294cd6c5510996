"""Native versions of CasADi functions, called through ctypes with preallocated buffers.

CasADi's virtual machine evaluates the own-block Hessian (H = 25) in about 200 us, and a call
from Python costs 10-30 us per argument in conversions alone. The same function generated as C,
compiled with gcc -O1 and called through its C API on fixed numpy buffers costs about 90 us in
all (measured here; BENCHMARKS.md has the current numbers). Code generation is deterministic, so
the shared object is cached in the caller's build cache (`configure(BuildCache(...))`; the services
pass $DMPC_CACHE_DIR, $DMPC_JIT and $CC in, services.common.environment.configure_core; default ~/.cache/dmpc) as

    <function>_<hash of C source, CasADi version, flags>.<machine>.<hash of `cc --version`>.so

The machine and the compiler are in the name because one cache volume can be shared by hosts of
different architectures (a mixed amd64/arm64 swarm) and compilers. Without a C compiler a kernel
compiled for this machine by any compiler is loaded (the runtime image ships them precompiled for
its default sizes and has no gcc); with none, or with native=False, CasADi's virtual machine runs
behind the same interface. Writes are atomic (a temporary file renamed into place), so concurrent
builders never load a half-written object. This is a build cache, the one place the core touches
files, and only the folder its caller names.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

_real_p = ctypes.POINTER(ctypes.c_double)
_int = ctypes.c_longlong  # casadi_int is long long in the generated code


@dataclass(frozen=True)
class BuildCache:
    """Where compiled kernels are kept (`folder`/casadi), whether to compile them (`native`), and with which C compiler."""

    folder: Path = Path.home() / ".cache" / "dmpc"
    native: bool = True
    cc: str = "gcc"


_build = BuildCache()
_FLAGS = ("-O1", "-fPIC", "-shared")
_log = logging.getLogger(__name__)


def configure(build: BuildCache) -> None:
    """Sets the build cache of every kernel compiled from now on (kernels already loaded stay)."""
    global _build
    _build = build


def build_cache() -> BuildCache:
    return _build


def cache_dir() -> Path:
    return Path(_build.folder) / "casadi"


def jit_enabled() -> bool:
    """Returns False when the caller chose CasADi's virtual machine for every function (BuildCache.native)."""
    return _build.native


@functools.cache
def _compiler_id(cc: str) -> str | None:
    """Returns a short hash of `cc --version`, or None when there is no such compiler."""
    if shutil.which(cc) is None:
        return None
    version = subprocess.run([cc, "--version"], capture_output=True, check=True).stdout
    return hashlib.sha256(version).hexdigest()[:8]


def _shared_object(fn: ca.Function) -> Path | None:
    """Returns the cached shared object of `fn` for this machine, compiling it when a C compiler exists;
    None when there is neither a compiler nor a precompiled object."""
    cc = _build.cc
    compiler = _compiler_id(cc)
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False, "casadi_int": "long long"})
        gen.add(fn)
        gen.generate(f"{tmp}/")
        source = Path(tmp) / f"{fn.name()}.c"
        digest = hashlib.sha256(source.read_bytes() + ca.__version__.encode() + " ".join(_FLAGS).encode()).hexdigest()[:16]
        stem = f"{fn.name()}_{digest}.{platform.machine()}"
        if compiler is None:
            prebuilt = sorted(cache_dir().glob(f"{stem}.*.so"))
            if not prebuilt:
                _log.warning("%s: no C compiler (%s) and no kernel precompiled for %s in %s: CasADi's virtual machine "
                             "evaluates it (about 2x slower)", fn.name(), cc, platform.machine(), cache_dir())
            return prebuilt[0] if prebuilt else None
        target = cache_dir() / f"{stem}.{compiler}.so"
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            partial = target.with_suffix(f".{os.getpid()}.tmp")
            subprocess.run([cc, *_FLAGS, str(source), "-o", str(partial)], check=True)
            partial.replace(target)  # atomic: concurrent builders never load a half-written file
    return target


class Compiled:
    """A CasADi function evaluated on fixed buffers: `f(*arrays) -> tuple of arrays`.

    Inputs are copied into column-major buffers of the function's dense input shapes; the returned
    arrays are the output buffers themselves, overwritten by the next call (copy to keep them).
    """

    def __init__(self, fn: ca.Function, native: bool | None = None):
        self.name = fn.name()
        for i in range(fn.n_in()):
            if not fn.sparsity_in(i).is_dense():
                raise ValueError(f"{self.name}: input {i} must be dense")
        self._ins = [np.zeros(fn.sparsity_in(i).shape, order="F") for i in range(fn.n_in())]
        # Outputs may be sparse (a Hessian with structural zeros): keep the sparsity to densify.
        self._out_sp = [fn.sparsity_out(i) for i in range(fn.n_out())]
        self._outs = [np.zeros(sp.shape, order="F") for sp in self._out_sp]
        self._nnz = [np.zeros(sp.nnz()) for sp in self._out_sp]
        self._fn = fn
        path = _shared_object(fn) if (jit_enabled() if native is None else native) else None
        self.native = path is not None
        if self.native:
            self._load(path)

    def _load(self, path: Path) -> None:
        lib = ctypes.CDLL(str(path))
        self._lib = lib  # keep the library alive
        work = getattr(lib, f"{self.name}_work")
        sizes = [_int() for _ in range(4)]
        work(*[ctypes.byref(s) for s in sizes])
        n_arg, n_res, n_iw, n_w = (s.value for s in sizes)
        self._iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self._w = np.zeros(max(n_w, 1))
        self._arg = (_real_p * max(n_arg, len(self._ins)))()
        self._res = (_real_p * max(n_res, len(self._outs)))()
        for i, buf in enumerate(self._ins):
            self._arg[i] = buf.ctypes.data_as(_real_p)
        for i, buf in enumerate(self._nnz):
            self._res[i] = buf.ctypes.data_as(_real_p)
        self._dense = [sp.is_dense() for sp in self._out_sp]
        for i, dense in enumerate(self._dense):
            if dense:  # write straight into the output array
                self._res[i] = self._outs[i].ctypes.data_as(_real_p)
        self._call = getattr(lib, self.name)
        self._call.restype = ctypes.c_int
        self._call_args = (self._arg, self._res, self._iw.ctypes.data_as(ctypes.POINTER(_int)),
                           self._w.ctypes.data_as(_real_p), ctypes.c_int(0))
        self._rows_cols = [(np.array(sp.row()), np.array(sp.get_col())) for sp in self._out_sp]

    def __call__(self, *args) -> tuple[np.ndarray, ...]:
        for buf, a in zip(self._ins, args, strict=True):
            buf[...] = a if np.ndim(a) == buf.ndim else np.reshape(a, buf.shape, order="F")
        if not self.native:
            res = self._fn.call([ca.DM(b) for b in self._ins])
            for out, r in zip(self._outs, res, strict=True):
                out[...] = np.asarray(ca.densify(r))
            return tuple(self._outs)
        if self._call(*self._call_args):
            raise RuntimeError(f"{self.name}: native evaluation failed")
        for i, dense in enumerate(self._dense):
            if not dense:
                rows, cols = self._rows_cols[i]
                self._outs[i][...] = 0.0
                self._outs[i][rows, cols] = self._nnz[i]
        return tuple(self._outs)
