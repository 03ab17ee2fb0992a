// Drives Debian's chromium (headless) through avalips-web (js/) served by a static server;
// tests/test_web.py and bench/bench_web.py run it and check what it reports. Usage:
//   node web_check.mjs URL TASK OUT_DIR
// URL is the static server's root: /js/ is the package, /clips/ the clips (NAME.f32 mono
// float32 + NAME.json {sr}), /page.html the blank page. TASK is "match" (every clip offline,
// in 128-sample pushes and through an AudioWorklet in an OfflineAudioContext), "bench" (the
// figures of bench/bench_web.py), or "viewer" (the no-server viewer at /site/).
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
  } else if (task === "bench") {
    await page.goto(url + "page.html");
    await benchDriver(page);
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

// CPU seconds of chromium's renderer processes (the page's main thread and its audio
// thread live there): the machine is shared, so speed is CPU time, not only wall time.
function rendererCpu() {
  const ticks = new Map(); // pid -> utime + stime
  for (const pid of readdirSync("/proc")) {
    if (!/^\d+$/.test(pid)) continue;
    try {
      if (!readFileSync(`/proc/${pid}/cmdline`, "latin1").includes("--type=renderer")) continue;
      const f = readFileSync(`/proc/${pid}/stat`, "latin1").split(") ")[1].split(" ");
      ticks.set(pid, Number(f[11]) + Number(f[12]));
    } catch {
      /* gone */
    }
  }
  return ticks;
}

// CPU seconds between two readings, over the renderers alive at both
function cpuSince(before) {
  let t = 0;
  for (const [pid, v] of rendererCpu()) if (before.has(pid)) t += v - before.get(pid);
  return t / 100; // USER_HZ
}

async function timed(page, fn, arg) {
  const c0 = rendererCpu();
  const out = await page.evaluate(fn, arg);
  return { ...out, cpuS: cpuSince(c0) };
}

// The benchmark figures (bench/bench_web.py says what each one means), one phase per
// page.evaluate so that each phase's renderer CPU time can be read around it.
async function benchDriver(page) {
  const clips = JSON.parse(process.env.CLIPS || "[]");
  result.cold = await page.evaluate(async () => {
    const t0 = performance.now();
    const mod = await import("/js/index.js");
    const lips = await mod.createLipSync();
    const loadMs = performance.now() - t0;
    const pcm = new Float32Array(48000 * 0.4); // silence at 48 kHz, in render quanta
    let firstFrameMs = null;
    const t1 = performance.now();
    for (let i = 0; i < pcm.length && firstFrameMs === null; i += 128)
      if (lips.push(pcm.subarray(i, i + 128), 48000).length) firstFrameMs = performance.now() - t1;
    window.mod = mod;
    window.clips = {};
    return { loadMs, firstFrameMs, totalMs: performance.now() - t0 };
  });
  await page.evaluate(async (clips) => {
    for (const name of clips) {
      const meta = await (await fetch(`/clips/${name}.json`)).json();
      const pcm = new Float32Array(await (await fetch(`/clips/${name}.f32`)).arrayBuffer());
      window.clips[name] = { sr: meta.sr, pcm };
    }
    window.lipsBy = { true: await window.mod.createLipSync(), false: await window.mod.createLipSync({ wasm: false }) };
  }, clips);
  result.clips = {};
  for (const wasm of [true, false]) {
    for (const name of clips) {
      const reps = 3;
      const off = await timed(page, ({ name, wasm, reps }) => {
        const lips = window.lipsBy[wasm], { sr, pcm } = window.clips[name];
        let best = Infinity, frames = 0;
        for (let k = 0; k < reps; k++) {
          lips.reset();
          const t = performance.now();
          frames = lips.push(pcm, sr).length + lips.flush().length;
          best = Math.min(best, performance.now() - t);
        }
        return { kind: lips.backend, offlineMs: best, frames, seconds: pcm.length / sr };
      }, { name, wasm, reps });
      const live = await timed(page, ({ name, wasm }) => {
        const lips = window.lipsBy[wasm], { sr, pcm } = window.clips[name];
        lips.reset();
        const times = [], perFrame = [];
        let frames = 0;
        for (let i = 0; i < pcm.length; i += 128) {
          const t = performance.now();
          const f = lips.push(pcm.subarray(i, i + 128), sr);
          const dt = performance.now() - t;
          times.push(dt);
          frames += f.length;
          if (f.length) perFrame.push(dt / f.length);
        }
        frames += lips.flush().length;
        times.sort((a, b) => a - b);
        perFrame.sort((a, b) => a - b);
        const budget = (128 / sr) * 1000;
        return {
          frames, quanta: times.length, quantumBudgetMs: budget, quantumMaxMs: times[times.length - 1],
          quantaOver: times.filter((t) => t > budget).length,
          frameMedianMs: perFrame[Math.floor(perFrame.length / 2)],
          frameP99Ms: perFrame[Math.floor(perFrame.length * 0.99)],
        };
      }, { name, wasm });
      result.clips[`${name}:${off.kind}`] = {
        ...off, offlineCpuS: off.cpuS / reps, ...live, streamCpuS: live.cpuS,
      };
    }
  }
  // the AudioWorklet on the last clip (the live-rate one), 4 times over, in an
  // OfflineAudioContext: render time against audio time
  result.worklet = await timed(page, async (name) => {
    const { sr, pcm } = window.clips[name];
    const reps = 4;
    const ctx = new OfflineAudioContext(1, pcm.length * reps, sr);
    let n = 0;
    const node = await window.mod.createLipSyncNode(ctx, { onframe: () => n++ });
    const buf = ctx.createBuffer(1, pcm.length * reps, sr);
    for (let k = 0; k < reps; k++) buf.copyToChannel(pcm, 0, k * pcm.length);
    const src = ctx.createBufferSource();
    src.buffer = buf;
    src.connect(node.node);
    src.start();
    const t = performance.now();
    await ctx.startRendering();
    const renderMs = performance.now() - t;
    const stats = (await node.getStats()).stats;
    return { clip: name, seconds: (pcm.length * reps) / sr, renderMs, frames: n, ...stats };
  }, clips[clips.length - 1]);
  // the floor of that measure: an AudioWorklet that does nothing, the same way
  result.emptyWorklet = await timed(page, async (name) => {
    const { sr, pcm } = window.clips[name];
    const reps = 4;
    const ctx = new OfflineAudioContext(1, pcm.length * reps, sr);
    const code = "registerProcessor('noop', class extends AudioWorkletProcessor { process() { return true; } });";
    await ctx.audioWorklet.addModule(URL.createObjectURL(new Blob([code], { type: "text/javascript" })));
    const node = new AudioWorkletNode(ctx, "noop");
    node.connect(ctx.destination);
    const buf = ctx.createBuffer(1, pcm.length * reps, sr);
    for (let k = 0; k < reps; k++) buf.copyToChannel(pcm, 0, k * pcm.length);
    const src = ctx.createBufferSource();
    src.buffer = buf;
    src.connect(node);
    src.start();
    const t = performance.now();
    await ctx.startRendering();
    return { seconds: (pcm.length * reps) / sr, renderMs: performance.now() - t };
  }, clips[clips.length - 1]);
  // a peer on the same clip the same way: @met4citizen/headaudio (its worklet, its model),
  // served at /peers/headaudio/ when bench/bench_web.py installed it
  if (process.env.HEADAUDIO)
    result.headaudio = await timed(page, async (name) => {
      const { HeadAudio } = await import("/peers/headaudio/modules/headaudio.mjs");
      const { sr, pcm } = window.clips[name];
      const reps = 4;
      const ctx = new OfflineAudioContext(1, pcm.length * reps, sr);
      await ctx.audioWorklet.addModule("/peers/headaudio/modules/headworklet.mjs");
      const node = new HeadAudio(ctx, { processorOptions: { visemeEventsEnabled: true } });
      await node.loadModel("/peers/headaudio/dist/model-en-mixed.bin");
      let visemes = 0;
      node.onviseme = () => visemes++;
      await new Promise((r) => setTimeout(r, 300)); // the model message reaches the worklet
      const buf = ctx.createBuffer(1, pcm.length * reps, sr);
      for (let k = 0; k < reps; k++) buf.copyToChannel(pcm, 0, k * pcm.length);
      const src = ctx.createBufferSource();
      src.buffer = buf;
      src.connect(node);
      src.start();
      const t = performance.now();
      await ctx.startRendering();
      const renderMs = performance.now() - t;
      await new Promise((r) => setTimeout(r, 300)); // its last events
      return { clip: name, seconds: (pcm.length * reps) / sr, renderMs, visemes };
    }, clips[clips.length - 1]);
  // wlipsync: its package ships no profile (uLipSync's templates are made in Unity), so it
  // runs on uLipSync's default profile settings with made-up templates: its speed only
  if (process.env.WLIPSYNC)
    result.wlipsync = await timed(page, async (name) => {
      const { createWLipSyncNode } = await import("/peers/wlipsync/dist/wlipsync-single.js");
      const { sr, pcm } = window.clips[name];
      const reps = 4;
      const ctx = new OfflineAudioContext(1, pcm.length * reps, sr);
      let seed = 1;
      const rnd = () => ((seed = (seed * 16807) % 2147483647) / 2147483647) * 40 - 20;
      const profile = {
        targetSampleRate: 16000, sampleCount: 1024, melFilterBankChannels: 30, compareMethod: 2,
        mfccNum: 12, mfccDataCount: 1, useStandardization: false,
        mfccs: ["A", "I", "U", "E", "O", "-"].map((n) => ({
          name: n, mfccCalibrationDataList: [{ array: Array.from({ length: 12 }, rnd) }],
        })),
      };
      const node = await createWLipSyncNode(ctx, profile);
      let messages = 0;
      node.port.addEventListener("message", () => messages++);
      const buf = ctx.createBuffer(1, pcm.length * reps, sr);
      for (let k = 0; k < reps; k++) buf.copyToChannel(pcm, 0, k * pcm.length);
      const src = ctx.createBufferSource();
      src.buffer = buf;
      src.connect(node);
      src.start();
      const t = performance.now();
      await ctx.startRendering();
      const renderMs = performance.now() - t;
      await new Promise((r) => setTimeout(r, 300));
      return { clip: name, seconds: (pcm.length * reps) / sr, renderMs, messages };
    }, clips[clips.length - 1]);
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
