// The network of network.js with its matrix products in WebAssembly SIMD (kernels.wat):
// the same state and numbers (float32 sums instead of float64: ~1e-6 apart), 4-8x faster
// than the plain-JS products. The LSTM cell and the alpha head (a few hundred values) stay
// in JS. Created by createNetwork() where the browser validates the SIMD module.

import { instantiate, kernels } from "./kernels.js";
import { Network } from "./network.js";
import { streamNormOf } from "./streamnorm.js";

const BLOCK = 4; // frames per mm4 pass

/**
 * A WasmNetwork where WebAssembly SIMD runs, else the plain-JS Network. `image`: another
 * WasmNetwork's memoryImage() for the same model (its weights laid out: copied in as it is;
 * the model then needs only the small tensors); `lazy`: copied in by load() calls, a piece
 * at a time (the first frame loads what is left).
 */
export function createNetwork(model, { wasm = true, image = null, lazy = false } = {}) {
  const { channels, lstm_hidden: hidden } = model.config;
  if (wasm && channels % 4 === 0 && hidden % 4 === 0 && kernels()) return new WasmNetwork(model, image, lazy);
  if (image) throw new Error(`model '${model.name}': its weights came laid out for WebAssembly SIMD, which does not run here`);
  return new Network(model);
}

const ceil4 = (n) => (n + 3) & ~3;

export class WasmNetwork {
  constructor(model, image = null, lazy = false) {
    const cfg = model.config, t = model.tensors;
    this.kind = "wasm-simd";
    this.nFeatures = cfg.n_features;
    this.k = cfg.kernel_size;
    this.channels = cfg.channels;
    this.hidden = cfg.lstm_hidden;
    this.nClasses = cfg.n_classes;
    this.delayFrames = cfg.delay_frames || 0;
    this.mean = t.feature_mean;
    this.invStd = t.feature_inv_std;
    this.sn = streamNormOf(cfg); // the per-stream stage, or null
    const k = this.k, C = this.channels, H = this.hidden;
    // memory plan (byte offsets, 16-aligned)
    let top = 16;
    const alloc = (floats) => {
      const at = top;
      top += ceil4(floats + 4) * 4; // + one zero vector: rows read up to their padded length
      return at;
    };
    this.layers = [];
    for (let l = 0; l < cfg.conv_layers; l++) {
      const nIn = l === 0 ? cfg.n_features : C;
      const len = k * nIn, stride = ceil4(len);
      this.layers.push({ nIn, len, stride, w: alloc(C * stride), b: alloc(C), x: alloc((k - 1 + BLOCK) * nIn) });
    }
    this.yLast = alloc(BLOCK * C);
    // the LSTM's input and recurrent products apart: offline, the input side of four frames
    // is one mm4 pass (each weight read once for four frames), only W_hh h loops per frame
    this.wIh = alloc(4 * H * C);
    this.wHh = alloc(4 * H * H);
    this.bLstm = alloc(4 * H);
    this.gx = alloc(BLOCK * 4 * H); // b + W_ih y of each frame of a block
    this.h = alloc(H);
    this.gatesAt = alloc(4 * H);
    this.top = top;
    const instance = instantiate();
    const mem = instance.exports.memory;
    const pages = Math.ceil(top / 65536);
    if (pages > mem.buffer.byteLength / 65536) mem.grow(pages - mem.buffer.byteLength / 65536);
    this.mv = instance.exports.mv;
    this.mm4 = instance.exports.mm4;
    this.f32 = new Float32Array(mem.buffer);
    const f = this.f32;
    this.pending = null;
    if (image) {
      if (image.length !== top / 4) throw new Error(`model '${model.name}': its laid-out weights do not fit this network`);
      this.pending = image;
      this.loaded = 0;
      if (!lazy) this.load();
    } else this._layout(t);
    this.wAlpha = t["alpha.w"];
    this.bAlpha = t["alpha.b"];
    this.gates = f.subarray(this.gatesAt / 4, this.gatesAt / 4 + 4 * H);
    this.logits = new Float64Array(this.nClasses);
    this.c = new Float64Array(H);
    this.reset();
  }

  // the weights into their places
  _layout(t) {
    const f = this.f32, C = this.channels, H = this.hidden;
    const putRows = (at, src, rows, len, stride) => {
      for (let r = 0; r < rows; r++) f.set(src.subarray(r * len, (r + 1) * len), at / 4 + r * stride);
    };
    this.layers.forEach((L, l) => {
      putRows(L.w, t[`conv.${l}.w`], C, L.len, L.stride);
      f.set(t[`conv.${l}.b`], L.b / 4);
    });
    const wl = t["lstm.w"]; // [4H, C + H]: rows [W_ih | W_hh]
    for (let r = 0; r < 4 * H; r++) {
      f.set(wl.subarray(r * (C + H), r * (C + H) + C), this.wIh / 4 + r * C);
      f.set(wl.subarray(r * (C + H) + C, (r + 1) * (C + H)), this.wHh / 4 + r * H);
    }
    f.set(t["lstm.b"], this.bLstm / 4);
  }

  /** A copy of the memory, the weights in place and the state zero: `image` for another
   * WasmNetwork of the same model. */
  memoryImage() {
    const image = this.f32.slice(0, this.top / 4);
    this._zeroState(image);
    return image;
  }

  /** Copy up to `floats` more of the handed-over image in; true once all of it is in. */
  load(floats = Infinity) {
    const image = this.pending;
    if (!image) return true;
    const end = Math.min(image.length, this.loaded + floats);
    this.f32.set(image.subarray(this.loaded, end), this.loaded);
    this.loaded = end;
    if (end === image.length) this.pending = null;
    return this.pending === null;
  }

  _zeroState(f) {
    for (const L of this.layers) f.fill(0, L.x / 4, L.x / 4 + (this.k - 1 + BLOCK) * L.nIn + 4);
    f.fill(0, this.h / 4, this.h / 4 + this.hidden);
  }

  reset() {
    this._zeroState(this.f32); // (the image's state is zero too: a load after this keeps it)
    this.c.fill(0);
    this.sn?.reset();
  }

  /** As Network.step (`lead`: a lead-in frame, past the stream stage). */
  step(raw, rawOffset, out, outOffset = 0, lead = false) {
    if (this.pending) this.load();
    this._frames(raw, rawOffset, 1, out, outOffset, lead);
  }

  run(raw, n, out) {
    if (this.pending) this.load();
    for (let t0 = 0; t0 < n; t0 += BLOCK) {
      const m = Math.min(BLOCK, n - t0);
      this._frames(raw, t0 * this.nFeatures, m, out, t0 * this.nClasses);
    }
  }

  // m <= BLOCK consecutive frames through the convolutions, then the LSTM frame by frame
  _frames(raw, rawOffset, m, out, outOffset, lead = false) {
    const f = this.f32, k = this.k, C = this.channels, F = this.nFeatures;
    const x0 = this.layers[0].x / 4 + (k - 1) * F;
    for (let t = 0; t < m; t++) {
      for (let i = 0; i < F; i++)
        f[x0 + t * F + i] = (raw[rawOffset + t * F + i] - this.mean[i]) * this.invStd[i];
      if (this.sn && !lead) this.sn.frame(f, x0 + t * F);
    }
    const L = this.layers;
    for (let l = 0; l < L.length; l++) {
      const { nIn, stride, w, b, x } = L[l];
      const dst = l + 1 < L.length ? L[l + 1].x + (k - 1) * C * 4 : this.yLast;
      if (m === BLOCK) this.mm4(w, stride, x, nIn, stride, b, dst, C, C, 1);
      else for (let t = 0; t < m; t++) this.mv(w, stride, x + t * nIn * 4, stride, b, dst + t * C * 4, C, 1);
      // keep the last k-1 inputs at the front for the next frames
      f.copyWithin(x / 4, x / 4 + m * nIn, x / 4 + (k - 1 + m) * nIn);
    }
    const H = this.hidden, h = this.h / 4, g = this.gates, c = this.c;
    if (m === BLOCK) this.mm4(this.wIh, C, this.yLast, C, C, this.bLstm, this.gx, 4 * H, 4 * H, 0);
    else
      for (let t = 0; t < m; t++)
        this.mv(this.wIh, C, this.yLast + t * C * 4, C, this.bLstm, this.gx + t * 16 * H, 4 * H, 0);
    for (let t = 0; t < m; t++) {
      // gates = (b + W_ih y_t) + W_hh h
      this.mv(this.wHh, H, this.h, H, this.gx + t * 16 * H, this.gatesAt, 4 * H, 0);
      // torch's gate order: i, f, g, o
      for (let j = 0; j < H; j++) {
        const ig = 1 / (1 + Math.exp(-g[j])), fg = 1 / (1 + Math.exp(-g[H + j]));
        const gg = Math.tanh(g[2 * H + j]), og = 1 / (1 + Math.exp(-g[3 * H + j]));
        const cj = Math.fround(fg * c[j] + ig * gg);
        c[j] = cj;
        f[h + j] = og * Math.tanh(cj);
      }
      this._head(out, outOffset + t * this.nClasses);
    }
  }

  _head(out, outOffset) {
    const H = this.hidden, h = this.h / 4, f = this.f32, w = this.wAlpha;
    const z = this.logits;
    let max = -Infinity;
    for (let j = 0; j < this.nClasses; j++) {
      let s = this.bAlpha[j];
      for (let i = 0; i < H; i++) s += w[j * H + i] * f[h + i];
      z[j] = s;
      if (s > max) max = s;
    }
    let s = 0;
    for (let j = 0; j < this.nClasses; j++) s += z[j] = Math.exp(z[j] - max);
    for (let j = 0; j < this.nClasses; j++) out[outOffset + j] = z[j] / s;
  }
}
