"""A simple battery for BATTERY_STATUS / SYS_STATUS: charge drawn by the motor commands.

Model (documented in docs/mavlink.md; it only feeds telemetry, never the physics):
``current_A = idle_current_A + full_current_A * mean(u_i^3)`` (rotor power grows with
the cube of rotor speed), open-circuit voltage linear in charge between 3.5 and 4.2 V
per cell, minus ``internal_resistance_ohm * current_A``. Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Battery"]


@dataclass
class Battery:
    """Battery state; integrate with :meth:`step`.

    Attributes:
        cells: series cells.
        capacity_mAh: capacity, mAh.
        idle_current_A, full_current_A: current at zero and at full command, A.
        internal_resistance_ohm: pack resistance, ohm.
        consumed_mAh: charge drawn so far, mAh.
        current_A: current of the last step, A.
    """

    cells: int = 3
    capacity_mAh: float = 5000.0
    idle_current_A: float = 0.4
    full_current_A: float = 32.0
    internal_resistance_ohm: float = 0.02
    consumed_mAh: float = 0.0
    current_A: float = 0.0

    def step(self, motor_cmd: np.ndarray, dt_s: float) -> None:
        """Draw current for ``dt_s`` s at normalized motor commands ``motor_cmd`` (n,)."""
        vals = np.ravel(np.asarray(motor_cmd, dtype=float)).tolist()
        n = len(vals)
        if 0 < n < 8:
            # the numbers of np.mean(np.clip(u, 0, 1) ** 3) at a fraction of the cost: the
            # clip on floats (NaN kept), the cube by numpy's own power, then numpy's order
            # of summation for fewer than 8 values (left to right) and the division by n
            cubes = (np.array([0.0 if c < 0.0 else (1.0 if c > 1.0 else c) for c in vals]) ** 3).tolist()
            acc = cubes[0]
            for c in cubes[1:]:
                acc += c
            self.current_A = self.idle_current_A + self.full_current_A * (acc / n)
        elif n:
            u = np.clip(np.asarray(motor_cmd, dtype=float), 0.0, 1.0)
            self.current_A = self.idle_current_A + self.full_current_A * float(np.mean(u ** 3))
        else:
            self.current_A = self.idle_current_A
        self.consumed_mAh = min(self.capacity_mAh, self.consumed_mAh + self.current_A * dt_s / 3.6)

    @property
    def fraction(self) -> float:
        """Remaining charge, 0..1."""
        return max(0.0, 1.0 - self.consumed_mAh / self.capacity_mAh)

    @property
    def voltage_V(self) -> float:
        """Terminal voltage under the last current, V."""
        return self.cells * (3.5 + 0.7 * self.fraction) - self.internal_resistance_ohm * self.current_A

    @property
    def cell_voltage_V(self) -> float:
        """Per-cell terminal voltage, V."""
        return self.voltage_V / self.cells
