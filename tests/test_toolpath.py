"""Tests of scand.toolpath: the Location struct, decoding/validation, sequencing, files."""

from __future__ import annotations

import io
import math
from pathlib import Path

import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from scand.geometry import interpolate, rot_z, transform, ypr_to_matrix
from scand.toolpath import (
    DEFAULT_DT,
    MAX_SEQ,
    NOT_MEASURED,
    PATH_CUT,
    PATH_END,
    PATH_START,
    REJECTED,
    Location,
    LocationError,
    PathAssembler,
    Rejection,
    ToolpathError,
    decode_location,
    decode_payload,
    encode_location,
    encode_payload,
    iter_toolpath_lines,
    location_error,
    make_location,
    pose_matrix,
    poses_array,
    read_toolpath,
    write_toolpath,
)

IDENTITY = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


def loc(seq: int, x: float = 0.0, yaw: float = 0.0, **kw: object) -> Location:
    """A valid xyz/ypr location at (x, 0, 0) mm with yaw ``yaw`` deg."""
    return Location(seq=seq, xyz=[x, 0.0, 0.0], ypr=[yaw, 0.0, 0.0], **kw)  # type: ignore[arg-type]


def line(**fields: object) -> bytes:
    return msgspec.json.encode(fields)


def only(items: list[Location | Rejection]) -> Location | Rejection:
    assert len(items) == 1
    return items[0]


# --------------------------------------------------------------------------------------------
# SPEC examples and eq. 12


def eq12_by_hand() -> tuple[np.ndarray, list[float]]:
    """T(0,0,50)·Ry(100°)·Rz(90°)·T(0,0,-250), rotation and position written out by hand."""
    b = math.radians(100.0)
    cb, sb = math.cos(b), math.sin(b)
    Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    Rz90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    # Rz(90°) leaves (0, 0, -250) alone; Ry(100°) sends it to (-250·sin100°, 0, -250·cos100°).
    p = [-250.0 * sb, 0.0, 50.0 - 250.0 * cb]
    return Ry @ Rz90, p


def test_spec_examples_parse_both_forms() -> None:
    a = decode_location(b'{"seq": 17, "xyz": [12.0, -40.5, 50.0], "ypr": [0.0, 100.0, 90.0]}')
    assert (a.seq, a.xyz, a.ypr, a.T) == (17, [12.0, -40.5, 50.0], [0.0, 100.0, 90.0], None)
    R, p = eq12_by_hand()
    T = [[*R[i].tolist(), p[i]] for i in range(3)] + [[0.0, 0.0, 0.0, 1.0]]
    b = decode_location(msgspec.json.encode({"seq": 18, "T": T}))
    assert b.seq == 18
    assert b.xyz is None
    np.testing.assert_allclose(pose_matrix(b), np.array(T, dtype=float), atol=0)


def test_eq12_matrix_form_matches_xyz_ypr_form() -> None:
    R, p = eq12_by_hand()
    T = [[*R[i].tolist(), p[i]] for i in range(3)] + [[0.0, 0.0, 0.0, 1.0]]
    as_T = decode_location(line(seq=0, T=T))
    as_ypr = decode_location(line(seq=0, xyz=p, ypr=[0.0, 100.0, 90.0]))
    np.testing.assert_allclose(pose_matrix(as_ypr), pose_matrix(as_T), atol=1e-12)
    np.testing.assert_allclose(pose_matrix(as_ypr)[:3, 3], [-246.2019383, 0.0, 93.4120444],
                               atol=1e-6)


def test_encoding_omits_defaults_like_the_spec() -> None:
    out = encode_location(Location(seq=17, xyz=[12.0, -40.5, 50.0], ypr=[0.0, 100.0, 90.0]))
    assert out == b'{"seq":17,"xyz":[12.0,-40.5,50.0],"ypr":[0.0,100.0,90.0]}'
    out = encode_location(Location(seq=3, T=IDENTITY, path="p", end=True, t=0.3))
    assert out == (b'{"seq":3,"T":[[1.0,0.0,0.0,0.0],[0.0,1.0,0.0,0.0],[0.0,0.0,1.0,0.0],'
                   b'[0.0,0.0,0.0,1.0]],"path":"p","end":true,"t":0.3}')


def test_poses_array_matches_pose_matrix_for_mixed_forms() -> None:
    rng = np.random.default_rng(3)
    locs = []
    for k in range(20):
        ypr = rng.uniform(-180, 180, 3)
        xyz = rng.uniform(-500, 500, 3)
        T = transform(ypr_to_matrix(np.radians(ypr)), xyz)
        locs.append(make_location(k, T, form="T" if k % 3 == 0 else "xyz_ypr"))
    batch = poses_array(locs)
    assert batch.shape == (20, 4, 4)
    for k, one in enumerate(locs):
        np.testing.assert_allclose(batch[k], pose_matrix(one), atol=1e-12)
        assert location_error(one) is None
    assert poses_array([]).shape == (0, 4, 4)


def test_make_location_round_trips_the_pose() -> None:
    T = transform(ypr_to_matrix(np.radians([30.0, 70.0, -20.0])), [1.0, 2.0, 3.0])
    for form in ("xyz_ypr", "T"):
        np.testing.assert_allclose(pose_matrix(make_location(0, T, form=form)), T, atol=1e-12)


# --------------------------------------------------------------------------------------------
# Rejections: every bad input names its reason

NAN_T = [[1, 0, 0, math.nan], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
BAD_JSON = [
    # payload, substrings of the reason, seq that could be read
    (b'{"seq": 1, "xyz": [NaN, 0, 0], "ypr": [0, 0, 0]}', ["malformed JSON", "NaN", "byte 19"],
     None),
    (b'{"seq": 1, "xyz": [Infinity, 0, 0], "ypr": [0, 0, 0]}', ["malformed JSON", "Infinity"],
     None),
    (b'{"seq": 1, "xyz": [-Infinity, 0, 0], "ypr": [0, 0, 0]}', ["-Infinity", "finite"], None),
    (b'{"seq": 1, "xyz": [1, 2, 3], "ypr": [0, 0, 0]', ["malformed JSON", "truncated"], None),
    (b'{"seq": 1,, }', ["malformed JSON"], None),
    (b"", ["empty payload"], None),
    (b'"hello"', ["must be an object", "str"], None),
    (b'{"xyz": [1, 2, 3], "ypr": [0, 0, 0]}', ["missing required field seq"], None),
    (b'{"seq": 2}', ["missing pose", "xyz", "T"], 2),
    (b'{"seq": 2, "xyz": [1, 2, 3]}', ["xyz given without ypr"], 2),
    (b'{"seq": 2, "ypr": [1, 2, 3]}', ["ypr given without xyz"], 2),
    (line(seq=2, xyz=[1, 2, 3], ypr=[0, 0, 0], T=IDENTITY), ["both pose forms"], 2),
    (b'{"seq": true, "T": ' + msgspec.json.encode(IDENTITY) + b"}", ["field seq", "int", "bool"],
     None),
    (b'{"seq": 1.0, "T": ' + msgspec.json.encode(IDENTITY) + b"}", ["field seq", "float"], None),
    (b'{"seq": "3", "T": ' + msgspec.json.encode(IDENTITY) + b"}", ["field seq", "str"], None),
    (line(seq=-1, T=IDENTITY), ["seq -1", "≥ 0"], None),
    (line(seq=2**64, T=IDENTITY), ["too large"], None),
    (line(seq=4, T=IDENTITY, colour="red"), ["unknown field colour"], 4),
    (line(seq=4, xyz=[1, 2], ypr=[0, 0, 0]), ["xyz must hold 3 numbers, got 2"], 4),
    (line(seq=4, xyz=[1, 2, 3], ypr=[0, 0, 0, 0]), ["ypr must hold 3 numbers, got 4"], 4),
    (line(seq=4, xyz=[1, True, 3], ypr=[0, 0, 0]), ["field xyz[1]", "bool"], 4),
    (line(seq=4, xyz=[1, "2", 3], ypr=[0, 0, 0]), ["field xyz[1]", "str"], 4),
    (b'{"seq": 4, "xyz": [1e999, 0, 0], "ypr": [0, 0, 0]}', ["xyz[0]", "out of range"], None),
    (line(seq=5, T=IDENTITY[:3]), ["T must be 4x4", "3 rows"], 5),
    (line(seq=5, T=[*IDENTITY[:3], [0, 0, 1]]), ["T must be 4x4", "row 3 has 3 entries"], 5),
    (line(seq=5, T=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
     ["not orthonormal", "1e-06"], 5),
    (line(seq=5, T=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]]), ["det < 0"], 5),
    (line(seq=5, T=[*IDENTITY[:3], [0, 0, 0.5, 1]]), ["bottom row", "0 0 0 1"], 5),
    (line(seq=5, T=[*IDENTITY[:3], [0, 0, 0, 2]]), ["bottom row"], 5),
    (line(seq=6, xyz=[1, 2, 3], ypr=[0, 0, 0], t=0.5), ["t = 0.5", "seq 6", "1 ms"], 6),
    (line(seq=6, xyz=[1, 2, 3], ypr=[0, 0, 0], t=0.6012), ["1 ms"], 6),
    (line(seq=6, xyz=[1, 2, 3], ypr=[0, 0, 0], path=""), ["path id is empty"], 6),
    (line(seq=6, xyz=[1, 2, 3], ypr=[0, 0, 0], path="x" * 129), ["129 characters", "128"], 6),
    (line(seq=6, xyz=[1, 2, 3], ypr=[0, 0, 0], path="a\tb"), ["non-printable", "U+0009"], 6),
    (line(seq=6, xyz=[1, 2, 3], ypr=[0, 0, 0], path=7), ["field path", "int"], 6),
    (line(seq=6, xyz=[1, 2, 3], ypr=[0, 0, 0], end=1), ["field end", "bool", "int"], 6),
]


@pytest.mark.parametrize(("payload", "needles", "seq"), BAD_JSON)
def test_bad_json_location_is_rejected_with_its_reason(
    payload: bytes, needles: list[str], seq: int | None
) -> None:
    rej = only(decode_payload(payload, "json"))
    assert isinstance(rej, Rejection)
    for needle in needles:
        assert needle in rej.reason
    assert "\n" not in rej.reason
    assert rej.seq == seq
    with pytest.raises(LocationError) as err:
        decode_location(payload)
    assert err.value.reason == rej.reason


BAD_MSGPACK = [
    ({"seq": 3, "xyz": [math.nan, 0.0, 0.0], "ypr": [0, 0, 0]}, ["xyz[0] is nan", "finite"]),
    ({"seq": 3, "xyz": [0, 0, 0], "ypr": [0, math.inf, 0]}, ["ypr[1] is inf"]),
    ({"seq": 3, "T": NAN_T}, ["T[0][3] is nan"]),
    ({"seq": 3, "xyz": [0, 0, 0], "ypr": [0, 0, 0], "t": math.nan}, ["t is nan"]),
    ({"seq": 3, "T": IDENTITY, "path": b"bytes"}, ["field path"]),
]


@pytest.mark.parametrize(("obj", "needles"), BAD_MSGPACK)
def test_bad_msgpack_location_is_rejected(obj: dict[str, object], needles: list[str]) -> None:
    rej = only(decode_payload(msgspec.msgpack.encode(obj), "application/msgpack"))
    assert isinstance(rej, Rejection)
    assert rej.seq == 3
    for needle in needles:
        assert needle in rej.reason


@pytest.mark.parametrize("garbage", [b"\xc1", b"\x93\x01", b"", b"\x81\x01\x02"])
def test_msgpack_garbage_is_rejected(garbage: bytes) -> None:
    rej = only(decode_payload(garbage, "msgpack"))
    assert isinstance(rej, Rejection)
    assert rej.reason


def test_payload_size_limit_names_the_size() -> None:
    payload = b" " * 2000 + line(seq=0, T=IDENTITY)
    rej = only(decode_payload(payload, "json", max_bytes=1024))
    assert isinstance(rej, Rejection)
    assert rej.index is None
    assert f"{len(payload)} bytes" in rej.reason
    assert "1024-byte limit" in rej.reason


def test_unknown_encoding_is_a_rejection_not_an_exception() -> None:
    rej = only(decode_payload(b"{}", "text/plain"))
    assert isinstance(rej, Rejection)
    assert "unsupported encoding 'text/plain'" in rej.reason


def test_deep_nesting_is_rejected() -> None:
    for enc, data in (("json", b"[" * 100_000), ("msgpack", b"\x91" * 100_000)):
        rej = only(decode_payload(data, enc))
        assert isinstance(rej, Rejection)


def test_hostile_field_names_give_short_one_line_reasons() -> None:
    for name in ("a\nb", "x" * 100_000):
        rej = only(decode_payload(line(seq=0, T=IDENTITY, **{name: 1}), "json"))
        assert isinstance(rej, Rejection)
        assert rej.reason.startswith("unknown field ")
        assert "\n" not in rej.reason
        assert len(rej.reason) < 500


def test_t_within_one_ms_is_accepted_and_dt_is_a_parameter() -> None:
    assert decode_location(line(seq=6, T=IDENTITY, t=0.6009)).t == 0.6009
    assert decode_location(line(seq=6, T=IDENTITY, t=3.0), dt=0.5).t == 3.0
    with pytest.raises(LocationError, match="1 ms"):
        decode_location(line(seq=6, T=IDENTITY, t=0.6), dt=0.5)
    with pytest.raises(ValueError, match="dt"):
        decode_location(line(seq=6, T=IDENTITY), dt=0.0)


def test_path_of_128_printable_characters_is_accepted() -> None:
    assert decode_location(line(seq=0, T=IDENTITY, path="é a" * 42 + "zz")).path is not None


def test_decode_location_takes_mappings_and_structs() -> None:
    assert decode_location({"seq": 0, "T": IDENTITY}).T == IDENTITY
    with pytest.raises(LocationError, match="field seq"):
        decode_location({"seq": True, "T": IDENTITY})
    with pytest.raises(LocationError, match="missing pose") as err:
        decode_location(Location(seq=9))
    assert err.value.seq == 9


def test_batch_with_one_bad_element_keeps_the_others() -> None:
    good = [loc(0), loc(1, 5.0), loc(3, 7.0)]
    payload = b"[" + b",".join([
        encode_location(good[0]), encode_location(good[1]), b'{"seq": 2, "xyz": [1, 2]}',
        encode_location(good[2]), b"42",
    ]) + b"]"
    items = decode_payload(payload, "json")
    assert items[:2] == good[:2]
    assert items[3] == good[2]
    assert isinstance(items[2], Rejection)
    assert (items[2].index, items[2].seq) == (2, 2)
    assert "ypr" in items[2].reason
    assert isinstance(items[4], Rejection)
    assert items[4].index == 4


def test_msgpack_batch_with_nan_element_keeps_the_others() -> None:
    bad = {"seq": 1, "xyz": [0, math.nan, 0], "ypr": [0, 0, 0], "path": "p"}
    payload = msgspec.msgpack.encode([loc(0, path="p"), bad, loc(2, path="p")])
    items = decode_payload(payload, "msgpack")
    assert [type(x) for x in items] == [Location, Rejection, Location]
    rej = items[1]
    assert isinstance(rej, Rejection)
    assert (rej.index, rej.seq, rej.path) == (1, 1, "p")


def test_malformed_batch_rejects_the_whole_payload() -> None:
    rej = only(decode_payload(b'[{"seq": 0, "T": [NaN]}, {"seq": 1}]', "json"))
    assert isinstance(rej, Rejection)
    assert rej.index is None
    assert "NaN" in rej.reason
    assert decode_payload(b"[]", "json") == []


def test_encode_payload_round_trips() -> None:
    locs = [loc(0), Location(seq=1, T=IDENTITY, end=True)]
    for enc in ("json", "msgpack"):
        assert decode_payload(encode_payload(locs, enc), enc) == locs


# --------------------------------------------------------------------------------------------
# Hypothesis: fuzzing and exact round trips

finite = st.floats(allow_nan=False, allow_infinity=False)
angle_deg = st.floats(-720.0, 720.0, allow_nan=False)
path_ids = st.text(
    alphabet=st.characters(codec="utf-8", exclude_categories=("C", "Z"), include_characters=" "),
    min_size=1, max_size=128,
).filter(str.isprintable)


@st.composite
def valid_locations(draw: st.DrawFn) -> Location:
    seq = draw(st.integers(0, MAX_SEQ) | st.integers(0, 10_000))
    path = draw(st.none() | path_ids)
    end = draw(st.booleans())
    t = draw(st.none() | st.floats(-9e-4, 9e-4).map(lambda u: seq * DEFAULT_DT + u))
    if draw(st.booleans()):
        xyz = draw(st.lists(finite, min_size=3, max_size=3))
        ypr = draw(st.lists(finite, min_size=3, max_size=3))
        return Location(seq=seq, xyz=xyz, ypr=ypr, path=path, end=end, t=t)
    ypr = draw(st.lists(angle_deg, min_size=3, max_size=3))
    xyz = draw(st.lists(finite, min_size=3, max_size=3))
    T = transform(ypr_to_matrix(np.radians(ypr)), xyz).tolist()
    return Location(seq=seq, T=T, path=path, end=end, t=t)


@settings(max_examples=300, deadline=None)
@given(valid_locations(), st.sampled_from(["json", "msgpack"]))
def test_valid_location_survives_encode_decode_exactly(loc_: Location, enc: str) -> None:
    assert location_error(loc_) is None
    data = encode_location(loc_, enc)
    back = decode_location(data, encoding=enc)
    assert back == loc_
    assert encode_location(back, enc) == data  # bit-exact, -0.0 included


def check_items(items: list[Location | Rejection]) -> None:
    for item in items:
        if isinstance(item, Location):
            assert location_error(item) is None
        else:
            assert isinstance(item, Rejection)
            assert item.reason
            assert "\n" not in item.reason


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=300), st.sampled_from(["json", "msgpack"]))
def test_decode_payload_never_raises_on_bytes(data: bytes, enc: str) -> None:
    check_items(decode_payload(data, enc))


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
    lambda kids: st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=4), kids,
                                                              max_size=4),
    max_leaves=20,
)
field_values = {
    "seq": st.integers(-3, 2**65) | json_values,
    "xyz": st.lists(st.floats() | st.integers(), max_size=4) | json_values,
    "ypr": st.lists(st.floats(), max_size=4) | json_values,
    "T": st.lists(st.lists(st.floats(-2, 2) | st.sampled_from([0.0, 1.0]), min_size=3,
                           max_size=5), min_size=3, max_size=5) | json_values,
    "path": path_ids | st.text(max_size=3) | json_values,
    "end": st.booleans() | json_values,
    "t": st.floats() | json_values,
}
location_like = st.fixed_dictionaries(
    {}, optional={k: v for k, v in field_values.items()}  # noqa: C416
) | json_values


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(location_like, max_size=4) | location_like, st.sampled_from(["json", "msgpack"]))
def test_decode_payload_never_raises_on_location_like_values(obj: object, enc: str) -> None:
    try:
        data = msgspec.json.encode(obj) if enc == "json" else msgspec.msgpack.encode(obj)
    except OverflowError:  # an int msgpack cannot carry
        return
    check_items(decode_payload(data, enc))


# --------------------------------------------------------------------------------------------
# Files


def test_write_read_round_trip(tmp_path: Path) -> None:
    T = transform(rot_z(0.3), [1 / 3, -2.5e-7, 1e5]).tolist()
    locs = [
        Location(seq=0, xyz=[0.1, 0.2, 0.30000000000000004], ypr=[1e-300, 100.0, -0.0],
                 path="scan-1", t=0.0),
        Location(seq=1, T=T, path="scan-1", t=0.1),
        Location(seq=2, xyz=[1.0, 2.0, 3.0], ypr=[0.0, 0.0, 0.0], end=True),
    ]
    f = tmp_path / "path.jsonl"
    write_toolpath(f, locs, dt=0.1)
    text = f.read_text()
    assert text.count("\n") == 3
    assert text.splitlines()[2] == '{"seq":2,"xyz":[1.0,2.0,3.0],"ypr":[0.0,0.0,0.0],"end":true}'
    tp = read_toolpath(f, dt=0.1)
    assert tp.locations == locs
    assert tp.path_id == "scan-1"
    assert tp.dt == 0.1
    assert len(tp) == 3
    np.testing.assert_array_equal(tp.poses, poses_array(locs))
    assert not list(tmp_path.glob(".*tmp*"))


def test_read_from_open_files_text_and_binary() -> None:
    locs = [loc(0), loc(1, 2.0)]
    buf = io.BytesIO()
    write_toolpath(buf, locs)
    assert read_toolpath(io.BytesIO(buf.getvalue()), dt=0.1).locations == locs
    sbuf = io.StringIO()
    write_toolpath(sbuf, locs)
    assert read_toolpath(io.StringIO(sbuf.getvalue() + "\n\n  \n"), dt=0.1).locations == locs
    crlf = buf.getvalue().replace(b"\n", b"\r\n")
    assert read_toolpath(io.BytesIO(b"\xef\xbb\xbf" + crlf), dt=0.1).locations == locs


def file_of(*lines: bytes | str) -> io.BytesIO:
    data = b"\n".join(x.encode() if isinstance(x, str) else x for x in lines) + b"\n"
    f = io.BytesIO(data)
    f.name = "scan.jsonl"  # type: ignore[misc]
    return f


L0, L1, L2, L3 = (encode_location(loc(k)) for k in range(4))
BAD_FILES = [
    # lines, line number, reason substrings
    ((L0, L1, b'{"seq": 2, "xyz": [NaN, 0, 0], "ypr": [0, 0, 0]}', L3), 3, ["NaN"]),
    ((L0, L1, L1, L2), 3, ["seq 1 repeats"]),
    ((L0, L1, L2, L0), 4, ["seq 0 goes back after 2"]),
    ((L0, L1, L3), 3, ["seq 3 jumps after 1", "seq 2 missing"]),
    ((L1, L2), 1, ["first location has seq 1", "starts at seq 0"]),
    ((L0, b"", L1), 2, ["blank line inside the file"]),
    ((L0, b"   ", b"", L1), 2, ["blank line"]),
    ((L0, encode_location(loc(1, end=True)), L2), 3, ["after the end", "line 2"]),
    ((encode_location(loc(0, path="a")), encode_location(loc(1, path="b"))), 2,
     ["path id 'b'", "'a'", "one path"]),
    ((L0, encode_location(loc(1, path="b"))), 2, ["path id 'b'", "gives no path id"]),
    ((L0, b"[" + L1 + b"]"), 2, ["must be an object", "array"]),
    ((L0, L1, encode_location(loc(2, t=5.0))), 3, ["t = 5.0", "1 ms"]),
    ((L0, b'{"seq": 1, "T": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,0]]}'), 2, ["bottom row"]),
]


@pytest.mark.parametrize(("lines", "lineno", "needles"), BAD_FILES)
def test_read_toolpath_stops_at_the_first_bad_line(
    lines: tuple[bytes, ...], lineno: int, needles: list[str]
) -> None:
    with pytest.raises(ToolpathError) as err:
        read_toolpath(file_of(*lines), dt=0.1)
    assert err.value.line == lineno
    assert err.value.file == "scan.jsonl"
    for needle in needles:
        assert needle in err.value.reason
    text = str(err.value)
    assert text.startswith(f"scan.jsonl:{lineno}: ")
    assert "\n" not in text


def test_path_without_id_after_named_ones_is_fine() -> None:
    tp = read_toolpath(file_of(encode_location(loc(0, path="a")), L1), dt=0.1)
    assert tp.path_id == "a"


def test_empty_file_is_an_error(tmp_path: Path) -> None:
    f = tmp_path / "empty.jsonl"
    f.write_bytes(b"\n\n")
    with pytest.raises(ToolpathError, match=r"empty\.jsonl:1: no locations"):
        read_toolpath(f, dt=0.1)


def test_iter_toolpath_lines_reports_every_bad_line_once() -> None:
    # line 5's seq cannot be read: it counts as seq 3, so line 6 (seq 4) follows on.
    lines = (L0, b'{"seq": 1}', L2, L2, b"not json", encode_location(loc(4)), L0)
    items = list(iter_toolpath_lines(file_of(*lines)))
    got = [(x.index, x.reason) for x in items if isinstance(x, Rejection)]
    assert [i for i, _ in got] == [2, 4, 5, 7]
    assert "missing pose" in got[0][1]
    assert "seq 2 repeats" in got[1][1]
    assert "malformed JSON" in got[2][1]
    assert "goes back after 4" in got[3][1]
    assert [x.seq for x in items if isinstance(x, Location)] == [0, 2, 4]


def test_line_over_the_limit_is_rejected_without_reading_it_whole() -> None:
    f = file_of(L0, b'{"seq": 1, "path": "' + b"x" * 5000 + b'"}', L2)
    items = list(iter_toolpath_lines(f, max_line_bytes=1000))
    rej = items[1]
    assert isinstance(rej, Rejection)
    assert rej.index == 2
    assert "over the 1000-byte limit" in rej.reason
    assert isinstance(items[2], Location)


def test_write_toolpath_refuses_bad_locations_and_writes_nothing(tmp_path: Path) -> None:
    f = tmp_path / "out.jsonl"
    with pytest.raises(ToolpathError, match=r"out\.jsonl:2: seq 2 jumps after 0"):
        write_toolpath(f, [loc(0), loc(2)])
    with pytest.raises(ToolpathError, match="missing pose"):
        write_toolpath(f, [Location(seq=0)])
    with pytest.raises(ToolpathError, match="1 ms"):
        write_toolpath(f, [loc(0, t=1.0)], dt=0.1)
    with pytest.raises(ToolpathError, match="no locations"):
        write_toolpath(f, [])
    assert not f.exists()
    assert not list(tmp_path.iterdir())


def test_write_toolpath_accepts_numpy_numbers(tmp_path: Path) -> None:
    f = tmp_path / "np.jsonl"
    write_toolpath(f, [Location(seq=0, xyz=list(np.array([0.1, 2.0, 3.0])), ypr=[0.0, 0.0, 0.0])])
    assert read_toolpath(f, dt=0.1).locations[0].xyz == [0.1, 2.0, 3.0]


# --------------------------------------------------------------------------------------------
# PathAssembler


def kinds(events: list) -> list[str]:
    return [e.kind for e in events]


def test_assembler_accepts_in_order_and_ends() -> None:
    asm = PathAssembler()
    assert kinds(asm.feed(loc(0, path="p"))) == [PATH_START]
    assert asm.feed(loc(1, 1.0)) == []
    ev = asm.feed(loc(2, 2.0, end=True))
    assert kinds(ev) == [PATH_END]
    assert ev[0].seq == 2
    assert ev[0].path == "p"
    assert asm.ended
    assert asm.path_id == "p"
    assert asm.poses.shape == (3, 4, 4)
    np.testing.assert_allclose(asm.poses[:, 0, 3], [0.0, 1.0, 2.0])
    assert asm.measured.tolist() == [True, True, True]
    with pytest.raises(ValueError, match="read-only"):
        asm.poses[0, 0, 0] = 5.0


def test_assembler_rejects_repeat_and_go_back_and_keeps_what_it_has() -> None:
    asm = PathAssembler()
    for k in range(8):
        asm.feed(loc(k, float(k)))
    asm.feed(loc(5, 99.0))  # goes back
    ev = asm.feed(loc(7, 99.0))
    assert kinds(ev) == [REJECTED]
    assert ev[0].reason == "seq 7 repeats"
    assert ev[0].seq == 7
    ev = asm.feed(loc(3, 99.0))
    assert ev[0].reason == "seq 3 goes back after 7"
    assert len(asm) == 8
    np.testing.assert_allclose(asm.poses[:, 0, 3], np.arange(8.0))
    assert asm.locations == [loc(k, float(k)) for k in range(8)]


def test_assembler_jump_keeps_not_measured_slots_interpolated_halfway() -> None:
    asm = PathAssembler()
    asm.feed(Location(seq=0, xyz=[0.0, 0.0, 0.0], ypr=[0.0, 0.0, 0.0]))
    ev = asm.feed(Location(seq=2, xyz=[10.0, 20.0, 30.0], ypr=[90.0, 0.0, 0.0]))
    assert kinds(ev) == [NOT_MEASURED]
    assert (ev[0].seq, ev[0].seq_last) == (1, 1)
    assert "seq 1 not measured" in ev[0].reason
    assert asm.locations[1] is None
    assert asm.measured.tolist() == [True, False, True]
    halfway = transform(rot_z(math.radians(45.0)), [5.0, 10.0, 15.0])
    np.testing.assert_allclose(asm.poses[1], halfway, atol=1e-12)


def test_assembler_longer_jump_interpolates_each_slot() -> None:
    asm = PathAssembler()
    for k in range(7):
        asm.feed(loc(k, float(k)))
    ev = asm.feed(loc(9, 9.0, yaw=60.0))
    assert kinds(ev) == [NOT_MEASURED]
    assert (ev[0].seq, ev[0].seq_last) == (7, 8)
    assert "seqs 7–8" in ev[0].reason
    assert "jump from 6 to 9" in ev[0].reason
    T6, T9 = pose_matrix(loc(6, 6.0)), pose_matrix(loc(9, 9.0, yaw=60.0))
    np.testing.assert_allclose(asm.poses[7:9], interpolate(T6, T9, np.array([1 / 3, 2 / 3])))
    assert asm.feed(loc(10, 10.0)) == []


def test_rejected_next_sample_is_held_then_interpolated() -> None:
    asm = PathAssembler()
    asm.feed(loc(0, 0.0))
    asm.feed(loc(1, 1.0))
    rej = only(decode_payload(b'{"seq": 2, "xyz": [NaN]}', "json"))
    assert isinstance(rej, Rejection)
    assert kinds(asm.feed_rejection(rej)) == [REJECTED]  # seq unreadable: nothing kept yet
    rej = only(decode_payload(b'{"seq": 2, "xyz": [1, 2]}', "json"))
    assert isinstance(rej, Rejection)
    ev = asm.feed_rejection(rej)
    assert kinds(ev) == [REJECTED, NOT_MEASURED]
    assert len(asm) == 3
    np.testing.assert_allclose(asm.poses[2], asm.poses[1])  # held at the last known pose
    assert asm.feed(loc(3, 3.0)) == []
    np.testing.assert_allclose(asm.poses[2, 0, 3], 2.0)  # updated by the next arrival
    assert asm.measured.tolist() == [True, True, False, True]
    ev = asm.feed(loc(2, 2.0))
    assert kinds(ev) == [REJECTED]
    assert "not measured" in ev[0].reason


def test_rejection_far_ahead_is_not_trusted() -> None:
    asm = PathAssembler()
    asm.feed(loc(0))
    assert kinds(asm.feed_rejection(Rejection(0, 5000, "bad T"))) == [REJECTED]
    assert len(asm) == 1
    assert asm.feed(loc(1)) == []


def test_new_path_id_cuts_the_unfinished_one() -> None:
    asm = PathAssembler()
    for k in range(4):
        asm.feed(loc(k, path="a"))
    ev = asm.feed(loc(0, 5.0, path="b"))
    assert kinds(ev) == [PATH_CUT, PATH_START]
    assert (ev[0].seq, ev[0].path) == (3, "a")
    assert "cut at seq 3" in ev[0].reason
    assert (ev[1].seq, ev[1].path) == (0, "b")
    assert asm.path_id == "b"
    assert len(asm) == 1
    (old,) = asm.take_finished()
    assert old.path_id == "a"
    assert not old.ended
    assert len(old.locations) == 4
    assert old.poses.shape == (4, 4, 4)
    assert asm.take_finished() == []


def test_seq_zero_after_end_starts_a_new_path() -> None:
    asm = PathAssembler()
    asm.feed(loc(0))
    asm.feed(loc(1, end=True))
    ev = asm.feed(loc(2))
    assert kinds(ev) == [REJECTED]
    assert "already ended at seq 1" in ev[0].reason
    ev = asm.feed(loc(0, 3.0))
    assert kinds(ev) == [PATH_START]  # an ended path is not reported cut
    assert not asm.ended
    (old,) = asm.take_finished()
    assert old.ended


def test_path_starting_late_holds_the_first_pose_before_it() -> None:
    asm = PathAssembler()
    ev = asm.feed(loc(3, 7.0, path="late"))
    assert kinds(ev) == [PATH_START, NOT_MEASURED]
    assert (ev[1].seq, ev[1].seq_last) == (0, 2)
    np.testing.assert_allclose(asm.poses[:, 0, 3], [7.0, 7.0, 7.0, 7.0])
    assert asm.locations[:3] == [None, None, None]


def test_jump_over_max_gap_is_rejected() -> None:
    asm = PathAssembler(max_gap=10)
    asm.feed(loc(0))
    ev = asm.feed(loc(100))
    assert kinds(ev) == [REJECTED]
    assert "over the 10-slot limit" in ev[0].reason
    assert len(asm) == 1
    assert kinds(PathAssembler(max_gap=10).feed(loc(11))) == [REJECTED]


def test_assembler_revalidates_and_feeds_payloads() -> None:
    asm = PathAssembler(dt=0.1)
    ev = asm.feed(Location(seq=0, xyz=[0.0, 0.0, 0.0]))
    assert kinds(ev) == [REJECTED]
    assert not asm.started
    items = decode_payload(encode_payload([loc(0), loc(1), loc(1), loc(4)]), "json")
    ev = asm.feed_payload(items)
    assert kinds(ev) == [PATH_START, REJECTED, NOT_MEASURED]
    assert asm.measured.tolist() == [True, True, False, False, True]


def test_mark_not_measured_holds_until_the_next_location() -> None:
    asm = PathAssembler()
    assert asm.mark_not_measured(3) == []  # nothing to hold yet
    asm.feed(loc(0, 0.0))
    ev = asm.mark_not_measured(2, "stream stalled")
    assert kinds(ev) == [NOT_MEASURED]
    assert "stream stalled" in ev[0].reason
    np.testing.assert_allclose(asm.poses[1:, 0, 3], [0.0, 0.0])
    asm.feed(loc(3, 3.0))
    np.testing.assert_allclose(asm.poses[:, 0, 3], [0.0, 1.0, 2.0, 3.0])


def test_assembler_grows_past_its_initial_capacity() -> None:
    asm = PathAssembler()
    for k in range(300):
        asm.feed(loc(k, float(k)))
    np.testing.assert_allclose(asm.poses[:, 0, 3], np.arange(300.0))
    assert asm.snapshot().measured.all()
