"""The MAVLink fast path's guard (sanm_companion.mavlink.fastpath): it depends on pymavlink
internals, so the installed pymavlink must pass the self-check (this test fails loudly,
with the version, when a pymavlink release changes them), the version must lie within
the bound the project declares, and when the internals do change the fast path must
switch itself off and leave everything to pymavlink."""

from __future__ import annotations

import os
import re

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sanm_companion.mavlink import fastpath as fp  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _v(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in re.findall(r"\d+", text)[:3])


def test_installed_pymavlink_passes_the_fast_path_self_check():
    reason = fp._self_check()
    assert reason is None, (
        f"pymavlink {fp.pymavlink_version()} changed internals the MAVLink fast path relies on: {reason}. "
        f"The fast path is tested up to pymavlink {fp.TESTED_PYMAVLINK}; it now falls back to pymavlink's "
        "own parser. Update sanm_companion/mavlink/fastpath.py (and TESTED_PYMAVLINK, pyproject's bound).")
    assert fp.compatibility() == (True, "ok") and fp.enabled()


def test_pymavlink_within_the_declared_bound():
    with open(os.path.join(ROOT, "pyproject.toml"), encoding="utf-8") as fh:
        text = fh.read()
    m = re.search(r'"pymavlink>=([\d.]+),<=([\d.]+)"', text)
    assert m, "pyproject.toml must bound pymavlink from above: pymavlink>=X,<=TESTED"
    assert m.group(2) == fp.TESTED_PYMAVLINK
    installed = fp.pymavlink_version()
    assert _v(m.group(1)) <= _v(installed) <= _v(fp.TESTED_PYMAVLINK), (
        f"pymavlink {installed} is outside the tested range {m.group(1)} .. {fp.TESTED_PYMAVLINK}")


def _odometry_packet() -> tuple[bytes, list]:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    fields = [1000, 1, 12, 1.0, 2.0, -3.0, [1.0, 0.0, 0.0, 0.0], 0.1, 0.2, 0.3, 0.0, 0.0, 0.0,
              [0.0] * 21, [0.0] * 21, 0, 0, 0]
    return bytes(mavlink.MAVLink_odometry_message(*fields).pack(mav)), fields


def _changed_internals(monkeypatch, how: str) -> None:
    if how == "missing attribute":
        monkeypatch.setattr(mavlink.MAVLink_odometry_message, "fieldtypes", None)   # pymavlink itself does not read it
    else:   # the header object pymavlink builds takes its arguments in another order
        class Swapped(mavlink.MAVLink_header):
            def __init__(self, msgId, incompat_flags=0, compat_flags=0, mlen=0, seq=0, srcSystem=0, srcComponent=0):
                super().__init__(msgId, incompat_flags, compat_flags, mlen, seq, srcComponent, srcSystem)

        monkeypatch.setattr(mavlink, "MAVLink_header", Swapped)


@pytest.mark.parametrize("how", ["missing attribute", "changed header"])
def test_changed_internals_switch_the_fast_path_off(monkeypatch, how):
    packet, fields = _odometry_packet()
    _changed_internals(monkeypatch, how)
    monkeypatch.setattr(fp, "_COMPAT", None)
    assert fp._self_check() is not None
    with pytest.warns(RuntimeWarning, match=re.escape(f"pymavlink {fp.pymavlink_version()}")):
        ok, reason = fp.compatibility()
    assert not ok and reason != "ok" and not fp.enabled()
    dec = fp.FastDecoder()
    assert dec.decode(packet) is None and dec.n_declined == 1 and dec.n_fast == 0
    # pymavlink's own parser still takes the datagram
    parser = mavlink.MAVLink(None)
    msgs = parser.parse_buffer(packet)
    assert msgs and msgs[0].get_type() == "ODOMETRY"
    # packing goes through pymavlink's pack and gives its bytes; the message is left as it was
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    if how == "changed header":
        want = bytes(mavlink.MAVLink_odometry_message(*fields).pack(mav))
        assert bytes(fp.pack(mav, mavlink.MAVLink_odometry_message, fields)) == want
        msg = mavlink.MAVLink_odometry_message(*fields)
        before = dict(msg.__dict__)
        assert bytes(fp.pack_message(mav, msg)) == want
        assert msg.__dict__.keys() == before.keys()


def test_the_check_runs_once_per_process(monkeypatch):
    calls = []
    monkeypatch.setattr(fp, "_COMPAT", None)
    real = fp._self_check
    monkeypatch.setattr(fp, "_self_check", lambda: calls.append(1) or real())
    for _ in range(3):
        fp.FastDecoder()
        fp.enabled()
    assert calls == [1]
