"""Shared by the vehicle tests: a started JSBSimQuad in the air by default."""

from sim_bridge.vehicle import JSBSimQuad


def started_quad(params, dist=None, **kw):
    """A started JSBSimQuad, 5 m up and off the ground unless told otherwise."""
    kw.setdefault("on_ground", False)
    kw.setdefault("initial_position_ned_m", (0.0, 0.0, -5.0))
    q = JSBSimQuad(params, dist, **kw)
    q.start()
    return q
