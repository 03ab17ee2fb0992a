// The causal per-stream feature normalisation of avalips.core.streamnorm (DESIGN step 1's
// optional second stage), for a model whose config has "stream_norm". On each frame's
// normalised features x (float32), in float64 as the Python stage (the same operations in
// the same order, so the same numbers):
//   k_t = prior + t + 1,  a_t = 1 / min(k_t, tau)
//   m_t = m_{t-1} + a_t (x_t - m_{t-1}),  q_t = q_{t-1} + a_t (x_t^2 - q_{t-1})   (m 0, q 1 at first)
//   y_t = x_t - m_t, divided by sqrt(max(q_t - m_t^2, floor)) when "scale".

const FPS = 25;

export class StreamNorm {
  constructor(settings, nFeatures) {
    const { kind, tau_s: tauS, prior_s: priorS, scale, floor } = settings;
    if (kind !== "ema") throw new Error(`stream_norm: kind '${kind}' unknown (ema)`);
    this.tau = tauS * FPS;
    this.prior = priorS * FPS;
    this.scale = scale;
    this.floor = floor;
    this.n = nFeatures;
    this.m = new Float64Array(nFeatures);
    this.q = new Float64Array(nFeatures);
    this.reset();
  }

  /** The state before a stream's first frame: no frames seen, the training statistics. */
  reset() {
    this.k = 0;
    this.m.fill(0);
    this.q.fill(1);
  }

  /** One frame in place: x[off .. off + nFeatures) (normalised features) → y. */
  frame(x, off) {
    this.k += 1;
    const a = 1 / Math.min(this.prior + this.k, this.tau);
    const m = this.m, q = this.q;
    for (let i = 0; i < this.n; i++) {
      const v = x[off + i];
      m[i] = m[i] + (v - m[i]) * a;
      q[i] = q[i] + (v * v - q[i]) * a;
      let y = v - m[i];
      if (this.scale) y /= Math.sqrt(Math.max(q[i] - m[i] * m[i], this.floor));
      x[off + i] = y;
    }
  }
}

/** The stage of a model's config, or null where it has none. */
export function streamNormOf(config) {
  const s = config.stream_norm;
  return s && typeof s === "object" ? new StreamNorm(s, config.n_features) : null;
}
