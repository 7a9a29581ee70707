"""Control rate and tracking of a real-time flight while another link is flooded.

    python bench/flood.py                          # 100 k HEARTBEAT/s on the GCS link
    python bench/flood.py --kind param_request_list
    python bench/flood.py --link api               # the flood on the control link itself
    python bench/flood.py --link daemon            # the flood on the daemon's own port
    python bench/flood.py --rate 50000 --scenario figure8_nowind

Two real-time flights of the same mission (sim-bridge paced by the wall clock, 250 Hz
ODOMETRY; the daemon answering every state), each on free loopback ports:

1. **clean**;
2. **flooded**: from the moment the daemon reports ``phase: trajectory``, a separate
   process (``tests/integration/flooder.py``) sends ``--rate`` packets per second of one
   kind (HEARTBEAT by default, system 77) to the bridge's GCS link (``--link gcs``, the
   issue's case: another link than the control one), to its API link (``--link api``) or
   to the daemon's port (``--link daemon``), for the trajectory's duration.

Control rate = controller steps (the daemon's SANM arrays in its tlog, phase trajectory)
per wall second between the first and last of them (tlog wall stamps): the rate at which
setpoints really went out. Also printed: the steps per second of vehicle time, the
trajectory RMSE (the daemon's summary), what the flooder achieved, and what the bridge
counted on the flooded link (read, limited, kernel-dropped). Target: flooded control rate
within 5 % of clean. The flooder competes for the same CPUs (it needs about a core at
100 k/s); the figure is for this machine at its load (printed).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.integration.harness import Loopback, read_tlog  # noqa: E402

FLOODER = ROOT / "tests" / "integration" / "flooder.py"


def _control_rate(tlog: Path) -> dict:
    from sanm_companion.mavlink import layout

    wall, vehicle = [], []
    for m in read_tlog(tlog):
        if m.get_type() == "DEBUG_FLOAT_ARRAY" and m.array_id == layout.SANM_ARRAY_ID:
            v = layout.unpack(layout.SANM_ARRAY_ID, m.data)
            if int(v["phase"]) == layout.PHASE_CODES["trajectory"]:
                wall.append(m._timestamp)
                vehicle.append(m.time_usec * 1e-6)
    n = len(wall)
    if n < 2:
        return {"steps": n, "rate_wall_hz": float("nan"), "rate_vehicle_hz": float("nan"), "wall_s": 0.0}
    return {"steps": n, "rate_wall_hz": (n - 1) / (wall[-1] - wall[0]),
            "rate_vehicle_hz": (n - 1) / (vehicle[-1] - vehicle[0]), "wall_s": wall[-1] - wall[0]}


def fly(tmp: Path, scenario: str, flood: dict | None, timeout_s: float = 180.0) -> dict:
    """One real-time flight; ``flood``: ``{"link", "kind", "rate", "seconds"}`` or None."""
    tmp.mkdir(parents=True, exist_ok=True)
    out: dict[str, Any] = {"flood": None}
    with Loopback(tmp, scenario=scenario, lockstep=False, bridge_quiet=False) as lb:
        lb.start()
        ports = lb.bridge_local_ports()
        lb.wait_for("phase: trajectory", 120.0)
        if flood is not None:
            host, port = ("127.0.0.1", lb.api_port) if flood["link"] == "daemon" else ports[flood["link"]]
            count = int(flood["rate"] * flood["seconds"])
            proc = subprocess.Popen([sys.executable, str(FLOODER), "--to", f"{host}:{port}", "--kind", flood["kind"],
                                     "--rate", str(flood["rate"]), "--count", str(count),
                                     "--max-s", str(flood["seconds"] + 5)], stdout=subprocess.PIPE, text=True)
            try:
                end = time.monotonic() + flood["seconds"] + 30
                while proc.poll() is None and time.monotonic() < end:
                    lb._read(0.05)
            finally:
                if proc.poll() is None:
                    proc.kill()
                proc.wait(10)
            assert proc.stdout is not None  # a pipe
            out["flood"] = json.loads(proc.stdout.read() or "{}")
        code = lb.wait_daemon(timeout_s)
        lb.stop_bridge()
        out["daemon_code"] = code
        out["summary"] = json.loads(lb.summary_json.read_text()) if lb.summary_json.exists() else None
        out["bridge"] = lb.bridge_stats()
        out["control"] = _control_rate(lb.tlog)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="control rate of a real-time flight under a flood on another link")
    p.add_argument("--scenario", default="figure8_wind")
    p.add_argument("--link", choices=("gcs", "api", "daemon"), default="gcs", help="link flooded (default: gcs)")
    p.add_argument("--kind", choices=("heartbeat", "param_request_list", "junk"), default="heartbeat")
    p.add_argument("--rate", type=float, default=100_000.0, metavar="PPS", help="flood rate (100000)")
    p.add_argument("--seconds", type=float, default=15.0, help="flood duration, s (15: the trajectory)")
    p.add_argument("--out", default=None, metavar="DIR", help="keep logs here (default: a temporary folder)")
    a = p.parse_args(argv)
    import tempfile

    base = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="sanm-flood-"))
    load0 = os.getloadavg()
    clean = fly(base / "clean", a.scenario, None)
    flooded = fly(base / "flooded", a.scenario, {"link": a.link, "kind": a.kind, "rate": a.rate,
                                                 "seconds": a.seconds})
    print(f"bench/flood.py: scenario {a.scenario}, flood {a.kind} at {a.rate:g}/s on the {a.link} link for "
          f"{a.seconds:g} s; load average before {load0[0]:.2f}, after {os.getloadavg()[0]:.2f}; logs {base}")
    rows = []
    for name, r in (("clean", clean), ("flooded", flooded)):
        c, s = r["control"], r["summary"] or {}
        rmse = (s.get("phases", {}).get("trajectory") or {}).get("rmse_pos_m")
        rows.append((name, r["daemon_code"], c["rate_wall_hz"], c["rate_vehicle_hz"], c["steps"], rmse))
        print(f"  {name:<8} exit {r['daemon_code']}  control rate {c['rate_wall_hz']:7.2f} Hz (wall), "
              f"{c['rate_vehicle_hz']:7.2f} Hz (vehicle time), {c['steps']} steps; trajectory RMSE "
              f"{'n/a' if rmse is None else format(rmse, '.4f')} m; bridge overruns "
              f"{r['bridge'].get('realtime_overruns')}")
    f, st, L = flooded["flood"] or {}, flooded["bridge"], a.link
    print(f"  flood: sent {f.get('sent')} in {f.get('wall_s', 0):.2f} s = {f.get('rate_pps', 0):.0f} packets/s")
    if L == "daemon":
        c = (flooded["summary"] or {}).get("link", {})
        print(f"  daemon link: datagrams read {c.get('rx_datagrams')}, "
              f"from other addresses {c.get('rx_other_address')}, "
              f"source-limited {c.get('rx_source_limited')}, kernel-dropped {c.get('rx_kernel_dropped')}")
    else:
        print(f"  bridge {L} link: read {st.get(L + '.rx_datagrams')} (pinned {st.get(L + '.rx_pinned')}), "
              f"source-limited {st.get(L + '.rx_source_limited')}, kernel-dropped {st.get(L + '.rx_kernel_dropped')}; "
              f"param lists answered {st.get('param_lists_answered')}, limited {st.get('param_lists_limited')}")
    ratio = rows[1][2] / rows[0][2]
    ok = abs(ratio - 1.0) <= 0.05 and rows[1][1] == 0
    print(f"  control rate flooded / clean = {ratio:.4f} ({(ratio - 1) * 100:+.2f} %); target within 5 %: "
          f"{'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
