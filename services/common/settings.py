"""Typed service settings from CLI flags and DMPC_* environment variables, and the Zenoh session they open.

    dmpc agent --help        # every service's flags are generated from its settings class

One pydantic-settings class per service (`services/<name>/config.py`) derives from
`ConnectionSettings`. Flags are the field names in kebab case (`agent_id` -> `--agent-id`),
environment variables the upper-case names with prefix DMPC_ (`DMPC_AGENT_ID`); a flag beats the
environment, which beats the default. Lists (`--connect`, `DMPC_CONNECT`) are comma-separated.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import types
import typing
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Literal, TypeVar

import zenoh
from pydantic import Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from schemas.keys import check_name
from services.common.environment import configure_core

S = TypeVar("S", bound="ConnectionSettings")
Endpoints = Annotated[list[str], NoDecode]
# Zenoh's JSON5 parser recurses per bracket and overflows the stack (a segfault, not an error) at about 20 000
# nested brackets; a Zenoh config nests 6 deep.
MAX_CONFIG_DEPTH = 100


class SettingsError(Exception):
    """Invalid configuration: reported as one line, exit code 2."""


class ConnectionSettings(BaseSettings):
    """Zenoh connection, swarm name, Prometheus port and logging: shared by every service."""

    model_config = SettingsConfigDict(env_prefix="DMPC_", extra="forbid", frozen=True)

    swarm: str = Field("default", description="swarm name: keys live under dmpc/<swarm>/")
    zenoh_config: Path | None = Field(None, description="Zenoh config file (JSON5): any Zenoh option, e.g. the TLS "
                                      "credentials of `dmpc secure init`; the flags below override its values")
    mode: Literal["client", "peer", "router"] = Field("client", description="Zenoh session mode")
    connect: Endpoints = Field(default_factory=list, description="Zenoh endpoints to connect to, comma-separated")
    listen: Endpoints = Field(default_factory=list, description="Zenoh endpoints to listen on, comma-separated")
    no_multicast_scouting: bool = Field(False, description="disable Zenoh multicast scouting")
    metrics_port: int = Field(9100, ge=0, le=65535, description="Prometheus HTTP port (0: none)")
    metrics_host: str = Field("0.0.0.0", description="address the Prometheus endpoint binds to")
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="log level")

    @field_validator("connect", "listen", mode="before")
    @classmethod
    def _split(cls, value):
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value

    @field_validator("swarm")
    @classmethod
    def _swarm_name(cls, value: str) -> str:
        return check_name(value)

    @field_validator("zenoh_config", mode="before")
    @classmethod
    def _no_file(cls, value):
        return None if value == "" else value  # DMPC_ZENOH_CONFIG="" (the insecure override): no file


def client_config(endpoint: str) -> zenoh.Config:
    """Returns a Zenoh client configuration that connects to one endpoint, multicast scouting off."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def load_zenoh_config(path: Path) -> zenoh.Config:
    """Returns the Zenoh configuration of a JSON5 file; raises SettingsError with one line for a bad file.

    A relative `transport/auth/usrpwd/dictionary_file` is taken relative to the file's folder (the router
    config of `dmpc secure init` names users.txt beside it)."""
    try:
        depth = _depth(Path(path).read_bytes())
    except (OSError, ValueError):  # unreadable: Zenoh names the reason below
        depth = 0
    if depth > MAX_CONFIG_DEPTH:
        raise SettingsError(f"Zenoh config {path}: brackets nested {depth} deep (at most {MAX_CONFIG_DEPTH})")
    try:
        conf = zenoh.Config.from_file(str(path))
    except zenoh.ZError as err:
        first = str(err).splitlines()[0][:300]
        raise SettingsError(f"Zenoh config {path}: {first}") from None
    users = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file"))
    if users and not Path(users).is_absolute():
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(Path(path).resolve().parent / users)))
    return conf


def _depth(text: bytes) -> int:
    """Returns the deepest nesting of [ and { in a text (brackets inside strings and comments count too)."""
    depth = deepest = 0
    for byte in text:
        if byte in b"[{":
            depth += 1
            deepest = max(deepest, depth)
        elif byte in b"]}":
            depth -= 1
    return deepest


def zenoh_config(settings: ConnectionSettings) -> zenoh.Config:
    """Returns the Zenoh configuration of these settings: the --zenoh-config file's, with the flags given on top."""
    conf = load_zenoh_config(settings.zenoh_config) if settings.zenoh_config else zenoh.Config()
    if settings.zenoh_config is None or "mode" in settings.model_fields_set:
        conf.insert_json5("mode", json.dumps(settings.mode))
    try:
        if settings.connect:
            conf.insert_json5("connect/endpoints", json.dumps(settings.connect))
        if settings.listen:
            conf.insert_json5("listen/endpoints", json.dumps(settings.listen))
    except zenoh.ZError as err:  # an endpoint Zenoh cannot parse, e.g. --connect 192.168.1.10:7447 without tcp/
        raise SettingsError(f"--connect/--listen: {str(err).splitlines()[0][:300]}") from None
    if settings.no_multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def _flag_type(annotation):
    """Returns (argparse kwargs) for a field annotation."""
    origin = typing.get_origin(annotation)
    if origin is Annotated:
        return _flag_type(typing.get_args(annotation)[0])
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return _flag_type(args[0])
    if origin is Literal:
        choices = typing.get_args(annotation)
        return {"choices": choices, "type": type(choices[0])}
    if annotation is bool:
        return {"action": "store_const", "const": True}
    if origin is list:
        return {"type": str, "metavar": "A,B"}
    if annotation in (int, float, str):
        return {"type": annotation}
    return {"type": str}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line instead of usage + exit inside the parser
        raise SettingsError(f"{self.prog}: {message}")


def parser_for(model: type[BaseSettings], prog: str) -> argparse.ArgumentParser:
    """Returns an argparse parser with one flag per settings field (defaults None: unset)."""
    doc = (model.__doc__ or "").strip().splitlines()
    p = _Parser(allow_abbrev=False, prog=prog, description=doc[0] if doc else None,
                                epilog="Every flag also reads DMPC_<FLAG> from the environment.")
    for name, field in model.model_fields.items():
        default = "required" if field.is_required() else f"default {field.get_default(call_default_factory=True)!r}"
        p.add_argument("--" + name.replace("_", "-"), dest=name, default=None,
                       help=f"{field.description or ''} ({default})", **_flag_type(field.annotation))
    return p


def parse_settings(model: type[S], argv: list[str] | None, prog: str) -> S:
    """Returns validated settings from argv and the environment; raises SettingsError with one line."""
    p = parser_for(model, prog)
    args = p.parse_args(argv)
    given = {k: v for k, v in vars(args).items() if v is not None}
    try:
        return model(**given)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(map(str, first["loc"])) or "settings"
        raise SettingsError(f"{prog}: {where}: {first['msg']}") from None


_versions_reported: set[tuple[str, int | None]] = set()


def log_dropped(log: logging.Logger, what: str, err: Exception) -> None:
    """Returns nothing; logs a dropped message: once per sender version at WARNING when it is of another schema
    version (both versions named), else at DEBUG (hostile or broken traffic must not flood the log)."""
    from schemas.wire import VersionError

    if isinstance(err, VersionError) and (what, err.theirs) not in _versions_reported:
        _versions_reported.add((what, err.theirs))
        log.warning("dropped a %s message: %s (further ones are counted, not logged)", what, err)
    else:
        log.debug("dropped a malformed %s message: %s", what, err)


def setup_logging(settings: ConnectionSettings, name: str) -> logging.Logger:
    """Returns the service logger, configured once on stderr, after logging the settings once."""
    logging.basicConfig(level=settings.log_level.upper(), stream=sys.stderr,
                        format=f"%(asctime)s {name} %(levelname)s %(message)s")
    zenoh.init_log_from_env_or("error")
    log = logging.getLogger(name)
    log.info("settings %s", settings.model_dump_json())
    return log


@contextmanager
def service_session(settings: ConnectionSettings, name: str) -> Iterator[tuple[zenoh.Session, logging.Logger]]:
    """Yields (Zenoh session, logger) of one service process, its Prometheus endpoint served if metrics_port is set."""
    log = setup_logging(settings, name)
    if settings.metrics_port:
        from prometheus_client import start_http_server

        start_http_server(settings.metrics_port, addr=settings.metrics_host)
    if settings.zenoh_config is None:
        log.warning("insecure Zenoh session (no --zenoh-config: plain TCP, no authentication); fine on loopback, "
                    "not on a LAN: see `dmpc secure init`")
    with zenoh.open(zenoh_config(settings)) as session:
        yield session, log


def run_cli(model: type[S], main, argv: list[str] | None, prog: str) -> int:
    """Parses settings and runs main(settings); returns the exit code (2 for bad settings, 130 on Ctrl-C)."""
    configure_core()
    try:
        settings = parse_settings(model, argv, prog)
    except SettingsError as err:
        print(str(err), file=sys.stderr)
        return 2
    try:
        return int(main(settings) or 0)
    except SettingsError as err:  # found only when the service starts, e.g. a bad --zenoh-config file
        print(str(err), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
