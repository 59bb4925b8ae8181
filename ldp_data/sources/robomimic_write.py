"""Write Episodes as a robomimic-format HDF5 file (formats.md §1.1).

The layout robomimic's loaders and LDP's own rollout files use::

    data/                     attrs: env_args (JSON), total (sum of num_samples)
      demo_<k>/               attrs: num_samples, success, [model_file] (MJCF string)
        obs/<key>             (N, ...) the observation each action was taken from
        next_obs/<key>        (N, ...) the observation after it
        actions  (N, A) float64      rewards (N,) float64     dones (N,) int64
        states   (N, D) float64      (omitted when the episode has no state stream)

``N`` is the number of actions. An episode whose last row is a terminal observation
(``terminal_obs``: NaN action) contributes rows ``0..N-1`` to ``obs`` and rows ``1..N`` to
``next_obs``, so ``next_obs[-1]`` carries the terminal frame — exactly what
:mod:`ldp_data.sources.robomimic` appends back as the final row on ingest.

**Image orientation.** Released robomimic files store renders flipped vertically (robosuite's
OpenGL convention, formats.md §1.1). This writer stores images **upright** by default — the
store's convention, so ``ldp-data ingest robomimic`` reads them back unchanged — and records it
in ``data.attrs['image_orientation']`` (``"upright"``). ``flip_images=True`` writes robomimic's
native flipped orientation instead (``"flipped"``), for robomimic's own tools; read such a file
back with ``ldp-data ingest robomimic --flip-images``.

Per-step ``success`` and the terminal row's simulator state have no place in this format and
are not written (the per-demo ``success`` attribute is).

For ``export --to robomimic`` (:mod:`ldp_data.interop.robomimic`) the writer also takes per-demo
attributes, a per-step ``action_valid`` dataset, ``fill_missing`` (write ``rewards`` zeros and
``dones`` 1 on the last step when the episode has none, each marked with an ``ldp_filled``
attribute so ``ingest robomimic`` leaves them out) and ``mask/<key>`` lists at :meth:`close`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from ldp_data.episode import Episode
from ldp_data.errors import SourceError


class RobomimicWriter:
    """Append episodes one at a time as ``data/demo_0``, ``demo_1``, ...; :meth:`close` finishes."""

    def __init__(self, path: str | Path, env_args: dict[str, Any] | None = None, *,
                 flip_images: bool = False, overwrite: bool = True) -> None:
        import h5py

        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise SourceError(str(self.path), "exists; refusing to overwrite it")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(self.path.name + ".partial")
        self._f = h5py.File(self._tmp, "w")
        self._data = self._f.create_group("data")
        self._env_args = env_args
        self.flip_images = flip_images
        self.count = 0
        self.total = 0

    def add(self, ep: Episode, *, model_xml: str | None = None, attrs: dict[str, Any] | None = None,
            action_valid: np.ndarray | None = None, fill_missing: bool = False) -> str:
        """Write ``ep`` as the next ``demo_<k>``; returns the demo key.

        ``attrs``: extra demo attributes (dicts and lists as JSON text); ``action_valid``: a
        ``(N,)`` bool dataset beside ``actions``; ``fill_missing``: rewards / dones when absent."""
        if self._env_args is None and isinstance(ep.attrs.get("env_args"), dict):
            self._env_args = ep.attrs["env_args"]
        s = ep.streams
        if "action" not in s:
            raise SourceError(str(self.path), f"{ep.source_key}: has no action stream; robomimic files need actions")
        T = ep.length
        n = T - 1 if ep.terminal_obs else T
        if n < 1:
            raise SourceError(str(self.path), f"{ep.source_key}: no actions to write")
        key = f"demo_{self.count}"
        g = self._data.create_group(key)
        obs = g.create_group("obs")
        nxt = g.create_group("next_obs")
        for name, arr in s.items():
            if not name.startswith("obs/"):
                continue
            k = name[len("obs/"):]
            a = arr
            if k.endswith("_image") and self.flip_images:
                a = a[:, ::-1]
            a = np.ascontiguousarray(a)
            obs.create_dataset(k, data=a[:n], **_compress(a))
            if ep.terminal_obs:
                nxt.create_dataset(k, data=a[1 : n + 1], **_compress(a))
            else:  # no observation after the last action: repeat the last one (robomimic does too)
                nxt.create_dataset(k, data=np.concatenate([a[1:n], a[n - 1 : n]]), **_compress(a))
        g.create_dataset("actions", data=s["action"][:n].astype(np.float64))
        if "reward" in s:
            g.create_dataset("rewards", data=s["reward"][:n].astype(np.float64))
        elif fill_missing:
            g.create_dataset("rewards", data=np.zeros(n)).attrs["ldp_filled"] = "zeros: the episode has no reward stream"
        if "done" in s:
            g.create_dataset("dones", data=s["done"][:n].astype(np.int64))
        elif fill_missing:
            d = np.zeros(n, np.int64)
            d[-1] = 1
            g.create_dataset("dones", data=d).attrs["ldp_filled"] = "1 on the last step: the episode has no done stream"
        if action_valid is not None:
            g.create_dataset("action_valid", data=np.asarray(action_valid[:n], dtype=bool))
        if "state" in s:
            g.create_dataset("states", data=s["state"][:n].astype(np.float64))
        g.attrs["num_samples"] = n
        if ep.success is not None:
            g.attrs["success"] = bool(ep.success)
        if model_xml:
            g.attrs["model_file"] = model_xml
        for k, v in (attrs or {}).items():
            g.attrs[k] = json.dumps(v, sort_keys=True) if isinstance(v, (dict, list, tuple)) else v
        self.count += 1
        self.total += n
        return key

    def close(self, *, masks: dict[str, list[str]] | None = None, attrs: dict[str, Any] | None = None,
              writer: str = "ldp-data") -> Path:
        """Write ``mask/<key>`` (demo names as byte strings), the file-level attributes, and
        move the finished file into place."""
        if self._f is None:
            return self.path
        for key, demos in (masks or {}).items():
            self._f.create_dataset(f"mask/{key}", data=np.array([d.encode() for d in demos], dtype="S"))
        for k, v in (attrs or {}).items():
            self._data.attrs[k] = json.dumps(v, sort_keys=True) if isinstance(v, (dict, list, tuple)) else v
        self._data.attrs["total"] = self.total
        self._data.attrs["env_args"] = json.dumps(self._env_args or {})
        self._data.attrs["image_orientation"] = "flipped" if self.flip_images else "upright"
        self._data.attrs["writer"] = writer
        self._f.close()
        self._f = None
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Discard a partly written file."""
        if self._f is not None:
            self._f.close()
            self._f = None
        if self._tmp.exists():
            self._tmp.unlink()

    def __enter__(self) -> RobomimicWriter:
        return self

    def __exit__(self, exc_type: Any, *rest: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _compress(arr: np.ndarray) -> dict[str, Any]:
    if arr.dtype == np.uint8 and arr.ndim == 4:
        return {"compression": "gzip", "compression_opts": 4, "chunks": (1, *arr.shape[1:])}
    return {}


def write_robomimic(path: str | Path, episodes: list[Episode], env_args: dict[str, Any] | None = None,
                    *, flip_images: bool = False) -> Path:
    """Write ``episodes`` to ``path`` in one go (see :class:`RobomimicWriter`)."""
    with RobomimicWriter(path, env_args, flip_images=flip_images) as w:
        for ep in episodes:
            w.add(ep)
    return w.path
