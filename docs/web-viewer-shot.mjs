// Screenshots of a page in a running headless Chromium, after real-time waits.
//
// Chromium's own --screenshot fires at the page's load event, before Rerun's web
// viewer (a wasm bundle) has even started: it shows "Loading Application Bundle…".
// This drives the browser over the DevTools protocol instead (Node >= 20):
//
//   chromium --headless ... --remote-debugging-port=PORT about:blank &
//   node --experimental-websocket docs/web-viewer-shot.mjs PORT URL WAIT_S OUT.png \
//        [X,Y WAIT_S OUT2.png ...]
//
// It opens URL, waits WAIT_S seconds, writes OUT.png; then for each further triple
// clicks at (X, Y) (e.g. a blueprint tab), waits and writes another PNG. It prints
// the page's console errors and whether WebGL / WebGPU are available.
import { writeFileSync } from "node:fs";

const [port, url, ...steps] = process.argv.slice(2);
const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

let targets;
for (let i = 0; i < 50 && !targets; i++) {
  try {
    targets = await (await fetch(`http://127.0.0.1:${port}/json/list`)).json();
  } catch {
    await sleep(200); // the browser is still starting
  }
}
const page = targets.find((t) => t.type === "page");
const ws = new WebSocket(page.webSocketDebuggerUrl);
await new Promise((resolve) => ws.addEventListener("open", resolve));

let lastId = 0;
const waiting = new Map();
ws.addEventListener("message", (event) => {
  const msg = JSON.parse(event.data);
  if (msg.id && waiting.has(msg.id)) {
    waiting.get(msg.id)(msg);
    waiting.delete(msg.id);
  } else if (msg.method === "Log.entryAdded" && msg.params.entry.level === "error") {
    console.log("page error:", msg.params.entry.text.slice(0, 200));
  }
});
const send = (method, params = {}) =>
  new Promise((resolve) => {
    lastId += 1;
    waiting.set(lastId, resolve);
    ws.send(JSON.stringify({ id: lastId, method, params }));
  });

async function shoot(out) {
  const shot = await send("Page.captureScreenshot", { format: "png" });
  writeFileSync(out, Buffer.from(shot.result.data, "base64"));
  console.log("wrote", out);
}

await send("Log.enable");
await send("Page.enable");
await send("Page.navigate", { url });
await sleep(Number(steps[0]) * 1000);
const probe = await send("Runtime.evaluate", {
  expression:
    "JSON.stringify({webgl2: !!document.createElement('canvas').getContext('webgl2'), " +
    "webgpu: !!navigator.gpu})",
  returnByValue: true,
});
console.log("browser:", probe.result.result.value);
await shoot(steps[1]);
for (let i = 2; i + 2 < steps.length; i += 3) {
  const [x, y] = steps[i].split(",").map(Number);
  for (const type of ["mousePressed", "mouseReleased"]) {
    await send("Input.dispatchMouseEvent", { type, x, y, button: "left", clickCount: 1 });
  }
  await sleep(Number(steps[i + 1]) * 1000);
  await shoot(steps[i + 2]);
}
ws.close();
process.exit(0);
