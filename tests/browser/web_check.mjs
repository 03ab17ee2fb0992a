// Drives Debian's chromium (headless) through avalips-web (js/) served by a static server;
// tests/test_web.py runs it and checks what it reports. Usage:
//   node web_check.mjs URL TASK OUT_DIR
// URL is the static server's root: /js/ is the package, /clips/ the clips (NAME.f32 mono
// float32 + NAME.json {sr}), /page.html the blank page. TASK is "match" (every clip offline,
// in 128-sample pushes and through an AudioWorklet in an OfflineAudioContext), "example" (the
// TalkingHead example page) or "viewer" (the no-server viewer at /site/). The benchmark's
// driver is bench/web_bench.mjs.
// Writes OUT_DIR/result.json.
import { readdirSync, readFileSync, writeFileSync } from "node:fs";
import { join } from "node:path";
import { chromium } from "playwright-core";

const [url, task, outDir, ...rest] = process.argv.slice(2);
const CHROMIUM = process.env.AVALIPS_CHROMIUM || "/usr/bin/chromium";
const args = [
  "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
  "--disable-background-networking", "--disable-component-update", "--disable-sync",
  "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
  "--autoplay-policy=no-user-gesture-required",
  "--use-fake-ui-for-media-stream", "--use-fake-device-for-media-stream",
];
if (rest[0]) args.push(`--use-file-for-fake-audio-capture=${rest[0]}`);

const result = { errors: [] };
const browser = await chromium.launch({ executablePath: CHROMIUM, args });
try {
  // the 3-D pages render in software (SwiftShader): a small viewport keeps frames coming on a
  // busy machine
  const small = task === "viewer" || task === "example";
  const context = await browser.newContext({ viewport: small ? { width: 480, height: 300 } : { width: 960, height: 600 } });
  await context.grantPermissions(["microphone"]);
  const page = await context.newPage();
  page.on("pageerror", (e) => result.errors.push(e.message));
  page.on("console", (m) => {
    if (m.type() === "error") result.errors.push(m.text());
  });
  page.on("requestfailed", (r) => result.errors.push(`request failed: ${r.url()}`));
  page.on("request", (r) => {
    if (!r.url().startsWith(url) && !/^(data|blob):/.test(r.url()))
      result.errors.push(`request outside the static server: ${r.url()}`);
  });
  if (task === "viewer") {
    await viewer(page);
  } else if (task === "example") {
    await example(page);
  } else {
    await page.goto(url + "page.html");
    Object.assign(result, await page.evaluate(match, { clips: JSON.parse(process.env.CLIPS || "[]") }));
  }
} catch (e) {
  result.errors.push(`driver: ${e.message}`);
} finally {
  await browser.close();
  writeFileSync(join(outDir, "result.json"), JSON.stringify(result));
}

// In the page: every clip four ways (offline, 128-sample pushes, the plain-JS network, the
// AudioWorklet); the weights come back as rows [index, time, ...weights].
async function match({ clips }) {
  const { createLipSync, createLipSyncNode } = await import("/js/index.js");
  const rows = (frames) => frames.map((f) => [f.index, f.time, ...f.weights]);
  const out = { clips: {} };
  const lips = await createLipSync();
  out.shapes = lips.shapes;
  out.network = lips.backend;
  const js = await createLipSync({ wasm: false });
  out.jsNetwork = js.backend;
  for (const name of clips) {
    const { sr } = await (await fetch(`/clips/${name}.json`)).json();
    const pcm = new Float32Array(await (await fetch(`/clips/${name}.f32`)).arrayBuffer());
    lips.reset();
    const offline = rows([...lips.push(pcm, sr), ...lips.flush()]);
    lips.reset();
    const quanta = [];
    for (let i = 0; i < pcm.length; i += 128) quanta.push(...lips.push(pcm.subarray(i, i + 128), sr));
    quanta.push(...lips.flush());
    js.reset();
    const plain = rows([...js.push(pcm, sr), ...js.flush()]);
    // the AudioWorklet, rendering the clip at its own rate
    const ctx = new OfflineAudioContext(1, pcm.length, sr);
    const got = [];
    const node = await createLipSyncNode(ctx, { onframe: (f) => got.push(f) });
    const buf = ctx.createBuffer(1, pcm.length, sr);
    buf.copyToChannel(pcm, 0);
    const src = ctx.createBufferSource();
    src.buffer = buf;
    src.connect(node.node);
    src.start();
    await ctx.startRendering();
    const late = (what) => new Promise((_, no) => setTimeout(() => no(new Error(`worklet: no ${what}`)), 60000));
    await Promise.race([node.flush(), late("flush")]);
    const stats = (await Promise.race([node.getStats(), late("stats")])).stats;
    out.clips[name] = { offline, quanta: rows(quanta), plain, worklet: rows(got), quantaSeen: stats.quanta };
  }
  return out;
}

// js/examples/talkinghead.html with the avatar from $GLB, the microphone (the fake device,
// playing the file given after OUT_DIR) for $SECONDS: the frames it got, what it applied.
async function example(page) {
  await page.goto(`${url}js/examples/talkinghead.html?avatar=/avatar/${encodeURIComponent(process.env.GLB_NAME)}`);
  await page.waitForFunction(() => /press Start/.test(document.getElementById("status").textContent), null, { timeout: 120000 });
  await page.evaluate(() => document.getElementById("start").click()); // no wait on a busy page
  await page.waitForFunction(() => window.avalipsExample.frames > 0, null, { timeout: 60000 });
  await page.waitForTimeout(Number(process.env.SECONDS || 4) * 1000);
  result.history = await page.evaluate(() => window.avalipsExample.history);
  result.applied = await page.evaluate(() => window.avalipsExample.weights);
  result.bound = await page.evaluate(() => window.avalipsExample.bound);
  result.frames = await page.evaluate(() => window.avalipsExample.frames);
  result.status = await page.evaluate(() => document.getElementById("status").textContent);
}

async function viewer(page) {
  await page.goto(url + "site/index.html");
  await page.waitForFunction(() => window.avalipsViewer && window.avalipsViewer.ready, null, { timeout: 120000 });
  result.initial = await page.evaluate(() => ({
    status: document.getElementById("status").textContent,
    shapes: window.avalipsViewer.state.shapes,
    bound: window.avalipsViewer.state.bound,
  }));
  // a speech file through the drop handler's path, played in sync
  await page.setInputFiles("#audio-file", process.env.AUDIO);
  await page.waitForFunction(() => window.avalipsViewer.state.mode === "file", null, { timeout: 60000 });
  await page.waitForFunction(() => {
    const h = window.avalipsViewer.state.history;
    return h.length && h[h.length - 1].heard > window.avalipsViewer.playbackDuration() + 0.1;
  }, null, { timeout: 180000 });
  result.file = await page.evaluate(() => ({
    history: window.avalipsViewer.state.history,
    frames: window.avalipsViewer.state.framesReceived,
    duration: window.avalipsViewer.playbackDuration(),
  }));
  await page.screenshot({ path: join(outDir, "standalone.png") });
  // the microphone (chromium's fake device), through the AudioWorklet
  const before = await page.evaluate(() => window.avalipsViewer.state.framesReceived);
  await page.click("#mic");
  await page.waitForFunction((n) => window.avalipsViewer.state.framesReceived > n + 25, before, { timeout: 60000 });
  result.mic = await page.evaluate(() => ({
    mode: window.avalipsViewer.state.mode,
    status: document.getElementById("status").textContent,
  }));
  await page.click("#mic");
  if (process.env.GLB) {
    await page.setInputFiles("#glb-file", process.env.GLB);
    await page.waitForFunction(() => /\.glb: \d+ meshes/.test(document.getElementById("status").textContent), null, { timeout: 60000 });
    result.glb = await page.evaluate(() => ({ bound: window.avalipsViewer.state.bound }));
  }
}
