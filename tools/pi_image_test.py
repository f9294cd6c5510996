"""python -m tools.pi_image_test: the Raspberry Pi image booted in QEMU, its agent in a swarm on this host.

    sudo make pi-image && make pi-image-test          # the image first (root), then this (about 5 minutes)
    python -m tools.pi_image_test --image build/dmpc-pi-0.1.0-arm64.img --duration-s 2.5 --timeout-s 2400

A copy of the image (grown by 1 GiB, so the first boot's growroot has work) gets a `dmpc-agent.env` for agent 1
of N = 2 and an ssh key on its FAT partition (mtools, no loop device), and boots in qemu-system-aarch64 `-M virt`
(TCG, 2 cores) with the kernel and initrd taken from that partition: QEMU's raspi4b machine has no network
device, so it cannot join a swarm. The VM's only network is QEMU's user-mode stack with `restrict=on`: the guest
reaches nothing but 10.0.2.100:7447, forwarded to the host's loopback router, and the host reaches its ssh
through a loopback port. On the host, a `dmpc swarm` of N = 2 with sync timing runs the router, metrics,
simulator and agent 0; agent 1 is the VM's. The run ends with the VM agent's plans counted in the run record;
then, over ssh, the agent unit's journal is read, and a bad env file is shown to stop the agent from starting.
Every wait is bounded. The last stdout line is one JSON object (boot_s, agent_alive_s, steps, info_received, ...).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from commands.swarm import Swarm, SwarmOptions, free_port
from services.common.environment import configure_core

REPO = Path(__file__).resolve().parent.parent
GUEST_ROUTER = "10.0.2.100:7447"  # the one address the guest can reach (guestfwd to the host's router)
VM_AGENT = 1
# The relay QEMU spawns for each guest connection to GUEST_ROUTER: stdin/stdout <-> the host's router.
RELAY = """import os, selectors, socket, sys
s = socket.create_connection(("127.0.0.1", int(sys.argv[1])))
sel = selectors.DefaultSelector()
sel.register(0, selectors.EVENT_READ)
sel.register(s, selectors.EVENT_READ)
while True:
    for key, _ in sel.select():
        data = os.read(0, 65536) if key.fileobj == 0 else s.recv(65536)
        if not data:
            sys.exit(0)
        if key.fileobj == 0:
            s.sendall(data)
        else:
            view = memoryview(data)
            while view:
                view = view[os.write(1, view):]
"""


def run(cmd: list[str], timeout_s: float = 120, **kw) -> subprocess.CompletedProcess:
    """Returns the finished process; raises CalledProcessError or TimeoutExpired."""
    return subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=timeout_s, **kw)


def fat_offset(image: Path) -> int:
    """Returns the byte offset of the image's first (FAT boot) partition."""
    table = json.loads(run(["sfdisk", "--json", str(image)]).stdout)["partitiontable"]
    return table["partitions"][0]["start"] * table.get("sectorsize", 512)


def kernel_and_initrd(image: Path, offset: int, into: Path) -> tuple[Path, Path]:
    """Returns (vmlinuz, initrd) copied out of the image's FAT partition (what raspi-firmware put there)."""
    names = run(["mdir", "-b", "-i", f"{image}@@{offset}", "::/"]).stdout.split()
    names = [n.rsplit("/", 1)[-1] for n in names]
    kernel = sorted(n for n in names if n.startswith("vmlinuz"))[-1]
    initrd = sorted(n for n in names if n.startswith("initrd.img"))[-1]
    out = []
    for name in (kernel, initrd):
        run(["mcopy", "-o", "-i", f"{image}@@{offset}", f"::/{name}", str(into / name)])
        out.append(into / name)
    return out[0], out[1]


def put_on_fat(image: Path, offset: int, source: Path, name: str) -> None:
    run(["mcopy", "-o", "-i", f"{image}@@{offset}", str(source), f"::/{name}"])


class Console:
    """The VM's serial console (a file QEMU writes): when each marker first appeared, in seconds from boot."""

    def __init__(self, path: Path, started: float):
        self.path, self.started, self.seen = path, started, {}

    def poll(self, markers: dict[str, str]) -> dict[str, float]:
        text = self.path.read_text(errors="replace") if self.path.exists() else ""
        for name, pattern in markers.items():
            if name not in self.seen and re.search(pattern, text):
                self.seen[name] = round(time.monotonic() - self.started, 1)
        return self.seen

    def tail(self, lines: int = 30) -> str:
        return "\n".join(self.path.read_text(errors="replace").splitlines()[-lines:]) if self.path.exists() else ""


def agent_alive(swarm: Swarm, index: int) -> bool:
    """Returns True when agent `index`'s liveliness token is on the swarm's router."""
    import zenoh

    from schemas import keys

    with zenoh.open(swarm.client_config()) as session:
        replies = session.liveliness().get(keys.alive_key(swarm.options.swarm, "agent", index), timeout=2.0)
        return any(reply.ok is not None for reply in replies)


def ssh(port: int, key: Path, command: str, timeout_s: float = 120) -> subprocess.CompletedProcess:
    """Returns `command` run as root in the VM over ssh (the key from the boot partition)."""
    return subprocess.run(["ssh", "-i", str(key), "-p", str(port), "-o", "StrictHostKeyChecking=no",
                           "-o", "UserKnownHostsFile=/dev/null", "-o", "LogLevel=ERROR", "-o", "ConnectTimeout=30",
                           "-o", "BatchMode=yes", "root@127.0.0.1", command],
                          capture_output=True, text=True, timeout=timeout_s)


def plans_sent(record: Path, agent: int) -> tuple[int, int]:
    """Returns (steps with agent's stats, its last plans-sent count) of a run record (record.jsonl)."""
    steps, sent = 0, 0
    for line in record.read_text().splitlines():
        entry = json.loads(line)
        stats = entry.get("agents", {}).get(str(agent)) if entry.get("type") == "step" else None
        if stats:
            steps += 1
            sent = max(sent, int(stats.get("sent", 0)))
    return steps, sent


def main(argv: list[str] | None = None) -> int:
    configure_core()
    version = re.search(r'^version = "(.*)"', (REPO / "pyproject.toml").read_text(), re.M).group(1)
    p = argparse.ArgumentParser(allow_abbrev=False, prog="python -m tools.pi_image_test", description=__doc__.splitlines()[0])
    p.add_argument("--image", type=Path, default=REPO / "build" / f"dmpc-pi-{version}-arm64.img")
    p.add_argument("--work", type=Path, default=REPO / "build" / "pi-image-test")
    p.add_argument("--duration-s", type=float, default=2.5, help="simulated time of the run (2.5 s: 10 steps)")
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--timeout-s", type=float, default=2400, help="bound of the whole test")
    p.add_argument("--smp", type=int, default=2)
    p.add_argument("--memory-mib", type=int, default=2048)
    args = p.parse_args(argv)
    result: dict = {"machine": "virt", "cpu": "cortex-a72", "image": str(args.image)}
    deadline = time.monotonic() + args.timeout_s
    qemu = swarm = None
    try:
        for tool in ("qemu-system-aarch64", "mcopy", "sfdisk", "ssh", "ssh-keygen"):
            if shutil.which(tool) is None:
                raise RuntimeError(f"{tool} is missing (make pi-image-test installs qemu-system-arm, mtools, fdisk, ssh)")
        if not args.image.exists():
            raise RuntimeError(f"{args.image} is missing: sudo make pi-image")
        work = args.work
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir(parents=True)
        disk = work / "disk.img"
        run(["cp", "--sparse=always", str(args.image), str(disk)])
        os.truncate(disk, disk.stat().st_size + 2**30)
        offset = fat_offset(disk)
        kernel, initrd = kernel_and_initrd(disk, offset, work)
        run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(work / "id_ed25519")])
        put_on_fat(disk, offset, work / "id_ed25519.pub", "authorized_keys")

        # The host's part of the swarm: router, metrics, simulator, agent 0; agent 1 is the VM's.
        options = SwarmOptions(agents=2, duration_s=args.duration_s, iterations=args.iterations, mode="sync",
                               out=work / "run", sync_timeout_s=180.0, start_timeout_s=args.timeout_s,
                               metrics=False, external_agents=(VM_AGENT,))
        swarm = Swarm(options)
        env = work / "dmpc-agent.env"
        env.write_text(f"# pi_image_test: agent {VM_AGENT} of a host swarm, through QEMU's user network\n"
                       f"DMPC_AGENT_ID={VM_AGENT}\nDMPC_AGENTS=2\nDMPC_SWARM={options.swarm}\n"
                       f"DMPC_ROUTER=tcp/{GUEST_ROUTER}\nDMPC_SYNC_TIMEOUT_S=180\nDMPC_METRICS_PORT=9100\n"
                       "WIFI_COUNTRY=DE\nWIFI_SSID=robot-lab\nWIFI_PASSPHRASE=not-a-real-network\n")
        put_on_fat(disk, offset, env, "dmpc-agent.env")
        swarm.start()
        port = swarm.router_port
        ssh_port = free_port()
        relay_script = work / "relay.py"
        relay_script.write_text(RELAY)
        netdev = (f"user,id=net0,restrict=on,hostfwd=tcp:127.0.0.1:{ssh_port}-:22,"
                  f"guestfwd=tcp:{GUEST_ROUTER}-cmd:{sys.executable} {relay_script} {port}")
        console = work / "console.log"
        cmd = ["qemu-system-aarch64", "-M", "virt", "-cpu", "cortex-a72", "-smp", str(args.smp),
               "-m", str(args.memory_mib), "-accel", "tcg,thread=multi", "-nographic", "-monitor", "none",
               "-serial", f"file:{console}", "-kernel", str(kernel), "-initrd", str(initrd),
               "-append", "root=LABEL=RASPIROOT rw rootwait console=ttyAMA0 fsck.repair=yes net.ifnames=0",
               "-drive", f"if=none,file={disk},format=raw,id=hd0", "-device", "virtio-blk-pci,drive=hd0",
               # romfile= : no PXE option ROM (the kernel is given; ipxe-qemu, a Recommends, is not installed)
               "-netdev", netdev, "-device", "virtio-net-pci,netdev=net0,romfile="]
        result["qemu"] = " ".join(cmd[:9])
        started = time.monotonic()
        qemu = subprocess.Popen(["nice", "-n", "5", *cmd], stdin=subprocess.DEVNULL, stdout=open(work / "qemu.log", "w"),
                                stderr=subprocess.STDOUT, start_new_session=True)
        con = Console(console, started)
        markers = {"kernel_s": r"Linux version", "config_ok_s": r"dmpc-config: ok", "login_s": r"login:"}
        print(f"pi_image_test: VM booting (console {console}), host swarm {options.swarm} router :{port}", file=sys.stderr)
        alive_s = None
        while alive_s is None:
            if time.monotonic() > deadline:
                raise TimeoutError(f"agent {VM_AGENT} not alive within {args.timeout_s:.0f} s; console:\n{con.tail()}")
            if qemu.poll() is not None:
                raise RuntimeError(f"qemu exited ({qemu.returncode}): {(work / 'qemu.log').read_text()[-2000:]}")
            ended = swarm.procs["simulator"].poll()
            if ended not in (None, 0):
                raise RuntimeError(f"the simulator exited ({ended}); logs {work}/run/logs")
            seen = con.poll(markers)
            if "config_ok_s" in seen and (ended == 0 or agent_alive(swarm, VM_AGENT)):  # a run that ended had it alive
                alive_s = round(time.monotonic() - started, 1)
            else:
                time.sleep(3)
        con.poll(markers)
        result.update(boot_s=con.seen.get("login_s"), agent_alive_s=alive_s, console=con.seen)
        print(f"pi_image_test: agent {VM_AGENT} alive after {alive_s} s; running the scenario", file=sys.stderr)
        t0 = time.monotonic()
        summary = swarm.wait(timeout_s=max(60.0, deadline - time.monotonic()))
        result["run_s"] = round(time.monotonic() - t0, 1)
        steps, sent = plans_sent(work / "run" / "record.jsonl", VM_AGENT)
        result.update(steps=summary.get("steps"), info_received=summary.get("info_received"),
                      info_received_per_agent=summary.get("info_received_per_agent"),
                      vm_agent_steps=steps, vm_agent_plans_sent=sent, final_cost=summary.get("final_cost"))

        # Inside the VM: the boot as systemd saw it, the agent's journal, the grown root, then a bad config.
        key = work / "id_ed25519"
        for _ in range(10):
            probe = ssh(ssh_port, key, "true", timeout_s=60)
            if probe.returncode == 0:
                break
            time.sleep(5)
        result["ssh"] = probe.returncode == 0
        if result["ssh"]:
            analyze = ssh(ssh_port, key, "systemd-analyze time; systemd-analyze blame | head -n 8").stdout
            (work / "systemd-analyze.txt").write_text(analyze)
            found = re.search(r"= ([0-9.]+min )?([0-9.]+)s", analyze)
            if found:
                result["systemd_boot_s"] = round(float((found.group(1) or "0min").rstrip("min ")) * 60
                                                 + float(found.group(2)), 1)
            journal = ssh(ssh_port, key, "journalctl -b --no-pager -o short-monotonic "
                                         "-u dmpc-growroot -u dmpc-config -u dmpc-agent").stdout
            (work / "journal.txt").write_text(journal)
            result["journal"] = str(work / "journal.txt")
            root = ssh(ssh_port, key, "df -B1 --output=size / | tail -n 1; hostname; cat /etc/dmpc-release").stdout.split("\n")
            result.update(root_fs_bytes=int(root[0].strip() or 0), hostname=root[1].strip(), release=root[2].strip())
            bad = ssh(ssh_port, key, "sed -i 's/^DMPC_AGENT_ID=.*/DMPC_AGENT_ID=5/' /boot/firmware/dmpc-agent.env; "
                                     "systemctl restart dmpc-config.service dmpc-agent.service; sleep 5; "
                                     "systemctl is-active dmpc-agent.service; "
                                     "journalctl -b --no-pager -o cat -t dmpc-config | tail -n 2", timeout_s=300)
            lines = bad.stdout.strip().splitlines()
            result["bad_config"] = {"agent_state": lines[0] if lines else None, "message": lines[-2:] if lines else []}
        return_code = 0
    except (RuntimeError, TimeoutError, subprocess.SubprocessError, OSError, ValueError) as err:
        result["error"] = str(err)[-3000:]
        return_code = 1
    finally:
        if qemu is not None and qemu.poll() is None:
            os.killpg(qemu.pid, signal.SIGTERM)
            try:
                qemu.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(qemu.pid, signal.SIGKILL)
                qemu.wait(timeout=10)
        if swarm is not None:
            swarm.stop()
    result["total_s"] = round(time.monotonic() - deadline + args.timeout_s, 1)
    print(json.dumps(result))
    return return_code


if __name__ == "__main__":
    sys.exit(main())
