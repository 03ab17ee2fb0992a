// The viewer against `avalips serve --token`: the page asks for the token, keeps it in a
// cookie, and no request carries it in its URL. tests/test_browser.py runs it. Usage:
//   node token_check.mjs URL TOKEN OUT_DIR      (writes OUT_DIR/token.json)
import { writeFileSync } from "node:fs";
import { join } from "node:path";
import { chromium } from "playwright-core";

const [url, token, outDir] = process.argv.slice(2);
const CHROMIUM = process.env.AVALIPS_CHROMIUM || "/usr/bin/chromium";
const args = [
  "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
  "--disable-background-networking", "--disable-component-update", "--disable-sync",
  "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
];

const result = { errors: [], urls: [], statuses: {} };
const browser = await chromium.launch({ executablePath: CHROMIUM, args });
try {
  const context = await browser.newContext({ viewport: { width: 960, height: 600 } });
  const page = await context.newPage();
  page.on("pageerror", (e) => result.errors.push(e.message));
  page.on("request", (r) => result.urls.push(r.url()));
  page.on("requestfailed", (r) => result.errors.push(`request failed: ${r.url()}`));
  page.on("response", (r) => (result.statuses[new URL(r.url()).pathname] = r.status()));
  // an old link with ?token=: the page moves it into the cookie and out of the address bar
  await page.goto(`${url}?token=wrong`);
  await page.waitForSelector("#token-form:not([hidden])", { timeout: 60000 });
  result.addressAfterOldLink = page.url();
  result.asked = await page.evaluate(() => document.getElementById("status").textContent);
  await page.fill("#token", token);
  await page.click("#token-form button");
  await page.waitForFunction(() => window.avalipsViewer && window.avalipsViewer.ready, null, { timeout: 60000 });
  result.ready = await page.evaluate(() => ({
    status: document.getElementById("status").textContent,
    shapes: window.avalipsViewer.state.shapes,
    bound: [...window.avalipsViewer.state.bindings].filter(([, h]) => h.length).map(([n]) => n),
    formHidden: document.getElementById("token-form").hidden,
  }));
  result.cookies = (await context.cookies()).map((c) => ({ name: c.name, sameSite: c.sameSite }));
} catch (e) {
  result.errors.push(`driver: ${e.message}`);
} finally {
  await browser.close();
  writeFileSync(join(outDir, "token.json"), JSON.stringify(result));
}
