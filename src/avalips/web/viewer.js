// The avalips viewer: an avatar glTF whose viseme morph targets follow the server's frames,
// from the microphone (live) or from an audio file (played in sync with the weights).
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { createStage, lookAt } from "./stage.js";
import { AvalipsClient, defaultServerUrl } from "./avalips-client.js";

// The server's token (avalips serve --token) lives in a cookie this page sets when asked
// for it, never in a URL (history, proxy logs): the browser sends it with the WebSocket
// handshake and the avatar request. An old ?token= link is moved into the cookie.
const TOKEN_COOKIE = "avalips_token";
const params = new URLSearchParams(location.search);
if (params.has("token")) {
  setToken(params.get("token"));
  params.delete("token");
  const query = params.toString();
  history.replaceState(null, "", location.pathname + (query ? `?${query}` : "") + location.hash);
}
function setToken(value) {
  document.cookie = `${TOKEN_COOKIE}=${encodeURIComponent(value)}; path=/; SameSite=Strict`;
}
const START_DELAY_S = 0.3; // file playback starts this long after streaming: frames arrive first
const CHUNK_S = 0.1; // file audio goes to the server in chunks of this length

const $ = (id) => document.getElementById(id);
const status = (text) => ($("status").textContent = text);

// ------------------------------------------------------------------ scene

const { renderer, scene, camera, controls } = createStage($("stage"));

// ------------------------------------------------------------------ avatar

const state = {
  avatar: null, // the glTF scene
  bindings: new Map(), // shape name -> [[mesh, morph index], ...]
  shapes: [], // the server's shape names, in frame order
  weights: new Float32Array(0), // what the mesh shows now
  mode: "idle", // idle | file | mic
  latency: [], // recent per-frame processing latencies (ms)
  history: [], // [{t, weights}] what reached the mesh, for tests and curious users
  framesReceived: 0,
};

async function loadAvatar(source, name) {
  const loader = new GLTFLoader();
  const gltf = await (source instanceof ArrayBuffer
    ? loader.parseAsync(source, "")
    : loader.loadAsync(source));
  if (state.avatar) scene.remove(state.avatar);
  state.avatar = gltf.scene;
  scene.add(gltf.scene);
  const morphed = [];
  gltf.scene.traverse((o) => {
    if (o.isMesh && o.morphTargetDictionary) morphed.push(o);
  });
  lookAt(camera, controls, morphed.length ? morphed : [gltf.scene]);
  state.morphMeshes = morphed;
  bindShapes();
  status(`${name}: ${morphed.length} meshes with morph targets`);
}

function bindShapes() {
  state.bindings = new Map();
  for (const name of state.shapes) {
    const hits = [];
    for (const mesh of state.morphMeshes || []) {
      const dict = mesh.morphTargetDictionary;
      let i = dict[name];
      if (i === undefined) {
        const lower = name.toLowerCase();
        const k = Object.keys(dict).find((n) => n.toLowerCase() === lower);
        if (k !== undefined) i = dict[k];
      }
      if (i !== undefined) hits.push([mesh, i]);
    }
    state.bindings.set(name, hits);
  }
  drawBars();
}

function applyWeights(weights) {
  state.weights = weights;
  state.shapes.forEach((name, k) => {
    for (const [mesh, i] of state.bindings.get(name) || []) mesh.morphTargetInfluences[i] = weights[k];
  });
}

// ------------------------------------------------------------------ panel

let barFills = [];
function drawBars() {
  const bars = $("bars");
  bars.textContent = "";
  barFills = state.shapes.map((name) => {
    const row = document.createElement("div");
    row.className = "bar" + ((state.bindings.get(name) || []).length ? "" : " missing");
    row.title = (state.bindings.get(name) || []).length ? name : `${name}: not on this avatar`;
    row.innerHTML = `<span></span><div class="track"><div class="fill"></div></div><span>0.00</span>`;
    row.firstChild.textContent = name.replace(/^viseme_/, "");
    bars.appendChild(row);
    return [row.querySelector(".fill"), row.lastChild];
  });
}

function updatePanel() {
  barFills.forEach(([fill, num], k) => {
    const w = state.weights[k] || 0;
    fill.style.width = `${Math.round(w * 100)}%`;
    num.textContent = w.toFixed(2);
  });
  if (state.mode === "file" && playback) {
    const ahead = (playback.timeline.length / (client ? client.fps : 25)) - heardTime();
    $("latency").textContent = `latency: file streamed ${Math.max(0, ahead).toFixed(1)} s ahead of playback`;
  } else if (state.latency.length) {
    const sorted = [...state.latency].sort((a, b) => a - b);
    const median = sorted[Math.floor(sorted.length / 2)];
    const lookahead = client ? client.lookaheadMs : 130;
    $("latency").textContent =
      `latency: ${Math.round(lookahead + median)} ms (${lookahead} lookahead + ${Math.round(median)} processing)`;
  }
}

// ------------------------------------------------------------------ server

let client = null;
async function session(sampleRate) {
  if (client) client.close();
  client = await AvalipsClient.connect(defaultServerUrl(), { sampleRate });
  client.onclose = (ev) => {
    if (ev.code !== 1000 && ev.code !== 1005) status(`server closed the stream: ${ev.code} ${ev.reason}`);
  };
  if (client.shapes.join() !== state.shapes.join()) {
    state.shapes = client.shapes;
    state.weights = new Float32Array(state.shapes.length);
    bindShapes();
  }
  return client;
}

function noteFrame(f) {
  state.framesReceived++;
  if (Number.isFinite(f.latencyMs)) {
    state.latency.push(f.latencyMs);
    if (state.latency.length > 50) state.latency.shift();
  }
}

// ------------------------------------------------------------------ sources

let audioCtx = null;
function context() {
  if (!audioCtx) audioCtx = new AudioContext();
  if (audioCtx.state === "suspended") audioCtx.resume();
  return audioCtx;
}

let playback = null; // {t0, duration, timeline: [Float32Array], source}

async function playFile(file) {
  stopAll();
  const ctx = context();
  status(`decoding ${file.name}…`);
  const buffer = await ctx.decodeAudioData(await file.arrayBuffer());
  const pcm = mono(buffer);
  const c = await session(buffer.sampleRate);
  const timeline = [];
  c.onframe = (f) => {
    timeline[f.index] = f.weights;
    noteFrame(f);
  };
  const done = streamFast(c, pcm, buffer.sampleRate);
  const source = ctx.createBufferSource();
  source.buffer = buffer;
  source.connect(ctx.destination);
  const t0 = ctx.currentTime + START_DELAY_S;
  source.start(t0);
  playback = { t0, duration: buffer.duration, timeline, source, ended: false };
  state.mode = "file";
  state.history = [];
  source.onended = () => {
    if (playback && playback.source === source) playback.ended = true;
  };
  status(`playing ${file.name} (${buffer.duration.toFixed(1)} s)`);
  await done;
  c.close(); // every frame is in; the session's job is done
  return new Promise((resolve) => source.addEventListener("ended", () => resolve(), { once: true }));
}

async function streamFast(c, pcm, rate) {
  // Faster than real time, but never more than ~1 s of audio waiting in the socket.
  const n = Math.round(rate * CHUNK_S);
  for (let i = 0; i < pcm.length; i += n) {
    // and never near the server's limit on how far ahead of real time a stream may run
    while (c.bufferedAmount > rate * 4 || c.aheadS > c.maxAheadS - 5) {
      await new Promise((r) => setTimeout(r, 10));
    }
    c.send(pcm.subarray(i, i + n));
  }
  return c.end();
}

function mono(buffer) {
  const out = new Float32Array(buffer.length);
  for (let ch = 0; ch < buffer.numberOfChannels; ch++) {
    const data = buffer.getChannelData(ch);
    for (let i = 0; i < out.length; i++) out[i] += data[i] / buffer.numberOfChannels;
  }
  return out;
}

let mic = null;
async function startMic() {
  stopAll();
  const ctx = context();
  const stream = await navigator.mediaDevices.getUserMedia({
    audio: { echoCancellation: true, noiseSuppression: false, autoGainControl: true },
  });
  await ctx.audioWorklet.addModule("./capture-worklet.js");
  const c = await session(ctx.sampleRate);
  c.onframe = (f) => {
    applyWeights(f.weights);
    noteFrame(f);
  };
  const src = ctx.createMediaStreamSource(stream);
  const node = new AudioWorkletNode(ctx, "avalips-capture");
  const mute = ctx.createGain();
  mute.gain.value = 0; // keeps the worklet pulled by the graph without echoing the voice
  node.port.onmessage = (ev) => c.ws.readyState === 1 && c.send(ev.data);
  src.connect(node).connect(mute).connect(ctx.destination);
  mic = { stream, src, node };
  state.mode = "mic";
  $("mic").textContent = "Stop microphone";
  status(`microphone at ${ctx.sampleRate} Hz`);
}

function stopAll() {
  if (client) client.onframe = null; // frames still in flight must not move the face
  if (mic) {
    mic.stream.getTracks().forEach((t) => t.stop());
    mic.src.disconnect();
    mic.node.disconnect();
    mic = null;
    client.end().finally(() => client.close());
    $("mic").textContent = "Microphone";
  }
  if (playback) {
    try { playback.source.stop(); } catch { /* already stopped */ }
    playback = null;
  }
  state.mode = "idle";
  applyWeights(new Float32Array(state.shapes.length));
}

// Seconds into the file of the sound leaving the speakers now.
function heardTime() {
  return audioCtx.currentTime - (audioCtx.outputLatency || 0) - playback.t0;
}

// File playback: the weights for the audio being heard now, interpolated between frames.
function filePlaybackWeights() {
  const t = heardTime();
  const K = state.shapes.length;
  if (t < 0 || t > playback.duration) return new Float32Array(K);
  const f = t * client.fps;
  const i = Math.floor(f);
  let a = playback.timeline[i];
  let b = playback.timeline[i + 1] || a;
  if (!a) {
    // not arrived yet: hold the newest frame we have
    for (let j = Math.min(i, playback.timeline.length - 1); j >= 0 && !a; j--) a = playback.timeline[j];
    if (!a) return new Float32Array(K);
    b = a;
  }
  const u = f - i, out = new Float32Array(K);
  for (let k = 0; k < K; k++) out[k] = a[k] * (1 - u) + b[k] * u;
  return out;
}

// ------------------------------------------------------------------ UI and loop

$("mic").onclick = () => (mic ? stopAll() : startMic().catch((e) => status(`microphone: ${e.message}`)));
$("audio-file").onchange = (e) => e.target.files[0] && handleFile(e.target.files[0]);
$("glb-file").onchange = (e) => e.target.files[0] && handleFile(e.target.files[0]);

async function handleFile(file) {
  try {
    if (/\.glb$/i.test(file.name)) await loadAvatar(await file.arrayBuffer(), file.name);
    else await playFile(file);
  } catch (e) {
    status(`${file.name}: ${e.message}`);
    throw e;
  }
}

let dragDepth = 0;
window.addEventListener("dragenter", (e) => { e.preventDefault(); dragDepth++; document.body.classList.add("dragging"); });
window.addEventListener("dragleave", () => { if (--dragDepth <= 0) document.body.classList.remove("dragging"); });
window.addEventListener("dragover", (e) => e.preventDefault());
window.addEventListener("drop", (e) => {
  e.preventDefault();
  dragDepth = 0;
  document.body.classList.remove("dragging");
  for (const file of e.dataTransfer.files) handleFile(file);
});

function tick() {
  if (state.mode === "file" && playback) {
    applyWeights(filePlaybackWeights());
    state.history.push({ heard: heardTime(), weights: meshWeights() });
  }
  updatePanel();
  controls.update();
  renderer.render(scene, camera);
  requestAnimationFrame(tick);
}

// What the mesh itself shows for each server shape (the first mesh that carries it).
function meshWeights() {
  return state.shapes.map((name) => {
    const hit = (state.bindings.get(name) || [])[0];
    return hit ? hit[0].morphTargetInfluences[hit[1]] : null;
  });
}

// A handle for tests and the console.
window.avalipsViewer = {
  state, handleFile, loadAvatar, meshWeights, playFile, stopAll,
  playbackDuration: () => (playback ? playback.duration : 0),
};

// Until the server accepts this page's cookie (GET /auth: 200, not 401), ask for the token.
async function authorise() {
  while ((await fetch("./auth", { cache: "no-store" })).status === 401) {
    const form = $("token-form");
    form.hidden = false;
    status("this server needs its token (avalips serve --token)");
    await new Promise((resolve) => (form.onsubmit = (e) => (e.preventDefault(), resolve())));
    setToken($("token").value);
    $("token").value = "";
    form.hidden = true;
  }
}

async function init() {
  const avatarUrl = "./avatar.glb";
  try {
    await authorise();
    // Shapes first: the bars and bindings need the server's names.
    const c = await session(16000);
    c.close();
    client = c;
    await loadAvatar(avatarUrl, "default avatar");
    status("ready: drop an audio file, or press Microphone");
  } catch (e) {
    status(`could not load the avatar (${e.message}); drop a .glb`);
  }
  window.avalipsViewer.ready = true;
  requestAnimationFrame(tick);
}
init();
