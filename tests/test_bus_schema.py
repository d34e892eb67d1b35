"""The wire contract: round trips, validation, key expressions, and the README against the classes."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aerotwin.bus_schema import (MESSAGE_TYPES, SCHEMA_VERSION, Health, Message, SchemaError, Scan, Telemetry,
                                 Trajectory, decode_any, keys)
from aerotwin.bus_schema.doc import tables
from aerotwin.bus_schema.messages import Spec

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
finite = st.floats(allow_nan=False, allow_infinity=False, width=32)
name = st.from_regex(r"^[A-Za-z0-9_.\-]{1,12}$", fullmatch=True)


def value_for(spec: Spec, dims: dict[str, int]) -> st.SearchStrategy:
    if spec.wire == "float":
        return st.floats(allow_nan=False, allow_infinity=False)
    if spec.wire == "int":
        return st.integers(-2**62, 2**62)
    if spec.wire == "bool":
        return st.booleans()
    if spec.wire == "str":
        return st.text(max_size=20)
    if spec.wire == "map":
        return st.dictionaries(st.text(max_size=8), st.one_of(st.integers(-1000, 1000), finite, st.text(max_size=5)),
                               max_size=4)
    if spec.wire == "geo":
        return st.tuples(st.floats(-90, 90), st.floats(-180, 180), st.floats(-500, 9000))
    if spec.wire == "array":
        shape = tuple(s if isinstance(s, int) else dims[s] if isinstance(s, str) else dims["_free"] for s in spec.shape)
        dt = np.dtype(spec.dtype)
        if dt.kind == "f" and spec.posinf:  # a distance: +inf means none
            elems = st.floats(min_value=0.0, allow_nan=False, allow_infinity=True, width=32)
        elif dt.kind == "f":
            elems = finite
        elif dt.kind == "u":
            elems = st.integers(0, min(np.iinfo(dt).max, 2**31))
        else:
            elems = st.integers(-2**31, 2**31 - 1)
        from hypothesis.extra.numpy import arrays
        return arrays(dt, shape, elements=elems)
    raise AssertionError(spec.wire)


@st.composite
def messages(draw, cls: type[Message]):
    if cls is Telemetry:
        return draw(telemetry_blocks())
    dims = {"N": draw(st.integers(0, 6)), "V": draw(st.integers(0, 5)), "_free": draw(st.integers(0, 4))}
    kwargs = {}
    if cls is Trajectory:  # keyframes: N ≥ 1, times strictly increasing (any start, any positive steps)
        dims["N"] = max(1, dims["N"])
        steps = draw(st.lists(st.floats(1e-3, 10.0), min_size=dims["N"] - 1, max_size=dims["N"] - 1))
        kwargs["times"] = draw(st.floats(-1e6, 2e9)) + np.concatenate([[0.0], np.cumsum(steps)])
    for f in dataclasses.fields(cls):
        if f.name in kwargs:
            continue
        spec: Spec = f.metadata["spec"]
        has_default = spec.optional or f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        if has_default and draw(st.booleans()):
            continue
        kwargs[f.name] = draw(value_for(spec, dims))
    return cls(**kwargs)


@st.composite
def telemetry_blocks(draw, max_k: int = 40):
    """A valid block: K ≥ 1 samples, strictly increasing times (any start, any positive steps), t = times[-1]."""
    k = draw(st.integers(1, max_k))
    t0 = draw(st.floats(-1e6, 2e9))
    steps = draw(st.lists(st.floats(1e-3, 10.0), min_size=k - 1, max_size=k - 1))
    times = t0 + np.concatenate([[0.0], np.cumsum(steps)])
    assert np.all(np.diff(times) > 0)
    kwargs = {"t": float(times[-1]), "seq": draw(st.integers(0, 2**62)), "times": times}
    dims = {"K": k}
    for f in dataclasses.fields(Telemetry):
        spec: Spec = f.metadata["spec"]
        if f.name in kwargs or (spec.optional and draw(st.booleans())):
            continue
        if f.name == "fix" and draw(st.booleans()):
            continue
        kwargs[f.name] = draw(value_for(spec, dims))
    return Telemetry(**kwargs)


@pytest.mark.parametrize("cls", list(MESSAGE_TYPES.values()), ids=list(MESSAGE_TYPES))
def test_every_message_round_trips(cls):
    @SETTINGS
    @given(messages(cls))
    def check(msg):
        payload = msg.encode()
        back = cls.decode(payload)
        assert back == msg
        assert decode_any(payload) == msg
        # Any msgpack library reads it: a plain map with the version and kind.
        plain = msgpack.unpackb(payload)
        assert plain["v"] == SCHEMA_VERSION and plain["kind"] == cls.KIND

    check()


def test_arrays_decode_with_plain_msgpack_and_numpy():
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    plain = msgpack.unpackb(Scan(t=1.5, seq=3, points=pts).encode())
    m = plain["points"]
    assert m["dtype"] == "<f4" and m["shape"] == [10, 3] and len(m["data"]) == 120
    np.testing.assert_array_equal(np.frombuffer(m["data"], dtype=m["dtype"]).reshape(m["shape"]), pts)


@SETTINGS
@given(st.binary(max_size=200))
def test_random_bytes_raise_only_schema_error(data):
    for cls in MESSAGE_TYPES.values():
        try:
            cls.decode(data)
        except SchemaError:
            pass


@pytest.mark.parametrize("cls", list(MESSAGE_TYPES.values()), ids=list(MESSAGE_TYPES))
def test_truncated_payloads_raise_only_schema_error(cls):
    @SETTINGS
    @given(messages(cls), st.data())
    def check(msg, data):
        payload = msg.encode()
        cut = data.draw(st.integers(0, len(payload) - 1))
        with pytest.raises(SchemaError):
            cls.decode(payload[:cut])

    check()


wire_junk = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**63 - 1), st.floats(), st.text(max_size=5),
                      st.binary(max_size=8), st.lists(st.integers(-9, 9), max_size=3),
                      st.dictionaries(st.text(max_size=3), st.integers(-9, 9), max_size=2))


@pytest.mark.parametrize("cls", list(MESSAGE_TYPES.values()), ids=list(MESSAGE_TYPES))
def test_wrongly_typed_fields_raise_only_schema_error(cls):
    @SETTINGS
    @given(messages(cls), st.data())
    def check(msg, data):
        wire = msg.to_wire()
        field = data.draw(st.sampled_from(sorted(wire)))
        wire[field] = data.draw(wire_junk)
        try:
            cls.decode(msgpack.packb(wire, use_bin_type=True))
        except SchemaError as e:
            assert f"{cls.KIND}." in str(e) or "payload" in str(e) or "array" in str(e) or field in str(e)

    check()


def scan_wire(**over):
    w = Scan(t=1.0, seq=0, points=np.zeros((4, 3), np.float32)).to_wire()
    w.update(over)
    return msgpack.packb(w, use_bin_type=True)


@pytest.mark.parametrize("payload, words", [
    (b"", "not valid msgpack"),
    (msgpack.packb([1, 2, 3]), "expected a msgpack map"),
    (scan_wire(v=99), "scan.v"),
    (scan_wire(kind="health"), "scan.kind"),
    (scan_wire(points={"dtype": "<f4", "shape": [20, 3], "data": b"\0" * 120}), "scan.points: 120 data bytes"),
    (scan_wire(points={"dtype": "<f8", "shape": [4, 3], "data": b"\0" * 96}), "scan.points: dtype <f8"),
    (scan_wire(points={"dtype": "<f4", "shape": [4, 2], "data": b"\0" * 32}), "scan.points: shape"),
    (scan_wire(points={"dtype": "<f4", "shape": [1, 3], "data": np.array([[0, np.nan, 0]], "<f4").tobytes()}),
     "scan.points: contains NaN"),
    (scan_wire(t="yesterday"), "scan.t: expected a number"),
    (scan_wire(ranges={"dtype": "<f4", "shape": [6, 2], "data": np.array([[1, np.nan]] * 6, "<f4").tobytes()}),
     "scan.ranges: contains NaN or negative"),
    (scan_wire(ranges={"dtype": "<f4", "shape": [6, 1], "data": np.full((6, 1), -1.0, "<f4").tobytes()}),
     "scan.ranges: contains NaN or negative"),
    (scan_wire(ranges={"dtype": "<f4", "shape": [5, 64], "data": np.ones((5, 64), "<f4").tobytes()}),
     "scan.ranges: shape"),
    (scan_wire(intensity={"dtype": "<f4", "shape": [5], "data": b"\0" * 20}), "scan.intensity: dimension N=5"),
])
def test_each_bad_input_names_field_and_reason(payload, words):
    with pytest.raises(SchemaError, match=None) as e:
        Scan.decode(payload)
    assert words in str(e.value)


def test_missing_field_is_named():
    w = Health(t=0.0, seq=0, service="s", instance="i", received=0, published=0, rejected=0, queue_depth=0,
               uptime_s=0.0).to_wire()
    del w["rejected"]
    with pytest.raises(SchemaError, match="health.rejected: missing"):
        Health.decode(msgpack.packb(w))


def test_non_finite_scalar_rejected():
    with pytest.raises(SchemaError, match="scan.t"):
        Scan.decode(scan_wire(t=math.inf))


def test_keys_build_and_parse():
    assert keys.scan("f1", "d-2") == "aerotwin/f1/drone/d-2/scan"
    assert keys.parse_drone_key(keys.telemetry("city", "d0")) == ("city", "d0", "telemetry")
    assert keys.parse_mesh_key(keys.map_mesh("city", "3_-2")) == ("city", "3_-2")
    assert keys.parse_fleet_key(keys.map_points("c")) == ("c", "map/points")
    assert keys.parse_health_key(keys.health("sim", "d0")) == ("sim", "d0")
    assert keys.ALL_SCANS == "aerotwin/*/drone/*/scan"
    for bad in ("a/b", "", "x y", "**x"):
        with pytest.raises(ValueError):
            keys.scan("f", bad)
    with pytest.raises(ValueError):
        keys.parse_drone_key("aerotwin/f/drone/d/unknown")


@SETTINGS
@given(name, name)
def test_keys_round_trip(fleet, drone):
    for topic in keys.DRONE_TOPICS:
        key = getattr(keys, topic)(fleet, drone)
        assert keys.parse_drone_key(key) == (fleet, drone, topic)


def test_readme_documents_every_field():
    readme = (Path(__file__).resolve().parent.parent / "bus_schema" / "README.md").read_text()
    assert tables() in readme, "bus_schema/README.md is stale: regenerate with python -m aerotwin.bus_schema.doc --write"


# ---------------------------------------------------------------- telemetry blocks (schema version 2)

@SETTINGS
@given(telemetry_blocks())
def test_telemetry_block_round_trips_sample_for_sample(msg):
    back = Telemetry.decode(msg.encode())
    assert back == msg and len(back) == len(msg.times)
    for name in ("times", "position", "attitude", "velocity"):  # bit for bit, every sample
        np.testing.assert_array_equal(getattr(back, name), getattr(msg, name))
    plain = msgpack.unpackb(msg.encode())  # an outside client: arrays over K with plain msgpack + numpy
    k = len(msg.times)
    assert plain["times"]["shape"] == [k] and plain["position"]["shape"] == [k, 3]
    np.testing.assert_array_equal(np.frombuffer(plain["position"]["data"], "<f8").reshape(k, 3), msg.position)


def test_a_decoded_message_re_encodes_to_its_own_payload():
    msg = Scan(t=1.0, seq=2, points=np.ones((5, 3), np.float32))
    payload = msg.encode()
    assert msg.encode() is payload  # encoded once
    assert Scan.decode(payload).encode() == payload


def v1_telemetry(**over):
    """Version 1's single-sample telemetry, written by hand as a v1 publisher wrote it."""
    def arr(x):
        return {"dtype": "<f8", "shape": [3], "data": np.asarray(x, "<f8").tobytes()}
    w = {"v": 1, "kind": "telemetry", "t": 4.5, "seq": 9, "position": arr([1, 2, 3]), "attitude": arr([0, 0, 0.5]),
         "velocity": arr([0.1, 0, 0]), "fix": 4, "geo_zero": [35.0, -85.0, 200.0]}
    w.update(over)
    return msgpack.packb(w, use_bin_type=True)


def test_version_1_single_sample_telemetry_reads_as_a_block_of_one():
    msg = Telemetry.decode(v1_telemetry())
    assert msg.times.tolist() == [4.5] and msg.position.tolist() == [[1.0, 2.0, 3.0]] and msg.fix == 4
    assert msgpack.unpackb(msg.encode())["v"] == SCHEMA_VERSION  # re-published as the current version


def block_wire(k: int = 5, **over):
    w = Telemetry(t=float(k - 1) * 0.005, seq=0, times=np.arange(k) * 0.005, position=np.zeros((k, 3)),
                  attitude=np.zeros((k, 3)), velocity=np.zeros((k, 3)), geo_zero=(35.0, -85.0, 200.0)).to_wire()
    w.update(over)
    return msgpack.packb(w, use_bin_type=True)


def f8(a):
    a = np.asarray(a, "<f8")
    return {"dtype": "<f8", "shape": list(a.shape), "data": a.tobytes()}


@pytest.mark.parametrize("payload, words", [
    (block_wire(times=f8([0.0, 0.005, 0.005, 0.01, 0.02]), t=0.02), "telemetry.times: not strictly increasing"),
    (block_wire(times=f8([0.0, 0.005, 0.004, 0.01, 0.02]), t=0.02), "telemetry.times: not strictly increasing"),
    (block_wire(position=f8(np.zeros((4, 3)))), "telemetry.position: dimension K=4 disagrees with 5"),
    (block_wire(velocity=f8(np.zeros((6, 3)))), "telemetry.velocity: dimension K=6"),
    (block_wire(position=f8([[0, 0, 0]] * 4 + [[0, np.nan, 0]])), "telemetry.position: contains NaN"),
    (block_wire(v=3), "telemetry.v: schema version 3"),
    (block_wire(v=0), "telemetry.v: schema version 0"),
    (block_wire(t=1.0), "telemetry.t: 1.0 is not the newest sample time"),
    (block_wire(times=None), "telemetry.times: missing"),
    (v1_telemetry(position={"dtype": "<f8", "shape": [3], "data": np.array([0, np.inf, 0], "<f8").tobytes()}),
     "telemetry.position: contains NaN or infinite"),
])
def test_a_bad_block_is_rejected_whole_with_its_reason(payload, words):
    with pytest.raises(SchemaError) as e:
        Telemetry.decode(payload)
    assert words in str(e.value)
