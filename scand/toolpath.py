"""Toolpath locations: the wire/file struct, decoding and validation, sequencing, JSON Lines files.

A *location* (SPEC section 2) is one probe pose ``T_L`` in the workpiece frame W, given either as
``xyz`` (mm) + Adept ``ypr`` (deg, ``R = Rz(yaw)·Ry(pitch)·Rz(roll)``) or as a 4x4 homogeneous
matrix ``T`` (mm), numbered by ``seq`` (one location every Δt seconds, counting from 0 within a
path).

One validation routine serves both callers:

- the stream (Zenoh ``toolpath`` key): :func:`decode_payload` turns one payload (one location or
  an array of them, JSON or msgpack) into ``Location`` / :class:`Rejection` items, never raising;
  :class:`PathAssembler` then keeps the growing path, reporting repeats, go-backs and gaps as
  :class:`Event` records and keeping missing seqs as "not measured" slots;
- the file (JSON Lines, one path): :func:`iter_toolpath_lines` yields every line's result,
  :func:`read_toolpath` stops at the first bad line with a :class:`ToolpathError`.

Units at this module's interface are mm, deg and s, as on the wire; :func:`pose_matrix` and
:func:`poses_array` return transforms in mm with rotations as matrices (no angles).
"""

from __future__ import annotations

import io
import math
import os
import re
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Final, Literal

import msgspec
import numpy as np

from scand.geometry import (
    RIGID_TOL,
    FloatArray,
    interpolate,
    matrix_to_ypr,
    rigidity_error,
    transform,
    ypr_to_matrix,
)

__all__ = [
    "DEFAULT_DT",
    "DEFAULT_KEEP_FINISHED",
    "DEFAULT_MAX_GAP",
    "MAX_PAYLOAD_BYTES",
    "MAX_SEQ",
    "NOT_MEASURED",
    "PATH_CUT",
    "PATH_END",
    "PATH_ID_MAX_LEN",
    "PATH_START",
    "REJECTED",
    "T_TOLERANCE_S",
    "Event",
    "Location",
    "LocationError",
    "PathAssembler",
    "PathSnapshot",
    "Rejection",
    "Toolpath",
    "ToolpathError",
    "decode_location",
    "decode_payload",
    "encode_location",
    "encode_payload",
    "iter_toolpath_lines",
    "location_error",
    "make_location",
    "normalize_encoding",
    "pose_matrix",
    "poses_array",
    "read_toolpath",
    "write_toolpath",
]

#: Default time step Δt (s) between consecutive locations (SPEC section 1).
DEFAULT_DT: Final = 0.1
#: Default limit on one stream payload or one file line (bytes): 16 MiB.
MAX_PAYLOAD_BYTES: Final = 16 * 1024 * 1024
#: Largest accepted ``seq`` (it must fit a msgpack / int64 integer).
MAX_SEQ: Final = 2**63 - 1
#: Longest accepted ``path`` id (characters).
PATH_ID_MAX_LEN: Final = 128
#: How far ``t`` (s) may be from ``seq · Δt``.
T_TOLERANCE_S: Final = 1e-3
#: Default bound on a stream's seq jump (slots); a bigger jump is rejected, not filled.
DEFAULT_MAX_GAP: Final = 10_000
#: Default number of replaced paths a :class:`PathAssembler` holds for :meth:`take_finished`.
DEFAULT_KEEP_FINISHED: Final = 1

#: Event kinds emitted by :class:`PathAssembler`.
REJECTED: Final = "rejected"
NOT_MEASURED: Final = "not_measured"
PATH_START: Final = "path_start"
PATH_END: Final = "path_end"
PATH_CUT: Final = "path_cut"

Encoding = Literal["json", "msgpack"]


# --------------------------------------------------------------------------------------------
# The struct and the small records


class Location(msgspec.Struct, forbid_unknown_fields=True, omit_defaults=True):
    """One probe location ``T_L`` in the workpiece frame W (SPEC section 2), as on the wire.

    Exactly one pose form is given: ``xyz`` + ``ypr``, or ``T``. Treat instances as immutable;
    a decoded one has passed :func:`location_error`, a hand-built one has not.
    """

    seq: int  #: index in the path, 0, 1, 2, … one every Δt
    xyz: list[float] | None = None  #: position (mm) in W
    ypr: list[float] | None = None  #: Adept yaw, pitch, roll (deg): Rz(y)·Ry(p)·Rz(r)
    T: list[list[float]] | None = None  #: 4x4 homogeneous transform, W ← probe (mm)
    path: str | None = None  #: path id; absent = the current path
    end: bool = False  #: true on the path's last location
    t: float | None = None  #: seconds from the path's start; must equal seq·Δt to 1 ms


class Rejection(msgspec.Struct, frozen=True):
    """A location (or a whole payload) that failed decoding or validation.

    ``index`` is the 0-based position in a stream batch (0 for a single-location payload) or
    the 1-based line number in a file; ``None`` when the whole payload was rejected before it
    could be split (too big, malformed array, unknown encoding). ``seq`` and ``path`` are
    filled when they could be read and are themselves valid.
    """

    index: int | None
    seq: int | None
    reason: str  #: one human sentence: which field, what was wrong
    path: str | None = None


class Event(msgspec.Struct, frozen=True):
    """What :class:`PathAssembler` reports (SPEC section 4 ``events`` shape).

    ``kind`` is one of ``rejected``, ``not_measured``, ``path_start``, ``path_end``,
    ``path_cut``. ``seq`` is the seq concerned (the first missing one for ``not_measured``,
    the last one received for ``path_cut``); ``seq_last`` closes a ``not_measured`` range
    (inclusive).
    """

    kind: str
    seq: int | None
    reason: str
    path: str | None = None
    seq_last: int | None = None


class LocationError(ValueError):
    """Raised by :func:`decode_location` for bad input; ``reason`` is one human sentence."""

    def __init__(self, reason: str, *, seq: int | None = None, path: str | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.seq = seq
        self.path = path


class ToolpathError(ValueError):
    """A toolpath file is bad: ``str()`` is the one line ``"{file}:{line}: {reason}"``."""

    def __init__(self, *, file: str, line: int, reason: str) -> None:
        self.file = file
        self.line = line
        self.reason = reason
        super().__init__(f"{file}:{line}: {reason}")


# --------------------------------------------------------------------------------------------
# Validation of one decoded location


def location_error(loc: Location, *, dt: float | None = DEFAULT_DT) -> str | None:
    """Why ``loc`` is not a valid location, or ``None`` when it is.

    Checks seq range, the pose (exactly one form; finite numbers; ``T`` rigid with bottom row
    ``0 0 0 1``), the path id and, when ``dt`` (s) is given, ``|t − seq·Δt| ≤ 1 ms``.
    Field types are assumed right (msgspec checked them when decoding).
    """
    return (
        _seq_error(loc.seq)
        or _pose_error(loc)
        or _path_error(loc.path)
        or _time_error(loc.t, loc.seq, dt)
    )


def _seq_error(seq: object) -> str | None:
    if not isinstance(seq, int) or isinstance(seq, bool):
        return f"seq must be an integer, got {type(seq).__name__}"
    if seq < 0:
        return f"seq {seq} is negative; seq must be ≥ 0"
    if seq > MAX_SEQ:
        return f"seq {seq} is too large (at most 2**63 − 1)"
    return None


def _pose_error(loc: Location) -> str | None:
    has_xyz, has_ypr, has_T = loc.xyz is not None, loc.ypr is not None, loc.T is not None
    if has_T and (has_xyz or has_ypr):
        return "both pose forms given (xyz/ypr and T); give exactly one"
    if has_T:
        return _matrix_error(loc.T)
    if not has_xyz and not has_ypr:
        return "missing pose: give xyz (mm) and ypr (deg), or T"
    if not has_ypr:
        return "xyz given without ypr; give both, or T"
    if not has_xyz:
        return "ypr given without xyz; give both, or T"
    return _vector_error("xyz", loc.xyz) or _vector_error("ypr", loc.ypr)


def _vector_error(name: str, v: Sequence[float] | None) -> str | None:
    assert v is not None
    if len(v) != 3:
        return f"{name} must hold 3 numbers, got {len(v)}"
    for i, x in enumerate(v):
        if not math.isfinite(x):
            return f"{name}[{i}] is {x!r}; every number must be finite"
    return None


def _matrix_error(T: Sequence[Sequence[float]] | None) -> str | None:
    assert T is not None
    if len(T) != 4:
        return f"T must be 4x4, got {len(T)} rows"
    for i, row in enumerate(T):
        if len(row) != 4:
            return f"T must be 4x4, row {i} has {len(row)} entries"
        for j, x in enumerate(row):
            if not math.isfinite(x):
                return f"T[{i}][{j}] is {x!r}; every number must be finite"
    if _plainly_rigid(T):
        return None
    why = rigidity_error(T)
    return None if why is None else f"T is not a rigid transform: {why}"


def _plainly_rigid(T: Sequence[Sequence[float]]) -> bool:
    """True when the (finite, 4x4) ``T`` passes :func:`~scand.geometry.rigidity_error`'s
    checks, computed on plain floats (a few µs; numpy on 3x3 arrays costs ten times that,
    and a batch of 100 000 locations is checked one by one). False means "not sure": the
    caller asks ``rigidity_error`` for the verdict and its reason."""
    if list(T[3]) != [0.0, 0.0, 0.0, 1.0]:
        return False
    (a, b, c, _), (d, e, f, _), (g, h, i, _) = T[0], T[1], T[2]
    # RᵀR − I, entry by entry (columns of R: (a d g), (b e h), (c f i))
    err = max(abs(a * a + d * d + g * g - 1.0), abs(b * b + e * e + h * h - 1.0),
              abs(c * c + f * f + i * i - 1.0), abs(a * b + d * e + g * h),
              abs(a * c + d * f + g * i), abs(b * c + e * f + h * i))
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return err <= RIGID_TOL * 0.5 and det > 0.0


def _path_error(path: str | None) -> str | None:
    if path is None:
        return None
    if not path:
        return "path id is empty; give a non-empty string or leave path out"
    if len(path) > PATH_ID_MAX_LEN:
        return f"path id is {len(path)} characters long, at most {PATH_ID_MAX_LEN}"
    for i, ch in enumerate(path):
        if not ch.isprintable():
            return f"path id has a non-printable character U+{ord(ch):04X} at position {i}"
    return None


def _time_error(t: float | None, seq: int, dt: float | None) -> str | None:
    if t is None:
        return None
    if not math.isfinite(t):
        return f"t is {t!r}; every number must be finite"
    if dt is None:
        return None
    expected = seq * dt
    if abs(t - expected) > T_TOLERANCE_S + 1e-9:
        return (
            f"t = {t!r} s but seq {seq} · Δt {dt!r} s = {expected:.6g} s; "
            "they must agree to 1 ms"
        )
    return None


def _check_dt(dt: float | None) -> None:
    if dt is not None and not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")


# --------------------------------------------------------------------------------------------
# Decoding


_JSON_ALIASES = {"json", "application/json", "text/json"}
_MSGPACK_ALIASES = {"msgpack", "application/msgpack", "application/x-msgpack"}


def normalize_encoding(encoding: str) -> Encoding | None:
    """``"json"`` / ``"msgpack"`` for a short name or a Zenoh/MIME encoding string
    (``application/json``, ``application/msgpack``, parameters after ``;`` ignored), else
    ``None``."""
    base = str(encoding).split(";", 1)[0].strip().lower()
    if base in _JSON_ALIASES:
        return "json"
    if base in _MSGPACK_ALIASES:
        return "msgpack"
    return None


class _Codec:
    """The msgspec decoders of one encoding (built once; decoders are reusable)."""

    def __init__(self, module: Any, label: str,
                 object_start: Callable[[bytes], bool]) -> None:
        self.label = label
        self.location = module.Decoder(Location)
        self.batch = module.Decoder(list[msgspec.Raw])
        self.any = module.Decoder()
        self.object_start = object_start


def _json_object_start(data: bytes) -> bool:
    """Whether JSON ``data``'s first value opens an object (``{`` after whitespace)."""
    for byte in data:
        if byte not in b" \t\n\r":
            return byte == 0x7B
    return False


def _msgpack_object_start(data: bytes) -> bool:
    """Whether msgpack ``data`` starts with a fixmap (a map of at most 15 keys)."""
    return bool(data) and 0x80 <= data[0] <= 0x8F


_CODECS: dict[str, _Codec] = {
    "json": _Codec(msgspec.json, "JSON", _json_object_start),
    "msgpack": _Codec(msgspec.msgpack, "msgpack", _msgpack_object_start),
}

_NONFINITE_TOKENS = (b"NaN", b"nan", b"Infinity", b"infinity", b"inf", b"Inf")
_BYTE_POS = re.compile(r"\(byte (\d+)\)")
_AT_PATH = re.compile(r"^(?P<body>.*) - at `\$(?P<where>[^`]*)`$")
_BACKTICKS = re.compile(r"`([^`]*)`")
_FIELDS = ", ".join(Location.__struct_fields__)


_REASON_MAX_CHARS = 300


def _one_line(text: str) -> str:
    """``text`` as one printable line of at most 300 characters (input can be hostile)."""
    out = "".join(c if c.isprintable() else f"\\u{ord(c):04x}" for c in text[: _REASON_MAX_CHARS])
    return out + "…" if len(text) > _REASON_MAX_CHARS else out


def _malformed_reason(err: msgspec.DecodeError, data: bytes, codec: _Codec) -> str:
    """A reason for a syntax error, saying so when JSON holds a bare NaN/Infinity token."""
    msg = _one_line(str(err))
    if not (data.strip() if codec.label == "JSON" else data):
        return f"empty payload: no {codec.label} value"
    if codec.label == "JSON":
        m = _BYTE_POS.search(msg)
        if m is not None:
            pos = int(m.group(1))
            for token in _NONFINITE_TOKENS:
                if data.startswith(token, pos):
                    sign = data[pos - 1 : pos] if pos > 0 and data[pos - 1 : pos] in b"+-" else b""
                    word = (sign + token).decode()
                    return (  # the byte where the token starts, its sign included
                        f"malformed JSON: bare {word} token at byte {pos - len(sign)}; JSON has "
                        "no NaN or Infinity, every number must be finite"
                    )
    return f"malformed {codec.label}: {msg}"


def _validation_reason(err: msgspec.ValidationError) -> str:
    """msgspec's type error rewritten as a sentence that names the field."""
    msg = _one_line(str(err))
    if msg.startswith("Object missing required field"):
        return "missing required field " + _BACKTICKS.sub(r"\1", msg.split("field", 1)[1].strip())
    if msg.startswith("Object contains unknown field"):
        name = _BACKTICKS.sub(r"\1", msg.split("field", 1)[1].split(" - at", 1)[0].strip())
        return f"unknown field {name} (a location has only: {_FIELDS})"
    if " - at `key` in " in msg:
        return "a location's keys must be field names (strings)"
    m = _AT_PATH.match(msg)
    body = _BACKTICKS.sub(r"\1", m.group("body") if m else msg)
    body = body[:1].lower() + body[1:]
    if m is None:
        if body.startswith("expected object"):
            return f"a location must be an object (a map of fields), {body.split(', ', 1)[-1]}"
        return f"invalid location: {body}"
    if body == "number out of range":
        body += " (too large for a float)"
    return f"field {m.group('where').lstrip('.')}: {body}"


def _peek(obj: Any) -> tuple[int | None, str | None]:
    """The seq and path id of a rejected location's decoded object, when valid."""
    if not isinstance(obj, dict):
        return None, None
    seq, path = obj.get("seq"), obj.get("path")
    return (
        seq if _seq_error(seq) is None else None,
        path if isinstance(path, str) and _path_error(path) is None else None,
    )


def _peek_raw(data: bytes, codec: _Codec) -> tuple[int | None, str | None]:
    try:
        return _peek(codec.any.decode(data))
    except (msgspec.MsgspecError, RecursionError):
        return None, None


def _as_bytes(data: bytes | bytearray | memoryview | str | msgspec.Raw) -> bytes:
    if isinstance(data, str):
        return data.encode("utf-8", "surrogatepass")
    return data if isinstance(data, bytes) else bytes(memoryview(data))


Input = bytes | bytearray | memoryview | str | msgspec.Raw


def decode_location(
    obj_or_bytes: Input | dict[str, Any] | Location,
    *,
    encoding: str = "json",
    dt: float | None = DEFAULT_DT,
    max_bytes: int = MAX_PAYLOAD_BYTES,
) -> Location:
    """Decode and validate one location.

    ``obj_or_bytes`` is encoded bytes/str (``encoding`` ``"json"`` or ``"msgpack"``, or their
    MIME names), a ``msgspec.Raw``, an already-decoded mapping, or a :class:`Location` (then
    only validated). ``dt`` (s) is the time step the ``t`` field is checked against (``None``
    skips that check). Raises :class:`LocationError` with a one-sentence ``reason``.
    """
    _check_dt(dt)
    if isinstance(obj_or_bytes, Location):
        return _validated(obj_or_bytes, dt)
    if isinstance(obj_or_bytes, dict):
        try:
            loc = msgspec.convert(obj_or_bytes, Location)
        except msgspec.ValidationError as err:
            seq, path = _peek(obj_or_bytes)
            raise LocationError(_validation_reason(err), seq=seq, path=path) from None
        return _validated(loc, dt)
    enc = normalize_encoding(encoding)
    if enc is None:
        raise LocationError(f"unsupported encoding {encoding!r} (use JSON or msgpack)")
    if isinstance(obj_or_bytes, str) and enc == "msgpack":
        raise LocationError("a msgpack payload must be bytes, got text")
    data = _as_bytes(obj_or_bytes)
    if len(data) > max_bytes:
        raise LocationError(f"location is {len(data)} bytes, over the {max_bytes}-byte limit")
    return _decode_validated(data, _CODECS[enc], dt)


def _decode_validated(data: bytes, codec: _Codec, dt: float | None) -> Location:
    """Typed decode (msgspec checks the field types), then :func:`location_error`."""
    try:
        loc = codec.location.decode(data)
    except msgspec.ValidationError as err:
        seq, path = _peek_raw(data, codec)
        raise LocationError(_validation_reason(err), seq=seq, path=path) from None
    except msgspec.DecodeError as err:
        raise LocationError(_malformed_reason(err, data, codec)) from None
    except RecursionError:
        raise LocationError(f"malformed {codec.label}: nested too deeply") from None
    return _validated(loc, dt)


def _validated(loc: Location, dt: float | None) -> Location:
    why = location_error(loc, dt=dt)
    if why is not None:
        seq = loc.seq if _seq_error(loc.seq) is None else None
        path = loc.path if isinstance(loc.path, str) and _path_error(loc.path) is None else None
        raise LocationError(why, seq=seq, path=path)
    return loc


def decode_payload(
    data: bytes | bytearray | memoryview | str,
    encoding: str = "json",
    *,
    dt: float | None = DEFAULT_DT,
    max_bytes: int = MAX_PAYLOAD_BYTES,
) -> list[Location | Rejection]:
    """Decode one stream payload: one location, or an array of them (SPEC section 4).

    Returns one item per location, in order: the validated :class:`Location` or a
    :class:`Rejection` (``index`` = position in the array, 0 for a single location). A bad
    element rejects only itself; a payload that cannot be split (over ``max_bytes``, malformed
    syntax anywhere in an array, unknown ``encoding``) gives one rejection with
    ``index=None``. An empty array gives ``[]``. Never raises on any input bytes.
    """
    _check_dt(dt)
    enc = normalize_encoding(encoding)
    if enc is None:
        return [Rejection(None, None, f"unsupported encoding {encoding!r} (use JSON or msgpack)")]
    if isinstance(data, str) and enc == "msgpack":
        return [Rejection(None, None, "a msgpack payload must be bytes, got text")]
    raw = _as_bytes(data)
    if len(raw) > max_bytes:
        return [Rejection(None, None,
                          f"payload is {len(raw)} bytes, over the {max_bytes}-byte limit")]
    codec = _CODECS[enc]
    if codec.object_start(raw):  # a single location: no array to split (and no exception
        return [_decode_element(0, raw, codec, dt)]  # from the array decoder to get there)
    try:
        elements: list[msgspec.Raw] = codec.batch.decode(raw)
    except msgspec.ValidationError:  # not an array: a single location
        return [_decode_element(0, raw, codec, dt)]
    except msgspec.DecodeError as err:
        return [Rejection(None, None, _malformed_reason(err, raw, codec))]
    except RecursionError:
        return [Rejection(None, None, f"malformed {codec.label}: nested too deeply")]
    return [_decode_element(i, _as_bytes(el), codec, dt) for i, el in enumerate(elements)]


def _decode_element(
    index: int, data: bytes, codec: _Codec, dt: float | None
) -> Location | Rejection:
    try:
        return _decode_validated(data, codec, dt)
    except LocationError as err:
        return Rejection(index, err.seq, err.reason, err.path)


# --------------------------------------------------------------------------------------------
# Encoding and construction


def _enc_hook(obj: Any) -> Any:
    """Let numpy scalars and arrays through the encoders as plain numbers and lists."""
    if isinstance(obj, np.generic | np.ndarray):
        return obj.tolist()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


_ENCODERS = {
    "json": msgspec.json.Encoder(enc_hook=_enc_hook),
    "msgpack": msgspec.msgpack.Encoder(enc_hook=_enc_hook),
}


def _encoder(encoding: str) -> Any:
    enc = normalize_encoding(encoding)
    if enc is None:
        raise ValueError(f"unsupported encoding {encoding!r} (use 'json' or 'msgpack')")
    return _ENCODERS[enc]


def encode_location(loc: Location, encoding: str = "json") -> bytes:
    """``loc`` as one JSON object / msgpack map (defaults omitted, full-precision floats)."""
    return _encoder(encoding).encode(loc)


def encode_payload(locations: Iterable[Location], encoding: str = "json") -> bytes:
    """A batch payload: a JSON array / msgpack array of locations."""
    return _encoder(encoding).encode(list(locations))


def make_location(
    seq: int,
    T_L: FloatArray,
    *,
    form: Literal["xyz_ypr", "T"] = "xyz_ypr",
    path: str | None = None,
    end: bool = False,
    t: float | None = None,
) -> Location:
    """A :class:`Location` from a pose ``T_L`` (4x4, mm, in W), as ``xyz`` + ``ypr`` (deg) or
    as ``T``. Not validated (use :func:`location_error`)."""
    T = np.asarray(T_L, dtype=float)
    if form == "T":
        return Location(seq=seq, T=T.tolist(), path=path, end=end, t=t)
    ypr = np.degrees(matrix_to_ypr(T[:3, :3]))
    return Location(seq=seq, xyz=T[:3, 3].tolist(), ypr=ypr.tolist(), path=path, end=end, t=t)


# --------------------------------------------------------------------------------------------
# Poses


def pose_matrix(loc: Location) -> FloatArray:
    """``T_L`` of one location: the probe pose in the workpiece frame W, 4x4, mm."""
    if loc.T is not None:
        return np.array(loc.T, dtype=float)
    if loc.xyz is None or loc.ypr is None:
        raise ValueError(f"location seq {loc.seq} has no pose")
    return transform(ypr_to_matrix(np.radians(loc.ypr)), loc.xyz)


def poses_array(locations: Sequence[Location]) -> FloatArray:
    """``T_L`` of many locations, ``(n, 4, 4)`` in mm in W; the xyz/ypr ones go through one
    batched :func:`~scand.geometry.ypr_to_matrix` call."""
    n = len(locations)
    out = np.empty((n, 4, 4))
    is_T = np.fromiter((loc.T is not None for loc in locations), dtype=bool, count=n)
    if is_T.any():
        out[is_T] = np.array([loc.T for loc in locations if loc.T is not None], dtype=float)
    euler = [loc for loc in locations if loc.T is None]
    if euler:
        missing = [loc.seq for loc in euler if loc.xyz is None or loc.ypr is None]
        if missing:
            raise ValueError(f"locations with seq {missing[:5]} have no pose")
        xyz = np.array([loc.xyz for loc in euler], dtype=float).reshape(-1, 3)
        ypr = np.array([loc.ypr for loc in euler], dtype=float).reshape(-1, 3)
        out[~is_T] = transform(ypr_to_matrix(np.radians(ypr)), xyz)
    return out


# --------------------------------------------------------------------------------------------
# Stream sequencing


def _label(path_id: str | None) -> str:
    return "the unnamed path" if path_id is None else f"path {path_id!r}"


@dataclass(frozen=True)
class PathSnapshot:
    """A path as assembled from the stream: slots indexed by seq, ``None`` where not measured."""

    path_id: str | None
    locations: tuple[Location | None, ...]
    poses: FloatArray  #: (n, 4, 4) T_L in W, mm; not-measured slots interpolated or held
    measured: np.ndarray  #: (n,) bool
    ended: bool  #: True when closed by ``end: true``, False when cut by a new path


class PathAssembler:
    """Keeps the growing path of a live location stream (SPEC section 2, stream rules).

    Feed it decoded locations with :meth:`feed` (rejections with :meth:`feed_rejection`, or
    both with :meth:`feed_payload`); each call returns the :class:`Event` list it caused.

    - ``seq`` counts up from 0 within a path. A repeat or a go-back is rejected; a jump keeps
      the skipped seqs as "not measured" slots (one ``not_measured`` event naming the range)
      and accepts the new location. A jump of more than ``max_gap`` slots is rejected.
    - A not-measured slot's pose is interpolated (geometry.interpolate) between the measured
      neighbours; while no later location exists it is held at the last measured pose and
      updated when one arrives. Slots before a path's first location are held at its pose.
    - ``end: true`` closes the path (``path_end``). A location naming a path id other than the
      current one, or seq 0 after an ended path, starts a new path (``path_start``); an
      unfinished previous path is reported ``path_cut`` with its last seq. A location without
      a path id belongs to the current path.
    - Replaced paths wait in :meth:`take_finished`: the latest ``keep_finished`` of them
      (older ones are dropped, so a long session that never takes them stays bounded).
    """

    def __init__(self, *, dt: float | None = None, max_gap: int = DEFAULT_MAX_GAP,
                 keep_finished: int | None = DEFAULT_KEEP_FINISHED) -> None:
        """``dt`` (s): when given, ``t`` fields are re-checked; ``max_gap``: the largest jump
        (slots) that is filled with not-measured slots rather than rejected;
        ``keep_finished``: how many replaced paths :meth:`take_finished` holds at most (the
        oldest go first; 0: none is kept, nor copied; None: all of them)."""
        _check_dt(dt)
        if max_gap < 0:
            raise ValueError(f"max_gap must be ≥ 0, got {max_gap}")
        if keep_finished is not None and keep_finished < 0:
            raise ValueError(f"keep_finished must be ≥ 0 or None, got {keep_finished}")
        self._dt = dt
        self._max_gap = max_gap
        self._finished: deque[PathSnapshot] = deque(maxlen=keep_finished)
        self._started = False
        self._reset(None)

    # -- state -------------------------------------------------------------------------------

    def _reset(self, path_id: str | None) -> None:
        self._path_id = path_id
        self._locations: list[Location | None] = []
        self._poses = np.empty((64, 4, 4))
        self._measured = np.zeros(64, dtype=bool)
        self._last_measured: int | None = None  # seq of the latest measured slot
        self._ended = False

    @property
    def path_id(self) -> str | None:
        """Id of the current path (``None`` when its locations carry none)."""
        return self._path_id

    @property
    def ended(self) -> bool:
        """Whether the current path was closed by ``end: true``."""
        return self._ended

    @property
    def started(self) -> bool:
        """Whether any location has been accepted yet."""
        return self._started

    @property
    def last_seq(self) -> int | None:
        """Highest seq slot of the current path (measured or not), ``None`` before any."""
        return len(self._locations) - 1 if self._locations else None

    @property
    def last_measured(self) -> int | None:
        """Highest seq slot of the current path holding a received location, ``None``
        before any."""
        return self._last_measured

    def __len__(self) -> int:
        return len(self._locations)

    @property
    def locations(self) -> list[Location | None]:
        """A copy of the slots, indexed by seq; ``None`` marks a not-measured slot."""
        return list(self._locations)

    def location(self, seq: int) -> Location | None:
        """The location at ``seq`` (``None`` when not measured); ``IndexError`` past the end."""
        if seq < 0:
            raise IndexError(seq)
        return self._locations[seq]

    @property
    def poses(self) -> FloatArray:
        """``(n, 4, 4)`` T_L in W (mm) per slot, read-only view valid until the next call."""
        view = self._poses[: len(self._locations)]
        view.flags.writeable = False
        return view

    @property
    def measured(self) -> np.ndarray:
        """``(n,)`` bool, True where the slot holds a received location (read-only view)."""
        view = self._measured[: len(self._locations)]
        view.flags.writeable = False
        return view

    def snapshot(self) -> PathSnapshot:
        """An independent copy of the current path."""
        n = len(self._locations)
        return PathSnapshot(
            path_id=self._path_id,
            locations=tuple(self._locations),
            poses=self._poses[:n].copy(),
            measured=self._measured[:n].copy(),
            ended=self._ended,
        )

    def take_finished(self) -> list[PathSnapshot]:
        """The paths replaced by a newer one since the last call (oldest first; at most
        ``keep_finished``, the latest), handed over."""
        done = list(self._finished)
        self._finished.clear()
        return done

    # -- feeding -----------------------------------------------------------------------------

    def feed(self, loc: Location, *, checked: bool = False) -> list[Event]:
        """Take one decoded location; return the events it caused (``[]`` for a plain accept).

        ``checked``: ``loc`` came out of :func:`decode_payload` (or :func:`decode_location`)
        with this assembler's Δt, which ran :func:`location_error` already; it is not run
        again. The stream's rules (order, gaps, paths) are applied either way."""
        why = None if checked else location_error(loc, dt=self._dt)
        if why is not None:
            seq = loc.seq if _seq_error(loc.seq) is None else None
            return [Event(REJECTED, seq, why, loc.path)]
        if self._starts_new_path(loc):
            return self._start_path(loc)
        why = self._order_error(loc)
        if why is not None:
            return [Event(REJECTED, loc.seq, why, self._path_id)]
        return self._accept(loc)

    def feed_rejection(self, rejection: Rejection) -> list[Event]:
        """Report a rejected sample; when its seq is the next one expected, its slot is kept
        as not measured at once (a rejected sample's other seqs are not trusted: the slots
        appear when a later valid location jumps over them)."""
        events = [Event(REJECTED, rejection.seq, rejection.reason, rejection.path)]
        nxt = None if self.last_seq is None else self.last_seq + 1
        if rejection.seq is not None and rejection.seq == nxt and not self._ended:
            events += self.mark_not_measured(rejection.seq, "rejected")
        return events

    def feed_payload(self, items: Iterable[Location | Rejection]) -> list[Event]:
        """:meth:`feed` / :meth:`feed_rejection` over a :func:`decode_payload` result."""
        events: list[Event] = []
        for item in items:
            events += self.feed_rejection(item) if isinstance(item, Rejection) else self.feed(item)
        return events

    def mark_not_measured(self, seq: int, why: str = "not received") -> list[Event]:
        """Keep every slot up to ``seq`` as not measured (held at the last measured pose until
        a later location arrives), e.g. when the clock passed ``seq`` without a sample.
        Does nothing before the first location, after the end, for a seq already kept, or for
        one more than ``max_gap`` slots ahead."""
        last = self.last_seq
        if last is None or self._ended or seq <= last or seq - last > self._max_gap:
            return []
        self._grow(seq + 1)
        self._hold(last + 1, seq + 1)
        self._locations.extend([None] * (seq - last))
        return [self._gap_event(last + 1, seq, why)]

    # -- rules -------------------------------------------------------------------------------

    def _starts_new_path(self, loc: Location) -> bool:
        if not self._started:
            return True
        if loc.path is not None and loc.path != self._path_id:
            return True
        return self._ended and loc.seq == 0

    def _order_error(self, loc: Location) -> str | None:
        last = self.last_seq
        assert last is not None
        if self._ended:
            return (
                f"{_label(self._path_id)} already ended at seq {last}; seq {loc.seq} ignored "
                "(a new path starts at seq 0 or with a new path id)"
            )
        if loc.seq <= last and self._locations[loc.seq] is None:
            return f"seq {loc.seq} arrives after its slot was kept as not measured"
        if loc.seq == last:
            return f"seq {loc.seq} repeats"
        if loc.seq < last:
            return f"seq {loc.seq} goes back after {last}"
        if loc.seq - last - 1 > self._max_gap:
            return (f"seq {loc.seq} jumps {loc.seq - last - 1} slots after {last}, over the "
                    f"{self._max_gap}-slot limit")
        return None

    def _start_path(self, loc: Location) -> list[Event]:
        if loc.seq > self._max_gap:
            return [Event(
                REJECTED, loc.seq,
                f"seq {loc.seq} cannot start a path: {loc.seq} slots before it, over the "
                f"{self._max_gap}-slot limit", loc.path,
            )]
        events: list[Event] = []
        if self._started:
            events += self._retire(cut_by=loc.path)
        self._started = True
        self._reset(loc.path)
        events.append(Event(PATH_START, loc.seq, f"{_label(loc.path)} starts at seq {loc.seq}",
                            loc.path))
        return events + self._accept(loc)

    def _retire(self, cut_by: str | None) -> list[Event]:
        """Move the current path to the finished list, reporting it cut when it had no end."""
        if self._finished.maxlen != 0:
            self._finished.append(self.snapshot())
        if self._ended or not self._locations:
            return []
        last = len(self._locations) - 1
        why = f"{_label(self._path_id)} cut at seq {last} before its end by {_label(cut_by)}"
        return [Event(PATH_CUT, last, why, self._path_id)]

    def _accept(self, loc: Location) -> list[Event]:
        """Append ``loc`` at its seq, filling a gap before it with not-measured slots."""
        events: list[Event] = []
        start = len(self._locations)
        if loc.seq > start:
            events.append(self._gap_event(
                start, loc.seq - 1, f"jump from {start - 1} to {loc.seq}" if start else
                f"path starts at seq {loc.seq}"))
            self._locations.extend([None] * (loc.seq - start))
        self._grow(loc.seq + 1)
        self._poses[loc.seq] = pose_matrix(loc)
        self._measured[loc.seq] = True
        self._locations.append(loc)
        self._fill_gap(loc.seq)
        self._last_measured = loc.seq
        if loc.end:
            self._ended = True
            n_missing = int(np.count_nonzero(~self._measured[: loc.seq + 1]))
            events.append(Event(
                PATH_END, loc.seq,
                f"{_label(self._path_id)} ended at seq {loc.seq} ({loc.seq + 1} slots, "
                f"{n_missing} not measured)", self._path_id))
        return events

    def _fill_gap(self, seq: int) -> None:
        """Poses of the not-measured slots just before the newly measured ``seq``."""
        prev = self._last_measured
        if prev is None:  # slots before the path's first location: hold its pose
            self._poses[:seq] = self._poses[seq]
        elif seq - prev > 1:
            frac = (np.arange(prev + 1, seq) - prev) / (seq - prev)
            self._poses[prev + 1 : seq] = interpolate(self._poses[prev], self._poses[seq], frac)

    def _hold(self, lo: int, hi: int) -> None:
        assert self._last_measured is not None
        self._poses[lo:hi] = self._poses[self._last_measured]
        self._measured[lo:hi] = False

    def _gap_event(self, first: int, last: int, why: str) -> Event:
        seqs = f"seq {first}" if first == last else f"seqs {first}–{last}"
        return Event(NOT_MEASURED, first, f"{seqs} not measured ({why})", self._path_id, last)

    def reserve(self, n: int) -> None:
        """Make room for ``n`` slots of the current path at once (a big batch is coming: one
        allocation instead of a copy at every doubling)."""
        self._grow(n)

    def _grow(self, n: int) -> None:
        cap = len(self._measured)
        if n <= cap:
            return
        new_cap = max(n, 2 * cap)
        poses = np.empty((new_cap, 4, 4))
        poses[:cap] = self._poses
        measured = np.zeros(new_cap, dtype=bool)
        measured[:cap] = self._measured
        self._poses, self._measured = poses, measured


# --------------------------------------------------------------------------------------------
# Files


@dataclass(frozen=True)
class Toolpath:
    """One path read from a file: locations ``seq = 0 … n−1``, their poses, its id and Δt."""

    locations: list[Location]
    poses: FloatArray  #: (n, 4, 4) T_L in W, mm
    path_id: str | None
    dt: float  #: s between locations

    def __len__(self) -> int:
        return len(self.locations)


class _FileRules:
    """The sequencing rules of a file: seq exactly 0, 1, 2, …; one path id; nothing after end."""

    def __init__(self) -> None:
        self.expected = 0  # the seq the next line must have
        self.first: Location | None = None  # fixes the file's path id
        self.end_line: int | None = None

    def check(self, loc: Location, line: int) -> str | None:
        """Why ``loc`` on ``line`` breaks the file rules, or ``None``; advances the count."""
        if self.first is None:
            self.first = loc
        why = self._why(loc)
        self.expected = max(self.expected, loc.seq + 1)
        if loc.end and self.end_line is None:
            self.end_line = line
        return why

    def skip(self, seq: int | None) -> None:
        """Count a line that failed decoding, so that one bad line gives one error."""
        self.expected = self.expected + 1 if seq is None else max(self.expected, seq + 1)

    def _why(self, loc: Location) -> str | None:
        if self.end_line is not None:
            return f"location after the end of the path (line {self.end_line} has end: true)"
        assert self.first is not None
        file_id = self.first.path
        if loc.path is not None and loc.path != file_id:
            first = "gives no path id" if file_id is None else f"has path {file_id!r}"
            return (f"path id {loc.path!r} differs from the file's path (its first location "
                    f"{first}); a toolpath file holds one path")
        return self._seq_why(loc.seq)

    def _seq_why(self, seq: int) -> str | None:
        exp = self.expected
        if seq == exp:
            return None
        if exp == 0:
            return f"the first location has seq {seq}; a toolpath file starts at seq 0"
        if seq == exp - 1:
            return f"seq {seq} repeats"
        if seq < exp:
            return f"seq {seq} goes back after {exp - 1}"
        missing = f"seq {exp}" if seq == exp + 1 else f"seqs {exp}–{seq - 1}"
        return (f"seq {seq} jumps after {exp - 1} ({missing} missing); a file numbers its "
                "locations 0, 1, 2, … with no gaps")


def _file_name(file: Any) -> str:
    if isinstance(file, str | os.PathLike):
        return os.fspath(file)
    name = getattr(file, "name", None)
    return name if isinstance(name, str) else "<stream>"


def _raw_lines(f: IO[Any], limit: int) -> Iterator[tuple[int, bytes | None, int]]:
    """``(line number, content without its EOL, size in bytes)`` per line, content ``None``
    when over ``limit`` bytes; never holds more than ``limit`` + 1 characters of a line."""
    lineno = 0
    while chunk := f.readline(limit + 1):
        lineno += 1
        data = _as_bytes(chunk)
        if lineno == 1 and data.startswith(b"\xef\xbb\xbf"):  # a UTF-8 byte-order mark
            data = data[3:]
        if data.endswith(b"\n") or len(chunk) <= limit:  # the whole line
            content = data.rstrip(b"\r\n")
            yield lineno, content if len(content) <= limit else None, len(content)
            continue
        size = len(data)
        while not data.endswith(b"\n") and (chunk := f.readline(limit + 1)):
            data = _as_bytes(chunk)
            size += len(data)
        yield lineno, None, size


def iter_toolpath_lines(
    file: str | os.PathLike[str] | IO[Any],
    *,
    dt: float | None = DEFAULT_DT,
    max_line_bytes: int = MAX_PAYLOAD_BYTES,
) -> Iterator[Location | Rejection]:
    """Every line of a JSON Lines toolpath as a :class:`Location` or a :class:`Rejection`
    (``index`` = 1-based line number), applying the file rules (blank lines only at the end;
    seq exactly 0, 1, 2, …; one path id; nothing after ``end: true``). After a bad line the
    count goes on from that line's seq, so one mistake yields one rejection. ``file`` is a path
    or an open file (binary preferred; text is encoded as UTF-8)."""
    _check_dt(dt)
    if isinstance(file, str | os.PathLike):
        with open(file, "rb") as f:
            yield from _iter_lines(f, dt, max_line_bytes)
    else:
        yield from _iter_lines(file, dt, max_line_bytes)


def _iter_lines(f: IO[Any], dt: float | None, limit: int) -> Iterator[Location | Rejection]:
    rules = _FileRules()
    blank_since: int | None = None
    for lineno, content, size in _raw_lines(f, limit):
        if content is None:
            yield Rejection(lineno, None, f"line is {size} bytes, over the {limit}-byte limit")
            rules.skip(None)
            continue
        if not content.strip():
            blank_since = blank_since or lineno
            continue
        if blank_since is not None:
            yield Rejection(blank_since, None,
                            "blank line inside the file; blank lines are allowed only at the end")
            blank_since = None
        yield _file_item(lineno, content, dt, rules)


def _file_item(
    lineno: int, content: bytes, dt: float | None, rules: _FileRules
) -> Location | Rejection:
    try:
        loc = _decode_validated(content, _CODECS["json"], dt)
    except LocationError as err:
        rules.skip(err.seq)
        return Rejection(lineno, err.seq, err.reason, err.path)
    why = rules.check(loc, lineno)
    return loc if why is None else Rejection(lineno, loc.seq, why, loc.path)


def read_toolpath(
    path_or_file: str | os.PathLike[str] | IO[Any],
    *,
    dt: float,
    max_line_bytes: int = MAX_PAYLOAD_BYTES,
) -> Toolpath:
    """Read a JSON Lines toolpath file holding one path (SPEC section 2), Δt = ``dt`` (s).

    A file is a whole artifact: the first bad line raises :class:`ToolpathError` naming it
    (``"{file}:{line}: {reason}"``); an empty file is an error too.
    """
    name = _file_name(path_or_file)
    locations: list[Location] = []
    for item in iter_toolpath_lines(path_or_file, dt=dt, max_line_bytes=max_line_bytes):
        if isinstance(item, Rejection):
            raise ToolpathError(file=name, line=item.index or 1, reason=item.reason)
        locations.append(item)
    if not locations:
        raise ToolpathError(file=name, line=1, reason="no locations: the file is empty")
    return Toolpath(
        locations=locations,
        poses=poses_array(locations),
        path_id=locations[0].path,
        dt=dt,
    )


def write_toolpath(
    file: str | os.PathLike[str] | IO[Any],
    locations: Iterable[Location],
    *,
    dt: float | None = None,
) -> None:
    """Write ``locations`` as JSON Lines: one compact object a line, defaults omitted, floats at
    full precision (shortest round-trip form).

    The locations are checked first against the same rules :func:`read_toolpath` applies
    (``t`` only when ``dt`` (s) is given); a bad one raises :class:`ToolpathError` naming the
    line it would have had, and nothing is written. A path is written atomically (temporary
    file, then rename).
    """
    _check_dt(dt)
    locs = list(locations)
    name = _file_name(file)
    if not locs:
        raise ToolpathError(file=name, line=1, reason="no locations to write")
    rules = _FileRules()
    for line, loc in enumerate(locs, start=1):
        why = location_error(loc, dt=dt) or rules.check(loc, line)
        if why is not None:
            raise ToolpathError(file=name, line=line, reason=why)
    enc = _ENCODERS["json"]
    data = b"".join(enc.encode(loc) + b"\n" for loc in locs)
    if isinstance(file, str | os.PathLike):
        target = Path(file)
        tmp = target.with_name(f".{target.name}.tmp{os.getpid()}")
        try:
            tmp.write_bytes(data)
            os.replace(tmp, target)
        finally:
            tmp.unlink(missing_ok=True)
    elif isinstance(file, io.TextIOBase):
        file.write(data.decode("utf-8"))
    else:
        file.write(data)
