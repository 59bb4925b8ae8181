"""Per-key normalisation as in LDP's ``utils/data_utils.py`` (LDP §6), saveable in a state_dict.

Modes per key:

* ``minmax``: ``(x - min) / (max - min) * 2 - 1``; no clipping when normalising, the
  normalised value is clipped to [-1, 1] when unnormalising. ``min``/``max`` are per-dimension
  arrays or scalars (LDP uses a scalar -10/10 for latents). A dimension with ``max == min``
  maps to 0.
* ``meanstd``: ``(x - mean) / std``.
* ``clip``: only clips to ``[min, max]`` both ways (robomimic actions, already in [-1, 1]).
* ``identity``.

The normaliser is an ``nn.Module`` whose statistics live in its *extra state*, so it rides
along in the ``state_dict`` of any model that holds it and in checkpoints.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from ldp_data.errors import ConfigError

MODES = ("minmax", "meanstd", "clip", "identity")


class Normalizer(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.stats: dict[str, dict[str, Any]] = {}

    # -- building -------------------------------------------------------------------------
    def set(self, key: str, mode: str, a: Any = None, b: Any = None) -> Normalizer:
        """Set ``key``: ``minmax``/``clip`` take (min, max); ``meanstd`` takes (mean, std)."""
        if mode not in MODES:
            raise ConfigError(f"normalizer: {key}: mode must be one of {MODES}, got {mode!r}")
        if mode == "identity":
            self.stats[key] = {"mode": mode}
            return self
        if a is None or b is None:
            raise ConfigError(f"normalizer: {key}: mode {mode!r} needs two statistics")
        ta = torch.as_tensor(np.asarray(a, dtype=np.float32))
        tb = torch.as_tensor(np.asarray(b, dtype=np.float32))
        if mode in ("minmax", "clip") and bool((tb < ta).any()):
            raise ConfigError(f"normalizer: {key}: max is below min")
        if mode == "meanstd" and bool((tb <= 0).any()):
            raise ConfigError(f"normalizer: {key}: std must be positive")
        self.stats[key] = {"mode": mode, "a": ta, "b": tb}
        return self

    def fit(
        self,
        key: str,
        data: Any,
        mode: str = "minmax",
        *,
        scalar: bool = False,
        widen: bool = False,
    ) -> Normalizer:
        """Statistics of ``data`` (``(N, ..., D)``; reduced over all axes but the last).

        ``scalar=True`` keeps one number for the whole key (as LDP does for latents).
        ``widen=True`` applies the original's ~10 % widening of min/max
        (``min * 1.1 if min < 0 else min * 0.9``, likewise for max).
        """
        x = np.asarray(data, dtype=np.float64)
        if x.size == 0:
            raise ConfigError(f"normalizer: {key}: no data to fit")
        flat = x.reshape(-1) if scalar else x.reshape(-1, x.shape[-1])
        if mode in ("minmax", "clip"):
            lo, hi = flat.min(axis=0), flat.max(axis=0)
            if widen:
                lo = np.where(lo < 0, lo * 1.1, lo * 0.9)
                hi = np.where(hi > 0, hi * 1.1, hi * 0.9)
            return self.set(key, mode, lo, hi)
        if mode == "meanstd":
            return self.set(key, mode, flat.mean(axis=0), np.maximum(flat.std(axis=0), 1e-6))
        return self.set(key, mode)

    # -- applying -------------------------------------------------------------------------
    def _get(self, key: str, like: torch.Tensor) -> tuple[str, torch.Tensor, torch.Tensor]:
        if key not in self.stats:
            raise ConfigError(f"normalizer: no statistics for key {key!r} (have {sorted(self.stats)})")
        s = self.stats[key]
        if s["mode"] == "identity":
            return "identity", like, like
        dtype = like.dtype if like.is_floating_point() else torch.float32
        return s["mode"], s["a"].to(like.device, dtype), s["b"].to(like.device, dtype)

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        x = torch.as_tensor(x)
        mode, a, b = self._get(key, x)
        x = x.float() if not x.is_floating_point() else x
        if mode == "minmax":
            half = (b - a) / 2
            half = torch.where(half > 1e-8, half, torch.ones_like(half))
            return (x - (a + b) / 2) / half
        if mode == "meanstd":
            return (x - a) / b
        if mode == "clip":
            return torch.maximum(torch.minimum(x, b), a)
        return x

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        x = torch.as_tensor(x)
        mode, a, b = self._get(key, x)
        if mode == "minmax":
            half = (b - a) / 2
            half = torch.where(half > 1e-8, half, torch.ones_like(half))
            return x.clamp(-1.0, 1.0) * half + (a + b) / 2
        if mode == "meanstd":
            return x * b + a
        if mode == "clip":
            return torch.maximum(torch.minimum(x, b), a)
        return x

    def __contains__(self, key: object) -> bool:
        return key in self.stats

    def keys(self) -> list[str]:
        return list(self.stats)

    # -- persistence ----------------------------------------------------------------------
    def get_extra_state(self) -> dict[str, Any]:
        return {k: dict(v) for k, v in self.stats.items()}

    def set_extra_state(self, state: Mapping[str, Any]) -> None:
        self.stats = {k: dict(v) for k, v in state.items()}

    def to_json(self) -> dict[str, Any]:
        """Plain-JSON form (lists of floats), e.g. to record next to the data."""
        out: dict[str, Any] = {}
        for k, v in self.stats.items():
            out[k] = {"mode": v["mode"]}
            if "a" in v:
                out[k]["a"], out[k]["b"] = v["a"].tolist(), v["b"].tolist()
        return out

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Normalizer:
        n = cls()
        for k, v in data.items():
            n.set(k, v["mode"], v.get("a"), v.get("b"))
        return n

    def extra_repr(self) -> str:
        return ", ".join(f"{k}: {v['mode']}" for k, v in self.stats.items())
