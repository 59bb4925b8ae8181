// The episode list: filter (the CLI's --where language), sort, counts per flag, thumbnails.
"use strict";

const COLS = [
  ["thumb", "", false], ["id", "id", true], ["source", "source", true], ["task", "task", true],
  ["length", "length", true], ["optimal", "optimal", true], ["has_actions", "actions", true],
  ["success", "success", true], ["quality", "quality", true], ["tags", "tags", true], ["split", "split", true],
];
let state = listState();
let selected = -1;

function go(s) {
  location.search = stateQuery(s, {offset: s.offset ? String(s.offset) : ""});
}

function header(scoreCols, thumbs) {
  const tr = document.querySelector("#eps thead tr");
  tr.textContent = "";
  const cols = COLS.filter(c => thumbs || c[0] !== "thumb").concat(scoreCols.map(s => [s, s, true]));
  for (const [key, title, sortable] of cols) {
    const th = el("th", {"data-key": key}, title);
    if (sortable) {
      if (state.sort === key) th.className = "sorted" + (state.desc ? " desc" : "");
      th.addEventListener("click", () => {
        const desc = state.sort === key ? !state.desc : false;
        go({...state, sort: key, desc: desc, offset: 0});
      });
    }
    tr.append(th);
  }
  return cols;
}

function cell(key, r) {
  switch (key) {
    case "thumb": return el("td", {}, el("img", {class: "thumb", loading: "lazy", alt: "episode " + r.id,
                                                 src: "/api/episodes/" + r.id + "/thumb"}));
    case "id": return el("td", {class: "num"}, el("a", {href: "/episode/" + r.id + stateQuery(state)}, r.id));
    case "length": return el("td", {class: "num"}, r.length);
    case "optimal": return el("td", {}, triCell(r.optimal));
    case "success": return el("td", {}, triCell(r.success));
    case "has_actions": return el("td", {}, r.actions_stripped ? el("span", {class: "t-false"}, "stripped")
                                              : triCell(r.has_actions));
    case "quality": return el("td", {}, r.quality || "");
    case "tags": return el("td", {}, ...r.tags.map(t => el("span", {class: "tag"}, t)));
    case "split": return el("td", {}, Object.entries(r.splits).map(([k, v]) => k + "=" + v).join(" "));
    case "source": return el("td", {title: r.key}, r.source);
    default:
      if (key.startsWith("score.")) return el("td", {class: "num"}, fmtScore(r.scores[key]));
      return el("td", {}, r[key] === undefined ? "" : String(r[key]));
  }
}

function select(i) {
  const rows = document.querySelectorAll("#eps tbody tr");
  if (!rows.length) return;
  selected = Math.max(0, Math.min(rows.length - 1, i));
  rows.forEach((r, j) => r.style.background = j === selected ? "#fff9c4" : "");
  rows[selected].scrollIntoView({block: "nearest"});
}

async function load() {
  document.getElementById("where").value = state.where;
  const q = stateQuery(state, {offset: String(state.offset)});
  let data;
  try {
    data = await getJSON("/api/episodes" + q);
  } catch (e) {
    showStatus(e.message, "error");
    document.getElementById("summary").textContent = "";
    return;
  }
  showStatus("", "");
  document.getElementById("summary").textContent =
    `${data.total} episodes match (${data.counts.steps} steps)` + (state.where ? ` — where ${state.where}` : "");
  const counts = document.getElementById("counts");
  counts.textContent = "";
  for (const [flag, n] of Object.entries(data.counts.flags)) {
    const chip = el("span", {class: "chip", title: "add to the filter"}, flag + " ", el("b", {}, n));
    if (!flag.startsWith("quality=")) chip.addEventListener("click", () => {
      go({...state, where: state.where ? state.where + " and " + flag : flag, offset: 0});
    });
    counts.append(chip);
  }
  for (const [tag, n] of Object.entries(data.counts.tags)) {
    const chip = el("span", {class: "chip"}, "tag:" + tag + " ", el("b", {}, n));
    chip.addEventListener("click", () => go({...state, where: state.where ? state.where + " and tag:" + tag : "tag:" + tag, offset: 0}));
    counts.append(chip);
  }
  const cols = header(data.score_columns, data.thumbnails);
  const tbody = document.querySelector("#eps tbody");
  tbody.textContent = "";
  const frag = document.createDocumentFragment();
  for (const r of data.rows) {
    const tr = el("tr", {"data-id": r.id});
    for (const [key] of cols) tr.append(cell(key, r));
    tr.addEventListener("dblclick", () => { location.href = "/episode/" + r.id + stateQuery(state); });
    frag.append(tr);
  }
  tbody.append(frag);
  const pager = document.getElementById("pager");
  pager.textContent = "";
  if (data.total > data.limit) {
    const last = data.offset + data.rows.length;
    if (data.offset > 0) pager.append(el("a", {href: stateQuery(state, {offset: String(Math.max(0, data.offset - data.limit))}) || "?"}, "« previous"));
    pager.append(`rows ${data.offset + 1}–${last} of ${data.total}`);
    if (last < data.total) pager.append(el("a", {href: stateQuery(state, {offset: String(last)})}, "next »"));
  }
  document.body.dataset.loaded = "1";
}

document.getElementById("filter").addEventListener("submit", ev => {
  ev.preventDefault();
  go({...state, where: document.getElementById("where").value.trim(), offset: 0});
});
document.getElementById("clear").addEventListener("click", () => go({...state, where: "", offset: 0}));
document.addEventListener("keydown", ev => {
  if (ev.target.tagName === "INPUT") return;
  if (ev.key === "j") select(selected + 1);
  else if (ev.key === "k") select(selected - 1);
  else if (ev.key === "Enter" && selected >= 0) {
    const id = document.querySelectorAll("#eps tbody tr")[selected].dataset.id;
    location.href = "/episode/" + id + stateQuery(state);
  }
});
getJSON("/api/info").then(i => { document.getElementById("storename").textContent = `${i.store}: ${i.episodes} episodes`; })
  .catch(() => {});
load();
