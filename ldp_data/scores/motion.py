"""Per-episode motion scores: smoothness (SPARC, log dimensionless jerk) and idle time.

* **SPARC** (spectral arc length; Balasubramanian et al., 2012/2015): the length of the curve
  of the speed profile's normalised Fourier magnitude over normalised frequency, up to an
  adaptive cut-off (the last frequency below ``fc`` whose magnitude is at least ``amp_th`` of
  the peak), negated. A single smooth movement gives about -1.4 to -1.6; tremor, corrections and
  stop-and-go make it more negative.
* **Log dimensionless jerk** (Hogan & Sternad, 2009): ``-ln(T^3 / v_peak^2 · ∫ |d^3x/dt^3|^2 dt)``,
  higher = smoother.
* **Idle**: a step is idle when the end-effector (or joint) speed is below ``idle_threshold`` of
  the episode's 95th-percentile speed and the gripper (when there is a gripper stream) is still
  too. The head / tail are the runs of still *arm* steps at the start / end (a gripper settling
  at reset does not end the head): the steps ``trim --idle`` cuts.
"""

from __future__ import annotations

import numpy as np


def speed(x: np.ndarray, dt: float) -> np.ndarray:
    """Per-step speed of a path ``x`` (T, D): ``|x[t+1] - x[t]| / dt`` (T-1 values)."""
    if len(x) < 2:
        return np.zeros(0)
    return np.linalg.norm(np.diff(x, axis=0), axis=1) / dt


def sparc(v: np.ndarray, fs: float, *, pad_level: int = 4, fc: float = 10.0, amp_th: float = 0.05) -> float:
    """Spectral arc length of the speed profile ``v`` sampled at ``fs`` Hz (NaN when still)."""
    v = np.asarray(v, dtype=np.float64)
    if len(v) < 4 or not np.isfinite(v).all() or v.max() <= 0:
        return float("nan")
    nfft = int(2 ** (np.ceil(np.log2(len(v))) + pad_level))
    mag = np.abs(np.fft.rfft(v, nfft))
    f = np.fft.rfftfreq(nfft, 1.0 / fs)
    mag = mag / mag.max()
    band = f <= min(fc, fs / 2)
    f, mag = f[band], mag[band]
    above = np.nonzero(mag >= amp_th)[0]
    last = int(above[-1]) if len(above) else 1
    last = max(last, 1)
    f, mag = f[: last + 1], mag[: last + 1]
    df = np.diff(f) / (f[-1] - f[0])
    return float(-np.sum(np.sqrt(df**2 + np.diff(mag) ** 2)))


def log_dimensionless_jerk(x: np.ndarray, dt: float) -> float:
    """``-ln(T^3 / v_peak^2 · ∫ |jerk|^2 dt)`` of path ``x`` (T, D); NaN when still or too short."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 5:
        return float("nan")
    v = speed(x, dt)
    vpeak = float(v.max())
    if vpeak <= 0:
        return float("nan")
    jerk = np.diff(x, n=3, axis=0) / dt**3
    duration = (len(x) - 1) * dt
    integral = float(np.sum(jerk**2) * dt)
    if integral <= 0:
        return float("nan")
    return float(-np.log(duration**3 / vpeak**2 * integral))


def idle_mask(v: np.ndarray, grip_v: np.ndarray | None, threshold: float) -> np.ndarray:
    """Per step (T-1 transitions): True where the motion is below ``threshold`` of the
    episode's 95th-percentile speed (and the gripper's, when given)."""
    if len(v) == 0:
        return np.zeros(0, dtype=bool)
    ref = float(np.percentile(v, 95))
    idle = v <= threshold * ref if ref > 0 else np.ones(len(v), dtype=bool)
    if grip_v is not None and len(grip_v) == len(v):
        gref = float(np.percentile(grip_v, 95))
        idle &= grip_v <= max(threshold * gref, 1e-4)
    return idle


def runs_at_ends(idle: np.ndarray, n_rows: int, min_keep: int = 2) -> tuple[int, int]:
    """Rows to cut at the start and end: the idle transitions before the first and after the
    last movement (the row where motion starts / stops is kept; at least ``min_keep`` rows stay)."""
    if len(idle) == 0:
        return 0, 0
    moving = np.nonzero(~idle)[0]
    if len(moving) == 0:
        head, tail = len(idle), 0
    else:
        head, tail = int(moving[0]), int(len(idle) - 1 - moving[-1])
    excess = head + tail - max(n_rows - min_keep, 0)
    if excess > 0:  # keep at least min_keep rows
        cut = min(excess, head)
        head -= cut
        tail -= excess - cut
    return head, max(tail, 0)
