// Shared helpers of the viewer's pages (plain JS, no build step).
"use strict";

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (k === "class") e.className = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v);
  }
  for (const c of children) {
    if (c === null || c === undefined) continue;
    e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return e;
}

function tri(v) { return v === null || v === undefined ? "unknown" : (v ? "true" : "false"); }
function triCell(v) { const t = tri(v); return el("span", {class: "t-" + t}, t); }

// The list's state (where, sort, desc) travels in the address as a query string.
function listState() {
  const p = new URLSearchParams(location.search);
  return {where: p.get("where") || "", sort: p.get("sort") || "id", desc: p.get("desc") === "1",
          offset: parseInt(p.get("offset") || "0", 10) || 0};
}
function stateQuery(s, extra) {
  const p = new URLSearchParams();
  if (s.where) p.set("where", s.where);
  if (s.sort && s.sort !== "id") p.set("sort", s.sort);
  if (s.desc) p.set("desc", "1");
  for (const [k, v] of Object.entries(extra || {})) if (v) p.set(k, v);
  const q = p.toString();
  return q ? "?" + q : "";
}

async function getJSON(url) {
  const r = await fetch(url, {headers: {"Accept": "application/json"}});
  let body = null;
  try { body = await r.json(); } catch (e) { body = {error: r.status + " " + r.statusText}; }
  if (!r.ok) { const err = new Error(body.error || (r.status + "")); err.status = r.status; throw err; }
  return body;
}

function showStatus(text, kind) {
  const s = document.getElementById("status");
  s.className = kind || "";
  s.textContent = text;
}

function fmtScore(v) {
  if (typeof v === "number") return Math.abs(v) >= 1000 || (Math.abs(v) < 0.01 && v !== 0) ? v.toExponential(2) : v.toFixed(3);
  return v === null || v === undefined ? "" : String(v);
}
