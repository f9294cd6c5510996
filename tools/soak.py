"""`make soak` (`python -m tools.soak --seconds 1800`): a secured 4-agent SHRED swarm run after run through faults.

    SOAK_S=600 make soak                                   # 10 minutes; the last stdout line is one JSON object
    .venv/bin/python -m tools.soak --seconds 90 --seed 3   # a short one (needs root: one agent has its own netns)

Back-to-back realtime runs (`--run-s` each) of `dmpc swarm`'s processes (router, metrics, simulator, 4 SHRED
agents) on the secured bus of a fresh `dmpc secure init`, with a real Prometheus scraping them under the alert
rules of deploy/prometheus/alerts.yml. A fault schedule drawn from `--seed` is injected from outside the processes:

    router_kill        SIGKILL to the router, started again on the same port 2 s later (its host restarting)
    agent_kill         SIGKILL to agent 1, started again 2 s later with its flags (a restart policy, `dmpc fleet`)
    link_down          agent 3 lives in a network namespace of its own behind a veth pair: `ip link set down`,
                       5-30 s, then up
    simulator_restart  SIGKILL to the simulator in the middle of a run, started again 2 s later with its flags
                       but a fresh --run-id (with the same one it replaces the earlier runs' records)
    disk_full          the swarm's folder (the metrics service's records; not the logs) is a 64 MB tmpfs: a
                       file fills it for 5-30 s, then is deleted
    codec_server_down  the live trainer is asked to train (a `train` request as the launcher) and the codec server
                       is stopped (SIGKILL) at once, for 20-75 s: the trainer publishes its version while no
                       server listens, and must get it stored once the server is back
    garbage            a client holding a valid identity (agent 2's certificate and password, as a compromised
                       robot would) puts bursts of random bytes, well-formed msgpack of the wrong shape and 1 MB
                       payloads on the keys agent 2 may publish (plan, input, stats)

Every service that is down and not held down by a fault is started again after 2 s (compose's
`restart: unless-stopped`); `restarts` in the result counts them.

Figures come from outside the processes too: the run records the metrics service writes (every step recorded,
or missing inputs named per step), /proc (RSS and open file descriptors of every service every 10 s) and
Prometheus's alerts API. Results go to build/soak/<stamp>/: samples.csv, faults.jsonl, alerts.jsonl, result.json,
swarm/ (the run folders and logs), prometheus/. A failed or interrupted soak still writes them and prints its JSON.

Local processes, not compose: no image build (a soak starts in seconds and runs in CI as it is), every fault is a
signal, an `ip link` or a file outside the process it hits, and /proc sees every service's memory directly; compose
would put a container runtime's restart logic and cgroup accounting between the fault and the figure.

Why one module of about 700 lines: it is one experiment that is run and read as one, like tools/netns_swarm.py;
its pure half (schedule, step slots, recovery, growth, the result) is on top and tested on its own
(tests/test_soak.py), the processes, the namespace and Prometheus below.

Each fault kind has the alerts that must fire for it (EXPECTED_ALERTS); a fault's alerts count as resolved once none
of them fires any more before the next fault. Restarts are counted twice: by the soak's supervisor, and as Prometheus
saw them (`changes(process_start_time_seconds[...])` of the scraped services: agents, metrics, codec server, trainer).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import random
import signal
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from dataclasses import asdict, dataclass, field
from pathlib import Path

from commands.swarm import REPO, Swarm, SwarmOptions, free_port, terminate, wait_for_port
from dmpc.formation import DT_S
from services.common.environment import configure_core

KINDS = ("router_kill", "agent_kill", "link_down", "garbage", "simulator_restart", "disk_full", "codec_server_down")
DISK_MB = 64  # the tmpfs the metrics service (and the logs) write to; disk_full fills it
KILLED_AGENT, GARBAGE_IDENTITY, NETNS_AGENT = 1, 2, 3
KILLS = {"router_kill": "router", "agent_kill": f"agent-{KILLED_AGENT}", "simulator_restart": "simulator",
         "codec_server_down": "codec-server"}
# The alerts that must fire for each kind of fault (deploy/prometheus/alerts.yml): a restart seen by Prometheus, the
# records lost while the bus was down, the unfinished run, the full disk, the garbage, the version not served.
EXPECTED_ALERTS = {"router_kill": ("DmpcStepsLost",), "agent_kill": ("DmpcServiceRestarted",),
                   "link_down": (f"DmpcAgentSilent:{NETNS_AGENT}",), "simulator_restart": ("DmpcRunUnfinished",),
                   "disk_full": ("DmpcRecordWriteFailing",), "garbage": ("DmpcInvalidMessages",),
                   "codec_server_down": ("DmpcCodecVersionUnconfirmed", "DmpcServiceRestarted")}
TRAIN_SECONDS = 15.0  # the live trainer's time box in the soak (codec_server_down asks it to train)
RESTART_DELAY_S = 2.0
MAX_RESTARTS = 100  # per service: a crash loop stops being restarted (and shows in `restarts`)
SAMPLE_EVERY_S = 10.0
RESTART_SETTLE_S = 30.0
ALERTS_EVERY_S = 5.0
END_WAIT_S = 150.0  # the longest alert window (DmpcServiceRestarted: 2 min) and an evaluation
PREFIX = "dmpcsoak-"


@dataclass(frozen=True)
class Fault:
    """One scheduled fault: at at_s seconds into the soak, undone (restart, link up) after duration_s."""

    kind: str
    at_s: float
    duration_s: float


def fault_schedule(seed: int, soak_s: float, kinds: tuple[str, ...] = KINDS, first_s: float = 40.0,
                   gap_s: float = 60.0, tail_s: float = 45.0) -> list[Fault]:
    """Returns the faults of a soak: one every ~gap_s from first_s, each undone tail_s before the end, the kinds in a
    shuffled order per round so each kind comes once per len(kinds) faults; link_down and disk_full last 5-30 s,
    codec_server_down 60-75 s (each less if the gap is shorter), kills are undone after RESTART_DELAY_S."""
    rng = random.Random(seed)
    faults: list[Fault] = []
    order: list[str] = []
    at = first_s
    for _ in range(10_000):  # bounded: at most one fault per gap_s
        if at > soak_s - tail_s:
            break
        if not order:
            order = list(kinds)
            rng.shuffle(order)
        kind = order.pop()
        if kind in ("link_down", "disk_full"):
            duration = rng.uniform(5.0, max(5.0, min(30.0, gap_s - 10.0)))
        elif kind == "codec_server_down":  # the trainer publishes while it is down; 30 s more fire the alert
            shortest = max(5.0, min(60.0, gap_s - 10.0))
            duration = rng.uniform(shortest, max(shortest, min(75.0, gap_s - 10.0)))
        elif kind in KILLS:
            duration = RESTART_DELAY_S
        else:
            duration = 0.0
        if at + duration > soak_s - tail_s:
            break
        faults.append(Fault(kind, round(at, 1), round(duration, 1)))
        at += gap_s * rng.uniform(0.85, 1.15)
    return faults


@dataclass
class Slot:
    """One time step of one run as the record shows it: when it was due, and whether every input came."""

    run: str
    t: int
    wall_s: float
    recorded: bool
    full: bool


def read_run(folder: Path) -> dict:
    """Returns what one run folder's record.jsonl says: start, step lines, lost lines, summary (None if the record
    stops)."""
    start, steps, lost, summary = None, [], [], None
    for line in (folder / "record.jsonl").read_text().splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:  # a torn last line
            continue
        match entry.get("type"):
            case "start":
                start = entry
            case "step":
                steps.append(entry)
            case "lost":
                lost.append(entry)
            case "summary":
                summary = entry
    return {"run": folder.name, "start": start, "steps": steps, "lost": lost, "summary": summary}


def slots(run: dict, until_s: float) -> list[Slot]:
    """Returns every step slot of a run that was due before until_s (wall time, realtime: started_s + t dt),
    recorded or not: a planned step missing from the record is a slot that was not recorded."""
    start = run["start"]
    if start is None:
        return []
    recorded = {s["t"]: s for s in run["steps"]}
    planned = int(start["steps"])
    out = []
    for t in range(planned):
        wall = float(start["started_s"]) + t * float(start.get("dt_s", DT_S))
        if wall >= until_s:
            break
        step = recorded.get(t)
        out.append(Slot(run["run"], t, wall, step is not None, step is not None and not step["missing"]))
    return out


def recovery(at_wall: float, end_wall: float, timeline: list[Slot]) -> tuple[float | None, int]:
    """Returns (seconds from the fault to the first full step due after the fault was undone, or None if none came;
    steps from the fault until then that were not full: missing from the record or with inputs missing)."""
    ordered = sorted(timeline, key=lambda s: s.wall_s)
    first_full = next((s.wall_s for s in ordered if s.full and s.wall_s >= end_wall), None)
    stop = first_full if first_full is not None else math.inf
    lost = sum(1 for s in ordered if at_wall <= s.wall_s < stop and not s.full)
    return (None if first_full is None else round(first_full - at_wall, 2)), lost


def record_complete(run: dict) -> bool:
    """Returns whether a run's record accounts for every step it played: a summary line, and each of the steps
    0..n-1 once, as a step line or as a lost line with its cause (n = the summary's steps and steps_lost)."""
    if run["summary"] is None:
        return False
    ts = [s["t"] for s in run["steps"]] + [x["t"] for x in run.get("lost", []) if x.get("cause")]
    played = int(run["summary"]["steps"]) + int(run["summary"].get("steps_lost", 0))
    return sorted(ts) == list(range(played))


def started_of_records(folder: Path) -> dict[str, float]:
    """Returns {run folder name: started_s of its record's start line} of every record under folder."""
    out = {}
    for path in Path(folder).glob("*/record.jsonl"):
        with open(path) as f:
            first = f.readline()
        try:
            out[path.parent.name] = float(json.loads(first)["started_s"])
        except (ValueError, KeyError, TypeError):
            continue
    return out


def overwritten_records(before: dict[str, float], after: dict[str, float]) -> list[str]:
    """Returns the run folders whose record was replaced by another run's (or deleted) since `before`."""
    return sorted(name for name, started in before.items() if after.get(name) != started)


def fresh_run_id(args: list[str], run_id: str) -> list[str]:
    """Returns the simulator's flags with --run-id run_id. Started again with the same flags, it numbers its runs
    from <run id>-0 again and the metrics service writes over their records (the xfail test in tests/test_soak.py),
    so the soak would lose the figures of everything before the restart."""
    k = args.index("--run-id")
    return [*args[:k + 1], run_id, *args[k + 2:]]


def growth(samples: list[dict], warmup_s: float) -> tuple[dict, dict]:
    """Returns ({service: RSS growth in % after warm-up}, {service: open fds growth}) from /proc samples
    (elapsed_s, service, pid, rss_kb, fds): of each service's longest-lived process, last sample after warm-up
    against the first one; None where fewer than two samples are after warm-up. A restarted process warms up too:
    its samples count from RESTART_SETTLE_S after its first (its clients reconnect meanwhile)."""
    rss, fds = {}, {}
    born: dict[int, float] = {}
    for s in samples:
        born.setdefault(int(s["pid"]), float(s["elapsed_s"]))
    for service in sorted({s["service"] for s in samples}):
        by_pid: dict[int, list[dict]] = {}
        for s in samples:
            pid, at = int(s["pid"]), float(s["elapsed_s"])
            if s["service"] == service and at >= warmup_s and (born[pid] <= 0.0 + SAMPLE_EVERY_S
                                                               or at >= born[pid] + RESTART_SETTLE_S):
                by_pid.setdefault(pid, []).append(s)
        longest = max(by_pid.values(), key=len, default=[])
        if len(longest) < 2:
            rss[service] = fds[service] = None
            continue
        first, last = longest[0], longest[-1]
        rss[service] = round(100.0 * (int(last["rss_kb"]) - int(first["rss_kb"])) / max(1, int(first["rss_kb"])), 2)
        fds[service] = int(last["fds"]) - int(first["fds"])
    return rss, fds


def warmup_s(soak_s: float) -> float:
    """Returns the warm-up excluded from the growth figures: 5 minutes, or the first third of a short soak."""
    return 300.0 if soak_s >= 900.0 else soak_s / 3.0


def run_windows(run: dict, until_s: float) -> tuple[float, float] | None:
    """Returns (start, end) wall seconds of a run (end: its last step due, or until_s if cut)."""
    start = run["start"]
    if start is None:
        return None
    begin = float(start["started_s"])
    return begin, min(until_s, begin + int(start["steps"]) * float(start.get("dt_s", DT_S)))


ALERT_WINDOW_S = 90.0  # after a fault is undone, its alerts have this long to fire (a `for: 30s`, 1-min windows)


def _matches(alert: str, expected: str) -> bool:
    """Returns whether a firing alert ("Name:who") is the expected one ("Name", any who, or "Name:who")."""
    return alert == expected or ":" not in expected and alert.partition(":")[0] == expected


def alert_outcome(expected: list[str], at_s: float, end_s: float, seen: list[tuple[float, list[str]]]) -> dict:
    """Returns, for one fault at at_s (undone at end_s), from the alerts seen firing ([(elapsed_s, ["Name:who"])]):
    for each expected alert, the seconds after the fault it was first seen firing (up to ALERT_WINDOW_S after the fault
    was undone) and the seconds after the fault it was first seen no longer firing after that (None: not seen)."""
    out = {}
    for want in expected:
        fired = next((at for at, names in seen if at_s <= at <= end_s + ALERT_WINDOW_S
                      and any(_matches(a, want) for a in names)), None)
        resolved = None if fired is None else next(
            (at for at, names in seen if at > fired and not any(_matches(a, want) for a in names)), None)
        out[want] = {"fired_s": None if fired is None else round(fired - at_s, 1),
                     "resolved_s": None if resolved is None else round(resolved - at_s, 1)}
    return out


def analyse(runs: list[dict], faults: list[dict], samples: list[dict], soak_s: float, t0_wall: float,
            end_wall: float, alerts_not_resolved: list[str] | None, notes: list[str]) -> dict:
    """Returns the soak's result object (the JSON line) from the run records, the faults done and the samples."""
    timeline = [slot for run in runs for slot in slots(run, end_wall)]
    fault_rows, windows = [], []
    for f in faults:
        at, end = t0_wall + f["at_s"], t0_wall + f["at_s"] + f["duration_s"]
        rec_s, lost = recovery(at, end, timeline)
        if f["kind"] == "codec_server_down":  # the runs go on without it: recovered once the new version is stored
            rec_s = f.get("version_stored_s")
        row = {"kind": f["kind"], "at_s": f["at_s"], "duration_s": f["duration_s"], "recovery_s": rec_s,
               "steps_lost": lost, "alerts_fired": f.get("alerts_fired", []), "alerts": f.get("alerts", {})}
        row.update({k: f[k] for k in ("version", "version_stored_s") if k in f})
        if f.get("version"):  # the first run every agent played with the new version
            adopted = [float(r["start"]["started_s"]) for r in runs if r["summary"] and r["start"]
                       and all((v or 0) >= f["version"] for v in r["summary"].get("codec_version_per_agent") or [None])]
            row["version_adopted_s"] = round(min(adopted) - at, 1) if adopted else None
        fault_rows.append(row)
        windows.append((at, at + (rec_s if rec_s is not None else math.inf) + 1.0))
    completed = [r for r in runs if r["summary"] and r["summary"].get("reason") == "finished"]
    untouched, untouched_done, cut = 0, 0, 0
    for run in runs:
        window = run_windows(run, end_wall)
        if window is None:
            continue
        planned_end = float(run["start"]["started_s"]) + int(run["start"]["steps"]) * DT_S
        if planned_end > end_wall and not (run["summary"] and run["summary"].get("reason") == "finished"):
            cut += 1  # the soak ended during it
            continue
        if any(a < window[1] and window[0] < b for a, b in windows):
            continue
        untouched += 1
        untouched_done += run in completed
    rss, fds = growth(samples, warmup_s(soak_s))
    info = [round(float(r["summary"]["info_received"]), 4) if r["summary"] else None for r in runs]
    return {"soak_s": soak_s, "runs_attempted": len(runs), "runs_completed": len(completed), "runs_cut_by_end": cut,
            "runs_untouched": untouched,
            "untouched_completed_pct": round(100.0 * untouched_done / untouched, 1) if untouched else None,
            "records_complete": bool(runs) and all(record_complete(r) for r in runs if r["summary"] is not None)
            and all(r["summary"] is not None for r in runs),
            "records_incomplete": [r["run"] for r in runs if not record_complete(r)],
            "info_received_per_run": info, "faults": fault_rows, "rss_growth_pct": rss, "fd_growth": fds,
            "warmup_s": warmup_s(soak_s), "alerts_not_resolved": alerts_not_resolved,
            "alerts_not_fired": [f"{k}:{f['kind']}:{name}" for k, f in enumerate(fault_rows, 1)
                                 for name, a in f["alerts"].items() if a["fired_s"] is None],
            "alerts_fired_not_resolved": [f"{k}:{f['kind']}:{name}" for k, f in enumerate(fault_rows, 1)
                                          for name, a in f["alerts"].items()
                                          if a["fired_s"] is not None and a["resolved_s"] is None],
            "notes": notes}


def markdown_table(result: dict) -> str:
    """Returns the per-fault table of a result (docs/RELIABILITY.md): recovery time, steps lost, the fault's own alerts
    (seconds from the fault to firing and to resolved) and every alert that fired."""
    lines = ["| # | fault | at (s) | lasted (s) | recovery (s) | steps lost | its alerts: fired, resolved (s) | "
             "alerts fired |", "|---|---|---|---|---|---|---|---|"]
    for k, f in enumerate(result["faults"], 1):
        recovered = "no full step after it" if f["recovery_s"] is None else f"{f['recovery_s']:.2f}"
        by_name: dict[str, list[str]] = {}
        for alert in f.get("alerts_fired", []):  # "DmpcInfoReceivedLow:2" -> DmpcInfoReceivedLow (2, ...)
            name, _, who = alert.partition(":")
            by_name.setdefault(name, []).append(who)
        alerts = "; ".join(f"{name} ({', '.join(who)})" for name, who in by_name.items()) or "-"
        own = "; ".join(f"{name.partition(':')[0]} {_s(a['fired_s'])}, {_s(a['resolved_s'])}"
                        for name, a in f.get("alerts", {}).items()) or "-"
        lines.append(f"| {k} | {f['kind']} | {f['at_s']:.1f} | {f['duration_s']:.1f} | {recovered} | "
                     f"{f['steps_lost']} | {own} | {alerts} |")
    return "\n".join(lines) + "\n"


def _s(seconds: float | None) -> str:
    return "never" if seconds is None else f"{seconds:.0f}"


def log(message: str) -> None:
    print(f"soak: {message}", file=sys.stderr, flush=True)


def _sh(*cmd: str, check: bool = True) -> str:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=20)
    if check and done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {done.stderr.strip()}")
    return done.stdout


@dataclass
class AgentNetns:
    """A network namespace for one agent and a veth pair to the host (a /30 of 10.79.0.0/16 no one else routes)."""

    tag: int = field(default_factory=lambda: os.getpid() % 250)

    @property
    def name(self) -> str:
        return f"{PREFIX}{self.tag}"

    @property
    def host_dev(self) -> str:
        return f"dsoak{self.tag}h"

    host_ip = property(lambda self: f"10.79.{self.tag}.1")
    inner_ip = property(lambda self: f"10.79.{self.tag}.2")

    def up(self) -> AgentNetns:
        """Creates the namespace and the link; returns self (tears down and raises on failure)."""
        try:
            _sh("ip", "netns", "add", self.name)
            _sh("ip", "-n", self.name, "link", "set", "lo", "up")
            _sh("ip", "link", "add", self.host_dev, "type", "veth", "peer", "name", "dsoak", "netns", self.name)
            _sh("ip", "addr", "add", f"{self.host_ip}/30", "dev", self.host_dev)
            _sh("ip", "link", "set", self.host_dev, "up")
            _sh("ip", "-n", self.name, "addr", "add", f"{self.inner_ip}/30", "dev", "dsoak")
            _sh("ip", "-n", self.name, "link", "set", "dsoak", "up")
        except BaseException:
            self.down()
            raise
        return self

    def link(self, up: bool) -> None:
        _sh("ip", "link", "set", self.host_dev, "up" if up else "down")

    def down(self) -> None:
        """Kills what is left inside, deletes the namespace (and with it both veth ends)."""
        for pid in _sh("ip", "netns", "pids", self.name, check=False).split():
            try:
                os.kill(int(pid), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass
        _sh("ip", "netns", "del", self.name, check=False)
        _sh("ip", "link", "del", self.host_dev, check=False)


@dataclass
class SmallDisk:
    """A tmpfs of DISK_MB mounted at `mount` for the swarm's folder (records and logs); `fill` leaves it no byte."""

    mount: Path

    def up(self) -> SmallDisk:
        self.mount.mkdir(parents=True, exist_ok=True)
        _sh("mount", "-t", "tmpfs", "-o", f"size={DISK_MB}m,mode=0755", "tmpfs", str(self.mount))
        return self

    @property
    def filler(self) -> Path:
        return self.mount / "filler"

    def fill(self) -> int:
        """Writes a file until the disk is full; returns its size in bytes (bounded by the disk's size)."""
        chunk = b"\0" * (1 << 20)
        with open(self.filler, "wb", buffering=0) as f:
            for size in (1 << 20, 4096, 1):
                for _ in range(DISK_MB + 4 if size == 1 << 20 else 512):
                    try:
                        f.write(chunk[:size])
                    except OSError:
                        break
        return self.filler.stat().st_size

    def free(self) -> None:
        self.filler.unlink(missing_ok=True)

    def down(self, keep: Path) -> None:
        """Copies what the swarm wrote to `keep`, then unmounts."""
        import shutil

        self.free()
        if (self.mount / "swarm").exists():
            shutil.copytree(self.mount / "swarm", keep, dirs_exist_ok=True, ignore=shutil.ignore_patterns("logs"))
        _sh("umount", str(self.mount), check=False)


class SoakSwarm(Swarm):
    """A secured `Swarm` whose agent NETNS_AGENT runs in its own namespace, the router listening on both sides."""

    def __init__(self, options: SwarmOptions, net: AgentNetns | None):
        super().__init__(options)
        self.net = net

    def _spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        self.args[name] = args  # as Swarm made them: respawn passes them back here
        if self.net is not None and name == "router":
            args = [*args[:-1], f"{args[-1]},tls/{self.net.host_ip}:{self.router_port}"]
        if self.net is not None and name == f"agent-{NETNS_AGENT}":
            args = [a if a != self.endpoint else f"tls/{self.net.host_ip}:{self.router_port}" for a in args]
            args = [*args, "--metrics-host", self.net.inner_ip]
        prefix = ["ip", "netns", "exec", self.net.name] if self.net is not None and name == f"agent-{NETNS_AGENT}" else []
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}
        env.setdefault("OMP_NUM_THREADS", "1")
        with open(self.out / "logs" / f"{name}.log", "a") as out:
            proc = subprocess.Popen([*prefix, sys.executable, *args], stdout=out, stderr=subprocess.STDOUT, env=env,
                                    start_new_session=True, cwd=str(REPO))
        self.procs[name] = proc
        return proc


def proc_sample(pid: int) -> tuple[int, int] | None:
    """Returns (RSS in kB, open file descriptors) of a process from /proc, None if it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        rss = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:"))
        return rss, len(os.listdir(f"/proc/{pid}/fd"))
    except (OSError, StopIteration, ValueError):
        return None


def garbage_burst(swarm: Swarm, seed: int, count: int = 300, oversize: int = 10) -> int:
    """Puts count malformed and `oversize` 1 MB messages as GARBAGE_IDENTITY on its own keys; returns how many."""
    import msgpack
    import zenoh

    from schemas import keys

    rng = random.Random(seed)
    name = swarm.options.swarm
    targets = [keys.plan_key(name, GARBAGE_IDENTITY), keys.input_key(name, GARBAGE_IDENTITY),
               keys.stats_key(name, GARBAGE_IDENTITY)]
    shapes = [lambda: rng.randbytes(rng.randint(0, 300)),
              lambda: msgpack.packb([rng.randint(-9, 9) for _ in range(rng.randint(0, 12))]),
              lambda: msgpack.packb({"agent": GARBAGE_IDENTITY, "t": -1, "plan": "x" * rng.randint(0, 99)}),
              lambda: msgpack.packb([GARBAGE_IDENTITY, 2**64 - 1, float("nan"), -2**63, b"\xff" * 40])]
    sent = 0
    with zenoh.open(swarm.client_config(f"agent-{GARBAGE_IDENTITY}")) as session:
        pubs = [session.declare_publisher(k) for k in targets]
        for i in range(count + oversize):
            payload = rng.randbytes(1 << 20) if i >= count else rng.choice(shapes)()
            pubs[i % len(pubs)].put(payload)
            sent += 1
            if i % 50 == 49:
                time.sleep(0.01)  # a burst, not a flood that only measures the router's queue
    return sent


class Prometheus:
    """A real Prometheus server (Debian's) scraping the swarm under deploy/prometheus/alerts.yml."""

    def __init__(self, folder: Path, targets: dict[str, list[str]]):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        folder.mkdir(parents=True, exist_ok=True)
        jobs = "".join(f"  - job_name: {job}\n    static_configs:\n      - targets: {json.dumps(t)}\n"
                       for job, t in targets.items())
        (folder / "prometheus.yml").write_text(
            "global:\n  scrape_interval: 5s\n  scrape_timeout: 4s\n  evaluation_interval: 5s\n"
            f"rule_files: [{json.dumps(str(REPO / 'deploy' / 'prometheus' / 'alerts.yml'))}]\n"
            f"scrape_configs:\n{jobs}")
        binary = "/usr/bin/prometheus" if Path("/usr/bin/prometheus").exists() else "prometheus"
        with open(folder / "prometheus.log", "a") as out:
            self.proc = subprocess.Popen([binary, f"--config.file={folder / 'prometheus.yml'}",
                                          f"--storage.tsdb.path={folder / 'tsdb'}",
                                          f"--web.listen-address=127.0.0.1:{self.port}"],
                                         stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        if not wait_for_port(self.port, 30.0):
            raise RuntimeError(f"prometheus did not listen; see {folder}/prometheus.log")

    def alerts(self) -> list[dict]:
        """Returns the alerts Prometheus holds now (pending and firing)."""
        with urllib.request.urlopen(f"{self.url}/api/v1/alerts", timeout=5) as r:
            return json.load(r)["data"]["alerts"]

    def query(self, expr: str) -> list[dict]:
        """Returns the instant vector of a PromQL expression ([{"metric": labels, "value": [t, "v"]}])."""
        url = f"{self.url}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
        with urllib.request.urlopen(url, timeout=10) as r:
            return json.load(r)["data"]["result"]

    def stop(self) -> None:
        terminate([self.proc], grace_s=10.0)


def alert_names(alerts: list[dict], state: str = "firing") -> list[str]:
    return sorted({f"{a['labels'].get('alertname')}:{a['labels'].get('agent', a['labels'].get('instance', ''))}"
                   for a in alerts if a.get("state") == state})


def stored_version(folder: Path) -> int:
    """Returns the newest version the codec server stored under folder (<versions>/<codec>/<v>/), 0 if none."""
    return max((int(p.parent.name) for p in folder.glob("*/manifest.json") if p.parent.name.isdigit()), default=0)


def train_request(swarm: Swarm) -> None:
    """Puts a `train` request for the swarm's codec as the launcher (the identity that may ask for training)."""
    import zenoh

    from schemas import keys, wire
    from schemas.codec import TrainRequest

    with zenoh.open(swarm.client_config("launcher")) as session:
        session.put(keys.train_key(swarm.options.swarm), wire.encode(TrainRequest(codec=swarm.options.codec)))


def _raise_interrupt(*_) -> None:
    raise KeyboardInterrupt


class Soak:
    """One soak: credentials, namespace, swarm, Prometheus, the fault loop, the figures; `run()` returns the result."""

    def __init__(self, soak_s: float, seed: int, out: Path, run_s: float = 30.0, iterations: int = 3,
                 kinds: tuple[str, ...] = KINDS, gap_s: float | None = None, first_s: float | None = None,
                 prometheus: bool = True):
        self.soak_s, self.seed, self.out, self.run_s, self.iterations = soak_s, seed, out, run_s, iterations
        self.notes: list[str] = []
        self.root = os.geteuid() == 0
        if "link_down" in kinds and not self.root:
            kinds = tuple(k for k in kinds if k not in ("link_down", "disk_full"))
            self.notes.append("link_down and disk_full skipped: need root (ip netns, mount)")
        self.kinds = kinds
        self.disk: SmallDisk | None = None
        gap = gap_s if gap_s is not None else max(12.0, min(90.0, soak_s / 12.0))
        first = first_s if first_s is not None else min(40.0, soak_s / 5.0)
        self.schedule = fault_schedule(seed, soak_s, kinds, first, gap, tail_s=min(45.0, soak_s / 6.0))
        self.use_prometheus = prometheus
        self.done: list[dict] = []
        self.samples: list[dict] = []
        self.alerts_seen: list[tuple[float, list[str]]] = []
        self.t0 = 0.0
        self.t0_wall = 0.0
        self.held: set[str] = set()  # services a fault keeps down
        self.fault_killed: set[str] = set()  # down because a fault killed them (not a failed restart)
        self.restarts: dict[str, int] = {}
        self.last_start: dict[str, float] = {}
        self.noted: set[str] = set()
        self.records_seen: dict[str, float] = {}  # run folder -> started_s of its record, when a fault came
        self.prometheus_restarts: dict[str, int] | None = None
        self.net: AgentNetns | None = None

    def run(self) -> dict:
        """Returns the result object; writes the results folder as it goes (also when it fails or is interrupted)."""
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "schedule.json").write_text(json.dumps([asdict(f) for f in self.schedule], indent=1))
        net = swarm = prom = disk = None
        alerts_left: list[str] | None = None
        try:
            net = self.net = AgentNetns().up() if self.root else None
            secrets_dir = self.out / "secrets"
            from commands.secure import init

            trainer = "codec_server_down" in self.kinds
            if "disk_full" in self.kinds:  # the metrics service's records on the small disk; the logs and the codec
                disk = self.disk = SmallDisk(self.out / "tmpfs").up()  # services' folders beside it (other disks)
                (disk.mount / "swarm").mkdir()
                for beside in ("logs", "codec-versions", "codec-trainer"):
                    (self.out / beside).mkdir(exist_ok=True)
                    (disk.mount / "swarm" / beside).symlink_to((self.out / beside).resolve())
            routers = ["tls/localhost:7447"] + ([f"tls/{net.host_ip}:7447"] if net else [])
            init("soak", 4, secrets_dir, routers, models=REPO / "models" if trainer else None)
            runs = 2 * math.ceil(self.soak_s / self.run_s) + 10  # never reached: the soak stops them at its end
            options = SwarmOptions(agents=4, codec="shred", mode="realtime", duration_s=self.run_s,
                                   iterations=self.iterations, runs=runs, secure=secrets_dir,
                                   out=(disk.mount if disk else self.out) / "swarm",
                                   log_level="warning", start_timeout_s=90.0, seed=self.seed, trainer=trainer,
                                   train_every=10**6, train_seconds=TRAIN_SECONDS,
                                   sample_every=3)  # enough plans for a training by the first fault
            swarm = SoakSwarm(options, net)
            swarm.start()
            self.t0, self.t0_wall = time.monotonic(), time.time()
            log(f"swarm up (router {swarm.endpoint}{', agent 3 in ' + net.name if net else ''}); "
                f"{len(self.schedule)} faults over {self.soak_s:g} s; results in {self.out}")
            if self.use_prometheus:
                try:
                    agents = [f"127.0.0.1:{p}" for p in swarm.agent_ports]
                    if net:
                        agents[NETNS_AGENT] = f"{net.inner_ip}:{swarm.agent_ports[NETNS_AGENT]}"
                    jobs = {"dmpc-agent": agents, "dmpc-metrics": [f"127.0.0.1:{swarm.metrics_port}"]}
                    if trainer:
                        jobs.update({"dmpc-codec-server": [f"127.0.0.1:{swarm.codec_server_port}"],
                                     "dmpc-trainer": [f"127.0.0.1:{swarm.trainer_port}"]})
                    prom = Prometheus(self.out / "prometheus", jobs)
                except (OSError, RuntimeError) as err:
                    self.notes.append(f"no Prometheus: {err}")
            self._loop(swarm, net, prom)
            if prom is not None:
                alerts_left = self._alerts_at_end(prom)
                self.prometheus_restarts = self._restarts_seen(prom, swarm)
        except KeyboardInterrupt:
            self.notes.append(f"interrupted at {time.monotonic() - self.t0:.0f} s")
            log(self.notes[-1])
        except (RuntimeError, OSError, ValueError, TimeoutError) as err:
            self.notes.append(f"failed: {err}")
            log(self.notes[-1])
        finally:
            end_wall = time.time()
            if swarm is not None:
                swarm.stop()
            if prom is not None:
                prom.stop()
            if net is not None:
                net.down()
            if disk is not None:
                disk.down(self.out / "swarm")
        if not self.use_prometheus:
            self.notes.append("no Prometheus: --no-prometheus")
        elif prom is None and not any(n.startswith("no Prometheus") for n in self.notes):
            self.notes.append("no Prometheus: the soak ended before it started")
        try:
            result = self._figures(end_wall, alerts_left)
        except (OSError, ValueError, KeyError, TypeError) as err:  # still one JSON line, with what went wrong
            self.notes.append(f"figures failed: {type(err).__name__}: {err}")
            result = analyse([], self.done, self.samples, self.soak_s, self.t0_wall, end_wall, alerts_left,
                             self.notes)
        (self.out / "result.json").write_text(json.dumps(result, indent=1) + "\n")
        return result

    def _loop(self, swarm: Swarm, net: AgentNetns | None, prom: Prometheus | None) -> None:
        pending = list(self.schedule)
        undo: list[tuple[float, Fault]] = []
        next_sample = next_alerts = 0.0
        faults_log = open(self.out / "faults.jsonl", "a")
        samples_file = open(self.out / "samples.csv", "a", newline="")
        samples = csv.DictWriter(samples_file, fieldnames=["elapsed_s", "service", "pid", "rss_kb", "fds"])
        samples.writeheader()
        alerts_log = open(self.out / "alerts.jsonl", "a")
        try:
            for _ in range(int(self.soak_s / 0.2) + 1000):  # bounded in count as well as in time
                now = time.monotonic() - self.t0
                if now >= self.soak_s:
                    break
                simulator = swarm.procs["simulator"]
                if simulator.poll() is not None and (simulator.returncode == 0 or "simulator" not in self.held
                                                     and self.restarts.get("simulator", 0) >= MAX_RESTARTS):
                    self.notes.append(f"simulator exited ({swarm.procs['simulator'].returncode}) at {now:.0f} s")
                    log(self.notes[-1])
                    break
                while pending and pending[0].at_s <= now:
                    fault = pending.pop(0)
                    undo.append((fault.at_s + fault.duration_s, fault))
                    self._inject(swarm, net, fault)
                    faults_log.write(json.dumps(self.done[-1]) + "\n")
                    faults_log.flush()
                for due, fault in [u for u in undo if u[0] <= now]:
                    undo.remove((due, fault))
                    self._undo(swarm, net, fault)
                self._supervise(swarm, now)
                self._watch_versions(swarm, now)
                if now >= next_sample:
                    next_sample = now + SAMPLE_EVERY_S
                    for name, proc in list(swarm.procs.items()):
                        got = proc_sample(proc.pid) if proc.poll() is None else None
                        if got:
                            row = {"elapsed_s": round(now, 1), "service": name, "pid": proc.pid, "rss_kb": got[0],
                                   "fds": got[1]}
                            self.samples.append(row)
                            samples.writerow(row)
                    samples_file.flush()
                    log(f"{now:5.0f} s: {len(self.done)}/{len(self.schedule)} faults, "
                        f"{len(list(swarm.out.glob('*/record.jsonl')))} runs begun")
                if prom is not None and now >= next_alerts:
                    next_alerts = now + ALERTS_EVERY_S
                    try:
                        firing = alert_names(prom.alerts())
                    except OSError:
                        firing = None
                    if firing is not None:
                        self.alerts_seen.append((now, firing))
                        alerts_log.write(json.dumps({"elapsed_s": round(now, 1), "firing": firing}) + "\n")
                        alerts_log.flush()
                time.sleep(0.2)
            for _, fault in undo:  # the soak ended inside a fault: undo it so the swarm can stop cleanly
                self._undo(swarm, net, fault)
        finally:
            faults_log.close()
            samples_file.close()
            alerts_log.close()

    def _inject(self, swarm: Swarm, net: AgentNetns | None, fault: Fault) -> None:
        log(f"{fault.at_s:5.0f} s: fault {fault.kind}" + (f" for {fault.duration_s:g} s" if fault.duration_s else ""))
        entry = {**asdict(fault), "done": True}
        entry["expect"] = list(EXPECTED_ALERTS.get(fault.kind, ()))
        if fault.kind == "agent_kill":  # the restart Prometheus must see is this agent's
            entry["expect"] = [f"DmpcServiceRestarted:127.0.0.1:{swarm.agent_ports[KILLED_AGENT]}"]
        if fault.kind == "codec_server_down":
            entry["expect"] = ["DmpcCodecVersionUnconfirmed", f"DmpcServiceRestarted:127.0.0.1:{swarm.codec_server_port}"]
            entry["version_before"] = stored_version(swarm.out / "codec-versions" / swarm.options.codec)
            try:  # the trainer trains now; its version comes while the codec server is down
                train_request(swarm)
            except Exception as err:  # noqa: BLE001 - a refused request is a figure, not the soak's end
                entry["error"] = f"{type(err).__name__}: {err}"
        if fault.kind in KILLS:
            for name, started in started_of_records(swarm.out).items():  # the first run that wrote each folder
                self.records_seen.setdefault(name, started)
            self.held.add(KILLS[fault.kind])
            self.fault_killed.add(KILLS[fault.kind])
            swarm.kill(KILLS[fault.kind])
        elif fault.kind == "link_down" and net is not None:
            net.link(False)
        elif fault.kind == "disk_full" and self.disk is not None:
            entry["filled_bytes"] = self.disk.fill()
        elif fault.kind == "garbage":
            try:
                entry["messages"] = garbage_burst(swarm, self.seed + len(self.done))
            except Exception as err:  # noqa: BLE001 - a refused burst is a figure, not the soak's end
                entry["error"] = f"{type(err).__name__}: {err}"
        self.done.append(entry)

    def _undo(self, swarm: Swarm, net: AgentNetns | None, fault: Fault) -> None:
        if fault.kind in KILLS:  # the supervisor starts it again
            self.held.discard(KILLS[fault.kind])
        elif fault.kind == "link_down" and net is not None:
            net.link(True)
        elif fault.kind == "disk_full" and self.disk is not None:
            self.disk.free()

    def _watch_versions(self, swarm: Swarm, now: float) -> None:
        """Returns nothing; notes when the version a codec_server_down fault waits for is stored by the codec server."""
        for entry in self.done:
            if entry["kind"] == "codec_server_down" and "version_stored_s" not in entry and "version_before" in entry:
                latest = stored_version(swarm.out / "codec-versions" / swarm.options.codec)
                if latest > entry["version_before"]:
                    entry["version"], entry["version_stored_s"] = latest, round(now - entry["at_s"], 1)
                    log(f"{now:5.0f} s: {swarm.options.codec}@{latest} stored by the codec server")

    def _restarts_seen(self, prom: Prometheus, swarm: Swarm) -> dict[str, int] | None:
        """Returns {service: restarts Prometheus saw over the soak} (changes of process_start_time_seconds)."""
        names = {f"127.0.0.1:{p}": f"agent-{i}" for i, p in enumerate(swarm.agent_ports)}
        if self.net is not None:
            names[f"{self.net.inner_ip}:{swarm.agent_ports[NETNS_AGENT]}"] = f"agent-{NETNS_AGENT}"
        names.update({f"127.0.0.1:{swarm.metrics_port}": "metrics", f"127.0.0.1:{swarm.codec_server_port}": "codec-server",
                      f"127.0.0.1:{swarm.trainer_port}": "codec-trainer"})
        window = int(time.monotonic() - self.t0) + 60
        try:
            rows = prom.query(f'changes(process_start_time_seconds{{job=~"dmpc-.*"}}[{window}s])')
        except (OSError, ValueError, KeyError) as err:
            self.notes.append(f"restarts from Prometheus: {err}")
            return None
        return dict(sorted((names.get(r["metric"].get("instance", ""), r["metric"].get("instance", "?")),
                            int(float(r["value"][1]))) for r in rows))

    def _supervise(self, swarm: Swarm, now: float) -> None:
        """Starts again every service that is down and not held down by a fault, at most once per RESTART_DELAY_S
        each (compose's `restart: unless-stopped`); the first failed restart of each is noted with its error (the
        router's also with the sockets on its port, `ss`: a refused bind told apart from a slow start)."""
        for name, proc in list(swarm.procs.items()):
            if proc.poll() is None or name in self.held or name == "simulator" and proc.returncode == 0:
                continue
            if now - self.last_start.get(name, -math.inf) < RESTART_DELAY_S:
                continue
            if self.restarts.get(name, 0) >= MAX_RESTARTS:
                continue
            if name in self.fault_killed:
                self.fault_killed.discard(name)
            elif name in self.last_start and name not in self.noted:  # a restart of ours died: say why, once
                self.noted.add(name)
                error = [line for line in (swarm.out / "logs" / f"{name}.log").read_text().splitlines()
                         if "Error" in line][-1:]
                sockets = [" ".join(line.split()[:1] + line.split()[3:5])
                           for line in _sh("ss", "-tanH", check=False).splitlines()
                           if f":{swarm.router_port} " in line] if name == "router" else None
                self.notes.append(f"{name} restart at {self.last_start[name]:.0f} s exited {proc.returncode}: "
                                  f"{error}" + (f"; sockets on its port: {sockets}" if sockets is not None else ""))
                log(self.notes[-1])
            self.restarts[name] = self.restarts.get(name, 0) + 1
            self.last_start[name] = now
            log(f"{now:5.0f} s: restarting {name} (exit {proc.returncode}; restart {self.restarts[name]})")
            if name == "simulator":  # its own flags but a fresh --run-id: see fresh_run_id
                swarm.args[name] = fresh_run_id(swarm.args[name], f"{swarm.run_id}-g{self.restarts[name]}")
            swarm.respawn(name)

    def _alerts_at_end(self, prom: Prometheus) -> list[str] | None:
        """Returns the alerts still firing at the end, after waiting up to END_WAIT_S for those of the last fault."""
        deadline = time.monotonic() + END_WAIT_S
        firing: list[str] | None = None
        while time.monotonic() < deadline:
            try:
                firing = alert_names(prom.alerts())
            except OSError:
                firing = None
            if firing is not None:  # the last faults' alerts resolve here: their outcome needs these too
                self.alerts_seen.append((time.monotonic() - self.t0, firing))
            if firing == []:
                break
            time.sleep(2.0)
        return firing

    def _figures(self, end_wall: float, alerts_left: list[str] | None) -> dict:
        runs = [read_run(p.parent) for p in (self.out / "swarm").glob("*/record.jsonl")]
        runs.sort(key=lambda r: float(r["start"]["started_s"]) if r["start"] else math.inf)
        for k, fault in enumerate(self.done):  # alerts firing from the fault until 45 s after it, or the next one
            lo = fault["at_s"]
            hi = min([lo + fault["duration_s"] + 45.0, *(f["at_s"] for f in self.done[k + 1:k + 2])])
            fault["alerts_fired"] = sorted({a for at, names in self.alerts_seen if lo <= at <= hi for a in names})
            if self.alerts_seen:
                fault["alerts"] = alert_outcome(fault.get("expect", []), lo, lo + fault["duration_s"], self.alerts_seen)
        if alerts_left is None and self.use_prometheus and not any(n.startswith("no Prometheus") for n in self.notes):
            self.notes.append("alerts_not_resolved: Prometheus's alerts API did not answer at the end")
        result = analyse(runs, self.done, self.samples, self.soak_s, self.t0_wall or time.time(), end_wall,
                         alerts_left, self.notes)
        overwritten = overwritten_records(self.records_seen, started_of_records(self.out / "swarm"))
        if overwritten:
            result["records_complete"] = False
        return {**result, "records_overwritten": overwritten, "restarts": dict(sorted(self.restarts.items())),
                "restarts_prometheus": self.prometheus_restarts}


def cli(argv: list[str] | None = None) -> int:
    """`python -m tools.soak`: runs the soak, prints progress on stderr and the result as the last stdout line."""
    p = argparse.ArgumentParser(allow_abbrev=False, prog="python -m tools.soak", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=1800.0, help="soak length (wall seconds of faults and runs)")
    p.add_argument("--seed", type=int, default=0, help="draws the fault schedule (and the scenario)")
    p.add_argument("--run-s", type=float, default=30.0, help="duration of each run (realtime: wall seconds)")
    p.add_argument("--iterations", type=int, default=3, help="p_bar, iterations per time step")
    p.add_argument("--gap-s", type=float, default=None, help="seconds between faults (default: soak/12, 12..90)")
    p.add_argument("--first-s", type=float, default=None, help="first fault at (default: min(40, soak/5))")
    p.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    p.add_argument("--no-prometheus", action="store_true")
    p.add_argument("--out", default=None, help="results folder (default build/soak/<stamp>)")
    p.add_argument("--table", default=None, metavar="RESULT_JSON", help="only print the per-fault table of a result")
    p.add_argument("--records", default=None, metavar="SOAK_FOLDER",
                   help="only read a soak's run records again: runs, complete, the incomplete ones (one JSON line)")
    args = p.parse_args(argv)
    if args.table:
        print(markdown_table(json.loads(Path(args.table).read_text())), end="")
        return 0
    if args.records:
        runs = [read_run(path.parent) for path in sorted(Path(args.records).glob("swarm/*/record.jsonl"))]
        print(json.dumps({"runs": len(runs), "complete": sum(record_complete(r) for r in runs),
                          "incomplete": [r["run"] for r in runs if not record_complete(r)]}))
        return 0
    if args.seconds < 30 or args.run_s < 5:
        print("soak: --seconds must be at least 30 and --run-s at least 5", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else REPO / "build" / "soak" / time.strftime("%Y%m%d-%H%M%S")
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _raise_interrupt)  # so the finally blocks stop the swarm and delete the namespace
    soak = Soak(args.seconds, args.seed, out, args.run_s, args.iterations, tuple(args.kinds), args.gap_s,
                args.first_s, prometheus=not args.no_prometheus)
    result = soak.run()
    result["results"] = str(out)
    print(json.dumps(result), flush=True)
    return 0 if not any(n.startswith(("failed", "interrupted")) for n in result["notes"]) else 1


if __name__ == "__main__":
    configure_core()
    sys.exit(cli())
