// The AudioWorklet side of createLipSyncNode: every render quantum (128 frames) goes
// through the lip-sync stream on the audio thread; finished frames go to the main thread.
import { LipSync } from "./lib/lipsync.js";
import { parseModel } from "./lib/model.js";

const now = globalThis.performance ? () => performance.now() : () => Date.now();

class AvalipsLipSync extends AudioWorkletProcessor {
  constructor(options) {
    super();
    const { model, options: opts } = options.processorOptions;
    // a parsed model (createLipSyncNode), or the file's bytes
    const parsed = model && model.tensors ? model : parseModel(model, "model");
    this.lips = new LipSync(parsed, { ...opts, sampleRate });
    this.lips.prepare(sampleRate); // the resampler now, not in the first process() call
    this.mono = new Float32Array(128);
    // per process() call: count, longest, total, over the quantum's duration, and how many took
    // 0, 1, ... 9, >= 10 ms (Date.now steps where the scope has no performance.now)
    this.stats = { quanta: 0, maxMs: 0, totalMs: 0, over: 0, hist: new Array(11).fill(0) };
    this.budgetMs = (128 / sampleRate) * 1000;
    this.port.onmessage = (ev) => this.message(ev.data);
  }

  message(m) {
    try {
      if (m.type === "flush") this.send(this.lips.flush(), "flush");
      else if (m.type === "reset") this.lips.reset();
      else if (m.type === "stats") this.port.postMessage({
          type: "stats", reply: "stats", stats: this.stats, budgetMs: this.budgetMs,
          backend: this.lips.backend, timer: globalThis.performance ? "performance.now" : "Date.now",
        });
    } catch (e) {
      this.port.postMessage({ type: "error", message: e.message, reply: m.type });
    }
  }

  send(frames, reply) {
    if (!frames.length && !reply) return;
    this.port.postMessage({ type: "frames", frames, reply });
  }

  process(inputs) {
    const input = inputs[0];
    if (!input || input.length === 0 || this.lips.flushed) return true;
    const n = input[0].length;
    if (this.mono.length !== n) this.mono = new Float32Array(n);
    const mono = this.mono;
    if (input.length === 1) mono.set(input[0]);
    else {
      // the mean of the channels, as avalips reads a file
      mono.fill(0);
      for (const ch of input) for (let i = 0; i < n; i++) mono[i] += ch[i];
      for (let i = 0; i < n; i++) mono[i] /= input.length;
    }
    const t0 = now();
    let frames;
    try {
      frames = this.lips.push(mono, sampleRate);
    } catch (e) {
      this.port.postMessage({ type: "error", message: e.message });
      return true;
    }
    const ms = now() - t0;
    const s = this.stats;
    s.quanta++;
    s.totalMs += ms;
    if (ms > s.maxMs) s.maxMs = ms;
    if (ms > this.budgetMs) s.over++;
    s.hist[Math.min(10, Math.floor(ms))]++;
    this.send(frames);
    return true;
  }
}

registerProcessor("avalips-lipsync", AvalipsLipSync);
