"""DemInf-style data value: each episode's average contribution to a k-NN (KSG) estimate of the
mutual information between states and actions.

Kraskov, Stögbauer & Grassberger (2004), estimator 1: with max-norm distances, ``eps_i`` the
distance from sample ``i`` to its k-th neighbour in the joint (state, action) space and
``n_s(i)``, ``n_a(i)`` the samples strictly closer than ``eps_i`` in each marginal,

    I(S; A) ≈ ψ(k) + ψ(N) − ⟨ψ(n_s + 1) + ψ(n_a + 1)⟩,

so sample ``i`` contributes ``ψ(k) + ψ(N) − ψ(n_s(i) + 1) − ψ(n_a(i) + 1)``. DemInf (Hejna et al.,
2025) scores a demonstration by the mean contribution of its samples: an episode whose actions
are predictable from its states (a consistent operator) raises the estimate, a noisy or
inconsistent one lowers it.

Here the neighbours come from a bounded **reference sample** of the selected episodes (up to
``reference`` rows drawn uniformly, so memory does not grow with the store), and an episode's
own rows are excluded from its neighbour search — consecutive steps of one trajectory would
otherwise be each other's nearest neighbours in both spaces and inflate every score alike.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from scipy.special import digamma


class Reference:
    """The reference rows (state, action, episode id), kept as the ``size`` rows with the
    smallest random keys seen so far: a uniform sample of every row offered, in bounded memory."""

    def __init__(self, size: int, seed: int) -> None:
        self.size = size
        self.rng = np.random.default_rng(seed)
        self.keys = np.zeros(0)
        self.s: np.ndarray | None = None
        self.a: np.ndarray | None = None
        self.ep = np.zeros(0, dtype=np.int64)

    def offer(self, s: np.ndarray, a: np.ndarray, ep: int) -> None:
        if not len(s):
            return
        keys = self.rng.random(len(s))
        if self.s is None:
            self.s, self.a = s[:0], a[:0]
        ks = np.concatenate([self.keys, keys])
        ss = np.concatenate([self.s, s])
        aa = np.concatenate([self.a, a])
        ee = np.concatenate([self.ep, np.full(len(s), ep, dtype=np.int64)])
        if len(ks) > self.size:
            keep = np.argpartition(ks, self.size - 1)[: self.size]
            ks, ss, aa, ee = ks[keep], ss[keep], aa[keep], ee[keep]
        self.keys, self.s, self.a, self.ep = ks, ss, aa, ee


class KSG:
    """Per-sample KSG contributions against a fixed reference set (transformed features)."""

    def __init__(self, s: np.ndarray, a: np.ndarray, ep: np.ndarray, k: int) -> None:
        self.k = k
        self.s, self.a, self.ep = s, a, ep
        self.joint = cKDTree(np.concatenate([s, a], axis=1))
        self.ts = cKDTree(s)
        self.ta = cKDTree(a)
        self.n = len(s)
        self.order = np.argsort(ep, kind="stable")
        self.sorted_ep = ep[self.order]

    def _own(self, ep: int) -> np.ndarray:
        lo, hi = np.searchsorted(self.sorted_ep, [ep, ep + 1])
        return self.order[lo:hi]

    def contributions(self, s: np.ndarray, a: np.ndarray, ep: int) -> np.ndarray:
        """ψ(k) + ψ(N) − ψ(n_s+1) − ψ(n_a+1) for each row, the episode's own rows left out."""
        own = self._own(ep)
        n_other = self.n - len(own)
        if n_other <= self.k:
            return np.full(len(s), np.nan)
        q = np.concatenate([s, a], axis=1)
        kk = min(self.k + len(own), self.n)
        dist, idx = self.joint.query(q, k=kk, p=np.inf)
        dist = dist.reshape(len(q), -1)
        idx = idx.reshape(len(q), -1)
        if len(own):
            other = self.ep[idx] != ep
            # the k-th neighbour from another episode (rows are sorted by distance)
            rank = np.cumsum(other, axis=1)
            pos = np.argmax(rank >= self.k, axis=1)
            eps = dist[np.arange(len(q)), pos]
        else:
            eps = dist[:, self.k - 1]
        r = np.nextafter(eps, 0)  # strictly closer than eps
        ns = np.asarray(self.ts.query_ball_point(s, r, p=np.inf, return_length=True), dtype=np.int64)
        na = np.asarray(self.ta.query_ball_point(a, r, p=np.inf, return_length=True), dtype=np.int64)
        if len(own):
            os_, oa = self.s[own], self.a[own]
            ns -= (np.abs(s[:, None, :] - os_[None]).max(axis=2) < eps[:, None]).sum(axis=1)
            na -= (np.abs(a[:, None, :] - oa[None]).max(axis=2) < eps[:, None]).sum(axis=1)
        return digamma(self.k) + digamma(n_other) - digamma(ns + 1) - digamma(na + 1)
