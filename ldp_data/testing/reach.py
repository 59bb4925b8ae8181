"""Synthetic state-only reaching episodes with graded defects, for the scores' tests and benchmark.

A point "end effector" is driven towards a random target by a saturating P-controller through
delta-position actions until it arrives (or ``length`` actions); ``noise`` adds Gaussian noise to
every action (a shaky operator: the path jitters and the action is less predictable from the
state), ``head`` / ``tail`` add still steps before the start and after the end, and ``pauses``
adds still stretches inside. Streams follow the robosuite
names (``obs/robot0_eef_pos``, ``obs/object`` = the target, ``obs/goal_rel`` = target − position,
``action`` = 3 deltas + gripper).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ldp_data.episode import Episode, StreamInfo

STEP = 0.02  # metres per unit action


def reach_episode(i: int, *, noise: float = 0.0, head: int = 0, tail: int = 0, pauses: int = 0, length: int = 80,
                  seed: int = 0, success: bool | None = True, tags: tuple[str, ...] = (),
                  target_side: float | None = None) -> Episode:
    rng = np.random.default_rng([seed, i])
    pos = np.array([0.0, 0.0, 0.9]) + rng.normal(0, 0.02, 3)
    target = pos + rng.uniform(-0.25, 0.25, 3)
    if target_side is not None:  # put the target on one side (x) of the start: states separate
        target[0] = pos[0] + target_side * rng.uniform(0.1, 0.25)
    pause_at = set(rng.choice(np.arange(3, 10), size=pauses, replace=False).tolist()) if pauses else set()
    rows, acts = [], []
    still = np.array([0.0, 0.0, 0.0, -1.0])
    for _ in range(head):
        rows.append(pos.copy())
        acts.append(still)
    for t in range(length):
        if np.abs(target - pos).max() < 3e-3:  # arrived
            break
        if t in pause_at:
            for _ in range(6):
                rows.append(pos.copy())
                acts.append(still)
        a = np.clip(20.0 * (target - pos), -1, 1) + noise * rng.normal(size=3)
        rows.append(pos.copy())
        acts.append(np.r_[a, -1.0])
        pos = pos + STEP * np.clip(a, -1, 1)
    for _ in range(tail):
        rows.append(pos.copy())
        acts.append(still)
    rows.append(pos.copy())  # the final observation, no action after it
    n = len(rows)
    action = np.full((n, 4), np.nan, dtype=np.float32)
    action[:-1] = np.asarray(acts, dtype=np.float32)
    eef = np.asarray(rows, dtype=np.float32)
    return Episode(
        streams={"obs/robot0_eef_pos": eef, "obs/object": np.repeat(target[None].astype(np.float32), n, axis=0),
                 "obs/goal_rel": (target[None] - eef).astype(np.float32), "action": action},
        source_kind="synthetic", source_uri="synthetic://reach", source_key=f"seed_{seed}/ep_{i}",
        task="Reach", optimal=success, success=success, tags=list(tags), terminal_obs=True,
        stream_info={"action": StreamInfo(rate_hz=20.0, units="normalized"),
                     "obs/robot0_eef_pos": StreamInfo(rate_hz=20.0, units="m")},
    )


def write_reach_store(path: str | Path, levels: list[dict], per_level: int, *, seed: int = 0,
                      length: int = 80) -> Path:
    """A store of ``per_level`` episodes for each dict of :func:`reach_episode` keywords, tagged
    ``level:K`` (K = the dict's index); episodes are appended one at a time (memory: one)."""
    from ldp_data.store import Store

    with Store.open_or_create(path, command="synthetic reach") as st, st.operation("synthetic reach", {}):
        i = 0
        for k, kw in enumerate(levels):
            for _ in range(per_level):
                st.append_episode(reach_episode(i, seed=seed, length=length, tags=(f"level:{k}",), **kw))
                i += 1
    return Path(path)
