"""Key expressions of one swarm, all under `dmpc/<swarm>/` (DESIGN section 6).

    python -c "from schemas import keys; print(keys.plan_key('demo', 2))"

state                 simulator -> all        poses at the start of a time step
plan/<agent>          agent -> agents         candidate u~_i of one iteration (encoded)
input/<agent>         agent -> simulator      applied input u_i(t|t)
stats/<agent>         agent -> metrics        per-step statistics (`simulator` publishes there too)
codec/<name>[@<v>]    queryable               codec bundles: the latest version, or version v
codec-version/<name>  codec server -> all     a new version was stored (also a queryable: the latest)
codec-upload/<name>   trainer -> codec server a new version's bundle, checked before it is stored
sample/<agent>        agent -> trainer        raw plans, a sample of them, for the live codec trainer
train                 anyone -> trainer       train now (TrainRequest)
run                   simulator -> all        start / stop and the scenario (also a queryable)
alive/<role>/<id>     liveliness tokens       presence
"""

from __future__ import annotations

import re

PREFIX = "dmpc"
ROLES = ("agent", "simulator", "metrics", "codec-server", "codec-trainer", "launcher")
_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def check_name(name: str, what: str = "swarm") -> str:
    """Returns name if it is a safe single key segment (letters, digits, _ and -); raises ValueError."""
    if not _NAME.match(name):
        raise ValueError(f"{what} name must match [A-Za-z0-9_-]{{1,64}}, got {name!r}")
    return name


def _segment(value: int | str) -> str:
    return value if value == "*" else check_name(str(value), "key segment")


def swarm_prefix(swarm: str) -> str:
    return f"{PREFIX}/{check_name(swarm)}"


def state_key(swarm: str) -> str:
    return f"{swarm_prefix(swarm)}/state"


def plan_key(swarm: str, agent: int | str = "*") -> str:
    return f"{swarm_prefix(swarm)}/plan/{_segment(agent)}"


def input_key(swarm: str, agent: int | str = "*") -> str:
    return f"{swarm_prefix(swarm)}/input/{_segment(agent)}"


def stats_key(swarm: str, agent: int | str = "*") -> str:
    return f"{swarm_prefix(swarm)}/stats/{_segment(agent)}"


def codec_key(swarm: str, name: str = "*", version: int | None = None) -> str:
    """Returns codec/<name> (the latest version) or codec/<name>@<version>."""
    return f"{swarm_prefix(swarm)}/codec/{_segment(name)}" + ("" if version is None else f"@{int(version)}")


def codec_ref(ref: str) -> tuple[str, int | None]:
    """Returns (name, version or None) of a codec reference `name` or `name@version`; raises ValueError."""
    name, at, version = str(ref).partition("@")
    check_name(name, "codec")
    if not at:
        return name, None
    if not version.isdigit() or not 1 <= int(version) < 10**9:
        raise ValueError(f"codec version must be a positive integer: {ref!r}")
    return name, int(version)


def codec_version_key(swarm: str, name: str = "*") -> str:
    return f"{swarm_prefix(swarm)}/codec-version/{_segment(name)}"


def codec_upload_key(swarm: str, name: str = "*") -> str:
    return f"{swarm_prefix(swarm)}/codec-upload/{_segment(name)}"


def sample_key(swarm: str, agent: int | str = "*") -> str:
    return f"{swarm_prefix(swarm)}/sample/{_segment(agent)}"


def train_key(swarm: str) -> str:
    return f"{swarm_prefix(swarm)}/train"


def run_key(swarm: str) -> str:
    return f"{swarm_prefix(swarm)}/run"


def alive_key(swarm: str, role: str = "*", ident: int | str = "*") -> str:
    if role != "*" and role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    return f"{swarm_prefix(swarm)}/alive/{role}/{_segment(ident)}"


def last_segment(key: str) -> str:
    """Returns the last segment of a key expression (the agent id of plan/<agent>, ...)."""
    return str(key).rsplit("/", 1)[-1]


def agent_of(key: str) -> int | None:
    """Returns the integer agent id that ends a key such as plan/<agent>, or None if it is not one."""
    seg = last_segment(key)
    return int(seg) if seg.isdigit() and len(seg) <= 6 else None


def alive_of(key: str) -> tuple[str, str] | None:
    """Returns (role, id) of a liveliness key alive/<role>/<id>, or None."""
    parts = str(key).split("/")
    if len(parts) >= 3 and parts[-3] == "alive":
        return parts[-2], parts[-1]
    return None
