"""The Raspberry Pi image (deploy/pi/image/): its boot-partition config checker on the host, and, only with
`pytest -m pi_image` (make pi-image-test; the image built by `sudo make pi-image`; about 5 minutes), the image
booted in QEMU."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from commands import secure
from schemas import keys
from services.agent.config import AgentConfig

ROOT = Path(__file__).resolve().parents[1]
IMAGE = ROOT / "deploy" / "pi" / "image"
_spec = importlib.util.spec_from_file_location("dmpc_config", IMAGE / "dmpc_config.py")
cfg = importlib.util.module_from_spec(_spec)
sys.modules["dmpc_config"] = cfg  # dataclasses look their module up there
_spec.loader.exec_module(cfg)

GOOD = "DMPC_AGENT_ID=1\nDMPC_AGENTS=3\nDMPC_SWARM=lab\nDMPC_ROUTER=tcp/192.168.1.10:7447\n"


def problems(text: str, boot: Path) -> list[str]:
    """Returns the checker's problems with an env file (empty when it is good)."""
    try:
        cfg.check(cfg.parse_env(text), boot)
    except cfg.ConfigError as err:
        return err.problems
    return []


@pytest.fixture(scope="module")
def credentials(tmp_path_factory) -> Path:
    """A real `dmpc secure init` folder for a swarm of 3."""
    out = tmp_path_factory.mktemp("secrets")
    secure.init("lab", 3, out, ["tls/192.168.1.10:7447"])
    return out


def test_a_good_insecure_file_is_accepted_and_the_agent_takes_its_environment(tmp_path):
    config = cfg.check(cfg.parse_env(GOOD + "# a comment\nDMPC_CODEC='shred@1'  \nDMPC_SAMPLE_EVERY=10 # trailing\n"), tmp_path)
    assert (config.agent_id, config.agents, config.swarm, config.codec, config.sample_every) == (1, 3, "lab", "shred@1", 10)
    assert config.hostname == "robot1" and config.ntp_servers == ("192.168.1.10",) and config.zenoh_config is None
    env = dict(line.split("=", 1) for line in cfg.agent_environment(config, Path("/run/dmpc")).splitlines())
    agent = AgentConfig(**{k.removeprefix("DMPC_").lower(): v for k, v in env.items()})  # what `dmpc agent` makes of it
    assert (agent.agent_id, agent.agents, agent.connect, agent.codec, agent.mode) == (1, 3, ["tcp/192.168.1.10:7447"],
                                                                                      "shred@1", "client")
    assert agent.no_multicast_scouting and agent.zenoh_config is None


def test_the_example_is_good_once_the_credentials_are_beside_it(tmp_path, credentials):
    example = (IMAGE / "dmpc-agent.env.example").read_text()
    assert any("no credentials are on the boot partition" in p for p in problems(example, tmp_path))
    (tmp_path / "agent-0.json5").write_text((credentials / "clients" / "agent-0.json5").read_text())
    (tmp_path / "codec-signing.pub").write_text((credentials / "codec-signing.pub").read_text())
    config = cfg.check(cfg.parse_env(example), tmp_path)
    assert config.zenoh_config.name == "agent-0.json5" and config.router == "tls/192.168.1.10:7447"
    env = cfg.agent_environment(config, Path("/run/dmpc"))
    assert "DMPC_ZENOH_CONFIG=/run/dmpc/zenoh.json5\n" in env and "DMPC_CODEC_PUBLIC_KEY=/run/dmpc/codec-signing.pub\n" in env


@pytest.mark.parametrize("line, fragment", [
    ("DMPC_AGENT_ID=x", "DMPC_AGENT_ID=x: must be a whole number from 0 to 63"),
    ("DMPC_AGENT_ID=3", "DMPC_AGENT_ID=3 must be less than DMPC_AGENTS=3"),
    ("DMPC_AGENTS=1", "DMPC_AGENTS=1: must be a whole number from 2 to 64"),
    ("DMPC_AGENTS=-4", "DMPC_AGENTS=-4: must be a whole number"),
    ("DMPC_SWARM=my lab", "DMPC_SWARM=my lab: must be 1 to 64 letters"),
    ("DMPC_ROUTER=192.168.1.10:7447", "DMPC_ROUTER=192.168.1.10:7447: must be tls/HOST:PORT"),
    ("DMPC_ROUTER=tcp/192.168.1.10:99999", "DMPC_ROUTER=tcp/192.168.1.10:99999: must be tls/HOST:PORT"),
    ("DMPC_CODEC=shred@0", "DMPC_CODEC=shred@0: must be a codec name"),
    ("DMPC_LOG_LEVEL=loud", "DMPC_LOG_LEVEL=loud: must be debug, info, warning or error"),
    ("DMPC_SYNC_TIMEOUT_S=0", "DMPC_SYNC_TIMEOUT_S=0: must be seconds"),
    ("DMPC_METRICS_PORT=70000", "DMPC_METRICS_PORT=70000: must be a whole number from 0 to 65535"),
    ("ROBOT_HOSTNAME=robot_1", "ROBOT_HOSTNAME=robot_1: must be 1 to 63 letters"),
    ("DMPC_AGENT=1", "DMPC_AGENT: unknown setting"),
    ("WIFI_SSID=lab", "WIFI_COUNTRY is missing"),
    ("WIFI_SSID=lab", "WIFI_PASSPHRASE is missing"),
    ("WIFI_PASSPHRASE=longenough", "WIFI_PASSPHRASE is set but WIFI_SSID is missing"),
    ("WIFI_COUNTRY=Germany", "WIFI_COUNTRY=Germany: must be the two-letter ISO 3166 code"),
    ("WIFI_SSID=lab\nWIFI_COUNTRY=DE\nWIFI_PASSPHRASE=short", "WIFI_PASSPHRASE: must be 8 to 63 printable ASCII"),
    ("WIFI_SSID=" + "x" * 33, "WIFI_SSID: must be 1 to 32 bytes"),
    ("DMPC_AGENTS", "line 5: not KEY=VALUE"),
    ("DMPC_SWARM='lab", "unbalanced quote"),
])
def test_each_bad_value_is_refused_with_a_message_naming_it(tmp_path, line, fragment):
    replaced = {part.split("=", 1)[0] for part in line.splitlines() if "=" in part}
    text = "".join(kept + "\n" for kept in GOOD.splitlines() if kept.split("=", 1)[0] not in replaced) + line + "\n"
    found = problems(text, tmp_path)
    assert any(fragment in p for p in found), found


@pytest.mark.parametrize("key", cfg.REQUIRED)
def test_each_required_value_missing_is_named(tmp_path, key):
    text = "".join(line + "\n" for line in GOOD.splitlines() if not line.startswith(key + "="))
    found = problems(text, tmp_path)
    assert any(p.startswith(f"{key} is missing: ") for p in found), found


def test_every_problem_is_reported_at_once(tmp_path):
    found = problems("DMPC_AGENT_ID=9\nDMPC_AGENTS=2\nDMPC_ROUTER=lab\nWIFI_SSID=x\n", tmp_path)
    assert len(found) >= 5, found  # id >= N, swarm missing, router, Wi-Fi country and passphrase


def test_credentials_must_be_this_robots_and_complete(tmp_path, credentials):
    secured = GOOD.replace("tcp/", "tls/")
    (tmp_path / "zenoh.json5").write_text((credentials / "clients" / "agent-2.json5").read_text())
    found = problems(secured, tmp_path)
    assert any("holds the credentials of agent-2, not of agent-1" in p for p in found), found
    assert any("codec-signing.pub is missing" in p for p in found), found
    (tmp_path / "zenoh.json5").write_text((credentials / "clients" / "agent-1.json5").read_text())
    (tmp_path / "codec-signing.pub").write_text((credentials / "codec-signing.pub").read_text())
    assert problems(secured, tmp_path) == []
    assert any("is plain tcp/" in p for p in problems(GOOD, tmp_path))
    (tmp_path / "agent-1.json5").write_text((tmp_path / "zenoh.json5").read_text())
    assert any("keep one" in p for p in problems(secured, tmp_path))
    (tmp_path / "agent-1.json5").unlink()
    (tmp_path / "zenoh.json5").write_text('{"mode": "client"}')
    assert any("not a client config of `dmpc secure init`" in p for p in problems(secured, tmp_path))
    (tmp_path / "codec-signing.pub").write_text("not a key")
    assert any("not a PEM public key" in p for p in problems(secured, tmp_path))


def test_ssh_keys_are_checked(tmp_path):
    (tmp_path / "authorized_keys").write_text("# mine\nssh-ed25519 AAAAC3NzaC1lZDI1NTE5AAAA me@laptop\n")
    assert cfg.check(cfg.parse_env(GOOD), tmp_path).authorized_keys == ("ssh-ed25519 AAAAC3NzaC1lZDI1NTE5AAAA me@laptop",)
    (tmp_path / "authorized_keys").write_text("my password\n")
    assert any("authorized_keys line 1: not an ssh public key" in p for p in problems(GOOD, tmp_path))


def test_the_name_rules_are_those_of_the_wire():
    for name in ("lab", "a-b_C9", "x" * 64, "", "x" * 65, "a b", "a/b", "ä", "shred@1", "shred@0", "shred@x", "none"):
        try:
            keys.codec_ref(name)
            ok = True
        except ValueError:
            ok = False
        assert bool(cfg._CODEC.match(name)) == ok, name
        try:
            keys.check_name(name)
            ok = True
        except ValueError:
            ok = False
        assert bool(cfg._NAME.match(name)) == ok, name


def test_wifi_keeps_the_psk_not_the_passphrase(tmp_path):
    text = GOOD + 'WIFI_COUNTRY=de\nWIFI_SSID="IEEE"\nWIFI_PASSPHRASE=password\n'
    config = cfg.check(cfg.parse_env(text), tmp_path)
    # IEEE 802.11i-2004, annex H.4: passphrase "password", SSID "IEEE"
    assert config.wifi_psk == "f42c6fc52df0ebef9ebb4b90b38a5f902e83fe1b135a70e23aed762e9710a12e"
    conf = cfg.wpa_supplicant_conf(config)
    assert "country=DE\n" in conf and "ssid=49454545\n" in conf and "password" not in conf


def test_apply_writes_the_agent_environment_and_the_system_files(tmp_path, credentials):
    boot = tmp_path / "boot"
    boot.mkdir()
    (boot / "zenoh.json5").write_text((credentials / "clients" / "agent-1.json5").read_text())
    (boot / "codec-signing.pub").write_text((credentials / "codec-signing.pub").read_text())
    (boot / "authorized_keys").write_text("ssh-ed25519 AAAAC3NzaC1lZDI1NTE5AAAA me\n")
    text = GOOD.replace("tcp/", "tls/") + "WIFI_COUNTRY=DE\nWIFI_SSID=lab\nWIFI_PASSPHRASE='pass word #1'\nNTP_SERVER=10.0.0.1\n"
    config = cfg.check(cfg.parse_env(text), boot)
    root = tmp_path / "root"
    written = cfg.apply(config, root)
    assert (root / "run/dmpc/zenoh.json5").stat().st_mode & 0o777 == 0o400
    assert (root / "etc/wpa_supplicant/wpa_supplicant-wlan0.conf").stat().st_mode & 0o777 == 0o600
    assert (root / "etc/hostname").read_text() == "robot1\n"
    assert "NTP=10.0.0.1\n" in (root / "etc/systemd/timesyncd.conf.d/50-dmpc.conf").read_text()
    assert (root / "root/.ssh/authorized_keys").read_text() == "ssh-ed25519 AAAAC3NzaC1lZDI1NTE5AAAA me\n"
    assert all("pass word" not in p.read_text() for p in written)
    # the Wi-Fi and the credentials gone from the env file: gone from the robot at the next boot
    cfg.apply(cfg.check(cfg.parse_env(GOOD), tmp_path / "empty"), root)
    assert not (root / "etc/wpa_supplicant/wpa_supplicant-wlan0.conf").exists()
    assert not (root / "run/dmpc/zenoh.json5").exists()


def _command(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(IMAGE / "dmpc_config.py"), *args], capture_output=True, text=True)


def test_the_command_says_ok_or_lists_the_problems(tmp_path):
    env = tmp_path / "dmpc-agent.env"
    env.write_text(GOOD)
    proc = _command("--check", str(env))
    assert proc.returncode == 0 and proc.stdout.startswith("dmpc-config: ok: agent 1 of N=3, swarm lab"), proc
    assert "INSECURE" in proc.stdout
    env.write_text(GOOD.replace("DMPC_AGENTS=3", "DMPC_AGENTS=one"))
    proc = _command("--check", str(env))
    assert proc.returncode == 1 and "DMPC_AGENTS=one: must be a whole number" in proc.stderr
    assert "the agent does not start" in proc.stderr
    proc = _command(str(tmp_path / "nowhere"))
    assert proc.returncode == 1 and "dmpc-agent.env is missing" in proc.stderr


def test_the_units_start_the_agent_only_after_its_config_and_restart_it():
    agent = (IMAGE / "dmpc-agent.service").read_text()
    assert "Requires=dmpc-config.service" in agent and "After=dmpc-config.service" in agent
    assert "Restart=always" in agent and "EnvironmentFile=/run/dmpc/agent.env" in agent
    assert "ExecStart=/opt/dmpc/venv/bin/dmpc agent" in agent and "/opt/dmpc/venv" in (IMAGE / "build.sh").read_text()
    config = (IMAGE / "dmpc-config.service").read_text()
    assert "StandardError=journal+console" in config and "Type=oneshot" in config
    assert "Storage=volatile" in (IMAGE / "journald.conf").read_text()
    for name in ("dmpc-config.service", "dmpc-agent.service", "dmpc-growroot.service", "journald.conf", "sshd.conf",
                 "ssh-hostkeys.conf", "wait-online.conf", "wired.network", "wireless.network", "wpa_supplicant.conf",
                 "dmpc_config.py", "growroot.sh", "dmpc-agent.env.example"):
        assert f"$here/{name}" in (IMAGE / "build.sh").read_text(), f"build.sh does not install {name}"


@pytest.mark.parametrize("script", ["build.sh", "growroot.sh"])
def test_the_scripts_parse_and_pass_shellcheck(script):
    path = IMAGE / script
    shell = "bash" if path.read_text().startswith("#!/usr/bin/env bash") else "sh"
    assert subprocess.run([shell, "-n", str(path)], capture_output=True).returncode == 0
    shellcheck = Path(sys.executable).parent / "shellcheck"
    if shellcheck.exists():
        proc = subprocess.run([str(shellcheck), str(path)], capture_output=True, text=True, timeout=30)
        assert proc.returncode == 0, proc.stdout


@pytest.mark.pi_image
@pytest.mark.skipif(not list((ROOT / "build").glob("dmpc-pi-*-arm64.img")), reason="no image: sudo make pi-image")
def test_the_image_boots_in_qemu_and_its_agent_joins_a_host_swarm():
    proc = subprocess.run([sys.executable, "-m", "tools.pi_image_test"], cwd=ROOT, capture_output=True, text=True,
                          timeout=3600)
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert proc.returncode == 0, result.get("error") or proc.stderr[-3000:]
    assert result["steps"] > 0 and result["vm_agent_steps"] == result["steps"] and result["vm_agent_plans_sent"] > 0
    assert result["info_received"] > 0.5 and result["ssh"]
    assert result["bad_config"]["agent_state"] != "active"
