// The WebAssembly SIMD kernels (kernels.wat, built into kernels.wasm.js), compiled once per
// thread, or compiled on another thread and handed over (useKernels: a WebAssembly.Module
// structured-clones into an AudioWorklet); null where the browser lacks WebAssembly SIMD (the
// plain-JS paths run instead).
import { KERNELS_BASE64 } from "./kernels.wasm.js";

let MODULE;

function decodeBase64(s) {
  // by hand: an AudioWorkletGlobalScope has no atob
  const table = new Uint8Array(128);
  const abc = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
  for (let i = 0; i < 64; i++) table[abc.charCodeAt(i)] = i;
  const n = s.replace(/=+$/, "").length;
  const out = new Uint8Array(Math.floor((n * 3) / 4));
  let bits = 0, acc = 0, j = 0;
  for (let i = 0; i < n; i++) {
    acc = ((acc << 6) | table[s.charCodeAt(i)]) & 0xffffff;
    bits += 6;
    if (bits >= 8) {
      bits -= 8;
      out[j++] = (acc >> bits) & 0xff;
    }
  }
  return out;
}

function kernelBytes() {
  const bytes = decodeBase64(KERNELS_BASE64);
  return typeof WebAssembly === "object" && WebAssembly.validate(bytes) ? bytes : null;
}

/** The compiled kernels (compiled now, on this thread, if nothing compiled them yet), or null. */
export function kernels() {
  if (MODULE === undefined) {
    const bytes = kernelBytes();
    MODULE = bytes ? new WebAssembly.Module(bytes) : null;
  }
  return MODULE;
}

/** kernels(), compiled off this thread where the browser does (WebAssembly.compile). */
export async function compileKernels() {
  if (MODULE === undefined) {
    const bytes = kernelBytes();
    const mod = bytes ? await WebAssembly.compile(bytes) : null;
    if (MODULE === undefined) MODULE = mod;
  }
  return MODULE;
}

/** Use `module` (kernels() of another thread, or null) as this thread's kernels. */
export function useKernels(module) {
  if (MODULE === undefined)
    MODULE = typeof WebAssembly === "object" && module instanceof WebAssembly.Module ? module : null;
}

/** A fresh instance (its own memory) of the kernels, or null. */
export function instantiate() {
  const mod = kernels();
  return mod ? new WebAssembly.Instance(mod, {}) : null;
}
