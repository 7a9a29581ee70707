"""Errors raised by the pure control core."""

from __future__ import annotations

__all__ = ["ControlInputError", "ControlOutputError"]


class ControlInputError(ValueError):
    """A controller input was refused: non-finite state or reference, or dt <= 0.

    The controller state is left unchanged, so the caller can skip the sample and keep
    the last command (the daemon counts these).
    """


class ControlOutputError(ArithmeticError):
    """A controller produced a non-finite wrench or motor command; nothing was emitted.

    The daemon reacts by switching to the geometric baseline.
    """
