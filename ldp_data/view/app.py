"""The viewer's web app: an ASGI (Starlette) app over one store.

Pages are plain HTML/JS shipped in ``static/`` (no build step); they talk to a small JSON API:

* ``GET  /api/episodes?where=Q&sort=F&desc=1&offset=N&limit=N`` — the filtered, sorted list and
  counts per flag;
* ``GET  /api/episodes/{id}?where=Q&sort=F&desc=1`` — one episode: record, scores, attributes,
  provenance, cameras, low-dim series, previous / next in the filter;
* ``GET  /api/episodes/{id}/frames/{t}?camera=NAME`` — one camera frame as PNG;
* ``GET  /api/episodes/{id}/thumb`` — a small PNG of the middle frame of the first camera;
* ``POST /api/episodes/{id}/label`` — a label change (only with ``allow_label``), through
  :func:`ldp_data.curation.label`, so it takes the writer lock and lands in the provenance log;
* ``GET  /report`` — the coverage report (``inspect --report``), built into a temporary
  directory outside the store on first request and again after the store changes.

The store is only ever opened read-only, except for one short writer session per label
request. Path parameters are integers (Starlette's ``int`` converter); names (cameras, static
files, sort fields) are looked up in fixed sets and never joined into a path.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import os
import re
import secrets
import shutil
import tempfile
import threading
from collections import Counter
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.middleware import Middleware
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, PlainTextResponse, RedirectResponse, Response
from starlette.routing import Route

from ldp_data.errors import EpisodeNotFoundError, LdpError, QueryError, StoreLockedError
from ldp_data.models import EpisodeRecord, ProvenanceRecord
from ldp_data.store import Store

LOOPBACK = {"127.0.0.1", "localhost", "::1"}
MAX_SERIES_POINTS = 2000  # longer episodes are plotted at a stride (the page says so)
MAX_SERIES_DIMS = 16
PAGE_LIMIT = 200
TAG_RE = re.compile(r"^[A-Za-z0-9_.:+/-]{1,64}$")
LABEL_KEYS = {"optimal", "success", "quality", "add_tags", "remove_tags", "strip_actions"}
SORT_FIELDS = {"id", "source", "task", "length", "optimal", "has_actions", "success", "quality", "tags", "split"}
STATIC_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                ".css": "text/css; charset=utf-8"}


def _load_static() -> dict[str, tuple[bytes, str]]:
    """The page files, read once from the package: served by name from this dict only."""
    out = {}
    for entry in resources.files("ldp_data.view").joinpath("static").iterdir():
        suffix = Path(entry.name).suffix
        if suffix in STATIC_TYPES:
            out[entry.name] = (entry.read_bytes(), STATIC_TYPES[suffix])
    # scripts and styles are cached by the browser: their addresses change with their content
    stamp = hashlib.sha256(b"".join(b for n, (b, _) in sorted(out.items()) if not n.endswith(".html"))).hexdigest()[:12]
    for name, (body, ctype) in list(out.items()):
        if name.endswith(".html"):
            body = re.sub(rb'(/static/[\w.-]+\.(?:js|css))"', rb'\1?v=' + stamp.encode() + b'"', body)
            out[name] = (body, ctype)
    return out


class HttpError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


@functools.lru_cache(maxsize=8)
def _score_fields(cls: type) -> tuple[str, ...]:
    return tuple(k for k in getattr(cls, "model_fields", {}) if k == "scores" or k.startswith(("score.", "score_")))


def scores_of(rec: EpisodeRecord) -> dict[str, Any]:
    """``score.<method>`` values of an episode, whatever way the record carries them (a
    ``scores`` mapping or flat ``score.*`` fields): shown generically."""
    out: dict[str, Any] = {}
    extra = getattr(rec, "model_extra", None) or {}
    items = [(k, getattr(rec, k, None)) for k in _score_fields(type(rec))] + list(extra.items())
    for k, v in items:
        if k == "scores" and isinstance(v, dict):
            out.update({f"score.{m}": s for m, s in v.items()})
        elif k.startswith(("score.", "score_")):
            out["score." + k[6:]] = v
    return out


def _tri(v: bool | None) -> str:
    return "unknown" if v is None else ("true" if v else "false")


def row_of(rec: EpisodeRecord) -> dict[str, Any]:
    return {"id": rec.id, "source": rec.source_kind, "key": rec.source_key, "task": rec.task,
            "length": rec.length, "optimal": rec.optimal, "has_actions": rec.has_actions,
            "actions_stripped": rec.actions_stripped, "success": rec.success, "quality": rec.quality,
            "tags": rec.tags, "splits": rec.splits, "scores": scores_of(rec)}


def _sort_key(name: str):  # noqa: ANN202 - a key function
    def tri(v: bool | None) -> tuple[int, int]:
        return (1, 0) if v is None else (0, int(v))

    keys = {
        "id": lambda r: (0, r.id),
        "source": lambda r: (0, r.source_kind, r.id),
        "task": lambda r: (0, r.task, r.id),
        "length": lambda r: (0, r.length, r.id),
        "optimal": lambda r: (*tri(r.optimal), r.id),
        "success": lambda r: (*tri(r.success), r.id),
        "has_actions": lambda r: (0, int(r.has_actions), r.id),
        "quality": lambda r: (r.quality is None, r.quality or "", r.id),
        "tags": lambda r: (not r.tags, ",".join(r.tags), r.id),
        "split": lambda r: (not r.splits, ",".join(f"{k}={v}" for k, v in sorted(r.splits.items())), r.id),
    }
    if name in keys:
        return keys[name]

    def score(r: EpisodeRecord) -> tuple[Any, ...]:
        v = scores_of(r).get(name)
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and v == v
        return (not ok, float(v) if ok else 0.0, r.id)

    return score


def counts_of(recs: list[EpisodeRecord]) -> dict[str, Any]:
    c: Counter[str] = Counter()
    tags: Counter[str] = Counter()
    for r in recs:
        c[f"optimal={_tri(r.optimal)}"] += 1
        c[f"success={_tri(r.success)}"] += 1
        c[f"has_actions={'true' if r.has_actions else 'false'}"] += 1
        if r.actions_stripped:
            c["actions_stripped=true"] += 1
        if r.quality:
            c[f"quality={r.quality}"] += 1
        tags.update(r.tags)
    return {"episodes": len(recs), "steps": int(sum(r.length for r in recs)), "flags": dict(sorted(c.items())),
            "tags": dict(tags.most_common(20))}


def _png(frame: np.ndarray, max_side: int | None = None) -> bytes:
    from PIL import Image

    a = np.asarray(frame)
    if a.ndim == 3 and a.shape[0] in (1, 3, 4) and a.shape[-1] not in (1, 3, 4):
        a = np.moveaxis(a, 0, -1)  # channels first
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.dtype != np.uint8:
        f = np.nan_to_num(a.astype(np.float32))
        if f.size and f.max() <= 1.0 and f.min() >= 0.0:
            f = f * 255.0
        a = np.clip(f, 0, 255).astype(np.uint8)
    img = Image.fromarray(a)
    if max_side and max(img.size) > max_side:
        img.thumbnail((max_side, max_side))
    buf = io.BytesIO()
    img.save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _ids_in(ranges: str) -> set[int]:
    out: set[int] = set()
    for part in str(ranges or "").split(","):
        lo, _, hi = part.partition("..")
        try:
            out.update(range(int(lo), int(hi or lo) + 1))
        except ValueError:
            continue
    return out


def _json_floats(a: np.ndarray) -> list[Any]:
    flat = a.astype(np.float64)
    return [None if not np.isfinite(x) else round(float(x), 6) for x in flat]


@dataclass
class ViewConfig:
    store: str
    allow_label: bool = False
    token: str | None = None  # required on every request when set (a non-loopback --host)
    allowed_hosts: list[str] = field(default_factory=lambda: ["127.0.0.1", "localhost", "[::1]", "::1"])


class StoreView:
    """The read-only side: a store opened for reading, reopened when its commit changes."""

    def __init__(self, path: str) -> None:
        self.path = path
        self._lock = threading.RLock()
        self._store: Store | None = None
        self._stamp: tuple[int, int] | None = None
        self._report_dir: Path | None = None
        self._report_stamp: tuple[int, int] | None = None
        self._report_lock = threading.Lock()
        self.store()  # fail early on a path that is not a store

    def _file_stamp(self) -> tuple[int, int]:
        st = os.stat(Path(self.path) / "zarr.json")
        return (st.st_mtime_ns, st.st_size)

    def store(self) -> Store:
        with self._lock:
            stamp = self._file_stamp()
            if self._store is None or stamp != self._stamp:
                if self._store is not None:
                    self._store.close()
                self._store = Store.open(self.path)
                self._stamp = stamp
            return self._store

    def invalidate(self) -> None:
        """Reopen on the next read (after this server's own label write)."""
        with self._lock:
            self._stamp = None

    def close(self) -> None:
        with self._lock:
            if self._store is not None:
                self._store.close()
                self._store = None
        if self._report_dir is not None:
            shutil.rmtree(self._report_dir, ignore_errors=True)
            self._report_dir = None

    def report_html(self) -> bytes:
        from ldp_data.report import build_report

        with self._report_lock:
            stamp = self._file_stamp()
            if self._report_dir is None:
                self._report_dir = Path(tempfile.mkdtemp(prefix="ldp-view-report-"))
            html = self._report_dir / "report.html"
            if stamp != self._report_stamp or not html.exists():
                res = build_report(self.path, self._report_dir)
                self._report_stamp = stamp
                html = res.html
            return html.read_bytes()


def _qparam(request: Request, name: str, default: str = "") -> str:
    return request.query_params.get(name, default)


def _int_param(request: Request, name: str, default: int, lo: int, hi: int) -> int:
    raw = request.query_params.get(name)
    if raw is None or raw == "":
        return default
    try:
        v = int(raw)
    except ValueError:
        raise HttpError(400, f"query parameter '{name}': expected an integer, got '{raw[:40]}'") from None
    if not lo <= v <= hi:
        raise HttpError(400, f"query parameter '{name}': {v} outside [{lo}, {hi}]")
    return v


def _selection(st: Store, request: Request) -> tuple[list[EpisodeRecord], str, bool]:
    """The episodes the request's ``where`` selects, in its ``sort`` order."""
    where = _qparam(request, "where")
    sort = _qparam(request, "sort", "id") or "id"
    desc = _qparam(request, "desc") in ("1", "true")
    if len(where) > 2000:
        raise HttpError(400, "query too long (2000 characters at most)")
    if sort not in SORT_FIELDS and not re.fullmatch(r"score\.[\w.-]{1,64}", sort):
        raise HttpError(400, f"sort: unknown field '{sort[:64]}' (fields: {', '.join(sorted(SORT_FIELDS))}, score.*)")
    try:
        recs = st.episodes(where or None)
    except QueryError as exc:
        raise HttpError(400, f"where: {exc}") from None
    recs = sorted(recs, key=_sort_key(sort), reverse=desc)
    return recs, sort, desc


def _episode_provenance(records: list[ProvenanceRecord], rec: EpisodeRecord) -> list[dict[str, Any]]:
    out = []
    for p in records:
        touched = p.index == rec.ingest or rec.id in _ids_in(p.summary.get("ids", ""))
        if touched:
            out.append({"index": p.index, "command": p.command, "started": p.started, "status": p.status,
                        "args": p.args, "added_this": p.index == rec.ingest})
    return out


def episode_payload(st: Store, rec: EpisodeRecord, recs: list[EpisodeRecord]) -> dict[str, Any]:
    specs = st.stream_specs
    cameras = [{"name": s, "shape": specs[s].shape} for s in rec.streams if s in specs and specs[s].kind == "image"]
    plot_kinds = {"lowdim", "action", "scalar"}
    names = [s for s in rec.streams if s in specs and specs[s].kind in plot_kinds]
    if "action" in specs and "action" not in names:
        names.append("action")
    stride = max(1, -(-rec.length // MAX_SERIES_POINTS))
    series = []
    if names:
        data = st.read_episode(rec.id, names, include_stripped=True)
        for name in names:
            arr = np.asarray(data[name])
            if arr.ndim == 1:
                arr = arr[:, None]
            arr = arr.reshape(arr.shape[0], -1)
            if not np.issubdtype(arr.dtype, np.number) and arr.dtype != bool:
                continue
            spec = specs[name]
            dims = min(arr.shape[1], MAX_SERIES_DIMS)
            labels = (spec.names or [])[:dims]
            labels += [str(i) for i in range(len(labels), dims)]
            series.append({
                "name": name, "kind": spec.kind, "units": spec.units, "dims": int(arr.shape[1]),
                "labels": labels, "stripped": name == "action" and rec.actions_stripped,
                "valid": name != "action" or rec.has_actions or rec.actions_stripped,
                "data": [_json_floats(arr[::stride, d]) for d in range(dims)],
            })
    rate = next((specs[c["name"]].rate_hz for c in cameras if specs[c["name"]].rate_hz), None)
    ids = [r.id for r in recs]
    pos = ids.index(rec.id) if rec.id in ids else None
    prev_id = ids[pos - 1] if pos is not None and pos > 0 else None
    next_id = ids[pos + 1] if pos is not None and pos + 1 < len(ids) else None
    return {
        "record": rec.model_dump(mode="json"), "row": row_of(rec), "scores": scores_of(rec),
        "attrs": st.episode_attrs(rec.id), "report": st.episode_report(rec.id),
        "provenance": _episode_provenance(st.provenance(), rec),
        "cameras": cameras, "series": series, "stride": stride, "rate_hz": rate or 20.0,
        "in_filter": pos is not None, "position": pos, "total": len(ids), "prev": prev_id, "next": next_id,
    }


def parse_label_body(body: Any) -> Any:
    """A label request's JSON body → :class:`LabelChange`; a clear reason when it is not one."""
    from ldp_data.curation import LabelChange

    if not isinstance(body, dict):
        raise HttpError(400, "label: the body must be a JSON object")
    unknown = set(body) - LABEL_KEYS
    if unknown:
        raise HttpError(400, f"label: unknown field(s) {', '.join(sorted(map(str, unknown)))[:200]} "
                             f"(fields: {', '.join(sorted(LABEL_KEYS))})")
    kw: dict[str, Any] = {}
    for k in ("optimal", "success"):
        if k in body:
            v = body[k]
            if v is not None and not isinstance(v, bool):
                raise HttpError(400, f"label: '{k}' must be true, false or null (unknown), got {json.dumps(v)[:40]}")
            kw[k] = v
    if "quality" in body:
        q = body["quality"]
        if q is not None and not isinstance(q, str):
            raise HttpError(400, "label: 'quality' must be a string or null")
        if q is not None and (len(q) > 64 or not q.isprintable()):
            raise HttpError(400, "label: 'quality' must be printable, 64 characters at most")
        kw["quality"] = q or None
    for k in ("add_tags", "remove_tags"):
        if k in body:
            tags = body[k]
            if not isinstance(tags, list) or not all(isinstance(t, str) for t in tags):
                raise HttpError(400, f"label: '{k}' must be a list of strings")
            bad = [t for t in tags if not TAG_RE.match(t)]
            if bad:
                raise HttpError(400, f"label: tag '{bad[0][:64]}' is not allowed (letters, digits, _ . : + / -, "
                                     "64 characters at most)")
            kw[k] = tuple(tags)
    if "strip_actions" in body:
        v = body["strip_actions"]
        if not isinstance(v, bool):
            raise HttpError(400, "label: 'strip_actions' must be true (strip) or false (restore)")
        kw["strip_actions"] = v
    change = LabelChange(**kw)
    if change.is_empty():
        raise HttpError(400, "label: nothing to change")
    return change


def create_app(config: ViewConfig) -> Starlette:
    view = StoreView(config.store)
    static = _load_static()

    def err(status: int, message: str) -> JSONResponse:
        return JSONResponse({"error": message, "status": status}, status_code=status)

    def api(fn):  # noqa: ANN001, ANN202 - wraps an endpoint: errors → JSON with status
        async def endpoint(request: Request) -> Response:
            try:
                return await fn(request)
            except HttpError as exc:
                return err(exc.status, exc.message)
            except EpisodeNotFoundError as exc:
                return err(404, str(exc))
            except StoreLockedError as exc:
                return err(409, str(exc))
            except LdpError as exc:
                return err(400, f"{type(exc).__name__}: {exc}")

        return endpoint

    def episode_or_404(st: Store, request: Request) -> EpisodeRecord:
        ep_id = int(request.path_params["ep"])
        if not 0 <= ep_id < st.n_episodes:
            raise HttpError(404, f"no episode {ep_id} (the store has {st.n_episodes})")
        return st.episode(ep_id)

    def page(name: str) -> Response:
        body, ctype = static[name]
        return Response(body, media_type=ctype, headers={"Cache-Control": "no-cache"})

    async def index(request: Request) -> Response:
        return page("index.html")

    async def episode_page(request: Request) -> Response:
        st = view.store()
        rec = episode_or_404(st, request)
        body, ctype = static["episode.html"]
        specs = st.stream_specs
        head = ""
        cams = [s for s in rec.streams if s in specs and specs[s].kind == "image"]
        if cams:  # the browser fetches the first frame while it parses the page
            from urllib.parse import quote

            href = f"/api/episodes/{rec.id}/frames/0?camera={quote(cams[0], safe='')}"
            head += f'<link rel="preload" as="image" href="{href}">\n'
        try:  # the episode's data inline: no second round trip before the first frame
            recs, _, _ = _selection(st, request)
            payload = {**episode_payload(st, rec, recs), "allow_label": config.allow_label}
            data = json.dumps(payload).replace("<", "\\u003c")  # nothing in it can close the script
            head += f'<script id="ep-data" type="application/json">{data}</script>\n'
        except (HttpError, LdpError):
            pass  # the page asks the API, which answers with the reason
        body = body.replace(b"</head>", head.encode() + b"</head>", 1)
        return Response(body, media_type=ctype, headers={"Cache-Control": "no-cache"})

    async def static_file(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in static or name.endswith(".html"):
            return PlainTextResponse("not found", status_code=404)
        body, ctype = static[name]
        return Response(body, media_type=ctype, headers={"Cache-Control": "private, max-age=86400"})

    @api
    async def info(request: Request) -> Response:
        st = view.store()
        specs = st.stream_specs
        return JSONResponse({"store": os.path.basename(os.path.normpath(config.store)), "episodes": st.n_episodes,
                             "steps": st.n_steps, "allow_label": config.allow_label,
                             "cameras": [n for n, s in specs.items() if s.kind == "image"],
                             "sort_fields": sorted(SORT_FIELDS)})

    @api
    async def list_episodes(request: Request) -> Response:
        st = view.store()
        recs, sort, desc = _selection(st, request)
        offset = _int_param(request, "offset", 0, 0, 10**9)
        limit = _int_param(request, "limit", PAGE_LIMIT, 1, 5000)
        window = recs[offset: offset + limit]
        score_cols = sorted({k for r in recs for k in scores_of(r)})
        has_image = any(s.kind == "image" for s in st.stream_specs.values())
        return JSONResponse({"total": len(recs), "offset": offset, "limit": limit, "sort": sort, "desc": desc,
                             "counts": counts_of(recs), "score_columns": score_cols, "thumbnails": has_image,
                             "rows": [row_of(r) for r in window], "allow_label": config.allow_label})

    @api
    async def get_episode(request: Request) -> Response:
        st = view.store()
        rec = episode_or_404(st, request)
        recs, _, _ = _selection(st, request)
        payload = episode_payload(st, rec, recs)
        payload["allow_label"] = config.allow_label
        return JSONResponse(payload)

    def camera_of(st: Store, rec: EpisodeRecord, request: Request) -> str:
        cam = request.query_params.get("camera", "")
        specs = st.stream_specs
        cams = [s for s in rec.streams if s in specs and specs[s].kind == "image"]
        if not cam and cams:
            return cams[0]
        if cam not in cams:
            raise HttpError(404, f"episode {rec.id}: no camera '{cam[:80]}' (cameras: {', '.join(cams) or 'none'})")
        return cam

    @api
    async def frame(request: Request) -> Response:
        st = view.store()
        rec = episode_or_404(st, request)
        t = int(request.path_params["t"])
        cam = camera_of(st, rec, request)
        if not 0 <= t < rec.length:
            raise HttpError(404, f"episode {rec.id}: step {t} outside [0, {rec.length})")
        png = _png(st.read_frame(cam, rec.start + t))
        return Response(png, media_type="image/png", headers={"Cache-Control": "private, max-age=300"})

    @api
    async def thumb(request: Request) -> Response:
        st = view.store()
        rec = episode_or_404(st, request)
        cam = camera_of(st, rec, request)
        png = _png(st.read_frame(cam, rec.start + rec.length // 2), max_side=96)
        return Response(png, media_type="image/png", headers={"Cache-Control": "private, max-age=300"})

    @api
    async def post_label(request: Request) -> Response:
        if not config.allow_label:
            raise HttpError(403, "labelling is off: restart the viewer with --allow-label")
        origin = request.headers.get("origin")
        if origin is not None and origin.split("://", 1)[-1] != request.headers.get("host"):
            raise HttpError(403, f"label: request from another origin ({origin[:80]})")
        if request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
            raise HttpError(400, "label: send the change as JSON (Content-Type: application/json)")
        episode_or_404(view.store(), request)
        raw = await request.body()
        if len(raw) > 16384:
            raise HttpError(400, "label: body too large")
        try:
            body = json.loads(raw or b"null")
        except ValueError as exc:
            raise HttpError(400, f"label: body is not JSON ({exc})") from None
        change = parse_label_body(body)
        ep_id = int(request.path_params["ep"])
        result = await run_in_threadpool(_apply_label, config.store, ep_id, change)
        view.invalidate()
        st = view.store()
        return JSONResponse({"ok": True, **result, "row": row_of(st.episode(ep_id))})

    async def report(request: Request) -> Response:
        try:
            html = await run_in_threadpool(view.report_html)
        except LdpError as exc:
            return PlainTextResponse(f"the coverage report could not be built: {type(exc).__name__}: {exc}",
                                     status_code=500)
        return HTMLResponse(html)

    async def favicon(request: Request) -> Response:
        return Response(b"", status_code=204)

    routes = [
        Route("/", index),
        Route("/episode/{ep:int}", episode_page),
        Route("/static/{name:str}", static_file),
        Route("/report", report),
        Route("/favicon.ico", favicon),
        Route("/api/info", info),
        Route("/api/episodes", list_episodes),
        Route("/api/episodes/{ep:int}", get_episode),
        Route("/api/episodes/{ep:int}/frames/{t:int}", frame),
        Route("/api/episodes/{ep:int}/thumb", thumb),
        Route("/api/episodes/{ep:int}/label", post_label, methods=["POST"]),
    ]
    middleware = [Middleware(TrustedHostMiddleware, allowed_hosts=config.allowed_hosts)]
    @contextlib.asynccontextmanager
    async def lifespan(app: Starlette):  # noqa: ANN202
        yield
        view.close()

    async def on_http_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, HttpError)
        if request.url.path.startswith("/api/"):
            return err(exc.status, exc.message)
        return PlainTextResponse(exc.message, status_code=exc.status)

    app = Starlette(routes=routes, middleware=middleware, lifespan=lifespan,
                    exception_handlers={HttpError: on_http_error})
    app.state.view = view
    return TokenGate(app, config.token) if config.token else app  # type: ignore[return-value]


def _apply_label(store_path: str, ep_id: int, change: Any) -> dict[str, Any]:
    """One short writer session: lock, label one episode (logged), release."""
    from ldp_data.curation import label

    with Store.open(store_path, mode="a", command="view label") as st:
        res = label(st, f"id={ep_id}", change)
        log = st.provenance()
        index = log[-1].index if res.changed and log else None
    return {"result": res.as_dict(), "log_index": index}


class TokenGate:
    """ASGI wrapper: every request must carry the token (``?token=``, then a cookie it sets)."""

    COOKIE = "ldp_view_token"

    def __init__(self, app: Any, token: str) -> None:
        self.app = app
        self.token = token
        self.state = getattr(app, "state", None)

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request = Request(scope)
        given = request.query_params.get("token")
        cookie = request.cookies.get(self.COOKIE)
        header = request.headers.get("x-ldp-token")
        ok = any(v is not None and secrets.compare_digest(v, self.token) for v in (given, cookie, header))
        if not ok:
            resp: Response = PlainTextResponse("a token is required: open the URL the viewer printed at start",
                                               status_code=401)
            await resp(scope, receive, send)
            return
        if given is not None and cookie != self.token:
            # drop the token from the address bar once it is in a cookie
            params = [(k, v) for k, v in request.query_params.multi_items() if k != "token"]
            from urllib.parse import urlencode

            url = request.url.path + (f"?{urlencode(params)}" if params else "")
            resp = RedirectResponse(url, status_code=303)
            resp.set_cookie(self.COOKIE, self.token, httponly=True, samesite="strict")
            await resp(scope, receive, send)
            return
        await self.app(scope, receive, send)


def new_token() -> str:
    return secrets.token_urlsafe(24)
