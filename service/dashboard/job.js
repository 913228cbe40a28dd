// dm4d dashboard, one job (/dashboard/jobs/<id>): facts, stage timeline, live progress and
// ETA, loss curves (uPlot) from the progress events, the latest preview image, the result
// (3D viewer, preview.mp4 beside the input), every file, cancel / retry / delete.
"use strict";

const COLORS = ["#1d4ed8", "#b45309", "#047857", "#9d174d", "#6d28d9", "#0e7490", "#4b5563"];
const view = { id: null, job: null, stages: {}, charts: {}, viewer: null, pending: false, eta: null };

function $(id) { return document.getElementById(id); }

function resetView(id) {
  if (view.viewer) view.viewer.dispose();
  for (const c of Object.values(view.charts)) c.u.destroy();
  Object.assign(view, { id, job: null, stages: {}, charts: {}, viewer: null, eta: null });
  for (const x of ["timeline", "charts", "job-facts", "log"]) $(x).textContent = "";
  $("files").tBodies[0].textContent = "";
  $("charts-empty").hidden = false;
  for (const x of ["job-error", "preview-section", "result-section", "viewer", "viewer-message",
    "input-figure", "preview-figure", "log-section"]) $(x).hidden = true;
  for (const v of ["input-video", "preview-video"]) { $(v).removeAttribute("src"); $(v).load(); }
  $("job-bar").value = 0;
  $("job-progress").textContent = "";
  $("job-eta").textContent = "";
}

async function showJob(id) {
  resetView(id);
  $("job-title").textContent = "job " + id.slice(-8);
  let job;
  try { job = await api(`/v1/jobs/${id}`); } catch (e) {
    $("job-title").textContent = e.status === 404 ? "no such job" : "could not load the job";
    setStatus(e.message);
    return;
  }
  if (view.id !== id) return;
  renderJob(job);
  // replay every event from the start (the curves and the timeline), then follow live
  follow(id, onEvent, "0-0");
}

// -- the job record -----------------------------------------------------------------------
function fact(term, value) {
  if (value === null || value === undefined || value === "") return;
  $("job-facts").append(el("dt", { textContent: term }), el("dd", { textContent: value }));
}

function renderJob(job) {
  view.job = job;
  const title = job.name || job.input.filename;
  $("job-title").textContent = title;
  document.title = `dm4d — ${title}`;
  setState(job.state);
  $("job-facts").textContent = "";
  fact("id", job.id);
  const inp = job.input;
  fact("input", `${inp.filename} · ${inp.width}×${inp.height} · ${inp.frames} ${inp.kind === "video" ? "frames" : "images"}` +
    (inp.fps ? ` · ${inp.fps.toFixed(1)} fps` : "") + (inp.codec ? ` · ${inp.codec}` : "") + ` · ${fmtBytes(inp.size_bytes)}`);
  fact("preset", job.options.preset);
  fact("created", new Date(job.created_at).toLocaleString() + ` (${fmtAge(job.created_at)})`);
  if (job.started_at) fact("started", new Date(job.started_at).toLocaleString());
  if (job.finished_at) fact("finished", new Date(job.finished_at).toLocaleString());
  if (TERMINAL.has(job.state)) fact("duration", fmtSeconds(jobDuration(job)));
  if (job.metrics.predict_time) fact("stage time", fmtSeconds(job.metrics.predict_time));
  if (job.mask) fact("mask", `${job.mask.method}: ${job.mask.reason}`);
  setProgress(job.progress);
  renderError(job);
  initStages(job);
  renderFiles(job);
  renderActions(job);
  if (job.state === "succeeded") renderResult(job);
}

function setState(state) {
  const b = $("job-state");
  b.textContent = state;
  b.className = "badge state-" + state;
  b.dataset.state = state;
}

function setProgress(p) {
  $("job-bar").value = p;
  $("job-progress").textContent = (100 * p).toFixed(0) + "%";
}

function renderError(job) {
  const box = $("job-error");
  box.hidden = !job.error;
  if (!job.error) return;
  $("job-error-message").textContent = job.error.message;
  const d = job.error.detail || {};
  const words = [`Failed${d.stage ? " in the " + d.stage + " stage" : ""} (code ${job.error.code}).`];
  for (const [k, v] of Object.entries(d)) if (k !== "stage") words.push(`${k.replace(/_/g, " ")}: ${typeof v === "object" ? JSON.stringify(v) : v}.`);
  $("job-error-detail").textContent = words.join(" ");
}

function renderActions(job) {
  const terminal = TERMINAL.has(job.state);
  $("job-cancel").hidden = terminal;
  $("job-retry").hidden = !(job.state === "failed" || job.state === "canceled");
  $("job-delete").hidden = !terminal;
}

async function act(question, path, method) {
  if (question && !confirm(question)) return null;
  try { return await api(path, { method }); } catch (e) { setStatus(`${e.code}: ${e.message}`); return null; }
}

function initActions() {
  $("job-cancel").addEventListener("click", async () => {
    const j = await act("Cancel this job? Its running stage stops at the next step.", `/v1/jobs/${view.id}/cancel`, "POST");
    if (j) renderJob(j);
  });
  $("job-retry").addEventListener("click", async () => {
    const j = await act(null, `/v1/jobs/${view.id}/retry`, "POST");
    if (!j) return;
    renderJob(j);
    follow(j.id, onEvent);
  });
  $("job-delete").addEventListener("click", async () => {
    const id = view.id;
    if (!confirm("Delete this job and all its files? This cannot be undone.")) return;
    unfollow(id);
    try {
      await api(`/v1/jobs/${id}`, { method: "DELETE" });
    } catch (e) { setStatus(`${e.code}: ${e.message}`); return; }
    navigate("/dashboard");
    setStatus(`deleted job ${id}`);
  });
}

// -- stage timeline -------------------------------------------------------------------------
function initStages(job) {
  const ol = $("timeline");
  for (const [i, name] of job.stages.entries()) {
    let s = view.stages[name];
    if (!s) {
      const li = el("li", { className: "stage-item" });
      li.dataset.stage = name;
      li.innerHTML = `<span class="stage-name"></span><span class="stage-state"></span>
        <span class="stage-time"></span><progress max="1" value="0"></progress>`;
      li.querySelector(".stage-name").textContent = name;
      li.querySelector("progress").setAttribute("aria-label", name + " progress");
      ol.append(li);
      s = view.stages[name] = { li, state: "pending", seconds: null, step: 0, total: 0 };
    }
    const secs = job.metrics.stages[name];
    if (secs !== undefined && s.state !== "done") Object.assign(s, { state: "done", seconds: secs });
    const current = job.stages.indexOf(job.stage);
    if (name === job.stage && job.state === "running" && s.state !== "done") s.state = "running";
    if (name === job.stage && (job.state === "failed" || job.state === "canceled")) s.state = job.state;
    if (job.state === "succeeded" || (current > i && s.state === "pending")) s.state = "done";
    drawStage(name);
  }
}

function drawStage(name) {
  const s = view.stages[name];
  if (!s) return;
  s.li.dataset.state = s.state;
  s.li.querySelector(".stage-state").textContent = s.state + (s.skipped ? " (up to date)" : "") +
    (s.attempt > 1 ? ` (attempt ${s.attempt})` : "");
  const parts = [];
  if (s.total) parts.push(`step ${s.step}/${s.total}`);
  if (s.seconds !== null) parts.push(fmtSeconds(s.seconds));
  else if (s.state === "running" && s.started) parts.push(fmtSeconds((Date.now() - s.started) / 1000) + " so far");
  s.li.querySelector(".stage-time").textContent = parts.join(" · ");
  s.li.querySelector("progress").value = s.state === "done" ? 1 : s.total ? s.step / s.total : 0;
}

function stageOf(name) {
  if (!view.stages[name]) initStages({ ...view.job, stages: [...view.job.stages, name] });
  return view.stages[name];
}

// -- events ---------------------------------------------------------------------------------
function onEvent(ev) {
  if (ev.job_id !== view.id) return;
  if (ev.type === "progress") {
    const s = stageOf(ev.stage);
    Object.assign(s, { state: "running", step: ev.step, total: ev.total });
    drawStage(ev.stage);
    setProgress(ev.progress);
    setState("running");
    updateEta(ev);
    addPoint(ev.stage, ev.step, ev.losses);
  } else if (ev.type === "stage_started") {
    const s = stageOf(ev.stage);
    Object.assign(s, { state: "running", attempt: ev.attempt, started: Date.parse(ev.time), from: ev.resumed_from_step, seconds: null });
    drawStage(ev.stage);
  } else if (ev.type === "stage_finished") {
    Object.assign(stageOf(ev.stage), { state: "done", seconds: ev.seconds, skipped: ev.skipped });
    drawStage(ev.stage);
  } else if (ev.type === "retrying") {
    Object.assign(stageOf(ev.stage), { state: "retrying", attempt: ev.attempt });
    drawStage(ev.stage);
    addLog(ev.time, "warning", `${ev.stage}: attempt ${ev.attempt} after ${ev.reason.replace(/_/g, " ")}` +
      (ev.resumed_from_step ? `, from step ${ev.resumed_from_step}` : ""));
  } else if (ev.type === "log") {
    addLog(ev.time, ev.level, (ev.stage ? ev.stage + ": " : "") + ev.message);
  } else if (ev.type === "artifact") {
    addFile(ev.artifact);
    if (ev.artifact.media_type === "image/png") showPreviewImage(ev.artifact);
  } else if (ev.type === "status") {
    setState(ev.state);
    if (ev.state !== "queued") setProgress(ev.progress);
    if (TERMINAL.has(ev.state)) {
      $("job-eta").textContent = "";
      api(`/v1/jobs/${view.id}`).then(j => { if (j.id === view.id) renderJob(j); }).catch(() => {});
    }
  }
}

function addLog(time, level, text) {
  const li = el("li", { className: "log-" + level },
    el("time", { dateTime: time, textContent: new Date(time).toLocaleTimeString() }), " " + text);
  $("log").append(li);
  $("log-section").hidden = false;
}

function updateEta(ev) {
  // the job's ETA where the worker sends one, else the running stage's from its step rate
  const s = view.stages[ev.stage];
  let text = "";
  if (ev.eta_s !== null && ev.eta_s !== undefined) text = `about ${fmtSeconds(Math.max(ev.eta_s, 0))} left`;
  else if (s && s.started && ev.step > (s.from || 0) && ev.step < ev.total) {
    const rate = (Date.parse(ev.time) - s.started) / 1000 / (ev.step - (s.from || 0));
    text = `${ev.stage}: about ${fmtSeconds(rate * (ev.total - ev.step))} left`;
  }
  $("job-eta").textContent = ev.progress < 1 ? text : "";
}

// -- loss curves ----------------------------------------------------------------------------
function chartFor(stage, keys) {
  let c = view.charts[stage];
  if (c && keys.every(k => c.keys.includes(k))) return c;
  const box = c ? c.box : el("div", { className: "chart" });
  if (!c) {
    box.dataset.chartStage = stage;
    box.append(el("h4", { textContent: `${stage} (loss by step)` }));
    $("charts").append(box);
    $("charts-empty").hidden = true;
  }
  const allKeys = c ? [...c.keys, ...keys.filter(k => !c.keys.includes(k))] : keys;
  const data = [c ? c.data[0] : []];
  for (const k of allKeys) data.push(c && c.keys.includes(k) ? c.data[1 + c.keys.indexOf(k)] : data[0].map(() => null));
  if (c) c.u.destroy();
  const opts = {
    width: chartWidth(box), height: CHART_HEIGHT,
    scales: { x: { time: false } },
    axes: [{ stroke: "#374151" }, { stroke: "#374151", size: 56 }],
    series: [{ label: "step" }, ...allKeys.map((k, i) => ({ label: k, stroke: COLORS[i % COLORS.length], width: 2, spanGaps: true }))],
    legend: { show: allKeys.length > 1, live: false },
  };
  const u = new uPlot(opts, data, box);
  c = view.charts[stage] = { box, u, keys: allKeys, data, dirty: false };
  return c;
}

function addPoint(stage, step, losses) {
  const keys = Object.keys(losses || {});
  if (!keys.length) return;
  const c = chartFor(stage, keys);
  c.data[0].push(step);
  c.keys.forEach((k, i) => c.data[1 + i].push(k in losses ? losses[k] : null));
  c.box.dataset.points = c.data[0].length;
  if (!c.dirty) {
    c.dirty = true;
    requestAnimationFrame(() => { c.dirty = false; c.u.setData(c.data); });
  }
}

const CHART_HEIGHT = 130;
function chartWidth(box) { return Math.max(box.clientWidth - 8, 160); }
window.addEventListener("resize", () => {
  for (const c of Object.values(view.charts)) c.u.setSize({ width: chartWidth(c.box), height: CHART_HEIGHT });
});

// -- files, preview, result -------------------------------------------------------------------
function outputFor(job, artifactName) {
  for (const [name, o] of Object.entries(job.outputs || {})) if (o.artifact === artifactName) return [name, o];
  return [null, null];
}

async function downloadWithKey(url, filename) {
  const r = await fetch(url, { headers: headers() });
  if (!r.ok) { setStatus(`download failed (HTTP ${r.status})`); return; }
  const href = URL.createObjectURL(await r.blob());
  const a = el("a", { href, download: filename });
  a.click();
  setTimeout(() => URL.revokeObjectURL(href), 1000);
}

function addFile(art) {
  const tbody = $("files").tBodies[0];
  let tr = [...tbody.rows].find(r => r.dataset.artifact === art.name);
  if (!tr) {
    tr = el("tr");
    tr.dataset.artifact = art.name;
    tbody.append(tr);
  }
  tr.textContent = "";
  const base = art.name.split("/").pop();
  const [outName, out] = view.job ? outputFor(view.job, art.name) : [null, null];
  let link;
  if (out) {
    link = el("a", { className: "download button", href: out.signed_url, textContent: "Download" });
    link.download = `dm4d-${view.id}-${base}`;
    link.dataset.output = outName;
  } else {
    link = el("button", { type: "button", className: "download", textContent: "Download" });
    link.onclick = () => downloadWithKey(art.url, `dm4d-${view.id}-${base}`);
  }
  link.setAttribute("aria-label", "download " + art.name);
  tr.append(el("td", { className: "file", textContent: art.name }), el("td", { textContent: art.stage }),
    el("td", { className: "size", textContent: fmtBytes(art.size_bytes) }), el("td", {}, link));
}

function renderFiles(job) {
  $("files").tBodies[0].textContent = "";
  for (const art of job.artifacts) addFile(art);
}

async function showPreviewImage(art) {
  try {
    const r = await fetch(art.url, { headers: headers() });
    if (!r.ok) return;
    const img = $("preview-image");
    if (img.src.startsWith("blob:")) URL.revokeObjectURL(img.src);
    img.src = URL.createObjectURL(await r.blob());
    img.alt = "latest preview: " + art.name;
    $("preview-section").hidden = false;
  } catch (e) { /* a preview is optional */ }
}

function renderResult(job) {
  const out = job.outputs || {};
  $("result-section").hidden = false;
  if (out.preview_mp4 && !$("preview-video").getAttribute("src")) {
    if (out.poster) $("preview-video").poster = out.poster.signed_url;
    $("preview-video").src = out.preview_mp4.signed_url;
    $("preview-figure").hidden = false;
  }
  const local = dm4d.localInputs.get(job.id);
  if (local && !$("input-video").getAttribute("src")) {
    $("input-video").src = local;
    $("input-figure").hidden = false;
  }
  if (view.viewer) return;
  const msg = $("viewer-message");
  if (!out.glb) {
    msg.textContent = "This job has no GLB, so there is nothing to show in 3D (download the USD below).";
    msg.hidden = false;
    return;
  }
  const splats = out.splats_ply ? { url: out.splats_ply.signed_url, format: "Ply" }
    : out.splats_spz ? { url: out.splats_spz.signed_url, format: "Spz" } : null;
  view.viewer = createViewer($("viewer"), out.glb.signed_url, splats, (text) => {
    msg.textContent = text;
    msg.hidden = false;
  });
}

dm4d.onRoute.job = showJob;
initActions();
