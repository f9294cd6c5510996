"""docs/ARCHITECTURE.md: its generated part is what schemas/architecture.py makes of the keys and the policy now.

    python -m pytest -q tests/test_architecture.py
"""

import copy
import re
from pathlib import Path

from schemas import architecture, policy

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "ARCHITECTURE.md"


def _acl() -> dict:
    return policy.access_control(architecture.SWARM, architecture.AGENTS)


def _with_rule(acl: dict, identity: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict:
    acl = copy.deepcopy(acl)
    acl["rules"].append({"id": "extra", "messages": messages, "flows": [flow], "permission": "allow",
                         "key_exprs": key_exprs})
    next(p for p in acl["policies"] if p["subjects"] == [identity])["rules"].append("extra")
    return acl


def test_the_generated_part_is_what_the_code_gives_now():
    assert architecture.differences(PAGE.read_text()) == [], "run python -m schemas.architecture --write"
    assert architecture.main(["--check"]) == 0


def test_an_extra_policy_rule_changes_the_generated_part():
    state = "dmpc/swarm/state"
    acl = _with_rule(_acl(), "metrics", ["put"], "ingress", [state])
    part = architecture.generated(acl)
    assert architecture.differences(PAGE.read_text(), part)
    assert "| `metrics` | `dmpc/<swarm>/state` |" in part
    assert "| `dmpc/<swarm>/state` | State | `simulator`, `metrics` |" in part


def test_a_rule_of_no_helper_is_listed_as_it_is():
    acl = _with_rule(_acl(), "monitor", ["query"], "egress", ["dmpc/swarm/run"])
    assert "- `monitor`: allow query (egress) on `dmpc/<swarm>/run`" in architecture.generated(acl)


def test_one_agent_with_more_rights_gets_its_own_row():
    acl = _with_rule(_acl(), "agent-1", ["put"], "ingress", ["dmpc/swarm/state"])
    part = architecture.generated(acl)
    assert "| `agent-<i>` |" not in part and "| `agent-0` |" in part and "| `agent-1` |" in part


def test_an_edited_generated_part_fails_the_check():
    text = PAGE.read_text()
    edited = text.replace("| `monitor` | - |", "| `monitor` | `dmpc/<swarm>/state` |", 1)
    assert edited != text
    assert architecture.differences(edited)
    assert architecture.differences(text.replace(architecture.BEGIN, "")) != []  # no markers: a difference too


def test_write_replaces_only_the_generated_part():
    text = PAGE.read_text()
    stale = architecture.replace(text, architecture.BEGIN + "\nold\n" + architecture.END + "\n")
    assert architecture.differences(stale)
    assert architecture.replace(stale, architecture.generated()) == text


def test_every_key_function_and_identity_is_on_the_page():
    part = architecture.generated()
    for row, _ in architecture.key_rows():
        assert f"| `{row}` |" in part
    for name in policy.service_names(1)[1:]:
        assert f"| `{name}` |" in part
    assert "| `agent-<i>` |" in part
    # the only keys outside schemas/keys.py are the ROS 2 identities' (bridge, ros2 plant, ros2-client), which
    # schemas/ros2.py makes
    ros = [*policy.ros2_keys(architecture.SWARM), *sum(policy.ros2_plant_keys(0), []), "0/**", "@ros2_lv/0/**"]
    assert "no function of schemas/keys.py makes: " + ", ".join(f"`{e}`" for e in sorted(ros)) + "\n" in part


def test_key_expressions_intersect_as_zenoh_says():
    meets = architecture.intersects
    assert meets("a/<i>/c", "a/*/c") and meets("a/b", "a/**") and meets("a/**", "a") and meets("a/<x>", "a/q")
    assert not meets("a/b", "a/c") and not meets("a/*", "a/b/c") and not meets("a/b", "a")


BACKTICKED = re.compile(r"`([^`\n]+)`")


def _paths(text: str) -> list[str]:
    """Returns the backticked words of a page that name a file or folder of the repository."""
    out = []
    for word in BACKTICKED.findall(text):
        if any(c in word for c in " <*@") or not ("/" in word or word.endswith((".py", ".md", ".yaml", ".json"))):
            continue  # a command, a key expression or a name
        out.append(word)
    return out


def test_every_path_on_the_page_exists():
    paths = _paths(PAGE.read_text())
    assert "services/common/node.py" in paths and "dmpc/" in paths
    missing = [p for p in paths if not (ROOT / p).exists()]
    assert not missing, f"docs/ARCHITECTURE.md names paths that do not exist: {missing}"


def test_the_path_check_sees_a_wrong_path():
    assert _paths("see `dmpc/nowhere.py`, `dmpc/<swarm>/plan/<i>` and `dmpc swarm`") == ["dmpc/nowhere.py"]
