// Drives Debian's chromium (headless) through the avalips viewer; tests/test_browser.py runs
// it against `avalips serve` and checks what it reports. Usage:
//   node viewer_check.mjs URL AUDIO GLB OUT_DIR
// Writes OUT_DIR/result.json (what the page did) and OUT_DIR/viewer.png (mid-speech).
import { writeFileSync } from "node:fs";
import { join } from "node:path";
import { chromium } from "playwright-core";

const [url, audioPath, glbPath, outDir] = process.argv.slice(2);
const CHROMIUM = process.env.AVALIPS_CHROMIUM || "/usr/bin/chromium";
const args = [
  "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
  "--disable-background-networking", "--disable-component-update", "--disable-sync",
  // WebGL without a GPU: ANGLE on SwiftShader (software)
  "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
  // audio and a fake microphone without a user gesture or a device
  "--autoplay-policy=no-user-gesture-required",
  "--use-fake-ui-for-media-stream", "--use-fake-device-for-media-stream",
];

const result = { errors: [], phases: {} };
const T0 = Date.now();
const phase = (name) => (result.phases[name] = (Date.now() - T0) / 1000);
const browser = await chromium.launch({ executablePath: CHROMIUM, args });
let page = null;
try {
  const context = await browser.newContext({ viewport: { width: 960, height: 600 } });
  await context.grantPermissions(["microphone"]);
  page = await context.newPage();
  page.on("pageerror", (e) => result.errors.push(e.message));
  page.on("console", (m) => {
    if (m.type() === "error") result.errors.push(m.text());
  });
  page.on("requestfailed", (r) => result.errors.push(`request failed: ${r.url()}`));
  page.on("request", (r) => {
    if (!r.url().startsWith(url) && !r.url().startsWith("data:") && !r.url().startsWith("blob:"))
      result.errors.push(`request outside the server: ${r.url()}`);
  });

  await page.goto(url);
  await page.waitForFunction(() => window.avalipsViewer && window.avalipsViewer.ready, null, { timeout: 60000 });
  phase("loaded");
  result.initial = await page.evaluate(() => ({
    status: document.getElementById("status").textContent,
    shapes: window.avalipsViewer.state.shapes,
    bound: [...window.avalipsViewer.state.bindings].filter(([, h]) => h.length).map(([n]) => n),
  }));

  // 1. an audio file, through the same handler as a drop
  await page.setInputFiles("#audio-file", audioPath);
  await page.waitForFunction(() => window.avalipsViewer.state.mode === "file", null, { timeout: 30000 });
  await page.waitForFunction(() => {
    const h = window.avalipsViewer.state.history;
    return h.length && h[h.length - 1].heard > 2.6;
  }, null, { timeout: 60000 });
  await page.screenshot({ path: join(outDir, "viewer.png") });
  await page.waitForFunction(() => {
    const h = window.avalipsViewer.state.history;
    return h.length && h[h.length - 1].heard > window.avalipsViewer.playbackDuration() + 0.1;
  }, null, { timeout: 120000 });
  result.file = await page.evaluate(() => {
    const s = window.avalipsViewer.state;
    return {
      history: s.history,
      frames: s.framesReceived,
      latency: s.latency,
      latencyText: document.getElementById("latency").textContent,
      duration: window.avalipsViewer.playbackDuration(),
      bars: [...document.querySelectorAll("#bars .bar")].length,
    };
  });

  phase("file");
  // 2. the microphone (chromium's fake device: a beep), streamed live
  const before = await page.evaluate(() => window.avalipsViewer.state.framesReceived);
  await page.click("#mic");
  await page.waitForFunction((n) => window.avalipsViewer.state.framesReceived > n + 25, before, { timeout: 30000 });
  result.mic = await page.evaluate(() => ({
    mode: window.avalipsViewer.state.mode,
    status: document.getElementById("status").textContent,
    latency: window.avalipsViewer.state.latency,
  }));
  await page.click("#mic");
  phase("mic");

  // 3. a user's own .glb
  await page.setInputFiles("#glb-file", glbPath);
  await page.waitForFunction(() => /\.glb: \d+ meshes/.test(document.getElementById("status").textContent), null, { timeout: 60000 });
  result.glb = await page.evaluate(() => ({
    status: document.getElementById("status").textContent,
    bound: [...window.avalipsViewer.state.bindings].filter(([, h]) => h.length).map(([n]) => n),
  }));
  await page.screenshot({ path: join(outDir, "viewer_glb.png") });
  phase("glb");
} catch (e) {
  // what the page said when it gave up: a wait that timed out shows only its timeout
  const shown = page ? await page.evaluate(() => document.getElementById("status").textContent).catch(() => "?") : "?";
  result.errors.push(`driver: ${e.message} (status: ${shown}; last phase: ${Object.keys(result.phases).pop()})`);
} finally {
  await browser.close();
  writeFileSync(join(outDir, "result.json"), JSON.stringify(result));
}
