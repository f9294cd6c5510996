"""`dmpc fleet`'s fleet file and container settings (no Docker engine: the real engine is `make e2e`'s fleet phase)."""

import subprocess
import sys
from pathlib import Path

import pytest

from commands.fleet import Fleet, FleetError
from services.agent.config import AgentConfig
from services.common.settings import parse_settings

EXAMPLE = Path(__file__).resolve().parent.parent / "deploy" / "pi" / "fleet.example.toml"


@pytest.fixture
def example(tmp_path):
    """Returns the example fleet file beside credentials of `dmpc secure init` for its swarm."""
    from commands.secure import init

    init("lab", 4, tmp_path / "secrets", ["tls/192.168.1.10:7447"], days=1)
    path = tmp_path / "fleet.toml"
    path.write_text(EXAMPLE.read_text().replace('secrets = "../../secrets"', 'secrets = "secrets"'))
    return path


def test_example_fleet_gives_each_robot_its_id_and_the_formation_size(example, monkeypatch):
    fleet = Fleet.load(example)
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
        assert settings.connect == ["tls/192.168.1.10:7447"] and settings.no_multicast_scouting
        assert str(settings.zenoh_config) == "/run/dmpc/zenoh.json5"
        assert str(settings.codec_public_key) == "/run/dmpc/codec-signing.pub"
        assert args["healthcheck"]["test"][-1] == str(settings.metrics_port)


def test_each_agent_gets_only_its_own_credentials_readable_by_the_container_user(example):
    import io
    import tarfile

    fleet = Fleet.load(example)
    with tarfile.open(fileobj=io.BytesIO(fleet.secrets_archive(fleet.agents[2]))) as tar:
        members = {m.name: m for m in tar.getmembers()}
        assert set(members) == {"dmpc", "dmpc/zenoh.json5", "dmpc/codec-signing.pub"}
        assert all(m.uid == 10001 and not m.mode & 0o077 for m in members.values())
        config = tar.extractfile("dmpc/zenoh.json5").read()
    assert config == (example.parent / "secrets" / "clients" / "agent-2.json5").read_bytes()


def test_secrets_of_another_swarm_are_refused(example):
    text = example.read_text().replace('swarm = "lab"', 'swarm = "other"')
    example.write_text(text)
    with pytest.raises(FleetError, match="secrets are for swarm 'lab'"):
        Fleet.load(example)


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
    proc = subprocess.run([sys.executable, "-m", "commands.cli", "fleet", "status", str(tmp_path / "none.toml")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "none.toml" in proc.stderr


@pytest.mark.parametrize("api, refused", [("1.40", True), ("1.24", True), ("1.41", False), ("1.45", False), ("1.100", False)])
def test_an_engine_older_than_the_minimum_is_refused_before_anything_starts(api, refused):
    from commands.fleet import FleetError, check_engine

    if refused:
        with pytest.raises(FleetError, match=r"API 1\.41 \(Docker Engine 20\.10\) or later"):
            check_engine("ssh://pi@robot0", api)
    else:
        check_engine("ssh://pi@robot0", api)


def test_fleet_and_engine_script_and_readme_name_one_minimum():
    import re
    from pathlib import Path

    from commands.fleet import MIN_ENGINE_API

    root = Path(__file__).resolve().parents[1]
    script = (root / "deploy" / "offline" / "engine.sh").read_text()
    assert re.search(r"^MIN_ENGINE_API=(\S+)$", script, re.M).group(1) == MIN_ENGINE_API
    compose = re.search(r"^MIN_COMPOSE=(\S+)$", script, re.M).group(1)
    readme = (root / "README.md").read_text()
    assert f"API {MIN_ENGINE_API}" in readme and f"Compose {compose}" in readme
