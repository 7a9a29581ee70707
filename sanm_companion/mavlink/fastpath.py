"""A fast path for the MAVLink 2 packets of the control loop, equivalent to pymavlink's.

pymavlink parses a datagram byte-framing in Python (``parse_buffer`` -> ``parse_char``
-> ``decode``) and packs a message through a generic header object and a Python loop
over trailing zero bytes; together that is tens of microseconds per message, on every
control tick of both the companion and sim-bridge. This module does the same work for
the common case only, with precompiled ``struct`` layouts:

* :class:`FastDecoder` decodes a datagram holding exactly **one** unsigned MAVLink 2
  packet (``incompat_flags == 0``) of a message id of the dialect whose CRC (X.25 /
  CRC-16/MCRF4XX over header and payload plus the message's ``crc_extra``, as
  pymavlink computes it) is good, into the very message object pymavlink's ``decode``
  builds (same class, same fields, same ``_header``/``_msgbuf``/``_payload``/``_crc``;
  MAVLink 2 trailing-zero truncation is zero-padded back the same way). Anything else
  (several packets, a signed or MAVLink 1 packet, an unknown id, a bad CRC, junk,
  a truncated datagram) returns ``None`` and the caller hands the datagram to pymavlink
  unchanged, so refusals are counted exactly as before. A receiver that ignores some
  message types (by id) can have them checked (framing, CRC) but not decoded:
  :class:`HeaderOnlyMessage`.
* :func:`pack` builds the bytes ``msg.pack(mav)`` would send for a message given by
  its class and its fields in declaration order (the ``*_encode`` argument order),
  with ``mav``'s sequence number and ids, without building the message object;
  :func:`pack_message` the same for a message object (which, unlike with
  ``msg.pack``, is left untouched). A ``mav`` that signs outgoing packets goes
  through pymavlink.

Both are tested against pymavlink on every message of the dialect (tests/app/test_fastpath.py).
"""

from __future__ import annotations

import binascii
import os
import struct
from typing import Optional, Sequence

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

__all__ = ["mcrf4xx", "FastDecoder", "HeaderOnlyMessage", "pack", "pack_message", "message_class"]

try:  # pymavlink's own accelerated CRC when installed
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx_c
except Exception:  # pragma: no cover - depends on the environment
    _mcrf4xx_c = None

# CRC-16/MCRF4XX is the bit-reflected CRC-CCITT (poly 0x1021, init 0xFFFF, no final xor):
# with every byte bit-reversed, binascii.crc_hqx (the non-reflected CCITT CRC, in C)
# gives the bit-reversed result.
_REV8 = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))


def _rev16(x: int) -> int:
    return (_REV8[x & 0xFF] << 8) | _REV8[x >> 8]


def _mcrf4xx_hqx(data, crc: int = 0xFFFF) -> int:
    return _rev16(binascii.crc_hqx(bytes(data).translate(_REV8), _rev16(crc)))


def mcrf4xx(data, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX (MAVLink's X.25 checksum) of ``data`` (bytes-like), from ``crc``."""
    if _mcrf4xx_c is not None:
        return _mcrf4xx_c(bytes(data), crc)
    return _mcrf4xx_hqx(data, crc)


_crc = _mcrf4xx_c if _mcrf4xx_c is not None else _mcrf4xx_hqx

_HEADER_V2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_MARKER_V2 = mavlink.PROTOCOL_MARKER_V2
_Header = mavlink.MAVLink_header


def message_class(msg_id: int):
    """The pymavlink message class of ``msg_id`` in the dialect (KeyError if unknown)."""
    return mavlink.mavlink_map[msg_id]


class _Spec:
    """Precompiled layout of one message class (decode and encode plans)."""

    __slots__ = ("cls", "msg_id", "crc_extra", "crc_extra_b", "unpacker", "size", "fieldnames",
                 "wire_plan", "base", "has_char", "_values", "fields_dict", "pack_names")

    def __init__(self, cls):
        self.cls = cls
        self.msg_id = cls.id
        self.crc_extra = cls.crc_extra
        self.crc_extra_b = bytes((cls.crc_extra,))
        self.unpacker = cls.unpacker
        self.size = cls.unpacker.size
        self.fieldnames = list(cls.fieldnames)
        orders, lengths = cls.orders, cls.lengths
        # decode: declared field i <- element(s) of the unpacked tuple, by pymavlink's rules
        # (an array becomes a list unless its elements are bytes; bytes lose trailing NULs),
        # compiled once into one expression per field
        is_bytes = [isinstance(x, bytes) for x in cls.unpacker.unpack(bytes(cls.unpacker.size))]
        exprs = []
        for i in range(len(orders)):
            order = orders[i]
            tip, n = sum(lengths[:order]), lengths[order]
            if is_bytes[tip]:
                exprs.append(f"t[{tip}].rstrip(b'\\x00')")
            elif n == 1:
                exprs.append(f"t[{tip}]")
            else:
                exprs.append(f"list(t[{tip}:{tip + n}])")
        names = list(cls.fieldnames)
        ns: dict = {}
        exec("def _values(t):\n    return [" + ", ".join(exprs) + "]\n"
             "def _fields(t):\n    return {" + ", ".join(f"{k!r}: {e}" for k, e in zip(names, exprs)) + "}\n",
             ns)
        self._values = ns["_values"]
        self.fields_dict = ns["_fields"]
        # encode: wire position j <- declared field (index, length)
        by_order = {orders[i]: i for i in range(len(orders))}
        self.wire_plan = tuple((by_order[j], lengths[j]) for j in range(len(orders)))
        # the attributes a message's own pack() reads (char fields: their raw bytes)
        self.pack_names = tuple(f"_{f}_raw" if t == "char" else f for f, t in zip(names, cls.fieldtypes))
        # the attributes MAVLink_message.__init__ and the class __init__ set before the fields
        proto = cls.__new__(cls)
        mavlink.MAVLink_message.__init__(proto, cls.id, cls.msgname)
        proto._fieldnames = cls.fieldnames
        proto._instance_field = cls.instance_field
        proto._instance_offset = cls.instance_offset
        self.base = dict(proto.__dict__)
        # char fields are stored twice by the class (raw bytes and text): built by the class
        self.has_char = "char" in cls.fieldtypes

    def values(self, t: tuple) -> list:
        """Field values in declaration order from the unpacked tuple (pymavlink's rules)."""
        return self._values(t)

_SPECS: dict[int, _Spec] = {}


def _spec(msg_id: int) -> Optional[_Spec]:
    s = _SPECS.get(msg_id)
    if s is None:
        cls = mavlink.mavlink_map.get(msg_id)
        if cls is None:
            return None
        s = _SPECS[msg_id] = _Spec(cls)
    return s


class HeaderOnlyMessage:
    """A checked packet (framing and CRC good) of a type the receiver ignores, not decoded.

    Offers the header part of a pymavlink message's interface (type name, ids, sequence,
    raw bytes); its fields are not read. Only types without ``target_system`` /
    ``target_component`` fields can be taken this way (see :class:`FastDecoder`), so an
    addressing check by ``getattr`` gives the same answer as on the decoded message.
    """

    __slots__ = ("_type", "_header", "_msgbuf")

    def __init__(self, name: str, header, msgbuf: bytearray):
        self._type, self._header, self._msgbuf = name, header, msgbuf

    def get_type(self) -> str:
        return self._type

    def get_msgId(self) -> int:
        return self._header.msgId

    def get_srcSystem(self) -> int:
        return self._header.srcSystem

    def get_srcComponent(self) -> int:
        return self._header.srcComponent

    def get_seq(self) -> int:
        return self._header.seq

    def get_msgbuf(self) -> bytearray:
        return self._msgbuf

    def __repr__(self) -> str:
        return f"HeaderOnlyMessage({self._type}, src {self.get_srcSystem()}/{self.get_srcComponent()})"


class FastDecoder:
    """Decodes single-packet datagrams the way pymavlink does, or declines (``None``).

    Args:
        msg_ids: message ids to take (``None``: every message of the dialect). Other
            ids are declined and left to pymavlink.
        header_only_ids: ids whose good packets come back as :class:`HeaderOnlyMessage`
            (for a receiver that ignores them); ValueError for a type with a
            ``target_system`` or ``target_component`` field.

    Attributes:
        n_fast: datagrams decoded here; n_declined: datagrams left to pymavlink.
    """

    def __init__(self, msg_ids: Optional[Sequence[int]] = None, header_only_ids: Sequence[int] = ()):
        self._only = None if msg_ids is None else frozenset(int(i) for i in msg_ids)
        self._header_only = frozenset(int(i) for i in header_only_ids)
        for i in self._header_only:
            names = message_class(i).fieldnames
            if "target_system" in names or "target_component" in names:
                raise ValueError(f"{message_class(i).msgname} is addressed (target fields); decode it")
        self._check_crc = not mavlink.MAVLINK_IGNORE_CRC
        self.n_fast = 0
        self.n_declined = 0

    def decode(self, data) -> Optional[object]:
        """The message in ``data`` (one whole datagram), or ``None`` to use pymavlink.

        Args:
            data: bytes of one UDP datagram.
        """
        n = len(data)
        if n < 12 or data[0] != _MARKER_V2 or data[2] != 0 or data[1] + 12 != n:
            self.n_declined += 1
            return None
        msg_id = data[7] | (data[8] << 8) | (data[9] << 16)
        if self._only is not None and msg_id not in self._only:
            self.n_declined += 1
            return None
        spec = _SPECS.get(msg_id) or _spec(msg_id)
        if spec is None:
            self.n_declined += 1
            return None
        crc = data[n - 2] | (data[n - 1] << 8)
        if self._check_crc and _crc(spec.crc_extra_b, _crc(bytes(data[1:n - 2]))) != crc:
            self.n_declined += 1
            return None
        mlen = n - 12
        if msg_id in self._header_only:
            self.n_fast += 1
            return HeaderOnlyMessage(spec.cls.msgname, _Header(msg_id, 0, data[3], mlen, data[4], data[5], data[6]),
                                     bytearray(data))
        size = spec.size
        payload = bytes(data[10:n - 2])
        if mlen < size:
            payload += bytes(size - mlen)
        elif mlen > size:
            payload = payload[:size]
        try:
            t = spec.unpacker.unpack(payload)
        except struct.error:  # pragma: no cover - the length is fixed above
            self.n_declined += 1
            return None
        cls = spec.cls
        if spec.has_char:
            m = cls(*spec._values(t))
            d = m.__dict__
        else:
            m = cls.__new__(cls)
            d = m.__dict__
            d.update(spec.base)
            d.update(spec.fields_dict(t))
        msgbuf = bytearray(data)
        d["_signed"] = False
        d["_msgbuf"] = msgbuf
        d["_payload"] = msgbuf[6:-2]
        d["_crc"] = crc
        d["_header"] = _Header(msg_id, 0, data[3], mlen, data[4], data[5], data[6])
        self.n_fast += 1
        return m


def pack(mav, cls, fields: Sequence) -> bytes:
    """The packet ``cls(*fields).pack(mav)`` would return, built with precompiled layouts.

    Args:
        mav: pymavlink ``MAVLink`` object (``seq``, ``srcSystem``, ``srcComponent``;
            not modified, like ``pack``).
        cls: pymavlink message class (e.g. ``mavlink.MAVLink_odometry_message``).
        fields: every field in declaration order (arrays as sequences of their length).
    """
    if mav.signing.sign_outgoing:
        return cls(*fields).pack(mav)
    spec = _SPECS.get(cls.id) or _spec(cls.id)
    flat = []
    for i, n in spec.wire_plan:
        v = fields[i]
        if n == 1 or isinstance(v, (bytes, str)):
            flat.append(v)
        elif len(v) == n:
            flat.extend(v)
        else:  # what pack() reads: v[0] .. v[n - 1] (IndexError if shorter)
            flat.extend([v[k] for k in range(n)])
    payload = spec.unpacker.pack(*flat)
    stripped = payload.rstrip(b"\x00")
    if not stripped:
        stripped = payload[:1]
    msg_id = spec.msg_id
    head = _HEADER_V2.pack(_MARKER_V2, len(stripped), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                           msg_id & 0xFFFF, msg_id >> 16)
    body = head + stripped
    return body + _CRC.pack(_crc(spec.crc_extra_b, _crc(body[1:])))


def pack_message(mav, msg) -> bytes:
    """The packet ``msg.pack(mav)`` would return (``msg`` itself is not modified)."""
    if mav.signing.sign_outgoing:
        return msg.pack(mav)
    cls = type(msg)
    spec = _SPECS.get(cls.id) or _spec(cls.id)  # the class's id: a field may be called "id"
    if spec is None or spec.cls is not cls:
        return msg.pack(mav)
    d = msg.__dict__
    return pack(mav, spec.cls, [d[k] for k in spec.pack_names])
