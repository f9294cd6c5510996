"""`dmpc swarm`: a local multi-process swarm on loopback that runs one scenario.

    dmpc swarm --agents 4 --codec none --timing realtime --duration-s 20 --out runs/swarm-demo

Starts a Zenoh router (`python -m services.router`), the metrics service, N agents and the
simulator as separate OS processes on 127.0.0.1 with free ports (with --trainer also a codec server
and the live codec trainer: `dmpc swarm --codec shred --runs 3 --trainer`), shows progress on stderr, prints
one JSON line (the keys of `dmpc simulate`, `info_received_per_agent` among them) and leaves the
run folder (summary.json, trajectory.csv, record.jsonl, logs/) in --out. Stops everything on
Ctrl-C too. `Swarm` is the same thing as a context manager, for tests and benchmarks.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from dmpc.formation import DT_S
from schemas import keys, wire
from schemas.messages import StepRecord
from services.common.environment import configure_core

REPO = Path(__file__).resolve().parent.parent
STOP_GRACE_S = 5.0


def run_steps(duration_s: float) -> int:
    """Returns the number of time steps of a run of duration_s (as `dmpc simulate` counts them)."""
    return math.ceil(round(duration_s / DT_S, 9))


def free_port() -> int:
    """Returns a TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def terminate(procs: list[subprocess.Popen], grace_s: float = STOP_GRACE_S) -> None:
    """SIGTERMs the running processes, waits up to grace_s for all of them, then kills what is left."""
    running = [p for p in procs if p.poll() is None]
    for proc in running:
        proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for proc in running:
        try:
            proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def start_process(args: list[str], log: Path) -> subprocess.Popen:
    """Returns `python ARGS` started from this source tree, its output appended to `log`, in a session of its own
    (Ctrl-C reaches the launcher only, which stops the children in order)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("OMP_NUM_THREADS", "1")
    with open(log, "a") as out:
        return subprocess.Popen([sys.executable, *args], stdout=out, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True, cwd=str(REPO))


def wait_for_port(port: int, timeout_s: float) -> bool:
    """Returns True once 127.0.0.1:port accepts connections, False after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.05)
    return False


# Sync timing: the simulator waits for a step's inputs this many times as long as an agent waits for a plan (the
# services' defaults: 30 s and 10 s), since the inputs come after the agents' own waits.
SIMULATOR_WAITS = 3


@dataclass
class SwarmOptions:
    """What a local swarm runs: the flags of `dmpc simulate` plus the timing mode and where things go."""

    agents: int = 2
    horizon: int = 20
    iterations: int = 3
    duration_s: float = 10.0
    codec: str = "none"
    seed: int = 0
    family: str = "random"  # scenario family (dmpc.scenarios.FAMILIES)
    plant: str = "kinematic"
    policy: str | None = None
    direction: str = "newton"
    combination: str = "bold"
    models: str | None = None
    mode: str = "sync"
    out: Path = field(default_factory=lambda: Path("runs") / time.strftime("swarm-%Y%m%d-%H%M%S"))
    swarm: str = field(default_factory=lambda: f"s{os.getpid()}x{int(time.time() * 1000) % 100000}")
    metrics: bool = True  # Prometheus endpoints (free ports) in every agent and the metrics service
    sync_timeout_s: float = 10.0
    log_level: str = "info"
    start_timeout_s: float = 120.0
    secure: Path | None = None  # credentials of `dmpc secure init` (its swarm name and N are used)
    runs: int = 1  # scenarios played one after the other (the same one: --seed)
    trainer: bool = False  # with a codec server (versions in <out>/codec-versions) and the live codec trainer
    sample_every: int = 10  # with the trainer: one raw plan in this many goes to it
    train_every: int = 1  # with the trainer: it trains after this many runs (and on a `train` request)
    train_seconds: float = 60.0  # with the trainer: the time box of one training
    external_agents: tuple[int, ...] = ()  # agent ids not started here: they join from elsewhere (a Pi, a VM)
    ros2: bool = False  # with the ROS 2 bridge (its distro and domain: DMPC_ROS_DISTRO, DMPC_ROS_DOMAIN)


class Swarm:
    """A running local swarm; use as `with Swarm(options) as swarm: summary = swarm.wait()`."""

    def __init__(self, options: SwarmOptions):
        self.options = options
        self.out = Path(options.out)
        self.router_port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.router_port}"
        if options.secure is not None:  # TLS with client certificates, passwords and the access-control policy
            meta = json.loads((Path(options.secure) / "swarm.json").read_text())
            if meta["agents"] < options.agents:
                raise ValueError(f"{options.secure} has credentials for {meta['agents']} agents, not {options.agents}")
            options.swarm = meta["swarm"]
            self.endpoint = f"tls/localhost:{self.router_port}"  # the router certificate names localhost
        n = options.agents
        if options.trainer and options.secure is not None and not (Path(options.secure) / "models").is_dir():
            raise ValueError(f"--trainer on the secured bus serves the codecs signed by the swarm: {options.secure} has "
                             "no models/ (dmpc secure init --models models ...)")
        self.agent_ports = [free_port() if options.metrics else 0 for _ in range(n)]
        self.metrics_port = free_port() if options.metrics else 0
        self.codec_server_port = free_port() if options.metrics and options.trainer else 0
        self.trainer_port = free_port() if options.metrics and options.trainer else 0
        self.procs: dict[str, subprocess.Popen] = {}
        self.args: dict[str, list[str]] = {}
        self.run_id = options.swarm
        self.started = 0.0

    def connection(self, name: str) -> list[str]:
        """Returns the Zenoh and logging flags of service `name` (with its credentials when secured)."""
        secure = self.options.secure
        creds = ["--zenoh-config", str(Path(secure).resolve() / "clients" / f"{name}.json5")] if secure else []
        return ["--swarm", self.options.swarm, "--connect", self.endpoint, "--no-multicast-scouting",
                "--log-level", self.options.log_level, *creds]

    def client_config(self, name: str = "launcher"):
        """Returns a Zenoh client config of this swarm's router (with `name`'s credentials when secured)."""
        from services.common.settings import client_config, load_zenoh_config

        if self.options.secure is None:
            return client_config(self.endpoint)
        conf = load_zenoh_config(Path(self.options.secure) / "clients" / f"{name}.json5")
        conf.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
        return conf

    def _spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        self.args[name] = args
        self.procs[name] = start_process(args, self.out / "logs" / f"{name}.log")
        return self.procs[name]

    def start(self) -> Swarm:
        """Starts router, metrics, agents and simulator; returns self once the router listens."""
        o = self.options
        (self.out / "logs").mkdir(parents=True, exist_ok=True)
        self.started = time.monotonic()
        if o.secure is not None:
            self._spawn("router", ["-m", "services.router", "--zenoh-config", str(Path(o.secure).resolve() / "router.json5"),
                                   "--listen", f"tls/127.0.0.1:{self.router_port}"])
        else:
            self._spawn("router", ["-m", "services.router", "--listen", self.endpoint])
        if not wait_for_port(self.router_port, 15.0):
            self.stop()
            raise RuntimeError(f"router did not listen on {self.endpoint}; see {self.out}/logs/router.log")
        runs = str(o.runs)
        self._spawn("metrics", ["-m", "services.metrics", *self.connection("metrics"), "--out", str(self.out.resolve()),
                                *(["--flat"] if o.runs == 1 else []), "--runs", runs,
                                "--metrics-port", str(self.metrics_port), "--metrics-host", "127.0.0.1"])
        if o.ros2:  # before the agents: the simulator's first state has someone to mirror it
            self._spawn("ros2-bridge", ["-m", "services.ros2_bridge", *self.connection("ros2-bridge"), "--metrics-port", "0"])
        signed = Path(o.secure).resolve() if o.secure is not None else None  # the swarm's codec-signing keys
        if o.trainer:
            models = ["--models", str(signed / "models" if signed else Path(o.models).resolve())] \
                if signed or o.models else []
            self._spawn("codec-server", ["-m", "services.codec_server", *self.connection("codec-server"),
                                         "--metrics-port", str(self.codec_server_port), "--metrics-host", "127.0.0.1",
                                         "--versions", str((self.out / "codec-versions").resolve()), *models,
                                         *(["--codec-public-key", str(signed / "codec-signing.pub")] if signed else [])])
            self._spawn("codec-trainer", ["-m", "services.codec_trainer", *self.connection("codec-trainer"),
                                          "--metrics-port", str(self.trainer_port), "--metrics-host", "127.0.0.1",
                                          "--codec", o.codec, "--train-every", str(o.train_every),
                                          "--train-seconds", f"{o.train_seconds:g}", "--torch-threads", "1",
                                          "--data", str((self.out / "codec-trainer").resolve()), *models,
                                          *(["--codec-signing-key", str(signed / "codec-signing.key")] if signed else [])])
        agent_flags = ["--agents", str(o.agents), "--horizon", str(o.horizon), "--codec", o.codec,
                       "--direction", o.direction, "--combination", o.combination, "--runs", runs,
                       "--sync-timeout-s", str(o.sync_timeout_s), "--metrics-host", "127.0.0.1"]
        if o.policy:
            agent_flags += ["--policy", o.policy]
        if o.trainer:
            agent_flags += ["--sample-every", str(o.sample_every)]
        if o.trainer and signed:  # agents take only bundles the swarm signed, served or local
            agent_flags += ["--models", str(signed / "models"), "--codec-public-key", str(signed / "codec-signing.pub")]
        elif o.models:
            agent_flags += ["--models", str(Path(o.models).resolve())]
        for i in range(o.agents):
            args = ["-m", "services.agent", *self.connection(f"agent-{i}"), "--agent-id", str(i),
                    "--metrics-port", str(self.agent_ports[i]), *agent_flags]
            if i in o.external_agents:  # joins from elsewhere; `respawn` could still start it here
                self.args[f"agent-{i}"] = args
                continue
            self._spawn(f"agent-{i}", args)
        self._spawn("simulator", ["-m", "services.simulator", *self.connection("simulator"), "--agents", str(o.agents),
                                  "--horizon", str(o.horizon), "--iterations", str(o.iterations),
                                  "--duration-s", str(o.duration_s), "--seed", str(o.seed), "--family", o.family,
                                  "--plant", o.plant,
                                  "--codec", o.codec, "--timing", o.mode, "--run-id", self.run_id,
                                  "--wait-for-metrics", "--runs", runs, "--metrics-port", "0",
                                  "--sync-timeout-s", str(SIMULATOR_WAITS * o.sync_timeout_s),
                                  "--start-timeout-s", str(o.start_timeout_s)])
        return self

    def __enter__(self) -> Swarm:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def kill(self, name: str) -> None:
        """Kills one process (SIGKILL), as a crash would."""
        proc = self.procs[name]
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)

    def respawn(self, name: str) -> None:
        """Starts a process again with its original flags (an agent rejoins through the `run` queryable)."""
        if name in self.procs and self.procs[name].poll() is None:
            raise RuntimeError(f"{name} is still running")
        self._spawn(name, self.args[name])

    def wait(self, timeout_s: float | None = None, on_step=None) -> dict:
        """Waits for the run to end; returns its summary (summary.json); raises TimeoutError."""
        o = self.options
        steps = run_steps(o.duration_s)
        limit = timeout_s or (o.start_timeout_s + 60.0 + o.runs * steps * (0.5 if o.mode == "realtime" else 2.0))
        deadline = time.monotonic() + limit
        watcher = _ProgressWatcher(self, on_step) if on_step else None
        try:
            sim = self.procs["simulator"]
            while sim.poll() is None:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"swarm run did not end within {limit:.0f} s; logs in {self.out}/logs")
                time.sleep(0.1)
            metrics = self.procs["metrics"]
            try:
                metrics.wait(timeout=15.0)
            except subprocess.TimeoutExpired:
                metrics.terminate()
                metrics.wait(timeout=STOP_GRACE_S)
        finally:
            if watcher:
                watcher.close()
        if o.runs == 1:
            paths = [self.out / "summary.json"]
        else:  # the simulator names run k <run id>-k, the metrics service records it in <out>/<run id>-k/
            paths = [self.out / f"{self.run_id}-{k}" / "summary.json" for k in range(o.runs)]
        missing = [str(p) for p in paths if not p.exists()]
        if missing:
            raise RuntimeError(f"no summary written ({', '.join(missing)}); simulator exit {sim.returncode}; "
                               f"logs in {self.out}/logs")
        summaries = [json.loads(p.read_text()) for p in paths]
        summary = dict(summaries[-1])
        if o.runs > 1:  # the last run's keys, and one line per run
            summary["runs"] = [{k: s.get(k) for k in ("run_id", "final_cost", "info_received", "codec_version_per_agent")}
                               for s in summaries]
        summary["swarm_wall_seconds"] = round(time.monotonic() - self.started, 3)
        summary["exit_codes"] = {name: p.poll() for name, p in self.procs.items()}
        return summary

    def stop(self) -> None:
        """Stops every process: simulator and metrics first (so the record is written), router last."""
        for name in ("simulator", "metrics"):
            terminate([self.procs[name]] if name in self.procs else [])
        terminate([p for n, p in self.procs.items() if n != "router"])
        terminate([self.procs["router"]] if "router" in self.procs else [])



class _ProgressWatcher:
    """Follows stats/simulator on its own Zenoh session and calls on_step(t, steps, value)."""

    def __init__(self, swarm: Swarm, on_step):
        import zenoh

        steps = run_steps(swarm.options.duration_s)
        self.session = zenoh.open(swarm.client_config("launcher"))

        def show(sample) -> None:
            try:
                rec = wire.decode(sample.payload.to_bytes(), StepRecord)
            except wire.WireError:
                return
            on_step(rec.t, steps, float(rec.values[0]))

        self.sub = self.session.declare_subscriber(keys.stats_key(swarm.options.swarm, "simulator"), show)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def options_from_args(args: argparse.Namespace) -> SwarmOptions:
    """Returns SwarmOptions from `dmpc swarm` flags; raises UsageError on bad input."""
    from commands.cli import UsageError
    from services.common.runs import validated

    if args.runs < 1 or args.sample_every < 1:
        raise UsageError("dmpc swarm: --runs and --sample-every must be at least 1")
    from dmpc.onnx_codec import LEARNED

    if args.trainer and args.codec not in LEARNED:
        raise UsageError(f"dmpc swarm: --trainer trains a learned codec; --codec {args.codec} is not one")
    external = tuple(sorted(set(args.external_agents or ())))
    if any(not 0 <= i < args.agents for i in external):
        raise UsageError(f"dmpc swarm: --external-agents must be agent ids 0..{args.agents - 1}")
    if args.channel != "ideal":
        raise UsageError("dmpc swarm: --channel must be ideal; real links (tc on veth pairs) give the swarm its channel")
    validated(args)  # the same checks as `dmpc simulate`: agents, horizon, codec loads and fits
    out = Path(args.out) if args.out else Path("runs") / time.strftime("swarm-%Y%m%d-%H%M%S")
    return SwarmOptions(agents=args.agents, horizon=args.horizon, iterations=args.iterations,
                        duration_s=args.duration_s, codec=args.codec, seed=args.seed, family=args.family,
                        plant=args.plant,
                        policy=args.policy, direction=args.direction, combination=args.combination,
                        models=args.models, mode=args.timing, out=out, metrics=not args.no_metrics,
                        sync_timeout_s=args.sync_timeout_s, log_level=args.log_level,
                        secure=Path(args.secure) if args.secure else None, runs=args.runs, trainer=args.trainer,
                        sample_every=args.sample_every, external_agents=external, ros2=args.ros2)


def parser() -> argparse.ArgumentParser:
    from commands.cli import _Parser, add_progress_arguments, add_simulation_arguments

    p = _Parser(allow_abbrev=False, prog="dmpc swarm", description="Run one scenario on a local multi-process swarm (loopback).")
    add_simulation_arguments(p, plants=("kinematic", "dynamic", "ros2"))
    p.add_argument("--timing", default="sync", choices=["sync", "realtime"],
                   help="sync: barrier per iteration (same trajectory as dmpc simulate); realtime: a tick every dt")
    p.add_argument("--out", default=None, help="run folder (default runs/swarm-<time>)")
    add_progress_arguments(p)
    p.add_argument("--plot", action="store_true", help="also draw the plots into the run folder (needs matplotlib)")
    p.add_argument("--no-metrics", action="store_true", help="no Prometheus endpoints")
    p.add_argument("--sync-timeout-s", type=float, default=10.0, help="sync timing: an agent's longest wait for a plan, in seconds "
                   f"(the simulator waits {SIMULATOR_WAITS}x that for a step's inputs)")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"],
                   help="log level of the services (their logs go to <out>/logs/)")
    p.add_argument("--runs", type=int, default=1, help="runs of the scenario, one after the other (default 1)")
    p.add_argument("--trainer", action="store_true",
                   help="also start a codec server and the live codec trainer: it learns from the agents' plans after "
                        "every run and publishes a new version of --codec, which the agents use from their next run")
    p.add_argument("--sample-every", type=int, default=10, help="with --trainer: one raw plan in this many goes to it")
    p.add_argument("--external-agents", type=int, nargs="+", default=None, metavar="ID",
                   help="agents not started here: they join from elsewhere through the loopback router (a VM's "
                        "forwarded port, an ssh tunnel from a Pi); the swarm prints the flags they need")
    p.add_argument("--ros2", action="store_true",
                   help="also run the ROS 2 bridge (`dmpc ros2-bridge`; DMPC_ROS_DISTRO and DMPC_ROS_DOMAIN choose "
                        "the distro and domain, default jazzy and 0); see docs/ROS2.md")
    p.add_argument("--secure", default=None, metavar="DIR",
                   help="credentials of `dmpc secure init` (TLS, passwords, access control; its swarm name and N). "
                        "Without it the bus is plain TCP on loopback, and the launcher says so")
    return p


def cli(argv: list[str] | None = None) -> int:
    """`dmpc swarm ...`: prints the summary line; returns the exit code."""
    from commands.cli import UsageError
    from services.common.runs import Progress, progress_wanted

    try:
        args = parser().parse_args(argv)
        options = options_from_args(args)
    except UsageError as err:
        print(str(err), file=sys.stderr)
        return 2
    progress = Progress(f"swarm N={options.agents} {options.codec} {options.mode}", enabled=progress_wanted(args))
    try:
        swarm = Swarm(options)
    except (OSError, ValueError, KeyError) as err:  # unreadable or unfitting --secure credentials
        print(f"dmpc swarm: --secure {options.secure}: {err}", file=sys.stderr)
        return 2
    try:
        swarm.start()
        if not args.quiet:
            print(f"swarm {options.swarm}: router {swarm.endpoint}, metrics :{swarm.metrics_port}, "
                  f"agents {swarm.agent_ports}, logs {options.out}/logs", file=sys.stderr)
        for i in options.external_agents:
            print(f"dmpc swarm: agent {i} is not started here; start it with --agent-id {i} --agents {options.agents} "
                  f"--swarm {options.swarm} --connect {swarm.endpoint} (DMPC_AGENT_ID, DMPC_AGENTS, DMPC_SWARM, "
                  "DMPC_ROUTER on a Pi)", file=sys.stderr)
        if options.secure is None:
            print("dmpc swarm: INSECURE bus (plain TCP on loopback, no authentication): for experiments on this "
                  "machine only; --secure DIR uses the credentials of `dmpc secure init`", file=sys.stderr)
        summary = swarm.wait(on_step=progress)
    except KeyboardInterrupt:
        print("\ndmpc swarm: interrupted; stopping", file=sys.stderr)
        swarm.stop()
        return 130
    except (RuntimeError, TimeoutError) as err:
        print(f"dmpc swarm: {err}", file=sys.stderr)
        swarm.stop()
        return 1
    swarm.stop()
    summary["run_dir"] = str(options.out)
    if args.plot:
        from commands.cli import plot_into

        summary["plots"] = plot_into(options.out)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    configure_core()
    sys.exit(cli())
