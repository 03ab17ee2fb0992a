// One stream: (low-delay resampling to 25 kHz) → features → network → post-processing →
// weights, the path of avalips.inference.Streamer, in the same order with the same state,
// so pushing audio in any chunking gives avalips.animate's frames.

import { FeatureExtractor, FeatureStream } from "./features.js";
import { PostProcess, SILENCE_GATE_DB } from "./post.js";
import { StreamResampler } from "./resample.js";
import { createNetwork } from "./wasm.js";

const RUN_FRAMES = 4; // frames at once: from here the blocked run() beats step()

export class LipSync {
  /**
   * @param model a parsed model (parseModel)
   * @param options {visemeSet, sampleRate, silenceGateDb, smoothingMs, gains, silenceTarget,
   *   wasm, prepared (another thread's handover(): its tables, filter and laid-out weights;
   *   with lazy: true the weights are copied in by load() calls)}
   */
  constructor(model, options = {}) {
    const {
      visemeSet = null,
      sampleRate = null,
      silenceGateDb = SILENCE_GATE_DB,
      smoothingMs = 0,
      gains = null,
      silenceTarget = true,
      wasm = true,
      prepared = null,
    } = options;
    if (visemeSet && visemeSet !== model.visemeSet)
      throw new Error(
        `viseme set '${visemeSet}': model '${model.name}' predicts the classes of '${model.visemeSet}'`,
      );
    this.model = model;
    this.classes = model.classes;
    this.visemeSet = model.visemeSet;
    this.lookaheadMs = model.lookaheadMs;
    this.fps = model.features.sample_rate / model.features.hop;
    this.rate = model.features.sample_rate;
    this.hop = model.features.hop;
    this.lookahead = model.features.window - model.features.history;
    this.first = silenceTarget ? 0 : 1; // viseme_sil receives alpha_0 when kept
    this.shapes = this.classes.slice(this.first).map((c) => `viseme_${c}`);
    this.fx = new FeatureExtractor(model.features, { wasm, tables: prepared && prepared.fx });
    this.features = new FeatureStream(this.fx);
    this.net = createNetwork(model, { wasm, image: prepared && prepared.net, lazy: !!(prepared && prepared.lazy) });
    this.fir = prepared && prepared.fir; // the resampler's filter, when computed elsewhere
    this.useWasm = wasm;
    this.post = new PostProcess({ silenceGateDb, smoothingMs, gains: this._gains(gains) });
    this.sampleRate = sampleRate;
    this.reset();
  }

  _gains(gains) {
    if (!gains) return null;
    const out = new Float32Array(this.classes.length).fill(1);
    for (const [name, g] of Object.entries(gains)) {
      const cls = this.classes.indexOf(name.replace(/^viseme_/, ""));
      if (cls < 0) throw new Error(`gain for '${name}': no such shape`);
      if (!(Number.isFinite(g) && g >= 0)) throw new Error(`gain for '${name}' ${g}: must be a finite number >= 0`);
      out[cls] = g;
    }
    return out;
  }

  /** Make the resampler for input at sampleRate now (else the first push makes it). */
  prepare(sampleRate) {
    if (!this.resampler && !(this.spare && this.spare.srIn === sampleRate))
      this.spare = this._resampler(sampleRate);
  }

  _resampler(sampleRate) {
    return new StreamResampler(sampleRate, this.rate, { wasm: this.useWasm, fir: this.fir });
  }

  /**
   * What building this stream for input at `sampleRate` computes, computed here, for another
   * thread (an AudioWorklet) to build it with copies only: {model, prepared} for
   * `new LipSync(model, {...options, prepared})`. Where the network runs in WebAssembly its
   * weights travel laid out in its memory's image, and the model without those matrices.
   */
  handover(sampleRate) {
    const fir = new StreamResampler(sampleRate, this.rate, { wasm: false }).fir;
    const net = this.net.kind === "wasm-simd" ? this.net.memoryImage() : null;
    let model = this.model;
    if (net) {
      const tensors = {};
      for (const [name, t] of Object.entries(model.tensors))
        if (!/^(conv|lstm)\./.test(name)) tensors[name] = t;
      model = { ...model, tensors };
    }
    return { model, prepared: { fx: this.fx.tables(), fir, net } };
  }

  /** Forget everything: the next push starts a new stream at frame 0. */
  reset() {
    // a resampler is kept for the next stream at the same rate (reset, not rebuilt)
    if (this.resampler) this.spare = this.resampler;
    this.resampler = null;
    this.features.reset();
    this.net.reset();
    this.post.reset();
    const C = this.classes.length, d = this.net.delayFrames;
    // a delayed model's first d frames: d steps of the features' mean (zero once normalised)
    this.lead = new Float32Array(d * C);
    for (let i = 0; i < d; i++) this.net.step(this.model.tensors.feature_mean, 0, this.lead, i * C, true);
    this.leadSent = 0;
    this.featureFrames = 0;
    this.frames = 0;
    this.samplesIn = 0;
    this.samplesOut = 0;
    this.flushed = false;
  }

  /** Copy up to `floats` more of a lazily handed-over network in (prepared.lazy); true once
   * it is all in (the first frame copies what is left). */
  load(floats) {
    return this.net.load ? this.net.load(floats) : true;
  }

  /** "wasm-simd" or "js": which network runs the matrix products. */
  get backend() {
    return this.net.kind;
  }

  get framesEmitted() {
    return this.frames;
  }

  /** Add mono float32 PCM at sampleRate (Hz); the frames now complete, oldest first. */
  push(pcm, sampleRate = this.sampleRate ?? this.rate) {
    if (this.flushed) throw new Error("push after flush(): call reset() to start a new stream");
    if (!(pcm instanceof Float32Array)) throw new Error("audio chunk: expected a Float32Array");
    for (let i = 0; i < pcm.length; i++)
      if (!Number.isFinite(pcm[i])) throw new Error("audio chunk: contains NaN or infinite samples");
    if (!this.resampler) {
      this.sampleRate = sampleRate;
      const spare = this.spare;
      if (spare && spare.srIn === sampleRate) spare.reset();
      this.resampler = spare && spare.srIn === sampleRate ? spare : this._resampler(sampleRate);
    } else if (sampleRate !== this.resampler.srIn) {
      throw new Error(`sample rate ${sampleRate}: this stream started at ${this.resampler.srIn} Hz (reset() first)`);
    }
    const y = this.resampler.pushView(pcm); // copied into the feature stream's buffer
    this.samplesIn += pcm.length;
    this.samplesOut += y.length;
    const { features, rms, k } = this.features.push(y);
    return this._run(features, rms, k, false);
  }

  /** End of stream: the remaining frames (the last windows padded with silence). */
  flush() {
    if (this.flushed) return [];
    const parts = [];
    if (this.resampler) {
      const tail = this.resampler.flush();
      this.samplesOut += tail.length;
      parts.push(this.features.push(tail));
    }
    parts.push(this.features.flush());
    this.flushed = true;
    const dim = this.fx.dim;
    const k = parts.reduce((a, p) => a + p.k, 0);
    const features = new Float32Array(k * dim), rms = new Float32Array(k);
    let at = 0;
    for (const p of parts) {
      features.set(p.features, at * dim);
      rms.set(p.rms, at);
      at += p.k;
    }
    return this._run(features, rms, k, true);
  }

  _leadReady(last) {
    const d = this.net.delayFrames;
    if (this.leadSent === d) return 0;
    if (last) return d - this.leadSent;
    const due = Math.floor((this.samplesOut - this.lookahead + d * this.hop) / this.hop) + 1;
    return Math.min(Math.max(due, this.leadSent), d) - this.leadSent;
  }

  _run(features, rms, k, last) {
    if (k === 0 && !this._leadReady(last)) return [];
    const C = this.classes.length;
    let alpha = new Float32Array(k * C);
    if (k >= RUN_FRAMES) this.net.run(features, k, alpha);
    else for (let i = 0; i < k; i++) this.net.step(features, i * this.fx.dim, alpha, i * C);
    // a delayed model's lead-in goes first (its silence gate reads RMS 0)
    const d = this.net.delayFrames;
    const nLead = k === 0 ? this._leadReady(last) : d - this.leadSent;
    if (nLead) {
      const a = new Float32Array((nLead + k) * C);
      a.set(this.lead.subarray(this.leadSent * C, (this.leadSent + nLead) * C));
      a.set(alpha, nLead * C);
      const r = new Float32Array(nLead + k);
      r.set(rms, nLead);
      alpha = a;
      rms = r;
      this.leadSent += nLead;
    }
    let n = nLead + k;
    this.featureFrames += k;
    if (last) n = Math.min(n, Math.max(0, this.featureFrames - this.frames)); // one per feature frame
    const frames = [];
    for (let i = 0; i < n; i++) {
      const a = this.post.apply(alpha.subarray(i * C, (i + 1) * C), rms[i]);
      const index = this.frames++;
      frames.push({ index, time: index / this.fps, weights: a.slice(this.first) });
    }
    return frames;
  }
}
