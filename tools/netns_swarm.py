"""`python -m tools.netns_swarm`: the realtime swarm on real, rate-limited links (needs root).

    .venv/bin/python -m tools.netns_swarm --agents 4 --iterations 27 --codecs none shred lstm-fflh \
        --rate 4mbit 3mbit off --duration-s 30 --out results/netns

Builds a private network of Linux network namespaces (all named `dmpcx-<tag>-...`), runs one realtime
`dmpc swarm` per codec and rate across it, writes `<out>/netns.csv` and `<out>/netns.md`, and tears
the network down again, also on Ctrl-C, SIGTERM and failure (`--cleanup` removes leftovers of a run
that was killed with SIGKILL). Only 10.77.0.0/24 inside the namespaces is used; nothing is routed
to or from the host.

Topology and what is shaped:

    dmpcx-<tag>-srv   router + simulator + metrics    10.77.0.1   veth dmpcx-srv  <-> dmpcx-srv-h  \\
    dmpcx-<tag>-a<i>  agent i (one namespace each)    10.77.0.11+i veth dmpcx-a<i> <-> dmpcx-a<i>-h -- bridge
    dmpcx-<tag>-hub   the Linux bridge dmpcx-br joining all the -h ends                             /

Every veth end gets `tc qdisc replace dev ... root tbf rate R burst B latency L`, so every link is a
rate-R pipe in both directions. Agents are Zenoh clients, so every plan goes agent -> router once and
router -> peer N-1 times: the router's egress link carries N(N-1) plan copies per iteration and is
the bottleneck, the way the one shared medium is on Wi-Fi. It differs from Wi-Fi multicast in three
ways: (1) multicast puts each plan on the air once (N per iteration, not N(N-1)), but at a low basic
rate with a per-frame airtime overhead (preamble, backoff), which `--rate` stands in for; (2) TCP
retransmits what tbf drops and Zenoh drops what its queues cannot hold, where Wi-Fi multicast has
neither acknowledgements nor retransmission, so congestion shows up as late plans rather than lost
ones; (3) the agents' own uplinks are separate pipes, not airtime they share with the router; (4) the
simulator's state broadcast and the agents' inputs cross the same links, so under congestion inputs
miss their tick too (the `inputs_missing_pct` column), which the channel model of `dmpc simulate`
does not do.

Rate: at N = 4, p_bar = 27 an iteration has dt / p_bar = 9.26 ms. Unshaped, the router's egress
carries about 5.9 kB per iteration with `none` (347-byte plans: 5.1 Mbit/s) and 2.4 kB with 10-number
latents (67-71 bytes: 2.1 Mbit/s), headers, state, acknowledgements and republishes included. At
4 Mbit/s (4.6 kB per iteration) full plans are 130 % of the link, latents about 55 %: the headline
rate. 3 Mbit/s (3.5 kB) is the tighter check, where latents reach 70-80 % and start queueing.
`--rate off` runs the same namespaces unshaped: the control that separates link effects from CPU
load (realtime results depend on both; the 1-minute load average is recorded with every run).

Why one module of about 550 lines: a fifth of it is this docstring, and the rest is one experiment (the
namespaces, the runs across them, their table) that is run and read as one.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from commands.swarm import REPO, Swarm, SwarmOptions, run_steps, terminate
from dmpc.formation import DT_S
from services.common.environment import configure_core

PREFIX = "dmpcx-"
SUBNET = "10.77.0"
BRIDGE = "dmpcx-br"
QUICK_MODELS = REPO / "build" / "models-quick"
# Per plan copy on the wire besides the plan message: Ethernet 14 + IPv4 20 + TCP 32 (with timestamps)
# + Zenoh framing of a put (~14). An estimate for the arithmetic; the measured bytes go in the table.
WIRE_OVERHEAD_BYTES = 80
TABLE_COLUMNS = ["codec", "models", "agents", "horizon", "iterations", "rate", "info_received_pct",
                 "info_received_per_agent_pct", "final_value_function", "final_y_error", "inputs_missing_pct",
                 "iteration_ms", "plan_bytes", "republished",
                 "late", "router_egress_bytes_per_iteration", "router_egress_packets_per_iteration",
                 "tbf_drops", "load_1min_before", "load_1min_after", "steps", "wall_s", "run_dir"]


def rate_bits_per_s(rate: str) -> float | None:
    """Returns the bits per second of a tc rate such as `2mbit` or `500kbit` (None for `off`)."""
    if rate == "off":
        return None
    match = re.fullmatch(r"(\d+(?:\.\d+)?)(bit|kbit|mbit|gbit)", rate.lower())
    if not match:
        raise ValueError(f"rate {rate!r}: use e.g. 500kbit, 2mbit, or off (tc's *bps units are bytes; not accepted)")
    scale = {"bit": 1.0, "kbit": 1e3, "mbit": 1e6, "gbit": 1e9}[match.group(2)]
    return float(match.group(1)) * scale


def router_egress_demand_bits_per_s(plan_bytes: int, agents: int, iterations: int) -> float:
    """Returns the bit rate the router's egress needs to forward every plan copy within its iteration."""
    per_iteration = agents * (agents - 1) * (plan_bytes + WIRE_OVERHEAD_BYTES)
    return 8.0 * per_iteration / (DT_S / iterations)


def _sh(*cmd: str, check: bool = True) -> str:
    """Runs one ip/tc command; returns its stdout; raises RuntimeError with its stderr."""
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=20)
    if check and done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {done.stderr.strip()}")
    return done.stdout


def namespaces_with_prefix(prefix: str = PREFIX) -> list[str]:
    """Returns the names of the network namespaces that start with prefix."""
    return [line.split()[0] for line in _sh("ip", "netns", "list").splitlines()
            if line.split() and line.split()[0].startswith(prefix)]


def delete_namespace(name: str) -> None:
    """Stops every process left in namespace name (SIGTERM, then SIGKILL), then deletes it and its links."""
    for sig, grace_s in ((signal.SIGTERM, 3.0), (signal.SIGKILL, 2.0)):
        pids = [int(p) for p in _sh("ip", "netns", "pids", name, check=False).split()]
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + grace_s
        while pids and time.monotonic() < deadline and _sh("ip", "netns", "pids", name, check=False).split():
            time.sleep(0.05)
    _sh("ip", "netns", "del", name, check=False)


def cleanup(prefix: str = PREFIX) -> list[str]:
    """Deletes every namespace whose name starts with prefix; returns their names."""
    names = namespaces_with_prefix(prefix)
    for name in names:
        delete_namespace(name)
    return names


@dataclass
class Topology:
    """The namespaces, veth links and bridge of one experiment; `with Topology(4) as net:` tears down on exit."""

    agents: int
    tag: str = field(default_factory=lambda: f"{os.getpid() % 100000}")
    burst: str = "4kb"
    latency: str = "50ms"

    @property
    def hub(self) -> str:
        return f"{PREFIX}{self.tag}-hub"

    @property
    def server(self) -> str:
        return f"{PREFIX}{self.tag}-srv"

    def agent(self, i: int) -> str:
        return f"{PREFIX}{self.tag}-a{i}"

    @property
    def namespaces(self) -> list[str]:
        return [self.hub, self.server, *(self.agent(i) for i in range(self.agents))]

    server_ip = f"{SUBNET}.1"

    def _ends(self) -> list[tuple[str, str, str]]:
        """Returns (namespace, device, address) of every host end; the hub end is `<device>-h`."""
        return [(self.server, "dmpcx-srv", self.server_ip),
                *((self.agent(i), f"dmpcx-a{i}", f"{SUBNET}.{11 + i}") for i in range(self.agents))]

    def links(self) -> list[tuple[str, str]]:
        """Returns (namespace, device) of every veth end: the ones tbf shapes."""
        return [pair for ns, dev, _ in self._ends() for pair in ((ns, dev), (self.hub, f"{dev}-h"))]

    def up(self) -> Topology:
        """Creates namespaces, bridge and veth pairs; returns self (on failure tears down and raises)."""
        if not 2 <= self.agents <= 200:
            raise ValueError("agents must be in 2..200 (one address each in 10.77.0.11..)")
        try:
            for ns in self.namespaces:
                _sh("ip", "netns", "add", ns)
                _sh("ip", "-n", ns, "link", "set", "lo", "up")
                # No IPv6: router solicitations and DAD would otherwise share the shaped links.
                _sh("ip", "netns", "exec", ns, "sysctl", "-qw", "net.ipv6.conf.all.disable_ipv6=1",
                    "net.ipv6.conf.default.disable_ipv6=1")
            _sh("ip", "-n", self.hub, "link", "add", BRIDGE, "type", "bridge")
            _sh("ip", "-n", self.hub, "link", "set", BRIDGE, "up")
            for ns, dev, address in self._ends():
                _sh("ip", "-n", self.hub, "link", "add", f"{dev}-h", "type", "veth", "peer", "name", dev, "netns", ns)
                _sh("ip", "-n", self.hub, "link", "set", f"{dev}-h", "master", BRIDGE, "up")
                _sh("ip", "-n", ns, "addr", "add", f"{address}/24", "dev", dev)
                _sh("ip", "-n", ns, "link", "set", dev, "up")
        except BaseException:
            self.down()
            raise
        return self

    def shape(self, rate: str) -> None:
        """Puts a tbf of this rate on every veth end (`off`: removes it)."""
        rate_bits_per_s(rate)  # reject bad units before touching tc
        for ns, dev in self.links():
            if rate == "off":
                _sh("tc", "-n", ns, "qdisc", "del", "dev", dev, "root", check=False)
            else:
                _sh("tc", "-n", ns, "qdisc", "replace", "dev", dev, "root", "tbf", "rate", rate,
                    "burst", self.burst, "latency", self.latency)

    def counters(self) -> dict[str, int]:
        """Returns the router egress tx bytes and packets and the tbf drops summed over all links."""
        link = json.loads(_sh("ip", "-n", self.server, "-s", "-j", "link", "show", "dev", "dmpcx-srv"))[0]
        drops = 0
        for ns, dev in self.links():
            for qdisc in json.loads(_sh("tc", "-n", ns, "-s", "-j", "qdisc", "show", "dev", dev) or "[]"):
                if qdisc.get("kind") == "tbf":
                    drops += int(qdisc.get("drops", 0))
        return {"tx_bytes": int(link["stats64"]["tx"]["bytes"]), "tx_packets": int(link["stats64"]["tx"]["packets"]),
                "tbf_drops": drops}

    def down(self) -> None:
        """Stops what still runs inside and deletes every namespace of this topology (and with them the links)."""
        existing = set(namespaces_with_prefix(f"{PREFIX}{self.tag}-"))
        for ns in self.namespaces:
            if ns in existing:
                delete_namespace(ns)

    def __enter__(self) -> Topology:
        return self.up()

    def __exit__(self, *exc) -> None:
        self.down()


class NetnsSwarm(Swarm):
    """A `Swarm` whose agents run in their own namespaces; it runs itself inside the server namespace."""

    def __init__(self, options: SwarmOptions, agent_namespaces: list[str], server_ip: str, nice: int = 0):
        super().__init__(options)
        self.agent_namespaces = agent_namespaces
        self.endpoint = f"tcp/{server_ip}:{self.router_port}"
        self.nice = nice

    def _spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        prefix = ["nice", "-n", str(self.nice)] if self.nice else []
        if name == "router":  # also on this namespace's loopback, where Swarm.start waits for it
            args = [*args[:-1], f"{self.endpoint},tcp/127.0.0.1:{self.router_port}"]
        elif name.startswith("agent-"):
            prefix = ["ip", "netns", "exec", self.agent_namespaces[int(name.removeprefix("agent-"))], *prefix]
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
        env.setdefault("OMP_NUM_THREADS", "1")
        self.args[name] = args
        with open(self.out / "logs" / f"{name}.log", "a") as log:
            proc = subprocess.Popen([*prefix, sys.executable, *args], stdout=log, stderr=subprocess.STDOUT,
                                    env=env, start_new_session=True, cwd=str(REPO))
        self.procs[name] = proc
        return proc


def _inside(argv: list[str]) -> int:
    """The launcher's part inside the server namespace: runs one swarm, prints its summary line."""
    p = argparse.ArgumentParser(allow_abbrev=False, prog="python -m tools.netns_swarm _inside")
    p.add_argument("--options", required=True, help="SwarmOptions as JSON")
    p.add_argument("--agent-namespaces", required=True, help="comma-separated, agent 0 first")
    p.add_argument("--server-ip", required=True)
    p.add_argument("--nice", type=int, default=0)
    args = p.parse_args(argv)
    fields = json.loads(args.options)
    options = SwarmOptions(**{**fields, "out": Path(fields["out"])})
    signal.signal(signal.SIGTERM, _raise_interrupt)
    swarm = NetnsSwarm(options, args.agent_namespaces.split(","), args.server_ip, args.nice)
    try:
        swarm.start()
        summary = swarm.wait()
    except (RuntimeError, TimeoutError) as err:
        print(f"netns swarm: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    finally:
        swarm.stop()
    print(json.dumps(summary), flush=True)
    return 0


def _raise_interrupt(*_) -> None:
    raise KeyboardInterrupt


def codec_models(codec: str, fallback: Path | None = QUICK_MODELS) -> tuple[str | None, str] | None:
    """Returns (models folder or None for the shipped one, label) where codec loads, or None if nowhere."""
    from dmpc.codec import CodecError, make_codec

    places = [(None, "shipped")] + ([(fallback, "quick-trained")] if fallback else [])
    for folder, label in places:
        try:
            make_codec(codec, models_dir=folder)
        except (CodecError, OSError, ValueError):
            continue
        return (str(folder) if folder else None, label)
    return None


def bundle_note(codec: str, folder: str | None, label: str) -> str:
    """Returns a note naming the codec bundle a run used and when it was written (bundles get retrained)."""
    from dmpc.onnx_codec import default_models_dir

    manifest = Path(folder or default_models_dir()).resolve() / codec / "manifest.json"
    # The manifest's digest names the bundle on any machine (a file's time is its checkout's); the folder is given
    # relative to the repository, so that no committed note holds a path of the machine it was made on.
    digest = hashlib.sha256(manifest.read_bytes()).hexdigest()[:12] if manifest.exists() else "?"
    where = manifest.parent.relative_to(REPO) if manifest.parent.is_relative_to(REPO) else manifest.parent.name
    return f"{codec}: {label} bundle {where} (manifest sha256 {digest})."


def run_one(net: Topology, options: SwarmOptions, nice: int = 0) -> dict:
    """Runs one realtime swarm across the topology; returns its summary plus link counters and load."""
    before, load_before = net.counters(), os.getloadavg()[0]
    Path(options.out).mkdir(parents=True, exist_ok=True)
    fields = {**asdict(options), "out": str(Path(options.out).resolve())}
    cmd = ["ip", "netns", "exec", net.server, sys.executable, "-m", "tools.netns_swarm", "_inside",
           "--options", json.dumps(fields), "--server-ip", net.server_ip, "--nice", str(nice),
           "--agent-namespaces", ",".join(net.agent(i) for i in range(options.agents))]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}
    limit_s = options.start_timeout_s + 90.0 + run_steps(options.duration_s) * 0.5
    with open(Path(options.out) / "launcher.log", "a") as log:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, text=True, env=env, cwd=str(REPO))
        try:
            stdout, _ = proc.communicate(timeout=limit_s)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"swarm did not end within {limit_s:.0f} s; see {options.out}/launcher.log") from None
        finally:
            terminate([proc], grace_s=15.0)  # timeout or Ctrl-C: let it stop its swarm, then make sure
    lines = [line for line in stdout.splitlines() if line.startswith("{")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"swarm exited {proc.returncode}; see {options.out}/launcher.log and logs/")
    summary = json.loads(lines[-1])
    after = net.counters()
    summary["link"] = {key: after[key] - before[key] for key in after}
    summary["load_1min"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
    return summary


def record_stats(run_dir: Path, agents: int) -> tuple[float, float]:
    """Returns (share of agent inputs that missed their tick, mean compute time per iteration in s) of a run."""
    missed = expected = 0
    iteration_s: list[float] = []
    with open(Path(run_dir) / "record.jsonl") as f:
        for line in f:
            entry = json.loads(line)
            if entry.get("type") == "step":
                missed += len(entry["missing"])
                expected += agents
                iteration_s += [stats["iteration_s"] for stats in entry.get("agents", {}).values()]
    share = missed / expected if expected else float("nan")
    return share, (sum(iteration_s) / len(iteration_s) if iteration_s else float("nan"))


def table_row(summary: dict, rate: str, models_label: str) -> dict:
    """Returns one row of netns.csv from a run summary."""
    iterations = max(1, int(summary["steps"]) * int(summary["iterations"]))
    missed, iteration_s = record_stats(summary["run_dir"], int(summary["agents"]))
    per_agent = "/".join(f"{100 * v:.1f}" for v in summary["info_received_per_agent"])
    return {"codec": summary["codec"], "models": models_label, "agents": summary["agents"],
            "horizon": summary["horizon"], "iterations": summary["iterations"], "rate": rate,
            "info_received_pct": round(100 * summary["info_received"], 1), "info_received_per_agent_pct": per_agent,
            "final_value_function": round(summary["final_cost"], 1),
            "final_y_error": round(summary["final_y_error"], 3),
            "inputs_missing_pct": round(100 * missed, 1), "iteration_ms": round(1e3 * iteration_s, 2),
            "plan_bytes": summary["plan_bytes"],
            "republished": summary.get("republished", ""), "late": sum(summary.get("late_per_agent", [])),
            "router_egress_bytes_per_iteration": round(summary["link"]["tx_bytes"] / iterations),
            "router_egress_packets_per_iteration": round(summary["link"]["tx_packets"] / iterations, 1),
            "tbf_drops": summary["link"]["tbf_drops"], "load_1min_before": summary["load_1min"][0],
            "load_1min_after": summary["load_1min"][1], "steps": summary["steps"],
            "wall_s": summary.get("swarm_wall_seconds", ""), "run_dir": summary.get("run_dir", "")}


def markdown(rows: list[dict], notes: list[str]) -> str:
    """Returns the Markdown report of the rows: the table, the rate arithmetic and the notes."""
    shown = ["codec", "models", "agents", "horizon", "iterations", "rate", "info_received_pct",
             "info_received_per_agent_pct", "final_value_function", "final_y_error", "inputs_missing_pct",
             "iteration_ms", "plan_bytes", "router_egress_bytes_per_iteration", "tbf_drops", "load_1min_before", "load_1min_after"]
    lines = ["| " + " | ".join(shown) + " |", "|" + "---|" * len(shown)]
    lines += ["| " + " | ".join(str(row[c]) for c in shown) + " |" for row in rows]
    lines += ["", "final_value_function: the value function J at the last step as `dmpc simulate` reports it (nan: no "
              "agent's input reached the simulator in that step). inputs_missing_pct: agent inputs that missed their "
              "simulator tick; the state broadcast and the inputs cross the same shaped links as the plans. "
              "iteration_ms: mean compute time of one iteration (solve, encode, decode, combine), to compare with "
              "the budget below; it grows with CPU load. Loads are 1-minute load averages before/after the run.",
              "", "Rate arithmetic (router egress, the bottleneck; budget per iteration = dt / p_bar):", ""]
    for codec in dict.fromkeys(row["codec"] for row in rows):
        mine = [row for row in rows if row["codec"] == codec]
        n, p_bar, size = int(mine[0]["agents"]), int(mine[0]["iterations"]), int(mine[0]["plan_bytes"])
        budget_s = DT_S / p_bar
        line = (f"- {codec}: {n}*{n - 1} = {n * (n - 1)} copies of ({size} + ~{WIRE_OVERHEAD_BYTES}) B per "
                f"{1e3 * budget_s:.2f} ms iteration = {router_egress_demand_bits_per_s(size, n, p_bar) / 1e6:.2f} Mbit/s "
                "estimated")
        unshaped = [row for row in mine if row["rate"] == "off"]
        if unshaped:
            measured = 8.0 * unshaped[0]["router_egress_bytes_per_iteration"] / budget_s
            shares = ", ".join(f"{100 * measured / rate_bits_per_s(r):.0f} % of {r}"
                               for r in dict.fromkeys(row["rate"] for row in mine if row["rate"] != "off"))
            line += (f"; measured unshaped {unshaped[0]['router_egress_bytes_per_iteration']} B/iteration = "
                     f"{measured / 1e6:.2f} Mbit/s" + (f" ({shares})" if shares else ""))
        lines.append(line + ".")
    lines += ["", *(f"- {note}" for note in notes)]
    return "\n".join(lines) + "\n"


MODEL = ("Each agent runs in its own network namespace; router, simulator and metrics share one more; all "
         "are joined by veth links to a Linux bridge, and every veth end has a `tc tbf` qdisc of the given rate "
         "(bucket and queue limits in the notes). Agents are Zenoh clients, so each plan crosses the router, whose "
         "egress carries N(N-1) copies per iteration: that link plays the shared Wi-Fi medium. Unlike Wi-Fi "
         "multicast (each plan on the air once, at a low basic rate, with per-frame airtime and no retransmission), "
         "TCP retransmits what tbf drops, so an overloaded link delays plans past their deadline rather than losing "
         "them; the simulator's state and the agents' inputs share the links, so congestion also makes inputs "
         "miss their tick, which the channel model does not. `off` is the same namespaces unshaped, the "
         "control for CPU load.")


def write_tables(rows: list[dict], out: Path, notes: list[str]) -> None:
    """Writes out/netns.csv, out/netns.md and out/notes.json (so the tables can be rebuilt from the runs)."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "netns.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=TABLE_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    (out / "notes.json").write_text(json.dumps(notes, indent=1))
    (out / "netns.md").write_text("# Channel experiment on real processes (network namespaces, veth, tc tbf)\n\n"
                                  "Generated by `python -m tools.netns_swarm` (realtime mode; run folders in "
                                  "the `run_dir` column of netns.csv).\n\n" + MODEL + "\n\n" + markdown(rows, notes))


def rows_from_runs(out: Path) -> tuple[list[dict], list[str]]:
    """Returns the table rows and notes of the runs kept in out/runs/*/netns_summary.json, in the order they ran."""
    summaries = sorted(Path(out).glob("runs/*/netns_summary.json"), key=lambda path: path.stat().st_mtime)
    rows = []
    for path in summaries:
        summary = json.loads(path.read_text())
        rows.append(table_row(summary, summary["rate"], summary["models"]))
    notes_path = Path(out) / "notes.json"
    return rows, (json.loads(notes_path.read_text()) if notes_path.exists() else [])


def section(out: Path = REPO / "results" / "netns") -> str:
    """Returns the Markdown report of the last run into out (for docs/RESULTS.md), or how to make one."""
    report = Path(out) / "netns.md"
    if report.exists():
        return report.read_text()
    return ("# Channel experiment on real processes\n\nNot run yet (needs root): "
            "`python -m tools.netns_swarm --agents 4 --iterations 27 --rate 4mbit 3mbit off`.\n")


def run(agents: int = 4, iterations: int = 27, codecs: tuple[str, ...] = ("none", "shred", "lstm-fflh"),
        rates: tuple[str, ...] = ("4mbit", "3mbit", "off"), duration_s: float = 30.0, out: Path = Path("results/netns"),
        horizon: int = 20, seed: int = 0, burst: str = "4kb", latency: str = "50ms", nice: int = 0,
        fallback_models: Path | None = QUICK_MODELS, log: Callable[[str], None] = print) -> list[dict]:
    """Runs every codec at every rate across one namespace topology; returns the table rows (also written)."""
    if os.geteuid() != 0:
        raise PermissionError("netns swarm needs root (ip netns, tc)")
    for rate in rates:
        rate_bits_per_s(rate)
    out = Path(out)
    rows: list[dict] = []
    notes: list[str] = []
    chosen = []
    for codec in codecs:
        found = codec_models(codec, fallback_models)
        if found is None:
            notes.append(f"{codec}: not installed (neither models/ nor {fallback_models}); skipped.")
            log(notes[-1])
        else:
            chosen.append((codec, *found))
            if codec != "none":
                notes.append(bundle_note(codec, found[0], found[1]))
    with Topology(agents, burst=burst, latency=latency) as net:
        for rate in rates:
            net.shape(rate)
            for codec, models, label in chosen:
                run_dir = out / "runs" / f"{codec}-N{agents}-p{iterations}-{rate}"
                shutil.rmtree(run_dir, ignore_errors=True)  # this run's own folder from an earlier run
                options = SwarmOptions(agents=agents, horizon=horizon, iterations=iterations, duration_s=duration_s,
                                       codec=codec, seed=seed, models=models, mode="realtime", out=run_dir,
                                       metrics=False, log_level="warning", start_timeout_s=90.0)
                log(f"{codec} at {rate}: running {duration_s:g} s (load {os.getloadavg()[0]:.2f})")
                try:
                    summary = run_one(net, options, nice)
                except RuntimeError as err:
                    notes.append(f"{codec} at {rate}: failed: {err}")
                    log(notes[-1])
                    continue
                summary["run_dir"] = str(run_dir)
                (run_dir / "netns_summary.json").write_text(json.dumps({**summary, "rate": rate, "models": label}))
                rows.append(table_row(summary, rate, label))
                log(f"  info received {rows[-1]['info_received_pct']} % "
                    f"({rows[-1]['info_received_per_agent_pct']}), value {rows[-1]['final_value_function']}")
                write_tables(rows, out, notes)
    notes.append(f"tbf burst {burst}, latency {latency} on every veth end; nice {nice} for the swarm processes; "
                 f"{os.cpu_count()} cores; load = 1-minute load average before/after each run; "
                 f"{duration_s:g} s per run, seed {seed}; finished {time.strftime('%Y-%m-%d %H:%M %Z')}.")
    write_tables(rows, out, notes)
    return rows


def cli(argv: list[str] | None = None) -> int:
    """`python -m tools.netns_swarm ...`: runs the experiment; returns the exit code."""
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_inside"]:
        return _inside(argv[1:])
    p = argparse.ArgumentParser(allow_abbrev=False, prog="python -m tools.netns_swarm", description=__doc__.splitlines()[0])
    p.add_argument("--agents", type=int, default=4)
    p.add_argument("--iterations", type=int, default=27, help="p_bar, iterations per time step")
    p.add_argument("--horizon", type=int, default=20)
    p.add_argument("--codecs", nargs="+", default=["none", "shred", "lstm-fflh"])
    p.add_argument("--rate", nargs="+", default=["4mbit", "3mbit", "off"], help="tc rates, e.g. 2mbit 500kbit; `off`: unshaped")
    p.add_argument("--burst", default="4kb", help="tbf bucket size")
    p.add_argument("--latency", default="50ms", help="tbf: longest a packet may wait before it is dropped")
    p.add_argument("--duration-s", type=float, default=30.0, help="simulated seconds per run (realtime: wall seconds)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--nice", type=int, default=0, help="niceness of the swarm processes (e.g. -5)")
    p.add_argument("--models-fallback", default=str(QUICK_MODELS),
                   help="bundles used for codecs models/ does not have (labelled quick-trained)")
    p.add_argument("--out", default="results/netns")
    p.add_argument("--cleanup", action="store_true", help=f"only delete leftover {PREFIX}* namespaces and exit")
    p.add_argument("--tables-only", action="store_true",
                   help="only rebuild netns.csv/.md from every run folder in <out>/runs (no root)")
    args = p.parse_args(argv)
    if args.tables_only:
        rows, notes = rows_from_runs(Path(args.out))
        write_tables(rows, Path(args.out), notes)
        print((Path(args.out) / "netns.md").read_text())
        return 0 if rows else 1
    if os.geteuid() != 0:
        print("netns swarm: needs root (ip netns, tc)", file=sys.stderr)
        return 2
    if args.cleanup:
        print(f"deleted: {' '.join(cleanup()) or 'nothing'}", file=sys.stderr)
        return 0
    try:
        for rate in args.rate:
            rate_bits_per_s(rate)
    except ValueError as err:
        print(f"netns swarm: {err}", file=sys.stderr)
        return 2
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _raise_interrupt)  # so the finally blocks tear the network down
    try:
        rows = run(args.agents, args.iterations, tuple(args.codecs), tuple(args.rate), args.duration_s, Path(args.out),
                   args.horizon, args.seed, args.burst, args.latency, args.nice, Path(args.models_fallback),
                   log=lambda msg: print(msg, file=sys.stderr, flush=True))
    except KeyboardInterrupt:
        print("netns swarm: interrupted; network torn down", file=sys.stderr)
        return 130
    print((Path(args.out) / "netns.md").read_text())
    return 0 if rows else 1


if __name__ == "__main__":
    configure_core()
    sys.exit(cli())
