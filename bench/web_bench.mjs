// Drives Debian's chromium (headless) through bench/bench_web.py's browser figures (issue 18):
//   node bench/web_bench.mjs URL TASK OUT_DIR
// URL is a static server's root: /js/ the package, /clips/ the clips (NAME.f32 mono float32 +
// NAME.json {sr}), /peers/ the browser peers (npm), /page.html a blank page. TASK:
// - "bench": speed (offline, 128-sample pushes, the AudioWorklet in an OfflineAudioContext),
//   real time (the AudioWorklet in a running AudioContext: time per process() call against
//   the render quantum and Chromium's own underrun count), cold start; the peers' speed the
//   same ways;
// - "peers": every clip of $CLIPS through avalips-web, @met4citizen/headaudio and wlipsync (a
//   profile calibrated first from $CALIBRATION), their outputs over time, for lip error.
// Writes OUT_DIR/result.json.
import { readdirSync, readFileSync, writeFileSync } from "node:fs";
import { join } from "node:path";
import { chromium } from "../tests/browser/node_modules/playwright-core/index.mjs";

const [url, task, outDir] = process.argv.slice(2);
const CHROMIUM = process.env.AVALIPS_CHROMIUM || "/usr/bin/chromium";
const args = [
  "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
  "--disable-background-networking", "--disable-component-update", "--disable-sync",
  "--autoplay-policy=no-user-gesture-required",
];
const result = { errors: [] };
const browser = await chromium.launch({ executablePath: CHROMIUM, args });
try {
  const page = await (await browser.newContext()).newPage();
  page.on("pageerror", (e) => result.errors.push(e.message));
  page.on("console", (m) => {
    if (m.type() === "error") result.errors.push(m.text());
  });
  page.on("requestfailed", (r) => result.errors.push(`request failed: ${r.url()}`));
  await page.goto(url + "page.html");
  if (task === "peers") await peersDriver(page);
  else if (task === "realtime") await realtimeDriver(page);
  else await benchDriver(page);
} catch (e) {
  result.errors.push(`driver: ${e.message}`);
} finally {
  await browser.close();
  writeFileSync(join(outDir, "result.json"), JSON.stringify(result));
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
    // a clip played reps times through node in the OfflineAudioContext ctx: rendering's ms
    window.renderRepeated = async (ctx, node, pcm, reps) => {
      const buf = ctx.createBuffer(1, pcm.length * reps, ctx.sampleRate);
      for (let k = 0; k < reps; k++) buf.copyToChannel(pcm, 0, k * pcm.length);
      const src = ctx.createBufferSource();
      src.buffer = buf;
      src.connect(node);
      src.start();
      const t = performance.now();
      await ctx.startRendering();
      return performance.now() - t;
    };
    // wlipsync's speed does not depend on its templates: uLipSync's default profile settings
    // with made-up ones (bench/web_peers.py calibrates a real profile for its lip error)
    window.wlipsyncProfile = () => {
      let seed = 1;
      const rnd = () => ((seed = (seed * 16807) % 2147483647) / 2147483647) * 40 - 20;
      return {
        targetSampleRate: 16000, sampleCount: 1024, melFilterBankChannels: 30, compareMethod: 2,
        mfccNum: 12, mfccDataCount: 1, useStandardization: false,
        mfccs: ["A", "I", "U", "E", "O", "-"].map((n) => ({
          name: n, mfccCalibrationDataList: [{ array: Array.from({ length: 12 }, rnd) }],
        })),
      };
    };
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
  const workletRender = async ({ name, reps }) => {
    const { sr, pcm } = window.clips[name];
    const ctx = new OfflineAudioContext(1, pcm.length * reps, sr);
    let n = 0;
    const node = await window.mod.createLipSyncNode(ctx, { onframe: () => n++ });
    const renderMs = await window.renderRepeated(ctx, node.node, pcm, reps);
    const stats = (await node.getStats()).stats;
    return { clip: name, seconds: (pcm.length * reps) / sr, renderMs, frames: n, ...stats };
  };
  result.worklet = await timed(page, workletRender, { name: clips[clips.length - 1], reps: 4 });
  // four times longer: the difference is the worklet once its code is compiled and warm
  // (every OfflineAudioContext has a fresh worklet scope, whose first seconds run colder)
  result.workletLong = await timed(page, workletRender, { name: clips[clips.length - 1], reps: 16 });
  // the floor of that measure: an AudioWorklet that does nothing, the same way
  result.emptyWorklet = await timed(page, async (name) => {
    const { sr, pcm } = window.clips[name];
    const reps = 4;
    const ctx = new OfflineAudioContext(1, pcm.length * reps, sr);
    const code = "registerProcessor('noop', class extends AudioWorkletProcessor { process() { return true; } });";
    await ctx.audioWorklet.addModule(URL.createObjectURL(new Blob([code], { type: "text/javascript" })));
    const node = new AudioWorkletNode(ctx, "noop");
    node.connect(ctx.destination);
    return { seconds: (pcm.length * reps) / sr, renderMs: await window.renderRepeated(ctx, node, pcm, reps) };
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
      const renderMs = await window.renderRepeated(ctx, node, pcm, reps);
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
      const node = await createWLipSyncNode(ctx, window.wlipsyncProfile());
      let messages = 0;
      node.port.addEventListener("message", () => messages++);
      const renderMs = await window.renderRepeated(ctx, node, pcm, reps);
      await new Promise((r) => setTimeout(r, 300));
      return { clip: name, seconds: (pcm.length * reps) / sr, renderMs, messages };
    }, clips[clips.length - 1]);
  result.realtime = await realtime(page);
}


// ---------------------------------------------------------------- real time

// The AudioWorklet in a running AudioContext at 48 kHz, fed by a looping AudioBufferSource
// (128-sample render quanta), for $LIVE_S seconds: the time of each process() call (Date.now
// in the worklet: 1 ms steps) against the quantum's 2.67 ms, and Chromium's own account of the
// output (AudioContext.playbackStats: underruns, i.e. audible glitches), sampled every
// second. The same for an empty worklet (the machine's floor) and for the peers' worklets.
async function realtime(page, kinds = null) {
  const seconds = Number(process.env.LIVE_S || 20);
  if (!kinds) {
    kinds = ["avalips", "empty"];
    if (process.env.HEADAUDIO) kinds.push("headaudio");
    if (process.env.WLIPSYNC) kinds.push("wlipsync");
  }
  const out = {};
  for (const kind of kinds) {
    const load = readFileSync("/proc/loadavg", "latin1").split(" ")[0];
    out[kind] = {
      ...(await page.evaluate(liveRun, { kind, name: process.env.LIVE_CLIP, seconds })),
      load: Number(load),
    };
  }
  return out;
}

// The "realtime" task: only those runs, $REPS times over, avalips-web and the empty worklet
// by turns (in a fresh AudioContext each, so a fresh worklet scope: every run is a cold start)
async function realtimeDriver(page) {
  await page.evaluate(async (name) => {
    window.mod = await import("/js/index.js");
    const meta = await (await fetch(`/clips/${name}.json`)).json();
    const pcm = new Float32Array(await (await fetch(`/clips/${name}.f32`)).arrayBuffer());
    window.clips = { [name]: { sr: meta.sr, pcm } };
  }, process.env.LIVE_CLIP);
  result.realtimeRuns = [];
  for (let r = 0; r < Number(process.env.REPS || 5); r++)
    result.realtimeRuns.push(await realtime(page, ["avalips", "empty"]));
}

async function liveRun({ kind, name, seconds }) {
  const { sr, pcm } = window.clips[name];
  const ctx = new AudioContext({ sampleRate: sr, latencyHint: "interactive" });
  await ctx.resume();
  const ps = () => ctx.playbackStats.toJSON();
  // the context plays silence for a second first: its own start-up is not the node's
  await new Promise((r) => setTimeout(r, 1000));
  const startup = ps().underrunEvents;
  const s0 = ps(), t0 = ctx.currentTime, w0 = performance.now();
  // from here on the count is the node's: its creation (module, processor) and its running
  let node, stats = async () => null, frames = 0;
  if (kind === "avalips") {
    const h = await window.mod.createLipSyncNode(ctx, { onframe: () => frames++ });
    node = h.node;
    stats = async () => (await h.getStats()).stats;
  } else if (kind === "empty") {
    const code = "registerProcessor('noop', class extends AudioWorkletProcessor { process() { return true; } });";
    await ctx.audioWorklet.addModule(URL.createObjectURL(new Blob([code], { type: "text/javascript" })));
    node = new AudioWorkletNode(ctx, "noop");
    node.connect(ctx.destination);
  } else if (kind === "headaudio") {
    const { HeadAudio } = await import("/peers/headaudio/modules/headaudio.mjs");
    await ctx.audioWorklet.addModule("/peers/headaudio/modules/headworklet.mjs");
    node = new HeadAudio(ctx, { processorOptions: {} });
    await node.loadModel("/peers/headaudio/dist/model-en-mixed.bin");
    node.onvalue = () => frames++;
    const tick = setInterval(() => node.update(16), 16); // an animation loop's calls
    ctx.addEventListener("statechange", () => ctx.state === "closed" && clearInterval(tick));
  } else {
    const { createWLipSyncNode } = await import("/peers/wlipsync/dist/wlipsync-single.js");
    node = await createWLipSyncNode(ctx, window.wlipsyncProfile());
    node.port.addEventListener("message", () => frames++);
  }
  const createMs = performance.now() - w0;
  const buf = ctx.createBuffer(1, pcm.length, sr);
  buf.copyToChannel(pcm, 0);
  const src = new AudioBufferSourceNode(ctx, { buffer: buf, loop: true });
  src.connect(node);
  src.start();
  // the count every 100 ms (playbackStats refreshes about once a second: the times are
  // when the count was seen to grow, not when the glitch happened)
  const underruns = [], seen = [];
  let last = 0;
  for (let k = 1; k <= seconds * 10; k++) {
    await new Promise((r) => setTimeout(r, Math.max(0, w0 + k * 100 - performance.now())));
    const n = ps().underrunEvents - s0.underrunEvents;
    if (n !== last) seen.push([+(k / 10).toFixed(1), n - last]);
    last = n;
    if (k % 10 === 0) underruns.push(n);
  }
  const s1 = ps();
  const audioS = ctx.currentTime - t0, wallS = (performance.now() - w0) / 1000;
  const worklet = await stats();
  await ctx.close();
  return {
    kind, clip: name, sampleRate: sr, seconds, audioS, wallS, frames, worklet, createMs,
    startupUnderruns: startup,
    underrunEvents: s1.underrunEvents - s0.underrunEvents,
    underrunS: s1.underrunDuration - s0.underrunDuration,
    totalS: s1.totalDuration - s0.totalDuration,
    underrunsBySecond: underruns, underrunsSeenAt: seen,
    baseLatency: ctx.baseLatency, outputLatency: ctx.outputLatency,
    averageLatency: s1.averageLatency, maximumLatency: s1.maximumLatency,
  };
}

// ---------------------------------------------------------------- peers on many clips

// $PEERS_INDEX (a JSON file under /clips/): {native: [name...] (avalips-web, each clip at its
// own rate), chunks: [{name, sr, clips: [[name, t0, t1]...]}] (the peers: the clips one after
// another with silence between, 16 kHz), calibration: [[chunk, t0, t1, class]...] (wlipsync's
// profile: uLipSync's calibration, wlipsync's own MFCC of those stretches)}.
async function peersDriver(page) {
  const index = process.env.PEERS_INDEX;
  await page.evaluate(setupPeers, index);
  result.calibration = await page.evaluate(calibrateWlipsync);
  result.avalips = {};
  const { native, chunks } = JSON.parse(readFileSync(join(process.env.CLIPS_DIR, index), "utf8"));
  for (let i = 0; i < native.length; i += 20)
    Object.assign(result.avalips, await page.evaluate(avalipsClips, native.slice(i, i + 20)));
  result.headaudio = {};
  result.wlipsync = {};
  for (const chunk of chunks) {
    result.headaudio[chunk.name] = await page.evaluate(headaudioChunk, chunk.name);
    result.wlipsync[chunk.name] = await page.evaluate(wlipsyncChunk, chunk.name);
  }
}

async function setupPeers(index) {
  window.mod = await import("/js/index.js");
  window.index = await (await fetch(`/clips/${index}`)).json();
  window.audio = async (name) => {
    const { sr } = await (await fetch(`/clips/${name}.json`)).json();
    return { sr, pcm: new Float32Array(await (await fetch(`/clips/${name}.f32`)).arrayBuffer()) };
  };
  // one OfflineAudioContext over a chunk, through the node makeNode(ctx) returns
  window.renderChunk = async (name, makeNode) => {
    const { sr, pcm } = await window.audio(name);
    const ctx = new OfflineAudioContext(1, pcm.length, sr);
    const node = await makeNode(ctx);
    const buf = ctx.createBuffer(1, pcm.length, sr);
    buf.copyToChannel(pcm, 0);
    const src = ctx.createBufferSource();
    src.buffer = buf;
    src.connect(node);
    src.start();
    await ctx.startRendering();
    await new Promise((r) => setTimeout(r, 500)); // the last messages
    return sr;
  };
}

async function avalipsClips(names) {
  const lips = await window.mod.createLipSync();
  const out = {};
  for (const name of names) {
    const { sr, pcm } = await window.audio(name);
    lips.reset();
    const frames = [...lips.push(pcm, sr), ...lips.flush()];
    out[name] = { shapes: lips.shapes, rows: frames.map((f) => [f.time, ...Array.from(f.weights, (v) => +v.toFixed(6))]) };
  }
  return out;
}

// uLipSync's calibration with wlipsync's own WebAssembly: its MFCC (12 coefficients of 1024
// samples at 16 kHz, 30 mel bands) at every 512-sample block whose window's centre lies in a
// stretch of the class; 32 of them per class, evenly spaced (uLipSync's mfccDataCount).
async function calibrateWlipsync() {
  const bytes = await (await fetch("/peers/wlipsync/dist/wlipsync.wasm")).arrayBuffer();
  const memory = new WebAssembly.Memory({ initial: 4 });
  const ex = (await WebAssembly.instantiate(bytes, { env: { memory } })).instance.exports;
  const settings = { targetSampleRate: 16000, sampleCount: 1024, melFilterBankChannels: 30, compareMethod: 2, useStandardization: false };
  const PER_CLASS = 32;
  const names = [...new Set(window.index.calibration.map((c) => c[3]))];
  const found = Object.fromEntries(names.map((n) => [n, []]));
  const byChunk = {};
  for (const c of window.index.calibration) (byChunk[c[0]] ||= []).push(c);
  for (const [chunk, stretches] of Object.entries(byChunk)) {
    const { sr, pcm } = await window.audio(chunk);
    ex.load_profile(16000, 1024, 30, 2, 1, 1, 0);
    ex.precompute_profile();
    ex.set_input(sr);
    const ring = new Float32Array(memory.buffer, ex.get_input_buffer(), ex.get_input_buffer_size());
    const mfcc = () => new Float32Array(memory.buffer, ex.mfccOut.value, 12);
    const half = 1024 / 16000 / 2;
    let at = 0, s = 0;
    stretches.sort((a, b) => a[1] - b[1]);
    for (let i = 0; i < pcm.length; i++) {
      ring[at] = pcm[i];
      at = (at + 1) % ring.length;
      if ((i + 1) % 512 === 0) {
        const centre = (i + 1) / sr - half;
        while (s < stretches.length && stretches[s][2] < centre) s++;
        if (s < stretches.length && stretches[s][1] <= centre) {
          ex.execute(at);
          found[stretches[s][3]].push(Array.from(mfcc()));
        }
      }
    }
  }
  const mfccs = names.map((name) => {
    const all = found[name];
    const pick = Array.from({ length: Math.min(PER_CLASS, all.length) }, (_, k) => all[Math.floor(((k + 0.5) * all.length) / PER_CLASS)]);
    return { name, mfccCalibrationDataList: pick.map((array) => ({ array })) };
  });
  window.profile = { ...settings, mfccNum: 12, mfccDataCount: PER_CLASS, mfccs };
  return { counts: Object.fromEntries(names.map((n) => [n, found[n].length])), profile: window.profile };
}

// headaudio's viseme events, then its own update() (the easing a render loop applies) run
// every 10 ms of audio time on them: rows [t, 15 values in its visemeNames order]
async function headaudioChunk(name) {
  const { HeadAudio } = await import("/peers/headaudio/modules/headaudio.mjs");
  const events = [];
  let node;
  await window.renderChunk(name, async (ctx) => {
    await ctx.audioWorklet.addModule("/peers/headaudio/modules/headworklet.mjs");
    node = new HeadAudio(ctx, { processorOptions: { visemeEventsEnabled: true } });
    await node.loadModel("/peers/headaudio/dist/model-en-mixed.bin");
    node.onviseme = (d) => events.push([d.t, d.viseme]);
    node.onended = (d) => events.push([d.t, -1]);
    await new Promise((r) => setTimeout(r, 300)); // the model reaches the worklet
    return node;
  });
  events.sort((a, b) => a[0] - b[0]);
  const SIL = 14;
  const values = new Array(node.nVisemes).fill(0);
  node.onvalue = (key, v) => (values[node.visemeNames.indexOf(key)] = v);
  node.visemeAlphas.fill(0);
  node.visemeActive = -1;
  const rows = [];
  const end = events.length ? events[events.length - 1][0] + 2 : 0;
  let step = 0;
  for (let k = 0, e = 0; k * 0.01 < end; k++) {
    const t = k * 0.01;
    while (e < events.length && events[e][0] <= t) {
      const v = events[e++][1];
      node.visemeActive = v === SIL ? -1 : v;
    }
    node.update(10);
    if (++step % 2 === 0) rows.push([+t.toFixed(3), ...values.map((v) => +v.toFixed(5))]);
  }
  return { names: node.visemeNames, events: events.length, rows };
}

// wlipsync's node on the calibrated profile: after each of its messages, its smoothed
// weights times its volume (what drives a face), at the centre of the window it analysed
async function wlipsyncChunk(name) {
  const { createWLipSyncNode } = await import("/peers/wlipsync/dist/wlipsync-single.js");
  const rows = [];
  let node, sr;
  sr = await window.renderChunk(name, async (ctx) => {
    node = await createWLipSyncNode(ctx, window.profile);
    node.port.addEventListener("message", (e) => {
      const t = e.data.timestamp + 128 / ctx.sampleRate - 1024 / 16000 / 2;
      rows.push([+t.toFixed(4), ...Object.values(node.weights).map((w) => +(w * node.volume).toFixed(5))]);
    });
    return node;
  });
  return { names: Object.keys(node.weights), rows, sampleRate: sr };
}
