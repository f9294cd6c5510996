import json
import subprocess
import sys

import numpy as np
import pytest

from services.runs import TRAJECTORY_HEADER, read_run


def dmpc(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True, timeout=timeout)


def test_simulate_output_files_round_trip(tmp_path):
    out = tmp_path / "run"
    proc = dmpc("simulate", "--agents", "3", "--duration", "5", "--seed", "2", "--out", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout.strip().splitlines()[-1])
    summary, cols = read_run(out)
    assert printed == summary
    for key in ["agents", "horizon", "iterations", "codec", "steps", "final_cost", "final_y_error",
                "info_received", "plan_bytes", "wall_seconds", "scenario"]:
        assert key in summary
    assert summary["agents"] == 3 and summary["steps"] == 20 and summary["info_received"] == 1.0
    assert len(summary["scenario"]["initial"]) == 3 and len(summary["scenario"]["formation"]) == 3
    assert list(cols) == TRAJECTORY_HEADER
    assert len(cols["step"]) == 20 * 3
    assert np.array_equal(np.unique(cols["agent"]), [0, 1, 2])
    # first row is the scenario's initial pose of robot 0, last value is the final cost
    assert np.allclose([cols["x"][0], cols["y"][0], cols["theta"][0]], summary["scenario"]["initial"][0])
    assert cols["value"][-1] == pytest.approx(summary["final_cost"], rel=1e-15)


def test_plot_draws_a_png(tmp_path):
    out = tmp_path / "run"
    assert dmpc("simulate", "--duration", "3", "--out", str(out), "--quiet").returncode == 0
    proc = dmpc("plot", str(out))
    assert proc.returncode == 0, proc.stderr
    png = out / "run.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


@pytest.mark.parametrize("args,needle", [
    (["--agents", "1"], "--agents"),
    (["--agents", "two"], "--agents"),
    (["--horizon", "0"], "--horizon"),
    (["--codec", "nope"], "unknown codec"),
    (["--channel", "medium:rate=fast"], "--channel"),
    (["--channel", "carrier-pigeon"], "--channel"),
])
def test_bad_input_is_one_line_and_exit_code_2(args, needle):
    proc = dmpc("simulate", *args)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and needle in lines[0]


# The runtime image has no torch: every command it runs must import and parse its settings without it.
# (`dmpc codec-server` once crashed there because its settings module imported the torch models.)
NO_TORCH = "import sys; sys.modules['torch'] = None; from services.cli import main; sys.exit(main(sys.argv[1:]))"


@pytest.mark.parametrize("command", ["agent", "simulator", "metrics", "codec-server", "codecs"])
def test_runtime_commands_work_without_torch(command):
    proc = subprocess.run([sys.executable, "-c", NO_TORCH, command, "--help"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "torch" not in proc.stderr


def test_the_torch_blocker_is_effective():
    proc = subprocess.run([sys.executable, "-c", NO_TORCH, "train", "build", "--quick", "--out", "/nonexistent/x"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "torch" in proc.stderr
