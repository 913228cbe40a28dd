// dm4d dashboard: lists the key's jobs, follows running ones over the event websocket
// (resuming after the last event id it saw), uploads new jobs, cancels, downloads.
"use strict";

const TERMINAL = new Set(["succeeded", "failed", "canceled"]);
const sockets = new Map(); // job id -> WebSocket
const lastEvent = new Map(); // job id -> last event id delivered

function key() { return document.getElementById("api-key").value.trim(); }
function headers() { return { Authorization: "Bearer " + key() }; }
function setStatus(text) { document.getElementById("status").textContent = text; }

function initKey() {
  const input = document.getElementById("api-key");
  const m = location.hash.match(/key=([^&]+)/);
  if (m) {
    localStorage.setItem("dm4d.key", decodeURIComponent(m[1]));
    history.replaceState(null, "", location.pathname);
  }
  input.value = localStorage.getItem("dm4d.key") || "";
  input.addEventListener("change", () => { localStorage.setItem("dm4d.key", key()); refresh(); });
}

async function api(path, opts = {}) {
  const r = await fetch(path, { ...opts, headers: { ...headers(), ...(opts.headers || {}) } });
  if (!r.ok) {
    let body = {};
    try { body = await r.json(); } catch (e) { /* not json */ }
    throw new Error((body.code || r.status) + ": " + (body.message || r.statusText));
  }
  return r.status === 204 ? null : r.json();
}

function row(job) {
  const tbody = document.querySelector("#jobs tbody");
  let tr = tbody.querySelector(`tr[data-job-id="${job.id}"]`);
  if (!tr) {
    tr = document.createElement("tr");
    tr.dataset.jobId = job.id;
    tr.innerHTML = `<td class="id"></td><td class="name"></td><td class="state"></td>
      <td class="stage"></td><td><div class="bar"><div></div></div><span class="pct"></span></td>
      <td class="actions"></td>`;
    tr.querySelector(".id").textContent = job.id.slice(-8);
    tr.querySelector(".id").title = job.id;
    tbody.prepend(tr);
  }
  return tr;
}

function render(job) {
  const tr = row(job);
  tr.querySelector(".name").textContent = job.name || job.input.filename;
  update(tr, job.state, job.stage, job.progress);
  const actions = tr.querySelector(".actions");
  actions.textContent = "";
  if (!TERMINAL.has(job.state)) {
    const b = document.createElement("button");
    b.className = "cancel";
    b.textContent = "Cancel";
    b.onclick = () => api(`/v1/jobs/${job.id}/cancel`, { method: "POST" }).catch(e => setStatus(e.message));
    actions.append(b);
  }
  const result = job.artifacts.find(a => a.name.endsWith("result.usdc"));
  if (job.state === "succeeded" && result) {
    const b = document.createElement("button");
    b.className = "download";
    b.textContent = "Download USD";
    b.onclick = () => download(result);
    actions.append(b);
  }
  if (job.state === "failed" && job.error) tr.querySelector(".stage").textContent = job.error.code;
}

function update(tr, state, stage, progress) {
  const s = tr.querySelector(".state");
  s.textContent = state;
  s.className = "state state-" + state;
  if (stage) tr.querySelector(".stage").textContent = stage;
  if (progress !== undefined && progress !== null) {
    tr.querySelector(".bar > div").style.width = (100 * progress).toFixed(1) + "%";
    tr.querySelector(".pct").textContent = " " + (100 * progress).toFixed(0) + "%";
  }
}

async function download(artifact) {
  const r = await fetch(artifact.url, { headers: headers() });
  const url = URL.createObjectURL(await r.blob());
  const a = document.createElement("a");
  a.href = url;
  a.download = artifact.name.split("/").pop();
  a.click();
  URL.revokeObjectURL(url);
}

function follow(job) {
  if (TERMINAL.has(job.state) || sockets.has(job.id)) return;
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const after = lastEvent.get(job.id) || "0-0";
  const url = `${proto}://${location.host}/v1/jobs/${job.id}/events?after=${after}` +
    `&access_token=${encodeURIComponent(key())}`;
  const ws = new WebSocket(url);
  sockets.set(job.id, ws);
  ws.onmessage = (msg) => {
    const ev = JSON.parse(msg.data);
    lastEvent.set(job.id, ev.id);
    const tr = row(job);
    if (ev.type === "progress") update(tr, "running", ev.stage, ev.progress);
    else if (ev.type === "stage_started") update(tr, "running", ev.stage, null);
    else if (ev.type === "retrying") update(tr, "running", ev.stage + " (retry " + ev.attempt + ")", null);
    else if (ev.type === "status") {
      update(tr, ev.state, ev.stage, ev.progress);
      if (TERMINAL.has(ev.state)) api(`/v1/jobs/${job.id}`).then(render);
    }
  };
  ws.onclose = (e) => {
    sockets.delete(job.id);
    // dropped mid-run: reconnect from the last event id (nothing is missed)
    if (e.code !== 1000 && e.code < 4000) setTimeout(() => api(`/v1/jobs/${job.id}`).then(j => { render(j); follow(j); }), 1000);
  };
}

async function refresh() {
  if (!key()) { setStatus("enter an API key"); return; }
  try {
    const list = await api("/v1/jobs?limit=50");
    for (const job of list.items.slice().reverse()) { render(job); follow(job); }
    setStatus(`${list.items.length} job(s)`);
  } catch (e) { setStatus(e.message); }
}

async function submit(event) {
  event.preventDefault();
  const err = document.getElementById("upload-error");
  err.hidden = true;
  const file = document.getElementById("file").files[0];
  if (!file) return;
  const options = { preset: document.getElementById("preset").value };
  for (const f of ["n_frames", "refine_steps", "dynamic_steps"]) {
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
  try {
    const job = await api("/v1/jobs", { method: "POST", body: form });
    render(job);
    follow(job);
    setStatus("uploaded " + job.id);
  } catch (e) {
    err.textContent = e.message;
    err.hidden = false;
  }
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
  const file = document.getElementById("file").files[0];
  const panel = document.getElementById("prompt");
  promptState.img = null;
  promptState.box = null;
  if (!file || !file.type.startsWith("video/")) { panel.hidden = true; return; }
  const video = document.createElement("video");
  video.muted = true;
  video.preload = "auto";
  video.src = URL.createObjectURL(file);
  video.addEventListener("loadeddata", () => {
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
initPrompt();
document.getElementById("upload").addEventListener("submit", submit);
refresh();
setInterval(refresh, 10000);
