"""The per-axis Lyapunov matrices P_j of the SANM translational slices.

Paper (Appendix, translational error dynamics): with E_xj = (e_x[j], e_v[j]),
``Lambda_j = [[0, 1], [-k_p[j], -k_d[j]]]`` and ``Q_j`` positive definite, ``P_j``
solves ``Lambda_j^T P_j + P_j Lambda_j = -Q_j``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["lambda_matrix", "solve_lyapunov", "lyapunov_residual"]


def lambda_matrix(k_p_s2: float, k_d_s: float) -> np.ndarray:
    """Closed-loop matrix Lambda_j of one translational axis, (2, 2).

    Args:
        k_p_s2: position gain per unit mass, 1/s^2 (> 0).
        k_d_s: velocity gain per unit mass, 1/s (> 0).
    """
    return np.array([[0.0, 1.0], [-float(k_p_s2), -float(k_d_s)]])


def solve_lyapunov(A: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Solve ``A^T P + P A = -Q`` for symmetric P (continuous Lyapunov equation).

    Uses the Kronecker form ``(I kron A^T + A^T kron I) vec(P) = -vec(Q)``, exact for the
    small matrices here. A must be Hurwitz (then P is unique, and P > 0 when Q > 0).

    Args:
        A: (n, n) Hurwitz matrix.
        Q: (n, n) symmetric positive definite matrix.
    Returns:
        P: (n, n) symmetric.
    Raises:
        ValueError: if A is not Hurwitz or Q is not symmetric positive definite.
    """
    A = np.asarray(A, dtype=float)
    Q = np.asarray(Q, dtype=float)
    n = A.shape[0]
    if A.shape != (n, n) or Q.shape != (n, n):
        raise ValueError(f"A {A.shape} and Q {Q.shape} must be square and of equal size")
    if np.max(np.linalg.eigvals(A).real) >= 0.0:
        raise ValueError("A is not Hurwitz: the Lyapunov equation has no positive solution")
    if not np.allclose(Q, Q.T) or np.min(np.linalg.eigvalsh(0.5 * (Q + Q.T))) <= 0.0:
        raise ValueError("Q must be symmetric positive definite")
    eye = np.eye(n)
    K = np.kron(eye, A.T) + np.kron(A.T, eye)
    p = np.linalg.solve(K, -Q.reshape(-1, order="F"))
    P = p.reshape((n, n), order="F")
    return 0.5 * (P + P.T)


def lyapunov_residual(A: np.ndarray, P: np.ndarray, Q: np.ndarray) -> float:
    """Max-abs residual of ``A^T P + P A + Q`` (0 for an exact solution)."""
    return float(np.max(np.abs(A.T @ P + P @ A + Q)))
