"""Credentials of a secured swarm: a CA, certificates, passwords, Zenoh configs and the codec signing key.

    dmpc secure init --swarm lab --agents 4 --out secrets                        # router on this machine
    dmpc secure init --swarm lab --agents 4 --out secrets --router tls/192.168.1.10:7447 --router tls/router:7447
    dmpc secure sign-codecs --key secrets/codec-signing.key --models models    # manifest.sig in every bundle

Writes into --out (files with secrets are mode 0600; --out refuses to overwrite unless --force):

    ca.pem, ca.key              the swarm's certificate authority (keep ca.key offline; it signs new certificates)
    router.json5                the router's Zenoh config: TLS listener with client certificates required (mTLS),
                                user/password authentication and the access-control policy (schemas/policy.py)
    users.txt                   the router's user:password dictionary (referenced by router.json5, same folder)
    clients/<service>.json5     one Zenoh client config per service: its certificate and key inline, its user
                                and password, the router endpoints; pass it as --zenoh-config / DMPC_ZENOH_CONFIG
    codec-signing.key/.pub      Ed25519 key pair: the trainer signs codec bundles, agents verify them
    swarm.json                  the swarm name, N, the router endpoints and the service names
    models/                     the shipped codec bundles, each with the swarm's signature (manifest.sig)

Both mutual TLS and user/password are used, because Zenoh 1.10 combines them (both must pass) and the
access-control subject of each service requires both its certificate's common name and its user name:
a leaked password file alone, or a copied key alone, does not let a host on the LAN in.
"""

from __future__ import annotations

import argparse
import base64
import datetime as dt
import ipaddress
import json
import os
import secrets
import sys
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from schemas.keys import check_name
from schemas.policy import access_control, service_names
from schemas.ros2 import MAX_ROS_DOMAIN

DEFAULT_ROUTER = "tls/localhost:7447"


def _pem_key(key) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _pem_cert(cert) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def make_ca(swarm: str, days: int):
    """Returns (key, certificate) of a self-signed CA for the swarm (EC P-256)."""
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"dmpc {swarm} CA")])
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    return key, cert


def issue(ca_key, ca_cert, common_name: str, days: int, server_names: list[str] | None = None):
    """Returns (key, certificate) signed by the CA: a server certificate for `server_names` (DNS names or IPs),
    else a client certificate whose common name is the service's identity."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    builder = (x509.CertificateBuilder()
               .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
               .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
               .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True))
    if server_names:
        sans = []
        for name in server_names:
            try:
                sans.append(x509.IPAddress(ipaddress.ip_address(name)))
            except ValueError:
                sans.append(x509.DNSName(name))
        builder = (builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
                   .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False))
    else:
        builder = builder.add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
    return key, builder.sign(ca_key, hashes.SHA256())


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def _host(endpoint: str) -> str:
    """Returns the host of a Zenoh endpoint such as tls/192.168.1.10:7447 or tls/[::1]:7447."""
    if "/" not in endpoint or ":" not in endpoint:
        raise ValueError(f"not a Zenoh endpoint (proto/host:port): {endpoint!r}")
    host = endpoint.split("/", 1)[1].rsplit(":", 1)[0]
    return host.strip("[]")


def router_config(swarm: str, agents: int, ca_pem: bytes, key_pem: bytes, cert_pem: bytes, listen: list[str],
                  ros_domain: int = 0) -> dict:
    """Returns the router's Zenoh configuration (users.txt beside it; `dmpc router` resolves it there); the ROS 2
    identities (bridge, ros2 plant, ROS clients) get ROS domain `ros_domain`."""
    return {
        "mode": "router",
        "listen": {"endpoints": listen},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {"tls": {"root_ca_certificate_base64": _b64(ca_pem), "listen_private_key_base64": _b64(key_pem),
                             "listen_certificate_base64": _b64(cert_pem), "enable_mtls": True}},
            "auth": {"usrpwd": {"dictionary_file": "users.txt"}},
        },
        "access_control": access_control(swarm, agents, ros_domain),
        # A read-only admin space and no plugins: zenohd's REST plugin would open a session local to the router,
        # where access control does not apply (it covers remote transports only), i.e. a publish API on the swarm's
        # keys for anything that reaches its HTTP port. compose.yaml checks the router's health from its listener.
        "adminspace": {"enabled": True, "permissions": {"read": True, "write": False}},
    }


def client_config(ca_pem: bytes, key_pem: bytes, cert_pem: bytes, user: str, password: str, connect: list[str]) -> dict:
    """Returns one service's Zenoh client configuration, its credentials inline."""
    return {
        "mode": "client",
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"root_ca_certificate_base64": _b64(ca_pem), "enable_mtls": True,
                             "connect_private_key_base64": _b64(key_pem), "connect_certificate_base64": _b64(cert_pem)}},
            "auth": {"usrpwd": {"user": user, "password": password}},
        },
    }


def _write(path: Path, data: bytes | str, secret: bool) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC
    fd = os.open(path, flags, 0o600 if secret else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
    os.chmod(path, 0o600 if secret else 0o644)


def _json5(obj: dict, comment: str) -> str:
    return "".join(f"// {line}\n" for line in comment.splitlines()) + json.dumps(obj, indent=2) + "\n"


def init(swarm: str, agents: int, out: Path, routers: list[str], days: int = 365, force: bool = False,
         models: Path | None = None, owner: tuple[int, int] | None = None, ros_domain: int = 0) -> dict:
    """Returns {file: purpose} after writing every credential of the swarm into `out`: with `models`, also a copy of
    those codec bundles signed by the swarm's key (out/models, what a secured codec server serves); with `owner`
    (uid, gid), every file is chowned to it (the containers' user, 10001, reads them)."""
    check_name(swarm)
    if agents < 2:
        raise ValueError(f"--agents must be at least 2, got {agents}")
    if out.exists() and any(out.iterdir()) and not force:
        raise FileExistsError(f"{out} is not empty (pass --force to replace its credentials)")
    hosts = sorted({_host(r) for r in routers} | {"localhost", "127.0.0.1", "router"})
    port = routers[0].rsplit(":", 1)[1]
    ca_key, ca_cert = make_ca(swarm, days)
    ca_pem = _pem_cert(ca_cert)
    _write(out / "ca.pem", ca_pem, secret=False)
    _write(out / "ca.key", _pem_key(ca_key), secret=True)
    router_key, router_cert = issue(ca_key, ca_cert, "router", days, server_names=hosts)
    if not 0 <= int(ros_domain) <= MAX_ROS_DOMAIN:
        raise ValueError(f"--ros-domain must be 0..{MAX_ROS_DOMAIN}, got {ros_domain}")
    router = router_config(swarm, agents, ca_pem, _pem_key(router_key), _pem_cert(router_cert), [f"tls/0.0.0.0:{port}"],
                           int(ros_domain))
    _write(out / "router.json5", _json5(router, f"dmpc {swarm}: the router (dmpc router --config router.json5).\n"
                                               f"Certificate for {', '.join(hosts)}. Generated by dmpc secure init."),
           secret=True)
    users = []
    written = {"ca.pem": "CA certificate", "ca.key": "CA key (keep offline)", "router.json5": "router config",
               "users.txt": "router's user:password dictionary"}
    for name in service_names(agents):
        password = secrets.token_urlsafe(24)
        users.append(f"{name}:{password}")
        key, cert = issue(ca_key, ca_cert, name, days)
        config = client_config(ca_pem, _pem_key(key), _pem_cert(cert), name, password, routers)
        _write(out / "clients" / f"{name}.json5",
               _json5(config, f"dmpc {swarm}: {name}'s Zenoh client config (--zenoh-config / DMPC_ZENOH_CONFIG).\n"
                              "Holds its private key and password: keep it on that service's host only."), secret=True)
        written[f"clients/{name}.json5"] = f"{name}'s client config"
    _write(out / "users.txt", "\n".join(users) + "\n", secret=True)
    signing = Ed25519PrivateKey.generate()
    _write(out / "codec-signing.key", _pem_key(signing), secret=True)
    _write(out / "codec-signing.pub", signing.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo), secret=False)
    written.update({"codec-signing.key": "signs codec bundles (trainer)", "codec-signing.pub": "verifies them (agents)"})
    _write(out / "swarm.json", json.dumps({"swarm": swarm, "agents": agents, "routers": routers, "ros_domain": int(ros_domain),
                                           "services": service_names(agents)}, indent=2) + "\n", secret=False)
    written["swarm.json"] = "what these credentials are for (dmpc swarm --secure reads it)"
    if models is not None:
        import shutil

        from schemas.codec import sign_bundles

        for manifest in sorted(Path(models).glob("*/manifest.json")):
            shutil.copytree(manifest.parent, out / "models" / manifest.parent.name, dirs_exist_ok=True)
        signed = sign_bundles(out / "models", _pem_key(signing))
        written["models/"] = f"the codecs {', '.join(signed)}, signed by the swarm (the codec server serves them)"
    if owner is not None:  # the containers' user reads its secrets; the owner's group (the operator) may too
        for path in [out, *out.rglob("*")]:
            os.chown(path, *owner)
            if path.is_dir():
                os.chmod(path, 0o750)
            elif path.stat().st_mode & 0o077 == 0:
                os.chmod(path, 0o440)
    return written


def parser() -> argparse.ArgumentParser:
    """Returns the parser of `dmpc secure`."""
    p = argparse.ArgumentParser(allow_abbrev=False, prog="dmpc secure", description="credentials of a secured swarm")
    sub = p.add_subparsers(dest="command", required=True)
    i = sub.add_parser("init", allow_abbrev=False,
                       help="write a CA, certificates, passwords, Zenoh configs and the codec signing key")
    i.add_argument("--swarm", required=True, help="swarm name (keys dmpc/<swarm>/...)")
    i.add_argument("--agents", type=int, required=True, help="number of agents N (identities agent-0..N-1)")
    i.add_argument("--out", type=Path, required=True, help="folder to write (must be empty unless --force)")
    i.add_argument("--router", action="append", default=None,
                   help=f"router endpoint the clients connect to, repeatable (default {DEFAULT_ROUTER}); its host goes "
                        "into the router certificate")
    i.add_argument("--days", type=int, default=365, help="validity of every certificate")
    i.add_argument("--ros-domain", type=int, default=0,
                   help="ROS_DOMAIN_ID the ROS 2 identities may use (bridge, ros2 plant, ros2-client): 0..232")
    i.add_argument("--force", action="store_true", help="replace the credentials in a non-empty --out")
    i.add_argument("--no-models", action="store_true", help="do not copy and sign the shipped codec bundles into --out/models")
    i.add_argument("--owner", default=None, metavar="UID:GID",
                   help="chown every file (root only), e.g. 10001:10001, the user of the dmpc containers")
    g = sub.add_parser("sign-codecs", allow_abbrev=False, help="sign every codec bundle in a models folder (writes manifest.sig)")
    g.add_argument("--key", type=Path, required=True, help="codec-signing.key of `dmpc secure init`")
    g.add_argument("--models", type=Path, default=None, help="folder of bundles (default: the shipped models/)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Returns 0 after `dmpc secure init` wrote the credentials; 2 with one line for bad input."""
    args = parser().parse_args(argv)
    try:
        if args.command == "sign-codecs":
            from dmpc.onnx_codec import default_models_dir
            from schemas.codec import sign_bundles

            models = args.models or default_models_dir()
            for name in sign_bundles(models, args.key.read_bytes()):
                print(f"{models / name / 'manifest.sig'}  signed")
            return 0
        from dmpc.onnx_codec import default_models_dir

        owner = tuple(int(x) for x in args.owner.split(":", 1)) if args.owner else None
        if owner is not None and len(owner) != 2:
            raise ValueError(f"--owner must be UID:GID, got {args.owner!r}")
        written = init(args.swarm, args.agents, args.out, args.router or [DEFAULT_ROUTER], args.days, args.force,
                       models=None if args.no_models else default_models_dir(), owner=owner, ros_domain=args.ros_domain)
    except (ValueError, FileExistsError, OSError) as err:  # BundleError is a ValueError
        print(f"dmpc secure: {err}", file=sys.stderr)
        return 2
    for name, purpose in written.items():
        print(f"{args.out / name}  {purpose}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
