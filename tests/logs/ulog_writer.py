"""A minimal ULog writer for the tests, written from the ULog file format specification
(PX4 "ULog File Format": a 16-byte header, then messages of ``uint16 size, uint8 type,
payload``; definitions (flag bits 'B', formats 'F', info 'I', parameters 'P') before
the data section (subscriptions 'A', data 'D', logged strings 'L', dropouts 'O',
sync 'S')). It writes what PX4's logger writes, so the reader can be tested on
files whose every value is known, without PX4.

Only what the tests need: basic field types, fixed-size arrays, explicit padding.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

MAGIC = b"ULog\x01\x12\x35"
SYNC = b"\x2F\x73\x13\x20\x25\x0C\xBB\x12"
_TYPES = {"int8_t": "b", "uint8_t": "B", "int16_t": "h", "uint16_t": "H", "int32_t": "i",
          "uint32_t": "I", "int64_t": "q", "uint64_t": "Q", "float": "f", "double": "d",
          "bool": "?", "char": "c"}


def _msg(kind: str, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), ord(kind)) + payload


class Topic:
    """A message format: ``fields`` as ``(type, name)`` with ``type`` like ``float[4]``."""

    def __init__(self, name: str, fields: Sequence[tuple[str, str]]):
        self.name = name
        self.fields = list(fields)
        # trailing padding fields are not written in data messages (PX4's logger leaves
        # them out; pyulog reads a data message of the size without them)
        logged = list(self.fields)
        while logged and logged[-1][1].startswith("_padding"):
            logged.pop()
        self.n_logged = len(logged)
        fmt = "<"
        for typ, _ in logged:
            base, n = (typ.split("[")[0], int(typ.split("[")[1][:-1])) if "[" in typ else (typ, 0)
            code = _TYPES.get(base)
            if code is None:            # a nested type: pack by hand (raw_data)
                fmt = ""                # no struct
                break
            fmt += (f"{n}s" if code == "c" else f"{n}{code}") if n else code
        self.struct = struct.Struct(fmt) if fmt else None

    def format_message(self) -> bytes:
        text = self.name + ":" + "".join(f"{t} {n};" for t, n in self.fields)
        return _msg("F", text.encode())

    def pack(self, values: Sequence) -> bytes:
        flat = []
        for (typ, _), v in zip(self.fields[:self.n_logged], values, strict=False):
            if "[" in typ and not typ.startswith("char"):
                flat.extend(v)
            else:
                flat.append(v)
        assert self.struct is not None  # a nested type has no struct: its data goes through raw_data
        return self.struct.pack(*flat)


class ULogWriter:
    """Build a ULog in memory: definitions first, then data; :meth:`bytes` at the end."""

    def __init__(self, start_us: int = 0):
        self._head = bytearray(MAGIC + b"\x01" + struct.pack("<Q", start_us))
        # flag bits: no compat/incompat flags, no appended data
        self._head += _msg("B", bytes(16) + bytes(24))
        self._defs = bytearray()
        self._data = bytearray()
        self._topics: dict[int, Topic] = {}
        self._next_id = 0

    def info(self, key: str, value, typ: str | None = None) -> None:
        if isinstance(value, str):
            raw = value.encode()
            typ = f"char[{len(raw)}]"
        else:
            typ = typ or ("int32_t" if isinstance(value, int) else "float")
            raw = struct.pack("<" + _TYPES[typ], value)
        k = f"{typ} {key}".encode()
        self._defs += _msg("I", bytes([len(k)]) + k + raw)

    def parameter(self, key: str, value) -> None:
        typ = "int32_t" if isinstance(value, int) else "float"
        k = f"{typ} {key}".encode()
        self._defs += _msg("P", bytes([len(k)]) + k + struct.pack("<" + _TYPES[typ], value))

    def add_topic(self, topic: Topic, multi_id: int = 0) -> int:
        """Define the format and subscribe to it; returns the msg_id for :meth:`data`."""
        if topic.format_message() not in self._defs:
            self._defs += topic.format_message()
        msg_id = self._next_id
        self._next_id += 1
        self._topics[msg_id] = topic
        self._data += _msg("A", struct.pack("<BH", multi_id, msg_id) + topic.name.encode())
        return msg_id

    def add_format(self, topic: Topic) -> None:
        """Define a format only (e.g. a type nested in another one)."""
        self._defs += topic.format_message()

    def subscribe(self, name: str, multi_id: int = 0) -> int:
        """Subscribe to a format defined with :meth:`add_format`; data via :meth:`raw_data`."""
        msg_id = self._next_id
        self._next_id += 1
        self._data += _msg("A", struct.pack("<BH", multi_id, msg_id) + name.encode())
        return msg_id

    def raw_data(self, msg_id: int, payload: bytes) -> None:
        self._data += _msg("D", struct.pack("<H", msg_id) + payload)

    def data(self, msg_id: int, values: Sequence) -> None:
        self._data += _msg("D", struct.pack("<H", msg_id) + self._topics[msg_id].pack(values))

    def log(self, level: int, t_us: int, text: str) -> None:
        """A logged string ('L'); ``level`` 0..7 (EMERGENCY..DEBUG), stored as ASCII '0'+level."""
        self._data += _msg("L", struct.pack("<BQ", ord("0") + level, t_us) + text.encode())

    def dropout(self, duration_ms: int) -> None:
        self._data += _msg("O", struct.pack("<H", duration_ms))

    def sync(self) -> None:
        self._data += _msg("S", SYNC)

    def bytes(self) -> bytes:
        return bytes(self._head + self._defs + self._data)
