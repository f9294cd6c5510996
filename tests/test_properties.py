"""Property-based tests (hypothesis) of the readers of wire input: every message of schemas/, codec bundles and manifests.

    .venv/bin/python -m pytest tests/test_properties.py tests/test_properties_config.py
    DMPC_HYPOTHESIS_EXAMPLES=2000 .venv/bin/python -m pytest tests/test_properties.py tests/test_properties_config.py

Each reader returns a valid value or raises its module's own error (the one its callers count and drop, or report
in one line) on random, truncated, bit-flipped and hostile input: never another exception type, never a crash,
never an allocation a declared length asks for. tests/test_properties_config.py does the same for the files:
Zenoh and service settings, fleet files, the Pi's env file, run records read back. Examples are derandomized (a
run repeats exactly); `DMPC_HYPOTHESIS_EXAMPLES` (default 50) sets the examples per property. Each bug a property
found has a plain regression test with its exact input beside the property.

The longer run, once:

    DMPC_HYPOTHESIS_EXAMPLES=2000 nice -n 10 .venv/bin/python -m pytest -q tests/test_properties.py tests/test_properties_config.py

2000 examples per property, 19 properties (12 here, 7 in tests/test_properties_config.py), 218 s on
Fri Dec 18 15:52 UTC 2026 (2 cores shared with other test runs); the default 50 examples take about 6 s.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import struct
import tempfile
import tracemalloc
from pathlib import Path

import msgpack
import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from dmpc.codec import CodecError
from dmpc.onnx_codec import OnnxCodec, installed
from schemas import codec as bundles
from schemas import messages as m
from schemas import wire
from services.codec_server.store import CodecStore

ROOT = Path(__file__).resolve().parents[1]
SHRED = ROOT / "models" / "shred"
EXAMPLES = int(os.environ.get("DMPC_HYPOTHESIS_EXAMPLES", "50"))
PROPERTY = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None)
FILES = settings(PROPERTY, suppress_health_check=[HealthCheck.too_slow])  # a fresh folder per example


# --- strategies -----------------------------------------------------------------------------------------------
finite = st.floats(allow_nan=False, allow_infinity=False)
seconds = st.floats(min_value=0.0, allow_nan=False, allow_infinity=False)
names = st.from_regex(r"[A-Za-z0-9_.-]{1,64}", fullmatch=True)
keyname = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)
agent = st.integers(0, m.MAX_AGENTS - 1)
step = st.integers(0, m.MAX_STEPS)
count = st.integers(0, 2**63 - 1)
n_agents = st.integers(1, m.MAX_AGENTS)
text = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=40)


def rows(n: int, columns: int):
    return hnp.arrays(np.float64, (n, columns), elements=finite)


scenarios = n_agents.flatmap(lambda n: st.builds(m.ScenarioModel, initial=rows(n, 3), formation=rows(n, 2),
                                                 goal=hnp.arrays(np.float64, 3, elements=finite)))
MESSAGES = {
    m.State: st.builds(m.State, run_id=names, t=step, time_s=seconds, poses=n_agents.flatmap(lambda n: rows(n, 3)),
                       sent_s=finite),
    m.Plan: st.builds(m.Plan, agent=agent, t=step, p=st.integers(0, m.MAX_ITERATIONS - 1), codec=names,
                      payload=st.binary(max_size=m.MAX_PAYLOAD_BYTES), republish=st.booleans(), sent_s=finite),
    m.Input: st.builds(m.Input, agent=agent, t=step, u=hnp.arrays(np.float64, 2, elements=finite),
                       value_function=finite, sent_s=finite),
    m.AgentStats: st.builds(m.AgentStats, agent=agent, t=step, value_function=finite, expected=count, in_time=count,
                            late=count, stale=count, invalid=count, sent=count, republished=count, iteration_s=seconds,
                            solve_s=seconds, encode_s=seconds, decode_s=seconds, plan_bytes=count,
                            invalid_other=count, cpu_s=seconds, codec_version=st.integers(1, 10**9 - 1), sent_s=finite),
    m.StepRecord: n_agents.flatmap(lambda n: st.builds(
        m.StepRecord, run_id=names, t=step, time_s=seconds, poses=rows(n, 3), inputs=rows(n, 2),
        values=hnp.arrays(np.float64, n, elements=finite), missing=st.lists(agent, max_size=n), sent_s=finite)),
    m.ScenarioModel: scenarios,
    m.RunControl: st.builds(m.RunControl, run_id=names, command=st.sampled_from(["start", "stop"]),
                            mode=st.sampled_from(["sync", "realtime"]), scenario=scenarios,
                            horizon=st.integers(1, m.MAX_HORIZON), iterations=st.integers(1, m.MAX_ITERATIONS - 1),
                            steps=st.integers(1, m.MAX_STEPS), codec=names, dt_s=st.floats(1e-9, 1e9),
                            started_s=finite, plant=st.from_regex(r"[a-z]{1,32}", fullmatch=True), steps_done=count,
                            reason=st.text(max_size=200), lost=st.lists(agent, max_size=m.MAX_AGENTS),
                            final_poses=st.none() | n_agents.flatmap(lambda n: rows(n, 3))),
    bundles.CodecVersion: st.builds(bundles.CodecVersion, name=keyname, version=st.integers(1, 10**9 - 1),
                                    sha256=st.from_regex(r"[0-9a-f]{64}", fullmatch=True), published_s=finite),
    bundles.PlanSample: st.builds(bundles.PlanSample, run_id=names, agent=st.integers(0, 63), agents=st.integers(2, 64),
                                  t=st.integers(0, 2**64 - 1), p=st.integers(0, 2**64 - 1),
                                  codec=st.from_regex(r"[A-Za-z0-9_-]{1,64}(@[0-9]{1,9})?", fullmatch=True),
                                  plant=st.from_regex(r"[a-z]{1,32}", fullmatch=True),
                                  plan=st.binary(max_size=128 * 2 * 8), sent_s=finite),
    bundles.TrainRequest: st.builds(bundles.TrainRequest, codec=keyname, from_scratch=st.booleans(), sent_s=finite),
}
models = st.sampled_from(sorted(MESSAGES, key=lambda model: model.__name__))
any_message = models.flatmap(lambda model: MESSAGES[model])


def _array_ext(header: tuple[int, list[int]], body: bytes) -> msgpack.ExtType:
    return msgpack.ExtType(wire.ARRAY_EXT, bytes([header[0]]) + b"".join(struct.pack("<H", s) for s in header[1]) + body)


array_exts = hnp.arrays(np.float64, hnp.array_shapes(min_dims=1, max_dims=2, min_side=0, max_side=6)).map(wire._default)
ext_values = st.one_of(  # arrays as `encode` writes them, headers that lie, other ext types
    array_exts,
    st.builds(_array_ext, st.tuples(st.integers(0, 255), st.lists(st.integers(0, 65535), max_size=3)),
              st.binary(max_size=64)),
    st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=16)))
scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(), text, st.binary(max_size=64),
                    st.sampled_from(["plan", "state", "none", "shred", "r-1", "start", "sync"]), ext_values)
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=6)
                      | st.dictionaries(st.one_of(text, st.integers(-2**63, 2**64 - 1)), inner, max_size=4), max_leaves=16)
versions = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(), text, st.binary(max_size=8),
                     st.lists(st.integers(0, 9), max_size=3), array_exts)
json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | text,
                           lambda inner: st.lists(inner, max_size=5) | st.dictionaries(text, inner, max_size=5),
                           max_leaves=12)
deep = st.builds(lambda depth, pair: pair[0] * depth + "0" + pair[1] * depth, st.integers(1, 30_000),
                 st.sampled_from([("[", "]"), ('{"a": ', "}"), ("{a: ", "}")]))  # JSON or JSON5 nested `depth` deep


@st.composite
def mutated(draw, data: bytes) -> bytes:
    """Returns `data` truncated, bit-flipped, overwritten, or with bytes inserted or cut, one to four times."""
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        at = draw(st.integers(0, len(out)))
        op = draw(st.sampled_from(["cut", "flip", "set", "insert", "delete"]))
        if op == "cut":
            del out[at:]
        elif op in ("flip", "set") and at < len(out):
            out[at] = out[at] ^ (1 << draw(st.integers(0, 7))) if op == "flip" else draw(st.integers(0, 255))
        elif op == "insert":
            out[at:at] = draw(st.binary(min_size=1, max_size=8))
        else:
            del out[at:at + draw(st.integers(1, 16))]
    return bytes(out)


def _decoded(data: bytes, model) -> object | None:
    """Returns the message of `data`, None when it raises WireError (any other exception fails the test)."""
    try:
        message = wire.decode(data, model)
    except wire.WireError:
        return None
    assert type(message) is model
    if model is m.Plan:  # the receivers' fast path accepts and refuses exactly what decode does
        assert tuple(wire.decode_plan(data)) == tuple(getattr(message, f) for f in wire.PlanFields._fields)
    return message


def _plan_refused(data: bytes) -> None:
    try:
        wire.decode_plan(data)
    except wire.WireError:
        return
    raise AssertionError("decode_plan accepted what decode refused")


# --- wire messages --------------------------------------------------------------------------------------------
@PROPERTY
@given(message=any_message)
def test_every_message_comes_back_from_its_encoding_unchanged(message):
    data = wire.encode(message)
    assert wire.encode(_decoded(data, type(message))) == data  # float and array bits included


@PROPERTY
@given(model=models, data=st.binary(max_size=512))
def test_arbitrary_bytes_decode_or_raise_wire_error(model, data):
    if _decoded(data, model) is None and model is m.Plan:
        _plan_refused(data)


@PROPERTY
@given(st.data())
def test_cut_and_flipped_encodings_decode_or_raise_wire_error(data):
    message = data.draw(any_message)
    bad = data.draw(mutated(wire.encode(message)))
    for model in MESSAGES:
        if _decoded(bad, model) is None and model is m.Plan:
            _plan_refused(bad)


@PROPERTY
@given(st.data())
def test_msgpack_of_the_wrong_shape_decodes_or_raises_wire_error(data):
    message = data.draw(any_message)
    items = msgpack.unpackb(wire.encode(message), raw=False)  # [version, kind, fields...], arrays as ExtType
    shape = data.draw(st.sampled_from(["replace", "drop", "append", "random", "scalar"]))
    at = data.draw(st.integers(0, len(items) - 1))
    if shape == "replace":
        items[at] = data.draw(values)
    elif shape == "drop":
        del items[at]
    elif shape == "append":
        items.append(data.draw(values))
    elif shape == "random":
        items = [data.draw(st.just(wire.SCHEMA_VERSION) | values), data.draw(st.just(items[1]) | values),
                 *data.draw(st.lists(values, max_size=20))]
    else:
        items = data.draw(values)
    raw = msgpack.packb(items, use_bin_type=True)
    for model in MESSAGES:
        if _decoded(raw, model) is None and model is m.Plan:
            _plan_refused(raw)


def test_an_array_where_the_version_or_the_kind_should_be_raises_wire_error():
    # Found by the properties above (the version one at 50 examples): `array != 3` compares element-wise and its
    # truth value raised ValueError. The kind had the same fault, in decode and in decode_plan's fast path (the third
    # case: nine items, as a plan).
    array = wire._default(np.zeros(2))
    for items in ([array], [wire.SCHEMA_VERSION, array], [wire.SCHEMA_VERSION, array, 0, 0, 0, 0, 0, 0, 0]):
        for model in MESSAGES:
            with pytest.raises(wire.WireError):
                wire.decode(msgpack.packb(items), model)
        with pytest.raises(wire.WireError):
            wire.decode_plan(msgpack.packb(items))


@PROPERTY
@given(message=any_message, version=versions.filter(lambda v: v != wire.SCHEMA_VERSION))
def test_a_message_of_another_version_raises_version_error_naming_it(message, version):
    items = msgpack.unpackb(wire.encode(message), raw=False)
    with pytest.raises(wire.VersionError) as caught:
        wire.decode(msgpack.packb([version, *items[1:]], use_bin_type=True), type(message))
    plain_int = isinstance(version, int) and not isinstance(version, bool)
    assert caught.value.theirs == (version if plain_int else None)


# The msgpack headers that declare a length (array, map, bin, str, ext: the ext's type byte follows) and its format.
HEADERS = {0xdc: ">H", 0xdd: ">I", 0xde: ">H", 0xdf: ">I", 0xc4: ">B", 0xc5: ">H", 0xc6: ">I", 0xd9: ">B",
           0xda: ">H", 0xdb: ">I", 0xc7: ">Bb", 0xc8: ">Hb", 0xc9: ">Ib"}


@PROPERTY
@given(code=st.sampled_from(sorted(HEADERS)), length=st.integers(0, 2**32 - 1), tail=st.binary(max_size=64),
       prefix=st.sampled_from([b"", b"\x99\x03\xa4plan", b"\x96\x03\xa5state\xa1r\x00\x00"]))
def test_a_huge_declared_length_is_refused_without_allocating_it(code, length, tail, prefix):
    fmt = HEADERS[code]
    header = bytes([code]) + struct.pack(fmt[:2], length % 256 ** struct.calcsize(fmt[:2])) + b"\x01" * (fmt[2:] == "b")
    tracemalloc.start()
    try:
        for model in (m.State, m.Plan, m.RunControl):
            _decoded(prefix + header + tail, model)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 * 2**20  # a message is at most 64 KiB; a declared length must not reserve more


# --- codec bundles and manifests ------------------------------------------------------------------------------
SHIPPED = bundles.pack_bundle(SHRED)
MANIFEST = (SHRED / "manifest.json").read_text()


def _bundle_or_refused(data: bytes) -> bundles.CodecBundle | None:
    try:
        bundle = bundles.decode_bundle(data)
    except bundles.BundleError:
        return None
    assert set(bundle.files) == set(json.loads(bundle.manifest)["files"])
    return bundle


@PROPERTY
@given(st.data())
def test_cut_and_flipped_bundles_are_refused_or_still_match_their_manifest(data):
    _bundle_or_refused(data.draw(mutated(SHIPPED)))


manifests = st.one_of(
    st.just(MANIFEST).flatmap(lambda t: mutated(t.encode())).map(lambda b: b.decode(errors="replace")),
    json_values.map(json.dumps), text, deep,
    st.builds(lambda files, extra: json.dumps({**json.loads(MANIFEST), "files": files, **extra}),
              st.dictionaries(text, json_values, max_size=3), st.dictionaries(text, json_values, max_size=3)))


@PROPERTY
@given(manifest=manifests, name=st.one_of(st.just("shred"), text), signature=st.binary(max_size=200),
       files=st.dictionaries(text, st.binary(max_size=32), max_size=3) | st.just(None), legacy=st.booleans())
def test_a_bundle_message_of_any_shape_is_refused_or_valid(manifest, name, signature, files, legacy):
    files = {f: (SHRED / f).read_bytes() for f in json.loads(MANIFEST)["files"]} if files is None else files
    items = ["codec_bundle", name, manifest, files] + ([] if legacy else [signature])
    _bundle_or_refused(msgpack.packb(items, use_bin_type=True))


def test_a_manifest_nested_too_deep_for_json_is_refused_with_bundle_error():
    # Found by the property above at 2000 examples: json.loads raised RecursionError out of the model's validator.
    with pytest.raises(bundles.BundleError):
        bundles.decode_bundle(msgpack.packb(["codec_bundle", "shred", "[" * 100_000, {}, b""]))


@PROPERTY
@given(version=json_values)
def test_a_manifest_version_is_a_positive_integer_or_bundle_error(version):
    try:
        got = bundles.manifest_version({"version": version})
    except bundles.BundleError:
        return
    assert got == version and type(version) is int and version >= 1


KEY = Ed25519PrivateKey.generate()
PUBLIC = KEY.public_key().public_bytes(Encoding.PEM, PublicFormat.SubjectPublicKeyInfo)


@FILES
@given(signature=st.binary(max_size=128), manifest=st.sampled_from([MANIFEST, MANIFEST + "\n", " " + MANIFEST]))
def test_only_the_swarms_signature_of_the_exact_manifest_unpacks(signature, manifest):
    files = {f: (SHRED / f).read_bytes() for f in json.loads(MANIFEST)["files"]}
    good = KEY.sign(MANIFEST.encode())
    with tempfile.TemporaryDirectory() as tmp:
        for sig in (signature, good):
            data = msgpack.packb(["codec_bundle", "shred", manifest, files, sig], use_bin_type=True)
            if sig == good and manifest == MANIFEST:
                assert bundles.unpack_bundle(data, Path(tmp) / "ok", PUBLIC)["name"] == "shred"
            else:
                with pytest.raises(bundles.BundleError):
                    bundles.unpack_bundle(data, Path(tmp) / "bad", PUBLIC)


def _edited(manifest: dict, draw) -> bytes:
    """Returns a manifest file with one field set to a random value or dropped, its bytes mutated, or nested deep."""
    how = draw(st.sampled_from(["set", "drop", "bytes", "deep"]))
    if how == "deep":
        return draw(deep).encode()
    if how == "bytes":
        return draw(mutated(json.dumps(manifest, indent=2).encode()))
    key = draw(st.sampled_from(sorted(manifest)) | text)
    if how == "drop":
        manifest.pop(key, None)
    else:
        manifest[key] = draw(json_values | st.sampled_from([1e400, -1e400, [1e400, 20], [{"file": "decoder.onnx",
                                                                                        "steps": 1e400}]]))
    return json.dumps(manifest).encode()  # 1e400 is written as Infinity, which json.loads reads back


@FILES
@given(st.data())
def test_a_bundle_folder_with_a_bad_manifest_raises_codec_error(data):
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "shred"
        shutil.copytree(SHRED, folder)
        (folder / "manifest.json").write_bytes(_edited(json.loads(MANIFEST), data.draw))
        try:
            OnnxCodec(folder)
        except CodecError:
            pass
        assert installed(Path(tmp)) in ([], ["shred"])


@pytest.mark.parametrize("field, value", [("latent_size", 1e400), ("horizon_range", [1e400, 20]),
                                          ("decoders", [{"file": "decoder.onnx", "steps": 1e400}])])
def test_an_infinite_number_in_a_manifest_raises_codec_error(tmp_path, field, value):
    # Found by the property above at 2000 examples: int(inf) raised OverflowError, not turned into CodecError.
    shutil.copytree(SHRED, tmp_path / "shred")
    (tmp_path / "shred" / "manifest.json").write_text(json.dumps({**json.loads(MANIFEST), field: value}))
    with pytest.raises(CodecError):
        OnnxCodec(tmp_path / "shred")


def test_a_manifest_nested_too_deep_raises_codec_error(tmp_path):
    # Found by the property above at 50 examples: json.loads raised RecursionError, in the loader and in `installed`.
    shutil.copytree(SHRED, tmp_path / "shred")
    (tmp_path / "shred" / "manifest.json").write_text("[" * 100_000)
    with pytest.raises(CodecError):
        OnnxCodec(tmp_path / "shred")
    assert installed(tmp_path) == []


def _upload(folder: Path, onnx: str, change) -> bytes:
    """Returns the wire bundle of the shipped SHRED as version 2 after `change(bytes) -> bytes` of one ONNX file,
    its sha256 in the manifest updated (what a careless or hostile uploader can send without a signing key)."""
    shutil.copytree(SHRED, folder)
    body = change((folder / onnx).read_bytes())
    (folder / onnx).write_bytes(body)
    manifest = json.loads(MANIFEST)
    manifest["version"], manifest["files"][onnx]["sha256"] = 2, hashlib.sha256(body).hexdigest()
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return bundles.pack_bundle(folder)


@FILES
@given(onnx=st.sampled_from(["encoder.onnx", "decoder.onnx"]), data=st.data())
def test_an_upload_with_broken_networks_is_stored_or_refused_with_bundle_error(onnx, data):
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copytree(SHRED, Path(tmp, "models", "shred"))
        store = CodecStore(Path(tmp, "models"), Path(tmp, "versions"))
        upload = _upload(Path(tmp, "upload", "shred"), onnx, lambda b: data.draw(mutated(b)))
        try:
            assert store.add(upload).version == 2
        except bundles.BundleError:
            assert store.latest("shred") == 1


@pytest.mark.parametrize("onnx, before, after", ids=["encoder-input", "decoder-reshape"], argvalues=[
    ("encoder.onnx", b"\n\x02\x08\x14\n\x02\x08\x02b", b"\n\x02\x08\x14\n\x02\x08\x03b"),  # input plans (B, 20, 3)
    ("decoder.onnx", np.array([-1, 20, 2], "<i8").tobytes(), np.array([-1, 20, 3], "<i8").tobytes()),  # Reshape
])
def test_a_network_that_loads_but_fails_to_run_is_refused(tmp_path, onnx, before, after):
    # Found by the property above at 2000 examples: onnxruntime's own exception types (InvalidArgument for the
    # encoder's input of 3 columns, Fail for a Reshape to (-1, 20, 3)) escaped the probe and stopped the server.
    shutil.copytree(SHRED, tmp_path / "models" / "shred")
    store = CodecStore(tmp_path / "models", tmp_path / "versions")
    with pytest.raises(bundles.BundleError, match="fail on probe plans"):
        store.add(_upload(tmp_path / "upload" / "shred", onnx, lambda body: body.replace(before, after)))
