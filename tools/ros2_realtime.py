"""The ros2 plant in realtime against fake robots that drive as real bases do (odometry at 50 Hz, the last command
held), with and without the simulator's prediction (docs/ROS2.md), beside the kinematic plant:

    .venv/bin/python -m tools.ros2_realtime --duration-s 20 --out build/ros2-realtime

Prints one JSON object: each variant's final value function, steps and reason. Realtime: the figures depend on the
machine's load (a loaded machine makes iterations late), so compare the variants of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
from pathlib import Path

import zenoh

from commands.swarm import Swarm, SwarmOptions
from dmpc.scenarios import make_scenario
from services.common.settings import client_config
from tools.fake_robot import FakeRobots

KEYS = ("final_cost", "steps", "reason", "info_received")


def run(plant: str, out: Path, agents: int, duration_s: float, seed: int, rate_hz: float = 50.0) -> dict:
    """Returns the summary keys of one realtime `dmpc swarm` run (with fake robots when plant is ros2)."""
    opts = SwarmOptions(agents=agents, duration_s=duration_s, plant=plant, mode="realtime", out=out, metrics=False,
                        seed=seed)
    with Swarm(opts) as swarm:
        if plant != "ros2":
            return {k: swarm.wait(timeout_s=duration_s + 120).get(k) for k in KEYS}
        stop = threading.Event()
        with zenoh.open(client_config(swarm.endpoint)) as session:
            robots = FakeRobots(session, make_scenario(opts.family, agents, seed).initial, [(0.0, 0.0, 0.0)])
            driver = threading.Thread(target=robots.run_at, args=(rate_hz, stop), daemon=True)
            driver.start()
            try:
                return {k: swarm.wait(timeout_s=duration_s + 120).get(k) for k in KEYS}
            finally:
                stop.set()
                driver.join(timeout=5)
                robots.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.ros2_realtime", description=__doc__.splitlines()[0],
                                allow_abbrev=False)
    p.add_argument("--agents", type=int, default=2)
    p.add_argument("--duration-s", type=float, default=20.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("build") / "ros2-realtime")
    args = p.parse_args(argv)
    os.environ.setdefault("DMPC_ROS_MAX_POSE_AGE_S", "1.0")  # a loaded machine's late reads are not stale robots
    result = {"kinematic": run("kinematic", args.out / "kinematic", args.agents, args.duration_s, args.seed)}
    for predict in ("true", "false"):
        os.environ["DMPC_ROS_PREDICT"] = predict
        result[f"ros2_predict_{predict}"] = run("ros2", args.out / f"ros2-predict-{predict}", args.agents,
                                                args.duration_s, args.seed)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
