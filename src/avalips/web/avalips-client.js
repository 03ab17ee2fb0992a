// avalips browser client: stream PCM to `avalips serve`, get viseme weight frames back.
//
//   import { AvalipsClient } from "/avalips-client.js";
//   const c = await AvalipsClient.connect("ws://127.0.0.1:8765/ws", { sampleRate: 24000 });
//   c.onframe = (f) => console.log(f.index, f.timeS, f.weights, f.latencyMs);  // c.shapes names them
//   c.send(float32Samples);           // as many chunks as you like, any size
//   await c.end();                    // flush: resolves after the last frame
//
// Protocol and close codes: docs/server.md. Frames are {index, timeS, weights: Float32Array,
// latencyMs}: latencyMs is the time from sending the audio the frame needed (its 130 ms
// lookahead included) to the frame's arrival, i.e. the server's processing and transport.

export function defaultServerUrl(loc = globalThis.location) {
  const scheme = loc.protocol === "https:" ? "wss:" : "ws:";
  return `${scheme}//${loc.host}/ws`;
}

export class AvalipsClient {
  constructor(ws) {
    this.ws = ws;
    this.shapes = [];
    this.fps = 25;
    this.lookaheadMs = 130;
    this.maxAheadS = Infinity; // how far ahead of real time the server lets a stream run
    this.sampleRate = 0;
    this.onframe = null; // (frame) => void
    this.onclose = null; // ({code, reason}) => void
    this._sent = []; // [cumulative samples, performance.now()] per send, for latency
    this._total = 0;
    this._startedAt = 0;
    this._endSentAt = 0;
    this._waiters = [];
    ws.binaryType = "arraybuffer";
    ws.onmessage = (ev) => this._message(ev.data);
    ws.onclose = (ev) => {
      const info = { code: ev.code, reason: ev.reason };
      for (const w of this._waiters.splice(0)) w.reject(new Error(`closed ${ev.code} ${ev.reason}`));
      if (this.onclose) this.onclose(info);
    };
  }

  /** Open a session and send the start header; resolves once the server is ready.
   * options.token: the server's token, sent in the start message (a page of the server
   * itself needs none: its cookie goes with the handshake). Never put it in the URL. */
  static async connect(url = defaultServerUrl(), options = {}) {
    const ws = new WebSocket(url);
    await new Promise((resolve, reject) => {
      ws.onopen = resolve;
      ws.onerror = () => reject(new Error(`cannot connect to ${url}`));
    });
    const client = new AvalipsClient(ws);
    client.token = options.token;
    await client.start(options);
    return client;
  }

  /** Begin an utterance (again after end()): {sampleRate, format: "f32le", output: "binary"}. */
  async start({ sampleRate = 16000, format = "f32le", output = "binary" } = {}) {
    this.sampleRate = sampleRate;
    this.format = format;
    this._sent = [];
    this._total = 0;
    this._startedAt = performance.now();
    this._endSentAt = 0;
    const header = { type: "start", sample_rate: sampleRate, format, output };
    if (this.token) header.token = this.token;
    const ready = this._wait("ready");
    this.ws.send(JSON.stringify(header));
    const msg = await ready;
    this.shapes = msg.shapes;
    this.fps = msg.fps;
    this.lookaheadMs = msg.lookahead_ms;
    if (msg.max_ahead_s) this.maxAheadS = msg.max_ahead_s;
    return msg;
  }

  /** Send one chunk of mono samples (Float32Array for f32le, Int16Array for s16le). */
  send(samples) {
    this.ws.send(samples);
    this._total += samples.length;
    this._sent.push([this._total, performance.now()]);
  }

  /** Flush the stream; resolves with the server's end message after the last frame. */
  end() {
    const done = this._wait("end");
    this._endSentAt = performance.now();
    this.ws.send(JSON.stringify({ type: "end" }));
    return done;
  }

  /** Seconds of audio sent beyond real time since start() (the server closes a stream
   * with 4006 past maxAheadS): pace a file with it. */
  get aheadS() {
    return this._total / this.sampleRate - (performance.now() - this._startedAt) / 1000;
  }

  /** Bytes queued in the socket, for pacing a fast sender. */
  get bufferedAmount() {
    return this.ws.bufferedAmount;
  }

  close() {
    this.ws.close(1000);
  }

  _wait(type) {
    return new Promise((resolve, reject) => this._waiters.push({ type, resolve, reject }));
  }

  _message(data) {
    let frame;
    if (data instanceof ArrayBuffer) {
      const view = new DataView(data);
      frame = {
        index: view.getUint32(0, true),
        timeS: view.getFloat32(4, true),
        weights: new Float32Array(data.slice(8)),
      };
    } else {
      const msg = JSON.parse(data);
      if (msg.type !== "frame") {
        const i = this._waiters.findIndex((w) => w.type === msg.type);
        if (i >= 0) this._waiters.splice(i, 1)[0].resolve(msg);
        return;
      }
      frame = { index: msg.index, timeS: msg.time_s, weights: Float32Array.from(msg.weights) };
    }
    frame.latencyMs = this._latency(frame.timeS);
    if (this.onframe) this.onframe(frame);
  }

  _latency(timeS) {
    const needed = (timeS + this.lookaheadMs / 1000) * this.sampleRate;
    while (this._sent.length > 1 && this._sent[1][0] < needed) this._sent.shift();
    const first = this._sent.find(([n]) => n >= needed);
    const sentAt = first ? first[1] : this._endSentAt; // frames past the end came with the flush
    return sentAt ? performance.now() - sentAt : NaN;
  }
}
