"""`dmpc fleet`'s fleet file and container settings (no Docker engine: the real engine is `make e2e`'s fleet phase)."""

import subprocess
import sys
from pathlib import Path

import pytest

from services.agent.config import AgentConfig
from services.fleet import Fleet, FleetError
from services.settings import parse_settings

EXAMPLE = Path(__file__).resolve().parent.parent / "deploy" / "pi" / "fleet.example.toml"


def test_example_fleet_gives_each_robot_its_id_and_the_formation_size(monkeypatch):
    fleet = Fleet.load(EXAMPLE)
    assert [a.agent_id for a in fleet.agents] == [0, 1, 2, 3]
    for agent in fleet.agents:
        args = fleet.run_arguments(agent)
        assert args["name"] == f"dmpc-lab-agent-{agent.agent_id}"
        assert args["network_mode"] == "host" and args["restart_policy"] == {"Name": "unless-stopped"}
        assert args["log_config"]["Config"] == {"max-size": "10m", "max-file": "3"}
        for key, value in args["environment"].items():
            monkeypatch.setenv(key, value)
        settings = parse_settings(AgentConfig, args["command"][2:], "dmpc agent")  # what the container will run
        assert (settings.agent_id, settings.agents, settings.swarm) == (agent.agent_id, 4, "lab")
        assert settings.connect == ["tcp/192.168.1.10:7447"] and settings.no_multicast_scouting
        assert args["healthcheck"]["test"][-1] == str(settings.metrics_port)


@pytest.mark.parametrize("text,needle", [
    ('router = "tcp/h:7447"\nimage = "i"\n[[agent]]\nhost = "a"\n[[agent]]\nhost = "b"\n', "'swarm'"),
    ('swarm = "lab"\nrouter = "tcp/h:7447"\nimage = "i"\n[[agent]]\nhost = "a"\n', "at least 2"),
    ('swarm = "lab"\nrouter = "r"\nimage = "i"\n[[agent]]\nhost = "a"\n[[agent]]\nhost = "a"\n', "metrics_port"),
    ('swarm = "no/slash"\nrouter = "r"\nimage = "i"\n[[agent]]\nhost = "a"\n[[agent]]\nhost = "b"\n', "no/slash"),
    ('swarm = "lab"\nrouter = "r"\nimage = "i"\n[[agent]]\nhost = "a"\nmetrics_port = "x"\n[[agent]]\nhost = "b"\n', "x"),
    ('swarm = [', "Invalid value"),
])
def test_a_bad_fleet_file_names_what_is_wrong(tmp_path, text, needle):
    path = tmp_path / "fleet.toml"
    path.write_text(text)
    with pytest.raises(FleetError, match=needle.replace("[", r"\[")):
        Fleet.load(path)


def test_two_agents_on_one_host_with_their_own_ports_are_fine(tmp_path):
    path = tmp_path / "fleet.toml"
    path.write_text('swarm = "lab"\nrouter = "r"\nimage = "i"\n[[agent]]\nhost = "unix:///s"\nmetrics_port = 9101\n'
                    '[[agent]]\nhost = "unix:///s"\nmetrics_port = 9102\n')
    fleet = Fleet.load(path)
    assert [fleet.run_arguments(a)["environment"]["DMPC_METRICS_PORT"] for a in fleet.agents] == ["9101", "9102"]


def test_the_command_reports_a_bad_file_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "services.cli", "fleet", "status", str(tmp_path / "none.toml")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "none.toml" in proc.stderr
