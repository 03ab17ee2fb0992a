// The no-server viewer: the avalips model runs in this page (avalips-web), from the
// microphone through an AudioWorklet or from an audio file computed here and played in
// sync. Served from any static folder (tools/export_web_model.py --site OUT writes one).
import { createStage, renderLoop, showAvatar } from "./stage.js";
import {
  $, Player, audioContext, createBars, decodeFile, openMicrophone, playInSync, status, wireControls,
} from "./ui.js";
import { bindMorphTargets, createLipSync, createLipSyncNode, loadModelBytes } from "avalips-web";

const START_DELAY_S = 0.1; // file playback starts this long after its frames are computed
const CHUNK_S = 0.2; // file audio is analysed in pieces of this length
const SLICE_MS = 100; // analysis runs this long between paints

const stage = createStage($("stage"));
const bars = createBars($("bars"));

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
  const { root, morphed } = await showAvatar(stage, source, avatar);
  avatar = root;
  binding = bindMorphTargets(avatar, state.shapes);
  state.bound = binding.bound;
  bars.draw(state.shapes, (shape) => state.bound.includes(shape));
  status(`${name}: ${morphed.length} meshes with morph targets`);
}

function applyWeights(w) {
  state.weights = w;
  if (binding) binding.apply(w);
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

const player = new Player(state, bars, applyWeights, meshWeights);

// ------------------------------------------------------------------ sources

let playGen = 0; // a newer file or a stop cancels an analysis in progress

async function playFile(file) {
  stopAll();
  const gen = playGen;
  const ctx = audioContext();
  const { buffer, pcm } = await decodeFile(ctx, file);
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
  player.play(playInSync(ctx, buffer, timeline, lips.fps, START_DELAY_S));
  status(`playing ${file.name} (${buffer.duration.toFixed(1)} s), computed in this page`);
}

async function startMic() {
  stopAll();
  const ctx = audioContext();
  const input = await openMicrophone(ctx);
  const lips = await createLipSyncNode(ctx, {
    model: modelBytes,
    onframe: (f) => {
      if (state.mode !== "mic") return;
      applyWeights(f.weights);
      state.framesReceived++;
    },
  });
  input.src.connect(lips.node);
  const close = () => {
    input.close();
    lips.disconnect();
  };
  player.listen({ close });
  const io = Math.round(((ctx.baseLatency || 0) + (ctx.outputLatency || 0)) * 1000);
  $("latency").textContent = `latency: ${lips.lookaheadMs} ms lookahead + audio input (${io} ms) + compute`;
  status(`microphone at ${ctx.sampleRate} Hz, analysed in an AudioWorklet`);
}

function stopAll() {
  playGen++;
  player.stop();
}

// ------------------------------------------------------------------ UI and loop

const handleFile = wireControls(player, { startMic, stopAll, loadAvatar, playFile });

window.avalipsViewer = {
  state, handleFile, loadAvatar, meshWeights, playFile, stopAll,
  playbackDuration: () => (player.playback ? player.playback.duration : 0),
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
  renderLoop(stage, () => player.paint());
}
init();
