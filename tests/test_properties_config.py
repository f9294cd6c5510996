"""Property-based tests (hypothesis) of the readers of files: Zenoh configs, service settings, fleet files, the Pi's
env file, run records read back.

    .venv/bin/python -m pytest tests/test_properties.py tests/test_properties_config.py

The same contract and budget as tests/test_properties.py (its docstring has the longer run): each reader returns
a valid value or raises the error its command reports in one line (SettingsError, FleetError, ConfigError), or
for run records skips what is not a whole record; never another exception type, never a crash.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import math
import os
import sys
import tempfile
from pathlib import Path
from unittest import mock

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from commands.fleet import Fleet, FleetError
from schemas import messages as m
from schemas import wire
from services.agent.config import AgentConfig
from services.codec_server.config import CodecServerConfig
from services.codec_trainer.config import CodecTrainerConfig
from services.common.settings import SettingsError, load_zenoh_config, parse_settings, zenoh_config
from services.metrics.config import MetricsConfig
from services.metrics.record import RunRecord
from services.simulator.config import SimulatorConfig
from tests.test_properties import FILES, MESSAGES, PROPERTY, ROOT, deep, json_values, mutated, names, rows, text
from tools.reproduce.main import read_records

if "dmpc_config" not in sys.modules:  # the Pi's checker is a standalone script (tests/test_pi_image.py loads it too)
    _spec = importlib.util.spec_from_file_location("dmpc_config", ROOT / "deploy" / "pi" / "image" / "dmpc_config.py")
    sys.modules["dmpc_config"] = importlib.util.module_from_spec(_spec)  # dataclasses look their module up there
    _spec.loader.exec_module(sys.modules["dmpc_config"])
pi = sys.modules["dmpc_config"]


def _in_file(content: bytes, name: str, check) -> None:
    """Returns nothing after `check(path)` on `content` written to a fresh folder's file `name`."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp, name)
        path.write_bytes(content)
        check(path)


def _valid_or(error: type[Exception], read, *args):
    """Returns what `read(*args)` returns, or None when it raises `error` (anything else fails the test)."""
    try:
        return read(*args)
    except error:
        return None


# --- Zenoh config files and service settings -----------------------------------------------------------------
ROUTER = (ROOT / "deploy" / "zenoh" / "router.json5").read_bytes()
ZENOH_KEYS = ["mode", "connect", "listen", "scouting", "transport", "adminspace", "metadata", "id", "timestamping"]
zenoh_files = st.one_of(
    mutated(ROUTER), st.binary(max_size=200), (text | deep.map(lambda d: "{metadata: " + d + "}")).map(str.encode),
    st.dictionaries(st.sampled_from(ZENOH_KEYS) | text, json_values, max_size=4).map(lambda d: json.dumps(d).encode()),
    json_values.map(lambda f: json.dumps({"transport": {"auth": {"usrpwd": {"dictionary_file": f}}}}).encode()))


@FILES
@given(content=zenoh_files)
def test_a_zenoh_config_file_loads_or_raises_settings_error(content):
    _in_file(content, "zenoh.json5", lambda path: _valid_or(SettingsError, load_zenoh_config, path))


def test_a_zenoh_config_nested_20000_deep_raises_settings_error_instead_of_crashing(tmp_path):
    # Found by the property above at 2000 examples: Zenoh's parser overflowed the stack (pytest died of SIGSEGV).
    (tmp_path / "zenoh.json5").write_text("{metadata: " + "[" * 20_000 + "0" + "]" * 20_000 + "}")
    with pytest.raises(SettingsError, match="nested"):
        load_zenoh_config(tmp_path / "zenoh.json5")


SERVICES = [AgentConfig, SimulatorConfig, MetricsConfig, CodecServerConfig, CodecTrainerConfig]
setting_values = st.one_of(text, st.integers().map(str), st.floats().map(str), st.sampled_from(
    ["", "0", "2", "4", "-1", "true", "false", "nan", "inf", "1e400", "0" * 5000, "tcp/127.0.0.1:7447", "foo,bar",
     "shred@2", "a/b", "client", "peer", "router", "realtime", "debug", "/nonexistent/zenoh.json5", "deploy"]))


@PROPERTY
@given(model=st.sampled_from(SERVICES), data=st.data())
def test_random_flags_and_environment_give_settings_or_settings_error(model, data):
    fields = sorted(model.model_fields)
    flag = st.sampled_from(fields) | st.from_regex(r"[a-z_]{1,12}", fullmatch=True).filter(lambda f: f != "help")
    flags = data.draw(st.lists(st.tuples(flag, st.none() | setting_values), max_size=6))
    argv = [f"--{name.replace('_', '-')}" + ("" if value is None else f"={value}") for name, value in flags]
    argv += data.draw(st.lists(text.filter(lambda t: not t.startswith("-")), max_size=2))
    env = data.draw(st.dictionaries(st.sampled_from(fields).map(lambda f: "DMPC_" + f.upper()), setting_values, max_size=6))
    with mock.patch.dict(os.environ, env):
        settings = _valid_or(SettingsError, parse_settings, model, argv, "dmpc test")
    if settings is not None:  # what service_session opens next, inside run_cli
        _valid_or(SettingsError, zenoh_config, settings)


def test_an_endpoint_zenoh_cannot_parse_raises_settings_error():
    # Found by the property above at 2000 examples (`--connect 0`): Zenoh's ZError escaped run_cli as a traceback.
    settings = parse_settings(AgentConfig, ["--agents", "2", "--agent-id", "0", "--connect", "foo"], "dmpc agent")
    with pytest.raises(SettingsError, match="--connect"):
        zenoh_config(settings)


# --- fleet files -----------------------------------------------------------------------------------------------
def _toml(value) -> str:
    """Returns a TOML inline value (tomllib reads only; strings are JSON's, which TOML's basic strings accept)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, list):
        return "[" + ", ".join(map(_toml, value)) + "]"
    return "{" + ", ".join(f"{json.dumps(k, ensure_ascii=False)} = {_toml(v)}" for k, v in value.items()) + "}"


def _toml_file(table: dict) -> bytes:
    return "".join(f"{json.dumps(k)} = {_toml(v)}\n" for k, v in table.items()).encode()


toml_values = st.recursive(st.booleans() | st.integers(-2**63, 2**63 - 1) | st.floats() | text,  # TOML has no null
                           lambda inner: st.lists(inner, max_size=4) | st.dictionaries(text, inner, max_size=4),
                           max_leaves=10)
agent_tables = st.lists(st.fixed_dictionaries({"host": st.just("ssh://pi@robot0") | toml_values},
                                              optional={"metrics_port": st.integers(0, 2**63 - 1) | toml_values
                                                        | st.sampled_from([math.inf, math.nan, 1e300])}), max_size=4)
fleets = st.fixed_dictionaries({}, optional={
    "swarm": names | toml_values, "router": st.just("tls/192.168.1.10:7447") | toml_values, "image": toml_values,
    "codec": names | toml_values, "secrets": st.just("s") | toml_values, "agent": agent_tables | toml_values,
    "environment": st.dictionaries(text, toml_values, max_size=3) | toml_values})
fleet_files = st.one_of(fleets.map(_toml_file), fleets.map(_toml_file).flatmap(mutated), st.binary(max_size=200),
                        deep.map(lambda d: ("x = " + d).encode()))
swarm_jsons = st.one_of(st.builds(lambda s, n: json.dumps({"swarm": s, "agents": n}), names, json_values),
                        json_values.map(json.dumps), deep).map(str.encode) | st.binary(max_size=64)


@FILES
@given(content=fleet_files, swarm_json=swarm_jsons)
def test_a_fleet_file_loads_or_raises_fleet_error(content, swarm_json):
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "s").mkdir()
        (Path(tmp) / "s" / "swarm.json").write_bytes(swarm_json)
        (Path(tmp) / "fleet.toml").write_bytes(content)
        _valid_or(FleetError, Fleet.load, Path(tmp) / "fleet.toml")


FLEET = 'swarm = "lab"\nrouter = "tls/192.168.1.10:7447"\nimage = "dmpc"\n'


@pytest.mark.parametrize("content, swarm_json", ids=["port-inf", "environment-list", "not-utf8", "nested", "swarm-json-list",
                                                     "swarm-json-agents-str"], argvalues=[
    # Found by the property above at 2000 examples, one after the other as each was fixed: each raised another
    # exception type than FleetError.
    (FLEET + 'agent = [{host = "a", metrics_port = inf}, {host = "b"}]\n', None),  # OverflowError
    (FLEET + 'environment = [1]\nagent = [{host = "a"}, {host = "b"}]\n', None),  # AttributeError
    ('swarm = "\xff"\n', None),  # not UTF-8: UnicodeDecodeError
    ("x = " + "[" * 3000 + "]" * 3000 + "\n", None),  # RecursionError
    (FLEET + 'secrets = "s"\nagent = [{host = "a"}, {host = "b"}]\n', "[1]"),  # TypeError
    (FLEET + 'secrets = "s"\nagent = [{host = "a"}, {host = "b"}]\n', '{"swarm": "lab", "agents": "4"}'),  # TypeError
])
def test_a_bad_fleet_file_raises_fleet_error(tmp_path, content, swarm_json):
    (tmp_path / "fleet.toml").write_bytes(content.encode("latin-1") if "\xff" in content else content.encode())
    if swarm_json is not None:
        (tmp_path / "s").mkdir()
        (tmp_path / "s" / "swarm.json").write_text(swarm_json)
    with pytest.raises(FleetError):
        Fleet.load(tmp_path / "fleet.toml")


# --- the Pi's env file -----------------------------------------------------------------------------------------
pi_values = st.one_of(text.map(lambda t: "".join(t.splitlines())), st.integers(-5, 100).map(str), st.sampled_from(
    ["0" * 5000, "tls/192.168.1.10:7447", "tcp/h:7447", "lab", "shred@1", "DE", "'quoted'", '"', "1e400", "nan", "0.5"]))
env_lines = st.tuples(st.sampled_from(pi.REQUIRED + pi.OPTIONAL) | st.from_regex(r"[A-Z_]{1,10}", fullmatch=True),
                      pi_values).map("=".join) | text
credentials = st.builds(lambda tls, user: json.dumps({"transport": {"link": {"tls": tls}, "auth": {"usrpwd": {"user": user}}}}),
                        json_values, st.just("agent-0") | text) | json_values.map(json.dumps) | deep | text


@FILES
@given(lines=st.lists(env_lines, max_size=14), zenoh_json=st.none() | credentials, key=st.none() | st.binary(max_size=64),
       ssh_keys=st.none() | text)
def test_the_pis_env_file_is_accepted_or_raises_config_error(lines, zenoh_json, key, ssh_keys):
    with tempfile.TemporaryDirectory() as tmp:
        boot = Path(tmp)
        for name, content in (("zenoh.json5", zenoh_json), (pi.CODEC_KEY_FILE, key), (pi.KEYS_FILE, ssh_keys)):
            if content is not None:
                (boot / name).write_bytes(content if isinstance(content, bytes) else content.encode())
        config = _valid_or(pi.ConfigError, lambda: pi.check(pi.parse_env("\n".join(lines)), boot))
        assert config is None or isinstance(config, pi.RobotConfig)


GOOD = "DMPC_AGENT_ID=0\nDMPC_AGENTS=4\nDMPC_SWARM=lab\nDMPC_ROUTER=tls/192.168.1.10:7447\n"


@pytest.mark.parametrize("env, zenoh_json", ids=["5000-zeros", "tls-list", "nested"], argvalues=[
    # Found by the property above at 2000 examples: ValueError (int of over 4300 digits), AttributeError; the
    # RecursionError of the third while writing it.
    (GOOD.replace("DMPC_AGENTS=4", "DMPC_AGENTS=" + "0" * 5000), None),
    (GOOD, '{"transport": {"link": {"tls": [1]}, "auth": {"usrpwd": {"user": "agent-0"}}}}'),
    (GOOD, "[" * 100_000),
])
def test_a_bad_pi_env_file_raises_config_error(tmp_path, env, zenoh_json):
    if zenoh_json is not None:
        (tmp_path / "zenoh.json5").write_text(zenoh_json)
    with pytest.raises(pi.ConfigError):
        pi.check(pi.parse_env(env), tmp_path)


def test_a_number_with_thousands_of_leading_zeros_is_read_as_its_value(tmp_path):
    # Found by the property above once the 5000 zeros were refused: "000...04" passed the range check, then int() raised.
    insecure = GOOD.replace("tls/", "tcp/").replace("DMPC_AGENTS=4", "DMPC_AGENTS=" + "0" * 5000 + "4")
    assert pi.check(pi.parse_env(insecure), tmp_path).agents == 4


# --- run records read back ---------------------------------------------------------------------------------------
record_lines = st.one_of(st.dictionaries(text, json_values, max_size=4), json_values).map(json.dumps) | deep | text


@FILES
@given(content=st.lists(record_lines, max_size=8).map(lambda lines: "\n".join(lines).encode()) | st.binary(max_size=200))
def test_read_records_of_any_file_returns_only_objects(content):
    def check(path: Path) -> None:
        assert all(isinstance(record, dict) for record in read_records(path))

    _in_file(content, "runs.jsonl", check)


@pytest.mark.parametrize("content", [b"1\n[2]\n\"x\"\n", b"[" * 100_000, b"\xff\n"], ids=["not-objects", "nested", "not-utf8"])
def test_read_records_skips_lines_that_are_not_json_objects(tmp_path, content):
    # Found by the property above at 50 examples: non-object lines were returned (callers then fail on .get),
    # RecursionError, UnicodeDecodeError.
    (tmp_path / "runs.jsonl").write_bytes(content + b'\n{"a": 1}\n')
    assert read_records(tmp_path / "runs.jsonl") == [{"a": 1}]


@FILES
@given(records=st.lists(st.dictionaries(text, json_values, max_size=4), min_size=1, max_size=8), data=st.data())
def test_a_record_file_cut_at_any_byte_still_reads_every_complete_line(records, data):
    body = "".join(json.dumps(r) + "\n" for r in records).encode()
    cut = data.draw(st.integers(0, len(body)))

    def check(path: Path) -> None:
        whole = body[:cut].count(b"\n")
        got = read_records(path)
        assert got == records[:whole] or (got == records[:whole + 1] and body[cut:cut + 1] == b"\n")

    _in_file(body[:cut], "runs.jsonl", check)


def _of_n(n: int):
    """Returns a strategy of step records and statistics, most of them of a run of n robots."""
    steps = st.builds(lambda s, poses, inputs, values, missing: s.model_copy(update={
        "poses": poses, "inputs": inputs, "values": values[:, 0], "missing": missing}), MESSAGES[m.StepRecord],
        rows(n, 3), rows(n, 2), rows(n, 1), st.lists(st.integers(0, n - 1), max_size=n))
    return st.one_of(steps, MESSAGES[m.AgentStats].map(lambda s: s.model_copy(update={"agent": s.agent % (n + 1)})),
                     MESSAGES[m.StepRecord])


@pytest.mark.filterwarnings("ignore:.*encountered in:RuntimeWarning")  # poses near 1e308: infinite or NaN errors
@FILES
@given(start=MESSAGES[m.RunControl], data=st.data())
def test_a_run_record_fed_the_valid_messages_that_fit_its_run_reads_back_whole(start, data):
    n = len(start.scenario.initial)
    stream = data.draw(st.lists(_of_n(n), max_size=12))
    stop = data.draw(st.none() | MESSAGES[m.RunControl])
    with tempfile.TemporaryDirectory() as tmp:
        record = RunRecord(Path(tmp), start)
        for msg in (msg for msg in stream if record.fits(msg)):  # what the metrics service lets through
            if isinstance(msg, m.StepRecord):
                record.step(msg.model_copy(update={"run_id": start.run_id}))
            else:
                record.agent_stats(msg)
        summary = record.finish(stop if stop is None or record.fits(stop) else None)
        lines = read_records(Path(tmp) / "record.jsonl")
        assert lines[0]["type"] == "start" and lines[-1]["type"] == "summary"
        assert json.loads((Path(tmp) / "summary.json").read_text()).keys() == summary.keys()
    assert np.isfinite(summary["info_received"])


def test_the_metrics_service_counts_valid_messages_of_another_formation_invalid(session, tmp_path):
    # Found by the property above, fed every message: a step record of 1 robot in a run of 2 (IndexError), statistics of agent 5
    # (IndexError in the summary), a stop message with 3 final poses (ValueError) and a count of 2**63
    # (OverflowError in the summary) stopped the metrics service.
    from prometheus_client import REGISTRY

    from services.metrics.main import MetricsNode
    from tests.test_metrics import _run, _step

    node = MetricsNode(MetricsConfig(swarm="fits", out=tmp_path, flat=True, metrics_port=0), session,
                       logging.getLogger("test"))
    stats = dict(value_function=1.0, expected=1, in_time=1, late=0, stale=0, invalid=0, sent=1, republished=0,
                 iteration_s=0.0, solve_s=0.0, encode_s=0.0, decode_s=0.0, plan_bytes=40, sent_s=0.0)
    node.receive(_run("r-0", "start"))
    node.receive(_step("r-0", 0).model_copy(update={"poses": np.zeros((1, 3))}))
    node.receive(m.AgentStats(agent=5, t=0, **stats))
    with pytest.raises(ValueError):
        m.AgentStats(agent=1, t=0, **{**stats, "sent": 2**63})
    node.receive(_step("r-0", 0))
    node.receive(_run("r-0", "stop").model_copy(update={"final_poses": np.zeros((3, 3))}))
    node.receive(_run("r-0", "stop"))
    node.close_all()
    labels = {"swarm": "fits", "codec": "none", "codec_version": "1"}
    assert REGISTRY.get_sample_value("dmpc_swarm_invalid_messages_total", {**labels, "key": "stats"}) == 2
    assert REGISTRY.get_sample_value("dmpc_swarm_invalid_messages_total", {**labels, "key": "run"}) == 1
    # Steps 1 and 2 of the 3 the stop message counts never came: marked lost (issue 28), each with its cause.
    assert [r["type"] for r in read_records(tmp_path / "record.jsonl")] == ["start", "step", "lost", "lost", "summary"]


def test_a_scenario_of_two_formation_sizes_raises_wire_error():
    # The failure the property above found for a stop message's final poses, from the start message itself: 2 initial
    # poses and 3 formation offsets broke the run's summary (and would give the agents offsets of another formation).
    data = wire.encode(m.ScenarioModel(initial=np.zeros((2, 3)), goal=np.zeros(3), formation=np.zeros((2, 2))))
    items = msgpack.unpackb(data, raw=False)
    items[-1] = wire._default(np.zeros((3, 2)))
    with pytest.raises(wire.WireError, match="formation"):
        wire.decode(msgpack.packb(items), m.ScenarioModel)
