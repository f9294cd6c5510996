import json
import subprocess
import sys

import numpy as np
import pytest

from services.common.runs import TRAJECTORY_HEADER, read_run


def dmpc(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "commands.cli", *args], capture_output=True, text=True, timeout=timeout)


def test_simulate_output_files_round_trip(tmp_path):
    out = tmp_path / "run"
    proc = dmpc("simulate", "--agents", "3", "--duration-s", "5", "--seed", "2", "--out", str(out), "--quiet")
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
    assert dmpc("simulate", "--duration-s", "3", "--out", str(out), "--quiet").returncode == 0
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
NO_TORCH = "import sys; sys.modules['torch'] = None; from commands.cli import main; sys.exit(main(sys.argv[1:]))"


@pytest.mark.parametrize("command", ["agent", "simulator", "metrics", "codec-server", "codecs"])
def test_runtime_commands_work_without_torch(command):
    proc = subprocess.run([sys.executable, "-c", NO_TORCH, command, "--help"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "torch" not in proc.stderr


def test_the_torch_blocker_is_effective():
    proc = subprocess.run([sys.executable, "-c", NO_TORCH, "train", "build", "--quick", "--out", "/nonexistent/x"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "torch" in proc.stderr


def _undocumented(p, where: str) -> list[str]:
    import argparse

    missing = []
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                missing += _undocumented(sub, f"{where} {name}")
        elif not isinstance(action, argparse._HelpAction | argparse._VersionAction) and not (action.help or "").strip():
            missing.append(f"{where}: {action.option_strings or action.dest}")
    return missing


def test_every_option_has_help_text():
    import importlib

    from commands.cli import parser

    missing = _undocumented(parser(), "dmpc")
    for module in ("services.router.config", "commands.health", "commands.dashboard", "commands.fleet", "commands.secure",
                   "commands.swarm", "tools.reproduce.main"):
        missing += _undocumented(importlib.import_module(module).parser(), module)
    for module, name in (("services.agent.config", "AgentConfig"), ("services.simulator.config", "SimulatorConfig"),
                         ("services.metrics.config", "MetricsConfig"), ("services.codec_server.config", "CodecServerConfig")):
        model = getattr(importlib.import_module(module), name)
        missing += [f"{name}.{field}" for field, info in model.model_fields.items() if not info.description]
    assert missing == []


def test_version_and_one_vocabulary_for_timing_and_seconds():
    proc = dmpc("--version")
    assert proc.returncode == 0 and proc.stdout.startswith("dmpc ")
    from commands.cli import parser
    from commands.swarm import parser as swarm_parser

    flags = {s for a in swarm_parser()._actions for s in a.option_strings}
    assert "--timing" in flags and "--mode" not in flags  # --mode is the Zenoh session mode elsewhere
    assert {"--duration-s", "--sync-timeout-s"} <= flags and "--duration" not in flags
    simulate = parser()._subparsers._group_actions[0].choices["simulate"]
    assert "--duration-s" in {s for a in simulate._actions for s in a.option_strings}
    assert swarm_parser().get_default("duration_s") == simulate.get_default("duration_s") == 200.0


def test_progress_bar_stays_quiet_when_stderr_is_not_a_terminal(tmp_path):
    quiet = dmpc("simulate", "--agents", "2", "--duration-s", "2")
    asked = dmpc("simulate", "--agents", "2", "--duration-s", "2", "--progress")
    assert quiet.returncode == asked.returncode == 0
    assert "\r" not in quiet.stderr and "simulate N=2" not in quiet.stderr
    assert "8/8" in asked.stderr
