"""Service settings: flags beat DMPC_* environment variables beat defaults; bad values fail at start.

    .venv/bin/python -m pytest tests/test_settings.py
"""

import pytest

from services.agent.config import AgentConfig
from services.common.settings import SettingsError, parse_settings, zenoh_config
from services.metrics.config import MetricsConfig
from services.simulator.config import SimulatorConfig


def test_flags_beat_environment_beat_defaults(monkeypatch):
    monkeypatch.setenv("DMPC_AGENTS", "4")
    monkeypatch.setenv("DMPC_AGENT_ID", "1")
    monkeypatch.setenv("DMPC_CONNECT", "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447")
    monkeypatch.setenv("DMPC_HORIZON", "25")
    config = parse_settings(AgentConfig, ["--horizon", "22", "--no-multicast-scouting"], "dmpc agent")
    assert (config.agents, config.agent_id, config.horizon) == (4, 1, 22)
    assert config.connect == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]
    assert config.no_multicast_scouting and config.codec == "none" and config.swarm == "default"
    zenoh_config(config)  # a valid Zenoh configuration


@pytest.mark.parametrize("argv", [
    ["--agents", "3", "--agent-id", "3"],  # index outside the formation
    ["--agents", "1", "--agent-id", "0"],
    ["--agents", "3", "--agent-id", "0", "--swarm", "a/b"],  # would escape the key prefix
    ["--agents", "3", "--agent-id", "0", "--mode", "bogus"],
    ["--agents", "3", "--agent-id", "0", "--unknown-flag"],
    ["--agent-id", "0"],  # --agents is required
])
def test_bad_agent_settings_fail_with_one_line(argv):
    with pytest.raises(SettingsError):
        parse_settings(AgentConfig, argv, "dmpc agent")


def test_simulator_and_metrics_settings():
    sim = parse_settings(SimulatorConfig, ["--agents", "4", "--timing", "realtime", "--duration-s", "5"], "s")
    assert sim.timing == "realtime" and sim.iterations == 3 and sim.metrics_port == 0
    with pytest.raises(SettingsError):
        parse_settings(SimulatorConfig, ["--agents", "4", "--duration-s", "0"], "s")
    metrics = parse_settings(MetricsConfig, ["--out", "runs/x", "--flat"], "m")
    assert metrics.flat and str(metrics.out) == "runs/x"
