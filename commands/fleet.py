"""A fleet of agent hosts (Raspberry Pis) driven through the Docker SDK for Python: load, start, report, stop.

    dmpc fleet deploy deploy/pi/fleet.toml --tar build/dmpc-agent-0.1.0-arm64.tar   # image onto each Pi, agents started
    dmpc fleet status deploy/pi/fleet.toml                                            # one JSON line per agent
    dmpc fleet stop deploy/pi/fleet.toml

The fleet file (TOML, deploy/pi/fleet.example.toml) names the swarm, the router endpoint the agents
connect to, the image and codec, and one [[agent]] table per robot, in agent-id order: its Docker
host (`ssh://pi@robot0` through the system's ssh and its keys, or a local `unix:///var/run/docker.sock`)
and optionally its Prometheus port; `secrets = "DIR"` (credentials of `dmpc secure init`) gives each
agent its own certificate, password and the codec key, copied into its container, never onto the
host's disk. `deploy` loads the image onto every host that lacks it (from
--tar, else streamed from the local engine), replaces the host's container for that agent
(`dmpc-<swarm>-agent-<id>`, host network, restart unless-stopped, logs capped) and waits until every
agent reports healthy. Needs the `docker` package (extra `fleet`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from schemas.keys import check_name

LABEL = "org.dmpc"  # labels: org.dmpc.swarm, org.dmpc.agent, org.dmpc.secured
SECRETS_IN_CONTAINER = "/run/dmpc"  # where an agent's credentials are copied (never a file on the Pi's disk)


class FleetError(Exception):
    """A bad fleet file or a host that cannot be reached: one line for the user."""


@dataclass(frozen=True)
class AgentHost:
    """One robot: its agent id, the Docker host that runs it, its Prometheus port."""

    agent_id: int
    docker_host: str
    metrics_port: int = 9100


@dataclass(frozen=True)
class Fleet:
    """The fleet file: swarm, router, image, codec and the agents in id order."""

    swarm: str
    router: str
    image: str
    agents: list[AgentHost]
    codec: str = "none"
    environment: dict[str, str] = field(default_factory=dict)
    secrets: Path | None = None  # credentials of `dmpc secure init`; each agent gets only its own

    @classmethod
    def load(cls, path: Path) -> Fleet:
        """Returns the fleet of a TOML file; raises FleetError naming the bad entry."""
        try:
            data = tomllib.loads(Path(path).read_text())
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, RecursionError) as err:  # RecursionError: nested too deep
            raise FleetError(f"{path}: {err}") from None
        try:
            agents = [AgentHost(i, str(a["host"]), int(a.get("metrics_port", 9100)))
                      for i, a in enumerate(data.get("agent", []))]
            secrets = Path(path).parent / str(data["secrets"]) if "secrets" in data else None
            fleet = cls(swarm=check_name(str(data["swarm"])), router=str(data["router"]), image=str(data["image"]),
                        codec=str(data.get("codec", "none")), agents=agents,
                        environment={str(k): str(v) for k, v in data.get("environment", {}).items()}, secrets=secrets)
        except KeyError as err:
            raise FleetError(f"{path}: missing {err.args[0]!r}") from None
        except (TypeError, ValueError, AttributeError, OverflowError) as err:  # e.g. environment = [1], metrics_port = inf
            raise FleetError(f"{path}: {err}") from None
        if len(agents) < 2:
            raise FleetError(f"{path}: a formation needs at least 2 [[agent]] tables, found {len(agents)}")
        if secrets is not None:
            meta = secrets / "swarm.json"
            try:
                made_for = json.loads(meta.read_text())
            except (OSError, ValueError, RecursionError) as err:
                raise FleetError(f"{path}: secrets = {data['secrets']!r}: {err}") from None
            if not isinstance(made_for, dict) or not isinstance(made_for.get("agents"), int) or "swarm" not in made_for:
                raise FleetError(f"{path}: secrets = {data['secrets']!r}: {meta.name} is not the one of `dmpc secure init`")
            if made_for["swarm"] != fleet.swarm or made_for["agents"] < len(agents):
                raise FleetError(f"{path}: the secrets are for swarm {made_for['swarm']!r} with {made_for['agents']} "
                                 f"agents, the fleet is {fleet.swarm!r} with {len(agents)}")
        ports = [(a.docker_host, a.metrics_port) for a in agents]
        if len(set(ports)) != len(ports):
            raise FleetError(f"{path}: two agents on one host need different metrics_port values")
        return fleet

    def secrets_archive(self, agent: AgentHost) -> bytes:
        """Returns a tar of this agent's credentials (its Zenoh config, the codec key) for /run/dmpc in its container:
        owned by the containers' user, readable by it alone."""
        import io
        import tarfile

        files = {"zenoh.json5": self.secrets / "clients" / f"agent-{agent.agent_id}.json5",
                 "codec-signing.pub": self.secrets / "codec-signing.pub"}
        buffer = io.BytesIO()
        with tarfile.open(fileobj=buffer, mode="w") as tar:
            folder = tarfile.TarInfo("dmpc")
            folder.type, folder.mode, folder.uid, folder.gid = tarfile.DIRTYPE, 0o700, 10001, 10001
            tar.addfile(folder)
            for name, source in files.items():
                data = source.read_bytes()
                info = tarfile.TarInfo(f"dmpc/{name}")
                info.size, info.mode, info.uid, info.gid = len(data), 0o400, 10001, 10001
                tar.addfile(info, io.BytesIO(data))
        return buffer.getvalue()

    def container_name(self, agent: AgentHost) -> str:
        return f"dmpc-{self.swarm}-agent-{agent.agent_id}"

    def run_arguments(self, agent: AgentHost) -> dict:
        """Returns the keyword arguments of `containers.run` for one agent (what `docker run` would say)."""
        from docker.types import LogConfig

        return {
            "image": self.image,
            "command": ["dmpc", "agent", "--agent-id", str(agent.agent_id), "--agents", str(len(self.agents)),
                        "--codec", self.codec],
            "name": self.container_name(agent),
            "detach": True,
            "network_mode": "host",  # Zenoh and the Prometheus endpoint on the host's own address
            "restart_policy": {"Name": "unless-stopped"},
            "log_config": LogConfig(type="json-file", config={"max-size": "10m", "max-file": "3"}),
            "environment": {"DMPC_SWARM": self.swarm, "DMPC_MODE": "client", "DMPC_CONNECT": self.router,
                            "DMPC_NO_MULTICAST_SCOUTING": "true", "DMPC_METRICS_PORT": str(agent.metrics_port),
                            **({"DMPC_ZENOH_CONFIG": f"{SECRETS_IN_CONTAINER}/zenoh.json5",
                                "DMPC_CODEC_PUBLIC_KEY": f"{SECRETS_IN_CONTAINER}/codec-signing.pub"}
                               if self.secrets else {}),
                            **self.environment},
            "labels": {f"{LABEL}.swarm": self.swarm, f"{LABEL}.agent": str(agent.agent_id),
                       f"{LABEL}.secured": "true" if self.secrets else "false"},
            "healthcheck": {"test": ["CMD", "dmpc", "health", "metrics", "--port", str(agent.metrics_port)],
                            "interval": 5_000_000_000, "timeout": 3_000_000_000, "retries": 5,
                            "start_period": 120_000_000_000},
        }


# The oldest engine API an agent container needs (Docker Engine 20.10; deploy/offline/engine.sh checks the same for
# compose): the SDK speaks the engine's own version, so an older engine is refused here, before anything starts.
MIN_ENGINE_API = "1.41"


def _api_tuple(version: str) -> tuple[int, ...]:
    return tuple(int(part) for part in version.split("."))


def client(docker_host: str):
    """Returns a Docker client of one host; raises FleetError when it does not answer or its engine is too old."""
    import docker

    try:
        c = docker.DockerClient(base_url=docker_host, use_ssh_client=docker_host.startswith("ssh://"), timeout=120)
        c.ping()
    except docker.errors.DockerException as err:
        raise FleetError(f"{docker_host}: {err}") from None
    check_engine(docker_host, c.api.api_version)
    return c


def check_engine(docker_host: str, api_version: str) -> None:
    """Returns nothing when the engine's API is MIN_ENGINE_API or newer; raises FleetError saying what is needed."""
    if _api_tuple(api_version) < _api_tuple(MIN_ENGINE_API):
        raise FleetError(f"{docker_host}: its Docker engine speaks API {api_version}; the agent needs API "
                         f"{MIN_ENGINE_API} (Docker Engine 20.10) or later: upgrade the engine on that host")


def ensure_image(host_client, image: str, tar: Path | None, local=None) -> str:
    """Returns how the image got onto the host: "present", "loaded from <tar>" or "streamed from the local engine"."""
    import docker

    try:
        host_client.images.get(image)
        return "present"
    except docker.errors.ImageNotFound:
        pass
    if tar is not None:
        with open(tar, "rb") as stream:
            host_client.images.load(stream)
        how = f"loaded from {tar}"
    else:
        if local is None:
            raise FleetError(f"{image} is on neither the host nor this machine; build it (make images) or pass --tar")
        host_client.images.load(b"".join(local.images.get(image).save(named=True)))
        how = "streamed from the local engine"
    host_client.images.get(image)  # the tar must hold that tag
    return how


def status(fleet: Fleet) -> list[dict]:
    """Returns one dict per agent: host, container, state, health, image."""
    rows = []
    clients: dict[str, object] = {}
    for agent in fleet.agents:
        row = {"agent": agent.agent_id, "host": agent.docker_host, "container": fleet.container_name(agent)}
        try:
            c = clients.get(agent.docker_host) or client(agent.docker_host)
            clients[agent.docker_host] = c
            found = c.containers.list(all=True, filters={"name": f"^{fleet.container_name(agent)}$"})
        except FleetError as err:
            rows.append({**row, "state": "unreachable", "health": "unknown", "error": str(err)})
            continue
        if not found:
            rows.append({**row, "state": "absent", "health": "unknown"})
            continue
        (container,) = found
        container.reload()
        state = container.attrs["State"]
        rows.append({**row, "state": state["Status"], "health": state.get("Health", {}).get("Status", "none"),
                     "image": container.attrs["Config"]["Image"]})
    return rows


def deploy(fleet: Fleet, tar: Path | None, wait_s: float, log=print) -> list[dict]:
    """Returns the status rows after loading the image, replacing every agent's container and waiting for health."""
    import docker

    local = None
    if tar is None:
        try:
            local = docker.from_env()
        except docker.errors.DockerException:
            local = None
    clients: dict[str, object] = {}
    for agent in fleet.agents:
        if agent.docker_host not in clients:
            clients[agent.docker_host] = client(agent.docker_host)
            log(f"{agent.docker_host}: image {fleet.image} {ensure_image(clients[agent.docker_host], fleet.image, tar, local)}")
        c = clients[agent.docker_host]
        name = fleet.container_name(agent)
        for old in c.containers.list(all=True, filters={"name": f"^{name}$"}):
            old.remove(force=True)
            log(f"{agent.docker_host}: replaced {name}")
        arguments = fleet.run_arguments(agent)
        arguments.pop("detach")
        container = c.containers.create(**arguments)
        if fleet.secrets is not None:  # copied into the container before it starts: nothing on the host's disk
            container.put_archive("/run", fleet.secrets_archive(agent))
        container.start()
        log(f"{agent.docker_host}: started {name} (agent {agent.agent_id} of {len(fleet.agents)}, router {fleet.router})")
    deadline = time.monotonic() + wait_s
    while True:
        rows = status(fleet)
        if all(r["health"] == "healthy" for r in rows) or time.monotonic() > deadline:
            return rows
        if any(r["state"] in ("exited", "dead") for r in rows):
            return rows
        time.sleep(2)


def stop(fleet: Fleet) -> list[dict]:
    """Returns the status rows after removing every agent's container."""
    for agent in fleet.agents:
        c = client(agent.docker_host)
        for old in c.containers.list(all=True, filters={"name": f"^{fleet.container_name(agent)}$"}):
            old.remove(force=True)
    return status(fleet)


def parser() -> argparse.ArgumentParser:
    """Returns the parser of `dmpc fleet`."""
    p = argparse.ArgumentParser(allow_abbrev=False,
                                prog="dmpc fleet", description="run the agents of a fleet file on their Docker hosts")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("deploy", allow_abbrev=False,
                       help="load the image where missing, start or replace every agent, wait for health")
    d.add_argument("fleet", type=Path, help="fleet file (TOML), e.g. deploy/pi/fleet.example.toml")
    d.add_argument("--tar", type=Path, default=None, help="image archive to load (deploy/pi/build.sh); "
                   "default: stream the image from this machine's engine")
    d.add_argument("--wait-s", type=float, default=180.0, help="longest wait for every agent to be healthy")
    for name, text in (("status", "state and health of every agent's container"), ("stop", "remove every agent's container")):
        s = sub.add_parser(name, allow_abbrev=False, help=text)
        s.add_argument("fleet", type=Path, help="fleet file (TOML)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Returns 0 when every agent ends healthy (deploy, status) or removed (stop); prints one JSON line per agent."""
    args = parser().parse_args(argv)
    try:
        import docker  # noqa: F401
    except ImportError:
        print("dmpc fleet: needs the Docker SDK for Python: pip install 'dmpc[fleet]'", file=sys.stderr)
        return 2
    try:
        fleet = Fleet.load(args.fleet)
        if args.command == "deploy":
            if args.tar is not None and not args.tar.is_file():
                raise FleetError(f"--tar {args.tar}: no such file")
            rows = deploy(fleet, args.tar, args.wait_s, log=lambda m: print(f"dmpc fleet: {m}", file=sys.stderr))
        elif args.command == "status":
            rows = status(fleet)
        else:
            rows = stop(fleet)
    except FleetError as err:
        print(f"dmpc fleet: {err}", file=sys.stderr)
        return 2
    for row in rows:
        print(json.dumps(row))
    if args.command == "stop":
        return 0 if all(r["state"] == "absent" for r in rows) else 1
    return 0 if all(r["health"] == "healthy" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
