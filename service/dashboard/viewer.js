// dm4d dashboard, the 3D viewer: the result GLB (one mesh, vertex colours, morph-target
// animation; pipeline/export/gltf.py) in three.js (vendor/three-viewer.min.js, global
// DM4D3D) with orbit controls, play/pause and a time scrubber; where the job has splats
// (result_splats.ply/.spz, frame 0) a toggle swaps the mesh for them (GaussianSplats3D).
"use strict";

function webglAvailable() {
  try {
    const c = document.createElement("canvas");
    return Boolean(c.getContext("webgl2") || c.getContext("webgl"));
  } catch (e) { return false; }
}

function createViewer(root, url, splats, onMessage) {
  const T = window.DM4D3D;
  const holder = root.querySelector(".viewer-canvas");
  const play = root.querySelector("#viewer-play");
  const scrub = root.querySelector("#viewer-scrub");
  const time = root.querySelector("#viewer-time");
  if (!T || !webglAvailable()) {
    onMessage("This browser cannot draw WebGL, so the 3D view is off; download the GLB or USD below.");
    return { dispose() {} };
  }
  root.hidden = false;
  const canvas = document.createElement("canvas");
  canvas.setAttribute("aria-label", "3D view of the animated result; drag to orbit");
  canvas.tabIndex = 0;
  holder.textContent = "";
  holder.append(canvas);
  const renderer = new T.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  renderer.outputColorSpace = T.SRGBColorSpace;
  renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
  const scene = new T.Scene();
  scene.background = new T.Color(0xeef1f5);
  scene.add(new T.AmbientLight(0xffffff, 1.5));
  const sun = new T.DirectionalLight(0xffffff, 1.5);
  sun.position.set(1, 2, 3);
  scene.add(sun);
  const camera = new T.PerspectiveCamera(40, 1, 0.01, 100);
  const controls = new T.OrbitControls(camera, canvas);
  controls.enableDamping = true;
  const clock = new T.Clock();
  const state = { mixer: null, action: null, duration: 0, playing: true, home: null, raf: 0, frames: 0,
    mesh: null, splats: null, dirty: true };

  function resize() {
    const w = Math.max(holder.clientWidth, 1), h = Math.max(holder.clientHeight, 1);
    renderer.setSize(w, h, false);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
    state.dirty = true;
  }
  const observer = new ResizeObserver(resize);
  observer.observe(holder);
  resize();

  function frameObject(object) {
    const box = new T.Box3().setFromObject(object);
    const centre = box.getCenter(new T.Vector3());
    const size = box.getSize(new T.Vector3()).length() || 1;
    camera.near = size / 100;
    camera.far = size * 100;
    camera.position.copy(centre).add(new T.Vector3(0.3, 0.5, 1).normalize().multiplyScalar(size * 0.95));
    camera.updateProjectionMatrix();
    controls.target.copy(centre);
    controls.update();
    state.home = { position: camera.position.clone(), target: centre.clone() };
  }

  function showTime() {
    const t = state.action ? state.action.time : 0;
    scrub.value = state.duration ? t / state.duration : 0;
    time.textContent = `${t.toFixed(2)} / ${state.duration.toFixed(2)} s`;
  }

  function setPlaying(on) {
    state.playing = on;
    play.textContent = on ? "Pause" : "Play";
    play.setAttribute("aria-pressed", String(on));
    root.dataset.playing = String(on);
    clock.getDelta();
    state.dirty = true;
  }

  // drawn on demand: while it plays, shows splats (they sort over a few frames) or moves
  function tick() {
    state.raf = requestAnimationFrame(tick);
    const dt = clock.getDelta();
    if (state.mixer && state.playing) { state.mixer.update(dt); showTime(); state.dirty = true; }
    if (controls.update()) state.dirty = true;
    if (!state.dirty && !(state.splats && state.splats.visible)) return;
    state.dirty = false;
    renderer.render(scene, camera);
    state.frames += 1;
    canvas.dataset.frames = state.frames;
    if (state.loaded && root.dataset.loaded !== "yes") root.dataset.loaded = "yes";
  }
  controls.addEventListener("change", () => { state.dirty = true; });

  root.dataset.loaded = "loading";
  new T.GLTFLoader().load(url, (gltf) => {
    scene.add(gltf.scene);
    state.mesh = gltf.scene;
    frameObject(gltf.scene);
    const clip = gltf.animations[0];
    if (clip) {
      state.mixer = new T.AnimationMixer(gltf.scene);
      state.action = state.mixer.clipAction(clip);
      state.action.setLoop(T.LoopRepeat, Infinity);
      state.action.play();
      state.duration = clip.duration;
    }
    play.disabled = scrub.disabled = !clip;
    state.loaded = true; // data-loaded turns "yes" once a frame with it is drawn
    state.dirty = true;
    root.dataset.duration = state.duration.toFixed(3);
    showTime();
  }, undefined, (err) => {
    root.dataset.loaded = "error";
    onMessage("The 3D result could not be loaded: " + (err && err.message ? err.message : err));
  });

  play.onclick = () => setPlaying(!state.playing);
  scrub.oninput = () => {
    if (!state.action) return;
    setPlaying(false);
    state.action.time = Number(scrub.value) * state.duration;
    state.mixer.update(0);
    showTime();
    state.dirty = true;
  };
  root.querySelector("#viewer-reset").onclick = () => {
    if (!state.home) return;
    camera.position.copy(state.home.position);
    controls.target.copy(state.home.target);
    controls.update();
  };
  const toggle = root.querySelector("#viewer-splats");
  root.querySelector("#viewer-splats-label").hidden = !splats;
  toggle.checked = false;
  toggle.onchange = () => {
    const on = toggle.checked;
    if (state.mesh) state.mesh.visible = !on;
    if (on && !state.splats) {
      state.splats = new T.DropInViewer({ sharedMemoryForWorkers: false, gpuAcceleratedSort: false });
      scene.add(state.splats);
      root.dataset.splats = "loading";
      state.splats.addSplatScene(splats.url, { format: T.SceneFormat[splats.format], showLoadingUI: false })
        .then(() => { root.dataset.splats = "loaded"; })
        .catch((err) => {
          root.dataset.splats = "error";
          onMessage("The splats could not be loaded: " + (err && err.message ? err.message : err));
        });
    }
    if (state.splats) state.splats.visible = on;
    state.dirty = true;
  };
  setPlaying(true);
  tick();

  return {
    dispose() {
      cancelAnimationFrame(state.raf);
      if (state.splats) state.splats.dispose();
      observer.disconnect();
      controls.dispose();
      renderer.dispose();
      holder.textContent = "";
      root.hidden = true;
      delete root.dataset.loaded;
    },
  };
}
