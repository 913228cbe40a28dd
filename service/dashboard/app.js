// dm4d dashboard: the API key, the router (/dashboard: the list; /dashboard/jobs/<id>: one
// job, job.js), the job list (filters, pages, live over the event websocket) and the
// new-job form (options from the API's schema, drag and drop, upload progress).
"use strict";

const TERMINAL = new Set(["succeeded", "failed", "canceled"]);
const dm4d = { onRoute: {}, localInputs: new Map() }; // job.js registers its view here

function key() { return localStorage.getItem("dm4d.key") || ""; }
function headers() { return { Authorization: "Bearer " + key() }; }
function setStatus(text) { document.getElementById("status").textContent = text; }
function el(tag, props = {}, ...children) {
  const e = Object.assign(document.createElement(tag), props);
  e.append(...children);
  return e;
}

class ApiError extends Error {
  constructor(status, body) {
    super((body.message || "HTTP " + status));
    this.status = status;
    this.code = body.code || String(status);
    this.detail = body.detail || null;
  }
}

async function api(path, opts = {}) {
  const r = await fetch(path, { ...opts, headers: { ...headers(), ...(opts.headers || {}) } });
  if (!r.ok) {
    let body = {};
    try { body = await r.json(); } catch (e) { /* not json */ }
    throw new ApiError(r.status, body);
  }
  return r.status === 204 ? null : r.json();
}

function fmtBytes(n) {
  if (n < 1024) return n + " B";
  const units = ["KiB", "MiB", "GiB"];
  let v = n / 1024, i = 0;
  while (v >= 1024 && i < units.length - 1) { v /= 1024; i++; }
  return v.toFixed(v < 10 ? 1 : 0) + " " + units[i];
}
function fmtSeconds(s) {
  if (s === null || s === undefined || !isFinite(s)) return "";
  if (s < 60) return s.toFixed(s < 10 ? 1 : 0) + " s";
  if (s < 3600) return Math.floor(s / 60) + " min " + Math.round(s % 60) + " s";
  return Math.floor(s / 3600) + " h " + Math.round((s % 3600) / 60) + " min";
}
function fmtAge(iso) {
  const s = (Date.now() - Date.parse(iso)) / 1000;
  if (s < 60) return "just now";
  if (s < 3600) return Math.floor(s / 60) + " min ago";
  if (s < 86400) return Math.floor(s / 3600) + " h ago";
  return Math.floor(s / 86400) + " d ago";
}
function jobDuration(job) {
  if (job.metrics && job.metrics.total_time) return job.metrics.total_time;
  if (!job.started_at) return null;
  const end = job.finished_at ? Date.parse(job.finished_at) : Date.now();
  return (end - Date.parse(job.started_at)) / 1000;
}

// -- event websockets: one per followed job, resumed after the last id on a drop --------
const sockets = new Map(); // job id -> {ws, handler, retry}
const lastEvent = new Map(); // job id -> last event id delivered

function follow(jobId, handler, after) {
  unfollow(jobId);
  if (after) lastEvent.set(jobId, after);
  const entry = { ws: null, handler, retry: 1000, timer: null, closed: false };
  sockets.set(jobId, entry);
  const open = () => {
    const proto = location.protocol === "https:" ? "wss" : "ws";
    const url = `${proto}://${location.host}/v1/jobs/${jobId}/events?after=` +
      `${lastEvent.get(jobId) || "0-0"}&access_token=${encodeURIComponent(key())}`;
    const ws = new WebSocket(url);
    entry.ws = ws;
    ws.onopen = () => { entry.retry = 1000; };
    ws.onmessage = (msg) => {
      const ev = JSON.parse(msg.data);
      lastEvent.set(jobId, ev.id);
      entry.handler(ev);
    };
    ws.onclose = (e) => {
      if (entry.closed || e.code === 1000 || e.code >= 4000) {
        if (sockets.get(jobId) === entry) sockets.delete(jobId);
        return;
      }
      // dropped mid-run: reconnect with after=<last id> (nothing missed, nothing twice)
      entry.timer = setTimeout(open, entry.retry);
      entry.retry = Math.min(entry.retry * 2, 15000);
    };
  };
  open();
}

function unfollow(jobId) {
  const entry = sockets.get(jobId);
  if (!entry) return;
  entry.closed = true;
  clearTimeout(entry.timer);
  const ws = entry.ws;
  if (ws && ws.readyState === WebSocket.CONNECTING) ws.onopen = () => ws.close(1000);
  else if (ws && ws.readyState === WebSocket.OPEN) ws.close(1000);
  sockets.delete(jobId);
}
function unfollowAll() { for (const id of [...sockets.keys()]) unfollow(id); }

// -- sign in ----------------------------------------------------------------------------
function showSignedIn(on) {
  document.getElementById("sign-out").hidden = !on;
  document.getElementById("sign-in-button").textContent = on ? "Change key" : "Sign in";
}

async function signIn(event) {
  event.preventDefault();
  const input = document.getElementById("api-key");
  const candidate = input.value.trim();
  if (!candidate) { input.reportValidity(); return; }
  const r = await fetch("/v1/jobs?limit=1", { headers: { Authorization: "Bearer " + candidate } });
  if (!r.ok) {
    setStatus(r.status === 401 ? "key refused: the server does not know this API key"
      : "sign-in failed (HTTP " + r.status + ")");
    input.setAttribute("aria-invalid", "true");
    return;
  }
  input.removeAttribute("aria-invalid");
  localStorage.setItem("dm4d.key", candidate);
  showSignedIn(true);
  setStatus("signed in");
  route();
}

function initKey() {
  const m = location.hash.match(/key=([^&]+)/);
  if (m) {
    localStorage.setItem("dm4d.key", decodeURIComponent(m[1]));
    history.replaceState(null, "", location.pathname);
  }
  document.getElementById("api-key").value = key();
  showSignedIn(Boolean(key()));
  document.getElementById("sign-in").addEventListener("submit", signIn);
  document.getElementById("sign-out").addEventListener("click", () => {
    localStorage.removeItem("dm4d.key");
    document.getElementById("api-key").value = "";
    showSignedIn(false);
    route();
  });
}

// -- router -----------------------------------------------------------------------------
function navigate(path) {
  history.pushState(null, "", path);
  route();
}

function route() {
  unfollowAll();
  clearInterval(listState.timer);
  const m = location.pathname.match(/^\/dashboard\/jobs\/([A-Za-z0-9_-]+)$/);
  document.getElementById("list-view").hidden = Boolean(m);
  document.getElementById("job-view").hidden = !m;
  if (!key()) { setStatus("enter an API key and sign in"); return; }
  if (m) dm4d.onRoute.job(m[1]);
  else showList();
}

document.addEventListener("click", (e) => {
  const a = e.target.closest("a[data-route]");
  if (!a || e.ctrlKey || e.metaKey || e.shiftKey || e.button !== 0) return;
  e.preventDefault();
  navigate(a.getAttribute("href"));
});
window.addEventListener("popstate", route);

// -- job list ---------------------------------------------------------------------------
const listState = { cursors: [null], page: 0, next: null, timer: null };

function row(job) {
  const tbody = document.querySelector("#jobs tbody");
  let tr = tbody.querySelector(`tr[data-job-id="${job.id}"]`);
  if (!tr) {
    tr = el("tr");
    tr.dataset.jobId = job.id;
    tr.innerHTML = `<td class="id"><a data-route></a></td><td class="name"></td>
      <td class="state"></td><td class="stage"></td>
      <td><div class="bar" aria-hidden="true"><div></div></div><span class="pct"></span></td>
      <td class="age wide"></td><td class="duration wide"></td><td class="actions"></td>`;
    const a = tr.querySelector(".id a");
    a.href = `/dashboard/jobs/${job.id}`;
    a.textContent = job.id.slice(-8);
    a.title = job.id;
    a.setAttribute("aria-label", "open job " + job.id);
    tbody.append(tr);
  }
  return tr;
}

function renderRow(job) {
  const tr = row(job);
  tr.querySelector(".name").textContent = job.name || job.input.filename;
  updateRow(tr, job.state, job.stage, job.progress);
  tr.querySelector(".age").textContent = fmtAge(job.created_at);
  tr.querySelector(".age").title = job.created_at;
  tr.querySelector(".duration").textContent = fmtSeconds(jobDuration(job));
  if (job.state === "failed" && job.error) tr.querySelector(".stage").textContent =
    (job.stage ? job.stage + ": " : "") + job.error.message;
  const actions = tr.querySelector(".actions");
  actions.textContent = "";
  if (!TERMINAL.has(job.state)) {
    const b = el("button", { type: "button", className: "cancel", textContent: "Cancel" });
    b.setAttribute("aria-label", "cancel job " + job.id);
    b.onclick = () => cancelJob(job).then(j => j && renderRow(j));
    actions.append(b);
  }
  const usd = job.outputs && job.outputs.usdc;
  if (job.state === "succeeded" && usd) {
    const a = el("a", { className: "download button", href: usd.signed_url, textContent: "USD" });
    a.download = `dm4d-${job.id}-result.usdc`;
    a.setAttribute("aria-label", "download the USD of job " + job.id);
    actions.append(a);
  }
}

function updateRow(tr, state, stage, progress) {
  const s = tr.querySelector(".state");
  s.textContent = state;
  s.className = "state state-" + state;
  if (stage) tr.querySelector(".stage").textContent = stage;
  if (progress !== undefined && progress !== null) {
    tr.querySelector(".bar > div").style.width = (100 * progress).toFixed(1) + "%";
    tr.querySelector(".pct").textContent = " " + (100 * progress).toFixed(0) + "%";
  }
}

function followRow(job) {
  if (TERMINAL.has(job.state)) return;
  follow(job.id, (ev) => {
    const tr = row(job);
    if (ev.type === "progress") updateRow(tr, "running", ev.stage, ev.progress);
    else if (ev.type === "stage_started") updateRow(tr, "running", ev.stage, null);
    else if (ev.type === "retrying") updateRow(tr, "running", `${ev.stage} (retry ${ev.attempt})`, null);
    else if (ev.type === "status") {
      updateRow(tr, ev.state, ev.stage, ev.progress);
      if (TERMINAL.has(ev.state)) api(`/v1/jobs/${job.id}`).then(renderRow).catch(() => {});
    }
  }, job.last_event_id);
}

async function loadList() {
  const params = new URLSearchParams({ limit: "20" });
  const state = document.getElementById("state-filter").value;
  if (state) params.set("state", state);
  const cursor = listState.cursors[listState.page];
  if (cursor) params.set("cursor", cursor);
  try {
    const list = await api("/v1/jobs?" + params);
    const tbody = document.querySelector("#jobs tbody");
    const ids = new Set(list.items.map(j => j.id));
    for (const tr of [...tbody.rows]) if (!ids.has(tr.dataset.jobId)) { unfollow(tr.dataset.jobId); tr.remove(); }
    for (const job of list.items) {
      renderRow(job);
      tbody.append(row(job)); // newest first, as the API lists them
      if (!sockets.has(job.id)) followRow(job);
    }
    listState.next = list.next_cursor;
    document.getElementById("older").disabled = !list.next_cursor;
    document.getElementById("newer").disabled = listState.page === 0;
    document.getElementById("empty").hidden = list.items.length > 0;
    setStatus(`${list.items.length} job(s)` + (listState.page ? `, page ${listState.page + 1}` : ""));
  } catch (e) { setStatus(e.message); }
}

function showList() {
  document.title = "dm4d — jobs";
  loadList();
  // running jobs update over their websockets; this only picks up jobs made elsewhere
  listState.timer = setInterval(() => { if (!document.hidden) loadList(); }, 30000);
}

function initList() {
  document.getElementById("state-filter").addEventListener("change", () => {
    listState.cursors = [null]; listState.page = 0;
    unfollowAll();
    document.querySelector("#jobs tbody").textContent = "";
    loadList();
  });
  document.getElementById("older").addEventListener("click", () => {
    listState.cursors[listState.page + 1] = listState.next;
    listState.page += 1;
    loadList();
  });
  document.getElementById("newer").addEventListener("click", () => {
    listState.page = Math.max(0, listState.page - 1);
    loadList();
  });
}

async function cancelJob(job) {
  if (!confirm(`Cancel job ${job.name || job.id}? Its running stage stops at the next step.`)) return null;
  try { return await api(`/v1/jobs/${job.id}/cancel`, { method: "POST" }); } catch (e) { setStatus(e.message); return null; }
}

// -- new job ----------------------------------------------------------------------------
const MAIN_OPTIONS = ["preset", "n_frames", "resolution", "refine_steps", "dynamic_steps", "seed"];

async function loadOptionSchema() {
  const box = document.getElementById("options");
  let props = {};
  try {
    const spec = await (await fetch("/openapi.json")).json();
    props = spec.components.schemas.JobOptions.properties;
  } catch (e) { setStatus("could not read the API schema: " + e.message); }
  for (const name of MAIN_OPTIONS) {
    const p = props[name] || {};
    const t = (p.anyOf || [p]).find(x => x.type && x.type !== "null") || {};
    const help = (p.description || "") +
      (t.minimum !== undefined ? ` (${t.minimum}–${t.maximum}; empty: the preset's value)` : "");
    let input;
    if (t.enum) {
      input = el("select", { id: name });
      for (const v of t.enum) input.append(el("option", { value: v, textContent: v }));
      if (p.default) input.value = p.default;
    } else {
      input = el("input", { id: name, type: "number", placeholder: "default", step: "1" });
      if (t.minimum !== undefined) input.min = t.minimum;
      if (t.maximum !== undefined) input.max = t.maximum;
    }
    input.setAttribute("aria-describedby", name + "-help");
    const label = el("label", { className: "field" }, (p.title || name).toLowerCase() + " ", input,
      el("small", { id: name + "-help", className: "help", textContent: help }));
    box.append(label);
  }
}

function chosenFile() { return document.getElementById("file").files[0]; }

function validateForm() {
  const form = document.getElementById("upload");
  const file = chosenFile();
  const fileInput = document.getElementById("file");
  if (!file) fileInput.setCustomValidity("choose a video (or a .zip of frames) first");
  else if (!(file.type.startsWith("video/") || /\.(zip|mp4|mov|webm|mkv|avi|m4v)$/i.test(file.name)))
    fileInput.setCustomValidity(`${file.name} is not a video or a .zip of frames`);
  else if (file.size === 0) fileInput.setCustomValidity(`${file.name} is empty`);
  else fileInput.setCustomValidity("");
  for (const input of form.querySelectorAll("input[type=number]")) {
    input.setCustomValidity(input.value !== "" && !Number.isInteger(Number(input.value)) ? "a whole number" : "");
  }
  return form.reportValidity();
}

function upload(form) {
  // XMLHttpRequest: fetch() has no upload progress
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    const bar = document.getElementById("upload-progress");
    const pct = document.getElementById("upload-pct");
    bar.hidden = false;
    bar.value = 0;
    xhr.upload.onprogress = (e) => {
      if (!e.lengthComputable) return;
      bar.value = e.loaded / e.total;
      pct.textContent = `uploading ${(100 * bar.value).toFixed(0)}%`;
    };
    xhr.onload = () => {
      let body = {};
      try { body = JSON.parse(xhr.responseText); } catch (e) { /* not json */ }
      if (xhr.status >= 200 && xhr.status < 300) {
        bar.value = 1;
        pct.textContent = "uploaded 100%";
        resolve(body);
      } else reject(new ApiError(xhr.status, body));
    };
    xhr.onerror = () => reject(new Error("the upload was interrupted"));
    xhr.open("POST", "/v1/jobs");
    xhr.setRequestHeader("Authorization", "Bearer " + key());
    xhr.send(form);
  });
}

async function submit(event) {
  event.preventDefault();
  const err = document.getElementById("upload-error");
  err.hidden = true;
  if (!validateForm()) return;
  const file = chosenFile();
  const options = { preset: document.getElementById("preset").value };
  for (const f of MAIN_OPTIONS.slice(1)) {
    const v = document.getElementById(f).value;
    if (v !== "") options[f] = Number(v);
  }
  const name = document.getElementById("name").value.trim();
  if (name) options.name = name;
  const box = document.getElementById("box").value.trim();
  if (box) options.box = box;
  const form = new FormData();
  form.append("video", file);
  form.append("options", JSON.stringify(options));
  const button = document.getElementById("submit");
  button.disabled = true;
  try {
    const job = await upload(form);
    dm4d.localInputs.set(job.id, URL.createObjectURL(file));
    setStatus("uploaded " + job.id);
    navigate(`/dashboard/jobs/${job.id}`);
  } catch (e) {
    err.textContent = `${e.code || "error"}: ${e.message}`;
    err.hidden = false;
  } finally {
    button.disabled = false;
  }
}

function initDrop() {
  const zone = document.getElementById("drop");
  const input = document.getElementById("file");
  for (const t of ["dragenter", "dragover"]) zone.addEventListener(t, (e) => {
    e.preventDefault(); zone.classList.add("over");
  });
  for (const t of ["dragleave", "drop"]) zone.addEventListener(t, () => zone.classList.remove("over"));
  zone.addEventListener("drop", (e) => {
    e.preventDefault();
    if (!e.dataTransfer.files.length) return;
    input.files = e.dataTransfer.files;
    input.dispatchEvent(new Event("change"));
  });
  input.addEventListener("change", () => {
    const f = chosenFile();
    input.setCustomValidity("");
    document.getElementById("drop-help").textContent = f ? `${f.name}, ${fmtBytes(f.size)}` : "Drop a file here or choose one.";
  });
}

// The prompt box: the chosen video's first frame on a canvas; a drag draws the box, which
// is written to #box in source pixels (x0,y0,x1,y1, ends exclusive), as the API takes it.
const promptState = { img: null, scale: 1, w: 0, h: 0, start: null, box: null };

function drawPrompt() {
  const canvas = document.getElementById("first-frame");
  const ctx = canvas.getContext("2d");
  if (promptState.img) ctx.drawImage(promptState.img, 0, 0, canvas.width, canvas.height);
  const b = promptState.box;
  if (b) {
    const s = promptState.scale;
    ctx.strokeStyle = "#ff8c00";
    ctx.lineWidth = 2;
    ctx.strokeRect(b[0] * s, b[1] * s, (b[2] - b[0]) * s, (b[3] - b[1]) * s);
  }
}

function canvasToSource(event) {
  const canvas = document.getElementById("first-frame");
  const r = canvas.getBoundingClientRect();
  const x = ((event.clientX - r.left) * canvas.width) / r.width / promptState.scale;
  const y = ((event.clientY - r.top) * canvas.height) / r.height / promptState.scale;
  return [Math.min(Math.max(x, 0), promptState.w), Math.min(Math.max(y, 0), promptState.h)];
}

function setBox(a, b) {
  const box = [
    Math.floor(Math.min(a[0], b[0])), Math.floor(Math.min(a[1], b[1])),
    Math.ceil(Math.max(a[0], b[0])), Math.ceil(Math.max(a[1], b[1])),
  ];
  if (box[2] - box[0] < 4 || box[3] - box[1] < 4) return;
  promptState.box = box;
  document.getElementById("box").value = box.join(",");
  drawPrompt();
}

function showFirstFrame() {
  const file = chosenFile();
  const panel = document.getElementById("prompt");
  promptState.img = null;
  promptState.box = null;
  if (!file || !file.type.startsWith("video/")) { panel.hidden = true; return; }
  const video = document.createElement("video");
  video.muted = true;
  video.preload = "auto";
  video.src = URL.createObjectURL(file);
  // seek to the start once loaded: 'seeked' means that frame is decoded and can be drawn
  video.addEventListener("loadeddata", () => { video.currentTime = 0; }, { once: true });
  video.addEventListener("seeked", () => {
    promptState.w = video.videoWidth;
    promptState.h = video.videoHeight;
    promptState.scale = Math.min(1, 640 / Math.max(video.videoWidth, 1));
    const canvas = document.getElementById("first-frame");
    canvas.width = Math.round(video.videoWidth * promptState.scale);
    canvas.height = Math.round(video.videoHeight * promptState.scale);
    canvas.dataset.sourceSize = `${video.videoWidth}x${video.videoHeight}`;
    promptState.img = video;
    panel.hidden = false;
    drawPrompt();
  }, { once: true });
}

function initPrompt() {
  const canvas = document.getElementById("first-frame");
  document.getElementById("file").addEventListener("change", showFirstFrame);
  canvas.addEventListener("mousedown", (e) => { promptState.start = canvasToSource(e); });
  canvas.addEventListener("mousemove", (e) => {
    if (promptState.start) setBox(promptState.start, canvasToSource(e));
  });
  window.addEventListener("mouseup", (e) => {
    if (promptState.start) setBox(promptState.start, canvasToSource(e));
    promptState.start = null;
  });
  document.getElementById("clear-box").addEventListener("click", () => {
    promptState.box = null;
    document.getElementById("box").value = "";
    drawPrompt();
  });
}

initKey();
initList();
initDrop();
initPrompt();
document.getElementById("upload").addEventListener("submit", submit);
loadOptionSchema().then(route); // job.js has registered its view by then
