"""Today's closed loops against the runs recorded before the one-algorithm refactor (tests/reference_runs.py).

    .venv/bin/python -m pytest tests/test_reference_runs.py -q
"""

from pathlib import Path

import numpy as np
import pytest

from tests.reference_runs import CASES, fingerprint, run_case

RECORD = Path(__file__).parent / "data" / "reference_runs.npz"


@pytest.fixture(scope="module")
def recorded():
    with np.load(RECORD) as data:
        return {k: data[k] for k in data.files}


@pytest.mark.parametrize("engine", ["simulate", "simulate_batch"])
@pytest.mark.parametrize("case", list(CASES))
def test_runs_equal_the_recorded_ones(recorded, case, engine):
    got = run_case(case, engine)
    same_machine = str(recorded["fingerprint"]) == fingerprint()
    for key, value in got.items():
        want = recorded[key]
        assert value.shape == want.shape, key
        if same_machine and (engine == "simulate" or CASES[case][3] == "none"):
            # Bit for bit where the recording was made. (The batch engine decodes lossy codecs in one
            # call, which may round in the last bit: it is held to the tolerance, as tests/test_batch.py does.)
            assert np.array_equal(value.view(np.int64) if value.dtype == float else value,
                                  want.view(np.int64) if want.dtype == float else want), key
        else:
            np.testing.assert_allclose(value, want, rtol=1e-7, atol=1e-9, err_msg=key)
