"""Export to robomimic's HDF5 (``formats.md`` §1.1), the file robomimic's ``SequenceDataset``
and ``scripts/train.py`` read.

The demos are written by :class:`~ldp_data.sources.robomimic_write.RobomimicWriter` (the writer
rollouts use), one ``data/demo_<k>`` per selected episode, in selection order::

    data/                 attrs: total, env_args (JSON), image_orientation, writer, ldp_data (JSON)
      demo_<k>/           attrs: num_samples, success (when known), ldp_* (the store's flags)
        obs/<key>         the observation each action was taken from   (store stream obs/<key>)
        next_obs/<key>    the observation after it
        actions           (N, A) float64, never NaN                     (store stream action)
        rewards, dones    (N,) float64 / int64                          (reward / done, else filled)
        states            (N, S) float64                                (state, when the store has it)
        action_valid      (N,) bool: False where the action is held (a teleop dropout)
    mask/<key>            demo names (byte strings): tags, splits, flags, quality

``N`` is the number of rows with an action (:func:`~ldp_data.interop.common.train_rows`): a
final observation becomes ``next_obs[-1]``; a row without an action inside an episode holds
the previous valid one, with ``action_valid`` False. An episode with no ``reward`` / ``done``
stream gets rewards 0 and dones 1 on its last step (robomimic's loader reads both by default),
marked ``ldp_filled`` so that ``ingest robomimic`` leaves them out again.

Masks: every tag as ``mask/<tag>`` (robomimic's convention; ``ingest robomimic`` reads each
mask back as a tag), every split as ``mask/<split>_<part>`` (``default_train``,
``default_val``: pass them as ``train.hdf5_filter_key`` / ``hdf5_validation_filter_key``),
``mask/ldp_optimal`` / ``ldp_suboptimal`` / ``ldp_success`` / ``ldp_failure`` and
``mask/ldp_quality_<q>``. The split and flag masks are listed in ``data.attrs['ldp_data']``
(``derived_masks``), which ``ingest robomimic`` does not turn into tags.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ldp_data.episode import Episode
from ldp_data.errors import ConfigError
from ldp_data.interop.common import (
    FORMAT_VERSION,
    TRISTATE_CODE,
    ExportResult,
    read_export_steps,
    select_for_export,
    train_rows,
)
from ldp_data.interop.models import RobomimicAttrs
from ldp_data.store import Store

WRITER = "ldp-data export"
WRITTEN = ("action", "reward", "done", "state")  # besides obs/*


def _check_out(out: Path, store_path: Any, overwrite: bool) -> None:
    if "://" not in str(store_path):
        sp = Path(store_path).resolve()
        o = out.resolve()
        if o == sp or sp in o.parents or o in sp.parents:
            raise ConfigError(f"{out}: the output file must not be the store or lie inside it ({store_path})")
    if out.exists() and out.is_dir():
        raise ConfigError(f"{out}: is a folder; robomimic export writes one HDF5 file (e.g. {out.name}.hdf5)")
    if out.exists() and not overwrite:
        raise ConfigError(f"{out}: exists; choose another output file or pass --overwrite")


def _env_args(store: Store, ep_id: int, task: str) -> tuple[dict[str, Any], bool]:
    """robomimic's ``env_args`` of the first episode's source file, else a minimal one."""
    attrs = store.episode_attrs(ep_id)
    for holder in (attrs.get("file") if isinstance(attrs, dict) else None, attrs):
        if isinstance(holder, dict) and isinstance(holder.get("env_args"), dict):
            return holder["env_args"], True
    return {"env_name": task, "env_version": None, "type": None, "env_kwargs": {}}, False


def export_robomimic(
    store: Store,
    out: str | Path,
    *,
    where: str | None = None,
    split: str | None = None,
    overwrite: bool = False,
    drop_action_free: bool = False,
    flip_images: bool = False,
    on_total: Callable[[int], None] | None = None,
    on_episode: Callable[[int], None] | None = None,
) -> ExportResult:
    """Write the selected episodes as one robomimic HDF5 file at ``out`` (see the module doc).

    ``flip_images`` stores renders flipped vertically, robomimic's native orientation (for
    rollouts in robosuite); the default keeps the store's upright frames."""
    from ldp_data.sources.robomimic_write import RobomimicWriter

    t0 = time.perf_counter()
    out = Path(out)
    _check_out(out, store.path, overwrite)
    sel = select_for_export(store, where, split, fmt="robomimic", requires_actions=True,
                            drop_action_free=drop_action_free)
    recs = sel.records
    obs = [s for s in sel.streams if s.startswith("obs/")]
    if not obs:
        raise ConfigError(f"{store.path}: the selection has no obs/* streams; robomimic files need observations")
    skipped = [s for s in sel.streams if not s.startswith("obs/") and s not in WRITTEN]
    env_args, known = _env_args(store, recs[0].id, recs[0].task)
    if on_total:
        on_total(len(recs))
    masks: dict[str, list[str]] = {}
    derived: set[str] = set()

    def member(key: str, demo: str, is_derived: bool) -> None:
        masks.setdefault(key, []).append(demo)
        if is_derived:
            derived.add(key)

    tags = {t for r in recs for t in r.tags}
    flag_masks = ({f"{k}_{v}" for r in recs for k, v in r.splits.items()}
                  | {f"ldp_quality_{r.quality}" for r in recs if r.quality}
                  | {"ldp_optimal", "ldp_suboptimal", "ldp_success", "ldp_failure"})
    names = tags | flag_masks
    clash = sorted(tags & flag_masks)
    if clash:
        raise ConfigError(f"{store.path}: tag '{clash[0]}' has the name of a split/flag mask (mask/{clash[0]}); "
                          f"rename the tag or the split")
    bad = sorted(k for k in names if "/" in k or k in (".", ""))
    if bad:
        raise ConfigError(f"{store.path}: '{bad[0]}' cannot be an HDF5 mask name (no '/')")
    frames = held = filled = final_lost = 0
    writer = RobomimicWriter(out, env_args, flip_images=flip_images, overwrite=True)
    try:
        for rec in recs:
            data = read_export_steps(store, rec, sel.streams)
            tr = train_rows(rec, data, where=str(store.path))
            n, m = rec.length, tr.kept
            streams = {k: v for k, v in data.items() if k.startswith("obs/") or k in WRITTEN}
            streams["action"] = np.concatenate([tr.action, data["action"][m:]])
            ep = Episode(streams=streams, source_kind=rec.source_kind, source_uri=rec.source_uri,
                         source_key=rec.source_key, success=rec.success, terminal_obs=m < n)
            filled += ("reward" not in streams) + ("done" not in streams)
            # a final observation's reward / state (NaN when ingested from robomimic) have no row here
            final_lost += any(k in data and np.isfinite(data[k][m:]).any() for k in ("reward", "state")) if m < n else 0
            demo = writer.add(ep, action_valid=tr.valid, fill_missing=True, attrs={
                "ldp_store_id": rec.id, "ldp_content_hash": rec.content_hash, "ldp_task": rec.task,
                "ldp_optimal": TRISTATE_CODE[rec.optimal], "ldp_success": TRISTATE_CODE[rec.success],
                "ldp_quality": rec.quality or "", "ldp_tags": sorted(rec.tags), "ldp_splits": dict(rec.splits),
                "ldp_source_kind": rec.source_kind, "ldp_source_uri": rec.source_uri,
                "ldp_source_key": rec.source_key, "ldp_terminal_obs": m < n, "ldp_held_actions": tr.held,
            })
            for tag in sorted(rec.tags):
                member(tag, demo, False)
            for name, part in sorted(rec.splits.items()):
                member(f"{name}_{part}", demo, True)
            if rec.optimal is not None:
                member("ldp_optimal" if rec.optimal else "ldp_suboptimal", demo, True)
            if rec.success is not None:
                member("ldp_success" if rec.success else "ldp_failure", demo, True)
            if rec.quality:
                member(f"ldp_quality_{rec.quality}", demo, True)
            frames += m
            held += tr.held
            if on_episode:
                on_episode(n)
        writer.close(masks=masks, writer=WRITER, attrs={"ldp_data": RobomimicAttrs(
            version=FORMAT_VERSION, derived_masks=sorted(derived), env_args_from_source=known,
            streams={s: sel.specs[s] for s in sel.streams}, not_written=skipped,
            split_names=sorted({k for r in recs for k in r.splits}),
        ).model_dump(mode="json")})
    except BaseException:
        writer.abort()
        raise
    return ExportResult(format="robomimic", out=str(out), episodes=len(recs), frames=frames, streams=sel.streams,
                        dropped_action_free=len(sel.dropped_action_free), seconds=time.perf_counter() - t0,
                        extra={"masks": sorted(masks), "held_actions": held, "filled_datasets": filled,
                               "final_reward_or_state_not_written": final_lost,
                               "not_written": skipped, "env_args_from_source": known})

