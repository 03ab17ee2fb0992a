// avalips-web under Node (no browser): each MODEL file against the clips, every frame's
// weights, for tests/test_web.py. Usage: node node_check.mjs OUT.json CLIPS_DIR MODEL...
// Each clip: CLIPS_DIR/NAME.f32 (mono float32) and NAME.json {sr}; pushed in 128-sample
// quanta through the WebAssembly and the plain-JS paths.
import { readFileSync, readdirSync, writeFileSync } from "node:fs";
import { join } from "node:path";
import { LipSync, parseModel } from "../../js/index.js";

const [out, dir, ...models] = process.argv.slice(2);
const result = {};
for (const path of models) {
  const model = parseModel(readFileSync(path), path);
  for (const file of readdirSync(dir).filter((f) => f.endsWith(".json")).sort()) {
    const name = file.slice(0, -5);
    const { sr } = JSON.parse(readFileSync(join(dir, file), "utf8"));
    const b = readFileSync(join(dir, `${name}.f32`));
    const pcm = new Float32Array(b.buffer.slice(b.byteOffset, b.byteOffset + b.byteLength));
    for (const wasm of [true, false]) {
      const lips = new LipSync(model, { wasm });
      const frames = [];
      for (let i = 0; i < pcm.length; i += 128) frames.push(...lips.push(pcm.subarray(i, i + 128), sr));
      frames.push(...lips.flush());
      result[`${path}|${name}|${lips.backend}`] = {
        shapes: lips.shapes,
        lookaheadMs: lips.lookaheadMs,
        rows: frames.map((f) => [f.index, ...f.weights]),
      };
    }
  }
}
writeFileSync(out, JSON.stringify(result));
