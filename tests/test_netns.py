"""The swarm on rate-limited links in network namespaces (tools.netns_swarm); needs root.

    .venv/bin/python -m pytest tests/test_netns.py -q
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from commands.swarm import SwarmOptions
from tools.netns_swarm import Topology, namespaces_with_prefix, rate_bits_per_s, run_one


def _netns_usable() -> bool:
    try:
        return subprocess.run(["ip", "netns", "list"], capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


needs_root = pytest.mark.skipif(os.geteuid() != 0 or not _netns_usable(),
                                reason="needs root and `ip netns`: creates network namespaces and tc qdiscs")


def _root_links() -> str:
    return subprocess.run(["ip", "-o", "link", "show"], capture_output=True, text=True, check=True).stdout


def _tag(name: str) -> str:
    return f"t{os.getpid() % 100000}{name}"


@pytest.fixture(scope="module")
def net():
    topology = Topology(agents=3, tag=_tag("m"))
    with topology:
        yield topology
    assert not namespaces_with_prefix(f"dmpcx-{topology.tag}-")


def _swarm(out: Path, iterations: int, duration_s: float) -> SwarmOptions:
    return SwarmOptions(agents=3, iterations=iterations, duration_s=duration_s, codec="none", mode="realtime",
                        out=out, metrics=False, log_level="warning", start_timeout_s=60.0)


def test_rates_parse_in_bits():
    assert rate_bits_per_s("2mbit") == 2e6
    assert rate_bits_per_s("500kbit") == 5e5
    assert rate_bits_per_s("off") is None
    with pytest.raises(ValueError):
        rate_bits_per_s("2mbps")  # tc's mbps is megabytes per second: refused, not misread


@needs_root
def test_setup_shapes_every_link_and_teardown_leaves_nothing():
    topology = Topology(agents=2, tag=_tag("s"))
    with topology:
        topology.shape("1mbit")
        for ns in (topology.agent(0), topology.hub, topology.server):
            shown = subprocess.run(["tc", "-n", ns, "qdisc", "show"], capture_output=True, text=True).stdout
            assert "tbf" in shown and "rate 1Mbit" in shown
        assert set(topology.namespaces) <= set(namespaces_with_prefix(f"dmpcx-{topology.tag}-"))
    assert not namespaces_with_prefix(f"dmpcx-{topology.tag}-")
    assert "dmpcx-" not in _root_links()  # every link lived inside the namespaces


@needs_root
def test_teardown_also_after_a_failure():
    topology = Topology(agents=2, tag=_tag("f"))
    with pytest.raises(RuntimeError), topology:
        topology.shape("1mbit")
        raise RuntimeError("a run that fails")
    assert not namespaces_with_prefix(f"dmpcx-{topology.tag}-")


@needs_root
def test_realtime_swarm_runs_across_the_namespaces(net, tmp_path):
    net.shape("off")
    summary = run_one(net, _swarm(tmp_path / "run", iterations=3, duration_s=2.0))
    assert len(summary["info_received_per_agent"]) == 3
    assert summary["info_received"] > 0
    assert summary["link"]["tx_bytes"] > 0  # the plans went over the router's veth, not loopback


@needs_root
def test_tight_rate_lowers_info_received_for_full_plans(net, tmp_path):
    received = {}
    for rate in ("20mbit", "300kbit"):
        net.shape(rate)
        received[rate] = run_one(net, _swarm(tmp_path / rate, iterations=27, duration_s=3.0))["info_received"]
    assert received["300kbit"] < received["20mbit"]
