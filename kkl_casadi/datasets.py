"""Recorded data shipped with the package: the Quanser Qube-Servo 2 free-motion recordings.

The files and their license are in ``kkl_casadi/data/qube_servo2/`` (its ``README.md`` says
what they hold and where they come from).  :func:`qube_servo2_recording` reads one of them with
the pendulum angle in the convention of :func:`kkl_casadi.systems.qube_servo2`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .errors import ConfigError, DataError

__all__ = ["QUBE_SERVO2_DIR", "qube_servo2_files", "qube_servo2_recording"]

#: The folder of the Qube-Servo 2 recordings (with their LICENSE.md and README.md).
QUBE_SERVO2_DIR = Path(__file__).resolve().parent / "data" / "qube_servo2"
_COLUMNS = ("id", "alpha", "theta", "alpha_dot", "theta_dot", "time")


def qube_servo2_files() -> list[Path]:
    """The recordings ``qube_free_01.csv`` … ``qube_free_08.csv``, in order."""
    files = sorted(QUBE_SERVO2_DIR.glob("qube_free_*.csv"))
    if not files:
        raise DataError(f"no Qube-Servo 2 recordings in {QUBE_SERVO2_DIR}: reinstall "
                        "kkl-casadi (they are package data)")
    return files


def qube_servo2_recording(index: int) -> dict[str, np.ndarray]:
    """Recording ``index`` (1 … 8) as float64 arrays.

    Returns
    -------
    dict with ``time`` (s, increasing), ``theta``, ``alpha`` (rad), ``theta_dot``,
    ``alpha_dot`` (rad/s, the device's own estimates), ``alpha_raw`` (the encoder's wrapped
    angle, 0 = upright) and ``name``.  ``alpha`` is ``alpha_raw`` unwrapped and shifted by the
    multiple of 2π that puts the last sample (the hanging rest) nearest π — the convention of
    :func:`kkl_casadi.systems.qube_servo2` (π = hanging), in which no recording crosses a seam.
    """
    files = qube_servo2_files()
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) \
            or not 1 <= index <= len(files):
        raise ConfigError(f"index must be an integer in 1..{len(files)}, got {index!r}")
    path = files[int(index) - 1]
    data = np.genfromtxt(path, delimiter=",", names=True)
    if tuple(data.dtype.names or ()) != _COLUMNS:
        raise DataError(f"{path.name}: expected the columns {', '.join(_COLUMNS)}, got "
                        f"{data.dtype.names}")
    t = np.asarray(data["time"], float)
    if not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)):
        raise DataError(f"{path.name}: the time column is not finite and increasing")
    alpha = np.unwrap(np.asarray(data["alpha"], float))
    alpha = alpha + 2.0 * math.pi * round((math.pi - alpha[-1]) / (2.0 * math.pi))
    return {"name": path.stem, "time": t, "theta": np.asarray(data["theta"], float),
            "alpha": alpha, "theta_dot": np.asarray(data["theta_dot"], float),
            "alpha_dot": np.asarray(data["alpha_dot"], float),
            "alpha_raw": np.asarray(data["alpha"], float)}
