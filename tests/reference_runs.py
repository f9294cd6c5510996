"""Closed-loop runs recorded before a refactor: the safety net it is checked against (first issue 12's one-algorithm
refactor; recorded again on 2026-12-18 for issue 25's structured derivatives, which round differently).

    .venv/bin/python -m tests.reference_runs --write tests/data/reference_runs-KEY.npz   # record (today's code)
    .venv/bin/python -m pytest tests/test_reference_runs.py -q                      # compare

Each case runs `simulate` and `simulate_batch`; both must give the recorded poses, inputs and value
function bit for bit on a machine like the one that recorded them (CPU, numpy, BLAS and the kernel OpenBLAS
picks for this CPU: `machine_key`). Elsewhere nothing is compared: measured on 2026-12-18, an Intel Xeon whose
OpenBLAS runs its SkylakeX (AVX-512) kernels against the recording of an AMD EPYC (Zen kernels) starts with
last-bit differences in the Newton systems' factorisations, which the closed loop amplifies up to 1e-3 (none-n4)
and 1 m (dct10-n3, a lossy codec). So each kind of machine has its own recording, tests/data/reference_runs*.npz:

    .venv/bin/python -m tests.reference_runs --write tests/data/reference_runs-$(.venv/bin/python -m \
        tests.reference_runs --key).npz

The structured own-block derivatives (issue 25) changed the last bits of every gradient and Hessian, so every
recording was made again; the AMD EPYC recording (reference_runs.npz, Zen kernels) could not be, and is gone: such a
machine now skips until someone records there.
"""

from __future__ import annotations

import argparse
import platform
from pathlib import Path

import numpy as np

from dmpc.agent import SolverConfig
from dmpc.batch import simulate_batch
from dmpc.channel import parse_channel
from dmpc.closed_loop import simulate
from dmpc.codec import make_codec
from dmpc.scenarios import test_scenario
from services.common.environment import configure_core

MEDIUM = "medium:rate=1e6,overhead=4e-4,loss=0.05"
# name: (agents, seeds, seconds, codec, channel, plant, solver settings)
CASES = {
    "none-n2": (2, (0, 1), 15.0, "none", None, "kinematic", {}),
    "none-n4": (4, (0,), 10.0, "none", None, "kinematic", {}),
    "dct10-n3": (3, (2,), 10.0, "dct10", None, "kinematic", {}),
    "dct10-consistent-n3": (3, (3,), 10.0, "dct10", None, "kinematic", {"policy": "consistent"}),
    "shred-n3": (3, (0,), 8.0, "shred", None, "kinematic", {"policy": "consistent"}),
    "medium-n4": (4, (1,), 8.0, "dct10", MEDIUM, "kinematic", {}),
    "gradient-plain-n2": (2, (4,), 6.0, "none", None, "kinematic", {"direction": "gradient", "combination": "plain"}),
    "safeguarded-shift-n3": (3, (5,), 6.0, "none", None, "kinematic",
                             {"combination": "safeguarded", "shift_floor": 1e-6, "shift_margin": 0.5}),
    "dynamic-n2": (2, (6,), 10.0, "none", None, "dynamic", {"iterations_per_step": 5}),
}
FIELDS = ("poses", "inputs", "values")


def fingerprint() -> str:
    """Returns what decides the rounding of a run here: CPU model, machine, numpy and its BLAS."""
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor()) if Path("/proc/cpuinfo").exists() else ""
    blas = np.show_config(mode="dicts").get("Build Dependencies", {}).get("blas", {})
    return f"{cpu}|{platform.machine()}|numpy {np.__version__}|{blas.get('name')} {blas.get('version')}"


def blas_core() -> str:
    """Returns the kernel family OpenBLAS chose for this CPU at run time (e.g. Haswell, SkylakeX, Zen), else ''."""
    import ctypes

    for lib in sorted((Path(np.__file__).parent.parent / "numpy.libs").glob("*openblas*")):
        for name in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename", "openblas_get_corename"):
            fn = getattr(ctypes.CDLL(str(lib)), name, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                return fn().decode()
    return ""


def machine_key() -> str:
    """Returns the fingerprint with OpenBLAS's kernel family: one CPU model name can run different kernels."""
    return f"{fingerprint()}|openblas core {blas_core()}"


def recording_for(key: str, legacy: str, files: list[Path]) -> Path | None:
    """Returns the recording made on a machine like this one: its stored key equals `key`, or (the first recording,
    made before keys named the BLAS kernel) the plain fingerprint `legacy`; None when there is none."""
    for path in files:
        with np.load(path) as data:
            if str(data["fingerprint"]) in (key, legacy):
                return path
    return None


def run_case(name: str, engine: str) -> dict[str, np.ndarray]:
    """Returns {seed-field: array} of case `name` run by `simulate` or `simulate_batch`."""
    agents, seeds, seconds, codec_name, channel, plant, settings = CASES[name]
    codec, solver = make_codec(codec_name), SolverConfig(**settings)
    scenarios = [test_scenario(agents, seed) for seed in seeds]
    channels = [parse_channel(channel, seed=seed) for seed in seeds] if channel else None
    if engine == "simulate":
        runs = [simulate(sc, 20, seconds, solver, codec, channels[k] if channels else None, plant=plant)
                for k, sc in enumerate(scenarios)]
    else:
        runs = simulate_batch(scenarios, 20, seconds, solver, codec, channels, plant=plant)
    out = {}
    for seed, run in zip(seeds, runs, strict=True):
        for field in FIELDS:
            out[f"{name}/{seed}/{field}"] = getattr(run, field)
        out[f"{name}/{seed}/in_time"] = run.outcomes.in_time
    return out


def main() -> None:
    ap = argparse.ArgumentParser(allow_abbrev=False, description=__doc__.splitlines()[0])
    ap.add_argument("--write", type=Path, help="npz file to write the simulate runs to")
    ap.add_argument("--key", action="store_true", help="print a short name of this machine's key, for the file name")
    args = ap.parse_args()
    if args.key:
        import hashlib

        print(f"{blas_core().lower() or 'blas'}-{hashlib.sha256(machine_key().encode()).hexdigest()[:8]}")
        return
    if args.write is None:
        ap.error("--write or --key")
    arrays = {}
    for name in CASES:
        arrays.update(run_case(name, "simulate"))
        print(name, flush=True)
    np.savez_compressed(args.write, fingerprint=np.array(machine_key()), **arrays)


if __name__ == "__main__":
    configure_core()
    main()
