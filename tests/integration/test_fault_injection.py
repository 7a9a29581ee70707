"""Over-the-wire corruption of the state feed between sim-bridge and the fly daemon.

A UDP proxy (``udp_proxy.UdpFaultProxy``, a thread of this test) sits on the API link
of a real-time sim-bridge and duplicates, reorders, drops and garbles ODOMETRY
datagrams (seeded) during the first 2 000 states of the trajectory phase. The daemon
must fly the whole mission, land, disarm and exit 0, and its counters must account
for every fault the proxy injected, by the proxy's own count:

* a duplicate (same ``time_usec``) and the late half of a reordered pair (older
  ``time_usec``) make the controller raise ControlInputError (dt <= 0): each is one
  ``skipped_input``;
* a garbled datagram fails the CRC: one ``rx_bad`` of the link, never a state;
* a dropped, garbled or late state is one trajectory sample fewer (the summary's
  trajectory sample count over [0, 15] s of trajectory time, 250 Hz);
* the daemon's tlog holds exactly the ODOMETRY stream the proxy forwarded intact,
  in the proxy's order.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.integration.harness import Loopback, read_tlog
from tests.integration.udp_proxy import UdpFaultProxy

pytestmark = pytest.mark.integration

RATE_HZ = 250
TRAJ_S = 15.0  # figure8_wind's duration_s
WINDOW = 2000  # states with faults (8 s of the 15 s trajectory)
P = {"dup": 0.012, "reorder": 0.012, "drop": 0.012, "garble": 0.012}


def test_corrupted_state_feed_is_counted_and_the_mission_completes(tmp_path):
    lb = Loopback(tmp_path, lockstep=False, fly_args=["--settle-s", "0"])
    proxy = UdpFaultProxy(lb.api_port, seed=20240607, p=P).open()
    lb.bridge_args = ["--api-url", f"udpout:127.0.0.1:{proxy.port}"]  # the bridge talks to the proxy
    try:
        proxy.start()
        lb.start()
        lb.wait_for("phase: trajectory", 30.0)
        proxy.enable(WINDOW)
        code = lb.wait_daemon(45.0)
        window_left = proxy.window_left
        assert lb.stop_bridge() == 0
    finally:
        lb.close()
        proxy.stop()
    assert proxy.error is None, proxy.error
    assert code == 0, "\n".join(lb.lines[-30:])
    assert any("disarmed" in ln for ln in lb.lines)
    assert window_left == 0  # the whole fault window happened in flight
    n = proxy.counts
    assert n["in_window"] == WINDOW
    assert min(n[k] for k in P) >= 5, n  # every kind was exercised
    s = json.loads(lb.summary_json.read_text())

    # every fault happened inside the trajectory phase [0, 15] s (vehicle time, from the
    # daemon's own SANM telemetry), so every one of them met the controller
    from sanm_companion.mavlink import layout
    msgs = read_tlog(lb.tlog)
    t_traj0_us = min(m.time_usec for m in msgs if m.get_type() == "DEBUG_FLOAT_ARRAY"
                     and m.array_id == layout.SANM_ARRAY_ID
                     and int(layout.unpack(1, m.data)["phase"]) == layout.PHASE_CODES["trajectory"])
    t_fault = np.array([t for _, t in proxy.faults])
    assert t_fault.min() > t_traj0_us and t_fault.max() < t_traj0_us + TRAJ_S * 1e6

    # the counters account for every injected fault
    c = s["counts"]
    assert c["skipped_input"] == n["dup"] + n["reorder"], (c, n)
    assert s["link"]["rx_bad"] == n["garble"], (s["link"], n)
    assert s["link"]["rx_truncated"] == 0
    assert c["fallbacks"] == 0 and c["output_refused"] == 0
    traj = s["phases"]["trajectory"]
    lost = n["drop"] + n["garble"] + n["reorder"]
    assert traj["n_samples"] == int(TRAJ_S * RATE_HZ) + 1 - lost, (traj["n_samples"], n)

    # what the daemon received is exactly what the proxy forwarded intact, in order
    # (the proxy may have forwarded more after the daemon stopped reading)
    got = [m.time_usec for m in msgs if m.get_type() == "ODOMETRY" and m.get_srcComponent() == 1]
    assert s["states"]["accepted"] == len(got) and s["states"]["rejected"] == 0
    assert got == proxy.forwarded_t_us[:len(got)]
    assert len(got) > 0.9 * len(proxy.forwarded_t_us)
    dropped = {t for k, t in proxy.faults if k in ("drop", "garble")}
    assert not dropped & set(got)
    d = np.diff(np.array(got, dtype=np.int64))
    assert int(np.count_nonzero(d == 0)) == n["dup"]
    assert int(np.count_nonzero(d < 0)) == n["reorder"]

    # and it still flew the figure-8 (clean loopback flights track to ~0.03 m RMSE)
    assert traj["rmse_pos_m"] < 0.1 and traj["max_pos_err_m"] < 0.25, traj
