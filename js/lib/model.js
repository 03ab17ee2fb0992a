// The one-file web model written by tools/export_web_model.py: "AVLW", a uint32 header
// length, a JSON header, then the tensors (float16 or float32, little-endian, 8-byte aligned).
// Batch norm is already folded into the convolutions; everything here is a plain copy.

const MAGIC = "AVLW";
const FORMAT = "avalips.web-model";
const VERSION = 2; // 2: model.stream_norm (lib/streamnorm.js)

// float16 → float32 through a 64 Ki-entry table: decoding 1.2 M weights takes a few ms.
let HALF = null;
function halfTable() {
  if (HALF) return HALF;
  HALF = new Float32Array(65536);
  for (let h = 0; h < 65536; h++) {
    const s = h & 0x8000 ? -1 : 1;
    const e = (h >> 10) & 0x1f;
    const f = h & 0x3ff;
    if (e === 0) HALF[h] = s * f * 2 ** -24;
    else if (e === 31) HALF[h] = f ? NaN : s * Infinity;
    else HALF[h] = s * (1 + f / 1024) * 2 ** (e - 15);
  }
  return HALF;
}

// UTF-8 by hand: an AudioWorkletGlobalScope has no TextDecoder.
function utf8(b) {
  let s = "";
  for (let i = 0; i < b.length; ) {
    let c = b[i++];
    if (c >= 0xf0) c = ((c & 7) << 18) | ((b[i++] & 63) << 12) | ((b[i++] & 63) << 6) | (b[i++] & 63);
    else if (c >= 0xe0) c = ((c & 15) << 12) | ((b[i++] & 63) << 6) | (b[i++] & 63);
    else if (c >= 0xc0) c = ((c & 31) << 6) | (b[i++] & 63);
    s += String.fromCodePoint(c);
  }
  return s;
}

/**
 * Parse a web model file. Returns {header, tensors: {name: Float32Array}, name, classes,
 * config, lookaheadMs, visemeSet, features}. Throws an Error naming `where` and the fault.
 */
export function parseModel(buffer, where = "model") {
  const bytes = buffer instanceof ArrayBuffer ? new Uint8Array(buffer)
    : new Uint8Array(buffer.buffer, buffer.byteOffset, buffer.byteLength);
  if (bytes.length < 8 || String.fromCharCode(...bytes.subarray(0, 4)) !== MAGIC)
    throw new Error(`${where}: not an avalips web model (no AVLW header)`);
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const n = view.getUint32(4, true);
  if (8 + n > bytes.length) throw new Error(`${where}: truncated header`);
  let header;
  try {
    header = JSON.parse(utf8(bytes.subarray(8, 8 + n)));
  } catch (e) {
    throw new Error(`${where}: unreadable header (${e.message})`);
  }
  if (header.format !== FORMAT) throw new Error(`${where}: format ${header.format}, expected ${FORMAT}`);
  if (header.version > VERSION)
    throw new Error(`${where}: version ${header.version} is newer than this package reads (${VERSION})`);
  const base = 8 + n;
  const tensors = {};
  for (const [name, t] of Object.entries(header.tensors)) {
    const count = t.shape.reduce((a, b) => a * b, 1);
    const size = t.dtype === "float16" ? 2 : 4;
    const start = base + t.offset;
    if (start + count * size > bytes.length) throw new Error(`${where}: tensor ${name} is truncated`);
    const out = new Float32Array(count);
    const at = bytes.byteOffset + start;
    // typed-array views where aligned (the converter aligns every tensor to 8 bytes; every
    // browser is little-endian), DataView reads otherwise
    if (t.dtype === "float16") {
      const table = halfTable();
      if (at % 2 === 0) {
        const h = new Uint16Array(bytes.buffer, at, count);
        for (let i = 0; i < count; i++) out[i] = table[h[i]];
      } else {
        for (let i = 0; i < count; i++) out[i] = table[view.getUint16(start + 2 * i, true)];
      }
    } else if (t.dtype === "float32") {
      if (at % 4 === 0) out.set(new Float32Array(bytes.buffer, at, count));
      else for (let i = 0; i < count; i++) out[i] = view.getFloat32(start + 4 * i, true);
    } else {
      throw new Error(`${where}: tensor ${name} has dtype ${t.dtype}`);
    }
    for (let i = 0; i < count; i++)
      if (!Number.isFinite(out[i])) throw new Error(`${where}: tensor ${name} is not finite`);
    tensors[name] = out;
  }
  return {
    header,
    tensors,
    name: header.name,
    classes: header.classes,
    config: header.model,
    lookaheadMs: header.lookahead_ms,
    visemeSet: header.viseme_set,
    features: header.features,
  };
}
