// The no-server viewer: the avalips model runs in this page (avalips-web), from the
// microphone through an AudioWorklet or from an audio file computed here and played in
// sync. Served from any static folder (tools/export_web_model.py --site OUT writes one).
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { createStage, lookAt } from "./stage.js";
import { bindMorphTargets, createLipSync, createLipSyncNode, loadModelBytes } from "avalips-web";

const START_DELAY_S = 0.1; // file playback starts this long after its frames are computed
const CHUNK_S = 0.2; // file audio is analysed in pieces of this length
const SLICE_MS = 100; // analysis runs this long between paints

const $ = (id) => document.getElementById(id);
const status = (text) => ($("status").textContent = text);

// ------------------------------------------------------------------ scene

const { renderer, scene, camera, controls } = createStage($("stage"));

const state = {
  shapes: [], // the model's shape names, in frame order
  bound: [], // those the avatar carries
  weights: new Float32Array(0), // what the mesh shows now
  mode: "idle", // idle | file | mic
  history: [], // [{heard, weights}] what reached the mesh during file playback
  framesReceived: 0,
};
let avatar = null, binding = null, modelBytes = null;

async function loadAvatar(source, name) {
  const loader = new GLTFLoader();
  const gltf = await (source instanceof ArrayBuffer ? loader.parseAsync(source, "") : loader.loadAsync(source));
  if (avatar) scene.remove(avatar);
  avatar = gltf.scene;
  scene.add(avatar);
  const morphed = [];
  avatar.traverse((o) => o.isMesh && o.morphTargetDictionary && morphed.push(o));
  lookAt(camera, controls, morphed.length ? morphed : [avatar]);
  binding = bindMorphTargets(avatar, state.shapes);
  state.bound = binding.bound;
  drawBars();
  status(`${name}: ${morphed.length} meshes with morph targets`);
}

function applyWeights(w) {
  state.weights = w;
  if (binding) binding.apply(w);
}

// ------------------------------------------------------------------ panel

let barFills = [];
function drawBars() {
  const bars = $("bars");
  bars.textContent = "";
  barFills = state.shapes.map((name) => {
    const row = document.createElement("div");
    const on = state.bound.includes(name);
    row.className = "bar" + (on ? "" : " missing");
    row.title = on ? name : `${name}: not on this avatar`;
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
}

// ------------------------------------------------------------------ sources

let audioCtx = null;
function context() {
  if (!audioCtx) audioCtx = new AudioContext();
  if (audioCtx.state === "suspended") audioCtx.resume();
  return audioCtx;
}

let playback = null; // {t0, duration, timeline: [Float32Array], source}
let playGen = 0; // a newer file or a stop cancels an analysis in progress

async function playFile(file) {
  stopAll();
  const gen = playGen;
  const ctx = context();
  status(`decoding ${file.name}…`);
  const buffer = await ctx.decodeAudioData(await file.arrayBuffer());
  const pcm = mono(buffer);
  const lips = await createLipSync({ model: modelBytes });
  const timeline = [];
  const take = (frames) => {
    for (const f of frames) timeline[f.index] = f.weights;
    state.framesReceived += frames.length;
  };
  // every frame first (in slices between paints, so the page stays responsive), then the
  // playback: the face can never wait for the analysis, however busy the machine
  const n = Math.round(buffer.sampleRate * CHUNK_S);
  let slice = performance.now();
  for (let i = 0; i < pcm.length; i += n) {
    take(lips.push(pcm.subarray(i, i + n), buffer.sampleRate));
    if (performance.now() - slice > SLICE_MS) {
      status(`analysing ${file.name}: ${Math.round((100 * i) / pcm.length)} %`);
      await new Promise((r) => setTimeout(r, 0));
      if (gen !== playGen) return;
      slice = performance.now();
    }
  }
  take(lips.flush());
  if (gen !== playGen) return;
  const source = ctx.createBufferSource();
  source.buffer = buffer;
  source.connect(ctx.destination);
  const t0 = ctx.currentTime + START_DELAY_S;
  source.start(t0);
  playback = { t0, duration: buffer.duration, timeline, source, fps: lips.fps };
  state.mode = "file";
  state.history = [];
  status(`playing ${file.name} (${buffer.duration.toFixed(1)} s), computed in this page`);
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
  const lips = await createLipSyncNode(ctx, {
    model: modelBytes,
    onframe: (f) => {
      if (state.mode !== "mic") return;
      applyWeights(f.weights);
      state.framesReceived++;
    },
  });
  const src = ctx.createMediaStreamSource(stream);
  src.connect(lips.node);
  mic = { stream, src, lips };
  state.mode = "mic";
  $("mic").textContent = "Stop microphone";
  const io = Math.round(((ctx.baseLatency || 0) + (ctx.outputLatency || 0)) * 1000);
  $("latency").textContent = `latency: ${lips.lookaheadMs} ms lookahead + audio input (${io} ms) + compute`;
  status(`microphone at ${ctx.sampleRate} Hz, analysed in an AudioWorklet`);
}

function stopAll() {
  playGen++;
  if (mic) {
    mic.stream.getTracks().forEach((t) => t.stop());
    mic.src.disconnect();
    mic.lips.disconnect();
    mic = null;
    $("mic").textContent = "Microphone";
  }
  if (playback) {
    try {
      playback.source.stop();
    } catch {
      /* already stopped */
    }
    playback = null;
  }
  state.mode = "idle";
  applyWeights(new Float32Array(state.shapes.length));
}

// Seconds into the file of the sound leaving the speakers now.
function heardTime() {
  return audioCtx.currentTime - (audioCtx.outputLatency || 0) - playback.t0;
}

// The weights for the audio being heard now, interpolated between frames.
function filePlaybackWeights() {
  const t = heardTime(), K = state.shapes.length;
  if (t < 0 || t > playback.duration) return new Float32Array(K);
  const f = t * playback.fps, i = Math.floor(f);
  let a = playback.timeline[i], b = playback.timeline[i + 1] || a;
  if (!a) {
    for (let j = Math.min(i, playback.timeline.length - 1); j >= 0 && !a; j--) a = playback.timeline[j];
    if (!a) return new Float32Array(K);
    b = a;
  }
  const u = f - i, out = new Float32Array(K);
  for (let k = 0; k < K; k++) out[k] = a[k] * (1 - u) + b[k] * u;
  return out;
}

// What the mesh itself shows for each shape (null where the avatar lacks it).
function meshWeights() {
  const out = [];
  for (const name of state.shapes) {
    let v = null;
    avatar.traverse((o) => {
      if (v === null && o.morphTargetDictionary && o.morphTargetDictionary[name] !== undefined)
        v = o.morphTargetInfluences[o.morphTargetDictionary[name]];
    });
    out.push(v);
  }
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
window.addEventListener("dragenter", (e) => {
  e.preventDefault();
  dragDepth++;
  document.body.classList.add("dragging");
});
window.addEventListener("dragleave", () => {
  if (--dragDepth <= 0) document.body.classList.remove("dragging");
});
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

window.avalipsViewer = {
  state, handleFile, loadAvatar, meshWeights, playFile, stopAll,
  playbackDuration: () => (playback ? playback.duration : 0),
};

async function init() {
  try {
    modelBytes = await loadModelBytes(); // fetched once; every stream parses its own copy
    const probe = await createLipSync({ model: modelBytes });
    state.shapes = probe.shapes;
    state.weights = new Float32Array(state.shapes.length);
    await loadAvatar("./avatar.glb", "default avatar");
    status("ready (no server): drop an audio file, or press Microphone");
  } catch (e) {
    status(`could not start (${e.message}); drop a .glb`);
  }
  window.avalipsViewer.ready = true;
  requestAnimationFrame(tick);
}
init();
