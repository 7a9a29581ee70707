"""The connection-URL grammar (sanm_companion.mavlink.urls): every form, and what it means
compared with what pymavlink's own ``mavlink_connection`` makes of the same text."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from sanm_companion.app.pty_pair import PtyPair  # noqa: E402
from sanm_companion.app.sitl import free_udp_port  # noqa: E402
from sanm_companion.mavlink.urls import DEFAULT_BAUD, URLError  # noqa: E402
from sanm_companion.mavlink.urls import parse_connection_url as parse

BY_PATH = "/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0-port0"


@pytest.mark.parametrize("text, kind, host, port", [
    ("udpin:0.0.0.0:14540", "udpin", "0.0.0.0", 14540),
    ("udpin://127.0.0.1:14540", "udpin", "127.0.0.1", 14540),
    ("udpin::14540", "udpin", "", 14540),                   # every interface, as pymavlink
    ("udpin:127.0.0.1:0", "udpin", "127.0.0.1", 0),
    ("udpout:192.168.1.5:14550", "udpout", "192.168.1.5", 14550),
    ("udpout://localhost:14550", "udpout", "localhost", 14550),
    ("udp:127.0.0.1:14550", "udpin", "127.0.0.1", 14550),   # pymavlink's and MAVSDK's meaning
    ("udp://:14540", "udpin", "", 14540),
    ("127.0.0.1:14550", "udpin", "127.0.0.1", 14550),       # pymavlink's bare HOST:PORT
    ("tcp:127.0.0.1:5760", "tcp", "127.0.0.1", 5760),
    ("tcp://10.0.0.2:5760", "tcp", "10.0.0.2", 5760),
    ("tcpout://10.0.0.2:5760", "tcp", "10.0.0.2", 5760),
    ("tcpin:0.0.0.0:5760", "tcpin", "0.0.0.0", 5760),
    ("tcpin://127.0.0.1:0", "tcpin", "127.0.0.1", 0),
    ("  udpin:127.0.0.1:1  ", "udpin", "127.0.0.1", 1),
])
def test_network_forms(text, kind, host, port):
    u = parse(text)
    assert (u.kind, u.host, u.port, u.device, u.baud) == (kind, host, port, "", 0)
    assert u.datagram == (kind in ("udpin", "udpout"))


@pytest.mark.parametrize("text, baud_opt, device, baud, flow", [
    ("serial:/dev/ttyAMA0:921600", None, "/dev/ttyAMA0", 921600, False),
    ("serial:///dev/ttyUSB0:57600", None, "/dev/ttyUSB0", 57600, False),       # MAVSDK
    ("serial_flowcontrol:///dev/ttyUSB0:921600", None, "/dev/ttyUSB0", 921600, True),
    ("serial:/dev/ttyS0", 460800, "/dev/ttyS0", 460800, False),
    ("serial:/dev/ttyS0", None, "/dev/ttyS0", DEFAULT_BAUD, False),
    ("/dev/ttyAMA0,921600", None, "/dev/ttyAMA0", 921600, False),               # pymavlink
    ("/dev/serial0", 921600, "/dev/serial0", 921600, False),                    # DEVICE with --baud
    ("/dev/serial0", None, "/dev/serial0", 115200, False),
    (f"serial:{BY_PATH}", 57600, BY_PATH, 57600, False),                        # colons in the path
    (f"serial:{BY_PATH}:921600", None, BY_PATH, 921600, False),
    (BY_PATH + ",230400", None, BY_PATH, 230400, False),
    (BY_PATH, None, BY_PATH, 115200, False),
])
def test_serial_forms(text, baud_opt, device, baud, flow):
    u = parse(text, baud=baud_opt)
    assert (u.kind, u.device, u.baud, u.flow_control) == ("serial", device, baud, flow)
    assert not u.datagram


@pytest.mark.parametrize("text, words", [
    ("", "empty"), ("udpin:14540", "HOST:PORT"), ("udpin:host:port", "not a number"),
    ("udpout:127.0.0.1:0", "out of range"), ("udpin:1.2.3.4:65536", "out of range"),
    ("udpout::14550", "needs the HOST"), ("tcp::5760", "needs the HOST"), ("tcp:h:0", "out of range"),
    ("tcp:[::1]:5760", "IPv6"), ("udpbcast:255.255.255.255:14550", "not supported"),
    ("mcast:239.0.0.1:14550", "not supported"), ("uds:/tmp/sock", "not supported"),
    ("ws://h:1", "not supported"),
    ("serial:/dev/ttyS0:", "not a whole number"), ("/dev/ttyS0,", "not a whole number"),
    ("/dev/ttyS0,9x", "not a whole number"), ("serial:ttyS0:115200", "must be a path"),
    ("serial::115200", "no serial DEVICE"), ("/dev/ttyS0,10", "out of range"),
    ("/dev/ttyS0,99999999", "out of range"), ("ttyUSB0", "expected"), ("COM3", "expected"),
    ("flight.tlog", "expected"), ("udpin:a b:1", "bad host"),
])
def test_refused_with_the_reason(text, words):
    with pytest.raises(URLError, match=words):
        parse(text)


def test_a_word_after_the_last_colon_is_part_of_the_path():
    """(by-path names hold colons); opening it then fails naming the whole path."""
    from sanm_companion.mavlink.transport import TransportError, open_transport
    u = parse("serial:/dev/ttyS0:fast")
    assert (u.device, u.baud) == ("/dev/ttyS0:fast", DEFAULT_BAUD)
    with pytest.raises(TransportError, match="/dev/ttyS0:fast"):
        open_transport(u).open()


def test_baud_option_out_of_range():
    with pytest.raises(URLError, match="--baud"):
        parse("/dev/ttyS0", baud=12)


@pytest.mark.parametrize("form, listens", [("udpin:127.0.0.1:{p}", True), ("udp:127.0.0.1:{p}", True),
                                           ("127.0.0.1:{p}", True), ("udpout:127.0.0.1:{p}", False)])
def test_udp_forms_mean_what_pymavlink_makes_of_them(form, listens):
    text = form.format(p=free_udp_port())
    conn = mavutil.mavlink_connection(text)
    try:
        assert conn.udp_server == listens
    finally:
        conn.close()
    assert (parse(text).kind == "udpin") == listens


def test_serial_forms_mean_what_pymavlink_makes_of_them():
    with PtyPair() as pair:
        dev = pair.devices[0]
        for text, baud in ((f"{dev},57600", 57600), (dev, 115200)):
            conn = mavutil.mavlink_connection(text)
            try:
                assert (conn.device, int(conn.baud)) == (dev, baud)
            finally:
                conn.close()
            u = parse(text)
            assert (u.kind, u.device, u.baud) == ("serial", dev, baud)
