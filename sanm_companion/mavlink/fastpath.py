"""A fast path for the MAVLink 2 packets of the control loop, equivalent to pymavlink's.

pymavlink parses a datagram byte-framing in Python (``parse_buffer`` -> ``parse_char``
-> ``decode``) and packs a message through a generic header object and a Python loop
over trailing zero bytes; together that is tens of microseconds per message, on every
control tick of both the companion and sim-bridge. This module does the same work for
the common case only, with precompiled ``struct`` layouts:

* :class:`FastDecoder` decodes bytes holding exactly **one** MAVLink 2 packet, unsigned
  or signed (``incompat_flags`` 0 or 1; the signature is carried, not checked: that is
  :mod:`sanm_companion.mavlink.signing`'s job), of a message id of the dialect whose CRC
  (X.25 / CRC-16/MCRF4XX over header and payload plus the message's ``crc_extra``, as
  pymavlink computes it) is good, into the very message object pymavlink's ``decode``
  builds with no signing key set (same class, same fields, same
  ``_header``/``_msgbuf``/``_payload``/``_crc``/``_signed``; MAVLink 2 trailing-zero
  truncation is zero-padded back the same way). Anything else (several packets, a
  MAVLink 1 packet, an unknown id, a bad CRC, junk, a truncated datagram) returns
  ``None`` and the caller hands the bytes to pymavlink unchanged, so refusals are counted
  exactly as before. The transports frame their bytes first
  (:mod:`sanm_companion.mavlink.framing`), so every packet of every link comes here one
  at a time. A receiver that ignores some
  message types (by id) can have them checked (framing, CRC) but not decoded:
  :class:`HeaderOnlyMessage`.
* :func:`pack` builds the bytes ``msg.pack(mav)`` would send for a message given by
  its class and its fields in declaration order (the ``*_encode`` argument order),
  with ``mav``'s sequence number and ids, without building the message object;
  :func:`pack_message` the same for a message object (which, unlike with
  ``msg.pack``, is left untouched). A ``mav`` that signs outgoing packets goes
  through pymavlink.

Both are tested against pymavlink on every message of the dialect (tests/app/test_fastpath.py).

**Guarded.** The fast path reads pymavlink internals (the message classes' ``unpacker``,
``orders``, ``lengths``, ``crc_extra``, the attributes ``MAVLink_message.__init__`` and
the class ``__init__`` set, ``MAVLink_header``'s argument order, the ``_*_raw`` char
fields). ``pyproject.toml`` bounds pymavlink at :data:`TESTED_PYMAVLINK`, the newest
version this was checked against, and :func:`compatibility` checks, once per process
and before the first use, that the internals are there and that fast decode and pack
give pymavlink's own results on sample messages of the control loop. If they do not
(a newer or patched pymavlink), the fast path switches itself off with one
``RuntimeWarning`` naming the pymavlink version and what differed: :class:`FastDecoder`
declines every datagram (pymavlink parses them all) and :func:`pack` /
:func:`pack_message` call pymavlink's ``pack``. tests/mavlink/test_fastpath_guard.py
fails, with the version, when the check does not pass.
"""

from __future__ import annotations

import binascii
import copy
import os
import struct
import warnings
from collections.abc import Callable, Sequence

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

__all__ = ["mcrf4xx", "FastDecoder", "HeaderOnlyMessage", "pack", "pack_message", "message_class",
           "compatibility", "enabled", "pymavlink_version", "TESTED_PYMAVLINK"]

TESTED_PYMAVLINK = "2.4.50"   # the newest pymavlink the fast path was checked against (pyproject bound)


def pymavlink_version() -> str:
    """The installed pymavlink's version (``"unknown"`` if it does not say)."""
    try:
        from importlib.metadata import version
        return version("pymavlink")
    except Exception:  # pragma: no cover - not installed as a distribution
        return "unknown"

_mcrf4xx_c: Callable[..., int] | None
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
_IFLAG_SIGNED = 0x01                    # MAVLINK_IFLAG_SIGNED
_SIGNATURE_LEN = 13                     # link id, 48-bit timestamp, 48-bit signature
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

    def __init__(self, cls) -> None:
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
             "def _fields(t):\n    return {"
             + ", ".join(f"{k!r}: {e}" for k, e in zip(names, exprs, strict=True)) + "}\n",
             ns)
        self._values = ns["_values"]
        self.fields_dict = ns["_fields"]
        # encode: wire position j <- declared field (index, length)
        by_order = {orders[i]: i for i in range(len(orders))}
        self.wire_plan = tuple((by_order[j], lengths[j]) for j in range(len(orders)))
        # the attributes a message's own pack() reads (char fields: their raw bytes)
        self.pack_names = tuple(f"_{f}_raw" if t == "char" else f for f, t in zip(names, cls.fieldtypes, strict=True))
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


def _spec(msg_id: int) -> _Spec | None:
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

    def __init__(self, msg_ids: Sequence[int] | None = None, header_only_ids: Sequence[int] = ()):
        self._only = None if msg_ids is None else frozenset(int(i) for i in msg_ids)
        self._header_only = frozenset(int(i) for i in header_only_ids)
        for i in self._header_only:
            names = message_class(i).fieldnames
            if "target_system" in names or "target_component" in names:
                raise ValueError(f"{message_class(i).msgname} is addressed (target fields); decode it")
        self._check_crc = not mavlink.MAVLINK_IGNORE_CRC
        self._enabled = enabled()
        self.n_fast = 0
        self.n_declined = 0

    def decode(self, data, crc_checked: bool = False) -> object | None:
        """The message in ``data`` (one whole packet), or ``None`` to use pymavlink.

        Args:
            data: bytes of one packet (a UDP datagram, or a packet framed by
                :class:`sanm_companion.mavlink.framing.Framer`).
            crc_checked: the caller has checked the CRC already (the framer does).
        """
        n = len(data)
        if n < 12 or data[0] != _MARKER_V2 or not self._enabled:
            self.n_declined += 1
            return None
        flags = data[2]
        sig = 0 if flags == 0 else (_SIGNATURE_LEN if flags == _IFLAG_SIGNED else -1)
        if sig < 0 or data[1] + 12 + sig != n:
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
        end = n - sig
        crc = data[end - 2] | (data[end - 1] << 8)
        if self._check_crc and not crc_checked and _crc(spec.crc_extra_b, _crc(bytes(data[1:end - 2]))) != crc:
            self.n_declined += 1
            return None
        mlen = data[1]
        if msg_id in self._header_only:
            self.n_fast += 1
            return HeaderOnlyMessage(spec.cls.msgname, _Header(msg_id, flags, data[3], mlen, data[4], data[5], data[6]),
                                     bytearray(data))
        size = spec.size
        payload = bytes(data[10:end - 2])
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
        d["_signed"] = False            # pymavlink's decode without a key: signature not checked
        d["_msgbuf"] = msgbuf
        d["_payload"] = msgbuf[6:end - 2]
        d["_crc"] = crc
        d["_header"] = _Header(msg_id, flags, data[3], mlen, data[4], data[5], data[6])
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
    if mav.signing.sign_outgoing or not enabled():
        return cls(*fields).pack(mav)
    return _pack(mav, cls, fields)


def _pack(mav, cls, fields: Sequence) -> bytes:
    spec = _SPECS.get(cls.id) or _spec(cls.id)
    if spec is None:
        raise ValueError(f"message id {cls.id} is not in the dialect")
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
    if mav.signing.sign_outgoing or not enabled():
        return copy.copy(msg).pack(mav)     # pack() sets fields on the message: keep ``msg`` as it was
    cls = type(msg)
    spec = _SPECS.get(cls.id) or _spec(cls.id)  # the class's id: a field may be called "id"
    if spec is None or spec.cls is not cls:
        return msg.pack(mav)
    d = msg.__dict__
    return pack(mav, spec.cls, [d[k] for k in spec.pack_names])


# ------------------------------------------------------------------------------ the guard
_COMPAT: tuple[bool, str] | None = None


def _samples():
    """(class, fields) of messages the control loop sends and receives, char fields and
    arrays included; NaN-free so that equality is plain."""
    return [
        (mavlink.MAVLink_heartbeat_message, [2, 12, 209, (6 << 16), 4, 3]),
        (mavlink.MAVLink_odometry_message, [123456789, 1, 12, 1.0, -2.0, -3.5, [1.0, 0.0, 0.0, 0.0], 0.5, -0.25, 0.125,
                                            0.01, -0.02, 0.03, [0.1] * 21, [0.2] * 21, 3, 0, 100]),
        (mavlink.MAVLink_set_actuator_control_target_message, [987654321, 0, 1, 1, [0.5, 0.25, 0.0, 0.75, 0, 0, 0, 0]]),
        (mavlink.MAVLink_debug_float_array_message, [42, b"SANM", 1, [float(k) for k in range(58)]]),
        (mavlink.MAVLink_statustext_message, [6, b"fast path self check", 7, 0]),
        (mavlink.MAVLink_command_long_message, [1, 1, 400, 0, 1.0, 21196.0, 0, 0, 0, 0, 0]),
        (mavlink.MAVLink_named_value_float_message, [1000, b"sanm_ex", 0.125]),
    ]


def _self_check() -> str | None:
    """None if pymavlink's internals are as the fast path expects, else what differs."""
    problem = _check_interfaces()
    if problem is not None:
        return problem
    _SPECS.clear()          # only a cache: rebuilt from the classes being checked
    try:
        return _check_round_trips()
    except Exception as exc:  # any change in the internals used
        return f"{type(exc).__name__}: {exc}"


def _check_interfaces() -> str | None:
    """None if the dialect module and its message classes have what the fast path reads."""
    for name in ("mavlink_map", "MAVLink_message", "MAVLink_header", "PROTOCOL_MARKER_V2", "MAVLINK_IGNORE_CRC",
                 "MAVLink"):
        if not hasattr(mavlink, name):
            return f"pymavlink's dialect module has no {name}"
    for cls in mavlink.mavlink_map.values():
        for attr in ("id", "crc_extra", "unpacker", "fieldnames", "orders", "lengths", "fieldtypes", "msgname",
                     "instance_field", "instance_offset"):
            if not hasattr(cls, attr):
                return f"message class {cls.__name__} has no {attr}"
        n = len(cls.fieldnames)
        if not all(isinstance(getattr(cls, a), (list, tuple)) and len(getattr(cls, a)) == n
                   for a in ("fieldtypes", "orders", "lengths")):
            return f"message class {cls.__name__}: fieldtypes/orders/lengths no longer one entry per field"
    return None


def _same_decode(got, want) -> bool:
    """Whether two decoded messages are of one class with equal fields and headers."""
    a, b = dict(got.__dict__), dict(want.__dict__)
    ha, hb = a.pop("_header").__dict__, b.pop("_header").__dict__
    return type(got) is type(want) and repr(sorted(a.items())) == repr(sorted(b.items())) and ha == hb


def _check_round_trips() -> str | None:
    """None if the fast pack and decode give pymavlink's bytes and messages for every sample,
    unsigned and signed, else the first that differs (raises where the internals changed)."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    parser = mavlink.MAVLink(None)
    dec = FastDecoder.__new__(FastDecoder)
    dec._only, dec._header_only, dec._check_crc, dec._enabled = None, frozenset(), True, True
    dec.n_fast = dec.n_declined = 0
    for cls, fields in _samples():
        mav.seq = 77
        ours = _pack(mav, cls, fields)
        ref = cls(*fields).pack(mav)
        if bytes(ours) != bytes(ref):
            return f"{cls.msgname}: packed bytes differ from pymavlink's pack"
        want = parser.decode(bytearray(ref))
        got = dec.decode(ref)
        if got is None:
            return f"{cls.msgname}: the fast decoder declined a good packet"
        if not _same_decode(got, want):
            return f"{cls.msgname}: the decoded message differs from pymavlink's decode"
        copy_ref = cls(*fields)
        before = repr(sorted(copy_ref.__dict__.items()))
        if bytes(pack_message_unchecked(mav, copy_ref)) != bytes(ref):
            return f"{cls.msgname}: pack_message differs from pymavlink's pack"
        if repr(sorted(copy_ref.__dict__.items())) != before:
            return f"{cls.msgname}: pack_message changed the message"
    # signed packets (pymavlink signs them; decoded as pymavlink does without a key)
    smav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    smav.signing.secret_key = bytes(range(32))
    smav.signing.link_id, smav.signing.timestamp, smav.signing.sign_outgoing = 3, 123456789, True
    for cls, fields in _samples():
        ref = cls(*fields).pack(smav)
        want = parser.decode(bytearray(ref))
        got = dec.decode(ref)
        if got is None:
            return f"{cls.msgname}: the fast decoder declined a good signed packet"
        if not _same_decode(got, want):
            return f"{cls.msgname}: the decoded signed message differs from pymavlink's decode"
    return None


def pack_message_unchecked(mav, msg) -> bytes:
    """:func:`pack_message` without the guard (the guard's own check uses it)."""
    cls = type(msg)
    spec = _SPECS.get(cls.id) or _spec(cls.id)
    if spec is None or spec.cls is not cls:
        return msg.pack(mav)
    d = msg.__dict__
    return _pack(mav, spec.cls, [d[k] for k in spec.pack_names])


def compatibility() -> tuple[bool, str]:
    """``(ok, reason)``: whether the installed pymavlink's internals are those the fast
    path relies on (checked once per process; see the module docstring)."""
    global _COMPAT
    if _COMPAT is None:
        reason = _self_check()
        _COMPAT = (reason is None, "ok" if reason is None else reason)
        if reason is not None:
            warnings.warn(f"pymavlink {pymavlink_version()} (fast path tested up to {TESTED_PYMAVLINK}): "
                          f"{reason}; the MAVLink fast path is off, pymavlink parses and packs everything",
                          RuntimeWarning, stacklevel=2)
    return _COMPAT


def enabled() -> bool:
    """True if the fast path is in use (pymavlink's internals passed :func:`compatibility`)."""
    c = _COMPAT
    return (c if c is not None else compatibility())[0]
