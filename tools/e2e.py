"""The deployment, run for real: images built, `docker compose up`, results read from outside the containers.

    make e2e                                  # = python -m tools.e2e (root; installs and starts Docker if need be)
    python -m tools.e2e --skip-arm64       # without the emulated Raspberry Pi agent
    DOCKER_HOST=unix:///var/run/docker-20.10.sock python -m tools.e2e --skip-build --skip-arm64 --skip-fleet
                                           # another engine (deploy/offline/try-engine.sh)

1. `deploy/images.sh`: the runtime image for amd64 and arm64 (Debian-package bases when no registry
   answers) and the offline Prometheus; their sizes.
2. `docker compose -f compose.yaml -f deploy/offline/compose.yaml up -d` (project `dmpc-e2e`), secured
   (credentials of `dmpc secure init`, as `make secrets` makes them): one realtime run of 4 agents with
   SHRED. The router's published port refuses plain TCP, TLS without a certificate and a wrong password.
   Checked from outside: every container with a health check
   became healthy; the run record in the `runs` volume has every step of every agent; Prometheus has
   `dmpc_info_received_ratio` for all 4 agents; every query of every dashboard panel returns a series.
   A clean run is quiet: no alert fires during it or in the AFTER_RUN_S after it, and no container logs a line
   at ERROR level or above (ALLOWED_ERROR_LINES, each with its reason, is empty). No side door: a PUT on the
   swarm's keys to every TCP port listening in any container (from inside it where the port is bound to
   loopback) and on the host reaches no subscriber; a put of an identity that may publish is the control.
3. `docker compose stop agent-2`: the DmpcAgentDown alert fires for agent 2. The live codec trainer
   (profile trainer, image dmpc-trainer:local) learned from the plans the agents sampled: the codec
   server stores its signed version 2, and Prometheus has the trainer's metrics.
4. The Pi path, emulated: agent-3 runs the arm64 image (qemu-user) beside three amd64 agents in a
   sync run; its plans are counted in the record, and its compute time per iteration is reported.
5. `docker compose down -v` leaves no container, network or volume of the project.
5b. The profile `cluster` (a Dask scheduler and two workers from dmpc-cluster:local): a small sweep of
   `dmpc reproduce table-h20 --cluster tcp://127.0.0.1:8786` from this machine writes the records of the same sweep
   on the process pool of `--workers 2` in the cluster's image, every field but wall_seconds equal (this machine's
   own pool is another numpy, OpenBLAS and gcc: whether it agrees too is reported, not required).
6. `dmpc fleet` on the local engine as the Pis' Docker host: the image loaded from a tar, two agent
   containers started with their own credentials and healthy, a secured sync run of a `dmpc simulator`
   on this machine with them (a `dmpc router` with the swarm's router.json5), stop.

Progress goes to stderr; the last stdout line is one JSON object (images, healthy, agents, steps,
info_received, panels_with_data, panels, side_door, error_lines, alerts_fired_during_run, alerts_firing_at_end,
alert, trainer, arm64, fleet, seconds). Exit 1 with the reason when a
check fails; the containers' last log lines are printed and everything is taken down either way.

Why one module of about 610 lines: it is one run in the six phases above, which share one compose project, its
credentials and its Prometheus; each phase is a function of its own, and `main` reads in the run's order.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
import urllib.parse
import urllib.request
from pathlib import Path

from commands.dashboard import DASHBOARD, check
from services.common.environment import configure_core

REPO = Path(__file__).resolve().parent.parent
PROJECT = "dmpc-e2e"
AGENTS = 4
AFTER_RUN_S = 90.0  # how long after a clean run the alerts are read: every `for:` and rate window has passed
HEALTHCHECKED = ["router", "codec-server", "metrics", "codec-trainer", "agent-0", "agent-1", "agent-2", "agent-3",
                 "simulator", "prometheus"]


class E2EError(Exception):
    """A check failed: the message says which and what was seen."""


def log(message: str) -> None:
    print(f"e2e [{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


class Compose:
    """`docker compose` of the e2e project with the offline override, and what it runs."""

    def __init__(self, env: dict[str, str], extra_files: tuple[str, ...] = ()):
        self.env = {**os.environ, **env}
        self.files = ["compose.yaml", "deploy/offline/compose.yaml", *extra_files]

    def __call__(self, *args: str, check: bool = True, capture: bool = True, timeout: float = 600,
                 env: dict[str, str] | None = None) -> str:
        cmd = ["docker", "compose", "-p", PROJECT, *[a for f in self.files for a in ("-f", f)], *args]
        proc = subprocess.run(cmd, cwd=REPO, env={**self.env, **(env or {})}, text=True, timeout=timeout,
                              capture_output=capture)
        if check and proc.returncode != 0:
            raise E2EError(f"`docker compose {' '.join(args)}` failed: {(proc.stderr or '')[-2000:]}")
        return proc.stdout or ""

    def containers(self) -> list[dict]:
        """Returns `docker compose ps -a` as dicts (Service, State, Health, ExitCode)."""
        out = self("ps", "-a", "--format", "json")
        lines = [line for line in out.splitlines() if line.strip()]
        if len(lines) == 1 and lines[0].startswith("["):
            return json.loads(lines[0])
        return [json.loads(line) for line in lines]


def wait(what: str, predicate, timeout_s: float, every_s: float = 2.0):
    """Returns predicate()'s first truthy value; raises E2EError after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise E2EError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(every_s)


def prometheus_query(url: str, expr: str) -> list[dict]:
    with urllib.request.urlopen(f"{url}/api/v1/query?{urllib.parse.urlencode({'query': expr})}", timeout=10) as r:
        return json.load(r)["data"]["result"]


def run_to_end(compose: Compose, healthy: set[str], timeout_s: float, prometheus: str | None = None,
               fired: set[str] | None = None) -> None:
    """Returns when the simulator container exited 0, collecting every service seen healthy on the way (and, with
    `prometheus`, the name of every alert seen firing into `fired`)."""
    def simulator_done():
        if prometheus is not None and fired is not None:
            fired.update(firing_alerts(prometheus))
        states = compose.containers()
        for c in states:
            if c.get("Health") == "healthy":
                healthy.add(c["Service"])
            if c["Service"] != "simulator" and c.get("State") == "exited" and c["Service"] != "grafana":
                raise E2EError(f"{c['Service']} exited ({c.get('ExitCode')}) during the run")
        sim = [c for c in states if c["Service"] == "simulator"]
        if sim and sim[0].get("State") == "exited":
            if sim[0].get("ExitCode") != 0:
                raise E2EError(f"the simulator exited with {sim[0].get('ExitCode')}")
            return True
        return False

    wait("the simulator to finish its run", simulator_done, timeout_s)


def firing_alerts(prometheus: str) -> list[str]:
    """Returns the names of the alerts firing in Prometheus now (none when it does not answer yet)."""
    try:
        with urllib.request.urlopen(f"{prometheus}/api/v1/alerts", timeout=10) as r:
            alerts = json.load(r)["data"]["alerts"]
    except OSError:
        return []
    return sorted({a["labels"]["alertname"] for a in alerts if a["state"] == "firing"})


# A line at ERROR level or above, in the formats of what runs in the containers: our services and the Python
# router (`<time> <name> ERROR ...`), Zenoh's Rust log (`<time> ERROR <thread> ...`), Prometheus (logfmt
# `level=error`, Prometheus 3's `level=ERROR`), Grafana (`level=error`, older `lvl=eror`), a Python traceback.
ERROR_LINE = re.compile(r"\b(ERROR|CRITICAL|FATAL)\b|\blevel=(error|fatal|crit)|\blvl=(eror|crit)|^Traceback \(most recent",
                        re.IGNORECASE)
# Lines at ERROR level that a clean run logs and we cannot avoid: (service, pattern, reason). Empty today; an entry
# needs its reason, and `make e2e` prints every line it allowed.
ALLOWED_ERROR_LINES: list[tuple[str, str, str]] = []


def error_lines(compose: Compose, services: list[str]) -> tuple[list[str], list[str]]:
    """Returns ([service: line] at ERROR level or above that no allow-list entry covers, [those it covers]) of every
    container's log so far."""
    bad, allowed = [], []
    for service in services:
        for line in compose("logs", "--no-color", "--no-log-prefix", service, check=False).splitlines():
            if not ERROR_LINE.search(line):
                continue
            rule = next((r for r in ALLOWED_ERROR_LINES if r[0] == service and re.search(r[1], line)), None)
            (allowed if rule else bad).append(f"{service}: {line.strip()[:300]}")
    return bad, allowed


def read_records(compose: Compose) -> dict[str, list[dict]]:
    """Returns {run_id: [record.jsonl objects]} of every run in the metrics service's `runs` volume."""
    with tempfile.TemporaryDirectory() as tmp:
        compose("cp", "metrics:/var/lib/dmpc/runs", tmp)
        return {p.parent.name: [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
                for p in Path(tmp, "runs").glob("*/record.jsonl")}


def check_record(lines: list[dict], agents: int) -> dict:
    """Returns {run_id, steps, agents, ..., per_agent: {i: {sent, mean_iteration_s, mean_solve_s}}} of a finished
    run; raises E2EError when a step or an agent's statistics are missing."""
    start = next(x for x in lines if x["type"] == "start")
    steps = [x for x in lines if x["type"] == "step"]
    summary = next((x for x in lines if x["type"] == "summary"), None)
    if summary is None:
        raise E2EError(f"run {start['run_id']} has no summary line")
    if len(steps) != start["steps"] or [s["t"] for s in steps] != list(range(start["steps"])):
        raise E2EError(f"run {start['run_id']}: {len(steps)} step lines, {start['steps']} planned")
    # A realtime agent that overran a whole step skips it (the simulator applies its last input and lists it as
    # missing): that is the channel's story, not a hole in the record. Statistics absent otherwise are lost.
    everyone = set(map(str, range(agents)))
    lost = [(s["t"], sorted(everyone - set(s["agents"]) - set(map(str, s["missing"])))) for s in steps]
    lost = [gap for gap in lost if gap[1]]
    if lost:
        raise E2EError(f"run {start['run_id']}: steps without an agent's statistics, e.g. {lost[:3]}")
    skipped = sum(len(everyone - set(s["agents"])) for s in steps)
    if skipped > 0.02 * agents * len(steps):
        raise E2EError(f"run {start['run_id']}: agents skipped {skipped} of {agents * len(steps)} agent-steps")
    per_agent = {}
    for i in map(str, range(agents)):
        sent = max(s["agents"][i]["sent"] for s in steps if i in s["agents"])
        if sent <= 0:
            raise E2EError(f"run {start['run_id']}: agent {i} sent no plan")
        iteration = [s["agents"][i]["iteration_s"] for s in steps if i in s["agents"]]
        # Own compute per iteration (propose + combine): in sync mode iteration_s also waits for the slowest peer.
        solve = [s["agents"][i]["solve_s"] / start["iterations"] for s in steps if i in s["agents"]]
        per_agent[i] = {"sent": sent, "mean_iteration_s": sum(iteration) / len(iteration),
                        "mean_solve_s": sum(solve) / len(solve)}
    return {"run_id": start["run_id"], "steps": len(steps), "agents": agents, "mode": start["mode"], "skipped": skipped,
            "codec": start["codec"], "final_cost": summary["final_cost"], "info_received": summary["info_received"],
            "per_agent": per_agent}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, prog="python -m tools.e2e", description=__doc__.splitlines()[0])
    p.add_argument("--skip-build", action="store_true", help="use the images already built")
    p.add_argument("--skip-arm64", action="store_true", help="no emulated arm64 agent (amd64 images only)")
    p.add_argument("--skip-fleet", action="store_true",
                   help="no `dmpc fleet` phase (it deploys to this machine's default engine, unix:///var/run/docker.sock)")
    p.add_argument("--duration-s", type=float, default=30.0, help="simulated time of the realtime run")
    p.add_argument("--codec", default="shred")
    p.add_argument("--skip-cluster", action="store_true", help="no `cluster` profile phase")
    args = p.parse_args(argv)
    started = time.monotonic()
    result: dict = {}
    # The live codec trainer runs too (profile trainer): the agents sample one plan in 2 for it, and after the run
    # it trains 3 epochs and publishes version 2 (no loss-ratio check: this checks the path, not the model).
    env = {"DMPC_SWARM": "e2e", "GRAFANA_ADMIN_PASSWORD": "unused-offline", "COMPOSE_PROFILES": "local,trainer",
           "DMPC_AGENTS": str(AGENTS), "DMPC_CODEC": args.codec, "DMPC_TIMING": "realtime", "DMPC_ITERATIONS": "3",
           "DMPC_DURATION_S": str(args.duration_s), "DMPC_RUNS": "1", "DMPC_IMAGE": "dmpc-agent:local",
           "DMPC_TRAINER_IMAGE": "dmpc-trainer:local", "DMPC_SAMPLE_EVERY": "2", "DMPC_TRAINER_CODEC": args.codec,
           "DMPC_TRAIN_EVERY": "1", "DMPC_TRAINER_EPOCHS": "3", "DMPC_MAX_LOSS_RATIO": "0"}
    secrets_dir = Path(tempfile.mkdtemp(prefix="dmpc-e2e-secrets-")) / "secrets"
    env["DMPC_SECRETS"] = str(secrets_dir)
    compose = Compose(env)
    try:
        # The credentials, as `make secrets` makes them: readable by the containers' user (10001).
        from commands.secure import init
        from dmpc.onnx_codec import default_models_dir

        init("e2e", AGENTS, secrets_dir, ["tls/router:7447", "tls/localhost:7447"], days=2,
             models=default_models_dir(), owner=(10001, 10001))
        if not args.skip_build:
            log("building the images (deploy/images.sh)")
            arches = "amd64" if args.skip_arm64 else "amd64,arm64"
            out = subprocess.run(["deploy/images.sh", "--arch", arches, "--trainer",
                                  *([] if args.skip_cluster else ["--cluster"])], cwd=REPO, text=True,
                                 capture_output=True, timeout=3600)
            if out.returncode != 0:
                raise E2EError(f"deploy/images.sh failed: {out.stderr[-3000:]}")
            result["images"] = json.loads(out.stdout.strip().splitlines()[-1])["images"]
        else:
            subprocess.run(["deploy/offline/engine.sh"], cwd=REPO, check=True)
        compose("down", "-v", "--remove-orphans", check=False)

        log(f"docker compose up: {AGENTS} agents, {args.codec}, realtime, {args.duration_s:.0f} s")
        compose("up", "-d", timeout=900)
        healthy: set[str] = set()
        port = compose("port", "prometheus", "9090").strip().rsplit(":", 1)[-1]
        prometheus = f"http://127.0.0.1:{port}"
        fired_during_run: set[str] = set()
        run_to_end(compose, healthy, timeout_s=300 + args.duration_s * 3, prometheus=prometheus, fired=fired_during_run)
        run_ended = time.monotonic()
        missing = sorted(set(HEALTHCHECKED) - healthy)
        if missing:
            raise E2EError(f"never seen healthy: {missing}")
        result["healthy"] = sorted(healthy)
        # The metrics service writes the summary after a grace period for the agents' last statistics.
        records = wait("the run record's summary", lambda: (lambda r: r if r and all(
            any(x["type"] == "summary" for x in lines) for lines in r.values()) else None)(read_records(compose)), 30)
        if len(records) != 1:
            raise E2EError(f"expected one run record, found {sorted(records)}")
        realtime = check_record(next(iter(records.values())), AGENTS)
        log(f"run record: {realtime['steps']} steps, {AGENTS} agents, info received {realtime['info_received']:.3f}, "
            f"final value {realtime['final_cost']:.3g}")
        result.update(agents=realtime["agents"], steps=realtime["steps"], info_received=realtime["info_received"],
                      final_cost=realtime["final_cost"], skipped_agent_steps=realtime["skipped"])

        verified = [f"agent-{i}" for i in range(AGENTS)
                    if "signature verified" in compose("logs", "--no-log-prefix", f"agent-{i}")]
        if len(verified) != AGENTS:
            raise E2EError(f"only {verified} loaded a codec bundle with a verified signature")
        result["codec_signature_verified"] = verified
        result["router_refuses"] = router_refuses(compose, secrets_dir)
        log(f"the compose router refused: {', '.join(result['router_refuses'])}")

        def all_agents_scraped():
            series = prometheus_query(prometheus, 'dmpc_info_received_ratio{swarm="e2e"}')
            return series if len({s["metric"]["agent"] for s in series}) == AGENTS else None

        series = wait("dmpc_info_received_ratio of every agent in Prometheus", all_agents_scraped, 60)
        result["prometheus_info_received"] = {s["metric"]["agent"]: float(s["value"][1]) for s in series}
        # The trainer trains after the run; its panels have data once it has published.
        result["trainer"] = trainer_phase(compose, prometheus, args.codec)
        log(f"codec trainer: {args.codec}@{result['trainer']['version']} published from "
            f"{result['trainer']['sequences']} sampled plans, stored by the codec server (signature checked)")
        dashboard = json.loads(DASHBOARD.read_text())
        panels = wait("every dashboard panel to have data",
                      lambda: (lambda r: r if r["panels_with_data"] == r["panels"] and not r["errors"] else None)(
                          check(prometheus, dashboard, {"swarm": "e2e"})), 60, every_s=5)
        result.update(panels_with_data=panels["panels_with_data"], panels=panels["panels"], queries=panels["queries"])
        log(f"dashboard: {panels['panels_with_data']}/{panels['panels']} panels with data ({panels['queries']} queries)")
        result["side_door"] = side_door_phase(compose, secrets_dir)
        log(f"side door: PUT to {len(result['side_door']['ports'])} HTTP ports, {result['side_door']['received']} "
            "samples on the swarm's keys")

        # After a clean run no alert may fire: wait out the longest `for:` plus a rule window and a DNS refresh
        # (DmpcIterationOverBudget: 1m over a 1m rate; the finished simulator leaves DNS within 15 s).
        time.sleep(max(0.0, AFTER_RUN_S - (time.monotonic() - run_ended)))
        result["alerts_fired_during_run"] = sorted(fired_during_run)
        result["alerts_firing_at_end"] = firing_alerts(prometheus)
        services = sorted({c["Service"] for c in compose.containers()})
        bad, allowed = error_lines(compose, services)
        result["error_lines"], result["error_lines_allowed"] = len(bad), len(allowed)
        for line in allowed:
            log(f"allowed error line: {line}")
        if bad:
            raise E2EError(f"{len(bad)} lines at ERROR level or above in a clean run, e.g. {bad[:8]}")
        if result["alerts_firing_at_end"] or fired_during_run:
            raise E2EError(f"alerts fired in a clean run: during it {sorted(fired_during_run)}, "
                           f"{AFTER_RUN_S:.0f} s after its end {result['alerts_firing_at_end']}")
        log(f"clean run: no alert fired, no line at ERROR level in {len(services)} containers' logs")

        log("stopping agent-2: DmpcAgentDown must fire")
        stopped = time.monotonic()
        compose("stop", "agent-2")

        def alert_firing():
            with urllib.request.urlopen(f"{prometheus}/api/v1/alerts", timeout=10) as r:
                alerts = json.load(r)["data"]["alerts"]
            return [a for a in alerts if a["labels"].get("alertname") == "DmpcAgentDown" and a["state"] == "firing"]

        firing = wait("the DmpcAgentDown alert to fire", alert_firing, 120)
        if {a["labels"].get("agent") for a in firing} != {"2"}:
            raise E2EError(f"DmpcAgentDown fired for {[a['labels'] for a in firing]}, expected agent 2 only")
        result["alert"] = {"name": "DmpcAgentDown", "agent": "2", "seconds_to_fire": round(time.monotonic() - stopped, 1)}
        log(f"DmpcAgentDown firing for agent 2 after {result['alert']['seconds_to_fire']} s")

        if not args.skip_arm64:
            result["arm64"] = arm64_phase(env)
        compose("down", "-v", "--remove-orphans")
        if not args.skip_cluster:
            result["cluster"] = cluster_phase(env)
            log(f"cluster: {result['cluster']['runs']} runs on {result['cluster']['workers']} workers, the records of "
                "the image's process pool (this machine's: "
                f"{'equal' if result['cluster']['records_equal_to_this_machines_pool'] else 'not equal'})")
        if not args.skip_fleet:
            result["fleet"] = fleet_phase(secrets_dir)
        label = f"label=com.docker.compose.project={PROJECT}"
        leftovers = [ident for listing in (["ps", "-aq"], ["volume", "ls", "-q"], ["network", "ls", "-q"])
                     for ident in subprocess.run(["docker", *listing, "--filter", label], capture_output=True,
                                                 text=True).stdout.split()]
        if leftovers:
            raise E2EError(f"docker compose down left {leftovers}")
        result["down_clean"] = True
    except Exception as err:  # every failure, expected or not, still takes the swarm down and says why
        if not isinstance(err, (E2EError, subprocess.TimeoutExpired, OSError)):
            traceback.print_exc()
        log(f"FAILED: {err}")
        print(compose("logs", "--tail", "30", check=False)[-12000:], file=sys.stderr)
        compose("down", "-v", "--remove-orphans", check=False)
        result.update(error=str(err), seconds=round(time.monotonic() - started))
        print(json.dumps(result))
        return 1
    finally:
        shutil.rmtree(secrets_dir.parent, ignore_errors=True)
    result["seconds"] = round(time.monotonic() - started)
    print(json.dumps(result))
    return 0


CLUSTER_SWEEP = ("table-h20", 1, ("none", "f16"), (2, 3))  # experiment, scenarios, codecs, formation sizes
# The same sweep on the process pool of --workers 2, inside the cluster's image (its numpy, OpenBLAS and gcc): records
# are bit for bit only within one software environment (tests/reference_runs.py), and the host's is not the image's.
LOCAL_SWEEP = """
import sys
from pathlib import Path
from tools.reproduce.main import jobs_for, run_jobs
if __name__ == "__main__":  # the pool spawns its workers
    name, scenarios, codecs, sizes = {sweep!r}
    jobs = [j for j in jobs_for(name, scenarios, list(codecs)) if j.agents in sizes]
    run_jobs(jobs, Path(sys.argv[1]), 2, "local")
"""


def _comparable(text: str) -> list[str]:
    """Returns the records of a runs.jsonl, each as sorted JSON without wall_seconds, sorted."""
    return sorted(json.dumps({k: v for k, v in json.loads(x).items() if k != "wall_seconds"}, sort_keys=True)
                  for x in text.splitlines() if x.strip())


def cluster_phase(env: dict[str, str]) -> dict:
    """Returns the profile `cluster`'s check: a small sweep from this machine through its scheduler and two workers
    writes the records of the same sweep on the process pool of --workers 2 in the cluster's image (all but
    wall_seconds, bit for bit); and whether they also equal this machine's own pool's (another environment)."""
    compose = Compose({**env, "COMPOSE_PROFILES": "cluster"})
    work = Path(tempfile.mkdtemp(prefix="dmpc-e2e-cluster-"))
    services = ["cluster-scheduler", "cluster-worker-0", "cluster-worker-1"]
    name, scenarios, codecs, sizes = CLUSTER_SWEEP
    flags = [name, "--scenarios", str(scenarios), "--codecs", *codecs, "--agents", *map(str, sizes)]
    try:
        log("profile cluster: a Dask scheduler and two workers")
        compose("up", "-d", *services, timeout=600)

        def healthy():
            states = {c["Service"]: c.get("Health") for c in compose.containers()}
            return all(states.get(s) == "healthy" for s in services)

        wait("the cluster's scheduler and workers to be healthy", healthy, 180)
        records = {}
        for where, how in (("cluster", ["--cluster", "tcp://127.0.0.1:8786"]), ("host", ["--workers", "2"])):
            out = subprocess.run([sys.executable, "-m", "commands.cli", "reproduce", *flags, *how, "--out",
                                  str(work / where)], cwd=REPO, text=True, capture_output=True, timeout=1200)
            if out.returncode != 0:
                raise E2EError(f"dmpc reproduce {' '.join(how)} failed: {out.stderr[-2000:]}")
            records[where] = _comparable((work / where / name / "runs.jsonl").read_text())
        compose("exec", "-T", "cluster-scheduler", "python", "-c", LOCAL_SWEEP.format(sweep=CLUSTER_SWEEP),
                "/tmp/local-sweep/runs.jsonl", timeout=1200)
        records["image"] = _comparable(compose("exec", "-T", "cluster-scheduler", "cat", "/tmp/local-sweep/runs.jsonl"))
        if not records["cluster"] or records["cluster"] != records["image"]:
            raise E2EError(f"the cluster's {len(records['cluster'])} records differ from the {len(records['image'])} "
                           "of the process pool in the same image")
        sessions = (work / "cluster" / name / "sessions.jsonl").read_text().splitlines()
        return {"runs": len(records["cluster"]), "workers": json.loads(sessions[-1]).get("workers"),
                "records_equal_to_the_images_pool": True,
                "records_equal_to_this_machines_pool": records["cluster"] == records["host"]}
    finally:
        compose("down", "-v", "--remove-orphans", check=False)
        shutil.rmtree(work, ignore_errors=True)


def trainer_phase(compose: Compose, prometheus: str, codec: str) -> dict:
    """Returns what the live codec trainer did with the run's sampled plans, read from outside: the version the
    codec server stored (its store checks the swarm's signature) and the trainer's metrics in Prometheus."""
    def stored():
        out = compose("exec", "-T", "codec-server", "dmpc", "codecs", "--json", "--models", "/var/lib/dmpc/models",
                      "--versions", "/var/lib/dmpc/codec-versions", check=False)
        try:
            listed = {c["name"]: c for c in json.loads(out)}
        except (json.JSONDecodeError, TypeError, KeyError):
            return None
        return listed.get(codec) if listed.get(codec, {}).get("latest", 1) >= 2 else None

    def published():
        # The trainer counts a version after its put, and Prometheus scrapes every 5 s: the codec server can hold
        # the version a scrape before the counter says so (the CI run of 2026-12-16 read 0 here).
        series = prometheus_query(prometheus, 'sum(dmpc_trainer_versions_published_total{swarm="e2e"})')
        return series if series and float(series[0]["value"][1]) >= 1 else None

    listed = wait(f"the codec server to store {codec}@2 from the trainer", stored, 240, every_s=5)
    try:
        wait("dmpc_trainer_versions_published_total >= 1 in Prometheus", published, 60)
    except E2EError as err:
        raise E2EError(f"the codec server stores {codec}@{listed['latest']}, but {err}") from None
    value = {}
    for name in ("dmpc_trainer_versions_published_total", "dmpc_trainer_sequences_recorded_total",
                 "dmpc_trainer_validation_loss", "dmpc_trainer_training_seconds_sum"):
        series = wait(f"{name} in Prometheus", lambda n=name: prometheus_query(prometheus, f'sum({n}{{swarm="e2e"}})'), 60)
        value[name] = float(series[0]["value"][1])
    return {"version": listed["latest"], "versions": listed["versions"],
            "sequences": int(value["dmpc_trainer_sequences_recorded_total"]),
            "validation_loss": value["dmpc_trainer_validation_loss"],
            "training_seconds": round(value["dmpc_trainer_training_seconds_sum"], 1)}


# The PUTs from inside a container (our images have Python): one line per URL, the status or why none came.
INSIDE_PUT = """import sys, urllib.request as u
for url in sys.argv[1:]:
    try:
        print("HTTP", u.urlopen(u.Request(url, b"dmpc-e2e-side-door-probe", method="PUT"), timeout=3).status)
    except u.HTTPError as e:
        print("HTTP", e.code)
    except Exception as e:
        print("no HTTP answer (%s)" % type(e).__name__)
"""
SIDE_DOOR_KEYS = ("state", "run", "plan/0", "input/0", "stats/0", "codec-version/shred")


def _listening(container: str) -> list[tuple[str, int]]:
    """Returns (address, port) of every TCP socket listening inside a container (its kernel socket table): the
    loopback address it is bound to (Docker's DNS listens on 127.0.0.11), else 0.0.0.0."""
    out = subprocess.run(["docker", "exec", container, "cat", "/proc/net/tcp", "/proc/net/tcp6"], capture_output=True,
                         text=True, timeout=30).stdout
    found = set()
    for line in out.splitlines()[1:]:
        fields = line.split()
        if len(fields) > 3 and fields[3] == "0A" and ":" in fields[1]:
            address, port = fields[1].rsplit(":", 1)
            if len(address) == 8:  # IPv4, the kernel's byte order: 0100007F is 127.0.0.1
                ip = ".".join(str(b) for b in reversed(bytes.fromhex(address)))
                found.add((ip if ip.startswith("127.") else "0.0.0.0", int(port, 16)))
            else:  # IPv6: ::1, else any address
                found.add(("::1" if address == "00000000000000000000000001000000" else "0.0.0.0", int(port, 16)))
    return sorted(found)


def _put(url: str) -> str:
    """Returns what an HTTP PUT of a probe to `url` got: the status, or why there was no answer."""
    request = urllib.request.Request(url, data=b"dmpc-e2e-side-door-probe", method="PUT",
                                     headers={"Content-Type": "application/octet-stream"})
    try:
        with urllib.request.urlopen(request, timeout=3) as reply:
            return f"HTTP {reply.status}"
    except urllib.error.HTTPError as err:
        return f"HTTP {err.code}"
    except (OSError, ValueError, http.client.HTTPException) as err:  # a port that speaks something else (Zenoh's)
        return f"no HTTP answer ({type(err).__name__})"


def side_door_phase(compose: Compose, secrets_dir: Path) -> dict:
    """Returns the PUTs sent to every TCP port open in the swarm's containers and on the host, and how many samples a
    subscriber to all of the swarm's keys got from them (none: only a client identity that the policy allows may
    publish, and no HTTP endpoint is a way around it). A put of an identity that may publish is the control."""
    import zenoh

    from schemas import keys

    probes, controls = [], []
    targets = []
    for c in compose.containers():
        if c.get("State") != "running":
            continue
        ip = subprocess.run(["docker", "inspect", "-f", "{{range .NetworkSettings.Networks}}{{.IPAddress}} {{end}}",
                             c["Name"]], capture_output=True, text=True).stdout.split()[0]
        for address, port in _listening(c["Name"]):
            targets.append((c["Service"], c["Name"], address if address != "0.0.0.0" else ip, port))
    for published in ("prometheus 9090", "router 7447"):
        host_port = compose("port", *published.split(), check=False).strip().rsplit(":", 1)[-1]
        if host_port:
            targets.append(("host", "", "127.0.0.1", int(host_port)))
    with (zenoh.open(identity_config(compose, secrets_dir, "codec-trainer")) as watcher,
          zenoh.open(identity_config(compose, secrets_dir, "simulator")) as control):
        def seen(sample):  # the swarm is idle, but only the probe's and the control's payloads count
            payload = sample.payload.to_bytes()
            if payload.startswith(b"dmpc-e2e-side-door"):
                probes.append(str(sample.key_expr))
            elif payload == b"dmpc-e2e-control":
                controls.append(str(sample.key_expr))

        subscriber = watcher.declare_subscriber(f"{keys.swarm_prefix('e2e')}/**", seen)
        ports = []
        paths = [f"/{keys.swarm_prefix('e2e')}/{key}" for key in SIDE_DOOR_KEYS]
        for service, container, where, port in targets:
            inside = where.startswith("127.") or where == "::1"
            host = f"[{where}]" if ":" in where else where
            urls = [f"http://{host}:{port}{path}" for path in paths]
            if inside:  # a loopback-only listener: the PUTs come from inside that container, in one exec
                proc = subprocess.run(["docker", "exec", container, "python3", "-c", INSIDE_PUT, *urls],
                                      capture_output=True, text=True, timeout=120)
                answers = set(proc.stdout.split("\n")) - {""} or {f"no client in the image ({proc.returncode})"}
            else:
                answers = {_put(url) for url in urls}
            ports.append({"service": service, "address": where if inside or service == "host" else "container",
                          "port": port, "from": "inside" if inside else "host", "answers": sorted(answers)})
        control.put(keys.stats_key("e2e", "simulator"), b"dmpc-e2e-control")
        wait("the control put on the swarm's keys", lambda: controls, 20, every_s=0.2)
        subscriber.undeclare()
    if probes:
        raise E2EError(f"a PUT over HTTP reached the swarm's keys: {sorted(set(probes))}")
    return {"ports": ports, "received": len(probes), "control_received": len(controls)}


def identity_config(compose: Compose, secrets_dir: Path, identity: str):
    """Returns the Zenoh client config of one identity of the swarm's credentials, connecting to the compose router's
    published port from this machine."""
    from services.common.settings import load_zenoh_config

    port = compose("port", "router", "7447").strip().rsplit(":", 1)[-1]
    conf = load_zenoh_config(secrets_dir / "clients" / f"{identity}.json5")
    conf.insert_json5("connect/endpoints", json.dumps([f"tls/localhost:{port}"]))
    return conf


def router_refuses(compose: Compose, secrets_dir: Path) -> list[str]:
    """Returns the kinds of client the compose router (its published port) refused; raises E2EError if one got in."""
    import zenoh

    from services.common.settings import client_config

    port = compose("port", "router", "7447").strip().rsplit(":", 1)[-1]
    no_cert = identity_config(compose, secrets_dir, "agent-0")
    no_cert.insert_json5("transport/link/tls/enable_mtls", "false")
    wrong_password = identity_config(compose, secrets_dir, "agent-0")
    wrong_password.insert_json5("transport/auth/usrpwd/password", '"guessed"')
    refused = []
    for what, conf in (("plain TCP", client_config(f"tcp/127.0.0.1:{port}")), ("TLS without a certificate", no_cert),
                       ("a wrong password", wrong_password)):
        try:
            zenoh.open(conf).close()
        except zenoh.ZError:
            refused.append(what)
            continue
        raise E2EError(f"the compose router accepted a client with {what}")
    return refused


def arm64_phase(env: dict[str, str]) -> dict:
    """Returns the mixed swarm's numbers: agent-3 on the arm64 image under emulation, a short sync run."""
    mixed = Compose({**env, "DMPC_TIMING": "sync", "DMPC_DURATION_S": "5", "DMPC_START_TIMEOUT_S": "900"},
                    extra_files=("deploy/offline/arm64-agent.yaml",))
    log("the Pi path: agent-3 on the arm64 image (emulated), sync run of 20 steps")
    before = set(read_records(mixed))
    mixed("up", "-d", "agent-2", "agent-3")
    arch = subprocess.run(["docker", "inspect", "-f", "{{.Image}}", f"{PROJECT}-agent-3-1"], capture_output=True, text=True).stdout
    image_arch = subprocess.run(["docker", "image", "inspect", "-f", "{{.Architecture}}", arch.strip()],
                                capture_output=True, text=True).stdout.strip()
    if image_arch != "arm64":
        raise E2EError(f"agent-3 runs an image of {image_arch or 'unknown'} architecture, not arm64")
    mixed("up", "-d", "simulator")
    healthy: set[str] = set()
    run_to_end(mixed, healthy, timeout_s=1500)
    records = wait("the mixed run's summary", lambda: (lambda r: r if len(set(r) - before) == 1 and any(
        x["type"] == "summary" for x in r[max(set(r) - before)]) else None)(read_records(mixed)), 30)
    new = sorted(set(records) - before)
    if len(new) != 1:
        raise E2EError(f"expected one new run record, found {new}")
    run = check_record(records[new[0]], AGENTS)
    agent3 = run["per_agent"]["3"]
    native = sum(run["per_agent"][i]["mean_solve_s"] for i in "012") / 3
    log(f"mixed swarm: {run['steps']} steps, agent 3 (arm64) sent {agent3['sent']} plans, info received "
        f"{run['info_received']:.3f}; solve per iteration {agent3['mean_solve_s'] * 1e3:.1f} ms emulated vs "
        f"{native * 1e3:.1f} ms native, iteration (sync, waits for the slowest) {agent3['mean_iteration_s'] * 1e3:.1f} ms")
    return {"steps": run["steps"], "agent_3_plans_sent": agent3["sent"], "mode": run["mode"],
            "info_received": run["info_received"], "final_cost": run["final_cost"],
            "solve_s_per_iteration_arm64_emulated": round(agent3["mean_solve_s"], 5),
            "solve_s_per_iteration_amd64": round(native, 5), "iteration_s_sync": round(agent3["mean_iteration_s"], 5)}



def fleet_phase(secrets_dir: Path) -> dict:
    """Returns what `dmpc fleet` did with the local engine as the Docker host of a 2-robot secured fleet."""
    log("dmpc fleet: two agents on the local engine (image from a tar, own credentials), a secured sync run, stop")
    image, port = "dmpc-agent:fleet-e2e", 17461
    dmpc = [sys.executable, "-m", "commands.cli"]
    router = subprocess.Popen([*dmpc, "router", "--zenoh-config", str(secrets_dir / "router.json5"),
                               "--listen", f"tls/127.0.0.1:{port}"], cwd=REPO)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            tar = Path(tmp, "agent.tar")
            subprocess.run(["docker", "tag", "dmpc-agent:local", image], check=True)
            subprocess.run(["docker", "save", "-o", str(tar), image], check=True)
            subprocess.run(["docker", "rmi", image], check=True, capture_output=True)
            fleet_file = Path(tmp, "fleet.toml")
            fleet_file.write_text(f'swarm = "e2e"\nrouter = "tls/localhost:{port}"\nimage = "{image}"\n'
                                  f'codec = "none"\nsecrets = "{secrets_dir}"\n'
                                  '[[agent]]\nhost = "unix:///var/run/docker.sock"\nmetrics_port = 19181\n'
                                  '[[agent]]\nhost = "unix:///var/run/docker.sock"\nmetrics_port = 19182\n')
            deployed = subprocess.run([*dmpc, "fleet", "deploy", str(fleet_file), "--tar", str(tar)], cwd=REPO,
                                      capture_output=True, text=True, timeout=600)
            rows = [json.loads(line) for line in deployed.stdout.splitlines() if line.startswith("{")]
            if deployed.returncode != 0:
                raise E2EError(f"dmpc fleet deploy: {rows} {deployed.stderr[-1500:]}")
            loaded = "loaded from" in deployed.stderr
            log(f"dmpc fleet deploy: {[(r['container'], r['health']) for r in rows]}")
            sim = subprocess.run([*dmpc, "simulator", "--agents", "2", "--timing", "sync", "--duration-s", "2",
                                  "--swarm", "e2e", "--mode", "client", "--connect", f"tls/localhost:{port}",
                                  "--zenoh-config", str(secrets_dir / "clients" / "simulator.json5"),
                                  "--no-multicast-scouting", "--metrics-port", "0", "--start-timeout-s", "120"],
                                 cwd=REPO, capture_output=True, text=True, timeout=300)
            if sim.returncode != 0:
                raise E2EError(f"the simulator with the fleet's agents failed: {sim.stderr[-1500:]}")
            status = subprocess.run([*dmpc, "fleet", "status", str(fleet_file)], cwd=REPO, capture_output=True, text=True)
            after = [json.loads(line) for line in status.stdout.splitlines() if line.startswith("{")]
            stopped = subprocess.run([*dmpc, "fleet", "stop", str(fleet_file)], cwd=REPO, capture_output=True, text=True)
            if stopped.returncode != 0:
                raise E2EError(f"dmpc fleet stop: {stopped.stdout} {stopped.stderr[-800:]}")
    finally:
        router.terminate()
        router.wait(timeout=10)
        subprocess.run(["docker", "rmi", "-f", image], capture_output=True)
    return {"deployed": [{k: r[k] for k in ("agent", "container", "state", "health")} for r in rows],
            "image_loaded_from_tar": loaded, "run_finished": True,
            "healthy_after_run": all(r["health"] == "healthy" for r in after), "stopped": True}


if __name__ == "__main__":
    configure_core()
    sys.exit(main())
