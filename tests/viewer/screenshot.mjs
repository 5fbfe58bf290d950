// Open a page in headless Chromium, wait for it to render, save a screenshot; with SHOTS > 1,
// save SHOTS of them WAIT_MS apart (OUT-0.png, OUT-1.png, ...), printing "saved PATH" for each,
// so that a caller can stop once the page shows what it waits for (a viewer still loading).
//   node screenshot.mjs URL OUT.png [WAIT_MS=10000] [WIDTH=1400] [HEIGHT=900] [SHOTS=1]
// Chromium: $CHROMIUM or /usr/bin/chromium (Debian's `chromium`). WebGL falls back to SwiftShader.
import { chromium } from 'playwright-core';

const [url, out, waitMs = '10000', width = '1400', height = '900', shots = '1'] =
  process.argv.slice(2);
if (!url || !out) {
  console.error('usage: node screenshot.mjs URL OUT.png [WAIT_MS] [WIDTH] [HEIGHT]');
  process.exit(2);
}
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  args: ['--no-sandbox', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist'],
});
try {
  const page = await browser.newPage({ viewport: { width: Number(width), height: Number(height) } });
  page.on('console', (msg) => console.log(`[page ${msg.type()}] ${msg.text()}`));
  page.on('pageerror', (err) => console.log(`[page error] ${err}`));
  await page.goto(url, { waitUntil: 'load', timeout: 60000 });
  for (let k = 0; k < Number(shots); k++) {
    await page.waitForTimeout(Number(waitMs));
    const path = Number(shots) > 1 ? out.replace(/\.png$/, `-${k}.png`) : out;
    await page.screenshot({ path, timeout: 120000 });
    console.log(`saved ${path}`);
  }
} finally {
  await browser.close();
}
