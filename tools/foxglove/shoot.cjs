// Open a recording in Foxglove Studio 1.48 in headless Chromium, play it for a moment, read
// what Foxglove calls a problem and take a screenshot. Run by tools/foxglove/check.py, which
// serves this folder's index.html, Foxglove's bundle, the recording and the layout.
//
//   node shoot.cjs BASE_URL RECORDING LAYOUT START_RFC3339 PLAY_MS OUT.png
//
// Prints one JSON line: {"problems": [...], "errors": [...], "webgl": "..."}.
const { chromium } = require("playwright-core");
const fs = require("fs");
const os = require("os");
const path = require("path");

const [base, recording, layout, start, playMs, out] = process.argv.slice(2);

(async () => {
  const profile = fs.mkdtempSync(path.join(os.tmpdir(), "foxglove-chromium-"));
  // the network is closed: no background requests; WebGL 2 from SwiftShader (no GPU)
  const context = await chromium.launchPersistentContext(profile, {
    executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
    headless: true,
    viewport: { width: 1600, height: 1000 },
    args: [
      "--no-sandbox", "--disable-gpu", "--use-gl=angle", "--use-angle=swiftshader",
      "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", "--disable-quic", "--no-first-run",
      "--disable-background-networking", "--disable-component-update", "--disable-sync",
      "--disable-dev-shm-usage",
    ],
  });
  const errors = new Set();
  const page = context.pages()[0] || (await context.newPage());
  page.on("console", (m) => { if (m.type() === "error") errors.add(m.text().slice(0, 300)); });
  page.on("pageerror", (e) => errors.add(String(e).slice(0, 300)));
  const url = `${base}/index.html?ds=remote-file&ds.url=${encodeURIComponent(`${base}/${recording}`)}` +
    `&layoutId=minihumanoid&fgxLayout=${encodeURIComponent(layout)}&time=${encodeURIComponent(start)}`;
  await page.goto(url, { waitUntil: "load", timeout: 120000 });
  const webgl = await page.evaluate(() => {
    const gl = document.createElement("canvas").getContext("webgl2");
    const info = gl && gl.getExtension("WEBGL_debug_renderer_info");
    return gl ? (info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : "webgl2") : "none";
  });
  await page.locator('button[title="Play"]').first().waitFor({ timeout: 120000 });
  await page.waitForTimeout(10000); // the file indexed, the plots preloaded
  // play, so the log panel (which shows what streamed since the last seek) fills
  await page.locator('button[title="Play"]').first().click();
  await page.waitForTimeout(Number(playMs));
  await page.locator('button[title="Pause"]').first().click();
  await page.waitForTimeout(3000);
  let problems = [];
  const tab = page.getByRole("tab", { name: /Problems/ });
  if (await tab.count()) {
    await tab.first().click();
    await page.waitForTimeout(1000);
    const text = await page.locator('[role="tabpanel"]').first().innerText().catch(() => "");
    problems = text.split("\n").map((line) => line.trim()).filter(Boolean);
  }
  // the sidebar closed (clicking its selected icon), hints dismissed, the pointer aside
  const sidebar = page.locator('button[title="Data source"]').first();
  if (await sidebar.count()) await sidebar.click().catch(() => {});
  const dismiss = page.locator('button[aria-label="Dismiss"]');
  for (let i = 0; i < (await dismiss.count()); i++) await dismiss.nth(i).click().catch(() => {});
  await page.mouse.move(1599, 500);
  await page.waitForTimeout(1500);
  await page.screenshot({ path: out });
  await context.close();
  fs.rmSync(profile, { recursive: true, force: true });
  console.log(JSON.stringify({ problems, errors: [...errors], webgl }));
})().catch((e) => { console.error(String(e)); process.exit(1); });
