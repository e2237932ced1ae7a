// The results page: lists records and jobs, and for a job its result summary and every curve (uPlot).
// All data comes from the API of this origin; the API key (if any) is kept in sessionStorage.
"use strict";

const COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf"];
const MAX_POINTS = 2000;
window.sysidCharts = {};  // curve name -> uPlot instance of the job shown (for scripts and tests)

function apiKey() { return sessionStorage.getItem("sysid-api-key") || ""; }

async function api(path) {
  const headers = {};
  if (apiKey()) headers["Authorization"] = "Bearer " + apiKey();
  const r = await fetch(path, { headers });
  if (!r.ok) {
    let detail = r.statusText;
    try { const p = await r.json(); detail = (p.title || "") + ": " + (p.detail || ""); } catch (e) { /* not JSON */ }
    throw new Error(r.status + " " + detail);
  }
  return r.json();
}

function el(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

function setStatus(text, isError) {
  const s = document.getElementById("status");
  s.textContent = text;
  s.className = isError ? "error" : "";
}

async function loadLists() {
  try {
    const [jobs, records] = await Promise.all([api("/v1/jobs?page_size=200"), api("/v1/records?page_size=200")]);
    const ul = document.getElementById("jobs");
    ul.replaceChildren(...jobs.items.map(j => {
      const li = el("li", { "data-job": j.id }, el("span", { class: "st " + j.status }, j.status), j.kind + " ",
                    el("small", {}, j.id));
      li.onclick = () => { location.hash = "job=" + j.id; };
      return li;
    }));
    document.getElementById("records").replaceChildren(...records.items.map(r =>
      el("li", {}, (r.name || r.id) + " ", el("small", {}, `${r.n_samples} samples, dt ${r.dt} s`))));
    setStatus(`${jobs.items.length} jobs, ${records.items.length} records`);
  } catch (err) {
    setStatus(err.message, true);
  }
}

function scalarRows(doc, prefix, rows) {
  for (const [k, v] of Object.entries(doc)) {
    const key = prefix ? prefix + "." + k : k;
    if (v === null || ["string", "number", "boolean"].includes(typeof v)) {
      rows.push([key, typeof v === "number" ? (Number.isInteger(v) ? v : v.toPrecision(5)) : String(v)]);
    } else if (Array.isArray(v) && v.length <= 12 && v.every(x => typeof x === "number")) {
      rows.push([key, "[" + v.map(x => Number.isInteger(x) ? x : x.toPrecision(4)).join(", ") + "]"]);
    } else if (!Array.isArray(v) && typeof v === "object" && !prefix && Object.keys(v).length <= 6) {
      scalarRows(v, key, rows);
    }
  }
  return rows;
}

function summaryTable(job, result) {
  const rows = [["job", job.id], ["kind", job.kind], ["status", job.status], ["record", job.record_id],
                ["channels", `in ${job.inputs.join(", ") || "-"}; out ${job.outputs.join(", ")}` +
                 (job.references.length ? `; ref ${job.references.join(", ")}` : "")]];
  if (job.error) rows.push(["error", `${job.error.title}: ${job.error.detail}`]);
  if (result) {
    const skip = new Set(["kind", "job_id", "record_id", "channels", "params"]);
    const doc = Object.fromEntries(Object.entries(result).filter(([k]) => !skip.has(k)));
    scalarRows(doc, "", rows);
  }
  return el("table", { class: "summary" }, ...rows.map(([k, v]) => el("tr", {}, el("td", {}, k), el("td", {}, v))));
}

function plotCurve(container, c) {
  const names = Object.keys(c.series);
  const logX = /freq/i.test(c.x_label) && c.x.every(v => v === null || v > 0);
  const unit = k => (c.units && c.units[k]) ? ` [${c.units[k]}]` : "";
  const data = [c.x, ...names.map(n => c.series[n])];
  const width = Math.max(container.clientWidth - 10, 500);
  const opts = {
    width, height: 260,
    scales: { x: logX ? { time: false, distr: 3 } : { time: false } },
    axes: [{ label: c.x_label + unit(c.x_label) }, { label: names.length === 1 ? names[0] + unit(names[0]) : "value" }],
    series: [{ label: c.x_label }, ...names.map((n, i) => ({ label: n, stroke: COLORS[i % COLORS.length], width: 1.2,
                                                             spanGaps: false }))],
    legend: { show: true },
  };
  return new uPlot(opts, data, container);
}

async function showJob(jobId) {
  const section = document.getElementById("job");
  section.replaceChildren(el("p", {}, "loading " + jobId + " ..."));
  for (const li of document.querySelectorAll("#jobs li")) li.style.fontWeight = li.dataset.job === jobId ? "bold" : "";
  try {
    const job = await api(`/v1/jobs/${jobId}`);
    const result = job.status === "succeeded" ? await api(`/v1/jobs/${jobId}/result`) : null;
    const charts = el("div", { class: "charts" });
    window.sysidCharts = {};
    section.replaceChildren(el("h2", {}, `${job.kind} ${job.id}`), summaryTable(job, result), charts);
    if (!result) return;
    const listing = await api(`/v1/jobs/${jobId}/curves`);
    for (const info of listing.curves) {
      const box = el("div", { class: "chart", "data-curve": info.name });
      box.append(el("h3", {}, info.name), el("p", {}, info.description || ""));
      charts.append(box);
      const c = await api(`/v1/jobs/${jobId}/curves/${encodeURIComponent(info.name)}?max_points=${MAX_POINTS}`);
      window.sysidCharts[info.name] = plotCurve(box, c);
      box.dataset.points = String(c.x.length);
    }
    section.dataset.ready = "true";
  } catch (err) {
    section.replaceChildren(el("p", { class: "error" }, err.message));
    section.dataset.ready = "error";
  }
}

function route() {
  const m = /job=([\w-]+)/.exec(location.hash);
  if (m) showJob(m[1]);
}

document.getElementById("api-key").value = apiKey();
document.getElementById("key-form").onsubmit = ev => {
  ev.preventDefault();
  sessionStorage.setItem("sysid-api-key", document.getElementById("api-key").value.trim());
  loadLists();
  route();
};
window.addEventListener("hashchange", route);
loadLists();
route();
