"""Resampling irregular topic samples onto the episode's steps.

Every stream is a sorted array of sample times (int64 ns) with a validity flag per sample
(False for a malformed message). :func:`select` picks, for each step time, the sample(s) to use:

* ``hold`` — the latest sample at or before the step (never from the future);
* ``nearest`` — the closest sample on either side;
* ``linear`` / ``slerp`` — the two bracketing samples, weighted; if the later one is too far,
  falls back to ``hold``.

A pick further than ``max_age`` from the step is *stale*; a pick of a bad sample is *bad*. The
ingest drops steps where a required stream is not OK and reports why.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OK, BEFORE_FIRST, STALE, BAD = 0, 1, 2, 3
REASONS = {BEFORE_FIRST: "no_sample_yet", STALE: "stale", BAD: "bad_message"}


@dataclass
class Selection:
    i0: np.ndarray  # int64 (K,): sample index used (or the earlier one)
    i1: np.ndarray  # int64 (K,): later sample for interpolation (== i0 otherwise)
    w: np.ndarray  # float64 (K,): weight of i1
    age_ns: np.ndarray  # int64 (K,): distance from the step to the furthest sample used
    status: np.ndarray  # int8 (K,): OK / BEFORE_FIRST / STALE / BAD


def make_grid(start_ns: int, end_ns: int, rate_hz: float) -> np.ndarray:
    """Step times ``start + k/rate`` up to ``end`` inclusive (int64 ns)."""
    if end_ns < start_ns:
        return np.zeros(0, dtype=np.int64)
    dt = 1e9 / rate_hz
    n = int(np.floor((end_ns - start_ns) / dt + 1e-9)) + 1
    return start_ns + np.round(np.arange(n) * dt).astype(np.int64)


def select(
    times: np.ndarray, valid: np.ndarray, steps: np.ndarray, interp: str, max_age_ns: int
) -> Selection:
    k = len(steps)
    n = len(times)
    status = np.zeros(k, dtype=np.int8)
    if n == 0:
        z = np.zeros(k, dtype=np.int64)
        return Selection(z, z, np.zeros(k), np.full(k, np.iinfo(np.int64).max), np.full(k, BEFORE_FIRST, np.int8))
    prev = np.searchsorted(times, steps, side="right") - 1  # latest <= t
    nxt = np.searchsorted(times, steps, side="left")  # earliest >= t
    prev_c = np.clip(prev, 0, n - 1)
    nxt_c = np.clip(nxt, 0, n - 1)
    has_prev = prev >= 0
    has_next = nxt < n
    age_prev = np.where(has_prev, steps - times[prev_c], np.iinfo(np.int64).max)
    age_next = np.where(has_next, times[nxt_c] - steps, np.iinfo(np.int64).max)
    w = np.zeros(k)
    if interp == "hold":
        i0 = prev_c
        i1 = i0
        age = age_prev
        status[~has_prev] = BEFORE_FIRST
    elif interp == "nearest":
        use_next = age_next < age_prev
        i0 = np.where(use_next, nxt_c, prev_c)
        i1 = i0
        age = np.minimum(age_prev, age_next)
    else:  # linear / slerp
        both = has_prev & has_next & (age_prev <= max_age_ns) & (age_next <= max_age_ns)
        i0 = np.where(has_prev, prev_c, nxt_c)
        i1 = np.where(both, nxt_c, i0)
        span = (times[i1] - times[i0]).astype(np.float64)
        w = np.where(both & (span > 0), (steps - times[i0]) / np.where(span > 0, span, 1.0), 0.0)
        age = np.where(both, np.maximum(age_prev, age_next), age_prev)
        status[~has_prev] = BEFORE_FIRST
    stale = (status == OK) & (age > max_age_ns)
    status[stale] = STALE
    bad = (status == OK) & ~(valid[i0] & valid[i1])
    status[bad] = BAD
    return Selection(i0.astype(np.int64), i1.astype(np.int64), w, age.astype(np.int64), status)


def slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Row-wise spherical interpolation of unit quaternions (any component order)."""
    q0 = q0 / np.linalg.norm(q0, axis=1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=1, keepdims=True)
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)  # shortest path
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6
    s = np.sin(theta)
    safe = np.where(small, 1.0, s)
    a = np.where(small, 1.0 - w, np.sin((1.0 - w) * theta) / safe)
    b = np.where(small, w, np.sin(w * theta) / safe)
    out = a[:, None] * q0 + b[:, None] * q1
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def apply(values: np.ndarray, sel: Selection, interp: str, quat_slots: list[int] | None = None) -> np.ndarray:
    """Values at the steps (rows where ``status != OK`` are NaN)."""
    v0 = values[sel.i0]
    if interp in ("linear", "slerp"):
        v1 = values[sel.i1]
        out = v0 + (v1 - v0) * sel.w[:, None]
        if interp == "slerp":
            for s in quat_slots or []:
                out[:, s : s + 4] = slerp(v0[:, s : s + 4], v1[:, s : s + 4], sel.w)
    else:
        out = v0.astype(np.float64, copy=True)
    out[sel.status != OK] = np.nan
    return out


def staleness_stats(sel: Selection, mask: np.ndarray) -> dict[str, float | None]:
    """Mean / p95 / max distance (s) between steps in ``mask`` and the samples they used."""
    ages = sel.age_ns[mask & (sel.status == OK)]
    if ages.size == 0:
        return {"mean_s": None, "p95_s": None, "max_s": None}
    a = ages.astype(np.float64) / 1e9
    return {"mean_s": round(float(a.mean()), 6), "p95_s": round(float(np.percentile(a, 95)), 6),
            "max_s": round(float(a.max()), 6)}
