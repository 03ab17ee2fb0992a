// The AudioWorklet side of createLipSyncNode: every render quantum (128 frames) goes
// through the lip-sync stream on the audio thread; finished frames go to the main thread.
//
// Nothing is computed here at the start: createLipSyncNode sends the stream built on the
// main thread (a "build" message: the kernels compiled, the FFT tables, the resampler's
// filter, the network's memory laid out, its big arrays transferred, not copied), and the
// network's 4.7 MB are copied into WebAssembly memory a piece per render quantum until the
// first frame needs them. Building it all here took ~25 ms of the audio thread: underruns.
import { useKernels } from "./lib/kernels.js";
import { LipSync } from "./lib/lipsync.js";
import { parseModel } from "./lib/model.js";

const now = globalThis.performance ? () => performance.now() : () => Date.now();
const LOAD_FLOATS = 1 << 16; // the network's image copied per render quantum: 256 KB

class AvalipsLipSync extends AudioWorkletProcessor {
  constructor(options) {
    super();
    this.lips = null;
    this.loading = false;
    this.mono = new Float32Array(128);
    // per process() call with input (its push and its piece of the network's copy): count,
    // longest, total, over the quantum's duration, and how many took 0, 1, ... 9, >= 10 ms (Date.now steps where the scope has no performance.now); the
    // build's time and the first 64 calls' (the cold start)
    this.stats = {
      quanta: 0, maxMs: 0, totalMs: 0, over: 0, hist: new Array(11).fill(0), buildMs: 0, firstMs: [],
    };
    this.budgetMs = (128 / sampleRate) * 1000;
    this.port.onmessage = (ev) => this.message(ev.data);
    // a model in the options (parsed, or the file's bytes): built here, at once
    const po = options.processorOptions || {};
    if (po.model) this.build(po);
  }

  build({ model, options, prepared = null, kernels }) {
    const t0 = now();
    if (kernels !== undefined) useKernels(kernels);
    const parsed = model && model.tensors ? model : parseModel(model, "model");
    const lazy = !!(prepared && prepared.net);
    this.lips = new LipSync(parsed, { ...options, sampleRate, prepared: prepared && { ...prepared, lazy } });
    this.lips.prepare(sampleRate); // the resampler now, not in the first process() call
    this.loading = lazy;
    this.stats.buildMs = now() - t0;
  }

  message(m) {
    try {
      if (m.type === "build") {
        this.build(m);
        this.port.postMessage({ type: "built", reply: "build" });
      } else if (m.type === "flush") this.send(this.lips.flush(), "flush");
      else if (m.type === "reset") this.lips.reset();
      else if (m.type === "stats") this.port.postMessage({
          type: "stats", reply: "stats", stats: this.stats, budgetMs: this.budgetMs,
          backend: this.lips && this.lips.backend, timer: globalThis.performance ? "performance.now" : "Date.now",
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
    // (no input can come before the build: createLipSyncNode returns the node after it)
    if (!this.lips) return true;
    const t0 = now();
    if (this.loading) this.loading = !this.lips.load(LOAD_FLOATS);
    const input = inputs[0];
    let frames = [];
    if (input && input.length && !this.lips.flushed) {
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
      try {
        frames = this.lips.push(mono, sampleRate);
      } catch (e) {
        this.port.postMessage({ type: "error", message: e.message });
        return true;
      }
    } else return true; // (a call without input that copied the network in is not counted)
    const ms = now() - t0;
    const s = this.stats;
    s.quanta++;
    s.totalMs += ms;
    if (ms > s.maxMs) s.maxMs = ms;
    if (ms > this.budgetMs) s.over++;
    s.hist[Math.min(10, Math.floor(ms))]++;
    if (s.firstMs.length < 64) s.firstMs.push(ms);
    this.send(frames);
    return true;
  }
}

registerProcessor("avalips-lipsync", AvalipsLipSync);
