// The live page of `labctl serve`: polls the JSON API and draws θ(t) of every drum with
// the vendored uPlot. Read-only: it only ever sends GET requests.
"use strict";

const POLL_MS = 2000;
const token = new URLSearchParams(location.search).get("token");
const state = { selected: null, pinned: false, plots: {} };
window.labctlPlots = state.plots; // for tests and the curious: avalanche index -> uPlot

function api(path) {
  const headers = token ? { Authorization: "Bearer " + token } : {};
  return fetch(path, { headers, cache: "no-store" }).then((r) => {
    if (!r.ok) throw new Error(path + ": HTTP " + r.status);
    return r.json();
  });
}

function withToken(url) {
  if (!token) return url;
  return url + (url.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token);
}

function el(tag, attrs, text) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

function fmtUtc(iso) {
  if (!iso) return "—";
  const d = new Date(iso);
  if (isNaN(d)) return iso;
  return d.toISOString().replace("T", " ").slice(0, 19);
}

function fmtAge(s) {
  if (s === null || s === undefined) return "—";
  if (s < 90) return s.toFixed(0) + " s ago";
  if (s < 5400) return (s / 60).toFixed(0) + " min ago";
  return (s / 3600).toFixed(1) + " h ago";
}

function fmtDuration(s) {
  if (s === null || s === undefined) return "—";
  if (s < 60) return s.toPrecision(3) + " s";
  if (s < 3600) return Math.floor(s / 60) + " min " + Math.round(s % 60) + " s";
  return Math.floor(s / 3600) + " h " + Math.round((s % 3600) / 60) + " min";
}

function tickLabel(v) {
  if (v === null || v === undefined) return "";
  if (v < 60) return +v.toPrecision(2) + " s";
  if (v < 3600) return +(v / 60).toPrecision(2) + " min";
  return +(v / 3600).toPrecision(2) + " h";
}

function drumColour(j, n) {
  return "hsl(" + Math.round((360 * j) / Math.max(n, 1)) + ", 70%, 42%)";
}

function badge(status) {
  return el("span", { class: "status " + status }, status);
}

function renderList(runs) {
  const body = document.querySelector("#runs tbody");
  body.replaceChildren();
  document.getElementById("empty").hidden = runs.length > 0;
  for (const r of runs) {
    const tr = el("tr", { "data-run": r.run_id });
    if (r.run_id === state.selected) tr.classList.add("selected");
    const name = el("td");
    name.append(el("div", {}, r.batch || r.run_id), el("div", { class: "muted" }, r.run_id));
    const st = el("td");
    st.append(badge(r.status));
    const frames = r.frames_total ? r.frames + " / " + r.frames_total : String(r.frames);
    tr.append(name, st, el("td", {}, frames), el("td", {}, fmtUtc(r.eta_utc)));
    tr.addEventListener("click", () => {
      state.selected = r.run_id;
      state.pinned = true;
      refresh();
    });
    body.append(tr);
  }
}

function renderFacts(d) {
  const facts = [
    ["status", d.status + (d.alive === false && d.status === "stalled" ? " (process gone)" : "")],
    ["step", d.step ? d.step + (d.avalanche ? " of avalanche " + d.avalanche + "/" + (d.n_avalanches || "?") : "") : "—"],
    ["frames", d.frames_total ? d.frames + " / " + d.frames_total : String(d.frames)],
    ["ETA (UTC)", fmtUtc(d.eta_utc)],
    ["next capture", fmtUtc(d.next_capture_utc)],
    ["heartbeat", fmtAge(d.heartbeat_age_s)],
    ["started (UTC)", fmtUtc(d.started_utc)],
    ["ended (UTC)", fmtUtc(d.ended_utc)],
    ["last frame", d.time_s === null || d.time_s === undefined ? "—" : "t = " + fmtDuration(d.time_s)],
    ["run file", d.run_file],
  ];
  if (d.reason) facts.push(["reason", d.reason]);
  const dl = document.getElementById("d-facts");
  dl.replaceChildren();
  for (const [k, v] of facts) dl.append(el("dt", {}, k), el("dd", {}, v));
  const title = document.getElementById("d-title");
  title.replaceChildren(document.createTextNode((d.batch || "") + " " + d.run_id + " "), badge(d.status));
}

function chartData(av, nDrums) {
  const xs = [];
  const ys = Array.from({ length: nDrums }, () => []);
  av.time_s.forEach((t, i) => {
    if (!(t > 0)) return; // a log axis starts after the tilt
    xs.push(t);
    for (let j = 0; j < nDrums; j++) {
      const v = av.theta_deg[i][j];
      ys[j].push(v === null || v === undefined ? null : v);
    }
  });
  return [xs, ...ys];
}

function renderCharts(d) {
  const box = document.getElementById("charts");
  const nDrums = d.n_drums || (d.avalanches[0] && d.avalanches[0].theta_deg[0] || []).length;
  const wanted = new Set(d.avalanches.map((a) => String(a.index)));
  for (const key of Object.keys(state.plots)) {
    if (!wanted.has(key) || state.plots[key]._run !== d.run_id || state.plots[key]._drums !== nDrums) {
      state.plots[key].destroy();
      const holder = document.getElementById("chart-" + key);
      if (holder) holder.remove();
      delete state.plots[key];
    }
  }
  const width = Math.max(320, Math.min(box.clientWidth || 800, 1100));
  for (const av of d.avalanches) {
    const key = String(av.index);
    const data = chartData(av, nDrums);
    if (state.plots[key]) {
      state.plots[key].setData(data);
      continue;
    }
    const holder = el("div", { class: "chart", id: "chart-" + key });
    const start = av.theta_start_deg === null ? "" : ", θ_start " + av.theta_start_deg + "°";
    holder.append(el("h3", {}, "Avalanche " + av.index + start + ": θ of every drum"));
    box.append(holder);
    const series = [{ label: "t (s)" }];
    for (let j = 0; j < nDrums; j++) {
      series.push({ label: "drum " + (j + 1), stroke: drumColour(j, nDrums), width: 1.5, spanGaps: false,
        value: (u, v) => (v === null ? "—" : v.toFixed(3) + "°") });
    }
    const plot = new uPlot({
      width: width, height: 360, series: series,
      scales: { x: { time: false, distr: 3 } },
      axes: [
        { label: "time since the tilt (log)", values: (u, vals) => vals.map(tickLabel) },
        { label: "θ (deg)" },
      ],
      legend: { live: true },
    }, data, holder);
    plot._run = d.run_id;
    plot._drums = nDrums;
    state.plots[key] = plot;
  }
}

function renderFrame(d) {
  const img = document.getElementById("frame");
  const note = document.getElementById("frame-note");
  const snap = d.image;
  if (!d.image_kind) {
    img.removeAttribute("src");
    note.textContent = "(none published yet)";
    return;
  }
  const version = snap ? snap.frame + "-" + snap.time_s : "";
  const src = withToken("api/runs/" + encodeURIComponent(d.run_id) + "/image?v=" + encodeURIComponent(version + "-" + d.image_kind));
  if (img.getAttribute("src") !== src) img.setAttribute("src", src);
  if (d.image_kind === "overlay") {
    note.textContent = "(drums and fitted surfaces drawn by the θ estimation)";
  } else {
    note.textContent = snap ? "(frame " + snap.frame + ", t = " + fmtDuration(snap.time_s) + ")" : "";
  }
}

function renderEvents(d) {
  const ol = document.getElementById("events");
  ol.replaceChildren();
  for (const e of d.events.slice().reverse()) {
    ol.append(el("li", {}, fmtUtc(e.utc) + "  [" + e.step + "] " + e.message));
  }
}

async function refresh() {
  try {
    const runs = await api("api/runs");
    if (!state.pinned || !runs.some((r) => r.run_id === state.selected)) {
      // until the operator picks a run: the newest live one, else the newest
      const live = runs.find((r) => r.status === "running" || r.status === "stalled");
      state.selected = live ? live.run_id : runs.length ? runs[0].run_id : null;
    }
    renderList(runs);
    const detail = document.getElementById("detail");
    if (state.selected) {
      const d = await api("api/runs/" + encodeURIComponent(state.selected));
      detail.hidden = false;
      renderFacts(d);
      renderCharts(d);
      renderFrame(d);
      renderEvents(d);
    } else {
      detail.hidden = true;
    }
    document.getElementById("updated").textContent = "updated " + new Date().toISOString().slice(11, 19) + " UTC";
  } catch (err) {
    document.getElementById("updated").textContent = "cannot reach the server: " + err.message;
  }
}

refresh();
setInterval(refresh, POLL_MS);
