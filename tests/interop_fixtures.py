"""Small stores for the interop tests, built with Store + Episode (every flag state covered)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ldp_data.curation import split_fractions
from ldp_data.episode import Episode, StreamInfo
from ldp_data.store import Store

OPTIMAL = [True, False, None, True, False]
SUCCESS = [True, None, False, True, True]


def make_episode(i: int, *, length: int = 9, size: int = 12, actions: bool = True, depth: bool = False,
                 cameras: tuple[str, ...] = ("agentview", "wrist"), seed: int = 0) -> Episode:
    rng = np.random.default_rng(seed * 1000 + i)
    t = length + i  # different lengths
    streams: dict[str, np.ndarray] = {
        f"obs/{cam}_image": rng.integers(0, 256, (t, size, size, 3), dtype=np.uint8) for cam in cameras
    }
    if depth:
        streams["obs/depth_image"] = rng.integers(0, 256, (t, size, size, 1), dtype=np.uint8)
    streams["obs/eef_pos"] = rng.normal(size=(t, 3)).astype(np.float32)
    streams["reward"] = rng.normal(size=(t,)).astype(np.float32)
    streams["done"] = np.arange(t) == t - 1
    streams["state"] = rng.normal(size=(t, 2, 3))
    terminal = False
    if actions:
        a = rng.normal(size=(t, 4)).astype(np.float32)
        a[-1] = np.nan  # a final observation with no action after it
        streams["action"] = a
        terminal = True
    return Episode(
        streams=streams, source_kind="synthetic", source_uri="synthetic.hdf5", source_key=f"data/demo_{i}",
        task="Lift" if i % 2 == 0 else "Can", optimal=OPTIMAL[i % 5], success=SUCCESS[i % 5],
        quality=["better", None, "worse", "okay", None][i % 5], tags=["all", f"demo{i}"] + (["odd"] if i % 2 else []),
        attrs={"index": i, "nested": {"list": [1, 2.5, "x"]}}, terminal_obs=terminal,
        stream_info={"obs/eef_pos": StreamInfo(names=["x", "y", "z"], units="m", rate_hz=20.0, source="obs/eef"),
                     "action": StreamInfo(names=["dx", "dy", "dz", "grip"], rate_hz=20.0)},
    )


def build_store(path: Path, n: int = 5, *, action_free: tuple[int, ...] = (1,), depth: bool = False,
                split: bool = True, **kw: object) -> Path:
    """A store of ``n`` episodes; those in ``action_free`` have no actions; a seeded default split."""
    with Store.open_or_create(path, command="test build") as st:
        with st.operation("test build"):
            for i in range(n):
                st.append_episode(make_episode(i, actions=i not in action_free, depth=depth, **kw))  # type: ignore[arg-type]
    if split:
        with Store.open(path, mode="a") as st:
            split_fractions(st, "default", val=0.4, seed=0, stratify=[])
    return path
