// One episode: cameras played with a scrubber, low-dim streams plotted with the time marked,
// provenance and attributes, labelling (when the server allows it).
"use strict";

const state = listState();
const epId = parseInt(location.pathname.split("/").pop(), 10);
const COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
                "#bcbd22", "#17becf"];
let ep = null, t = 0, length = 0, playing = false, pending = null;
const cams = [];   // {name, canvas, ctx, frames: Map t -> Image, shown}
const plots = [];  // {canvas, ctx, base, series}

function frameUrl(cam, i) { return `/api/episodes/${epId}/frames/${i}?camera=${encodeURIComponent(cam)}`; }

function loadFrame(cam, i) {
  let img = cam.frames.get(i);
  if (!img) {
    img = new Image();
    img.decoding = "async";
    img.src = frameUrl(cam.name, i);
    cam.frames.set(i, img);
    img.addEventListener("load", () => { if (i === t) draw(cam); });
  }
  return img;
}

function draw(cam) {
  const img = loadFrame(cam, t);
  if (img.complete && img.naturalWidth) {
    cam.ctx.drawImage(img, 0, 0, cam.canvas.width, cam.canvas.height);
    cam.shown = t;
    cam.canvas.dataset.shown = String(t);
    if (window.__firstFrameMs === undefined) window.__firstFrameMs = performance.now();  // since navigation start
  }
}

function prefetch(from) {  // a window ahead of the current frame, a few requests at a time
  for (const cam of cams) {
    let inflight = 0;
    for (let i = from; i < Math.min(length, from + 48) && inflight < 8; i++) {
      const img = cam.frames.get(i);
      if (!img) { loadFrame(cam, i); inflight++; }
    }
  }
}

function setT(i) {
  t = Math.max(0, Math.min(length - 1, i));
  document.getElementById("scrub").value = String(t);
  document.getElementById("tlabel").textContent = `${t} / ${length - 1}`;
  for (const cam of cams) draw(cam);
  for (const p of plots) drawMarker(p);
  prefetch(t + 1);
}

function buildPlots(series, stride) {
  const box = document.getElementById("plots");
  for (const s of series) {
    const legend = el("div", {class: "legend"}, el("b", {}, s.name), s.units ? ` (${s.units})` : "",
      s.stripped ? " — stripped (hidden from training; shown here)" : "",
      !s.valid ? " — no actions recorded" : "",
      s.dims > s.data.length ? ` — first ${s.data.length} of ${s.dims} dims` : "",
      stride > 1 ? ` — every ${stride}th step` : "", "  ",
      ...s.labels.map((l, d) => el("span", {style: `color:${COLORS[d % COLORS.length]}`}, l + " ")));
    const canvas = el("canvas", {height: "110", "data-series": s.name});
    box.append(legend, canvas);
    canvas.width = Math.max(300, box.clientWidth - 4);
    const base = document.createElement("canvas");
    base.width = canvas.width; base.height = canvas.height;
    const b = base.getContext("2d");
    let lo = Infinity, hi = -Infinity;
    for (const dim of s.data) for (const v of dim) if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    if (!isFinite(lo)) { lo = 0; hi = 1; }
    if (hi - lo < 1e-9) { hi += 0.5; lo -= 0.5; }
    const W = canvas.width, H = canvas.height, pad = 4;
    const n = s.data.length ? s.data[0].length : 0;
    const x = i => pad + (W - 2 * pad) * (n > 1 ? (i * stride) / Math.max(1, length - 1) : 0);
    const y = v => H - pad - (H - 2 * pad) * (v - lo) / (hi - lo);
    b.fillStyle = "#fff"; b.fillRect(0, 0, W, H);
    b.fillStyle = "#999"; b.font = "10px sans-serif";
    b.fillText(hi.toPrecision(3), 2, 10); b.fillText(lo.toPrecision(3), 2, H - 2);
    s.data.forEach((dim, d) => {
      b.strokeStyle = COLORS[d % COLORS.length]; b.lineWidth = 1; b.globalAlpha = s.stripped ? 0.45 : 1;
      b.beginPath(); let pen = false;
      dim.forEach((v, i) => {
        if (v === null) { pen = false; return; }
        if (pen) b.lineTo(x(i), y(v)); else { b.moveTo(x(i), y(v)); pen = true; }
      });
      b.stroke();
    });
    b.globalAlpha = 1;
    const p = {canvas, ctx: canvas.getContext("2d"), base, pad};
    plots.push(p);
    drawMarker(p);
  }
}

function drawMarker(p) {
  const W = p.canvas.width, H = p.canvas.height;
  p.ctx.drawImage(p.base, 0, 0);
  const xm = p.pad + (W - 2 * p.pad) * (length > 1 ? t / (length - 1) : 0);
  p.ctx.strokeStyle = "#000"; p.ctx.lineWidth = 1.5;
  p.ctx.beginPath(); p.ctx.moveTo(xm, 0); p.ctx.lineTo(xm, H); p.ctx.stroke();
  p.canvas.dataset.marker = String(t);
}

function renderRecord() {
  const r = ep.record, dl = document.getElementById("record");
  dl.textContent = "";
  const rows = [["id", r.id], ["source", `${r.source_kind} ${r.source_uri} ${r.source_key}`], ["task", r.task],
    ["length", r.length], ["optimal", tri(r.optimal)], ["success", tri(r.success)],
    ["has_actions", r.has_actions + (r.actions_stripped ? " (stripped)" : "")], ["quality", r.quality || ""],
    ["tags", r.tags.join(", ")], ["splits", Object.entries(r.splits).map(([k, v]) => k + "=" + v).join(" ")],
    ["streams", r.streams.join(", ")], ["hash", r.content_hash.slice(0, 16)]];
  for (const [k, v] of Object.entries(ep.scores)) rows.push([k, fmtScore(v)]);
  for (const [k, v] of rows) dl.append(el("dt", {}, k), el("dd", {"data-field": k}, v));
  document.querySelectorAll("[data-optimal]").forEach(b => {
    b.classList.toggle("current", b.dataset.optimal === String(r.optimal));
  });
  const tags = document.getElementById("tags");
  tags.textContent = "";
  for (const tag of r.tags) {
    tags.append(el("span", {class: "tag"}, tag, " ", el("a", {href: "#", title: "remove tag", onclick: ev => {
      ev.preventDefault(); sendLabel({remove_tags: [tag]}); }}, "×")));
  }
}

function renderProvenance() {
  const box = document.getElementById("prov");
  box.textContent = "";
  for (const p of ep.provenance) {
    box.append(el("div", {"data-log": p.index}, `#${p.index} ${p.started} ${p.status} ${p.command}`,
      p.added_this ? " (added it)" : "", " ", el("code", {}, JSON.stringify(p.args).slice(0, 160))));
  }
  document.getElementById("attrs").textContent = JSON.stringify(ep.attrs, null, 1) +
    (ep.report ? "\n\nreport: " + JSON.stringify(ep.report, null, 1) : "");
}

async function sendLabel(change) {
  if (!ep.allow_label) { showStatus("labelling is off: restart the viewer with --allow-label", "error"); return; }
  showStatus("saving " + JSON.stringify(change) + " …", "");
  let r, body;
  try {
    r = await fetch(`/api/episodes/${epId}/label`, {method: "POST", headers: {"Content-Type": "application/json"},
                                                     body: JSON.stringify(change)});
    body = await r.json();
  } catch (e) {
    body = {error: String(e)};
  }
  const retry = document.getElementById("retrybox");
  if (!r || !r.ok) {
    pending = change;
    retry.hidden = false;
    const code = r ? r.status : "network";
    showStatus(`refused (${code}): ${body.error} — not applied; the change is kept: retry when the store is free`, "error");
    document.body.dataset.labelStatus = String(code);
    return;
  }
  pending = null;
  retry.hidden = true;
  const fresh = await getJSON(`/api/episodes/${epId}` + stateQuery(state));
  ep.record = fresh.record; ep.provenance = fresh.provenance; ep.scores = fresh.scores;
  renderRecord(); renderProvenance();
  const res = body.result;
  showStatus(res.changed ? `saved ${JSON.stringify(res.change)} (log #${body.log_index})`
                         : `no change: the episode already had ${JSON.stringify(res.change)}`, "ok");
  document.body.dataset.labelStatus = "200";
}

function navigate(id) { if (id !== null && id !== undefined) location.href = "/episode/" + id + stateQuery(state); }

async function main() {
  document.getElementById("back").href = "/" + stateQuery(state);
  try {
    const inline = document.getElementById("ep-data");
    ep = inline ? JSON.parse(inline.textContent) : await getJSON(`/api/episodes/${epId}` + stateQuery(state));
  } catch (e) {
    showStatus(e.message, "error");
    return;
  }
  length = ep.record.length;
  document.title = `episode ${epId} — ldp-data view`;
  document.getElementById("title").textContent =
    `episode ${epId}: ${ep.record.source_kind} ${ep.record.source_key} (${length} steps)`;
  document.getElementById("position").textContent = ep.in_filter
    ? `${ep.position + 1} of ${ep.total}${state.where ? " where " + state.where : ""}` : "not in the filter";
  for (const [id, which] of [[ep.prev, "prev"], [ep.next, "next"]]) {
    const a = document.getElementById(which);
    if (id === null) a.removeAttribute("href"); else a.href = "/episode/" + id + stateQuery(state);
  }
  const box = document.getElementById("cams");
  for (const c of ep.cameras) {
    const [h, w] = c.shape;
    const scale = Math.max(1, Math.floor(256 / Math.max(h, w)));
    const canvas = el("canvas", {width: String(w * scale), height: String(h * scale), "data-camera": c.name});
    box.append(el("div", {class: "cam"}, canvas, el("div", {}, c.name)));
    const ctx = canvas.getContext("2d");
    ctx.imageSmoothingEnabled = false;
    cams.push({name: c.name, canvas, ctx, frames: new Map(), shown: -1});
  }
  for (const cam of cams) draw(cam);  // the first frame before anything else is drawn
  const scrub = document.getElementById("scrub");
  scrub.max = String(Math.max(0, length - 1));
  scrub.addEventListener("input", () => setT(parseInt(scrub.value, 10)));
  document.getElementById("back1").addEventListener("click", () => setT(t - 1));
  document.getElementById("fwd1").addEventListener("click", () => setT(t + 1));
  document.getElementById("play").addEventListener("click", togglePlay);
  buildPlots(ep.series, ep.stride);
  renderRecord(); renderProvenance();
  if (ep.allow_label) {
    document.getElementById("labels").hidden = false;
    document.querySelectorAll("[data-optimal]").forEach(b => b.addEventListener("click", () =>
      sendLabel({optimal: JSON.parse(b.dataset.optimal)})));
    document.getElementById("strip").addEventListener("click", () => sendLabel({strip_actions: true}));
    document.getElementById("restore").addEventListener("click", () => sendLabel({strip_actions: false}));
    document.getElementById("qform").addEventListener("submit", ev => {
      ev.preventDefault(); sendLabel({quality: document.getElementById("quality").value.trim() || null}); });
    document.getElementById("tform").addEventListener("submit", ev => {
      ev.preventDefault(); const v = document.getElementById("tag").value.trim();
      if (v) sendLabel({add_tags: [v]}); document.getElementById("tag").value = ""; });
    document.getElementById("retry").addEventListener("click", () => { if (pending) sendLabel(pending); });
  }
  setT(0);
  document.body.dataset.loaded = "1";
}

let lastTick = 0;
function tick(ts) {
  if (!playing) return;
  const dt = 1000 / (ep.rate_hz || 20);
  if (ts - lastTick >= dt && cams.every(c => c.shown === t)) {
    lastTick = ts;
    if (t >= length - 1) { togglePlay(); return; }
    setT(t + 1);
  }
  requestAnimationFrame(tick);
}
function togglePlay() {
  playing = !playing;
  document.getElementById("play").textContent = playing ? "pause" : "play";
  if (playing) { if (t >= length - 1) setT(0); requestAnimationFrame(tick); }
}

document.addEventListener("keydown", ev => {
  if (ev.target.tagName === "INPUT" && ev.target.type !== "range") {
    if (ev.key === "Escape") ev.target.blur();
    return;
  }
  if (ev.ctrlKey || ev.metaKey || ev.altKey || !ep) return;
  const k = ev.key;
  if (k === "j") navigate(ep.next);
  else if (k === "k") navigate(ep.prev);
  else if (k === "ArrowRight" || k === ".") { ev.preventDefault(); setT(t + 1); }
  else if (k === "ArrowLeft" || k === ",") { ev.preventDefault(); setT(t - 1); }
  else if (k === " ") { ev.preventDefault(); togglePlay(); }
  else if (k === "Home") { ev.preventDefault(); setT(0); }
  else if (k === "End") { ev.preventDefault(); setT(length - 1); }
  else if (!ep.allow_label) return;
  else if (k === "1") sendLabel({optimal: true});
  else if (k === "2") sendLabel({optimal: false});
  else if (k === "3") sendLabel({optimal: null});
  else if (k === "s") sendLabel({strip_actions: true});
  else if (k === "r") sendLabel({strip_actions: false});
  else if (k === "q") { ev.preventDefault(); document.getElementById("quality").focus(); }
  else if (k === "t") { ev.preventDefault(); document.getElementById("tag").focus(); }
});
main();
