// DESIGN step 7 in plain JS: causal 1-D convolutions (batch norm folded in by the
// converter) with ReLU, one LSTM, the alpha head's softmax. The state is the engine's
// (avalips.engine): each layer's last k-1 inputs, oldest first, then h and c. One frame
// at a time (step) for live audio; run() over many frames convolves four frames per pass
// over the weights (each weight read once for four products), then runs the recurrence.

import { streamNormOf } from "./streamnorm.js";

const BLOCK = 4;

export class Network {
  constructor(model) {
    const cfg = model.config, t = model.tensors;
    this.kind = "js";
    this.nFeatures = cfg.n_features;
    this.k = cfg.kernel_size;
    this.channels = cfg.channels;
    this.hidden = cfg.lstm_hidden;
    this.nClasses = cfg.n_classes;
    this.delayFrames = cfg.delay_frames || 0;
    this.mean = t.feature_mean;
    this.invStd = t.feature_inv_std;
    this.sn = streamNormOf(cfg); // the per-stream stage, or null
    this.conv = [];
    for (let l = 0; l < cfg.conv_layers; l++) {
      const nIn = l === 0 ? cfg.n_features : cfg.channels;
      this.conv.push({ nIn, w: t[`conv.${l}.w`], b: t[`conv.${l}.b`] });
    }
    this.wLstm = t["lstm.w"];
    this.bLstm = t["lstm.b"];
    this.wAlpha = t["alpha.w"];
    this.bAlpha = t["alpha.b"];
    this.gates = new Float64Array(4 * this.hidden);
    this.logits = new Float64Array(this.nClasses);
    this.reset();
  }

  /** Zeros: the state before the first frame. */
  reset() {
    // window[l]: the layer's last k inputs, oldest first (the newest slot is filled per step)
    this.windows = this.conv.map(({ nIn }) => new Float32Array(this.k * nIn));
    this.xh = new Float32Array(this.channels + this.hidden); // [conv output, h]
    this.c = new Float64Array(this.hidden);
    // out of the convolutions for a block of frames (run)
    this.blockBufs = null;
    this.sn?.reset();
  }

  /** One frame: raw features (65, unnormalised) → alpha (nClasses) written into out.
   * `lead`: a delayed model's lead-in frame, zero inputs past every normalisation (raw is
   * the features' mean; the stream stage neither sees it nor changes it). */
  step(raw, rawOffset, out, outOffset = 0, lead = false) {
    const F = this.nFeatures, k = this.k;
    let win = this.windows[0];
    let top = (k - 1) * F;
    win.copyWithin(0, F);
    for (let i = 0; i < F; i++) win[top + i] = (raw[rawOffset + i] - this.mean[i]) * this.invStd[i];
    if (this.sn && !lead) this.sn.frame(win, top);
    for (let l = 0; l < this.conv.length; l++) {
      const { w, b } = this.conv[l];
      const n = win.length;
      const last = l === this.conv.length - 1;
      let dst, dOff;
      if (last) {
        dst = this.xh;
        dOff = 0;
      } else {
        dst = this.windows[l + 1];
        const nIn = this.conv[l + 1].nIn;
        dst.copyWithin(0, nIn);
        dOff = (k - 1) * nIn;
      }
      for (let c = 0, row = 0; c < this.channels; c++, row += n) {
        const z = b[c] + dot(w, row, win, 0, n);
        dst[dOff + c] = z > 0 ? z : 0;
      }
      win = dst;
    }
    this._lstm();
    this._head(out, outOffset);
  }

  _lstm() {
    const H = this.hidden, xh = this.xh, n = xh.length, w = this.wLstm, b = this.bLstm;
    const g = this.gates;
    for (let j = 0, row = 0; j < 4 * H; j++, row += n) g[j] = b[j] + dot(w, row, xh, 0, n);
    this._cell(g);
  }

  _cell(g) {
    // torch's gate order: i, f, g, o
    const H = this.hidden, c = this.c, xh = this.xh, C = this.channels;
    for (let j = 0; j < H; j++) {
      const ig = sigmoid(g[j]), fg = sigmoid(g[H + j]), gg = Math.tanh(g[2 * H + j]);
      const og = sigmoid(g[3 * H + j]);
      const cj = Math.fround(fg * c[j] + ig * gg);
      c[j] = cj;
      xh[C + j] = og * Math.tanh(cj);
    }
  }

  _head(out, outOffset) {
    const H = this.hidden, C = this.channels, xh = this.xh, w = this.wAlpha;
    const z = this.logits;
    let max = -Infinity;
    for (let j = 0, row = 0; j < this.nClasses; j++, row += H) {
      z[j] = this.bAlpha[j] + dot(w, row, xh, C, H);
      if (z[j] > max) max = z[j];
    }
    let s = 0;
    for (let j = 0; j < this.nClasses; j++) s += z[j] = Math.exp(z[j] - max);
    for (let j = 0; j < this.nClasses; j++) out[outOffset + j] = z[j] / s;
  }

  /**
   * Many consecutive frames of this stream: raw [n * 65] → alpha [n * nClasses], the same
   * numbers as n calls of step (to float32 rounding), continuing the same state.
   */
  run(raw, n, out) {
    const F = this.nFeatures, k = this.k, C = this.channels;
    for (let t0 = 0; t0 < n; t0 += BLOCK) {
      const m = Math.min(BLOCK, n - t0);
      // the layer's input: its last k-1 inputs then this block's m frames, flattened
      let nIn = F;
      let x = new Float32Array((k - 1 + m) * nIn);
      x.set(this.windows[0].subarray(nIn)); // the window's oldest k-1 frames are the history
      for (let t = 0; t < m; t++) {
        const src = (t0 + t) * F, dst = (k - 1 + t) * F;
        for (let i = 0; i < F; i++) x[dst + i] = (raw[src + i] - this.mean[i]) * this.invStd[i];
        if (this.sn) this.sn.frame(x, dst);
      }
      for (let l = 0; l < this.conv.length; l++) {
        const { w, b } = this.conv[l];
        const len = k * nIn;
        // the window after this block, for the next block or step()
        this.windows[l].set(x.subarray((m - 1) * nIn, (m - 1 + k) * nIn));
        const y = new Float32Array((k - 1 + m) * C);
        if (l + 1 < this.conv.length) y.set(this.windows[l + 1].subarray(C));
        const yOff = (k - 1) * C;
        convBlock(w, b, x, nIn, len, m, y, yOff, C);
        x = l + 1 < this.conv.length ? y : y.subarray(yOff); // the next layer's input
        nIn = C;
      }
      // x: this block's conv outputs [m, C]; the LSTM frame by frame
      for (let t = 0; t < m; t++) {
        this.xh.set(x.subarray(t * C, (t + 1) * C));
        this._lstm();
        this._head(out, (t0 + t) * this.nClasses);
      }
    }
  }
}

// Four frames' windows per pass over each weight row: the weights are the memory traffic.
function convBlock(w, b, x, nIn, len, m, y, yOff, C) {
  for (let c = 0, row = 0; c < C; c++, row += len) {
    let t = 0;
    for (; t + 4 <= m; t += 4) {
      const o0 = t * nIn, o1 = o0 + nIn, o2 = o1 + nIn, o3 = o2 + nIn;
      let s0 = 0, s1 = 0, s2 = 0, s3 = 0;
      for (let i = 0; i < len; i++) {
        const wi = w[row + i];
        s0 += wi * x[o0 + i];
        s1 += wi * x[o1 + i];
        s2 += wi * x[o2 + i];
        s3 += wi * x[o3 + i];
      }
      const bc = b[c];
      let z;
      z = bc + s0; y[yOff + t * C + c] = z > 0 ? z : 0;
      z = bc + s1; y[yOff + (t + 1) * C + c] = z > 0 ? z : 0;
      z = bc + s2; y[yOff + (t + 2) * C + c] = z > 0 ? z : 0;
      z = bc + s3; y[yOff + (t + 3) * C + c] = z > 0 ? z : 0;
    }
    for (; t < m; t++) {
      const z = b[c] + dot(w, row, x, t * nIn, len);
      y[yOff + t * C + c] = z > 0 ? z : 0;
    }
  }
}

function dot(w, wOff, x, xOff, n) {
  let s0 = 0, s1 = 0, s2 = 0, s3 = 0;
  let i = 0;
  for (; i + 4 <= n; i += 4) {
    s0 += w[wOff + i] * x[xOff + i];
    s1 += w[wOff + i + 1] * x[xOff + i + 1];
    s2 += w[wOff + i + 2] * x[xOff + i + 2];
    s3 += w[wOff + i + 3] * x[xOff + i + 3];
  }
  for (; i < n; i++) s0 += w[wOff + i] * x[xOff + i];
  return s0 + s1 + s2 + s3;
}

function sigmoid(z) {
  return 1 / (1 + Math.exp(-z));
}
