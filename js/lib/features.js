// DESIGN step 1 in plain JS: frame t's 250 ms window (samples [t*1000 - 3000, t*1000 + 3250)
// at 25 kHz, zeros outside the signal) → 13 MFCC (c0 = log frame energy), 26 log mel
// filterbank energies, 26 spectral subband centroids, exactly as python_speech_features
// computes mfcc, logfbank and ssc on that one window (rectangular, pre-emphasis 0.97,
// nfft 8192, 26 filters 0-12 500 Hz, lifter 22). Arithmetic in float64, the features
// rounded to float32 as avalips.audio.features rounds them.

import { instantiate } from "./kernels.js";

const EPS = 2.220446049250313e-16; // numpy's float eps: what psf puts in place of zero

/** The analysis constants of a model header's "features" (tools/export_web_model.py). */
export class FeatureExtractor {
  /**
   * `wasm`: the FFT in WebAssembly SIMD where it runs (the same arithmetic, ~1e-16 apart).
   * `tables`: another extractor's tables() for the same header (computed on another thread:
   * this one only copies them).
   */
  constructor(f, { wasm = true, tables = null } = {}) {
    this.rate = f.sample_rate;
    this.hop = f.hop;
    this.window = f.window;
    this.history = f.history;
    this.lookahead = f.window - f.history;
    this.nfft = f.nfft;
    this.nMfcc = f.n_mfcc;
    this.nFilt = f.n_filt;
    this.preemph = f.preemph;
    this.dim = this.nMfcc + 2 * this.nFilt;
    if (tables) {
      this.filters = tables.filters;
      this.binHz = tables.binHz;
      this.dct = tables.dct;
    } else this._tables(f);
    const inst = wasm ? instantiate() : null;
    const fft = tables && tables.fft;
    this.fft = inst ? new WasmRealFFTPower(this.nfft, inst, fft && fft.tw ? fft : null)
      : new RealFFTPower(this.nfft, fft && fft.twr ? fft : null);
    // the FFT's input (zero padding past the window stays zero) and output
    this.frame = this.fft.input || new Float64Array(this.nfft);
    this.power = this.fft.output || new Float64Array(this.nfft / 2 + 1);
    this.mel = new Float64Array(this.nFilt);
  }

  /** The filters, frequency axis, DCT and FFT tables (copies travel to another thread). */
  tables() {
    return { filters: this.filters, binHz: this.binHz, dct: this.dct, fft: this.fft.tables() };
  }

  _tables(f) {
    const nBins = this.nfft / 2 + 1;
    // psf's triangles: filter j rises over bins [e_j, e_j+1) and falls over [e_j+1, e_j+2)
    const e = f.mel_edges;
    this.filters = [];
    for (let j = 0; j < this.nFilt; j++) {
      const lo = e[j], mid = e[j + 1], hi = e[j + 2];
      const w = new Float64Array(hi - lo);
      for (let k = lo; k < mid; k++) w[k - lo] = (k - lo) / (mid - lo);
      for (let k = mid; k < hi; k++) w[k - lo] = (hi - k) / (hi - mid);
      this.filters.push({ lo, w });
    }
    // psf's ssc frequency axis: numpy.linspace(1, rate / 2, nBins)
    this.binHz = new Float64Array(nBins);
    const step = (this.rate / 2 - 1) / (nBins - 1);
    for (let k = 0; k < nBins; k++) this.binHz[k] = k * step + 1;
    this.binHz[nBins - 1] = this.rate / 2;
    // orthonormal DCT-II times the lifter, [nFilt, nMfcc]
    this.dct = new Float64Array(this.nFilt * this.nMfcc);
    const L = f.ceplifter;
    for (let c = 0; c < this.nMfcc; c++) {
      const lift = 1 + (L / 2) * Math.sin((Math.PI * c) / L);
      for (let n = 0; n < this.nFilt; n++) {
        let d = Math.sqrt(2 / this.nFilt) * Math.cos((Math.PI * c * (2 * n + 1)) / (2 * this.nFilt));
        if (c === 0) d /= Math.sqrt(2);
        this.dct[n * this.nMfcc + c] = d * lift;
      }
    }
  }

  /**
   * Features of the window `x[offset, offset + window)` into `out[outOffset, +dim)`
   * (float32); returns the window's RMS (float32, as avalips.audio.frame_rms).
   */
  compute(x, offset, out, outOffset = 0) {
    const W = this.window, e = this.frame, a = this.preemph;
    // the window's energy and its pre-emphasis in one pass
    let prev = x[offset], sq = prev * prev;
    e[0] = prev;
    for (let i = 1; i < W; i++) {
      const v = x[offset + i];
      sq += v * v;
      e[i] = v - a * prev;
      prev = v;
    }
    const P = this.power;
    this.fft.power(e, P); // |X_k|^2 / nfft
    let energy = 0, anyZero = false;
    for (let k = 0; k < P.length; k++) {
      energy += P[k];
      if (P[k] === 0) anyZero = true;
    }
    const nF = this.nFilt, nM = this.nMfcc, mel = this.mel;
    const ssc = outOffset + nM + nF;
    for (let j = 0; j < nF; j++) {
      const { lo, w } = this.filters[j];
      let m = 0, num = 0;
      for (let i = 0; i < w.length; i++) {
        const p = P[lo + i] * w[i];
        m += p;
        num += p * this.binHz[lo + i];
      }
      mel[j] = m;
      out[ssc + j] = num / m;
    }
    if (anyZero) {
      // psf's ssc puts eps in every zero bin (its fbank only in zero filter sums)
      for (let j = 0; j < nF; j++) {
        const { lo, w } = this.filters[j];
        let m = 0, num = 0;
        for (let i = 0; i < w.length; i++) {
          const p = (P[lo + i] === 0 ? EPS : P[lo + i]) * w[i];
          m += p;
          num += p * this.binHz[lo + i];
        }
        out[ssc + j] = num / m;
      }
    }
    for (let j = 0; j < nF; j++) {
      const lm = Math.log(mel[j] === 0 ? EPS : mel[j]);
      mel[j] = lm;
      out[outOffset + nM + j] = lm;
    }
    for (let c = 0; c < nM; c++) {
      let s = 0;
      for (let n = 0; n < nF; n++) s += mel[n] * this.dct[n * nM + c];
      out[outOffset + c] = s;
    }
    out[outOffset] = Math.log(energy === 0 ? EPS : energy);
    return Math.fround(Math.sqrt(sq / W));
  }
}

/**
 * |FFT|^2 / n of a real frame of n samples (n a power of two) by one complex FFT of n / 2
 * points: z[m] = x[2m] + i x[2m+1], then the split into the real spectrum's n / 2 + 1 bins.
 */
export class RealFFTPower {
  /** `tables`: another RealFFTPower's tables() for the same n (only kept, not recomputed). */
  constructor(n, tables = null) {
    const m = n / 2;
    this.n = n;
    this.m = m;
    this.re = new Float64Array(m);
    this.im = new Float64Array(m);
    if (tables) {
      Object.assign(this, tables);
      return;
    }
    let bits = 0;
    while (1 << bits < m) bits++;
    this.rev = new Uint32Array(m);
    for (let i = 0; i < m; i++) {
      let r = 0;
      for (let b = 0; b < bits; b++) r |= ((i >> b) & 1) << (bits - 1 - b);
      this.rev[i] = r;
    }
    // twiddles of the stage with half-size h at [h, 2h): e^{-2 pi i j / (2h)}, read in order
    this.twr = new Float64Array(m);
    this.twi = new Float64Array(m);
    for (let h = 1; h < m; h <<= 1)
      for (let j = 0; j < h; j++) {
        this.twr[h + j] = Math.cos((Math.PI * j) / h);
        this.twi[h + j] = -Math.sin((Math.PI * j) / h);
      }
    this.wr = new Float64Array(m + 1);
    this.wi = new Float64Array(m + 1);
    for (let k = 0; k <= m; k++) {
      this.wr[k] = Math.cos((2 * Math.PI * k) / n);
      this.wi[k] = -Math.sin((2 * Math.PI * k) / n);
    }
  }

  tables() {
    const { rev, twr, twi, wr, wi } = this;
    return { rev, twr, twi, wr, wi };
  }

  power(x, out) {
    const { m, re, im, rev, twr, twi } = this;
    // bit-reversed load fused with the first two stages (twiddles 1 and -i: no products)
    for (let i = 0; i < m; i += 4) {
      const r0 = rev[i], r1 = rev[i + 1], r2 = rev[i + 2], r3 = rev[i + 3];
      const ar = x[2 * r0], ai = x[2 * r0 + 1], br = x[2 * r1], bi = x[2 * r1 + 1];
      const cr = x[2 * r2], ci = x[2 * r2 + 1], dr = x[2 * r3], di = x[2 * r3 + 1];
      const s0r = ar + br, s0i = ai + bi, d0r = ar - br, d0i = ai - bi;
      const s1r = cr + dr, s1i = ci + di, d1r = cr - dr, d1i = ci - di;
      re[i] = s0r + s1r;
      im[i] = s0i + s1i;
      re[i + 2] = s0r - s1r;
      im[i + 2] = s0i - s1i;
      // (d1) * -i = (d1i, -d1r)
      re[i + 1] = d0r + d1i;
      im[i + 1] = d0i - d1r;
      re[i + 3] = d0r - d1i;
      im[i + 3] = d0i + d1r;
    }
    // the other stages: radix-2, decimation in time
    for (let h = 4; h < m; h <<= 1) {
      for (let s = 0; s < m; s += 2 * h) {
        for (let j = 0; j < h; j++) {
          const c = twr[h + j], sn = twi[h + j];
          const a = s + j, b = a + h;
          const xr = re[b] * c - im[b] * sn;
          const xi = im[b] * c + re[b] * sn;
          re[b] = re[a] - xr;
          im[b] = im[a] - xi;
          re[a] += xr;
          im[a] += xi;
        }
      }
    }
    const { wr, wi } = this;
    const scale = 1 / this.n;
    for (let k = 0; k <= m; k++) {
      const a = k === m ? 0 : k, b = k === 0 ? 0 : m - k;
      const zr = re[a], zi = im[a], cr = re[b], ci = -im[b]; // Z[k], conj(Z[m - k])
      const er = (zr + cr) / 2, ei = (zi + ci) / 2; // even part
      const or = (zi - ci) / 2, oi = -(zr - cr) / 2; // odd part: (Z - conj) / 2i
      const xr = er + wr[k] * or - wi[k] * oi;
      const xi = ei + wr[k] * oi + wi[k] * or;
      out[k] = (xr * xr + xi * xi) * scale;
    }
  }
}

/** RealFFTPower's arithmetic in WebAssembly SIMD (kernels.wat's fftpow), on its own memory:
 * `input` and `output` are views of it, so power() copies nothing. */
export class WasmRealFFTPower {
  /** `tables`: another WasmRealFFTPower's tables() for the same n (copied in as they are). */
  constructor(n, instance, tables = null) {
    const m = n / 2;
    this.n = n;
    this.m = m;
    this.fftpow = instance.exports.fftpow;
    const at = { x: 16 };
    at.work = at.x + n * 8;
    at.rev = at.work + m * 16;
    at.tw = at.rev + m * 4;
    at.ws = at.tw + m * 32;
    at.out = at.ws + (m + 1) * 32;
    const end = at.out + (m + 1) * 8;
    const mem = instance.exports.memory;
    if (end > mem.buffer.byteLength) mem.grow(Math.ceil((end - mem.buffer.byteLength) / 65536));
    this.at = at;
    const buf = mem.buffer;
    this.rev = new Int32Array(buf, at.rev, m);
    this.tw = new Float64Array(buf, at.tw, m * 4);
    this.ws = new Float64Array(buf, at.ws, (m + 1) * 4);
    if (tables) {
      this.rev.set(tables.rev);
      this.tw.set(tables.tw);
      this.ws.set(tables.ws);
    } else {
      const ref = new RealFFTPower(n); // the tables
      this.rev.set(ref.rev);
      const pair = (dst, wr, wi) => dst.set([wr, wr, -wi, wi]); // (wr, wr), (-wi, wi)
      for (let k = 1; k < m; k++) pair(this.tw.subarray(4 * k, 4 * k + 4), ref.twr[k], ref.twi[k]);
      for (let k = 0; k <= m; k++) pair(this.ws.subarray(4 * k, 4 * k + 4), ref.wr[k], ref.wi[k]);
    }
    this.input = new Float64Array(buf, at.x, n);
    this.output = new Float64Array(buf, at.out, m + 1);
  }

  tables() {
    return { rev: this.rev.slice(), tw: this.tw.slice(), ws: this.ws.slice() };
  }

  power() {
    const a = this.at;
    this.fftpow(a.x, a.work, a.rev, a.tw, a.ws, a.out, this.m, 1 / this.n);
  }
}

const NO_FRAMES = Object.freeze({ features: new Float32Array(0), rms: new Float32Array(0), k: 0 });

/**
 * Cuts a 25 kHz stream into frames as avalips.audio.FeatureStream does: frame t once the
 * samples up to t*hop + lookahead have arrived; flush() the rest, zero-padded,
 * ceil(samples / hop) frames in all.
 */
export class FeatureStream {
  constructor(extractor) {
    this.fx = extractor;
    this.reset();
  }

  reset() {
    // buf[0, fill) holds the samples from framesEmitted * hop - history on (zeros before)
    this.buf = new Float32Array(4 * this.fx.window);
    this.fill = this.fx.history;
    this.total = 0;
    this.framesEmitted = 0;
    this.flushed = false;
  }

  _append(x, count = true) {
    if (this.fill + x.length > this.buf.length) {
      const grown = new Float32Array(Math.max(2 * this.buf.length, this.fill + x.length));
      grown.set(this.buf.subarray(0, this.fill));
      this.buf = grown;
    }
    if (x instanceof Float32Array) this.buf.set(x, this.fill);
    else this.buf.fill(0, this.fill, this.fill + x.length);
    this.fill += x.length;
    if (count) this.total += x.length;
  }

  /** Add samples; returns {features: Float32Array [k * dim], rms: Float32Array [k], k}. */
  push(x) {
    if (this.flushed) throw new Error("FeatureStream.push after flush: call reset() first");
    this._append(x);
    const { lookahead, hop } = this.fx;
    const ready = this.total >= lookahead ? Math.floor((this.total - lookahead) / hop) + 1 : 0;
    return this._cut(ready);
  }

  flush() {
    if (this.flushed) return this._cut(this.framesEmitted);
    const { hop, window } = this.fx;
    const t = Math.ceil(this.total / hop);
    const k = t - this.framesEmitted;
    const need = (k - 1) * hop + window - this.fill;
    if (k > 0 && need > 0) this._append({ length: need }, false);
    const out = this._cut(t);
    this.flushed = true;
    return out;
  }

  _cut(upto) {
    const k = Math.max(0, upto - this.framesEmitted);
    if (k === 0) return NO_FRAMES; // most pushes of a live stream: nothing to allocate
    const { dim, hop } = this.fx;
    const features = new Float32Array(k * dim), rms = new Float32Array(k);
    for (let i = 0; i < k; i++) rms[i] = this.fx.compute(this.buf, i * hop, features, i * dim);
    if (k) {
      this.buf.copyWithin(0, k * hop, this.fill);
      this.fill -= k * hop;
      this.framesEmitted = upto;
    }
    return { features, rms, k };
  }
}
