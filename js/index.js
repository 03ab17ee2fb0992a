// avalips-web: speech → viseme weights in the browser, no server. The avalips model (DESIGN
// steps 1, 7, 9) in plain JS: on the main thread, offline, or in an AudioWorklet.
//
//   import { createLipSync } from "avalips-web";
//   const lips = await createLipSync();               // the default model, Oculus visemes
//   for (const f of lips.push(pcm, 48000)) f.time, f.weights   // 25 frames a second
//   lips.flush();

import { compileKernels, kernels } from "./lib/kernels.js";
import { LipSync } from "./lib/lipsync.js";
import { parseModel } from "./lib/model.js";

export { LipSync, parseModel };
export { StreamResampler } from "./lib/resample.js";

export const DEFAULT_MODEL_URL = new URL("./models/default.avalips.bin", import.meta.url).href;
const WORKLET_URL = new URL("./worklet.js", import.meta.url).href;

/** The model file's bytes: from a URL (fetched), or bytes as given. */
export async function loadModelBytes(model = DEFAULT_MODEL_URL) {
  if (model instanceof ArrayBuffer) return model;
  if (ArrayBuffer.isView(model))
    return model.buffer.slice(model.byteOffset, model.byteOffset + model.byteLength);
  const url = model instanceof URL ? model.href : String(model);
  const res = await fetch(url);
  if (!res.ok) throw new Error(`${url}: HTTP ${res.status}`);
  return res.arrayBuffer();
}

/** Load and parse a model (URL, bytes, or an already parsed model). */
export async function loadModel(model = DEFAULT_MODEL_URL) {
  if (model && model.tensors && model.header) return model;
  const where = typeof model === "string" || model instanceof URL ? String(model) : "model";
  return parseModel(await loadModelBytes(model), where);
}

/**
 * A lip-sync stream on this thread. Options: model (URL, bytes or parsed; default the
 * packaged model), visemeSet (must be the model's), sampleRate, silenceGateDb (null: off),
 * smoothingMs, gains ({shape: gain}), silenceTarget (keep viseme_sil, default true).
 */
export async function createLipSync(options = {}) {
  const { model, ...rest } = options;
  return new LipSync(await loadModel(model), rest);
}

/**
 * The same stream in an AudioWorklet of `context`: connect audio into `.node`; frames
 * arrive at `onframe(frame)` (set it on the result). `flush()` resolves once the last
 * frames have come. The node's output is silence (connected to the destination so the
 * graph keeps pulling it).
 */
export async function createLipSyncNode(context, options = {}) {
  const { model, onframe = null, ...rest } = options;
  // everything that building the stream computes is computed here, on the main thread, and
  // handed over: the model parsed, the WebAssembly kernels compiled, the FFT tables, the
  // resampler's filter for the context's rate and the network's memory laid out. The
  // processor's constructor, on the audio thread, then only copies (it was ~25 ms of work
  // there, enough to glitch the context's output)
  const parsed = await loadModel(model);
  if (rest.wasm !== false) await compileKernels();
  const probe = new LipSync(parsed, rest); // the stream's names and its handover
  const { model: handed, prepared } = probe.handover(context.sampleRate);
  await context.audioWorklet.addModule(WORKLET_URL);
  const node = new AudioWorkletNode(context, "avalips-lipsync", {
    numberOfInputs: 1,
    numberOfOutputs: 1,
    outputChannelCount: [1],
  });
  node.connect(context.destination);
  node.onprocessorerror = (e) => console.error(`avalips-web worklet failed: ${e.message || e.type}`);
  const handle = {
    node,
    shapes: probe.shapes,
    classes: probe.classes,
    lookaheadMs: probe.lookaheadMs,
    onframe,
    stats: null,
    _waiters: [],
    flush() {
      return this._ask("flush");
    },
    reset() {
      node.port.postMessage({ type: "reset" });
    },
    getStats() {
      return this._ask("stats");
    },
    _ask(type, data = {}, transfer = []) {
      return new Promise((resolve) => {
        this._waiters.push({ type, resolve });
        node.port.postMessage({ ...data, type }, transfer);
      });
    },
    disconnect() {
      node.disconnect();
      node.port.close();
    },
  };
  node.port.onmessage = (ev) => {
    const m = ev.data;
    if (m.type === "frames") {
      for (const f of m.frames) if (handle.onframe) handle.onframe(f);
    } else if (m.type === "error") {
      console.error(`avalips-web worklet: ${m.message}`);
    }
    if (m.reply) {
      const i = handle._waiters.findIndex((w) => w.type === m.reply);
      if (i >= 0) handle._waiters.splice(i, 1)[0].resolve(m);
    }
  };
  // the stream, built here, to the processor; its big arrays (fresh copies) transferred
  const { net, fx } = prepared;
  const transfer = net ? [net.buffer] : [];
  // (the WebAssembly FFT's tables are copies; the plain-JS FFT's, the probe's own)
  if (fx.fft.tw) transfer.push(fx.fft.rev.buffer, fx.fft.tw.buffer, fx.fft.ws.buffer);
  const kernelModule = rest.wasm === false ? undefined : kernels();
  const built = await handle._ask("build", { model: handed, options: rest, prepared, kernels: kernelModule }, transfer);
  if (built.type === "error") throw new Error(`avalips-web worklet: ${built.message}`);
  return handle;
}

/**
 * Bind `shapes` (the stream's names) to the morph targets of every mesh under a three.js
 * object (exact name first, else case-insensitive). Returns {bound, missing, apply(weights),
 * reset()}: apply writes each weight into morphTargetInfluences of every mesh carrying it.
 */
export function bindMorphTargets(object, shapes) {
  const meshes = [];
  object.traverse((o) => {
    if (o.morphTargetDictionary && o.morphTargetInfluences) meshes.push(o);
  });
  const hits = shapes.map((name) => {
    const lower = name.toLowerCase();
    const out = [];
    for (const mesh of meshes) {
      const dict = mesh.morphTargetDictionary;
      let i = dict[name];
      if (i === undefined) {
        const key = Object.keys(dict).find((n) => n.toLowerCase() === lower);
        if (key !== undefined) i = dict[key];
      }
      if (i !== undefined) out.push([mesh, i]);
    }
    return out;
  });
  return {
    bound: shapes.filter((_, k) => hits[k].length),
    missing: shapes.filter((_, k) => !hits[k].length),
    apply(weights) {
      for (let k = 0; k < hits.length; k++)
        for (const [mesh, i] of hits[k]) mesh.morphTargetInfluences[i] = weights[k];
    },
    reset() {
      for (const h of hits) for (const [mesh, i] of h) mesh.morphTargetInfluences[i] = 0;
    },
  };
}
