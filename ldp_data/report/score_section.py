"""The report's scores section: each method's main score (``ldp-data score``) by role — a
histogram per role and the lowest-scored episodes, with first / middle / last frames when the
store has a camera."""

from __future__ import annotations

from typing import Any

import numpy as np

from ldp_data.report.scan import ROLE_COLORS, ROLES, SideScan

LOWEST = 5


def main_scores(s: SideScan) -> list[str]:
    from ldp_data.scores import PARTS

    names = set(s.store.score_names)
    return [PARTS[m][0] for m in PARTS if PARTS[m][0] in names]


def numbers(s: SideScan, bins: int = 24) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in main_scores(s):
        scored = [r for r in s.recs if name in r.scores]
        if not scored:
            out[name] = {"scored": 0, "by_role": {}, "lowest": []}
            continue
        vals = np.array([r.scores[name] for r in scored])
        edges = np.linspace(vals.min(), vals.max() + 1e-12, bins + 1)
        by_role: dict[str, Any] = {}
        for ri, rl in enumerate(ROLES):
            v = np.array([r.scores[name] for r in scored if s.role_index[r.id] == ri])
            if len(v):
                by_role[rl] = {"episodes": int(len(v)), "median": float(np.median(v)),
                               "q25": float(np.quantile(v, 0.25)), "q75": float(np.quantile(v, 0.75)),
                               "hist": np.histogram(v, bins=edges)[0].tolist()}
        order = sorted(scored, key=lambda r: (r.scores[name], r.id))[:LOWEST]
        out[name] = {"scored": len(scored), "unscored": len(s.recs) - len(scored), "edges": edges.tolist(),
                     "by_role": by_role,
                     "lowest": [{"id": r.id, "role": ROLES[s.role_index[r.id]], "key": r.source_key,
                                 "value": r.scores[name]} for r in order]}
    return out


def histograms(sides: list[SideScan], nums: list[dict[str, Any]]) -> Any:
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(n for d in nums for n in d if d[n]["scored"]))
    if not names:
        return None
    fig, axes = plt.subplots(len(sides), len(names), figsize=(max(3.4 * len(names), 4), 2.6 * len(sides) + 0.4),
                             squeeze=False)
    for si, (s, d) in enumerate(zip(sides, nums, strict=True)):
        for ci, name in enumerate(names):
            ax = axes[si, ci]
            sc = d.get(name)
            if not sc or not sc["scored"]:
                ax.axis("off")
                continue
            edges = np.asarray(sc["edges"])
            for rl, v in sc["by_role"].items():
                ax.stairs(v["hist"], edges, color=ROLE_COLORS[rl], label=rl, lw=1.4)
            ax.set_title(f"{s.label + ': ' if len(sides) > 1 else ''}{name} (higher = better)")
            ax.legend(fontsize=6)
    fig.tight_layout()
    return fig


def lowest_frames(sides: list[SideScan], nums: list[dict[str, Any]]) -> Any:
    """First / middle / last frames of each side's lowest-scored episodes (first camera)."""
    import matplotlib.pyplot as plt

    rows = []
    for s, d in zip(sides, nums, strict=True):
        if not s.cameras:
            continue
        cam = s.cameras[0]
        for name, sc in d.items():
            for item in sc["lowest"][:3]:
                rec = s.store.episode(item["id"])
                if cam not in rec.streams or rec.length < 1:
                    continue
                frames = [s.store.read_steps(rec.id, t, t + 1, streams=[cam])[cam][0]
                          for t in (0, rec.length // 2, rec.length - 1)]
                rows.append((s.label, name, item, frames))
    if not rows:
        return None
    fig, axes = plt.subplots(len(rows), 3, figsize=(4.2, 1.4 * len(rows) + 0.6), squeeze=False)
    for r, (label, name, item, frames) in enumerate(rows):
        for c in range(3):
            ax = axes[r, c]
            ax.set_xticks([])
            ax.set_yticks([])
            img = frames[c]
            ax.imshow(img[..., 0] if img.shape[-1] == 1 else img[..., :3], cmap="gray" if img.shape[-1] == 1 else None,
                      interpolation="nearest")
            for sp in ax.spines.values():
                sp.set_edgecolor(ROLE_COLORS[item["role"]])
                sp.set_linewidth(2.5)
            if c == 0:
                ax.set_ylabel(f"{label + ' ' if len(sides) > 1 else ''}#{item['id']}", fontsize=6)
            ax.set_title(f"{name} {item['value']:.3g} · {('first', 'middle', 'last')[c]}", fontsize=5)
    fig.suptitle("lowest-scored episodes: first / middle / last frames")
    fig.tight_layout()
    return fig
