"""Weight matrices Q ⪰ 0 and R ≻ 0: one checked conversion used by every stage."""

from __future__ import annotations

from typing import Any

import numpy as np

from .errors import ConfigError

__all__ = ["weight_matrix", "check_weights", "same_weight", "plant_weights"]


def weight_matrix(M: Any, n: int, name: str, *, definite: bool) -> np.ndarray:
    """Return the weight ``M`` as a symmetric float64 ``(n, n)`` matrix, checked.

    ``M`` is a scalar (times identity), a length-``n`` diagonal, or an ``(n, n)`` matrix.  It
    must be symmetric and positive definite (``definite=True``, e.g. R) or semidefinite (Q).
    """
    try:
        a = np.asarray(M, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name} must be numeric, got {M!r}") from exc
    if a.ndim == 0:
        a = a * np.eye(n)
    elif a.ndim == 1 and a.shape[0] == n:
        a = np.diag(a)
    if a.shape != (n, n):
        raise ConfigError(f"{name} must be a scalar, a length-{n} diagonal or a {n}x{n} matrix, "
                          f"got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{name} contains NaN or inf")
    if not np.allclose(a, a.T, rtol=1e-12, atol=1e-12):
        raise ConfigError(f"{name} must be symmetric")
    a = 0.5 * (a + a.T)
    lam = np.linalg.eigvalsh(a)
    if definite and lam.min() <= 0:
        raise ConfigError(f"{name} must be positive definite (smallest eigenvalue {lam.min():g})")
    if not definite and lam.min() < -1e-12 * max(1.0, abs(lam.max())):
        raise ConfigError(f"{name} must be positive semidefinite "
                          f"(smallest eigenvalue {lam.min():g})")
    return a


def check_weights(Q: Any, R: Any, nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """``(Q, R)`` as checked matrices: Q ⪰ 0 (nx × nx), R ≻ 0 (ny × ny)."""
    return (weight_matrix(Q, nx, "Q", definite=False), weight_matrix(R, ny, "R", definite=True))


def plant_weights(system: Any, Q: Any = None, R: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """``(Q, R)`` checked, where ``None`` takes the plant's default (``system.weights``, set
    by the catalogue where the unit weights do not suit the plant; else Q = I, R = 1)."""
    default = getattr(system, "weights", None) or {}
    return check_weights(default.get("Q", 1.0) if Q is None else Q,
                         default.get("R", 1.0) if R is None else R, system.nx, system.ny)


def same_weight(recorded: Any, M: np.ndarray) -> bool:
    """Whether a weight recorded on disk (nested lists, or None) is ``M`` (shape and values to
    1e-12 relative): the provenance check of checkpoints, runs and stage-1 results."""
    return recorded is not None and np.shape(recorded) == M.shape and \
        np.allclose(recorded, M, rtol=1e-12, atol=0.0)
