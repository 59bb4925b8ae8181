"""Build the coverage report: scan, draw, write ``report.html`` + ``*.png`` + ``report.json``."""

from __future__ import annotations

import base64
import html
import io
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ldp_data import __version__
from ldp_data.errors import ConfigError, StoreError
from ldp_data.report import figures as F
from ldp_data.report import score_section
from ldp_data.report.config import ReportConfig
from ldp_data.report.scan import ROLE_COLORS, ROLES, Progress, SideScan, shared_edges
from ldp_data.store import Store
from ldp_data.store.query import as_query

REPORT_VERSION = 1


@dataclass
class ReportResult:
    out: Path
    html: Path
    json: Path
    pngs: list[Path]
    numbers: dict[str, Any]
    seconds: float


def _side(store: Store, query: str | None, cfg: ReportConfig, label: str) -> SideScan:
    try:
        q = as_query(query)
    except ValueError as exc:
        raise ConfigError(f"query '{query}': {exc}") from None
    return SideScan(store, store.episodes(q), cfg, label, q.text)


def _is_store(value: str) -> bool:
    return "://" in value or (Path(value) / "zarr.json").exists()


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def _sample_frames(s: SideScan, cam: str, per_role: int, seed: int) -> list[tuple[str, int, list[np.ndarray]]]:
    rng = np.random.default_rng(seed)
    out = []
    for rl in ROLES:
        ids = [r for r in s.recs if ROLES[s.role_index[r.id]] == rl and cam in r.streams]
        if not ids:
            continue
        pick = sorted(rng.choice(len(ids), size=min(per_role, len(ids)), replace=False).tolist())
        for i in pick:
            rec = ids[i]
            frames = [s.store.read_steps(rec.id, t, t + 1, streams=[cam])[cam][0]
                      for t in (0, rec.length // 2, rec.length - 1)]
            out.append((rl, rec.id, frames))
    return out


def build_report(
    store_path: str | Path,
    out: str | Path,
    *,
    where: str | None = None,
    compare: str | None = None,
    config: ReportConfig | None = None,
    progress: Progress | None = None,
) -> ReportResult:
    """Write the coverage report of ``store_path`` (episodes matching ``where``) into ``out``.

    ``compare`` is another store (path or URL) or a query on the same store (e.g.
    ``split:default=val``); its figures are drawn beside the first side's on shared axes.
    """
    t0 = time.perf_counter()
    cfg = (config or ReportConfig()).with_preset()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    stores: list[Store] = []
    try:
        main = Store.open(store_path)
        stores.append(main)
        name = Path(str(store_path)).name if "://" not in str(store_path) else str(store_path)
        sides = [_side(main, where, cfg, "A" if compare else name)]
        if compare:
            if _is_store(compare):
                try:
                    other = Store.open(compare)
                except StoreError as exc:
                    raise ConfigError(f"--compare {compare}: {exc}") from None
                stores.append(other)
                sides.append(_side(other, where, cfg, "B"))
            else:
                sides.append(_side(main, compare, cfg, "B"))
            sides[0].label, sides[1].label = "A", "B"
        total = 2 * sum(s.total_steps for s in sides)
        done = 0
        for s in sides:
            s.pass1(progress, done, total)
            done += s.total_steps
            s.check_frozen()
        edges = shared_edges(sides)
        for s in sides:
            s.pass2(edges, progress, done, total)
            done += s.total_steps
        sides_num = [s.numbers() for s in sides]
        score_nums = [score_section.numbers(s, cfg.bins // 2) for s in sides]
        for d, sc in zip(sides_num, score_nums, strict=True):
            d["scores"] = sc
        figs: list[tuple[str, str, Any]] = []  # (file stem, section, figure)

        def add(stem: str, section: str, fig: Any) -> None:
            if fig is not None:
                figs.append((stem, section, fig))

        add("composition", "composition", F.composition(sides))
        add("eef_top", "coverage", F.eef_top(sides))
        add("eef_side", "coverage", F.eef_side(sides))
        add("coverage_cells", "coverage", F.coverage_cells(sides))
        add("object_init", "coverage", F.object_init(sides))
        add("joint_ranges", "coverage", F.joint_ranges(sides))
        add("joint_pca", "coverage", F.joint_pca(sides))
        add("actions", "actions", F.actions(sides))
        add("episodes", "episodes", F.lengths(sides))
        for cam in dict.fromkeys(c for s in sides for c in s.cameras):
            sampled = [_sample_frames(s, cam, cfg.grid_episodes, cfg.seed) if cam in s.cameras else [] for s in sides]
            add("frames_" + cam.replace("/", "_"), "images", F.frame_grid(sides, cam, sampled))
        add("brightness", "images", F.brightness(sides))
        for key in dict.fromkeys(k for s in sides for k in s.latents):
            add("latent_" + key.replace("/", "_"), "images", F.latent_pca(sides, key))
        add("scores", "scores", score_section.histograms(sides, score_nums))
        add("scores_lowest", "scores", score_section.lowest_frames(sides, score_nums))
    finally:
        for st in stores:
            st.close()

    import matplotlib.pyplot as plt

    pngs: list[Path] = []
    embedded: dict[str, str] = {}
    for stem, _, fig in figs:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=100)
        plt.close(fig)
        data = buf.getvalue()
        p = out / f"{stem}.png"
        p.write_bytes(data)
        pngs.append(p)
        embedded[stem] = base64.b64encode(data).decode("ascii")
    numbers = {
        "report_version": REPORT_VERSION, "tool_version": __version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "config": cfg.model_dump(mode="json"), "compare": compare,
        "sides": sides_num, "figures": [f"{stem}.png" for stem, _, _ in figs],
    }
    numbers = _jsonable(numbers)
    json_path = out / "report.json"
    json_path.write_text(json.dumps(numbers, indent=1) + "\n")
    html_path = out / "report.html"
    html_path.write_text(render_html(numbers, [(stem, sec) for stem, sec, _ in figs], embedded))
    return ReportResult(out=out, html=html_path, json=json_path, pngs=pngs, numbers=numbers,
                        seconds=time.perf_counter() - t0)


# -- HTML ----------------------------------------------------------------------------------
_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:24px;color:#222;max-width:1500px}
h1{font-size:22px}h2{font-size:18px;border-bottom:1px solid #ddd;padding-bottom:4px;margin-top:32px}
h3{font-size:14px;margin:14px 0 6px}
table{border-collapse:collapse;font-size:12px;margin:6px 0 12px}
td,th{border:1px solid #ddd;padding:3px 7px;text-align:left}th{background:#f5f5f5}
td.n{text-align:right;font-variant-numeric:tabular-nums}
img{max-width:100%;border:1px solid #eee;margin:6px 0}
.sides{display:flex;gap:24px;flex-wrap:wrap}.side{flex:1;min-width:420px}
.note{background:#fff6db;border-left:4px solid #e0b000;padding:6px 10px;margin:6px 0;font-size:13px}
.flag{color:#b00;font-weight:600}.role{display:inline-block;width:10px;height:10px;margin-right:4px;border-radius:2px}
.muted{color:#777}
"""


def _e(x: Any) -> str:
    return html.escape(str(x))


def _table(headers: list[str], rows: list[list[Any]], numeric: set[int] | None = None) -> str:
    numeric = numeric or set()
    h = "".join(f"<th>{_e(c)}</th>" for c in headers)
    body = "".join("<tr>" + "".join(f"<td class='n'>{_e(v)}</td>" if i in numeric else f"<td>{v}</td>"
                                    for i, v in enumerate(r)) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def _role(rl: str) -> str:
    return f"<span class='role' style='background:{ROLE_COLORS.get(rl, '#000')}'></span>{_e(rl)}"


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _side_html(s: dict[str, Any], section: str) -> str:
    parts: list[str] = []
    c = s["composition"]
    if section == "composition":
        if not c["episodes"]:
            parts.append("<div class='note'>No episodes: the store (or the selection) is empty.</div>")
        parts.append(f"<p><b>{c['episodes']}</b> episodes, <b>{c['frames']}</b> frames"
                     + (f" (query <code>{_e(s['query'])}</code>)" if s["query"] else "") + "</p>")
        parts.append("<h3>By role</h3>" + _table(["role", "episodes", "frames"],
                                                  [[_role(k), v["episodes"], v["frames"]] for k, v in c["by_role"].items()], {1, 2}))
        parts.append("<h3>By source × optimal × has_actions</h3>" + _table(
            ["source", "optimal", "has_actions", "role", "episodes", "frames"],
            [[_e(g["source"]), g["optimal"], g["has_actions"], _role(g["role"]), g["episodes"], g["frames"]]
             for g in c["by_source_flags"]], {4, 5}))
        if c["by_split"]:
            parts.append("<h3>By split</h3>" + _table(["split", "part", "role", "episodes", "frames"],
                         [[_e(g["split"]), _e(g["part"]), _role(g["role"]), g["episodes"], g["frames"]] for g in c["by_split"]], {3, 4}))
        if c["by_tag"]:
            parts.append("<h3>By tag</h3>" + _table(["tag", "role", "episodes", "frames"],
                         [[_e(g["tag"]), _role(g["role"]), g["episodes"], g["frames"]] for g in c["by_tag"]], {2, 3}))
        rr = c["recipe_roles"]
        rows = [[_e(split), *(f"{v[k]['episodes']} ep / {v[k]['frames']} fr" for k in
                             ("vae", "planner", "idm_optimal", "idm_suboptimal", "val"))] for split, v in rr.items()]
        parts.append("<h3>What the default recipe's models would receive</h3>"
                     "<p class='muted'>VAE: every episode of the split outside its val parts; planner: optimal ones; "
                     "IDM: those with actions (optimal and suboptimal are mixed per batch).</p>"
                     + _table(["split", "VAE", "planner", "IDM optimal", "IDM suboptimal", "val"], rows))
    elif section == "coverage":
        cov = s["coverage"]
        for key in ("eef_key", "object_key", "joint_key"):
            parts.append(f"<span class='muted'>{key}: <code>{_e(cov[key])}</code></span> &nbsp; ")
        cells = cov.get("cells")
        if cells:
            parts.append(f"<p>End-effector box split into {cells['cells_per_axis']}³ cells: <b>{cells['occupied']}</b> "
                         f"reached; <span class='flag'>{cells['only_suboptimal']}</span> only by suboptimal data, "
                         f"<span class='flag'>{cells['only_action_free']}</span> only by action-free data, "
                         f"{cells['without_expert']} by no expert demo.</p>")
            parts.append(_table(["role", "cells reached"], [[_role(k), v] for k, v in cells["cells_by_role"].items()], {1}))
            flagged = [r for r in cells["cells"] if r["flag"]]
            if flagged:
                parts.append("<h3>Cells no expert demo reaches</h3>" + _table(
                    ["cell", "x", "y", "z", "steps by role", "called out"],
                    [[_e(r["cell"]), _e(f"{r['x'][0]:.3g}..{r['x'][1]:.3g}"), _e(f"{r['y'][0]:.3g}..{r['y'][1]:.3g}"),
                      _e(f"{r['z'][0]:.3g}..{r['z'][1]:.3g}"), _e(", ".join(f"{k} {v}" for k, v in r["steps"].items())),
                      f"<span class='flag'>{_e(r['flag'])}</span>"] for r in flagged[:200]]))
        elif cov.get("eef_key"):
            parts.append("<div class='note'>No end-effector steps to place in cells.</div>")
        if cov.get("eef_by_role"):
            parts.append("<h3>End-effector range by role</h3>" + _table(
                ["role", "steps", "x", "y", "z"],
                [[_role(k), v["steps"], *(f"{v['min'][i]:.3g} .. {v['max'][i]:.3g}" for i in range(3))]
                 for k, v in cov["eef_by_role"].items()], {1}))
        if cov.get("joint_by_role"):
            names = cov["joint_names"]
            rows = []
            for k, v in cov["joint_by_role"].items():
                rows.append([_role(k), v["steps"], *(f"{v['min'][i]:.3g} .. {v['max'][i]:.3g}" for i in range(len(names)))])
            parts.append("<h3>Joint ranges by role</h3>" + _table(["role", "steps", *names], rows, {1}))
    elif section == "actions":
        a = s["actions"]
        if a is None:
            parts.append("<div class='note'>The store has no action stream.</div>")
        else:
            free = a["action_free_steps"]
            parts.append(f"<p>{a['valid_steps']} steps with an action; action-free steps: "
                         + (", ".join(f"{_role(k)} {v}" for k, v in free.items()) or "none") + "</p>")
            if not a["valid_steps"]:
                parts.append("<div class='note'>No action-labelled steps in this selection "
                             "(only action-free episodes): nothing to train an IDM on.</div>")
            names = a["names"]
            rows = []
            for k, v in a["by_role"].items():
                at = a.get("at_limit_fraction", {}).get(k)
                for i, n in enumerate(names):
                    rows.append([_role(k), _e(n), _fmt(v["min"][i]), _fmt(v["max"][i]), _fmt(v["mean"][i]),
                                 _fmt(v["std"][i]), f"{at[i]:.1%}" if at else ""])
            if rows:
                lim = a.get("limits")
                parts.append("<h3>Ranges by role</h3>" + (f"<p class='muted'>limits: {lim['from']}</p>" if lim else "")
                             + _table(["role", "dim", "min", "max", "mean", "std", "at limit"], rows, {2, 3, 4, 5, 6}))
    elif section == "episodes":
        e = s["episodes"]
        parts.append("<h3>Length by role</h3>" + _table(["role", "episodes", "min", "median", "mean", "max"],
                     [[_role(k), v["episodes"], v["min"], _fmt(v["median"]), _fmt(v["mean"]), v["max"]]
                      for k, v in e["lengths_by_role"].items()], {1, 2, 3, 4, 5}))
        parts.append("<h3>Success by source</h3>" + _table(["source", "success", "failure", "unknown", "rate"],
                     [[_e(k), v["true"], v["false"], v["unknown"], "" if v["rate"] is None else f"{v['rate']:.1%}"]
                      for k, v in e["success_by_source"].items()], {1, 2, 3, 4}))
        o = s["outliers"]
        parts.append(f"<h3>Outliers ({len(o)})</h3>")
        if o:
            parts.append(_table(["episode", "role", "source key", "kind", "reason"],
                                [[x["id"], _role(x["role"]), _e(x["key"]), _e(x["kind"]), _e(x["reason"])] for x in o[:500]], {0}))
            if len(o) > 500:
                parts.append(f"<p class='muted'>… {len(o) - 500} more in report.json</p>")
        else:
            parts.append("<p class='muted'>none found</p>")
    elif section == "images":
        if not s["images"]:
            parts.append("<div class='note'>No image streams.</div>")
        for cam, v in s["images"].items():
            parts.append(f"<h3>{_e(cam)}: brightness (mean luminance per frame, 0-255)</h3>" + _table(
                ["role", "frames", "mean", "std", "min", "max"],
                [[_role(k), b["frames"], _fmt(b["mean"]), _fmt(b["std"]), _fmt(b["min"]), _fmt(b["max"])]
                 for k, b in v["brightness_by_role"].items()], {1, 2, 3, 4, 5}))
        for k, v in s["latents"].items():
            ex = v["explained"]
            parts.append(f"<p>{_e(k)}: {v['dim']} values per step"
                         + (f"; the 2 components shown explain {ex[0]:.0%} + {ex[1]:.0%} of the variance" if ex else "")
                         + "</p>")
    elif section == "scores":
        sc = s.get("scores") or {}
        if not sc:
            parts.append("<p class='muted'>No scores: compute some with <code>ldp-data score STORE --method "
                         "smoothness | idle | mi | success-classifier</code>.</p>")
        for name, v in sc.items():
            parts.append(f"<h3>{_e(name)} ({v['scored']} scored; higher = better)</h3>")
            if v["by_role"]:
                parts.append(_table(["role", "episodes", "q25", "median", "q75"],
                                    [[_role(k), r["episodes"], _fmt(r["q25"]), _fmt(r["median"]), _fmt(r["q75"])]
                                     for k, r in v["by_role"].items()], {1, 2, 3, 4}))
            if v["lowest"]:
                parts.append("<p class='muted'>lowest-scored</p>" + _table(
                    ["episode", "role", "source key", "score"],
                    [[x["id"], _role(x["role"]), _e(x["key"]), _fmt(x["value"])] for x in v["lowest"]], {0, 3}))
    return "".join(parts)


SECTIONS = [("composition", "1. Composition"), ("coverage", "2. State-space coverage"), ("actions", "3. Actions"),
            ("episodes", "4. Episodes"), ("images", "5. Images and latents"), ("scores", "6. Scores")]


def render_html(numbers: dict[str, Any], figs: list[tuple[str, str]], embedded: dict[str, str]) -> str:
    sides = numbers["sides"]
    title = " vs ".join(f"{s['label']}: {s['store'].rstrip('/').split('/')[-1]}"
                        + (f" [{s['query']}]" if s["query"] else "") for s in sides)
    out = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>ldp-data report: {_e(title)}</title>"
           f"<style>{_CSS}</style></head><body>",
           f"<h1>ldp-data coverage report</h1><p>{_e(title)}<br><span class='muted'>ldp-data {_e(numbers['tool_version'])}, "
           f"{_e(numbers['created'])}; the numbers are in report.json</span></p>",
           "<p>" + " ".join(_role(r) for r in ROLES) + "</p>"]
    for s in sides:
        for n in s["notes"]:
            out.append(f"<div class='note'>{_e(s['label'])}: {_e(n)}</div>")
    for sec, heading in SECTIONS:
        out.append(f"<h2>{heading}</h2>")
        out.append("<div class='sides'>" + "".join(
            f"<div class='side'>{'<h3>' + _e(s['label']) + '</h3>' if len(sides) > 1 else ''}{_side_html(s, sec)}</div>"
            for s in sides) + "</div>")
        for stem, fsec in figs:
            if fsec == sec:
                out.append(f"<div><img alt='{_e(stem)}' src='data:image/png;base64,{embedded[stem]}'></div>")
    out.append("</body></html>\n")
    return "\n".join(out)
