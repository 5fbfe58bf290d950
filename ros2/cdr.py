"""ROS 2 messages as CDR bytes, without a ROS 2 installation: the one encoder of the bridge and
the MCAP export.

The type definitions and the canonical serializer are rosbags' (its typestore of the ROS 2
distribution whose wheels `trailerflock[ros2]` installs, `STORE`): a message that rclpy would
publish is the same bytes, but for CDR's padding, which is zero here and undefined in rclpy.
Messages sent every tick have a fixed layout (their strings do not change), so a `Template`
serializes one prototype and writes the changing numbers into copies of its bytes, for many
messages in one numpy operation; every other message goes through `encode`.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Mapping, Sequence
from functools import cache
from typing import Any

import numpy as np

STORE = "ros2_kilted"  # the distribution of the ros-* wheels (rclpy 9, common_interfaces 5.5)


@cache
def typestore() -> Any:
    """rosbags' typestore of `STORE` (ROS 2 message definitions, serializer, msgdef text)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores(STORE))


def types() -> Any:
    """The message classes by type name, e.g. `types()["nav_msgs/msg/Odometry"]`."""
    return typestore().types


def encode(msg: Any, typename: str) -> bytes:
    """One message as CDR bytes (little-endian, with its 4-byte encapsulation header)."""
    return bytes(typestore().serialize_cdr(msg, typename))


def decode(data: bytes, typename: str) -> Any:
    """CDR bytes as a rosbags message (for tests and tools)."""
    return typestore().deserialize_cdr(data, typename)


@cache
def schema(typename: str) -> str:
    """The message definition of `typename` in ROS 2 `.msg` text with its dependencies (the
    `ros2msg` schema an MCAP file carries)."""
    return typestore().generate_msgdef(typename, ros_version=2)[0]


Field = str  # a dotted path into the message, e.g. "pose.pose.position.x"
FLOAT, INT32, UINT32 = "<f8", "<i4", "<u4"
_HEADER = 4  # CDR's encapsulation header; 8-byte numbers are aligned to 8 after it


class Template:
    """A message type whose strings and sequence lengths are fixed, with `fields` that change.

    `fill` gives m messages at once: a (m, size) uint8 array whose rows are the bytes `encode`
    gives for the prototype with those fields set; `one` gives one as bytes. The fields are
    found by serializing the prototype once with every field set to its own marker value, so
    the layout is the serializer's, not a copy of it; a field may sit in several places (a
    stamp in every header)."""

    def __init__(self, typename: str, make: Callable[..., Any], fields: Mapping[Field, str]):
        self.typename, self.fields = typename, dict(fields)
        zero = {name: 0.0 if dtype == FLOAT else 0 for name, dtype in fields.items()}
        self.base = np.frombuffer(encode(make(**_kw(zero)), typename), np.uint8).copy()
        marks = {name: _mark(j, dtype) for j, (name, dtype) in enumerate(fields.items())}
        marked = encode(make(**_kw({n: v for n, (v, _) in marks.items()})), typename)
        if len(marked) != self.base.size:
            raise ValueError(f"{typename}: a field changes the message's size")
        self.offsets: dict[Field, tuple[int, ...]] = {}
        for name, (_, pattern) in marks.items():
            places, at = [], marked.find(pattern)
            while at >= 0:
                places.append(at)
                at = marked.find(pattern, at + 1)
            width = len(pattern)
            if not places or any((a - _HEADER) % width for a in places):
                raise ValueError(f"cannot place {typename}.{name} in a fixed layout")
            self.offsets[name] = tuple(places)
        self.raw = self.base.tobytes()
        # index of every field's places in the message seen as 8- or 4-byte words
        self._words = {
            dtype: [(name, np.array([(a - _HEADER) // np.dtype(dtype).itemsize
                                     for a in self.offsets[name]]))
                    for name, d in fields.items() if d == dtype]
            for dtype in (FLOAT, INT32, UINT32)
        }  # fmt: skip
        check = self.fill({n: v for n, (v, _) in marks.items()}, 1)[0].tobytes()
        if check != marked:
            raise ValueError(f"{typename}: its fields do not account for the marked message")

    @staticmethod
    def of(typename: str, make: Callable[..., Any], fields: Mapping[Field, str]) -> Template:
        """`make(**{name: value})` builds the prototype with the given field values (dots in
        names as '__'); `fields` maps each changing field to FLOAT, INT32 or UINT32."""
        return Template(typename, make, fields)

    @property
    def size(self) -> int:
        return int(self.base.size)

    def fill(self, values: Mapping[Field, np.ndarray | float | int], m: int) -> np.ndarray:
        """m messages, each field its value (a scalar for all, or an array of m)."""
        out = np.tile(self.base, (m, 1))
        for dtype, named in self._words.items():
            width = np.dtype(dtype).itemsize
            words = out[:, _HEADER : _HEADER + (self.size - _HEADER) // width * width]
            words = words.view(dtype)
            for name, idx in named:
                if name in values:
                    words[:, idx] = np.asarray(values[name], dtype=dtype).reshape(-1, 1)
        return out

    def one(self, values: Mapping[Field, float | int]) -> bytes:
        """One message, written with struct (Python numbers): `fill`'s bytes, faster for one."""
        buf = bytearray(self.raw)
        for name, x in values.items():
            fmt = _STRUCT[self.fields[name]]
            for at in self.offsets[name]:
                struct.pack_into(fmt, buf, at, x)
        return bytes(buf)


_STRUCT = {FLOAT: "<d", INT32: "<i", UINT32: "<I"}


class Bundle:
    """Several templates' messages made in one numpy assignment (a row's /clock, Odometry and
    trailer pose per robot; a MarkerArray of the flock). Each message sits in one buffer at an
    8-aligned start, so its 8-byte fields stay aligned. `fill(floats, sec, nanosec)` takes the
    FLOAT fields of every part in order and one stamp for every INT32 (sec) and UINT32
    (nanosec) field, and gives each part's bytes: those its template's `one` gives."""

    def __init__(self, parts: Sequence[tuple[Template, Sequence[Field]]]):
        starts, at = [], 0
        for template, _ in parts:
            starts.append(at)
            at += -(-template.size // 8) * 8
        self.buffer = np.zeros(at, np.uint8)
        self.spans = [(a, a + t.size) for a, (t, _) in zip(starts, parts, strict=True)]
        f_idx, places = [], {INT32: [], UINT32: []}
        for start, (template, names) in zip(starts, parts, strict=True):
            self.buffer[start : start + template.size] = template.base
            for name in names:
                if template.fields[name] != FLOAT or len(template.offsets[name]) != 1:
                    raise ValueError(f"{template.typename}.{name}: not one FLOAT field")
                f_idx.append((start + template.offsets[name][0] - _HEADER) // 8)
            for name, dtype in template.fields.items():
                if dtype != FLOAT:
                    places[dtype] += [(start + a) // 4 for a in template.offsets[name]]
        self.f_idx = np.array(f_idx, np.intp)
        self.sec_idx = np.array(places[INT32], np.intp)
        self.ns_idx = np.array(places[UINT32], np.intp)

    def fill(self, floats: np.ndarray, sec: np.ndarray, nanosec: np.ndarray) -> list[list[bytes]]:
        """m rows of parts: floats (m, F), sec and nanosec (m,); row j's parts' bytes."""
        f = np.asarray(floats, dtype=np.float64)
        m = f.shape[0]
        buf = np.tile(self.buffer, (m, 1))
        width = (buf.shape[1] - _HEADER) // 8 * 8
        buf[:, _HEADER : _HEADER + width].view(FLOAT)[:, self.f_idx] = f
        buf.view(INT32)[:, self.sec_idx] = np.asarray(sec, np.int32).reshape(m, 1)
        buf.view(UINT32)[:, self.ns_idx] = np.asarray(nanosec, np.uint32).reshape(m, 1)
        spans = self.spans
        out = []
        for raw in map(bytes, buf):
            out.append([raw[a:b] for a, b in spans])
        return out


def _mark(j: int, dtype: str) -> tuple[float | int, bytes]:
    """Field j's marker value and its bytes: digits of j (1..63, never 0) and a top byte (0x41
    for 8-byte floats, 0x7f for 4-byte integers) that no digit equals, so that no marker can be
    found inside another."""
    width = np.dtype(dtype).itemsize
    digits = []
    for _ in range(width - 1):
        digits.append(1 + j % 63)
        j //= 63
    if j:
        raise ValueError("too many fields for a template")
    pattern = bytes([*digits, 0x41 if dtype == FLOAT else 0x7F])
    value = np.frombuffer(pattern, dtype)[0]
    return (float(value) if dtype == FLOAT else int(value)), pattern


def _kw(values: Mapping[str, Any]) -> dict[str, Any]:
    """Dotted field names as keyword names (make() takes them with '.' as '__')."""
    return {name.replace(".", "__"): value for name, value in values.items()}


def rows_bytes(block: np.ndarray) -> list[bytes]:
    """The m messages of a (m, size) array as m bytes objects."""
    return [row.tobytes() for row in block]


def stamp_ns(t: Sequence[float] | np.ndarray) -> np.ndarray:
    """Times t (s) as int64 ns, round(t * 1e9): a tick's stamp and MCAP log time, the same in
    the live bridge and the export."""
    return np.rint(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64)


def stamp(t: Sequence[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """builtin_interfaces/Time of times t (s): sec and nanosec of `stamp_ns`."""
    ns = stamp_ns(t)
    return (ns // 1_000_000_000).astype(np.int32), (ns % 1_000_000_000).astype(np.uint32)
