"use strict";
// The labelling page: shows both segments of the current pair in sync, in a loop, and sends
// the answer. Every answer is saved by the server before the next pair appears.
const token = document.querySelector('meta[name="token"]').content;
const $ = (id) => document.getElementById(id);
const canvases = { left: $("left"), right: $("right") };
const cache = new Map();  // query id -> {left, right} (Image or curves), prefetched
let state = null, shown = null, frame = 0, fps = 10, timer = null, busy = false;

async function call(method, path, body) {
  const response = await fetch(path, {
    method, headers: { "Content-Type": "application/json", "X-Annotate-Token": token },
    body: body === undefined ? undefined : JSON.stringify(body) });
  const value = await response.json();
  if (!response.ok) throw new Error(value.error || response.statusText);
  return value;
}

function loadSide(id, side) {
  if (state.mode === "video") {
    return new Promise((resolve, reject) => {
      const image = new Image();
      image.onload = () => resolve(image);
      image.onerror = () => reject(new Error("could not load the pictures of pair " + id));
      image.src = `/media/${id}/${side}`;
    });
  }
  return call("GET", `/media/${id}/${side}`);
}

function media(id) {
  if (!cache.has(id)) {
    const pair = Promise.all([loadSide(id, "left"), loadSide(id, "right")])
      .then(([left, right]) => ({ left, right }));
    pair.catch(() => cache.delete(id));
    cache.set(id, pair);
  }
  return cache.get(id);
}

function drawCurves(ctx, data, t, length) {
  const { width: w, height: h } = ctx.canvas;
  ctx.clearRect(0, 0, w, h);
  const groups = [["states", 0, h * 0.62], ["actions", h * 0.66, h * 0.34]];
  for (const [name, top, height] of groups) {
    const lines = data[name];
    lines.forEach((values, d) => {
      ctx.strokeStyle = `hsl(${(d * 47) % 360} 60% 45%)`;
      ctx.beginPath();
      values.forEach((v, k) => {
        const x = (k / Math.max(length - 1, 1)) * (w - 8) + 4;
        const y = top + (1 - v) * (height - 6) + 3;
        k ? ctx.lineTo(x, y) : ctx.moveTo(x, y);
      });
      ctx.stroke();
    });
    ctx.fillStyle = "#555";
    ctx.fillText(name, 4, top + 11);
  }
  const x = (t / Math.max(length - 1, 1)) * (w - 8) + 4;
  ctx.strokeStyle = "#000";
  ctx.beginPath(); ctx.moveTo(x, 0); ctx.lineTo(x, h); ctx.stroke();
}

function draw() {
  if (!shown) return;
  const { pair, length, id } = shown;
  for (const side of ["left", "right"]) {
    const canvas = canvases[side], ctx = canvas.getContext("2d"), item = pair[side];
    if (state.mode === "video") {
      const w = item.naturalWidth, h = item.naturalHeight / length;
      if (canvas.width !== w) { canvas.width = w; canvas.height = h; }
      ctx.drawImage(item, 0, frame * h, w, h, 0, 0, w, h);
    } else {
      drawCurves(ctx, item, frame, length);
    }
    canvas.dataset.query = id;
    canvas.dataset.frame = frame;
    canvas.dataset.draws = Number(canvas.dataset.draws || 0) + 1;
  }
  frame = (frame + 1) % length;
}

function play() {
  clearInterval(timer);
  timer = setInterval(draw, 1000 / fps);
}

// While an answer is in flight nothing is pressable; once all pairs are done only undo is.
function setButtons(busyNow) {
  for (const b of document.querySelectorAll("button"))
    b.disabled = busyNow || (!state.query && b.dataset.choice !== "undo");
}

function seconds(value) { return value === null ? "-" : value.toFixed(1) + " s"; }

async function show(next) {
  state = next;
  $("annotator").textContent = state.annotator;
  $("reason").hidden = state.mode === "video";
  $("reason").textContent = state.reason ? `Shown as state and action curves: ${state.reason}.` : "";
  $("timing").textContent = `last ${seconds(state.seconds_last)}, mean ${seconds(state.seconds_mean)}`;
  if (!state.query) {
    $("progress").textContent = `${state.done} of ${state.total}`;
    $("pair").hidden = true; $("done").hidden = false;
    setButtons(false);
    shown = null; clearInterval(timer);
    document.body.dataset.query = "";
    return;
  }
  $("pair").hidden = false; $("done").hidden = true;
  $("progress").textContent = `${state.done + 1} of ${state.total}`;
  const id = state.query.id;
  const pair = await media(id);
  for (const upcoming of state.upcoming) media(upcoming);  // render-ahead on the server too
  for (const old of cache.keys()) if (old !== id && !state.upcoming.includes(old)) cache.delete(old);
  shown = { id, pair, length: state.query.length };
  frame = 0; draw(); play();
  document.body.dataset.query = id;
  document.body.dataset.shownAt = performance.now();
}

async function act(choice) {
  if (busy || !state) return;
  if (choice !== "undo" && !state.query) return;
  busy = true;
  setButtons(true);
  $("message").textContent = "";
  try {
    const next = choice === "undo" ? await call("POST", "/api/undo", {})
      : await call("POST", "/api/answer", { query_id: state.query.id, choice });
    await show(next);
  } catch (error) {
    $("message").textContent = error.message;
  } finally {
    busy = false;
    setButtons(false);
  }
}

const keys = { ArrowLeft: "left", "1": "left", ArrowRight: "right", "2": "right",
               ArrowUp: "equal", "=": "equal", "0": "equal", s: "skip", u: "undo",
               Backspace: "undo" };
document.addEventListener("keydown", (event) => {
  const choice = keys[event.key];
  if (choice && !event.ctrlKey && !event.metaKey && !event.altKey) {
    event.preventDefault();
    act(choice);
  }
});
for (const button of document.querySelectorAll("button"))
  button.addEventListener("click", () => act(button.dataset.choice));

(async () => {
  try {
    const first = await call("GET", "/api/state");
    fps = first.fps;
    $("speed").value = fps; $("speed-value").textContent = fps;
    $("speed").addEventListener("input", () => {
      fps = Number($("speed").value); $("speed-value").textContent = fps; play();
    });
    await show(first);
  } catch (error) {
    $("message").textContent = error.message;
  }
})();
