// DESIGN step 9's post-processing, as avalips.postprocess.PostProcess: per frame the
// silence gate (window RMS in dBFS opens it at silenceGateDb, closes it hysteresisDb below,
// ramps in attackMs / releaseMs), optional one-pole smoothing, per-viseme gains, and the
// clamp onto the simplex. State carries across calls: pieces give the whole's numbers.

export const SILENCE_GATE_DB = -40.0;
export const HYSTERESIS_DB = 6.0;
export const ATTACK_MS = 40.0;
export const RELEASE_MS = 120.0;
const HOP_MS = 40;
const FLOOR = 1e-10;

export class PostProcess {
  constructor({
    clamp = true,
    silenceGateDb = SILENCE_GATE_DB,
    hysteresisDb = HYSTERESIS_DB,
    attackMs = ATTACK_MS,
    releaseMs = RELEASE_MS,
    smoothingMs = 0,
    gains = null,
  } = {}) {
    for (const [name, v] of Object.entries({ hysteresisDb, attackMs, releaseMs, smoothingMs }))
      if (!(Number.isFinite(v) && v >= 0)) throw new Error(`${name} ${v}: must be a finite number >= 0`);
    if (silenceGateDb !== null && !Number.isFinite(silenceGateDb))
      throw new Error(`silenceGateDb ${silenceGateDb}: must be finite or null`);
    this.clamp = clamp;
    this.openDb = silenceGateDb;
    this.closeDb = silenceGateDb === null ? null : silenceGateDb - hysteresisDb;
    this.up = attackMs > 0 ? HOP_MS / attackMs : 1;
    this.down = releaseMs > 0 ? HOP_MS / releaseMs : 1;
    this.a = smoothingMs > 0 ? Math.exp(-HOP_MS / smoothingMs) : 0;
    this.gains = gains ? Float32Array.from(gains) : null;
    this.reset();
  }

  reset() {
    this.open = false;
    this.g = 0;
    this.y = null;
  }

  /** One frame in place: alpha (Float32Array of C classes, class 0 neutral) and its RMS. */
  apply(alpha, rms) {
    const C = alpha.length;
    if (this.openDb !== null) {
      const db = 20 * Math.log10(Math.max(rms, FLOOR));
      if (this.open && db < this.closeDb) this.open = false;
      else if (!this.open && db >= this.openDb) this.open = true;
      this.g = this.open ? Math.min(1, this.g + this.up) : Math.max(0, this.g - this.down);
      const g = Math.fround(this.g);
      for (let j = 0; j < C; j++) alpha[j] *= g;
      alpha[0] += 1 - g;
    }
    if (this.a > 0) {
      const a = Math.fround(this.a);
      if (!this.y) {
        this.y = new Float32Array(C);
        this.y[0] = 1; // from the neutral face
      }
      for (let j = 0; j < C; j++) alpha[j] = this.y[j] = a * this.y[j] + (1 - a) * alpha[j];
    }
    if (this.gains) {
      if (this.gains.length !== C) throw new Error(`gains: expected ${C} values, got ${this.gains.length}`);
      let s = 0;
      for (let j = 1; j < C; j++) s += alpha[j] *= this.gains[j];
      alpha[0] = 1 - s;
    }
    if (this.clamp) clampSimplex(alpha);
    return alpha;
  }
}

/** Visemes (classes >= 1) into [0, 1], their sum capped at 1, class 0 the rest. */
export function clampSimplex(alpha) {
  let s = 0;
  for (let j = 1; j < alpha.length; j++) {
    const v = Math.min(Math.max(alpha[j], 0), 1);
    alpha[j] = v;
    s += alpha[j];
  }
  s = Math.fround(s);
  if (s > 1) {
    for (let j = 1; j < alpha.length; j++) alpha[j] /= s;
    s = 1;
  }
  alpha[0] = Math.max(1 - s, 0);
  return alpha;
}
