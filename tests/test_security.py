"""The secured bus for real: a `dmpc router` with the credentials of `dmpc secure init`, TLS on loopback.

    .venv/bin/python -m pytest tests/test_security.py -q

Each client is a real Zenoh session with one service's config file (clients/<service>.json5). A put that
the access-control policy drops is checked by a subscriber that must see nothing within a bounded wait,
beside a control put that must arrive, so a test cannot pass because nothing works at all.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from commands.secure import init
from schemas import keys
from services.common.settings import load_zenoh_config

REPO = Path(__file__).resolve().parent.parent
SWARM = "sec"
WAIT_S = 1.5  # bounded wait for a message that must not arrive


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def bus(tmp_path_factory):
    """Yields (credentials folder, endpoint, router log path) of a running secured router."""
    out = tmp_path_factory.mktemp("secure") / "swarm"
    port = _free_port()
    endpoint = f"tls/localhost:{port}"
    init(SWARM, 3, out, [endpoint], days=2)
    log_path = out.parent / "router.log"
    with open(log_path, "w") as log:
        router = subprocess.Popen([sys.executable, "-m", "commands.cli", "router", "--zenoh-config",
                                   str(out / "router.json5"), "--listen", f"tls/127.0.0.1:{port}"],
                                  cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                                  env={**os.environ, "RUST_LOG": "warn,zenoh_transport::unicast::establishment=debug"})
        try:
            deadline = time.monotonic() + 30
            while "router listening" not in log_path.read_text():
                assert router.poll() is None and time.monotonic() < deadline, log_path.read_text()
                time.sleep(0.1)
            yield out, endpoint, log_path
        finally:
            router.terminate()
            router.wait(timeout=10)


def _config(bus, service: str, **changes) -> zenoh.Config:
    out, endpoint, _ = bus
    conf = load_zenoh_config(out / "clients" / f"{service}.json5")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    for key, value in changes.items():
        conf.insert_json5(key.replace("__", "/"), json.dumps(value))
    return conf


def _session(bus, service: str, **changes) -> zenoh.Session:
    return zenoh.open(_config(bus, service, **changes))


class Inbox:
    """A subscriber that collects what arrives on a key expression."""

    def __init__(self, session: zenoh.Session, key: str):
        self.got: list[tuple[str, bytes]] = []
        self.event = threading.Event()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        self.got.append((str(sample.key_expr), sample.payload.to_bytes()))
        self.event.set()

    def wait_for(self, payload: bytes, timeout_s: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(p == payload for _, p in self.got):
                return True
            self.event.wait(0.05)
            self.event.clear()
        return False


def _put_until_seen(publisher: zenoh.Session, key: str, inbox: Inbox, payload: bytes) -> bool:
    # Subscriptions propagate through the router asynchronously: repeat the control put for a while.
    for _ in range(40):
        publisher.put(key, payload)
        if inbox.wait_for(payload, 0.1):
            return True
    return False


def test_each_service_connects_with_its_own_credentials(bus):
    for service in ("agent-0", "simulator", "metrics", "codec-server"):
        with _session(bus, service) as session:
            assert str(session.zid())


def test_no_certificate_or_a_wrong_password_cannot_connect(bus):
    _, endpoint, log_path = bus
    no_cert = _config(bus, "agent-0")
    no_cert.insert_json5("transport/link/tls/enable_mtls", "false")
    with pytest.raises(zenoh.ZError):
        zenoh.open(no_cert)
    plain = zenoh.Config()
    plain.insert_json5("mode", '"client"')
    plain.insert_json5("connect/endpoints", json.dumps([endpoint.replace("tls/", "tcp/")]))
    with pytest.raises(zenoh.ZError):
        zenoh.open(plain)
    with pytest.raises(zenoh.ZError):
        zenoh.open(_config(bus, "agent-0", transport__auth__usrpwd__password="not-the-password"))
    time.sleep(0.5)
    log = log_path.read_text()
    assert "peer sent no certificates" in log or "CertificateRequired" in log, log[-2000:]
    assert "Invalid password" in log, log[-2000:]


def test_a_certificate_with_another_services_password_gets_no_rights(bus):
    # Zenoh checks the certificate and the password separately; the policy's subject needs both to name one
    # service, so agent-0's certificate with the simulator's password matches no subject: default deny.
    passwords = dict(line.split(":", 1) for line in (bus[0] / "users.txt").read_text().split())
    mixed = _config(bus, "agent-0", transport__auth__usrpwd__user="simulator",
                    transport__auth__usrpwd__password=passwords["simulator"])
    with zenoh.open(mixed) as impostor, _session(bus, "agent-0") as agent0, _session(bus, "simulator") as sim:
        states = Inbox(agent0, keys.state_key(SWARM))
        assert _put_until_seen(sim, keys.state_key(SWARM), states, b"state")
        impostor.put(keys.state_key(SWARM), b"forged state")
        time.sleep(WAIT_S)
        assert b"forged state" not in {p for _, p in states.got}


def test_an_agent_cannot_speak_for_another_or_for_the_simulator(bus):
    with _session(bus, "agent-0") as agent0, _session(bus, "agent-1") as agent1, _session(bus, "simulator") as sim:
        plans = Inbox(agent0, keys.plan_key(SWARM))
        states = Inbox(agent0, keys.state_key(SWARM))
        inputs = Inbox(sim, keys.input_key(SWARM))
        # Controls: what agent-1 and the simulator may say arrives.
        assert _put_until_seen(agent1, keys.plan_key(SWARM, 1), plans, b"own plan")
        assert _put_until_seen(agent1, keys.input_key(SWARM, 1), inputs, b"own input")
        assert _put_until_seen(sim, keys.state_key(SWARM), states, b"state")
        # agent-1 speaking as agent-2 and as the simulator: dropped at the router.
        agent1.put(keys.plan_key(SWARM, 2), b"forged plan")
        agent1.put(keys.input_key(SWARM, 2), b"forged input")
        agent1.put(keys.state_key(SWARM), b"forged state")
        agent1.put(keys.run_key(SWARM), b"forged run")
        agent1.put(keys.plan_key(SWARM, 1), b"after")  # ordered after the forgeries on one session
        assert plans.wait_for(b"after")
        time.sleep(WAIT_S)
        seen = {p for _, p in plans.got + states.got + inputs.got}
        assert not seen & {b"forged plan", b"forged input", b"forged state", b"forged run"}, seen


def test_only_the_codec_server_answers_codec_queries(bus):
    with _session(bus, "agent-0") as agent0, _session(bus, "agent-1") as agent1, \
            _session(bus, "codec-server") as server:
        def answer(who: bytes):
            return lambda query: query.reply(keys.codec_key(SWARM, "shred"), who)

        fake = agent1.declare_queryable(keys.codec_key(SWARM), answer(b"from agent-1"))
        real = server.declare_queryable(keys.codec_key(SWARM), answer(b"from the codec server"))
        replies: set[bytes] = set()
        deadline = time.monotonic() + 10
        while b"from the codec server" not in replies and time.monotonic() < deadline:
            replies |= {r.ok.payload.to_bytes() for r in agent0.get(keys.codec_key(SWARM, "shred"), timeout=1.0)
                        if r.ok is not None}
        for _ in range(3):
            replies |= {r.ok.payload.to_bytes() for r in agent0.get(keys.codec_key(SWARM, "shred"), timeout=1.0)
                        if r.ok is not None}
        fake.undeclare()
        real.undeclare()
        assert replies == {b"from the codec server"}


def test_metrics_may_listen_but_not_speak(bus):
    with _session(bus, "metrics") as metrics, _session(bus, "agent-0") as agent0, _session(bus, "agent-1") as agent1:
        stats = Inbox(metrics, keys.stats_key(SWARM))
        runs = Inbox(agent0, keys.run_key(SWARM))
        plans = Inbox(agent1, keys.plan_key(SWARM))
        assert _put_until_seen(agent0, keys.stats_key(SWARM, 0), stats, b"stats")
        assert _put_until_seen(agent0, keys.plan_key(SWARM, 0), plans, b"control")
        metrics.put(keys.run_key(SWARM), b"forged run")
        metrics.put(keys.plan_key(SWARM, 0), b"forged plan")
        time.sleep(WAIT_S)
        assert not runs.got and b"forged plan" not in {p for _, p in plans.got}


def test_a_secured_sync_swarm_gives_the_unsecured_trajectory(tmp_path):
    from commands.swarm import Swarm, SwarmOptions
    from services.common.runs import read_run

    creds = tmp_path / "creds"
    init("securelab", 2, creds, ["tls/localhost:7447"], days=1)
    runs = {}
    for name, secure in (("plain", None), ("secured", creds)):
        opts = SwarmOptions(agents=2, duration_s=3.0, mode="sync", seed=3, out=tmp_path / name, metrics=False,
                            secure=secure)
        with Swarm(opts) as swarm:
            summary = swarm.wait(timeout_s=240)
        assert summary["reason"] == "finished" and summary["steps"] == 12, summary
        runs[name] = read_run(tmp_path / name)[1]
    assert swarm.endpoint.startswith("tls/") and swarm.options.swarm == "securelab"
    for column in ("x", "y", "theta", "v", "omega"):
        assert abs(runs["plain"][column] - runs["secured"][column]).max() <= 1e-9, column
    router_log = (tmp_path / "secured" / "logs" / "router.log").read_text()
    assert "router listening on tls/127.0.0.1" in router_log


def test_secure_init_grants_the_ros2_identities_the_ros_domain_it_is_given_and_no_other(tmp_path):
    from schemas.policy import access_control

    init("lab", 2, tmp_path / "d7", ["tls/localhost:7447"], days=1, ros_domain=7)
    assert json.loads((tmp_path / "d7" / "swarm.json").read_text())["ros_domain"] == 7
    policy = access_control("lab", 2, ros_domain=7)
    by_subject = {p["subjects"][0]: set(p["rules"]) for p in policy["policies"]}
    exprs = {name: {e for r in policy["rules"] if r["id"] in ids for e in r["key_exprs"]} for name, ids in by_subject.items()}
    for name in ("simulator", "ros2-bridge", "ros2-client"):
        ros = {e for e in exprs[name] if not e.startswith("dmpc/")}
        assert ros and all(e.startswith(("7/", "@ros2_lv/7/")) for e in ros), (name, ros)
    client_ingress = {e for r in policy["rules"] if r["id"] in by_subject["ros2-client"] and r["flows"] == ["ingress"]
                      for e in r["key_exprs"]}
    assert client_ingress and not any(e.startswith("dmpc/") for e in client_ingress)  # none of the swarm's keys
    assert all(not e.startswith(("0/", "@ros2_lv/0/")) for e in set().union(*exprs.values()))
    with pytest.raises(ValueError, match="--ros-domain"):
        init("lab", 2, tmp_path / "d999", ["tls/localhost:7447"], days=1, ros_domain=999)
