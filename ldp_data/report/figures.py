"""The report's figures (matplotlib, Agg backend). Every function takes every side of the report
(one, or two with ``--compare``) and draws them as rows on shared axes; it returns the figure or
None when there is nothing to draw."""

from __future__ import annotations

from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LinearSegmentedColormap, LogNorm  # noqa: E402

from ldp_data.report.scan import ROLE_COLORS, ROLES, SideScan  # noqa: E402

plt.rcParams.update({"font.size": 8, "axes.titlesize": 9, "figure.dpi": 100})


def _roles_present(sides: list[SideScan]) -> list[str]:
    present = set()
    for s in sides:
        for r in s.recs:
            present.add(ROLES[s.role_index[r.id]])
    return [r for r in ROLES if r in present]


def _cmap(role: str) -> LinearSegmentedColormap:
    """Light tint (1 step) to the role's colour (the densest cell); empty cells stay white."""
    rgb = np.array(matplotlib.colors.to_rgb(ROLE_COLORS[role]))
    return LinearSegmentedColormap.from_list(role, [0.3 * rgb + 0.7, rgb, 0.55 * rgb]).with_extremes(bad="#ffffff")


def _grid(n_rows: int, n_cols: int, w: float = 2.6, h: float = 2.4) -> tuple[Any, np.ndarray]:
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(max(w * n_cols, 4), h * n_rows + 0.4), squeeze=False)
    return fig, axes


def composition(sides: list[SideScan]) -> Any:
    fig, axes = _grid(len(sides), 2, w=4.2, h=2.8)
    for row, s in enumerate(sides):
        sources = sorted({r.source_kind for r in s.recs}) or ["(none)"]
        for col, what in enumerate(("episodes", "frames")):
            ax = axes[row, col]
            bottom = np.zeros(len(sources))
            for rl in ROLES:
                vals = np.array([sum((r.length if what == "frames" else 1) for r in s.recs
                                     if r.source_kind == src and ROLES[s.role_index[r.id]] == rl) for src in sources])
                if vals.any():
                    ax.bar(sources, vals, bottom=bottom, color=ROLE_COLORS[rl], label=rl)
                    bottom += vals
            ax.set_title(f"{s.label}: {what} by source × role")
            if not s.recs:
                ax.text(0.5, 0.5, "no episodes", ha="center", va="center", transform=ax.transAxes)
            if col == 0 and s.recs:
                ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _density(sides: list[SideScan], attr: str, axes_names: tuple[str, str], title: str) -> Any:
    roles = [r for r in _roles_present(sides) if any(getattr(s, attr, None) is not None and getattr(s, attr)[ROLES.index(r)].any() for s in sides)]
    if not roles:
        return None
    fig, axes = _grid(len(sides), len(roles) + 1)
    for row, s in enumerate(sides):
        h = getattr(s, attr, None)
        e = s.edges
        key = {"eef_xy": ("eef", 0, 1), "eef_xz": ("eef", 0, 2)}.get(attr)
        if key:
            ex, ey = e["eef"][key[1]], e["eef"][key[2]]
        else:
            pe = e["joint_pca"] if attr == "joint_pca" else e["latent_pca"][attr.split(":", 1)[1]]
            ex, ey = pe["x"], pe["y"]
        if h is None and attr.startswith("latent:"):
            h = s.latent_pca.get(attr.split(":", 1)[1])
        extent = (ex[0], ex[-1], ey[0], ey[-1])
        overlay = np.ones((len(ey) - 1, len(ex) - 1, 3))
        for col, rl in enumerate(roles):
            ax = axes[row, col]
            d = h[ROLES.index(rl)].T if h is not None else np.zeros((len(ey) - 1, len(ex) - 1))
            if d.any():
                ax.imshow(np.ma.masked_equal(d, 0), origin="lower", extent=extent, aspect="auto", cmap=_cmap(rl),
                          norm=LogNorm(vmin=1, vmax=max(d.max(), 2)), interpolation="nearest")
                rgb = np.array(matplotlib.colors.to_rgb(ROLE_COLORS[rl]))
                w = (d > 0)[..., None] * 0.55
                overlay = overlay * (1 - w) + rgb * w
            else:
                ax.text(0.5, 0.5, "no steps", ha="center", va="center", transform=ax.transAxes)
            ax.set_xlim(ex[0], ex[-1])
            ax.set_ylim(ey[0], ey[-1])
            ax.set_title(f"{s.label}: {rl}" if len(sides) > 1 else rl)
            ax.set_xlabel(axes_names[0])
            ax.set_ylabel(axes_names[1])
        ax = axes[row, len(roles)]
        ax.imshow(overlay, origin="lower", extent=extent, aspect="auto", interpolation="nearest")
        ax.set_title("where each role goes (overlay)")
        ax.set_xlabel(axes_names[0])
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def eef_top(sides: list[SideScan]) -> Any:
    if not any("eef" in s.edges for s in sides):
        return None
    return _density(sides, "eef_xy", ("x", "y"), f"end-effector position, top view (x-y): {sides[0].eef}, steps (log)")


def eef_side(sides: list[SideScan]) -> Any:
    if not any("eef" in s.edges for s in sides):
        return None
    return _density(sides, "eef_xz", ("x", "z"), f"end-effector position, side view (x-z): {sides[0].eef}, steps (log)")


def joint_pca(sides: list[SideScan]) -> Any:
    if not any("joint_pca" in s.edges for s in sides):
        return None
    ex = sides[0].edges["joint_pca"]["explained"]
    return _density(sides, "joint_pca", (f"PC1 ({ex[0]:.0%})", f"PC2 ({ex[1]:.0%})"),
                    f"joint space {sides[0].joint}: PCA projection, steps (log)")


def latent_pca(sides: list[SideScan], key: str) -> Any:
    if not any(key in s.edges.get("latent_pca", {}) for s in sides):
        return None
    for s in sides:
        setattr(s, f"latent:{key}", s.latent_pca.get(key))
    ex = sides[0].edges["latent_pca"][key]["explained"]
    return _density(sides, f"latent:{key}", (f"PC1 ({ex[0]:.0%})", f"PC2 ({ex[1]:.0%})"),
                    f"{key}: PCA projection of latents, steps (log)")


def coverage_cells(sides: list[SideScan]) -> Any:
    """Top view of the coverage cells, one panel per z layer: which roles reach each cell."""
    n = sides[0].cfg.cells
    if not any(getattr(s, "cells", None) is not None and s.cells.any() for s in sides):
        return None
    cats = {"expert + others": "#1f77b4", "expert only": "#9ecae1", "only suboptimal": "#d62728",
            "only action-free": "#2ca02c", "no expert (mixed)": "#ff7f0e", "empty": "#f4f4f4"}
    fig, axes = _grid(len(sides), n, w=2.2, h=2.3)
    e = sides[0].edges["cells"]
    for row, s in enumerate(sides):
        for k in range(n):
            ax = axes[row, k]
            img = np.zeros((n, n, 3))
            for i in range(n):
                for j in range(n):
                    roles = [ROLES[ri] for ri in range(len(ROLES)) if s.cells[ri, i, j, k]]
                    if not roles:
                        c = "empty"
                    elif roles == ["expert"]:
                        c = "expert only"
                    elif "expert" in roles:
                        c = "expert + others"
                    elif roles == ["suboptimal"]:
                        c = "only suboptimal"
                    elif roles == ["action-free"]:
                        c = "only action-free"
                    else:
                        c = "no expert (mixed)"
                    img[j, i] = matplotlib.colors.to_rgb(cats[c])
            ax.imshow(img, origin="lower", extent=(e[0][0], e[0][-1], e[1][0], e[1][-1]), aspect="auto",
                      interpolation="nearest")
            ax.set_title(f"{s.label + ': ' if len(sides) > 1 else ''}z ∈ [{e[2][k]:.3g}, {e[2][k + 1]:.3g})")
            ax.set_xlabel("x")
            if k == 0:
                ax.set_ylabel("y")
    handles = [matplotlib.patches.Patch(color=c, label=name) for name, c in cats.items()]
    fig.legend(handles=handles, loc="lower center", ncol=len(cats), fontsize=7)
    fig.suptitle(f"coverage cells of {sides[0].eef} ({n}×{n}×{n}): which roles reach each cell")
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    return fig


def object_init(sides: list[SideScan]) -> Any:
    if not any(s.obj_init for s in sides):
        return None
    fig, axes = _grid(1, len(sides), w=4.0, h=3.4)
    for col, s in enumerate(sides):
        ax = axes[0, col]
        for rl in ROLES:
            pts = np.array([xyz for _, ri, xyz in s.obj_init if ROLES[ri] == rl])
            if len(pts):
                ax.scatter(pts[:, 0], pts[:, 1], s=10, color=ROLE_COLORS[rl], label=rl, alpha=0.7)
        ax.set_title(f"{s.label}: object initial position (x-y), {s.obj}")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        if s.obj_init:
            ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def joint_ranges(sides: list[SideScan]) -> Any:
    if not any(s.joint_m is not None and s.joint_m.n.any() for s in sides):
        return None
    dim = max(s.joint_dim for s in sides)
    fig, axes = _grid(len(sides), 1, w=max(5.0, 0.5 * dim), h=2.8)
    for row, s in enumerate(sides):
        ax = axes[row, 0]
        if s.joint_m is None:
            continue
        roles = [ROLES.index(r) for r in ROLES if s.joint_m.n[ROLES.index(r)]]
        width = 0.8 / max(len(roles), 1)
        for n, ri in enumerate(roles):
            x = np.arange(s.joint_dim) + (n - (len(roles) - 1) / 2) * width
            lo, hi = s.joint_m.lo[ri], s.joint_m.hi[ri]
            ax.bar(x, hi - lo, bottom=lo, width=width, color=ROLE_COLORS[ROLES[ri]], label=ROLES[ri], alpha=0.85)
        ax.set_xticks(np.arange(s.joint_dim))
        ax.set_xticklabels(s.joint_names, rotation=45, ha="right", fontsize=6)
        ax.set_title(f"{s.label}: per-joint range by role ({s.joint})")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def actions(sides: list[SideScan]) -> Any:
    act_sides = [s for s in sides if s.has_action and s.act_hist is not None and s.act_hist.any()]
    if not act_sides:
        return None
    dim = act_sides[0].action_dim
    cols = min(dim, 4)
    rows_per = -(-dim // cols)
    fig, axes = _grid(rows_per * len(sides), cols, w=2.6, h=2.0)
    for si, s in enumerate(sides):
        for j in range(dim):
            ax = axes[si * rows_per + j // cols, j % cols]
            if s.act_hist is None or "action" not in s.edges:
                ax.axis("off")
                continue
            e = s.edges["action"][j]
            for ri, rl in enumerate(ROLES):
                h = s.act_hist[ri, j]
                if h.any():
                    ax.stairs(h / h.sum(), e, color=ROLE_COLORS[rl], label=rl)
            lo, hi = s.edges["action_limits"]
            for v in (lo[j], hi[j]):
                ax.axvline(v, color="#444", lw=0.6, ls="--")
            ax.set_title(f"{s.label + ': ' if len(sides) > 1 else ''}{s.action_names[j]}")
            if j == 0:
                ax.legend(fontsize=6)
        for j in range(dim, rows_per * cols):
            axes[si * rows_per + j // cols, j % cols].axis("off")
    fig.suptitle("actions per dimension, share of valid steps by role (dashed: limits)")
    fig.tight_layout()
    return fig


def lengths(sides: list[SideScan]) -> Any:
    if not any(s.recs for s in sides):
        return None
    all_len = [r.length for s in sides for r in s.recs]
    edges = np.linspace(min(all_len), max(all_len) + 1, min(40, max(all_len) - min(all_len) + 2))
    fig, axes = _grid(1, 2 * len(sides), w=3.6, h=2.8)
    for si, s in enumerate(sides):
        ax = axes[0, 2 * si]
        for rl in ROLES:
            v = [r.length for r in s.recs if ROLES[s.role_index[r.id]] == rl]
            if v:
                ax.hist(v, bins=edges, histtype="step", color=ROLE_COLORS[rl], label=rl, lw=1.4)
        ax.set_title(f"{s.label}: episode length by role")
        ax.set_xlabel("steps")
        ax.legend(fontsize=7)
        ax = axes[0, 2 * si + 1]
        succ = s.episodes_numbers()["success_by_source"]
        names = list(succ)
        for k, (lab, col) in enumerate((("true", "#2ca02c"), ("false", "#d62728"), ("unknown", "#bbbbbb"))):
            bottom = [sum(succ[n][x] for x in ("true", "false", "unknown")[:k]) for n in names]
            ax.bar(names, [succ[n][lab] for n in names], bottom=bottom, color=col, label=f"success {lab}")
        for i, n in enumerate(names):
            if succ[n]["rate"] is not None:
                ax.text(i, sum(succ[n][x] for x in ("true", "false", "unknown")), f"{succ[n]['rate']:.0%}",
                        ha="center", va="bottom")
        ax.set_title(f"{s.label}: success by source")
        top = max((sum(succ[n][x] for x in ("true", "false", "unknown")) for n in names), default=1)
        ax.set_ylim(0, top * 1.3)
        ax.legend(fontsize=7, loc="upper right", ncol=3)
    fig.tight_layout()
    return fig


def brightness(sides: list[SideScan]) -> Any:
    cams = list(dict.fromkeys(c for s in sides for c in s.cameras))
    if not cams or not any(s.bright[c]["n"].any() for s in sides for c in s.cameras):
        return None
    fig, axes = _grid(len(sides), len(cams), w=3.4, h=2.4)
    centers = np.linspace(2, 254, 64)
    for si, s in enumerate(sides):
        for ci, cam in enumerate(cams):
            ax = axes[si, ci]
            b = s.bright.get(cam)
            if b is None:
                ax.axis("off")
                continue
            for ri, rl in enumerate(ROLES):
                if b["n"][ri]:
                    ax.plot(centers, b["hist"][ri] / b["n"][ri], color=ROLE_COLORS[rl], label=rl)
            ax.set_xlim(0, 255)
            ax.set_title(f"{s.label + ': ' if len(sides) > 1 else ''}{cam} mean brightness")
            ax.legend(fontsize=6)
    fig.tight_layout()
    return fig


def frame_grid(sides: list[SideScan], cam: str, sampled: list[list[tuple[str, int, list[np.ndarray]]]]) -> Any:
    """``sampled[side]`` = [(role, episode id, [first, middle, last])]: one row per side × role,
    each sampled episode's three frames side by side."""
    rows: list[tuple[str, str, list[tuple[int, list[np.ndarray]]]]] = []
    for s, items in zip(sides, sampled, strict=True):
        for rl in ROLES:
            eps = [(ep, fr) for r, ep, fr in items if r == rl]
            if eps:
                rows.append((s.label, rl, eps))
    if not rows:
        return None
    k = max(len(eps) for _, _, eps in rows)
    fig, axes = plt.subplots(len(rows), 3 * k, figsize=(max(1.15 * 3 * k, 4), 1.35 * len(rows) + 0.6), squeeze=False)
    for r, (label, rl, eps) in enumerate(rows):
        for c in range(3 * k):
            ax = axes[r, c]
            ax.set_xticks([])
            ax.set_yticks([])
            if c // 3 >= len(eps):
                ax.axis("off")
                continue
            ep, frames = eps[c // 3]
            img = frames[c % 3]
            ax.imshow(img[..., 0] if img.shape[-1] == 1 else img[..., :3], cmap="gray" if img.shape[-1] == 1 else None,
                      interpolation="nearest")
            for sp in ax.spines.values():
                sp.set_edgecolor(ROLE_COLORS[rl])
                sp.set_linewidth(2.5)
            ax.set_title(f"#{ep} {('first', 'middle', 'last')[c % 3]}", fontsize=6)
            if c == 0:
                ax.set_ylabel(f"{label + ' ' if len(sides) > 1 else ''}{rl}", fontsize=7, color=ROLE_COLORS[rl])
    fig.suptitle(f"{cam}: first / middle / last frames of sampled episodes")
    fig.tight_layout()
    return fig
