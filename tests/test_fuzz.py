"""The fault suite, fuzzing: every parser that reads bytes from outside scand.

- :func:`scand.toolpath.decode_payload` (the Zenoh ``toolpath`` samples): random bytes, text and
  JSON / msgpack values, and valid locations with one field mutated. It never raises; it returns
  one item per element, each a valid :class:`Location` (checked here independently: finite,
  a rigid ``T``) or a :class:`Rejection` whose one-line reason names what was wrong; a bad
  element of a batch rejects only itself.
- The wire codecs of the three device links (:mod:`scand.links.robot_wire`,
  :mod:`~scand.links.table_wire`, :mod:`~scand.links.probe_wire`): random streams and mutated
  valid frames. The framers never raise and never hand on a frame whose checksum is wrong
  (checked against independent CRC-16 and XOR implementations); the decoders raise only
  :class:`~scand.links.errors.ProtocolError`; a valid frame after any garbage is recovered.

docs/reliability.md ("Bad input") says what each test shows.
"""

from __future__ import annotations

import math
import re
from typing import Any

import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from scand.geometry import transform, ypr_to_matrix
from scand.links import probe_wire, robot_wire, table_wire
from scand.links.errors import ProtocolError
from scand.toolpath import (
    MAX_SEQ,
    PATH_ID_MAX_LEN,
    Location,
    Rejection,
    decode_payload,
    encode_location,
    location_error,
    normalize_encoding,
    pose_matrix,
)

pytestmark = pytest.mark.fault

DT = 0.1  # s, Δt the payloads are checked against
FIELDS = set(Location.__struct_fields__)
FAST = settings(max_examples=200, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# ====================================================================== toolpath payloads


def _rigid(T: np.ndarray, tol: float) -> bool:
    """An independent check that ``T`` is a rigid transform to ``tol``."""
    R = T[:3, :3]
    return bool(np.isfinite(T).all() and np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
                and np.abs(R.T @ R - np.eye(3)).max() <= tol and np.linalg.det(R) > 0.0)


def check_items(items: list[Location | Rejection], elements: int | None = None) -> None:
    """What every ``decode_payload`` result must be, whatever its input."""
    if elements is not None:
        assert len(items) in (1, elements)  # one per element, or one for the whole payload
    for i, item in enumerate(items):
        if isinstance(item, Location):
            assert location_error(item, dt=DT) is None
            assert isinstance(item.seq, int)
            assert not isinstance(item.seq, bool)
            assert 0 <= item.seq <= MAX_SEQ
            T = pose_matrix(item)
            assert np.isfinite(T).all()
            assert _rigid(T, 1e-6 if item.T is not None else 1e-9)
            if item.t is not None:
                assert abs(item.t - item.seq * DT) <= 1e-3 + 1e-9
            if item.path is not None:
                assert 1 <= len(item.path) <= PATH_ID_MAX_LEN
                assert item.path.isprintable()
        else:
            assert isinstance(item, Rejection)
            assert isinstance(item.reason, str)
            assert item.reason
            assert item.reason.isprintable()  # one line, whatever the input held
            assert len(item.reason) <= 400
            assert item.index is None or item.index == i
            assert item.seq is None or 0 <= item.seq <= MAX_SEQ
            assert item.path is None or 1 <= len(item.path) <= PATH_ID_MAX_LEN


encodings = st.sampled_from(["json", "msgpack", "application/json", "application/msgpack"])


@FAST
@given(st.binary(max_size=2000), encodings | st.text(max_size=12))
@example(b'{"seq": 0, "xyz": [1, 2, 3], "ypr": [0, NaN, 0]}', "json")
@example(b"[" * 100_000, "json")
@example(b"\x91" * 100_000, "msgpack")
@example(b"\xdd\xff\xff\xff\xff", "msgpack")  # an array header claiming 4 G elements
def test_decode_payload_never_raises_on_any_bytes(data: bytes, encoding: str) -> None:
    items = decode_payload(data, encoding, dt=DT)
    check_items(items)
    if normalize_encoding(encoding) is None:
        (rej,) = items
        assert isinstance(rej, Rejection)
        assert rej.index is None
        assert "unsupported encoding" in rej.reason


@FAST
@given(st.text(max_size=500))
@example('{"seq": 0, "path": "\ud800", "T": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}')
def test_decode_payload_never_raises_on_any_text(text: str) -> None:
    check_items(decode_payload(text, "json", dt=DT))
    (rej,) = decode_payload(text, "msgpack", dt=DT)  # msgpack is binary
    assert isinstance(rej, Rejection)


scalars = (st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats()
           | st.text(max_size=6))
msgpack_scalars = scalars | st.binary(max_size=6) | st.builds(
    msgspec.msgpack.Ext, st.integers(-128, 127), st.binary(max_size=4))


def _values(leaves: st.SearchStrategy[Any], keys: st.SearchStrategy[Any]) -> Any:
    """Nested lists and maps of ``leaves`` keyed by ``keys``."""
    return st.recursive(leaves, lambda kids: st.lists(kids, max_size=5) | st.dictionaries(
        keys, kids, max_size=5), max_leaves=15)


json_values = _values(scalars, st.sampled_from(sorted(FIELDS)) | st.text(max_size=4))
msgpack_values = _values(msgpack_scalars, st.sampled_from(sorted(FIELDS)) | scalars)


@FAST
@given(json_values)
def test_decode_payload_never_raises_on_json_values(value: Any) -> None:
    try:
        data = msgspec.json.encode(value)
    except (OverflowError, ValueError):  # an int JSON encoding cannot carry
        return
    check_items(decode_payload(data, "json", dt=DT),
                len(value) if isinstance(value, list) else 1)


@FAST
@given(msgpack_values)
def test_decode_payload_never_raises_on_msgpack_values(value: Any) -> None:
    try:
        data = msgspec.msgpack.encode(value)
    except (OverflowError, TypeError):  # an int msgpack cannot carry, an unhashable key
        return
    check_items(decode_payload(data, "msgpack", dt=DT),
                len(value) if isinstance(value, list) else 1)


# -- valid locations, and one field mutated


finite = st.floats(-1e4, 1e4, allow_nan=False)
angle = st.floats(-720.0, 720.0, allow_nan=False)


@st.composite
def valid_dicts(draw: st.DrawFn) -> dict[str, Any]:
    """A valid location as a plain dict (xyz/ypr or T form, optional path, end, t)."""
    seq = draw(st.integers(0, 10**6))
    xyz = draw(st.lists(finite, min_size=3, max_size=3))
    ypr = draw(st.lists(angle, min_size=3, max_size=3))
    d: dict[str, Any] = {"seq": seq}
    if draw(st.booleans()):
        d |= {"xyz": xyz, "ypr": ypr}
    else:
        d["T"] = transform(ypr_to_matrix(np.radians(ypr)), xyz).tolist()
    if draw(st.booleans()):
        d["path"] = draw(st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E),
                                 min_size=1, max_size=20))
    if draw(st.booleans()):
        d["end"] = draw(st.booleans())
    if draw(st.booleans()):
        d["t"] = seq * DT
    return d


def _numbers(d: dict[str, Any]) -> list[tuple[str, tuple[int, ...]]]:
    """Every number slot of a location dict: (field, index path)."""
    out: list[tuple[str, tuple[int, ...]]] = []
    for name in ("xyz", "ypr"):
        if name in d:
            out += [(name, (i,)) for i in range(3)]
    if "T" in d:
        out += [("T", (i, j)) for i in range(4) for j in range(4)]
    if "t" in d:
        out.append(("t", ()))
    return out


def _slot_name(name: str, where: tuple[int, ...]) -> str:
    """How a reason names a number slot: ``xyz[1]``, ``T[2][3]``, ``t``."""
    return name + "".join(f"[{i}]" for i in where)


def _set(d: dict[str, Any], name: str, where: tuple[int, ...], value: Any) -> None:
    """Set a number slot of a location dict."""
    if not where:
        d[name] = value
    elif len(where) == 1:
        d[name][where[0]] = value
    else:
        d[name][where[0]][where[1]] = value


ints = st.integers(-(2**62), 2**62)  # any encoding carries them
plain = st.none() | st.booleans() | ints | st.text(max_size=6)
WRONG_TYPES: dict[str, st.SearchStrategy[Any]] = {
    "seq": st.floats(allow_nan=False) | st.text(max_size=4) | st.booleans() | st.none()
    | st.lists(ints, max_size=2),
    "xyz": st.text(max_size=4) | st.booleans() | ints | st.dictionaries(
        st.text(max_size=2), ints, max_size=2),
    "ypr": st.text(max_size=4) | st.booleans() | st.floats(allow_nan=False),
    "T": st.text(max_size=4) | ints | st.lists(st.text(max_size=2), min_size=4, max_size=4),
    "path": ints | st.booleans() | st.lists(st.text(max_size=2), max_size=2),
    "end": ints | st.text(max_size=3) | st.none() | st.floats(allow_nan=False),
    "t": st.text(max_size=4) | st.booleans() | st.lists(st.floats(), max_size=2),
}


@st.composite
def mutated(draw: st.DrawFn) -> tuple[dict[str, Any], str, str]:
    """``(location dict, encoding, what its rejection reason must say)``: a valid location
    with one thing wrong."""
    d = draw(valid_dicts())
    has_T = "T" in d
    kinds = ["drop_seq", "drop_pose", "both_forms", "unknown", "wrong_type", "bad_seq",
             "length", "t", "path", "nonfinite"]
    kinds += ["rotation", "reflection", "bottom"] if has_T else ["half"]
    kind = draw(st.sampled_from(kinds))
    encoding = draw(st.sampled_from(["json", "msgpack"]))
    if kind == "drop_seq":
        del d["seq"]
        return d, encoding, "missing required field seq"
    if kind == "drop_pose":
        for name in ("xyz", "ypr", "T"):
            d.pop(name, None)
        return d, encoding, "missing pose"
    if kind == "half":
        gone = draw(st.sampled_from(["xyz", "ypr"]))
        del d[gone]
        kept = "ypr" if gone == "xyz" else "xyz"
        return d, encoding, f"{kept} given without {gone}"
    if kind == "both_forms":
        if has_T:
            d |= {"xyz": [0.0, 0.0, 0.0], "ypr": [0.0, 0.0, 0.0]}
        else:
            d["T"] = np.eye(4).tolist()
        return d, encoding, "both pose forms given"
    if kind == "unknown":
        name = draw(st.text(st.characters(min_codepoint=0x21, max_codepoint=0x7E), min_size=1,
                            max_size=8).filter(lambda s: s not in FIELDS))
        d[name] = draw(plain)
        return d, encoding, "unknown field"
    if kind == "wrong_type":
        name = draw(st.sampled_from(sorted(WRONG_TYPES)))
        d[name] = draw(WRONG_TYPES[name])
        return d, encoding, name
    if kind == "bad_seq":
        d["seq"] = draw(st.integers(-(2**63), -1) | st.integers(MAX_SEQ + 1, 2**64 - 1))
        return d, encoding, "seq"
    if kind == "length":
        name = "T" if has_T else draw(st.sampled_from(["xyz", "ypr"]))
        if name == "T":
            if draw(st.booleans()):
                rows = draw(st.sampled_from([0, 1, 2, 3, 5, 6]))
                d["T"] = (d["T"] + [[0.0, 0.0, 0.0, 1.0]] * 2)[:rows]
            else:
                row = draw(st.integers(0, 3))
                d["T"][row] = d["T"][row][:3] if draw(st.booleans()) else [*d["T"][row], 0.0]
            return d, encoding, "T must be 4x4"
        d[name] = d[name][:2] if draw(st.booleans()) else [*d[name], 0.0]
        return d, encoding, f"{name} must hold 3 numbers"
    if kind == "t":
        d["t"] = d["seq"] * DT + draw(st.floats(0.0011, 1e3) | st.floats(-1e3, -0.0011))
        return d, encoding, "they must agree to 1 ms"
    if kind == "path":
        d["path"] = draw(st.sampled_from(["", "x" * (PATH_ID_MAX_LEN + 1), "a\tb", "\x00",
                                          "new\nline", "\u200b"]))
        return d, encoding, "path id"
    if kind == "nonfinite":  # (in JSON, t = null is no t at all: valid)
        name, where = draw(st.sampled_from([(n, w) for n, w in _numbers(d)
                                            if encoding == "msgpack" or n != "t"]))
        value = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        _set(d, name, where, value)
        if encoding == "json":  # msgspec writes them as null: a type error
            return d, encoding, f"field {_slot_name(name, where)}: expected float"
        return d, encoding, f"{_slot_name(name, where)} is {value!r}; every number must be finite"
    T = np.array(d["T"])
    if kind == "rotation":  # far enough from a rotation for no rounding to matter
        i, j = draw(st.integers(0, 2)), draw(st.integers(0, 2))
        T[i, j] += draw(st.floats(1e-3, 10.0) | st.floats(-10.0, -1e-3))
        d["T"] = T.tolist()
        return d, encoding, "rotation is not orthonormal"
    if kind == "reflection":
        T[:3, draw(st.integers(0, 2))] *= -1.0
        d["T"] = T.tolist()
        return d, encoding, "det < 0"
    j = draw(st.integers(0, 3))
    T[3, j] += draw(st.sampled_from([0.5, -1.0, 1e-12, 2.0]))
    d["T"] = T.tolist()
    return d, encoding, "bottom row must be 0 0 0 1"


def _encode(obj: Any, encoding: str) -> bytes:
    """``obj`` as a JSON or msgpack payload."""
    return msgspec.json.encode(obj) if encoding == "json" else msgspec.msgpack.encode(obj)


@FAST
@given(mutated())
def test_a_mutated_location_is_rejected_naming_what_is_wrong(
        case: tuple[dict[str, Any], str, str]) -> None:
    obj, encoding, says = case
    (item,) = decode_payload(_encode(obj, encoding), encoding, dt=DT)
    assert isinstance(item, Rejection), (obj, item)
    assert says in item.reason, (obj, item.reason)
    assert item.index == 0
    check_items([item])
    seq = obj.get("seq")
    if item.seq is not None:
        assert item.seq == seq  # a seq reported is the one that was sent


@FAST
@given(st.lists(valid_dicts(), min_size=1, max_size=6), mutated(), st.data())
def test_a_bad_element_rejects_only_itself(good: list[dict[str, Any]],
                                           case: tuple[dict[str, Any], str, str],
                                           data: st.DataObject) -> None:
    obj, encoding, says = case
    at = data.draw(st.integers(0, len(good)))
    batch = [*good[:at], obj, *good[at:]]
    items = decode_payload(_encode(batch, encoding), encoding, dt=DT)
    check_items(items, len(batch))
    assert len(items) == len(batch)
    for i, (sent, item) in enumerate(zip(batch, items, strict=True)):
        if i == at:
            assert isinstance(item, Rejection)
            assert (item.index, says in item.reason) == (at, True), item
        else:
            assert isinstance(item, Location), item
            assert msgspec.to_builtins(item) == {k: v for k, v in sent.items()
                                                 if not (k == "end" and v is False)}


NONFINITE_TOKENS = [b"NaN", b"Infinity", b"-Infinity", b"nan", b"inf", b"-inf", b"+Infinity"]
_NUMBER = re.compile(rb"(?<![\w.])-?\d+(\.\d+)?([eE][-+]?\d+)?")


no_path = valid_dicts().map(lambda d: {k: v for k, v in d.items() if k != "path"})


@FAST
@given(st.lists(no_path, min_size=1, max_size=4), st.sampled_from(NONFINITE_TOKENS), st.data())
def test_a_bare_nonfinite_token_rejects_the_whole_json_payload(
        locs: list[dict[str, Any]], token: bytes, data: st.DataObject) -> None:
    text = msgspec.json.encode(locs if len(locs) > 1 else locs[0])  # no digits in strings
    spans = [m.span() for m in _NUMBER.finditer(text)]
    start, end = data.draw(st.sampled_from(spans))
    bad = text[:start] + token + text[end:]
    (item,) = decode_payload(bad, "json", dt=DT)
    assert isinstance(item, Rejection)
    assert item.index == (None if len(locs) > 1 else 0)  # a batch cannot be split at all
    assert item.seq is None
    assert item.reason.startswith("malformed JSON")
    if token in (b"NaN", b"Infinity", b"-Infinity"):
        assert f"bare {token.decode()} token at byte {start}" in item.reason


@FAST
@given(valid_dicts(), st.sampled_from(["json", "msgpack"]))
def test_a_valid_location_is_accepted_as_sent(obj: dict[str, Any], encoding: str) -> None:
    (item,) = decode_payload(_encode(obj, encoding), encoding, dt=DT)
    assert isinstance(item, Location), item
    check_items([item])
    assert encode_location(item, encoding) == encode_location(msgspec.convert(obj, Location),
                                                              encoding)


@FAST
@given(st.one_of(st.tuples(valid_dicts(), st.sampled_from(["json", "msgpack"])),
                mutated().map(lambda case: case[:2])),
       st.sampled_from([b"", b" ", b"\n\t "]))
def test_a_location_alone_decodes_as_in_an_array_of_one(case: tuple[dict[str, Any], str],
                                                        space: bytes) -> None:
    obj, encoding = case
    alone = decode_payload(space + _encode(obj, encoding) if encoding == "json"
                           else _encode(obj, encoding), encoding, dt=DT)
    in_array = decode_payload(_encode([obj], encoding), encoding, dt=DT)
    assert alone == in_array


@FAST
@given(valid_dicts(), st.integers(0, 2), st.integers(0, 2),
       st.floats(-1e-2, 1e-2, allow_nan=False))
def test_a_perturbed_rotation_is_accepted_only_when_it_is_still_rigid(
        obj: dict[str, Any], i: int, j: int, eps: float) -> None:
    T = np.array(obj["T"] if "T" in obj else pose_matrix(msgspec.convert(obj, Location)))
    T[i, j] += eps
    err = float(np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max())
    assume(not 0.5e-6 <= err <= 2e-6)  # rounding decides at the tolerance itself
    d = {k: v for k, v in obj.items() if k not in ("xyz", "ypr")} | {"T": T.tolist()}
    (item,) = decode_payload(msgspec.json.encode(d), "json", dt=DT)
    assert isinstance(item, Location) == _rigid(T, 1e-6), (err, item)


# ====================================================================== table: frames, CRC


def crc16_reference(data: bytes) -> int:
    """CRC-16/CCITT-FALSE bit by bit (independent of ``binascii.crc_hqx``)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def unstuff(wire_bytes: bytes) -> bytes:
    """The bytes after a frame's start byte, escapes undone."""
    out = bytearray()
    it = iter(wire_bytes)
    for b in it:
        out.append(next(it) ^ 0x20 if b == table_wire.ESC else b)
    return bytes(out)


def test_the_reference_crc_is_the_documented_one() -> None:
    assert crc16_reference(b"123456789") == 0x29B1
    assert table_wire.crc16(b"123456789") == 0x29B1


def check_frame(frame: table_wire.Frame) -> None:
    """A frame the parser hands on: its wire bytes carry a good CRC over exactly its fields."""
    assert frame.raw[0] == table_wire.SOF
    assert table_wire.SOF not in frame.raw[1:]
    body = unstuff(frame.raw[1:])
    assert body[0] == len(frame.payload) + 2
    assert 2 <= body[0] <= table_wire.MAX_PAYLOAD + 2
    assert len(body) == body[0] + 3
    assert (body[1], body[2], body[3:-2]) == (frame.cmd, frame.seq, frame.payload)
    assert crc16_reference(body[:-2]) == int.from_bytes(body[-2:], "big")


frame_bytes = st.binary(max_size=300) | st.lists(
    st.sampled_from([0x7E, 0x7D, 0x5E, 0x5D, 0x02, 0x82, 0x1E, 0xFF, 0x00]), max_size=200
).map(bytes)
frames = st.tuples(st.integers(0, 255), st.integers(0, 255),
                   st.binary(max_size=table_wire.MAX_PAYLOAD))


@FAST
@given(st.lists(frame_bytes | frames.map(lambda f: table_wire.encode_frame(*f)), max_size=10),
       st.integers(1, 64))
def test_the_frame_parser_hands_on_only_frames_with_a_good_crc(parts: list[bytes],
                                                               chunk: int) -> None:
    stream = b"".join(parts)
    parser = table_wire.FrameParser()
    out: list[table_wire.Frame] = []
    for i in range(0, len(stream), chunk):
        out += parser.feed(stream[i:i + chunk])
    for frame in out:
        check_frame(frame)
    assert parser.stats.frames_in == len(out)


@FAST
@given(frames, frames, st.data())
def test_a_frame_with_one_byte_changed_is_never_accepted(
        frame: tuple[int, int, bytes], after: tuple[int, int, bytes], data: st.DataObject) -> None:
    wire_bytes = bytearray(table_wire.encode_frame(*frame))
    special = (table_wire.SOF, table_wire.ESC)
    # A byte after LEN that is not an escape (nor its second half): one unstuffed byte changes.
    spots = [i for i in range(2, len(wire_bytes)) if wire_bytes[i] not in special
             and wire_bytes[i - 1] != table_wire.ESC]
    assume(spots)
    at = data.draw(st.sampled_from(spots))
    new = data.draw(st.integers(0, 255).filter(lambda b: b not in special
                                               and b != wire_bytes[at]))
    wire_bytes[at] = new
    parser = table_wire.FrameParser()
    assert parser.feed(bytes(wire_bytes)) == []  # CRC-16 catches every one-byte error
    good = table_wire.encode_frame(*after)
    (frame_after,) = parser.feed(good)  # and the next frame gets through
    assert (frame_after.cmd, frame_after.seq, frame_after.payload) == after
    assert parser.stats.dropped_frames >= 1


LAYOUTS = [table_wire.SETPOINT, table_wire.PING_REPLY, table_wire.SETPOINT_REPLY,
           table_wire.ENCODER_REPLY, table_wire.STOP_REPLY, table_wire.NAK_REPLY]


@FAST
@given(st.sampled_from(LAYOUTS), st.binary(max_size=40) | st.sampled_from(
    [b"\x7f\xf8" + b"\x00" * 15, b"\x7f\xf0" + b"\x00" * 15 + b"\x01"]))
def test_payload_decoders_raise_only_protocol_error(layout: Any, payload: bytes) -> None:
    try:
        values = table_wire.unpack(layout, payload, "fuzz")
    except ProtocolError:
        return
    assert len(payload) == layout.size
    assert all(math.isfinite(v) for v in values)


# ====================================================================== probe: lines, XOR


def xor_reference(body: bytes) -> int:
    """The XOR of every byte of ``body`` (independent of ``probe_wire.checksum``)."""
    out = 0
    for b in body:
        out ^= b
    return out


def _good_in_stream(body: str, stream: bytes) -> bool:
    """``$body*XX`` with the right XOR (either case of hex) is in ``stream``."""
    raw = body.encode("ascii")
    want = xor_reference(raw)
    pat = re.compile(re.escape(b"$" + raw + b"*") + rb"([0-9A-Fa-f]{2})\r?\n")
    return any(int(m[1], 16) == want for m in pat.finditer(stream))


line_bytes = st.binary(max_size=200) | st.lists(
    st.sampled_from(list(b"$*\r\n0123456789ABCDEFabcdef POK")), max_size=120).map(bytes)
replies = st.one_of(
    st.builds(probe_wire.Ok), st.builds(probe_wire.PulseAck, st.integers(0, 10**9),
                                        st.integers(0, 10**9)),
    st.builds(probe_wire.CountReply, st.integers(0, 10**9), st.integers(-1, 10**9)),
    st.builds(probe_wire.DisarmReply, st.integers(0, 10**9)),
    st.builds(probe_wire.ErrorReply, st.sampled_from(probe_wire.ERROR_CODES),
              st.sampled_from(["?", "ARM", "PULSE"])),
)


@FAST
@given(st.lists(line_bytes | replies.map(probe_wire.reply_line), max_size=10),
       st.integers(1, 40))
@example([b"$OK*1*" + b"%02X" % xor_reference(b"OK*1") + b"\n"], 7)  # a '*' inside the body
@example([b"$" + b"A" * 73 + b"*%02X\n" % xor_reference(b"A" * 73)], 80)  # a body of 73
def test_the_line_parser_hands_on_only_lines_with_a_good_checksum(parts: list[bytes],
                                                                  chunk: int) -> None:
    stream = b"".join(parts)
    parser = probe_wire.LineParser()
    out: list[str] = []
    for i in range(0, len(stream), chunk):
        out += parser.feed(stream[i:i + chunk])
    for body in out:
        assert 1 <= len(body) <= probe_wire.MAX_BODY
        assert all(" " <= c <= "~" for c in body)
        assert "$" not in body
        assert "*" not in body
        assert _good_in_stream(body, stream), body
    assert parser.stats.lines_in == len(out)


@FAST
@given(replies, replies, st.data())
def test_a_line_with_one_byte_changed_is_never_accepted(
        reply: probe_wire.Reply, after: probe_wire.Reply, data: st.DataObject) -> None:
    line = bytearray(probe_wire.reply_line(reply))
    at = data.draw(st.integers(0, len(line) - 1))
    old = line[at]
    hexdigit = at in (len(line) - 3, len(line) - 2)

    def same_value(b: int) -> bool:  # lower-case hex digits are accepted: the same line
        return hexdigit and chr(b).upper() == chr(old).upper()

    # '$' starts a new line, which may carry a good checksum of its own: not a changed byte.
    new = data.draw(st.integers(0, 255).filter(lambda b: b not in (old, ord("$"))
                                               and not same_value(b)))
    line[at] = new
    parser = probe_wire.LineParser()
    assert parser.feed(bytes(line)) == []  # XOR catches every one-byte change
    good = probe_wire.reply_line(after)
    (body,) = parser.feed(good)  # and the next line gets through
    assert probe_wire.decode_reply(body) == after


words = st.lists(st.sampled_from(["OK", "P", "COUNT", "ERR", "ARM", "PULSE", "COUNT?", "DISARM",
                                  "-1", "0", "7", "99999999999999999", "x", "", "-0", "01",
                                  "CHECKSUM", "a.b:c-d", "?"]), max_size=5).map(" ".join)


bodies = st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E, exclude_characters="$*"),
                 max_size=probe_wire.MAX_BODY)  # what a LineParser can hand on


@FAST
@given(words | bodies)
def test_line_decoders_raise_only_protocol_error(body: str) -> None:
    for decode, encode in ((probe_wire.decode_reply, probe_wire.reply_line),
                           (probe_wire.decode_request, probe_wire.request_line)):
        try:
            message = decode(body)  # type: ignore[operator]
        except ProtocolError:
            continue
        (again,) = probe_wire.LineParser().feed(encode(message))  # type: ignore[operator]
        assert decode(again) == message  # type: ignore[operator]


# ====================================================================== robot: JSON lines


joints = st.tuples(*[st.floats(-720.0, 720.0, allow_nan=False)] * 6)
text = st.text(max_size=20)
controller_messages = st.one_of(
    st.builds(robot_wire.ControllerHello, version=st.just("1.0"), controller=text, q=joints),
    st.builds(robot_wire.Ack, tick=st.integers(0, 2**53), ok=st.booleans(), reason=text,
              q=joints),
    st.builds(robot_wire.State, q=joints, holding=st.booleans()),
    st.builds(robot_wire.Heartbeat, n=st.integers(0, 2**53)),
    st.builds(robot_wire.Error, code=text, reason=text),
)
pc_messages = st.one_of(
    st.builds(robot_wire.Hello, version=st.just("1.0"), cell=text, client=text),
    st.builds(robot_wire.Target, tick=st.integers(0, 2**53), q=joints,
              at=st.floats(-1e9, 1e9, allow_nan=False), speed_scale=st.floats(1e-6, 1.0)),
    st.builds(robot_wire.Hold, reason=text),
    st.builds(robot_wire.Heartbeat, n=st.integers(0, 2**53)),
)
SPLICES = [b"NaN", b"Infinity", b"1e999", b"-1e999", b"99999999999999999999", b"-1", b"null",
           b"true", b'"x"', b"[]", b"{}", b"\xff", b"\x00", b'"', b",", b"]", b"}"]


@st.composite
def mutated_lines(draw: st.DrawFn, messages: st.SearchStrategy[Any]) -> bytes:
    """A valid message's line with a few bytes replaced, inserted, deleted or spliced."""
    line = bytearray(robot_wire.encode(draw(messages))[:-1])
    for _ in range(draw(st.integers(1, 3))):
        at = draw(st.integers(0, len(line)))
        op = draw(st.sampled_from(["replace", "insert", "delete", "splice"]))
        if op == "replace" and at < len(line):
            line[at] = draw(st.integers(0, 255))
        elif op == "insert":
            line[at:at] = bytes([draw(st.integers(0, 255))])
        elif op == "delete" and at < len(line):
            del line[at]
        elif op == "splice":
            end = draw(st.integers(at, min(len(line), at + 24)))
            line[at:end] = draw(st.sampled_from(SPLICES))
    return bytes(line)


def _check_decoded(message: Any) -> None:
    """A message a decoder returned obeys the protocol: six finite joints, numbers in
    range."""
    q = getattr(message, "q", None)
    if q is not None:
        assert len(q) == robot_wire.N_JOINTS
        assert all(math.isfinite(v) for v in q)
    for name in ("tick", "n"):
        value = getattr(message, name, None)
        if value is not None:
            assert 0 <= value <= 2**53
    if isinstance(message, robot_wire.Target):
        assert math.isfinite(message.at)
        assert 0.0 < message.speed_scale <= 1.0


@FAST
@given(mutated_lines(controller_messages) | mutated_lines(pc_messages))
def test_robot_decoders_raise_only_protocol_error_on_mutated_lines(line: bytes) -> None:
    for decode in (robot_wire.decode_controller, robot_wire.decode_pc):
        try:
            message = decode(line)
        except ProtocolError:
            continue
        _check_decoded(message)
        assert decode(robot_wire.encode(message)) == message


@FAST
@given(st.lists(st.one_of(
    controller_messages.map(lambda m: ("msg", m)),
    st.binary(max_size=80).map(lambda b: ("garbage", b.replace(b"\n", b"") + b"\n")),
    st.integers(robot_wire.MAX_LINE_BYTES, robot_wire.MAX_LINE_BYTES + 300).map(
        lambda n: ("long", b"x" * n + b"\n")),
), max_size=8), st.sampled_from([5, 64, 1000, 4096, 5000]))
def test_the_robot_framer_recovers_every_line_after_garbage_and_long_lines(
        parts: list[tuple[str, Any]], chunk: int) -> None:
    stream = b"".join(robot_wire.encode(v) if kind == "msg" else v for kind, v in parts)
    framer = robot_wire.LineFramer()
    items: list[bytes | ProtocolError] = []
    for i in range(0, len(stream), chunk):
        items += framer.feed(stream[i:i + chunk])
    assert framer.pending == 0
    got: list[Any] = []
    for item in items:
        if isinstance(item, ProtocolError):
            got.append("too long")
            continue
        try:
            got.append(robot_wire.decode_controller(item))
        except ProtocolError:
            got.append("bad")
    want = [v if kind == "msg" else ("too long" if kind == "long" else None)
            for kind, v in parts if not (kind == "garbage" and not v.strip())]
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        if w is None:  # garbage: a protocol error (or, by chance, a valid message)
            assert g == "bad" or isinstance(g, robot_wire.ControllerHello | robot_wire.Ack
                                            | robot_wire.State | robot_wire.Heartbeat
                                            | robot_wire.Error)
        else:
            assert g == w
