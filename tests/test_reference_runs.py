"""Today's closed loops against the runs recorded before the one-algorithm refactor (tests/reference_runs.py).

    .venv/bin/python -m pytest tests/test_reference_runs.py -q
"""

from pathlib import Path

import numpy as np
import pytest

from tests.reference_runs import CASES, blas_core, fingerprint, machine_key, recording_for, run_case

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def recorded():
    path = recording_for(machine_key(), fingerprint(), sorted(DATA.glob("reference_runs*.npz")))
    if path is None:
        pytest.skip(f"no reference recording for a machine like this one ({machine_key()}): bit for bit holds only "
                    "where recorded (tests/reference_runs.py says why and how to record one)")
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


@pytest.mark.parametrize("engine", ["simulate", "simulate_batch"])
@pytest.mark.parametrize("case", list(CASES))
def test_runs_equal_the_recorded_ones(recorded, case, engine):
    got = run_case(case, engine)
    for key, value in got.items():
        want = recorded[key]
        assert value.shape == want.shape, key
        if engine == "simulate" or CASES[case][3] == "none":
            # Bit for bit. (The batch engine decodes lossy codecs in one call, which may round in the last bit:
            # it is held to the tolerance, as tests/test_batch.py does.)
            assert np.array_equal(value.view(np.int64) if value.dtype == float else value,
                                  want.view(np.int64) if want.dtype == float else want), key
        else:
            np.testing.assert_allclose(value, want, rtol=1e-7, atol=1e-9, err_msg=key)


def test_a_recording_is_chosen_by_this_machines_key_only(tmp_path):
    for name, key in (("a", "cpu A|x86_64|numpy 2|openblas|openblas core Zen"), ("b", "cpu A|x86_64|numpy 2|openblas"),
                      ("c", "cpu B|x86_64|numpy 2|openblas|openblas core SkylakeX")):
        np.savez(tmp_path / f"reference_runs-{name}.npz", fingerprint=np.array(key))
    files = sorted(tmp_path.glob("*.npz"))
    assert recording_for("cpu B|x86_64|numpy 2|openblas|openblas core SkylakeX", "cpu B|x86_64|numpy 2|openblas",
                         files).name == "reference_runs-c.npz"
    assert recording_for("cpu A|x86_64|numpy 2|openblas|openblas core Haswell", "cpu A|x86_64|numpy 2|openblas",
                         files).name == "reference_runs-b.npz"  # the legacy recording, by its plain fingerprint
    assert recording_for("cpu C|x86_64|numpy 2|openblas|openblas core Zen", "cpu C|x86_64|numpy 2|openblas", files) is None
    assert blas_core() in machine_key()
