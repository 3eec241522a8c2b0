// The MacFormer viewer: a scenario's lanes, histories and ground truth, and the service's predictions at each
// step, on a canvas. Plain ES module, no build step; it talks to the service that serves it.
// Test hook: body.dataset.state is "loading" while it works, "ready" once the current step's predictions are
// drawn (with data-drawn-modes and data-drawn-lanes), and "error" with the message on screen.

const RANK_COLOURS = ["#1b9e77", "#7570b3", "#d95f02", "#e7298a", "#66a61e", "#e6ab02", "#a6761d", "#666666"];
const FUTURE_STEPS = 30;
const $ = (id) => document.getElementById(id);

const viewer = {
  scenario: null, // the scenario JSON document
  predictions: [], // the last answer's predictions
  step: 0,
  selected: null, // a track id
  view: { scale: 4, x: 0, y: 0 }, // pixels per metre, world point at the canvas centre
  token: null,
  playing: null,
  requestId: 0,
};
window.viewer = viewer;

function setState(state, message) {
  document.body.dataset.state = state;
  if (message !== undefined) $("message").textContent = message;
}

function fail(message) {
  setState("error", message);
}

// --- the scenario --------------------------------------------------------------------------------------------

function checkScenario(doc) {
  // The service validates everything; this names the commonest mistakes before a request is sent.
  if (doc === null || typeof doc !== "object" || Array.isArray(doc)) return "the file is not a JSON object";
  if (doc.format !== undefined && doc.format !== "macformer.scenario/1") return `format: expected "macformer.scenario/1", got ${JSON.stringify(doc.format)}`;
  if (!Array.isArray(doc.tracks) || doc.tracks.length === 0) return "tracks: a scenario needs a list of at least one track";
  if (!Number.isInteger(doc.num_timesteps) || doc.num_timesteps < 1) return "num_timesteps: must be a positive integer";
  if (!Number.isInteger(doc.num_observed) || doc.num_observed < 1) return "num_observed: must be a positive integer";
  for (const [i, track] of doc.tracks.entries()) {
    for (const name of ["timesteps", "x", "y"]) {
      if (!Array.isArray(track[name])) return `tracks.${i}.${name}: must be a list`;
    }
  }
  return null;
}

function showScenario(doc) {
  const problem = checkScenario(doc);
  if (problem) return fail(`This scenario cannot be shown: ${problem}.`);
  viewer.scenario = doc;
  viewer.selected = doc.focal_track_id || null;
  const slider = $("step");
  slider.max = String(doc.num_timesteps - 1);
  slider.value = String(doc.num_observed - 1);
  fitView();
  predictAt(doc.num_observed - 1);
}

async function loadPreloaded() {
  const response = await api("GET", "/v1/viewer/scenario");
  if (response.status === 404) {
    setState("ready", "Open a scenario JSON file (macformer.scenario/1), or drop one on the map.");
    document.body.dataset.drawnModes = "0";
    document.body.dataset.drawnLanes = "0";
    return;
  }
  if (!response.ok) return fail(await errorText(response));
  showScenario(await response.json());
}

function readFile(file) {
  if (file.size > 16 * 1024 * 1024) return fail(`${file.name}: the file is larger than 16 MiB.`);
  setState("loading", `Reading ${file.name}…`);
  file.text().then((text) => {
    let doc;
    try {
      doc = JSON.parse(text);
    } catch (error) {
      return fail(`${file.name}: not valid JSON (${error.message}).`);
    }
    showScenario(doc);
  });
}

// --- the service -----------------------------------------------------------------------------------------------

async function api(method, path, body) {
  const headers = { "Content-Type": "application/json" };
  if (viewer.token) headers.Authorization = `Bearer ${viewer.token}`;
  const response = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  if (response.status === 401 && !viewer.token) {
    $("token").hidden = false;
    throw new Error("the service needs a bearer token: type it in the token field");
  }
  return response;
}

async function errorText(response) {
  try {
    const body = await response.json();
    const where = body.detail && body.detail.length ? ` (${body.detail.map((d) => d.loc).join(", ")})` : "";
    return `The service refused it: ${body.error}${where}`;
  } catch {
    return `The service answered ${response.status}.`;
  }
}

async function predictAt(step) {
  const id = ++viewer.requestId; // a newer step wins over an answer still on its way
  viewer.step = step;
  setState("loading", `Predicting at step ${step}…`);
  $("step-label").textContent = `step ${step} (t = ${(step / 10).toFixed(1)} s)`;
  const started = performance.now();
  let response;
  try {
    response = await api("POST", "/v1/predict", { scenario: viewer.scenario, current_step: step });
  } catch (error) {
    return fail(error.message);
  }
  if (id !== viewer.requestId) return;
  if (!response.ok) return fail(await errorText(response));
  const answer = await response.json();
  viewer.predictions = answer.predictions;
  $("latency").textContent = `${(performance.now() - started).toFixed(0)} ms (model ${answer.timings_ms.inference.toFixed(0)} ms)`;
  draw();
  setState("ready", `${answer.predictions.length} agents predicted at step ${step}.`);
}

// --- drawing ------------------------------------------------------------------------------------------------

function toScreen([x, y]) {
  const canvas = $("view");
  return [canvas.width / 2 + (x - viewer.view.x) * viewer.view.scale, canvas.height / 2 - (y - viewer.view.y) * viewer.view.scale];
}

function toWorld([px, py]) {
  const canvas = $("view");
  return [viewer.view.x + (px - canvas.width / 2) / viewer.view.scale, viewer.view.y - (py - canvas.height / 2) / viewer.view.scale];
}

function fitView() {
  // Around the focal agent (80 m across) where there is one, else around every track.
  const doc = viewer.scenario;
  const focal = doc.tracks.find((t) => t.id === doc.focal_track_id);
  const points = focal ? trackPoints(focal, 0, doc.num_observed - 1) : doc.tracks.flatMap((t) => t.x.map((x, i) => [x, t.y[i]]));
  const xs = points.map((p) => p[0]);
  const ys = points.map((p) => p[1]);
  const canvas = $("view");
  viewer.view.x = focal ? xs[xs.length - 1] : (Math.min(...xs) + Math.max(...xs)) / 2;
  viewer.view.y = focal ? ys[ys.length - 1] : (Math.min(...ys) + Math.max(...ys)) / 2;
  const span = focal ? 80 : Math.max(Math.max(...xs) - Math.min(...xs), Math.max(...ys) - Math.min(...ys), 40);
  viewer.view.scale = Math.min(canvas.width, canvas.height) / (span * 1.15);
}

function polyline(ctx, points, colour, width, dash = []) {
  if (points.length < 2) return;
  ctx.beginPath();
  ctx.setLineDash(dash);
  ctx.strokeStyle = colour;
  ctx.lineWidth = width;
  points.map(toScreen).forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
  ctx.stroke();
  ctx.setLineDash([]);
}

function trackPoints(track, from, to) {
  return track.timesteps.flatMap((t, i) => (t >= from && t <= to ? [[track.x[i], track.y[i]]] : []));
}

function draw() {
  const canvas = $("view");
  const ctx = canvas.getContext("2d");
  ctx.fillStyle = "#fff";
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  const doc = viewer.scenario;
  if (!doc) return;
  const lanes = doc.lanes || [];
  for (const lane of lanes) {
    for (const boundary of [lane.left_boundary || [], lane.right_boundary || []]) polyline(ctx, boundary, "#d6d6d6", 1);
    polyline(ctx, lane.centerline, "#9a9a9a", 1, [6, 4]);
  }
  const step = viewer.step;
  for (const track of doc.tracks) {
    const history = trackPoints(track, 0, step);
    const important = track.id === doc.focal_track_id || (track.category || 0) >= 2 || track.id === viewer.selected;
    polyline(ctx, history, important ? "#000" : "#777", important ? 2 : 1);
    polyline(ctx, trackPoints(track, step, step + FUTURE_STEPS), "#e41a1c", 1.5, [4, 3]);
    const now = history[history.length - 1];
    if (now && track.timesteps.includes(step)) {
      const [x, y] = toScreen(now);
      ctx.fillStyle = track.id === viewer.selected ? "#e41a1c" : "#000";
      ctx.beginPath();
      ctx.arc(x, y, track.id === viewer.selected ? 5 : 3, 0, 2 * Math.PI);
      ctx.fill();
    }
  }
  let modes = 0;
  for (const prediction of viewer.predictions) {
    const order = prediction.probabilities.map((p, k) => [p, k]).sort((a, b) => b[0] - a[0]);
    order.forEach(([p, k], rank) => {
      ctx.globalAlpha = 0.25 + 0.75 * p; // opacity follows the probability
      polyline(ctx, prediction.trajectories[k], RANK_COLOURS[rank % RANK_COLOURS.length], rank === 0 ? 2.5 : 1.5);
      ctx.globalAlpha = 1;
      modes += 1;
      if (prediction.track_id === viewer.selected && p >= 0.05) {
        const [x, y] = toScreen(prediction.trajectories[k][prediction.trajectories[k].length - 1]);
        ctx.fillStyle = RANK_COLOURS[rank % RANK_COLOURS.length];
        ctx.fillText(p.toFixed(2), x + 4, y - 3);
      }
    });
  }
  drawScale(ctx);
  document.body.dataset.drawnModes = String(modes);
  document.body.dataset.drawnLanes = String(lanes.length);
  showSelected();
}

function drawScale(ctx) {
  const canvas = $("view");
  const metres = [1, 2, 5, 10, 20, 50, 100, 200].find((m) => m * viewer.view.scale >= 60) || 500;
  const x = canvas.width - 20 - metres * viewer.view.scale;
  const y = canvas.height - 20;
  ctx.strokeStyle = "#000";
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.moveTo(x, y);
  ctx.lineTo(x + metres * viewer.view.scale, y);
  ctx.stroke();
  ctx.fillStyle = "#000";
  ctx.fillText(`${metres} m`, x, y - 6);
}

function swatch(colour) {
  const span = document.createElement("span"); // styled through the CSSOM: the page's CSP allows no inline style
  span.className = "swatch";
  span.style.background = colour;
  return span;
}

function showSelected() {
  const list = $("modes");
  list.replaceChildren();
  $("scores").textContent = "";
  const prediction = viewer.predictions.find((p) => p.track_id === viewer.selected);
  $("selected-title").textContent = viewer.selected ? `Agent ${viewer.selected}` : "Selected agent";
  if (!prediction) return;
  const order = prediction.probabilities.map((p, k) => [p, k]).sort((a, b) => b[0] - a[0]);
  order.forEach(([p, k], rank) => {
    const item = document.createElement("li");
    item.append(swatch(RANK_COLOURS[rank % RANK_COLOURS.length]), `mode ${k}: p = ${p.toFixed(3)}`);
    list.append(item);
  });
  const track = viewer.scenario.tracks.find((t) => t.id === viewer.selected);
  const truth = track ? trackPoints(track, viewer.step + 1, viewer.step + FUTURE_STEPS) : [];
  if (truth.length === FUTURE_STEPS) {
    const errors = prediction.trajectories.map((path) => path.map((p, i) => Math.hypot(p[0] - truth[i][0], p[1] - truth[i][1])));
    const best = errors.reduce((b, e, k) => (e[e.length - 1] < errors[b][errors[b].length - 1] ? k : b), 0);
    const ade = errors[best].reduce((a, b) => a + b, 0) / FUTURE_STEPS;
    $("scores").textContent = `minADE ${ade.toFixed(2)} m, minFDE ${errors[best][FUTURE_STEPS - 1].toFixed(2)} m (mode ${best}, best endpoint)`;
  } else {
    $("scores").textContent = "No complete ground truth after this step: no minADE/minFDE.";
  }
}

function legend() {
  const entries = [
    ["#9a9a9a", "lane centerline (dashed)"],
    ["#d6d6d6", "lane boundary"],
    ["#000", "observed history"],
    ["#e41a1c", "ground-truth future (dashed)"],
    ...RANK_COLOURS.slice(0, 6).map((c, r) => [c, `mode ranked ${r + 1}${r ? "" : " (most probable)"}; opacity: probability`]),
  ];
  $("legend").replaceChildren(
    ...entries.map(([colour, text]) => {
      const item = document.createElement("li");
      item.append(swatch(colour), text);
      return item;
    }),
  );
}

// --- export ------------------------------------------------------------------------------------------------

function download(name, blob) {
  const link = document.createElement("a");
  link.href = URL.createObjectURL(blob);
  link.download = name;
  link.click();
  setTimeout(() => URL.revokeObjectURL(link.href), 1000);
}

function colour(hex, alpha) {
  const v = parseInt(hex.slice(1), 16);
  return { r: ((v >> 16) & 255) / 255, g: ((v >> 8) & 255) / 255, b: (v & 255) / 255, a: alpha };
}

function line(points, hex, alpha, thickness) {
  return {
    type: 0, // LINE_STRIP
    pose: { position: { x: 0, y: 0, z: 0 }, orientation: { x: 0, y: 0, z: 0, w: 1 } },
    thickness,
    scale_invariant: false,
    points: points.map(([x, y]) => ({ x, y, z: 0 })),
    color: colour(hex, alpha),
    colors: [],
    indices: [],
  };
}

// The current step as a Foxglove SceneUpdate (foxglove.SceneUpdate, JSON encoding): lanes, histories and modes.
function sceneUpdate() {
  const doc = viewer.scenario;
  const seconds = viewer.step / 10;
  const stamp = { sec: Math.floor(seconds), nsec: Math.round((seconds % 1) * 1e9) % 1000000000 };
  const entity = (id, lines, metadata = []) => ({
    timestamp: stamp, frame_id: "map", id, lifetime: { sec: 0, nsec: 0 }, frame_locked: false, metadata,
    arrows: [], cubes: [], spheres: [], cylinders: [], lines, triangles: [], texts: [], models: [],
  });
  const entities = [entity("lanes", (doc.lanes || []).map((lane) => line(lane.centerline, "#9a9a9a", 1, 0.1)))];
  for (const track of doc.tracks) entities.push(entity(`history/${track.id}`, [line(trackPoints(track, 0, viewer.step), "#000000", 1, 0.2)]));
  for (const prediction of viewer.predictions) {
    const order = prediction.probabilities.map((p, k) => [p, k]).sort((a, b) => b[0] - a[0]);
    const lines = order.map(([p, k], rank) => line(prediction.trajectories[k], RANK_COLOURS[rank % RANK_COLOURS.length], 0.25 + 0.75 * p, 0.3));
    const metadata = order.map(([p, k], rank) => ({ key: `rank ${rank + 1}`, value: `mode ${k}, p = ${p.toFixed(4)}` }));
    entities.push(entity(`prediction/${prediction.track_id}`, lines, metadata));
  }
  return { deletions: [{ timestamp: stamp, type: 1, id: "" }], entities };
}
viewer.sceneUpdate = sceneUpdate;

// --- interaction ---------------------------------------------------------------------------------------------

function resize() {
  const canvas = $("view");
  canvas.width = canvas.clientWidth;
  canvas.height = canvas.clientHeight;
  draw();
}

function nearestAgent(point) {
  let best = null;
  let distance = 12 / viewer.view.scale; // 12 pixels
  for (const track of viewer.scenario.tracks) {
    const i = track.timesteps.indexOf(viewer.step);
    if (i < 0) continue;
    const d = Math.hypot(track.x[i] - point[0], track.y[i] - point[1]);
    if (d < distance) [best, distance] = [track.id, d];
  }
  return best;
}

function bind() {
  const canvas = $("view");
  let drag = null;
  canvas.addEventListener("mousedown", (e) => (drag = { x: e.offsetX, y: e.offsetY, moved: false }));
  canvas.addEventListener("mousemove", (e) => {
    if (!drag) return;
    viewer.view.x -= (e.offsetX - drag.x) / viewer.view.scale;
    viewer.view.y += (e.offsetY - drag.y) / viewer.view.scale;
    drag = { x: e.offsetX, y: e.offsetY, moved: true };
    draw();
  });
  canvas.addEventListener("mouseup", (e) => {
    if (drag && !drag.moved && viewer.scenario) {
      viewer.selected = nearestAgent(toWorld([e.offsetX, e.offsetY])) || viewer.selected;
      draw();
    }
    drag = null;
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    const before = toWorld([e.offsetX, e.offsetY]);
    viewer.view.scale *= e.deltaY < 0 ? 1.15 : 1 / 1.15;
    const after = toWorld([e.offsetX, e.offsetY]);
    viewer.view.x += before[0] - after[0];
    viewer.view.y += before[1] - after[1];
    draw();
  }, { passive: false });
  canvas.addEventListener("dragover", (e) => e.preventDefault());
  canvas.addEventListener("drop", (e) => {
    e.preventDefault();
    if (e.dataTransfer.files.length) readFile(e.dataTransfer.files[0]);
  });
  $("file").addEventListener("change", (e) => e.target.files.length && readFile(e.target.files[0]));
  $("step").addEventListener("input", (e) => viewer.scenario && predictAt(Number(e.target.value)));
  $("token").addEventListener("change", (e) => {
    viewer.token = e.target.value || null;
    loadPreloaded().catch((error) => fail(error.message));
  });
  $("play").addEventListener("click", togglePlay);
  $("png").addEventListener("click", () => canvas.toBlob((blob) => download(`macformer-step-${viewer.step}.png`, blob)));
  $("foxglove").addEventListener("click", () =>
    download(`macformer-step-${viewer.step}.scene_update.json`, new Blob([JSON.stringify(sceneUpdate())], { type: "application/json" })),
  );
  window.addEventListener("resize", resize);
}

function togglePlay() {
  if (viewer.playing) {
    clearInterval(viewer.playing);
    viewer.playing = null;
    $("play").textContent = "Play";
    return;
  }
  $("play").textContent = "Pause";
  viewer.playing = setInterval(() => { // 10 Hz, a step at a time once the last one is drawn
    const slider = $("step");
    if (document.body.dataset.state === "loading" || !viewer.scenario) return;
    if (Number(slider.value) >= Number(slider.max)) return togglePlay();
    slider.value = String(Number(slider.value) + 1);
    predictAt(Number(slider.value));
  }, 100);
}

legend();
bind();
resize();
loadPreloaded().catch((error) => fail(error.message));
