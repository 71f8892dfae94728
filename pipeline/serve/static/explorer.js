// facestim explorer: sliders -> a render request -> POST /api/render -> the preview image.
// No build step, no libraries: plain DOM and fetch. At most one render is in flight; when it
// returns and the controls have changed meanwhile, the latest state is rendered next (so
// dragging a slider never queues stale renders).
"use strict";

const $ = (id) => document.getElementById(id);
const state = { face: null, tokens: [], aus: [], inFlight: false, dirty: false, loaded: 0, lastUrl: null };

async function getJSON(url, body) {
  const init = body === undefined ? {} : {
    method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) };
  const answer = await fetch(url, init);
  const data = await answer.json();
  if (!answer.ok) throw new Error(data.error || answer.statusText);
  return data;
}

// AU rows: one per FACS number shown by the rig; L and R sliders where the rig has both sided
// tokens, else one slider on the bilateral token. Eye positions (AU61-64) are left to Gaze.
function auRows(tokens, labels) {
  const byNumber = new Map();
  for (const token of tokens) {
    const m = /^AU(\d\d)(?:_([LR]))?$/.exec(token);
    if (!m || (+m[1] >= 61 && +m[1] <= 66)) continue;
    const row = byNumber.get(m[1]) || { number: m[1], bilateral: null, L: null, R: null };
    if (m[2]) row[m[2]] = token; else row.bilateral = token;
    byNumber.set(m[1], row);
  }
  return [...byNumber.values()].map((row) => {
    const sided = row.L && row.R;
    const name = labels[row.bilateral || row.L || row.R].replace(/, (left|right)$/, "");
    return { number: row.number, name, tokens: sided ? { L: row.L, R: row.R } : { B: row.bilateral || row.L || row.R } };
  });
}

function slider(id, onInput) {
  const input = document.createElement("input");
  Object.assign(input, { type: "range", id, min: 0, max: 1, step: 0.01, value: 0 });
  input.addEventListener("input", onInput);
  return input;
}

function buildAUs(info) {
  const box = $("aus");
  box.textContent = "";
  state.aus = auRows(info.tokens, info.labels);
  for (const row of state.aus) {
    const div = document.createElement("div");
    div.className = "au";
    const label = document.createElement("span");
    label.className = "name";
    label.textContent = `AU${row.number} ${row.name}`;
    div.append(label);
    for (const [side, token] of Object.entries(row.tokens)) {
      const input = slider(`au-${token}`, () => {
        if ($("link-sides").checked && side !== "B") {
          const other = $(`au-${row.tokens[side === "L" ? "R" : "L"]}`);
          other.value = input.value;
        }
        changed();
      });
      input.title = `${token}` + (side === "B" ? " (both sides)" : "");
      const wrap = document.createElement("label");
      wrap.className = "inline";
      wrap.append(side === "B" ? "both " : `${side} `, input);
      div.append(wrap);
    }
    box.append(div);
  }
}

function expression() {
  const weights = {};
  for (const row of state.aus) {
    for (const token of Object.values(row.tokens)) {
      const value = parseFloat($(`au-${token}`).value);
      if (value > 0) weights[token] = value;
    }
  }
  return Object.keys(weights).length ? weights : "neutral";
}

function recipe() {
  const mode = $("gaze-mode").value;
  const body = {
    face: $("face").value, expression: expression(),
    view: { azimuth: +$("view-azimuth").value, elevation: +$("view-elevation").value,
            distance: +$("view-distance").value },
    quality: $("quality").value, size: +$("size").value, spp: +$("spp").value, seed: +$("seed").value,
  };
  const blend = {};
  for (const input of document.querySelectorAll("#blend input")) {
    if (+input.value !== 0) blend[input.dataset.face] = +input.value;
  }
  if (Object.keys(blend).length) body.blend = blend;
  const identity = identityOf();
  if (identity) body.identity = identity;
  if (mode === "camera") body.gaze = "camera";
  if (mode === "angles") {
    body.gaze = { azimuth: +$("gaze-azimuth").value, elevation: +$("gaze-elevation").value,
                  distance: +$("gaze-distance").value };
  }
  return body;
}

// Identity sliders over the server's rig basis (GET /api/basis): shape components in SD units and
// sex / age changes along the attribute directions. Sent only when one is not zero; a mix (blend)
// and an identity exclude each other on the server, so moving one kind resets the other.
function identityOf() {
  if (!state.basis || !state.basis.k) return null;
  const shape = [];
  for (let i = 0; i < state.basis.k; i++) shape.push(+$(`identity-shape-${i}`).value);
  while (shape.length && shape[shape.length - 1] === 0) shape.pop();
  const sex = $("identity-sex") ? +$("identity-sex").value : 0;
  const age = $("identity-age") ? +$("identity-age").value : 0;
  if (!shape.length && !sex && !age) return null;
  return { shape, sex, age };
}

function resetAll(selector) {
  for (const input of document.querySelectorAll(selector)) input.value = 0;
}

function buildIdentity() {
  const box = $("identity");
  box.textContent = "";
  const basis = state.basis;
  $("identity-note").hidden = !basis.k;
  if (!basis.k) return;
  const add = (id, text, min, max, step) => {
    const label = document.createElement("label");
    const input = document.createElement("input");
    Object.assign(input, { type: "range", id, min, max, step, value: 0 });
    input.addEventListener("input", () => { resetAll("#blend input"); changed(); });
    label.append(text, input, document.createElement("output"));
    box.append(label);
  };
  for (let i = 0; i < basis.k; i++) add(`identity-shape-${i}`, `component ${i + 1} (SD) `, -3, 3, 0.1);
  if (basis.sex) add("identity-sex", "sex (female → male) ", -1, 1, 0.05);
  if (basis.age) add("identity-age", "age (years) ", -30, 30, 1);
}

async function render() {
  if (state.inFlight) { state.dirty = true; return; }
  state.inFlight = true;
  state.dirty = false;
  const body = recipe();
  $("status").textContent = "rendering…";
  try {
    const answer = await fetch("/api/render", {
      method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
    if (!answer.ok) throw new Error((await answer.json()).error);
    const blob = await answer.blob();
    const url = URL.createObjectURL(blob);
    const image = $("image");
    await new Promise((resolve, reject) => { image.onload = resolve; image.onerror = reject; image.src = url; });
    if (state.lastUrl) URL.revokeObjectURL(state.lastUrl);
    state.lastUrl = url;
    state.loaded += 1;
    image.dataset.loaded = String(state.loaded);
    image.dataset.request = answer.headers.get("X-FaceStim-Request") || "";
    const latency = answer.headers.get("X-FaceStim-Latency-Ms");
    const warning = answer.headers.get("X-FaceStim-Warning");
    $("status").textContent = `${latency} ms on the server (${answer.headers.get("X-FaceStim-Scene")} scene)`;
    $("info").textContent = `${body.face}, ${body.size}², ${body.spp} spp, ${body.quality}`;
    $("error").textContent = warning || "";
  } catch (error) {
    $("error").textContent = String(error.message || error);
    $("status").textContent = "error";
  } finally {
    state.inFlight = false;
    if (state.dirty) render();
  }
}

let timer = null;
function changed() {
  for (const input of document.querySelectorAll("input[type=range] + output")) {
    input.value = input.previousElementSibling.value;
  }
  clearTimeout(timer);
  timer = setTimeout(render, 30);
}

async function setPreset(name) {
  const face = $("face").value;
  try {
    // weights on the rig's tokens: a bilateral token's weight goes to both L and R sliders
    const { weights } = await getJSON(`/api/resolve?face=${encodeURIComponent(face)}&expression=${encodeURIComponent(name)}`);
    for (const row of state.aus) {
      for (const [side, token] of Object.entries(row.tokens)) {
        $(`au-${token}`).value = weights[token] ?? weights[`AU${row.number}`] ?? 0;
      }
    }
    changed();
  } catch (error) {
    $("error").textContent = String(error.message || error);
  }
}

function buildBlend() {
  const box = $("blend");
  box.textContent = "";
  for (const other of state.faces.filter((f) => f !== $("face").value)) {
    const label = document.createElement("label");
    const input = document.createElement("input");
    Object.assign(input, { type: "range", id: `blend-${other}`, min: -1, max: 2, step: 0.05, value: 0 });
    input.dataset.face = other;
    input.addEventListener("input", () => { resetAll("#identity input"); changed(); });
    label.append(`toward ${other} `, input, document.createElement("output"));
    box.append(label);
  }
}

async function loadFace() {
  buildBlend();
  const info = await getJSON(`/api/faces/${encodeURIComponent($("face").value)}`);
  buildAUs(info);
  $("gaze-mode").disabled = !info.eyes;
  changed();
}

async function save(kind) {
  try {
    const saved = await getJSON("/api/save", { kind, name: $("save-name").value, recipe: recipe() });
    $("saved").textContent = JSON.stringify(saved, null, 1);
    $("saved").dataset.kind = kind;
    if (kind === "preset") await loadPresets();
  } catch (error) {
    $("saved").textContent = "";
    $("error").textContent = String(error.message || error);
  }
}

async function loadPresets() {
  const { presets } = await getJSON("/api/presets");
  const box = $("presets");
  box.textContent = "";
  for (const name of Object.keys(presets)) {
    const button = document.createElement("button");
    Object.assign(button, { type: "button", id: `preset-${name}`, textContent: name, title: presets[name].spec });
    button.addEventListener("click", () => setPreset(name));
    box.append(button);
  }
}

async function main() {
  const { faces } = await getJSON("/api/faces");
  if (!faces.length) { $("error").textContent = "this project has no faces/<name>/rig.usdc yet"; return; }
  state.faces = faces;
  for (const face of faces) $("face").append(new Option(face, face));
  await loadPresets();
  state.basis = await getJSON("/api/basis");
  buildIdentity();
  $("face").addEventListener("change", loadFace);
  for (const id of ["gaze-mode", "gaze-azimuth", "gaze-elevation", "gaze-distance", "view-azimuth", "view-elevation", "view-distance",
                    "size", "quality", "spp", "seed"]) {
    $(id).addEventListener("input", changed);
  }
  $("save-preset").addEventListener("click", () => save("preset"));
  $("save-design").addEventListener("click", () => save("design"));
  await loadFace();
}

main().catch((error) => { $("error").textContent = String(error.message || error); });
