// The low-delay streaming resampler of avalips.audio.StreamResampler, sample for sample:
// a polyphase Kaiser-windowed sinc for the exact ratio sr_out / sr_in (80 dB, linear phase,
// ~2 ms of input lookahead). Each output is the same weighted sum of the same inputs
// whatever the chunking, in float64 rounded to float32, so the browser's 25 kHz samples are
// the Python streamer's and animate's.

import { instantiate } from "./kernels.js";

export const RESAMPLE_DELAY_MS = 2.0;
export const RESAMPLE_STOPBAND_DB = 80.0;
const TRANSITION_MAX = 0.15; // of the lower Nyquist frequency

function gcd(a, b) {
  while (b) [a, b] = [b, a % b];
  return a;
}

// Modified Bessel function of the first kind, order 0 (power series: exact to double
// precision for the Kaiser window's arguments, which stay below 10).
function i0(x) {
  let sum = 1, term = 1;
  const q = (x * x) / 4;
  for (let k = 1; k < 200; k++) {
    term *= q / (k * k);
    sum += term;
    if (term < sum * 1e-17) break;
  }
  return sum;
}

function sinc(x) {
  if (x === 0) return 1;
  const y = Math.PI * x;
  return Math.sin(y) / y;
}

const cache = new Map();

function polyphase(srIn, srOut) {
  const key = `${srIn}:${srOut}`;
  if (cache.has(key)) return cache.get(key);
  const g = gcd(srIn, srOut);
  const up = srOut / g, down = srIn / g;
  const nyquist = Math.min(srIn, srOut) / 2;
  const a = RESAMPLE_STOPBAND_DB;
  const delayS = Math.max(
    RESAMPLE_DELAY_MS / 1000,
    (a - 8) / (2.285 * 4 * Math.PI * TRANSITION_MAX * nyquist),
  );
  const half = delayS * srIn;
  const transition = (a - 8) / (2.285 * 4 * Math.PI * delayS);
  const cutoff = (nyquist - transition / 2) / srIn;
  const beta = 0.1102 * (a - 8.7);
  const k0 = Math.ceil(half);
  const nTaps = 2 * k0 + 1;
  const base = new Int32Array(up);
  const taps = new Float64Array(up * nTaps);
  const i0b = i0(beta);
  for (let p = 0; p < up; p++) {
    base[p] = Math.floor((p * down) / up);
    const frac = (p * down) / up - base[p];
    let sum = 0;
    for (let m = 0; m < nTaps; m++) {
      const u = frac + k0 - m;
      const r = u / half;
      const inside = Math.max(0, 1 - r * r);
      let t = (2 * cutoff * sinc(2 * cutoff * u) * i0(beta * Math.sqrt(inside))) / i0b;
      if (Math.abs(u) > half) t = 0;
      taps[p * nTaps + m] = t;
      sum += t;
    }
    for (let m = 0; m < nTaps; m++) taps[p * nTaps + m] /= sum; // every phase passes DC
  }
  const fir = { srIn, srOut, up, down, k0, nTaps, base, taps };
  cache.set(key, fir);
  return fir;
}

const OUT_BATCH = 4096; // outputs per kernel call (WebAssembly path)

export class StreamResampler {
  /**
   * `wasm`: the weighted sums in WebAssembly SIMD (float64, the same sums) where it runs.
   * `fir`: another resampler's .fir for the same rates (computed on another thread: kept).
   */
  constructor(srIn, srOut = 25000, { wasm = true, fir = null } = {}) {
    if (!Number.isInteger(srIn) || srIn <= 0 || !Number.isInteger(srOut) || srOut <= 0)
      throw new Error(`sample rate ${srIn}: must be a positive whole number of Hz`);
    this.srIn = srIn;
    this.srOut = srOut;
    const given = fir && fir.srIn === srIn && fir.srOut === srOut ? fir : null;
    this.fir = srIn === srOut ? null : given || polyphase(srIn, srOut);
    this.delayMs = this.fir ? (1000 * this.fir.k0) / srIn : 0;
    this.wasm = this.fir && wasm ? instantiate() : null;
    if (this.wasm) this._wasmInit();
    this.reset();
  }

  // memory: taps (float64) | base (int32) | OUT_BATCH outputs (float32) | inputs (float64, last:
  // it grows)
  _wasmInit() {
    const { up, nTaps, taps, base } = this.fir;
    this.tapsAt = 16;
    this.baseAt = this.tapsAt + up * nTaps * 8;
    this.outAt = (this.baseAt + up * 4 + 15) & ~15;
    this.outBuf = new Float32Array(OUT_BATCH);
    this.inAt = this.outAt + OUT_BATCH * 4;
    this.capIn = 0;
    this._capacity(1 << 16);
    new Float64Array(this.mem.buffer, this.tapsAt, up * nTaps).set(taps);
    new Int32Array(this.mem.buffer, this.baseAt, up).set(base);
  }

  _capacity(n) {
    if (n <= this.capIn) return;
    const mem = this.wasm.exports.memory;
    const want = this.inAt + 8 * Math.max(n, 2 * this.capIn);
    if (want > mem.buffer.byteLength) mem.grow(Math.ceil((want - mem.buffer.byteLength) / 65536));
    this.mem = mem;
    this.capIn = (mem.buffer.byteLength - this.inAt) / 8;
    this.in64 = new Float64Array(mem.buffer, this.inAt, this.capIn);
    this.out32 = new Float32Array(mem.buffer, this.outAt, OUT_BATCH);
  }


  reset() {
    const k0 = this.fir ? this.fir.k0 : 0;
    if (this.wasm) {
      this.in64.fill(0, 0, k0 + this.fir.nTaps + 2);
      this.fill = k0;
      this.start = -k0;
      this.nIn = 0;
      this.nOut = 0;
      return;
    }
    this.buf = new Float32Array(Math.max(1024, 4 * k0)); // inputs from index this.start on
    this.fill = k0; // zeros before the signal
    this.start = -k0;
    this.nIn = 0;
    this.nOut = 0;
  }

  /** The output samples whose inputs have all arrived (Float32Array). */
  push(x) {
    return this.fir && this.wasm ? this._wasmPush(x).slice() : this.pushView(x);
  }

  /** push(), but the result may be a view that the next call overwrites (no allocation). */
  pushView(x) {
    if (!this.fir) return Float32Array.from(x);
    if (this.wasm) return this._wasmPush(x);
    if (this.fill + x.length > this.buf.length) {
      const grown = new Float32Array(Math.max(2 * this.buf.length, this.fill + x.length));
      grown.set(this.buf.subarray(0, this.fill));
      this.buf = grown;
    }
    this.buf.set(x, this.fill);
    this.fill += x.length;
    this.nIn += x.length;
    const { up, down, k0 } = this.fir;
    const ready = Math.max(0, Math.ceil(((this.nIn - k0) * up) / down));
    return this._emit(ready);
  }

  /** The outputs left (the signal continued by zeros); the resampler then starts over. */
  flush() {
    if (!this.fir) return new Float32Array(0);
    const { up, down } = this.fir;
    const total = Math.floor((2 * this.nIn * up + down) / (2 * down)); // round(n * up / down)
    if (this.wasm) this.in64.fill(0, this.fill, this.fill + this.fir.nTaps + 2); // the signal ends
    const y = this._emit(total).slice();
    this.reset();
    return y;
  }

  _wasmPush(x) {
    const { up, down, k0, nTaps } = this.fir;
    this._capacity(this.fill + x.length + nTaps + 2);
    this.in64.set(x, this.fill);
    this.fill += x.length;
    this.nIn += x.length;
    return this._wasmEmit(Math.max(0, Math.ceil(((this.nIn - k0) * up) / down)));
  }

  // outputs [nOut, upto) as a view of this.outBuf, valid until the next call; the inputs
  // they read have all arrived, except in flush(), which zero-fills past the last one first
  _wasmEmit(upto) {
    const j0 = this.nOut;
    const { up, down, k0, nTaps } = this.fir;
    if (upto - j0 > this.outBuf.length) this.outBuf = new Float32Array(upto - j0);
    const out = this.outBuf, poly = this.wasm.exports.poly;
    for (let j = j0; j < upto; j += OUT_BATCH) {
      const j1 = Math.min(upto, j + OUT_BATCH);
      poly(this.outAt, this.inAt, this.tapsAt, this.baseAt, j, j1, up, down, k0, nTaps, this.start);
      out.set(j1 - j === OUT_BATCH ? this.out32 : this.out32.subarray(0, j1 - j), j - j0);
    }
    this.nOut = upto;
    // the inputs the next outputs read start at `keep`: drop the older ones once they fill
    // half the buffer (one move now and then instead of one per push)
    const keep = Math.floor(upto / up) * down - k0;
    const drop = keep - this.start;
    if (drop > 0 && 2 * this.fill > this.capIn) {
      this.in64.copyWithin(0, drop, this.fill);
      this.fill -= drop;
      this.start = keep;
    }
    return out.subarray(0, upto - j0);
  }

  _emit(upto) {
    const j0 = this.nOut;
    if (upto <= j0) return new Float32Array(0);
    if (this.wasm) return this._wasmEmit(upto);
    if (upto <= j0) return new Float32Array(0);
    const { up, down, k0, nTaps, base, taps } = this.fir;
    const out = new Float32Array(upto - j0);
    const buf = this.buf, fill = this.fill, start = this.start;
    for (let j = j0; j < upto; j++) {
      const q = Math.floor(j / up), p = j - q * up;
      const first = q * down + base[p] - k0 - start; // index into buf of tap 0
      const t = p * nTaps;
      let s = 0;
      const mEnd = Math.min(nTaps, fill - first); // inputs past what arrived are zeros
      for (let m = 0; m < mEnd; m++) s += buf[first + m] * taps[t + m];
      out[j - j0] = s;
    }
    this.nOut = upto;
    const keep = Math.floor(upto / up) * down - k0; // first input the next outputs read
    const drop = keep - start;
    if (drop > 0) {
      buf.copyWithin(0, drop, fill);
      this.fill = fill - drop;
      this.start = keep;
    }
    return out;
  }
}
