// fvr-numba rotate page: no framework, no build step.  Talks to the JSON API of service/app.py.
"use strict";

const $ = (id) => document.getElementById(id);
const DEG = Math.PI / 180;

// ------------------------------------------------------------------ rotation maths (as fvr_numba.view)
// R = Ry(azimuth) Rx(elevation) Rz(roll); columns U (image columns), W (image rows, down), V (view).
function rx(a) { const c = Math.cos(a), s = Math.sin(a); return [[1, 0, 0], [0, c, -s], [0, s, c]]; }
function ry(a) { const c = Math.cos(a), s = Math.sin(a); return [[c, 0, s], [0, 1, 0], [-s, 0, c]]; }
function rz(a) { const c = Math.cos(a), s = Math.sin(a); return [[c, -s, 0], [s, c, 0], [0, 0, 1]]; }
function mul(A, B) {
  const C = [[0, 0, 0], [0, 0, 0], [0, 0, 0]];
  for (let i = 0; i < 3; i++) for (let j = 0; j < 3; j++) for (let k = 0; k < 3; k++) C[i][j] += A[i][k] * B[k][j];
  return C;
}
function fromAngles(az, el, roll) { return mul(mul(ry(az * DEG), rx(el * DEG)), rz(roll * DEG)); }
function orthonormalize(R) {  // keep drift away after many small rotations (Gram-Schmidt on columns)
  const col = (j) => [R[0][j], R[1][j], R[2][j]];
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const norm = (a) => { const n = Math.hypot(a[0], a[1], a[2]); return [a[0] / n, a[1] / n, a[2] / n]; };
  const u = norm(col(0));
  let w = col(1); const d = dot(u, w); w = norm([w[0] - d * u[0], w[1] - d * u[1], w[2] - d * u[2]]);
  const v = [u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]];
  return [[u[0], w[0], v[0]], [u[1], w[1], v[1]], [u[2], w[2], v[2]]];
}
function toAngles(R) {
  const e = Math.asin(Math.max(-1, Math.min(1, -R[1][2])));
  let a, r;
  if (Math.abs(Math.cos(e)) > 1e-9) { a = Math.atan2(R[0][2], R[2][2]); r = Math.atan2(R[1][0], R[1][1]); }
  else { a = Math.atan2(-R[2][0], R[0][0]); r = 0; }
  return [a / DEG, e / DEG, r / DEG];
}

// ------------------------------------------------------------------ state
const PRESETS = { front: [0, -90, 180], side: [90, 0, 90], axial: [0, 0, 0] };
const DIRECTIONS = ["right", "left", "top", "bottom", "front", "top-right", "top-left", "bottom-right", "bottom-left", "front-top", "back"];
const LIGHT_DEFAULTS = [
  { on: false, dir: "top-right", color: "#ffb38a" },
  { on: false, dir: "left", color: "#7fb2ff" },
  { on: false, dir: "bottom", color: "#9cff9c" },
];
const ZOOM_FIT = 1.15, ZOOM_MIN = 0.5, ZOOM_MAX = 8;
const state = {
  vol: null, R: obliqueFront(), zoom: ZOOM_FIT, center: [0, 0],  // center: the image window's middle, mm (u right, v down)
  shown: null,  // geometry of the frame on screen: {pixel (mm per image pixel), width (image pixels)}
  inFlight: false, pending: null, lastUrl: null, frames: 0,
  autoWindow: null, range: null, polls: {}, token: sessionStorage.getItem("fvr-token") || "",
  health: null,
};
function obliqueFront() { const [a, e, r] = PRESETS.side; return mul(fromAngles(a, e, r), ry(35 * DEG)); }

function angles() { return toAngles(state.R).map((x) => Math.round(x * 100) / 100); }

// ------------------------------------------------------------------ helpers
function toast(msg) {
  const t = $("toast"); t.textContent = msg; t.classList.remove("hidden");
  clearTimeout(toast.timer); toast.timer = setTimeout(() => t.classList.add("hidden"), 5000);
}
function authHeaders() { return state.token ? { Authorization: "Bearer " + state.token } : {}; }
async function api(path, opts = {}) {
  const res = await fetch(path, { ...opts, headers: { ...(opts.headers || {}), ...authHeaders() } });
  let body = null;
  if (res.status !== 204) { try { body = await res.json(); } catch (_) { body = null; } }
  if (!res.ok) {
    const detail = body && body.detail ? (typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail)) : res.statusText;
    const err = new Error(detail); err.status = res.status; throw err;
  }
  return body;
}
function fmtShape(s) { return s ? s.join("×") : "?"; }
function fmtSpacing(sp) { return sp ? sp.map((v) => +Number(v).toPrecision(3)).join("×") + " mm" : "?"; }
function hexColor(c) { return c.replace("#", "").toLowerCase(); }

// ------------------------------------------------------------------ geometry (mm)
function imageSide() {
  const vp = $("viewport").getBoundingClientRect();
  const dpr = Math.min(window.devicePixelRatio || 1, 2);
  const side = Math.round(Math.min(vp.width, vp.height) * dpr);
  return Math.max(64, Math.min(1024, side - (side % 8)));
}
function diagonalMm(v) {  // the volume's physical diagonal: it spans the image at zoom 1
  const sp = v.spacing || [1, 1, 1];
  return Math.hypot(...v.shape.map((n, i) => n * sp[i]));
}
function pixelSize(side = imageSide()) { return diagonalMm(state.vol) / side / state.zoom; }  // mm per image pixel
function mmPerScreenPx() {  // mm per CSS pixel of the frame as the next request will show it
  const w = $("frame").getBoundingClientRect().width || imageSide();
  const side = imageSide();
  return pixelSize(side) * side / w;
}
function round6(x) { return Number(x.toPrecision(6)); }

// ------------------------------------------------------------------ view requests
function viewParams(preview) {
  const [az, el, roll] = angles();
  const side = imageSide();
  const q = new URLSearchParams({ azimuth: az, elevation: el, roll: roll, size: side, pixel_size: round6(pixelSize(side)) });
  if (state.center[0] || state.center[1]) q.set("center", `${round6(state.center[0])},${round6(state.center[1])}`);
  if (preview) q.set("preview", "true");
  const depth = parseFloat($("depth").value);
  if (depth > 0) q.set("depth_cue", depth.toFixed(2));
  const shaded = state.vol && state.vol.shading;
  const amb = parseFloat($("ambient").value);
  const lights = shaded ? lightSpec() : "";
  if (lights) q.set("lights", lights);
  if (amb > 0 || lights) q.set("ambient", amb.toFixed(2));
  if ($("xray").checked) q.set("mode", "xray");
  if ($("invert").checked) q.set("invert", "true");
  if ($("clip").checked) q.set("clip", "true");
  const g = parseFloat($("gamma").value);
  if (Math.abs(g - 1) > 1e-6) q.set("gamma", g.toFixed(2));
  if (!$("win-auto").checked && state.range) {
    const [lo, hi] = manualWindow();
    q.set("window", `${lo.toPrecision(6)},${hi.toPrecision(6)}`);
  }
  return q;
}
function lightSpec() {
  const out = [];
  document.querySelectorAll(".light").forEach((row) => {
    if (row.querySelector("input[type=checkbox]").checked)
      out.push(row.querySelector("select").value + ":" + hexColor(row.querySelector("input[type=color]").value));
  });
  return out.join(",");
}

function requestFrame(preview = false) {
  if (!state.vol || state.vol.status !== "ready") return;
  const q = viewParams(preview);
  const fmt = preview ? "jpg" : "png";
  const url = `/api/volumes/${state.vol.id}/view.${fmt}?${q}`;
  if (state.inFlight) { state.pending = { preview }; return; }  // at most one frame in flight: drop stale ones
  state.inFlight = true;
  const t0 = performance.now();
  fetch(url).then(async (res) => {
    if (!res.ok) {
      let d = res.statusText; try { d = (await res.json()).detail; } catch (_) {}
      throw new Error(typeof d === "string" ? d : JSON.stringify(d));
    }
    const win = res.headers.get("X-FVR-Window"), rng = res.headers.get("X-FVR-Range");
    const px = parseFloat(res.headers.get("X-FVR-Pixel-Size") || "NaN");
    const timing = res.headers.get("Server-Timing") || "";
    const blob = await res.blob();
    const objUrl = URL.createObjectURL(blob);
    const img = $("frame");
    await new Promise((ok) => { img.onload = ok; img.onerror = ok; img.src = objUrl; });
    if (state.lastUrl) URL.revokeObjectURL(state.lastUrl);
    state.lastUrl = objUrl;
    img.classList.remove("empty-img");
    $("empty").classList.add("hidden");
    state.frames += 1;
    img.dataset.frames = String(state.frames);
    img.dataset.preview = preview ? "1" : "0";
    if (Number.isFinite(px)) { state.shown = { pixel: px, width: img.naturalWidth }; drawScaleBar(); }
    if (win && $("win-auto").checked) {
      state.autoWindow = win.split(",").map(Number);
      if (rng) state.range = rng.split(",").map(Number);
      syncWindowSliders();
    }
    const ms = performance.now() - t0;
    const srv = parseServerTiming(timing);
    $("timing").textContent = `${preview ? "preview" : "full"} ${res.headers.get("X-FVR-Size") || ""} · ${ms.toFixed(0)} ms` +
      (srv ? ` (render ${srv.render} + encode ${srv.encode} ms)` : "");
  }).catch((e) => toast("view: " + e.message)).finally(() => {
    state.inFlight = false;
    if (state.pending) { const p = state.pending; state.pending = null; requestFrame(p.preview); }
  });
  updateReadout();
}
function parseServerTiming(h) {
  const m = {}; h.split(",").forEach((part) => {
    const mm = part.trim().match(/^(\w+);dur=([\d.]+)/); if (mm) m[mm[1]] = Math.round(parseFloat(mm[2]));
  });
  return "render" in m ? m : null;
}
// a round length (1, 2 or 5 × 10^k mm) about 110 CSS pixels long, drawn over the frame on screen
function niceLength(mm) {
  const k = Math.floor(Math.log10(mm)), m = mm / 10 ** k;
  return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * 10 ** k;
}
function fmtLength(mm) {
  if (mm >= 1000) return `${+(mm / 1000).toPrecision(3)} m`;
  if (mm >= 1) return `${+mm.toPrecision(3)} mm`;
  if (mm >= 1e-3) return `${+(mm * 1000).toPrecision(3)} µm`;
  return `${+(mm * 1e6).toPrecision(3)} nm`;
}
function drawScaleBar() {
  const sb = $("scalebar");
  const w = $("frame").getBoundingClientRect().width;
  if (!state.shown || !w || $("frame").classList.contains("empty-img")) { sb.classList.add("hidden"); return; }
  const perCss = state.shown.pixel * state.shown.width / w;  // mm per CSS pixel of what is on screen
  const len = niceLength(110 * perCss), barPx = len / perCss;
  $("scalebar-bar").style.width = `${barPx.toFixed(1)}px`;
  $("scalebar-label").textContent = fmtLength(len);
  sb.dataset.mm = String(len); sb.dataset.px = barPx.toFixed(2); sb.dataset.mmPerPx = String(perCss);
  sb.classList.remove("hidden");
}
function updateReadout() {
  const [az, el, roll] = angles();
  const el_ = $("angles");
  el_.textContent = `az ${az.toFixed(1)}° · el ${el.toFixed(1)}° · roll ${roll.toFixed(1)}°`;
  el_.dataset.azimuth = az; el_.dataset.elevation = el; el_.dataset.roll = roll;
  const g = $("geom");
  if (state.vol && state.vol.shape) {
    const p = pixelSize();
    g.textContent = `zoom ${state.zoom.toFixed(2)}× · ${p.toPrecision(3)} mm/px` +
      (state.center[0] || state.center[1] ? ` · pan ${state.center[0].toFixed(1)}, ${state.center[1].toFixed(1)} mm` : "");
    g.dataset.zoom = state.zoom; g.dataset.pixelSize = p; g.dataset.cu = state.center[0]; g.dataset.cv = state.center[1];
  } else g.textContent = "";
  $("mode-badge").textContent = $("xray").checked ? "x-ray" : (lightSpec() && state.vol && state.vol.shading ? "lit" : "line integral");
}

// ------------------------------------------------------------------ interaction
// one pointer drags to rotate (shift: roll); ctrl/⌘-drag, alt-drag or the middle button pans;
// two pointers pinch to zoom and pan together; the wheel zooms about the cursor.
let drag = null;
const pointers = new Map();
let fullTimer = null;
function scheduleFull(delay = 120) { clearTimeout(fullTimer); fullTimer = setTimeout(() => requestFrame(false), delay); }
function preview(delay = 180) { requestFrame(true); scheduleFull(delay); }

function frameOffset(x, y) {  // CSS pixels from the frame's centre (where the window's centre is drawn)
  const r = $("frame").getBoundingClientRect();
  return [x - (r.left + r.width / 2), y - (r.top + r.height / 2)];
}
function panBy(dx, dy) {  // the picture follows the pointer
  const k = mmPerScreenPx();
  state.center = [state.center[0] - dx * k, state.center[1] - dy * k];
}
function zoomAbout(factor, x, y) {  // the point under (x, y) stays put
  const before = state.zoom;
  setZoom(state.zoom * factor);
  const f = state.zoom / before;
  if (f === 1) return false;
  if (x !== undefined) {
    const [ox, oy] = frameOffset(x, y);
    const k = mmPerScreenPx() * f;  // mm per CSS pixel before the zoom
    state.center = [state.center[0] + ox * k * (1 - 1 / f), state.center[1] + oy * k * (1 - 1 / f)];
  }
  return true;
}
function resetZoomPan() { setZoom(ZOOM_FIT); state.center = [0, 0]; }
function pinchState() {
  const [a, b] = [...pointers.values()];
  return { dist: Math.max(1, Math.hypot(a.x - b.x, a.y - b.y)), x: (a.x + b.x) / 2, y: (a.y + b.y) / 2 };
}

function setupViewport() {
  const vp = $("viewport");
  vp.addEventListener("pointerdown", (e) => {
    if (!state.vol) return;
    try { vp.setPointerCapture(e.pointerId); } catch (_) { /* a pointer that is not active (synthetic) */ }
    pointers.set(e.pointerId, { x: e.clientX, y: e.clientY });
    vp.focus();
    e.preventDefault();
    if (pointers.size === 2) { drag = { mode: "pinch", ...pinchState(), moved: drag ? drag.moved : false }; }
    else if (pointers.size === 1) {
      const pan = e.ctrlKey || e.metaKey || e.altKey || e.button === 1;
      drag = { mode: pan ? "pan" : "rotate", x: e.clientX, y: e.clientY, id: e.pointerId, moved: false };
      vp.classList.add(pan ? "panning" : "dragging");
    }
  });
  vp.addEventListener("pointermove", (e) => {
    if (!drag || !pointers.has(e.pointerId)) return;
    pointers.set(e.pointerId, { x: e.clientX, y: e.clientY });
    if (drag.mode === "pinch") {
      if (pointers.size < 2) return;
      const now = pinchState();
      panBy(now.x - drag.x, now.y - drag.y);
      zoomAbout(now.dist / drag.dist, now.x, now.y);
      Object.assign(drag, now, { moved: true });
      clearTimeout(fullTimer);
      requestFrame(true);
      return;
    }
    if (e.pointerId !== drag.id) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    if (dx === 0 && dy === 0) return;
    drag.x = e.clientX; drag.y = e.clientY; drag.moved = true;
    if (drag.mode === "pan") panBy(dx, dy);
    else {
      const rect = vp.getBoundingClientRect();
      const k = 270 / Math.max(200, Math.min(rect.width, rect.height));  // degrees per pixel
      if (e.shiftKey) state.R = mul(state.R, rz(-dx * k * DEG));
      else state.R = mul(mul(state.R, ry(-dx * k * DEG)), rx(dy * k * DEG));
      state.R = orthonormalize(state.R);
    }
    clearTimeout(fullTimer);
    requestFrame(true);
  });
  const end = (e) => {
    if (!pointers.has(e.pointerId)) return;
    pointers.delete(e.pointerId);
    if (!drag) return;
    const moved = drag.moved;
    if (pointers.size === 1 && drag.mode === "pinch") {  // one finger left: carry on panning with it
      const [[id, p]] = [...pointers.entries()];
      drag = { mode: "pan", x: p.x, y: p.y, id, moved };
      return;
    }
    if (pointers.size) return;
    drag = null;
    vp.classList.remove("dragging", "panning");
    if (moved) scheduleFull(0);
  };
  vp.addEventListener("pointerup", end);
  vp.addEventListener("pointercancel", end);
  vp.addEventListener("auxclick", (e) => e.preventDefault());
  vp.addEventListener("wheel", (e) => {
    if (!state.vol) return;
    e.preventDefault();
    const dy = e.deltaMode === 1 ? e.deltaY * 33 : e.deltaMode === 2 ? e.deltaY * 400 : e.deltaY;
    if (zoomAbout(Math.exp(-dy * 0.0015), e.clientX, e.clientY)) preview(180);
  }, { passive: false });
  vp.addEventListener("dblclick", () => { if (!state.vol) return; resetZoomPan(); requestFrame(false); });
  vp.addEventListener("keydown", onKey);
  document.addEventListener("keydown", (e) => { if (e.target === document.body) onKey(e); });
}
function onKey(e) {
  if (!state.vol) return;
  const step = (e.shiftKey ? 15 : 5) * DEG;
  let R = null;
  switch (e.key) {
    case "ArrowLeft": R = mul(state.R, ry(step)); break;
    case "ArrowRight": R = mul(state.R, ry(-step)); break;
    case "ArrowUp": R = mul(state.R, rx(-step)); break;
    case "ArrowDown": R = mul(state.R, rx(step)); break;
    case "PageUp": R = mul(state.R, rz(step)); break;
    case "PageDown": R = mul(state.R, rz(-step)); break;
    case "+": case "=": e.preventDefault(); zoomAbout(1.25); return preview(160);
    case "-": case "_": e.preventDefault(); zoomAbout(0.8); return preview(160);
    case "0": e.preventDefault(); resetZoomPan(); return requestFrame(false);
    default: return;
  }
  e.preventDefault();
  state.R = orthonormalize(R);
  if (e.repeat) { requestFrame(true); scheduleFull(160); } else requestFrame(false);
}
function setZoom(z) {
  state.zoom = Math.max(ZOOM_MIN, Math.min(ZOOM_MAX, z));
  $("zoom").value = state.zoom; $("zoom-out").textContent = state.zoom.toFixed(2) + "×";
}

// ------------------------------------------------------------------ controls
function setupControls() {
  const lights = $("lights");
  LIGHT_DEFAULTS.forEach((d, i) => {
    const row = document.createElement("div"); row.className = "light";
    const cb = document.createElement("input"); cb.type = "checkbox"; cb.checked = d.on; cb.setAttribute("aria-label", `light ${i + 1}`);
    const sel = document.createElement("select"); sel.setAttribute("aria-label", `light ${i + 1} direction`);
    DIRECTIONS.forEach((n) => { const o = document.createElement("option"); o.value = n; o.textContent = n; if (n === d.dir) o.selected = true; sel.appendChild(o); });
    const col = document.createElement("input"); col.type = "color"; col.value = d.color; col.setAttribute("aria-label", `light ${i + 1} colour`);
    [cb, sel, col].forEach((el) => el.addEventListener("input", () => { updateReadout(); requestFrame(false); }));
    row.append(cb, sel, col); lights.appendChild(row);
  });
  const live = (id, out, fmt) => {
    $(id).addEventListener("input", () => { $(out).textContent = fmt(parseFloat($(id).value)); requestFrame(true); scheduleFull(200); });
  };
  live("depth", "depth-out", (v) => v.toFixed(2));
  live("ambient", "ambient-out", (v) => (v > 0 ? v.toFixed(2) : "off"));
  live("gamma", "gamma-out", (v) => v.toFixed(2));
  live("level", "level-out", () => manualWindowText());
  live("width", "width-out", () => manualWindowText());
  $("zoom").addEventListener("input", () => { setZoom(parseFloat($("zoom").value)); requestFrame(true); scheduleFull(200); });
  ["xray", "invert", "clip"].forEach((id) => $(id).addEventListener("change", () => { updateReadout(); requestFrame(false); }));
  $("win-auto").addEventListener("change", () => {
    const auto = $("win-auto").checked;
    $("level").disabled = auto; $("width").disabled = auto;
    if (auto) { $("level-out").textContent = "auto"; $("width-out").textContent = "auto"; }
    else { syncWindowSliders(true); }
    requestFrame(false);
  });
  const preset = (name) => () => {  // a new orientation: the pan (in the old image plane) is reset, the zoom kept
    const [a, e, r] = PRESETS[name]; state.R = fromAngles(a, e, r); state.center = [0, 0]; requestFrame(false);
  };
  $("v-front").addEventListener("click", preset("front"));
  $("v-side").addEventListener("click", preset("side"));
  $("v-axial").addEventListener("click", preset("axial"));
  $("v-oblique").addEventListener("click", () => { state.R = obliqueFront(); state.center = [0, 0]; requestFrame(false); });
  $("v-fit").addEventListener("click", () => { resetZoomPan(); requestFrame(false); });
  $("save").addEventListener("click", () => saveView("png"));
  $("save-npy").addEventListener("click", () => saveView("npy"));
  $("token").value = state.token;
  $("token").addEventListener("change", () => { state.token = $("token").value.trim(); sessionStorage.setItem("fvr-token", state.token); });
  window.addEventListener("resize", () => { drawScaleBar(); scheduleFull(250); });
}
// window/level sliders work in [0, 1000] steps across the last frame's value range
function syncWindowSliders(fromAuto = false) {
  if (!state.range || !state.autoWindow) return;
  if ($("win-auto").checked || fromAuto) {
    const [lo, hi] = state.autoWindow, [mn, mx] = state.range, span = Math.max(mx - mn, 1e-12);
    $("level").value = Math.round(((lo + hi) / 2 - mn) / span * 1000);
    $("width").value = Math.max(1, Math.round((hi - lo) / span * 1000));
    if (!$("win-auto").checked) { $("level-out").textContent = manualWindowText(); $("width-out").textContent = manualWindowText(); }
  }
}
function manualWindow() {
  const [mn, mx] = state.range, span = Math.max(mx - mn, 1e-12);
  const level = mn + parseFloat($("level").value) / 1000 * span;
  const width = Math.max(parseFloat($("width").value) / 1000 * span, span * 1e-4);
  return [level - width / 2, level + width / 2];
}
function manualWindowText() {
  if (!state.range) return "–";
  const [lo, hi] = manualWindow();
  return `${lo.toPrecision(3)} … ${hi.toPrecision(3)}`;
}
// "png": the view as shown, at 1024 pixels over the same field of view; "npy": its line
// integrals (float32, value x mm) at the frame's own size, for measurements
async function saveView(kind = "png") {
  if (!state.vol || state.vol.status !== "ready") return toast("no volume to save");
  const q = viewParams(false);
  if (kind === "png") {
    const side = parseInt(q.get("size"), 10);  // the same field of view at 1024 pixels
    q.set("size", "1024"); q.set("pixel_size", round6(pixelSize(side) * side / 1024));
  }
  try {
    const res = await fetch(`/api/volumes/${state.vol.id}/view.${kind}?${q}`);
    if (!res.ok) throw new Error((await res.json()).detail);
    const blob = await res.blob();
    const a = $("save-link");
    const [az, el, roll] = angles();
    a.href = URL.createObjectURL(blob);
    a.download = `${(state.vol.name || "volume").replace(/[^\w.-]+/g, "_")}_az${az.toFixed(0)}_el${el.toFixed(0)}_roll${roll.toFixed(0)}.${kind}`;
    a.click();
    setTimeout(() => URL.revokeObjectURL(a.href), 10000);
  } catch (e) { toast("save: " + e.message); }
}

// ------------------------------------------------------------------ volumes
async function refreshVolumes(selectId) {
  let vols;
  try { vols = await api("/api/volumes"); } catch (e) { toast("volumes: " + e.message); return; }
  const ul = $("volumes"); ul.replaceChildren();
  vols.slice().reverse().forEach((v) => {
    const li = document.createElement("li"); li.dataset.id = v.id;
    if (state.vol && state.vol.id === v.id) li.classList.add("active");
    const name = document.createElement("div"); name.className = "vname"; name.textContent = v.name; name.title = v.name;
    const st = document.createElement("div"); st.className = "vstate " + v.status;
    st.textContent = v.status === "preparing" ? `${Math.round(v.progress * 100)}%` : v.status;
    const meta = document.createElement("div"); meta.className = "vmeta";
    meta.textContent = `${fmtShape(v.shape)} ${v.dtype} · ${fmtSpacing(v.spacing)} · ${v.quality}${v.shading ? " · shaded" : ""}${v.source === "demo" ? " · demo" : ""}`;
    const del = document.createElement("button"); del.className = "del"; del.type = "button"; del.textContent = "delete";
    del.addEventListener("click", async (e) => {
      e.stopPropagation();
      try { await api(`/api/volumes/${v.id}`, { method: "DELETE" }); } catch (err) { if (err.status === 401) askToken(); toast("delete: " + err.message); return; }
      if (state.vol && state.vol.id === v.id) { state.vol = null; clearView(); }
      refreshVolumes();
    });
    li.append(name, st, meta, del);
    li.addEventListener("click", () => selectVolume(v));
    ul.appendChild(li);
    if (v.status === "preparing") poll(v.id);
  });
  const pick = selectId ? vols.find((v) => v.id === selectId) : (!state.vol && vols.length ? vols[vols.length - 1] : null);
  if (pick) selectVolume(pick);
}
function clearView() {
  $("frame").classList.add("empty-img"); $("empty").classList.remove("hidden"); $("vol-title").textContent = "no volume";
  state.shown = null; drawScaleBar();
}
function selectVolume(v) {
  const changed = !state.vol || state.vol.id !== v.id;
  state.vol = v;
  document.querySelectorAll("#volumes li").forEach((li) => li.classList.toggle("active", li.dataset.id === v.id));
  $("vol-title").textContent = `${v.name} · ${fmtShape(v.shape)} ${v.dtype}\nvoxels ${fmtSpacing(v.spacing)}` +
    (v.reoriented ? `\nreoriented: ${v.reoriented}` : "");
  $("lights").classList.toggle("disabled", !v.shading);
  $("shade-note").textContent = v.shading ? "Hemispherical lights (up to 3 here, 8 in the API)." : "This volume was prepared without shading: lights are off.";
  if (changed) { state.autoWindow = null; state.range = null; state.center = [0, 0]; }
  updateReadout();
  if (v.status === "ready") requestFrame(false);
  else { clearView(); $("vol-title").textContent = `${v.name} · ${v.status}`; $("empty").textContent = v.status === "failed" ? `Failed: ${v.error}` : "Preparing…"; }
}

// ------------------------------------------------------------------ upload
function setProgress(frac, kind, text, err = false) {
  const bar = $("progress-bar");
  bar.style.width = `${Math.round(Math.max(0, Math.min(1, frac)) * 100)}%`;
  bar.className = "bar " + (kind || "");
  const st = $("up-status"); st.textContent = text; st.classList.toggle("err", !!err);
}
function askToken() { $("token-row").classList.remove("hidden"); $("token").focus(); }
function uploadFile(file) {
  if (!file) return;
  const q = new URLSearchParams({ quality: $("up-quality").value, shading: $("up-shading").checked });
  const spacing = $("up-spacing").value.trim();
  if (spacing) {
    const sp = spacing.split(/[,x× ]+/).filter(Boolean).map(Number);
    if (sp.length !== 3 || !sp.every((v) => Number.isFinite(v) && v > 0)) { setProgress(0, "", "spacing must be three positive numbers z,y,x in mm", true); $("up-spacing").focus(); return; }
    q.set("spacing", sp.join(","));
  }
  if (/\.raw$/i.test(file.name)) {
    const shape = $("raw-shape").value.trim();
    if (!shape) { $("raw-opts").classList.remove("hidden"); setProgress(0, "", "a .raw file needs its shape z,y,x", true); $("raw-shape").focus(); return; }
    q.set("shape", shape); q.set("dtype", $("raw-dtype").value); q.set("byteorder", $("raw-order").value);
  } else if (mayNeedLayout(file.name) && !$("raw-opts").classList.contains("hidden") && $("raw-shape").value.trim()) {
    // raw slices in an archive, or an atlas image: the layout the server asked for after a first attempt
    q.set("shape", $("raw-shape").value.trim()); q.set("dtype", $("raw-dtype").value); q.set("byteorder", $("raw-order").value);
  }
  const fd = new FormData(); fd.append("file", file, file.name);
  const xhr = new XMLHttpRequest();
  xhr.open("POST", "/api/volumes?" + q);
  if (state.token) xhr.setRequestHeader("Authorization", "Bearer " + state.token);
  xhr.upload.onprogress = (e) => { if (e.lengthComputable) setProgress(e.loaded / e.total, "", `Uploading ${file.name}: ${Math.round(100 * e.loaded / e.total)}%`); };
  xhr.onerror = () => setProgress(0, "", "upload failed (connection)", true);
  xhr.onload = () => {
    let body = {}; try { body = JSON.parse(xhr.responseText); } catch (_) {}
    if (xhr.status === 401) { askToken(); setProgress(0, "", "a token is needed to upload", true); return; }
    if (xhr.status !== 202) {
      const d = body.detail ? (typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail)) : xhr.statusText;
      if (mayNeedLayout(file.name) && /raw slices need shape|atlas needs shape/.test(d)) {
        $("raw-opts").classList.remove("hidden"); $("raw-shape").focus();
        // the server's guess for raw slices of equal size (square slices), to check and confirm
        // (this answer means no shape was sent, so a value in the field is not this file's)
        const g = /shape=(\d+,\d+,\d+) dtype=(\w+)/.exec(d), bo = /byteorder=(little|big)/.exec(d);
        if (g) { $("raw-shape").value = g[1]; $("raw-dtype").value = g[2]; }
        if (bo) $("raw-order").value = bo[1];
        setProgress(0, "", /atlas/.test(d)
          ? `${file.name} is one image: to read it as an atlas of tiles, enter shape z,y,x (z tiles of y × x, row by row), then drop it again`
          : `${file.name} holds raw slices: ${g ? "check the guessed" : "enter their"} shape z,y,x (z = the number of slices), dtype and byte order${bo ? " (guessed too)" : ""}, then drop it again`, true);
        return;
      }
      setProgress(0, "", `${xhr.status}: ${d}`, true); return;
    }
    setProgress(body.progress || 0.1, "prep", `Preparing ${body.name}…`);
    state.vol = null;
    refreshVolumes(body.status === "ready" ? body.id : null).then(() => poll(body.id, true));
  };
  setProgress(0, "", `Uploading ${file.name}…`);
  xhr.send(fd);
}
function poll(id, select = false) {
  if (state.polls[id]) { if (select) state.polls[id].select = true; return; }
  const p = state.polls[id] = { select };
  const tick = async () => {
    let v;
    try { v = await api(`/api/volumes/${id}`); } catch (e) { delete state.polls[id]; return; }
    if (v.status === "preparing") {
      if (p.select) setProgress(v.progress, "prep", `Preparing ${v.name}: ${Math.round(v.progress * 100)}% (${v.stage})`);
      const li = document.querySelector(`#volumes li[data-id="${id}"] .vstate`); if (li) li.textContent = `${Math.round(v.progress * 100)}%`;
      setTimeout(tick, 250); return;
    }
    delete state.polls[id];
    if (v.status === "ready") { if (p.select) setProgress(1, "done", `Ready: ${v.name} (${fmtShape(v.shape)} prepared in ${v.prepare_seconds ?? "?"} s)`); }
    else if (p.select) setProgress(0, "", `Failed: ${v.error}`, true);
    await refreshVolumes(p.select ? id : null);
  };
  tick();
}
// archives (raw slices in them) and single images (atlases of tiles) may need the layout fields
function mayNeedLayout(name) { return /\.(zip|tar|tgz|tbz2?|txz|tar\.(gz|bz2|xz)|png|jpe?g|bmp|p[gpn]m|tiff?)$/i.test(name); }
// the raw layout fields: shown for .raw files, kept as they are for archives and images, else hidden
function rawOptsFor(f) { if (f && !mayNeedLayout(f.name)) $("raw-opts").classList.toggle("hidden", !/\.raw$/i.test(f.name)); }
function setupUpload() {
  const input = $("file"), drop = $("drop");
  input.addEventListener("change", () => {
    const f = input.files[0];
    rawOptsFor(f);
    if (f && /\.raw$/i.test(f.name) && !$("raw-shape").value.trim()) { setProgress(0, "", "enter the raw shape z,y,x, then choose the file again", true); input.value = ""; return; }
    uploadFile(f); input.value = "";
  });
  ["dragenter", "dragover"].forEach((t) => drop.addEventListener(t, (e) => { e.preventDefault(); drop.classList.add("over"); }));
  ["dragleave", "drop"].forEach((t) => drop.addEventListener(t, (e) => { e.preventDefault(); drop.classList.remove("over"); }));
  drop.addEventListener("drop", (e) => { const f = e.dataTransfer.files[0]; if (f) { rawOptsFor(f); uploadFile(f); } });
  drop.addEventListener("keydown", (e) => { if (e.key === "Enter" || e.key === " ") { e.preventDefault(); input.click(); } });
  // dropping anywhere on the page uploads too
  document.addEventListener("dragover", (e) => e.preventDefault());
  document.addEventListener("drop", (e) => { if (e.target.closest && e.target.closest("#drop")) return; e.preventDefault(); const f = e.dataTransfer.files[0]; if (f) { rawOptsFor(f); uploadFile(f); } });
}

// ------------------------------------------------------------------ start
async function start() {
  setupViewport(); setupControls(); setupUpload(); updateReadout();
  try {
    state.health = await api("/api/health");
    const h = $("health"); h.textContent = `ready · ${state.health.threading_layer} · warm-up ${state.health.warm_seconds.toFixed(1)} s`; h.classList.add("ok");
    if (state.health.auth) $("token-row").classList.remove("hidden");
  } catch (e) { $("health").textContent = "server unreachable"; $("health").classList.add("bad"); }
  await refreshVolumes();
}
document.addEventListener("DOMContentLoaded", start);
