"""Benchmark of the swarm's wire: plan latency agent-to-agent through a Zenoh router, bytes per plan message.

    nice .venv/bin/python -m tools.bench.swarm --messages 500 [--models build/models-quick]

Prints Markdown rows for BENCHMARKS.md. Latency: a router process on loopback, two client sessions
(sender and receiver); each message is a real plan: codec.encode (batch 1) -> Plan -> wire.encode
-> publish -> router -> wire.decode -> codec.decode (batch 1); measured from before the encode to
after the decode on one clock, paced so messages do not queue. Bytes: `wire.encode(Plan)` per codec
(the same number `dmpc simulate` gives its channel model).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from commands.swarm import REPO, free_port, wait_for_port
from dmpc.codec import CodecError, codec_names, make_codec
from schemas import keys, wire
from schemas.messages import Plan
from services.common.environment import configure_core
from services.common.settings import client_config


def loadable_codecs(models: Path | None = None) -> list:
    """Returns every codec that `make_codec` can load here (`none` first)."""
    out = []
    for name in codec_names():
        try:
            out.append(make_codec(name, models_dir=models))
        except CodecError:
            continue
    return sorted(out, key=lambda c: (c.name != "none", c.name))


def latency_s(codec, horizon: int, endpoint: str, messages: int, gap_s: float, swarm: str = "bench",
              configs: tuple[zenoh.Config, zenoh.Config] | None = None) -> np.ndarray:
    """Returns the end-to-end latency of `messages` plans (seconds), sender to receiver through the router
    (`configs`: the sender's and receiver's Zenoh configs, e.g. with credentials; default plain clients)."""
    rng = np.random.default_rng(0)
    plans = rng.uniform(-1, 1, size=(messages, horizon, 2))
    dtype = np.dtype(codec.latent_dtype).newbyteorder("<")
    arrived: dict[int, float] = {}
    done = threading.Event()
    key = keys.plan_key(swarm, 1)

    def receive(sample) -> None:
        msg = wire.decode(sample.payload.to_bytes(), Plan)
        latent = np.frombuffer(msg.payload, dtype=dtype).reshape(1, -1)
        codec.decode(latent, horizon)
        arrived[msg.t] = time.perf_counter()
        if len(arrived) >= messages:
            done.set()

    sent: dict[int, float] = {}
    tx_conf, rx_conf = configs or (client_config(endpoint), client_config(endpoint))
    with zenoh.open(tx_conf) as tx, zenoh.open(rx_conf) as rx:
        sub = rx.declare_subscriber(keys.plan_key(swarm), receive)
        pub = tx.declare_publisher(key, express=True)
        time.sleep(0.5)  # let the subscription reach the router
        for k in range(messages):
            sent[k] = time.perf_counter()
            latent = codec.encode(plans[k][None])
            payload = np.ascontiguousarray(latent, dtype=dtype).tobytes()
            pub.put(wire.encode(Plan(agent=1, t=k, p=0, codec=codec.name, payload=payload, sent_s=time.time())))
            time.sleep(gap_s)
        done.wait(timeout=10.0)
        sub.undeclare()
    return np.array([arrived[k] - sent[k] for k in sorted(arrived)])


def main(argv: list[str] | None = None) -> int:
    """Prints the Markdown rows; returns the exit code."""
    p = argparse.ArgumentParser(allow_abbrev=False, prog="python -m tools.bench.swarm", description=__doc__.splitlines()[0])
    p.add_argument("--messages", type=int, default=500, help="plans per codec for the latency (bounded)")
    p.add_argument("--models", type=Path, default=None, help="folder of codec bundles (default: models/)")
    p.add_argument("--gap-ms", type=float, default=2.0, help="pause between plans")
    args = p.parse_args(argv)
    codecs = loadable_codecs(args.models)
    print("| codec | H | latent | wire bytes per plan message |")
    print("|---|---|---|---|")
    for codec in codecs:
        for h in (20, 25):
            if codec.supports(h):
                size = wire.plan_message_size(codec.name, codec.latent_size(h), codec.latent_dtype)
                latent = f"{codec.latent_size(h)} x {np.dtype(codec.latent_dtype).name}"
                print(f"| {codec.name} | {h} | {latent} | {size} |")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "services.router", "--listen", endpoint], cwd=str(REPO),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        if not wait_for_port(port, 15.0):
            print("router did not start", file=sys.stderr)
            return 1
        print()
        print("| codec | H | plan latency agent -> router -> agent, median | p99 | messages |")
        print("|---|---|---|---|---|")
        for codec in codecs:
            if not codec.supports(20):
                continue
            lat = latency_s(codec, 20, endpoint, args.messages, args.gap_ms / 1000)
            if len(lat) == 0:
                print(f"| {codec.name} | 20 | no message arrived | | 0 |")
                continue
            med, p99 = np.percentile(lat, [50, 99]) * 1e6
            print(f"| {codec.name} | 20 | {med:.0f} us | {p99:.0f} us | {len(lat)} |")
    finally:
        router.terminate()
        router.wait(timeout=10)
    return 0


if __name__ == "__main__":
    configure_core()
    sys.exit(main())
