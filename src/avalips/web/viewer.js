// The avalips viewer: an avatar glTF whose viseme morph targets follow the server's frames,
// from the microphone (live) or from an audio file (played in sync with the weights).
import { createStage, renderLoop, showAvatar } from "./stage.js";
import {
  $, Player, audioContext, createBars, decodeFile, openMicrophone, playInSync, status, wireControls,
} from "./ui.js";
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

const stage = createStage($("stage"));
const bars = createBars($("bars"));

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
  const { root, morphed } = await showAvatar(stage, source, state.avatar);
  state.avatar = root;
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
  bars.draw(state.shapes, (name) => state.bindings.get(name).length > 0);
}

function applyWeights(weights) {
  state.weights = weights;
  state.shapes.forEach((name, k) => {
    for (const [mesh, i] of state.bindings.get(name) || []) mesh.morphTargetInfluences[i] = weights[k];
  });
}

// What the mesh itself shows for each server shape (the first mesh that carries it).
function meshWeights() {
  return state.shapes.map((name) => {
    const hit = (state.bindings.get(name) || [])[0];
    return hit ? hit[0].morphTargetInfluences[hit[1]] : null;
  });
}

const player = new Player(state, bars, applyWeights, meshWeights);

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

async function playFile(file) {
  stopAll();
  const ctx = audioContext();
  const { buffer, pcm } = await decodeFile(ctx, file);
  const c = await session(buffer.sampleRate);
  const timeline = [];
  c.onframe = (f) => {
    timeline[f.index] = f.weights;
    noteFrame(f);
  };
  const done = streamFast(c, pcm, buffer.sampleRate);
  const playback = playInSync(ctx, buffer, timeline, c.fps, START_DELAY_S);
  player.play(playback);
  status(`playing ${file.name} (${buffer.duration.toFixed(1)} s)`);
  await done;
  c.close(); // every frame is in; the session's job is done
  return playback.ended;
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

async function startMic() {
  stopAll();
  const ctx = audioContext();
  const input = await openMicrophone(ctx);
  await ctx.audioWorklet.addModule("./capture-worklet.js");
  const c = await session(ctx.sampleRate);
  c.onframe = (f) => {
    applyWeights(f.weights);
    noteFrame(f);
  };
  const node = new AudioWorkletNode(ctx, "avalips-capture");
  const mute = ctx.createGain();
  mute.gain.value = 0; // keeps the worklet pulled by the graph without echoing the voice
  node.port.onmessage = (ev) => c.ws.readyState === 1 && c.send(ev.data);
  input.src.connect(node).connect(mute).connect(ctx.destination);
  const close = () => {
    input.close();
    node.disconnect();
    c.end().finally(() => c.close());
  };
  player.listen({ close });
  status(`microphone at ${ctx.sampleRate} Hz`);
}

function stopAll() {
  if (client) client.onframe = null; // frames still in flight must not move the face
  player.stop();
}

// ------------------------------------------------------------------ UI and loop

const handleFile = wireControls(player, { startMic, stopAll, loadAvatar, playFile });

function paint() {
  player.paint();
  const { playback } = player;
  if (state.mode === "file" && playback) {
    const ahead = playback.timeline.length / playback.fps - playback.heard();
    $("latency").textContent = `latency: file streamed ${Math.max(0, ahead).toFixed(1)} s ahead of playback`;
  } else if (state.latency.length) {
    const sorted = [...state.latency].sort((a, b) => a - b);
    const median = sorted[Math.floor(sorted.length / 2)];
    const lookahead = client ? client.lookaheadMs : 130;
    $("latency").textContent =
      `latency: ${Math.round(lookahead + median)} ms (${lookahead} lookahead + ${Math.round(median)} processing)`;
  }
}

// A handle for tests and the console.
window.avalipsViewer = {
  state, handleFile, loadAvatar, meshWeights, playFile, stopAll,
  playbackDuration: () => (player.playback ? player.playback.duration : 0),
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
  renderLoop(stage, paint);
}
init();
