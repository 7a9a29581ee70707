"""First-order rotor-speed lag, solved exactly over one physics step.

Model (per rotor): ``d omega / dt = (omega_cmd - omega) / tau`` with ``tau = tau_up`` while
speeding up (``omega_cmd > omega``) and ``tau_down`` while slowing down. Under a command
held for a step of length ``dt`` the speed moves monotonically towards ``omega_cmd``, so
the direction (and ``tau``) cannot change inside the step and the exact solution is

    omega(s) = c + (omega0 - c) exp(-s / tau),   c = omega_cmd, 0 <= s <= dt.

The thrust JSBSim holds constant over the step is ``c_T`` times the exact mean of
``omega(s)^2`` over the step, so the impulse delivered per step is exact:

    mean(omega^2) = c^2 + 2 c d k1 + d^2 k2,   d = omega0 - c,
    k1 = (tau/dt)(1 - a),  k2 = (tau/(2 dt))(1 - a^2),  a = exp(-dt/tau).

``tau = 0`` means an ideal motor (``a = k1 = k2 = 0``).
"""

from __future__ import annotations

import math

__all__ = ["LagCoefficients", "lag_coefficients", "motor_step"]


class LagCoefficients:
    """Per-step constants of the exact lag solution for one ``tau`` and ``dt``.

    Attributes:
        a: exp(-dt/tau) (0 for tau = 0).
        k1: (tau/dt)(1 - a).
        k2: (tau/(2 dt))(1 - a^2).
    """

    __slots__ = ("a", "k1", "k2")

    def __init__(self, tau_s: float, dt_s: float):
        if tau_s < 0.0 or not math.isfinite(tau_s):
            raise ValueError(f"motor time constant must be >= 0 and finite, got {tau_s!r}")
        if dt_s <= 0.0 or not math.isfinite(dt_s):
            raise ValueError(f"step must be > 0 and finite, got {dt_s!r}")
        if tau_s == 0.0:
            self.a = self.k1 = self.k2 = 0.0
        else:
            a = math.exp(-dt_s / tau_s)
            self.a = a
            self.k1 = tau_s / dt_s * (1.0 - a)
            self.k2 = tau_s / (2.0 * dt_s) * (1.0 - a * a)


def lag_coefficients(tau_up_s: float, tau_down_s: float, dt_s: float) -> tuple[LagCoefficients, LagCoefficients]:
    """(up, down) coefficients for a physics step ``dt_s``, s."""
    return LagCoefficients(tau_up_s, dt_s), LagCoefficients(tau_down_s, dt_s)


def motor_step(omega0_rad_s: float, omega_cmd_rad_s: float, up: LagCoefficients,
               down: LagCoefficients) -> tuple[float, float]:
    """Advance one rotor by one step under a held command.

    Args:
        omega0_rad_s: speed at the start of the step, rad/s.
        omega_cmd_rad_s: commanded speed, rad/s.
        up, down: coefficients from :func:`lag_coefficients` for this step length.

    Returns:
        (speed at the end of the step [rad/s], mean of speed^2 over the step [(rad/s)^2]).
    """
    c = omega_cmd_rad_s
    d = omega0_rad_s - c
    k = up if d < 0.0 else down
    return c + d * k.a, c * c + 2.0 * c * d * k.k1 + d * d * k.k2
