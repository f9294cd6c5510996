"""Benchmark of the secured bus against the plain one, measured in one run (BENCHMARKS.md "Security").

    nice .venv/bin/python -m tools.bench.security --messages 500 --duration-s 15

1. Plan latency agent -> router -> agent (bench_swarm.latency_s: encode, wire, router, decode) through a
   plain TCP router and through a router with TLS + client certificates + user/password + the
   access-control policy of `dmpc secure init`, the two routers alternating per codec.
2. The realtime swarm of 4 agents at p_bar = 27 with SHRED (`dmpc swarm`, loopback), plain and secured
   alternating, --runs each: info received per run.
Prints Markdown rows. These machines are shared and noisy: compare within one run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from commands.secure import init
from commands.swarm import REPO, Swarm, SwarmOptions, free_port, wait_for_port
from dmpc.codec import make_codec
from services.common.environment import configure_core
from services.common.settings import client_config, load_zenoh_config
from tools.bench.swarm import latency_s


def _router(args: list[str], port: int) -> subprocess.Popen:
    router = subprocess.Popen([sys.executable, "-m", "services.router", *args], cwd=str(REPO),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if not wait_for_port(port, 15.0):
        router.kill()
        raise RuntimeError("router did not start")
    return router


def latency_rows(creds: Path, swarm: str, messages: int, gap_s: float) -> list[str]:
    """Returns the latency table: p50 and p99 per codec, plain and secured."""
    rows = ["| codec | H | bus | plan latency median | p99 | messages |", "|---|---|---|---|---|---|"]
    plain_port, secure_port = free_port(), free_port()
    plain = _router(["--listen", f"tcp/127.0.0.1:{plain_port}"], plain_port)
    secure = _router(["--zenoh-config", str(creds / "router.json5"), "--listen", f"tls/127.0.0.1:{secure_port}"],
                     secure_port)
    try:
        for name in ("none", "shred"):
            codec = make_codec(name)
            for bus in ("plain", "secured"):
                if bus == "plain":
                    endpoint = f"tcp/127.0.0.1:{plain_port}"
                    configs = (client_config(endpoint), client_config(endpoint))
                else:
                    endpoint = f"tls/localhost:{secure_port}"
                    configs = tuple(load_zenoh_config(creds / "clients" / f"{who}.json5") for who in ("agent-1", "agent-0"))
                    for conf in configs:
                        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
                lat = latency_s(codec, 20, endpoint, messages, gap_s, swarm=swarm, configs=configs)
                if len(lat) == 0:
                    rows.append(f"| {name} | 20 | {bus} | no message arrived | | 0 |")
                    continue
                med, p99 = np.percentile(lat, [50, 99]) * 1e6
                rows.append(f"| {name} | 20 | {bus} | {med:.0f} us | {p99:.0f} us | {len(lat)} |")
    finally:
        for router in (plain, secure):
            router.terminate()
            router.wait(timeout=10)
    return rows


def swarm_rows(creds: Path, duration_s: float, runs: int, work: Path) -> list[str]:
    """Returns the realtime swarm table: info received of each run, plain and secured alternating."""
    rows = ["| run | bus | agents | p_bar | codec | T_end | info received | per agent | steps |",
            "|---|---|---|---|---|---|---|---|---|"]
    for k in range(runs):
        for bus in ("plain", "secured"):
            opts = SwarmOptions(agents=4, iterations=27, duration_s=duration_s, codec="shred", seed=6, mode="realtime",
                                out=work / f"{bus}-{k}", metrics=False, secure=creds if bus == "secured" else None)
            with Swarm(opts) as swarm:
                summary = swarm.wait(timeout_s=600)
            per_agent = ", ".join(f"{x:.2f}" for x in summary["info_received_per_agent"])
            rows.append(f"| {k + 1} | {bus} | 4 | 27 | shred | {duration_s:.0f} s | {summary['info_received']:.3f} | "
                        f"{per_agent} | {summary['steps']} |")
            print(f"swarm {bus} run {k + 1}: info received {summary['info_received']:.3f}", file=sys.stderr)
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, prog="python -m tools.bench.security", description=__doc__.splitlines()[0])
    p.add_argument("--messages", type=int, default=500, help="plans per codec and bus for the latency (bounded)")
    p.add_argument("--gap-ms", type=float, default=2.0, help="pause between plans")
    p.add_argument("--duration-s", type=float, default=15.0, help="simulated seconds of each swarm run")
    p.add_argument("--runs", type=int, default=1, help="swarm runs per bus")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        creds = Path(tmp) / "creds"
        init("benchsec", 4, creds, ["tls/localhost:7447"], days=1)
        started = time.monotonic()
        rows = latency_rows(creds, "benchsec", args.messages, args.gap_ms / 1000)
        rows += ["", *swarm_rows(creds, args.duration_s, args.runs, Path(tmp) / "runs")]
    rows += ["", f"({time.monotonic() - started:.0f} s.)"]
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    configure_core()
    sys.exit(main())
