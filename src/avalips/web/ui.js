// What the two viewer pages share besides the 3-D stage (stage.js): the page's controls
// (Microphone button, file inputs, drag and drop), the panel's bars, the audio in (a file
// decoded to mono, the microphone) and a file played in sync with its frames. viewer.js
// gets its frames from the server, standalone.js computes them in the page.

export const $ = (id) => document.getElementById(id);
export const status = (text) => ($("status").textContent = text);

// The Microphone button starts the microphone or, while `player` listens to it, stops all
// (a failure is one status line); the file inputs and a file dropped anywhere go to the
// returned handler: a .glb to `loadAvatar(bytes, name)`, anything else to `playFile(file)`.
export function wireControls(player, { startMic, stopAll, loadAvatar, playFile }) {
  async function handleFile(file) {
    try {
      if (/\.glb$/i.test(file.name)) await loadAvatar(await file.arrayBuffer(), file.name);
      else await playFile(file);
    } catch (e) {
      status(`${file.name}: ${e.message}`);
      throw e;
    }
  }
  $("mic").onclick = () => (player.mic ? stopAll() : startMic().catch((e) => status(`microphone: ${e.message}`)));
  $("audio-file").onchange = (e) => e.target.files[0] && handleFile(e.target.files[0]);
  $("glb-file").onchange = (e) => e.target.files[0] && handleFile(e.target.files[0]);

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
  return handleFile;
}

// ------------------------------------------------------------------ what moves the face

// A file playing in sync (`play(playInSync(...))`) or the microphone (`listen(handle)`, the
// handle's `close()` ends it), one at a time: `state.mode` says which (idle | file | mic).
// `apply(weights)` puts weights on the avatar, `meshWeights()` reads back what it shows;
// `paint()` moves the face to the sound heard now (recorded in `state.history`) and shows
// the weights on the bars.
export class Player {
  constructor(state, bars, apply, meshWeights) {
    Object.assign(this, { state, bars, apply, meshWeights, playback: null, mic: null });
  }

  play(playback) {
    this.playback = playback;
    this.state.mode = "file";
    this.state.history = [];
  }

  listen(mic) {
    this.mic = mic;
    this.state.mode = "mic";
    $("mic").textContent = "Stop microphone";
  }

  // Both stopped, the face neutral.
  stop() {
    if (this.mic) {
      this.mic.close();
      this.mic = null;
      $("mic").textContent = "Microphone";
    }
    if (this.playback) {
      this.playback.stop();
      this.playback = null;
    }
    this.state.mode = "idle";
    this.apply(new Float32Array(this.state.shapes.length));
  }

  paint() {
    const { state, playback } = this;
    if (state.mode === "file" && playback) {
      this.apply(playback.weights(state.shapes.length));
      state.history.push({ heard: playback.heard(), weights: this.meshWeights() });
    }
    this.bars.show(state.weights);
  }
}

// ------------------------------------------------------------------ panel

// A bar per shape in `element`: `draw` when the shapes or the avatar change (a shape the
// avatar lacks, `carried(name)` false, is dimmed), `show` the weights at each paint.
export function createBars(element) {
  let fills = [];
  return {
    draw(shapes, carried) {
      element.textContent = "";
      fills = shapes.map((name) => {
        const row = document.createElement("div");
        const on = carried(name);
        row.className = "bar" + (on ? "" : " missing");
        row.title = on ? name : `${name}: not on this avatar`;
        row.innerHTML = `<span></span><div class="track"><div class="fill"></div></div><span>0.00</span>`;
        row.firstChild.textContent = name.replace(/^viseme_/, "");
        element.appendChild(row);
        return [row.querySelector(".fill"), row.lastChild];
      });
    },
    show(weights) {
      fills.forEach(([fill, num], k) => {
        const w = weights[k] || 0;
        fill.style.width = `${Math.round(w * 100)}%`;
        num.textContent = w.toFixed(2);
      });
    },
  };
}

// ------------------------------------------------------------------ audio

let audioCtx = null;
// The page's one AudioContext, made (and resumed) on the first user action that needs it.
export function audioContext() {
  if (!audioCtx) audioCtx = new AudioContext();
  if (audioCtx.state === "suspended") audioCtx.resume();
  return audioCtx;
}

// An audio (or video) file decoded at the context's rate: the buffer to play and its mono
// samples to analyse.
export async function decodeFile(ctx, file) {
  status(`decoding ${file.name}…`);
  const buffer = await ctx.decodeAudioData(await file.arrayBuffer());
  const pcm = new Float32Array(buffer.length);
  for (let ch = 0; ch < buffer.numberOfChannels; ch++) {
    const data = buffer.getChannelData(ch);
    for (let i = 0; i < pcm.length; i++) pcm[i] += data[i] / buffer.numberOfChannels;
  }
  return { buffer, pcm };
}

// The microphone as a source node in `ctx`; `close()` stops it.
export async function openMicrophone(ctx) {
  const stream = await navigator.mediaDevices.getUserMedia({
    audio: { echoCancellation: true, noiseSuppression: false, autoGainControl: true },
  });
  const src = ctx.createMediaStreamSource(stream);
  return {
    src,
    close() {
      stream.getTracks().forEach((t) => t.stop());
      src.disconnect();
    },
  };
}

// `buffer` played from `delayS` seconds from now, with the weights for the sound being heard:
// `timeline[i]` is frame i at `fps` frames a second, there beforehand or filled in as the
// frames arrive. `ended` resolves when the sound has played out; `stop()` cuts it short.
export function playInSync(ctx, buffer, timeline, fps, delayS) {
  const source = ctx.createBufferSource();
  source.buffer = buffer;
  source.connect(ctx.destination);
  const t0 = ctx.currentTime + delayS;
  source.start(t0);
  const ended = new Promise((resolve) => source.addEventListener("ended", () => resolve(), { once: true }));
  // Seconds into the file of the sound leaving the speakers now.
  const heard = () => ctx.currentTime - (ctx.outputLatency || 0) - t0;
  return {
    duration: buffer.duration, timeline, fps, ended, heard,
    stop() {
      try {
        source.stop();
      } catch {
        /* already stopped */
      }
    },
    // The K weights for the moment heard now, interpolated between frames; zero outside
    // the file, the newest frame held where the one due has not arrived yet.
    weights(K) {
      const t = heard();
      if (t < 0 || t > buffer.duration) return new Float32Array(K);
      const f = t * fps, i = Math.floor(f);
      let a = timeline[i], b = timeline[i + 1] || a;
      if (!a) {
        for (let j = Math.min(i, timeline.length - 1); j >= 0 && !a; j--) a = timeline[j];
        if (!a) return new Float32Array(K);
        b = a;
      }
      const u = f - i, out = new Float32Array(K);
      for (let k = 0; k < K; k++) out[k] = a[k] * (1 - u) + b[k] * u;
      return out;
    },
  };
}
