"""Before and after the live codec trainer, on a scenario family the shipped training did not cover.

    python -m tools.live_codec_study --agents 4 --plant dynamic --out runs/live-study

The shipped codecs were trained on two-robot tasks of the kinematic plant. This study runs a swarm
of real processes on loopback (router, codec server, codec trainer, N agents with SHRED version 1
sending every plan as a sample) on the chosen family for the recording seeds, asks the trainer for
a new version (a TrainRequest: warm from version 1's weights unless --from-scratch; a version worse than
version 1 on the held-out runs is refused), waits until the codec server announces version 2, and then compares
version 1 and version 2 in `dmpc simulate` on held-out seeds: the validation MSE on the recorded
plans (from version 2's manifest: its own, and version 1's on the same plans) and the closed loop's
final value function. Prints a Markdown table and, last, one JSON line.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from commands.swarm import free_port, start_process, terminate, wait_for_port
from dmpc.agent import SolverConfig
from dmpc.closed_loop import simulate
from dmpc.codec import make_codec
from dmpc.scenarios import test_scenario
from schemas import keys, wire
from schemas.codec import CodecVersion, TrainRequest
from services.common.environment import configure_core
from services.common.settings import client_config

SWARM = "study"


def _spawn(name: str, args: list[str], logs: Path) -> subprocess.Popen:
    return start_process(["-m", *args], logs / f"{name}.log")


def record_and_train(args: argparse.Namespace, out: Path) -> Path:
    """Returns the folder of version 2 after recording the swarm's runs and asking for a training."""
    import zenoh

    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    port = free_port()
    bus = ["--swarm", SWARM, "--connect", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting", "--metrics-port", "0"]
    procs = {"router": _spawn("router", ["services.router", "--listen", f"tcp/127.0.0.1:{port}"], logs)}
    announced: list[CodecVersion] = []
    session = None
    try:
        if not wait_for_port(port, 20.0):
            raise RuntimeError("the router did not listen")
        session = zenoh.open(client_config(f"tcp/127.0.0.1:{port}"))
        session.declare_subscriber(keys.codec_version_key(SWARM, "shred"),
                                   lambda s: announced.append(wire.decode(s.payload.to_bytes(), CodecVersion)))
        procs["codec-server"] = _spawn("codec-server", ["services.codec_server", *bus, "--versions", str(out / "versions")],
                                       logs)
        procs["codec-trainer"] = _spawn("codec-trainer", [
            "services.codec_trainer", *bus, "--codec", "shred", "--data", str(out / "trainer"),
            "--epochs", str(args.epochs), "--train-seconds", str(args.train_seconds), "--torch-threads", "2",
            "--max-loss-ratio", str(args.max_loss_ratio)], logs)
        for i in range(args.agents):
            procs[f"agent-{i}"] = _spawn(f"agent-{i}", [
                "services.agent", *bus, "--agent-id", str(i), "--agents", str(args.agents), "--codec", "shred",
                "--sample-every", "1", "--runs", str(len(args.record_seeds))], logs)
        for seed in args.record_seeds:
            sim = _spawn(f"simulator-{seed}", [
                "services.simulator", *bus, "--agents", str(args.agents), "--codec", "shred", "--plant", args.plant,
                "--duration-s", str(args.duration_s), "--timing", "sync", "--seed", str(seed), "--runs", "1",
                "--run-id", f"record-{seed}"], logs)
            if sim.wait(timeout=600) != 0:
                raise RuntimeError(f"recording run of seed {seed} failed: {logs}/simulator-{seed}.log")
            print(f"recorded seed {seed}", file=sys.stderr)
        session.put(keys.train_key(SWARM), wire.encode(TrainRequest(codec="shred", from_scratch=args.from_scratch,
                                                                    sent_s=time.time())))
        deadline = time.monotonic() + args.train_seconds + 300
        while not announced:
            if time.monotonic() > deadline or procs["codec-trainer"].poll() is not None:
                raise RuntimeError(f"no version 2 announced (refused as worse than version 1 with --max-loss-ratio "
                                   f"{args.max_loss_ratio}?); see {logs}/codec-trainer.log")
            time.sleep(0.5)
        return out / "versions" / "shred" / str(announced[0].version)
    finally:
        if session is not None:
            session.close()
        terminate([p for n, p in procs.items() if n != "router"])
        terminate([procs["router"]])


def final_values(args: argparse.Namespace, codec) -> list[float]:
    """Returns the final value function of `dmpc simulate` on every held-out seed."""
    solver = SolverConfig(policy=getattr(codec, "default_policy", "sender-exact"))
    return [simulate(test_scenario(args.agents, seed), 20, args.eval_duration_s, solver, codec, plant=args.plant).final_cost
            for seed in args.eval_seeds]


def anchored_v1(root: Path) -> Path:
    """Returns the models folder of version 1 with only the trainer's zero anchor applied (no training)."""
    from dmpc.onnx_codec import default_models_dir
    from training.export import export
    from training.models import anchor_zero
    from training.recover import recover

    model = recover(default_models_dir() / "shred")
    anchor_zero(model)
    probe = {20: np.random.default_rng(0).uniform(-1, 1, (256, 20, 2)).astype(np.float32)}  # for the parity check
    export(model, root / "shred", {"horizons": [20]}, probe)
    return root


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(allow_abbrev=False, prog="python -m tools.live_codec_study", description=__doc__.split("\n\n")[0])
    p.add_argument("--agents", type=int, default=4, help="formation size N (the shipped codecs saw N = 2)")
    p.add_argument("--plant", default="dynamic", choices=["kinematic", "dynamic"], help="plant of the family")
    p.add_argument("--record-seeds", type=int, nargs="+", default=[0, 1, 2, 3], help="scenarios recorded in the swarm")
    p.add_argument("--duration-s", type=float, default=100.0, help="simulated seconds of each recorded run")
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[100, 101, 102, 103, 104], help="held-out scenarios")
    p.add_argument("--eval-duration-s", type=float, default=200.0, help="T_end of the closed loops compared")
    p.add_argument("--epochs", type=int, default=300, help="trainer epochs at most (it stops when validation stalls)")
    p.add_argument("--train-seconds", type=float, default=600.0, help="trainer time box")
    p.add_argument("--from-scratch", action="store_true", help="train version 2 from scratch, not from version 1")
    p.add_argument("--max-loss-ratio", type=float, default=1.0,
                   help="the trainer refuses a version whose validation loss exceeds this times version 1's (0: off)")
    p.add_argument("--out", default="runs/live-study", help="folder of the swarm's logs, data and versions")
    args = p.parse_args(argv)
    out = Path(args.out).resolve()
    shutil.rmtree(out, ignore_errors=True)
    folder = record_and_train(args, out)
    manifest = json.loads((folder / "manifest.json").read_text())
    v2_root = out / "v2"
    shutil.copytree(folder, v2_root / "shred")
    training = manifest["training"]
    v2 = f"shred@{manifest['version']}"
    rows = {"none": final_values(args, make_codec("none")), "shred@1": final_values(args, make_codec("shred"))}
    mse = {"shred@1": training.get("parent_validation_loss"), v2: manifest["validation_loss"]}
    if training.get("zero_anchor", {}).get("applied"):  # which part of the change is the anchor: version 1 with it
        anchored = anchored_v1(out / "v1-anchored")
        rows["shred@1 + zero anchor"] = final_values(args, make_codec("shred", models_dir=anchored))
    rows[v2] = final_values(args, make_codec("shred", models_dir=v2_root))
    print(f"N = {args.agents}, plant {args.plant}; recorded seeds {args.record_seeds} "
          f"({manifest['provenance']['sequences']} plans), held-out seeds {args.eval_seeds}, T_end {args.eval_duration_s} s")
    print("\n| codec | validation MSE on the recorded plans | mean final value | max final value |\n|---|---|---|---|")
    for name, values in rows.items():
        m = mse.get(name)
        print(f"| {name} | {'-' if m is None else f'{m:.3e}'} | {np.mean(values):.3e} | {np.max(values):.3e} |")
    print(json.dumps({"agents": args.agents, "plant": args.plant, "sequences": manifest["provenance"]["sequences"],
                      "validation_mse": mse, "final_values": rows, "epochs": training.get("epochs"),
                      "warm_start": training.get("warm_start")}))
    return 0


if __name__ == "__main__":
    configure_core()
    sys.exit(main())
