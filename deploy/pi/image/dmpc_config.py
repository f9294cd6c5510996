#!/usr/bin/python3
"""The robot's configuration from the boot partition: checked, then applied, before the agent starts.

    python3 deploy/pi/image/dmpc_config.py --check dmpc-agent.env    # on the laptop, before flashing: "ok" or the errors
    /usr/local/lib/dmpc/dmpc_config.py /boot/firmware                # what dmpc-config.service runs at every boot

Reads `dmpc-agent.env` (KEY=VALUE lines, see dmpc-agent.env.example) and, when present beside it, the swarm's
credentials of `dmpc secure init` (`zenoh.json5` or `agent-<id>.json5`, `codec-signing.pub`) and `authorized_keys`.
Every bad or missing value is reported, one line each, and nothing is applied: the unit fails, so
dmpc-agent.service (Requires= it) does not start half-configured. A good file is applied whole: the agent's
environment and credentials in /run/dmpc (tmpfs, so nothing stale survives an edit), Wi-Fi (wpa_supplicant with
the PSK, not the passphrase), the NTP server (the router's host unless NTP_SERVER says otherwise), the hostname and
root's ssh keys. Standard library only: it runs on the image's python3 before any venv, and on the host's tests.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ENV_FILE = "dmpc-agent.env"
KEYS_FILE = "authorized_keys"
ZENOH_FILES = ("zenoh.json5", "agent-{id}.json5")
CODEC_KEY_FILE = "codec-signing.pub"
REQUIRED = ("DMPC_AGENT_ID", "DMPC_AGENTS", "DMPC_SWARM", "DMPC_ROUTER")
OPTIONAL = ("DMPC_CODEC", "DMPC_HORIZON", "DMPC_SAMPLE_EVERY", "DMPC_LOG_LEVEL", "DMPC_METRICS_PORT",
            "DMPC_SYNC_TIMEOUT_S", "ROBOT_HOSTNAME", "NTP_SERVER", "WIFI_COUNTRY", "WIFI_SSID", "WIFI_PASSPHRASE")
# The same rules as schemas.keys (check_name, codec_ref) and services.agent.config: tests/test_pi_image.py holds them equal.
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_CODEC = re.compile(r"^[A-Za-z0-9_-]{1,64}(@[1-9][0-9]{0,8})?$")
_ENDPOINT = re.compile(r"^(tcp|tls|quic|udp)/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):([0-9]{1,5})$")
_HOSTNAME = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")
_KEY_TYPES = ("ssh-ed25519", "ssh-rsa", "ecdsa-sha2-nistp256", "ecdsa-sha2-nistp384", "ecdsa-sha2-nistp521",
              "sk-ssh-ed25519@openssh.com", "sk-ecdsa-sha2-nistp256@openssh.com")


class ConfigError(Exception):
    """The boot partition's configuration is unusable; `problems` has one line per bad or missing value."""

    def __init__(self, problems: list[str]):
        super().__init__("\n".join(problems))
        self.problems = problems


@dataclass(frozen=True)
class RobotConfig:
    """What one robot runs: the agent's settings, its network, clock, name and credentials."""

    agent_id: int
    agents: int
    swarm: str
    router: str
    codec: str = "none"
    horizon: int | None = None
    sample_every: int = 0
    log_level: str = "info"
    metrics_port: int = 9100
    sync_timeout_s: float | None = None
    hostname: str = ""
    ntp_servers: tuple[str, ...] = ()
    wifi_country: str | None = None
    wifi_ssid: str | None = None
    wifi_psk: str | None = None  # 64 hex digits (PBKDF2 of the passphrase), never the passphrase itself
    zenoh_config: Path | None = None  # the credentials' files on the boot partition
    codec_public_key: Path | None = None
    authorized_keys: tuple[str, ...] = ()

    @property
    def router_host(self) -> str:
        return _ENDPOINT.match(self.router).group(2).strip("[]")


def parse_env(text: str) -> dict[str, str]:
    """Returns {KEY: value} of KEY=VALUE lines (# comments, blank lines, one pair of quotes); raises ConfigError."""
    values, problems = {}, []
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        key, eq, value = line.partition("=")
        key, value = key.strip().removeprefix("export ").strip(), value.strip()
        if not eq or not re.fullmatch(r"[A-Z_][A-Z0-9_]*", key):
            problems.append(f"line {number}: not KEY=VALUE: {raw.strip()[:60]!r}")
            continue
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
            value = value[1:-1]
        elif value[:1] in ("'", '"'):
            problems.append(f"line {number}: {key}: unbalanced quote")
            continue
        else:
            value = re.sub(r"\s+#.*$", "", value)  # a trailing comment, unless the value is quoted
        if key in values:
            problems.append(f"line {number}: {key} is set twice")
        values[key] = value
    if problems:
        raise ConfigError(problems)
    return values


def _int(values: dict, key: str, low: int, high: int, problems: list[str], default: int | None = None) -> int | None:
    if key not in values or values[key] == "":
        if default is None and key in REQUIRED:
            problems.append(f"{key} is missing: {_HINTS[key]}")
        return default
    text = values[key]
    digits = text.lstrip("0") or "0"  # int() refuses more than 4300 digits
    if not re.fullmatch(r"[0-9]+", text) or len(digits) > 9 or not low <= int(digits) <= high:
        problems.append(f"{key}={text}: must be a whole number from {low} to {high}")
        return default
    return int(digits)


_HINTS = {
    "DMPC_AGENT_ID": "this robot's index 0..N-1 (DMPC_AGENT_ID=0)",
    "DMPC_AGENTS": "the formation size N, 2..64 (DMPC_AGENTS=4)",
    "DMPC_SWARM": "the swarm name of the router side (DMPC_SWARM=lab)",
    "DMPC_ROUTER": "the router endpoint (DMPC_ROUTER=tls/192.168.1.10:7447)",
}


def _zenoh_credentials(path: Path, agent_id: int, problems: list[str]) -> None:
    """Checks a client config of `dmpc secure init`: // comment lines, then JSON, with agent-<id>'s credentials."""
    text = "\n".join(line for line in path.read_text(errors="replace").splitlines() if not line.lstrip().startswith("//"))
    try:
        conf = json.loads(text)
        tls = conf["transport"]["link"]["tls"]
        user = conf["transport"]["auth"]["usrpwd"]["user"]
        if not isinstance(tls, dict):
            raise TypeError("tls is not an object")
    except (ValueError, KeyError, TypeError, RecursionError):  # RecursionError: JSON nested too deep
        problems.append(f"{path.name}: not a client config of `dmpc secure init` (secrets/clients/agent-{agent_id}.json5)")
        return
    missing = [k for k in ("root_ca_certificate_base64", "connect_certificate_base64", "connect_private_key_base64")
               if not tls.get(k)]
    if missing:
        problems.append(f"{path.name}: no {', '.join(missing)}: copy secrets/clients/agent-{agent_id}.json5 as it is")
    if user != f"agent-{agent_id}":
        problems.append(f"{path.name} holds the credentials of {user}, not of agent-{agent_id} (DMPC_AGENT_ID={agent_id}): "
                        f"copy secrets/clients/agent-{agent_id}.json5")


def _wifi(values: dict, problems: list[str]) -> tuple[str | None, str | None, str | None]:
    """Returns (country, ssid, psk) of the WIFI_* values; none of them set: no Wi-Fi (wired only)."""
    country, ssid, passphrase = (values.get(k) or None for k in ("WIFI_COUNTRY", "WIFI_SSID", "WIFI_PASSPHRASE"))
    if country is not None:
        country = country.upper()
        if not re.fullmatch(r"[A-Z]{2}", country):
            problems.append(f"WIFI_COUNTRY={values['WIFI_COUNTRY']}: must be the two-letter ISO 3166 code (DE, US, GB, ...)")
    if ssid is None:
        if passphrase is not None:
            problems.append("WIFI_PASSPHRASE is set but WIFI_SSID is missing")
        return country, None, None
    if not 1 <= len(ssid.encode()) <= 32:
        problems.append(f"WIFI_SSID: must be 1 to 32 bytes, got {len(ssid.encode())}")
    if country is None:
        problems.append("WIFI_COUNTRY is missing: Wi-Fi needs the country it runs in (WIFI_COUNTRY=DE)")
    if passphrase is None:
        problems.append("WIFI_PASSPHRASE is missing: WPA2 needs 8 to 63 characters (open networks are not supported)")
        return country, ssid, None
    if re.fullmatch(r"[0-9a-fA-F]{64}", passphrase):
        return country, ssid, passphrase.lower()  # already a PSK
    if not 8 <= len(passphrase) <= 63 or not all(32 <= ord(c) < 127 for c in passphrase):
        problems.append(f"WIFI_PASSPHRASE: must be 8 to 63 printable ASCII characters, got {len(passphrase)} characters")
        return country, ssid, None
    psk = hashlib.pbkdf2_hmac("sha1", passphrase.encode(), ssid.encode(), 4096, 32).hex()
    return country, ssid, psk


def check(values: dict[str, str], boot: Path) -> RobotConfig:
    """Returns the robot's configuration from the env file's values and the files in `boot`; raises ConfigError
    listing every problem."""
    problems: list[str] = []
    unknown = sorted(set(values) - set(REQUIRED) - set(OPTIONAL))
    for key in unknown:
        problems.append(f"{key}: unknown setting (known: {', '.join(REQUIRED + OPTIONAL)})")
    agents = _int(values, "DMPC_AGENTS", 2, 64, problems)
    agent_id = _int(values, "DMPC_AGENT_ID", 0, 63, problems)
    if agent_id is not None and agents is not None and agent_id >= agents:
        problems.append(f"DMPC_AGENT_ID={agent_id} must be less than DMPC_AGENTS={agents} (ids are 0..N-1)")
    swarm = values.get("DMPC_SWARM", "")
    if not swarm:
        problems.append(f"DMPC_SWARM is missing: {_HINTS['DMPC_SWARM']}")
    elif not _NAME.match(swarm):
        problems.append(f"DMPC_SWARM={swarm}: must be 1 to 64 letters, digits, _ or -")
    router = values.get("DMPC_ROUTER", "")
    match = _ENDPOINT.match(router)
    if not router:
        problems.append(f"DMPC_ROUTER is missing: {_HINTS['DMPC_ROUTER']}")
    elif not match or not 1 <= int(match.group(3)) <= 65535:
        problems.append(f"DMPC_ROUTER={router}: must be tls/HOST:PORT (or tcp/HOST:PORT on a trusted network), "
                        "e.g. tls/192.168.1.10:7447")
    codec = values.get("DMPC_CODEC") or "none"
    if not _CODEC.match(codec):
        problems.append(f"DMPC_CODEC={codec}: must be a codec name, or name@version (`dmpc codecs` lists them)")
    horizon = _int(values, "DMPC_HORIZON", 1, 128, problems)
    sample_every = _int(values, "DMPC_SAMPLE_EVERY", 0, 10**6, problems, default=0)
    metrics_port = _int(values, "DMPC_METRICS_PORT", 0, 65535, problems, default=9100)
    log_level = values.get("DMPC_LOG_LEVEL") or "info"
    if log_level not in ("debug", "info", "warning", "error"):
        problems.append(f"DMPC_LOG_LEVEL={log_level}: must be debug, info, warning or error")
    sync_timeout_s = None
    if values.get("DMPC_SYNC_TIMEOUT_S"):
        try:
            sync_timeout_s = float(values["DMPC_SYNC_TIMEOUT_S"])
            if not 0 < sync_timeout_s <= 3600:
                raise ValueError
        except ValueError:
            problems.append(f"DMPC_SYNC_TIMEOUT_S={values['DMPC_SYNC_TIMEOUT_S']}: must be seconds, more than 0")
    hostname = values.get("ROBOT_HOSTNAME") or (f"robot{agent_id}" if agent_id is not None else "robot")
    if not _HOSTNAME.match(hostname):
        problems.append(f"ROBOT_HOSTNAME={hostname}: must be 1 to 63 letters, digits or - (not first or last)")
    ntp = tuple(values.get("NTP_SERVER", "").split()) or ((match.group(2).strip("[]"),) if match else ())
    for server in ntp:
        if not re.fullmatch(r"[A-Za-z0-9.:-]+", server):
            problems.append(f"NTP_SERVER: {server!r} is not a host name or address")
    country, ssid, psk = _wifi(values, problems)

    # The credentials: a secured router (tls/) needs this robot's client config and the swarm's codec key.
    candidates = [boot / f.format(id=agent_id) for f in ZENOH_FILES] if agent_id is not None else [boot / ZENOH_FILES[0]]
    found = [p for p in candidates if p.is_file()]
    zenoh_config = found[0] if found else None
    codec_key = boot / CODEC_KEY_FILE if (boot / CODEC_KEY_FILE).is_file() else None
    secured = match is not None and match.group(1) in ("tls", "quic")
    if len(found) > 1:
        problems.append(f"both {found[0].name} and {found[1].name} are on the boot partition: keep one")
    if secured and zenoh_config is None:
        problems.append(f"DMPC_ROUTER={router} is secured but no credentials are on the boot partition: copy "
                        f"secrets/clients/agent-{agent_id}.json5 (as zenoh.json5) and secrets/{CODEC_KEY_FILE} beside {ENV_FILE}")
    if zenoh_config is not None:
        if match is not None and not secured:
            problems.append(f"{zenoh_config.name} is given but DMPC_ROUTER={router} is plain {match.group(1)}/: "
                            "the secured router listens on tls/")
        if agent_id is not None:
            _zenoh_credentials(zenoh_config, agent_id, problems)
        if codec_key is None:
            problems.append(f"{CODEC_KEY_FILE} is missing beside {zenoh_config.name}: copy secrets/{CODEC_KEY_FILE} "
                            "(the agent accepts only codecs the swarm signed)")
    if codec_key is not None and b"-----BEGIN PUBLIC KEY-----" not in codec_key.read_bytes():
        problems.append(f"{CODEC_KEY_FILE}: not a PEM public key (secrets/{CODEC_KEY_FILE} of `dmpc secure init`)")

    keys = []
    if (boot / KEYS_FILE).is_file():
        for number, line in enumerate((boot / KEYS_FILE).read_text(errors="replace").splitlines(), 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            if not any(f" {t} " in f" {line} " for t in _KEY_TYPES):
                problems.append(f"{KEYS_FILE} line {number}: not an ssh public key ({line[:30]}...)")
            keys.append(line)
    if problems:
        raise ConfigError(problems)
    return RobotConfig(agent_id=agent_id, agents=agents, swarm=swarm, router=router, codec=codec, horizon=horizon,
                       sample_every=sample_every, log_level=log_level, metrics_port=metrics_port,
                       sync_timeout_s=sync_timeout_s, hostname=hostname, ntp_servers=ntp, wifi_country=country,
                       wifi_ssid=ssid, wifi_psk=psk, zenoh_config=zenoh_config, codec_public_key=codec_key,
                       authorized_keys=tuple(keys))


def agent_environment(config: RobotConfig, run: Path) -> str:
    """Returns the agent's EnvironmentFile: the DMPC_* settings of `dmpc agent` (services/agent/config.py)."""
    env = {"DMPC_AGENT_ID": config.agent_id, "DMPC_AGENTS": config.agents, "DMPC_SWARM": config.swarm,
           "DMPC_MODE": "client", "DMPC_CONNECT": config.router, "DMPC_NO_MULTICAST_SCOUTING": "true",
           "DMPC_CODEC": config.codec, "DMPC_SAMPLE_EVERY": config.sample_every, "DMPC_LOG_LEVEL": config.log_level,
           "DMPC_METRICS_PORT": config.metrics_port}
    if config.horizon is not None:
        env["DMPC_HORIZON"] = config.horizon
    if config.sync_timeout_s is not None:
        env["DMPC_SYNC_TIMEOUT_S"] = config.sync_timeout_s
    if config.zenoh_config is not None:
        env["DMPC_ZENOH_CONFIG"] = str(run / "zenoh.json5")
    if config.codec_public_key is not None:
        env["DMPC_CODEC_PUBLIC_KEY"] = str(run / CODEC_KEY_FILE)
    return "".join(f"{k}={v}\n" for k, v in env.items())


def wpa_supplicant_conf(config: RobotConfig) -> str:
    """Returns wpa_supplicant's config for the robot's network (the SSID in hex: any bytes are safe)."""
    return (f"ctrl_interface=DIR=/run/wpa_supplicant GROUP=netdev\nupdate_config=0\ncountry={config.wifi_country}\n"
            f"network={{\n\tssid={config.wifi_ssid.encode().hex()}\n\tpsk={config.wifi_psk}\n\tkey_mgmt=WPA-PSK\n}}\n")


def _write(path: Path, text: str, mode: int = 0o644, owner: tuple[int, int] | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(tmp, mode)
    if owner is not None:
        os.chown(tmp, *owner)
    os.replace(tmp, path)


def apply(config: RobotConfig, root: Path = Path("/"), owner: tuple[int, int] | None = None) -> list[Path]:
    """Returns the files written under `root` for this configuration (the agent's in root/run/dmpc, owned by `owner`)."""
    run = root / "run" / "dmpc"
    written = []

    def put(rel: str, text: str, mode: int = 0o644, file_owner=None) -> None:
        _write(root / rel, text, mode, file_owner)
        written.append(root / rel)

    put("run/dmpc/agent.env", agent_environment(config, Path("/run/dmpc")), 0o644)
    for source, name in ((config.zenoh_config, "zenoh.json5"), (config.codec_public_key, CODEC_KEY_FILE)):
        if source is not None:
            put(f"run/dmpc/{name}", source.read_text(), 0o400, owner)
        else:
            (run / name).unlink(missing_ok=True)
    wpa = root / "etc/wpa_supplicant/wpa_supplicant-wlan0.conf"
    if config.wifi_ssid is not None:
        put("etc/wpa_supplicant/wpa_supplicant-wlan0.conf", wpa_supplicant_conf(config), 0o600)
    else:
        wpa.unlink(missing_ok=True)
    put("etc/systemd/timesyncd.conf.d/50-dmpc.conf",
        f"# from {ENV_FILE}: the router's host keeps the swarm's time, and no other server\n[Time]\n"
        f"NTP={' '.join(config.ntp_servers)}\nFallbackNTP=\n")
    put("etc/hostname", config.hostname + "\n")
    put("etc/hosts", f"127.0.0.1\tlocalhost\n127.0.1.1\t{config.hostname}\n::1\t\tlocalhost ip6-localhost ip6-loopback\n")
    put("root/.ssh/authorized_keys", "".join(k + "\n" for k in config.authorized_keys), 0o600)
    os.chmod(root / "root/.ssh", 0o700)
    return written


def summary(config: RobotConfig) -> str:
    """Returns the one line the console shows for a good configuration."""
    wifi = f"Wi-Fi {config.wifi_ssid!r} ({config.wifi_country})" if config.wifi_ssid else "no Wi-Fi (wired)"
    security = "secured (credentials on the boot partition)" if config.zenoh_config else "INSECURE bus (no credentials)"
    return (f"agent {config.agent_id} of N={config.agents}, swarm {config.swarm}, router {config.router}, codec {config.codec}, "
            f"{security}, {wifi}, NTP {' '.join(config.ntp_servers)}, host {config.hostname}, "
            f"{len(config.authorized_keys)} ssh key(s)")


def main(argv: list[str]) -> int:
    """Returns 0 after checking (--check FILE) or checking and applying (BOOT_DIR); 1 with the problems on stderr."""
    if len(argv) == 2 and argv[0] == "--check":
        env_file, do_apply = Path(argv[1]), False
    elif len(argv) == 1:
        env_file, do_apply = Path(argv[0]) / ENV_FILE, True
    else:
        print("usage: dmpc_config.py BOOT_DIR | --check dmpc-agent.env", file=sys.stderr)
        return 2
    try:
        if not env_file.is_file():
            raise ConfigError([f"{env_file} is missing: copy dmpc-agent.env.example there and fill it in"])
        config = check(parse_env(env_file.read_text(errors="replace")), env_file.parent)
    except ConfigError as err:
        for problem in err.problems:
            print(f"dmpc-config: {env_file}: {problem}", file=sys.stderr)
        print(f"dmpc-config: the agent does not start: fix {env_file} (on the boot partition) and reboot", file=sys.stderr)
        return 1
    if do_apply:
        try:
            import pwd

            user = pwd.getpwnam("dmpc")
            owner = (user.pw_uid, user.pw_gid)
        except KeyError:
            owner = None
        apply(config, Path("/"), owner)
        if socket.gethostname() != config.hostname and shutil.which("hostname"):
            subprocess.run(["hostname", config.hostname], check=False)
    print(f"dmpc-config: ok: {summary(config)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
