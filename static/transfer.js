// fvr-numba: the transfer-function editor of a basis volume (uploaded with basis=K), drawn over
// the histogram of the volume's values.  No framework: app.js makes one with createTransferEditor.
//
// t(value) is piecewise linear through its knots (sorted by value, t in [0, 1]); the first and
// last knots sit on the basis' first and last knots (they move up and down only).  It starts as
// the ramp from 0 at the first basis knot to 1 at the last (the volume's values, scaled to
// [0, 1]).  A knot dropped within SNAP_PX of a basis knot lands on it: a transfer function whose
// knots are basis knots is rendered exactly, any other by its projection onto the basis.
// Pointer events (mouse, pen, touch): drag a knot; double-click (double-tap) adds one; dragging
// one off the canvas or right-clicking it removes it.  Keys on the focused canvas: [ ] (or
// Home/End) choose a knot, arrows move it (shift: finer), Insert or + adds one after it, Delete
// removes it.
"use strict";

const TF_SNAP_PX = 6, TF_HIT_PX = { mouse: 9, pen: 12, touch: 18 }, TF_OFF_PX = 28, TF_MAX_KNOTS = 48;
const TF_PAD = { l: 8, r: 8, t: 10, b: 22 };

function createTransferEditor(canvas, { onPreview, onCommit, onChange }) {
  const ed = { basis: null, hist: null, knots: [], sel: 0, drag: null, lastTap: null };

  // ---- geometry: canvas CSS pixels <-> (value, t)
  const box = () => { const r = canvas.getBoundingClientRect(); return { w: r.width, h: r.height, r }; };
  const lo = () => ed.basis[0], hi = () => ed.basis[ed.basis.length - 1];
  const xOf = (v, b = box()) => TF_PAD.l + (v - lo()) / (hi() - lo()) * (b.w - TF_PAD.l - TF_PAD.r);
  const yOf = (t, b = box()) => TF_PAD.t + (1 - t) * (b.h - TF_PAD.t - TF_PAD.b);
  const vOf = (x, b = box()) => lo() + (x - TF_PAD.l) / (b.w - TF_PAD.l - TF_PAD.r) * (hi() - lo());
  const tOf = (y, b = box()) => 1 - (y - TF_PAD.t) / (b.h - TF_PAD.t - TF_PAD.b);
  const clamp = (x, a, b) => Math.max(a, Math.min(b, x));
  const minGap = () => (hi() - lo()) / 1000;

  // ---- the transfer= string: a basis knot's value exactly (so the server sees a basis knot), others to 6 digits
  const fmtV = (v) => (ed.basis.includes(v) ? String(v) : String(Number(v.toPrecision(6))));
  const fmtT = (t) => String(Math.round(t * 1000) / 1000);
  ed.value = () => ed.knots.map((k) => `${fmtV(k.v)}:${fmtT(k.t)}`).join(",");
  ed.ramp = () => [{ v: lo(), t: 0 }, { v: hi(), t: 1 }];

  function changed(kind) {  // kind: "preview" (while dragging), "commit" (a full frame) or "" (redraw only)
    draw(); describe(); onChange(ed.value());
    if (kind === "preview") onPreview(); else if (kind === "commit") onCommit();
  }
  // a new volume: its basis knots and (once fetched) its histogram; the curve starts as the ramp
  ed.setVolume = (basis, hist) => {
    ed.basis = basis.slice(); ed.hist = hist || null; ed.knots = ed.ramp(); ed.sel = 0; ed.drag = null;
    changed("");
  };
  ed.setHistogram = (hist) => { ed.hist = hist; draw(); };
  ed.reset = () => { ed.knots = ed.ramp(); ed.sel = 0; changed("commit"); };
  // "v0:t0,v1:t1,...": strictly increasing finite values inside the basis' range, t in [0, 1];
  // the curve is extended flat to the range's ends (as the server's interpolation does); an error names what is wrong
  ed.setFromString = (text) => {
    const pairs = String(text).split(",").map((p) => p.trim()).filter(Boolean).map((p) => p.split(":").map((s) => Number(s.trim())));
    if (pairs.length < 2 || pairs.some((p) => p.length !== 2 || !p.every(Number.isFinite))) return "give at least two value:t pairs, e.g. 0:0,100:1";
    if (pairs.some((p, i) => i && p[0] <= pairs[i - 1][0])) return "the values must be strictly increasing";
    if (pairs.some((p) => p[0] < lo() || p[0] > hi())) return `the values must lie in ${fmtV(lo())} … ${fmtV(hi())}`;
    if (pairs.some((p) => p[1] < 0 || p[1] > 1)) return "t must lie in 0 … 1";
    const ks = pairs.map(([v, t]) => ({ v: snapExact(v), t }));
    if (ks[0].v > lo()) ks.unshift({ v: lo(), t: ks[0].t });
    if (ks[ks.length - 1].v < hi()) ks.push({ v: hi(), t: ks[ks.length - 1].t });
    if (ks.length > TF_MAX_KNOTS) return `at most ${TF_MAX_KNOTS} knots`;
    ed.knots = ks; ed.sel = clamp(ed.sel, 0, ks.length - 1); changed("commit");
    return "";
  };
  const snapExact = (v) => ed.basis.find((b) => Math.abs(b - v) <= 1e-9 * (hi() - lo())) ?? v;

  // ---- drawing: the histogram (log counts), the basis knots on the axis, the curve and its knots
  function draw() {
    if (!ed.basis) return;
    const b = box(), dpr = Math.min(window.devicePixelRatio || 1, 2);
    if (!b.w || !b.h) return;
    canvas.width = Math.round(b.w * dpr); canvas.height = Math.round(b.h * dpr);
    const g = canvas.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, b.w, b.h);
    const y0 = yOf(0, b), y1 = yOf(1, b);
    g.fillStyle = "#0d131d"; g.fillRect(TF_PAD.l, y1, b.w - TF_PAD.l - TF_PAD.r, y0 - y1);
    drawHistogram(g, b, y0, y1);
    drawAxis(g, b, y0, y1);
    drawCurve(g, b);
  }
  function drawHistogram(g, b, y0, y1) {
    if (!ed.hist || !ed.hist.counts || !ed.hist.counts.length) return;
    const c = ed.hist.counts, e = ed.hist.edges, top = Math.log1p(Math.max(...c)) || 1;
    g.beginPath(); g.moveTo(xOf(e[0], b), y0);  // one step outline (no seams between the bins)
    for (let i = 0; i < c.length; i++) {
      const y = y0 - (y0 - y1) * Math.log1p(c[i]) / top;
      g.lineTo(xOf(e[i], b), y); g.lineTo(xOf(e[i + 1], b), y);
    }
    g.lineTo(xOf(e[c.length], b), y0); g.closePath();
    g.fillStyle = "#2f4a72"; g.fill();
  }
  function drawAxis(g, b, y0, y1) {
    g.strokeStyle = "#243047"; g.lineWidth = 1; g.setLineDash([2, 3]);
    g.beginPath(); g.moveTo(TF_PAD.l, y1 + 0.5); g.lineTo(b.w - TF_PAD.r, y1 + 0.5); g.stroke();  // t = 1
    g.setLineDash([]);
    g.fillStyle = "#8592a8"; g.strokeStyle = "#8592a8";
    for (const v of ed.basis) {  // the basis knots: ticks under the axis (a faint line up the plot)
      const x = Math.round(xOf(v, b)) + 0.5;
      g.globalAlpha = 0.25; g.beginPath(); g.moveTo(x, y1); g.lineTo(x, y0); g.stroke(); g.globalAlpha = 1;
      g.beginPath(); g.moveTo(x, y0 + 1); g.lineTo(x - 3.5, y0 + 7); g.lineTo(x + 3.5, y0 + 7); g.closePath(); g.fill();
    }
    g.font = "10.5px ui-monospace, 'DejaVu Sans Mono', monospace"; g.textBaseline = "bottom";
    g.textAlign = "left"; g.fillText(fmtTick(lo()), TF_PAD.l, b.h - 1);
    g.textAlign = "right"; g.fillText(fmtTick(hi()), b.w - TF_PAD.r, b.h - 1);
    const k = ed.knots[ed.sel], active = k && (ed.drag || document.activeElement === canvas);  // the chosen knot
    const label = !active ? "value" : ed.drag && ed.drag.off ? "release to remove" : `value ${fmtTick(k.v)} · t ${fmtT(k.t)}`;
    if (active) g.fillStyle = "#e6edf7";
    g.textAlign = "center"; g.fillText(label, b.w / 2, b.h - 1);
  }
  const fmtTick = (v) => String(Number(v.toPrecision(4)));
  function drawCurve(g, b) {
    const pts = ed.knots.map((k) => [xOf(k.v, b), yOf(k.t, b)]);
    g.beginPath(); pts.forEach(([x, y], i) => (i ? g.lineTo(x, y) : g.moveTo(x, y)));
    g.lineTo(pts[pts.length - 1][0], yOf(0, b)); g.lineTo(pts[0][0], yOf(0, b)); g.closePath();
    g.fillStyle = "rgba(79, 157, 255, 0.14)"; g.fill();
    g.beginPath(); pts.forEach(([x, y], i) => (i ? g.lineTo(x, y) : g.moveTo(x, y)));
    g.strokeStyle = "#4f9dff"; g.lineWidth = 2; g.stroke();
    pts.forEach(([x, y], i) => {
      const off = ed.drag && ed.drag.i === i && ed.drag.off, sel = i === ed.sel && document.activeElement === canvas;
      g.beginPath(); g.arc(x, y, sel ? 6 : 4.5, 0, 2 * Math.PI);
      g.fillStyle = off ? "rgba(255, 92, 108, 0.5)" : ed.basis.includes(ed.knots[i].v) ? "#e6edf7" : "#ffd75e";
      g.fill(); g.lineWidth = sel ? 2 : 1; g.strokeStyle = sel ? "#4f9dff" : "#000"; g.stroke();
    });
  }
  // the canvas's text for screen readers and the tests: the knots, and the chosen one
  function describe() {
    const k = ed.knots[ed.sel];
    canvas.dataset.knots = String(ed.knots.length);
    if (k) canvas.setAttribute("aria-valuenow", fmtT(k.t));
    canvas.setAttribute("aria-valuetext", k ? `knot ${ed.sel + 1} of ${ed.knots.length}: value ${fmtTick(k.v)}, t ${fmtT(k.t)}` : "");
  }

  // ---- pointer: drag a knot, double-tap to add, drag off or right-click to remove
  const hit = (x, y, type) => {
    const b = box(); let best = -1, bd = TF_HIT_PX[type] || TF_HIT_PX.mouse;
    ed.knots.forEach((k, i) => { const d = Math.hypot(xOf(k.v, b) - x, yOf(k.t, b) - y); if (d <= bd) { bd = d; best = i; } });
    return best;
  };
  const local = (e) => { const r = canvas.getBoundingClientRect(); return [e.clientX - r.left, e.clientY - r.top]; };
  function place(i, x, y, free) {  // knot i to the pointer: between its neighbours, snapped to a basis knot
    const b = box(), k = ed.knots[i], last = ed.knots.length - 1;
    k.t = clamp(Math.round(tOf(y, b) * 1000) / 1000, 0, 1);
    if (i === 0 || i === last) return;
    let v = clamp(vOf(x, b), ed.knots[i - 1].v + minGap(), ed.knots[i + 1].v - minGap());
    if (!free) {
      const near = ed.basis.find((bv) => Math.abs(xOf(bv, b) - xOf(v, b)) <= TF_SNAP_PX);
      if (near !== undefined && near > ed.knots[i - 1].v && near < ed.knots[i + 1].v) v = near;
    }
    k.v = v;
  }
  function addAt(x, y) {
    if (ed.knots.length >= TF_MAX_KNOTS) return -1;
    const v = vOf(x), i = ed.knots.findIndex((k) => k.v > v);
    if (i <= 0 || v - ed.knots[i - 1].v < minGap() || ed.knots[i].v - v < minGap()) return -1;
    ed.knots.splice(i, 0, { v, t: 0 }); place(i, x, y, false);
    return i;
  }
  function remove(i) {
    if (i <= 0 || i >= ed.knots.length - 1) return false;  // the end knots stay
    ed.knots.splice(i, 1); ed.sel = Math.min(ed.sel, ed.knots.length - 1);
    return true;
  }
  canvas.addEventListener("pointerdown", (e) => {
    if (!ed.basis || e.button > 0) return;
    e.preventDefault(); canvas.focus();
    const [x, y] = local(e), now = performance.now();
    let i = hit(x, y, e.pointerType);
    const tap = ed.lastTap, double = tap && now - tap.at < 400 && Math.hypot(tap.x - x, tap.y - y) < 14;
    ed.lastTap = { at: now, x, y };
    if (i < 0 && double) { i = addAt(x, y); ed.lastTap = null; if (i >= 0) { ed.sel = i; changed("commit"); } return; }
    if (i < 0) return;
    try { canvas.setPointerCapture(e.pointerId); } catch (_) { /* a synthetic pointer */ }
    ed.sel = i; ed.drag = { i, id: e.pointerId, moved: false, off: false };
    draw(); describe();
  });
  canvas.addEventListener("pointermove", (e) => {
    const d = ed.drag;
    if (!d || e.pointerId !== d.id) return;
    const [x, y] = local(e), b = box();
    const inner = d.i > 0 && d.i < ed.knots.length - 1;
    d.off = inner && (x < -TF_OFF_PX || x > b.w + TF_OFF_PX || y < -TF_OFF_PX || y > b.h + TF_OFF_PX);
    if (!d.off) place(d.i, x, y, e.shiftKey);
    d.moved = true; ed.lastTap = null;
    changed(d.off ? "" : "preview");
  });
  const release = (e) => {
    const d = ed.drag;
    if (!d || e.pointerId !== d.id) return;
    ed.drag = null;
    if (d.off) remove(d.i);
    changed(d.moved ? "commit" : "");
  };
  canvas.addEventListener("pointerup", release);
  canvas.addEventListener("pointercancel", release);
  canvas.addEventListener("contextmenu", (e) => {
    e.preventDefault();
    const [x, y] = local(e), i = hit(x, y, "mouse");
    if (i >= 0 && remove(i)) changed("commit");
  });
  canvas.addEventListener("dblclick", (e) => e.preventDefault());  // pointerdown handles it (touch too)
  canvas.addEventListener("focus", () => { draw(); describe(); });
  canvas.addEventListener("blur", draw);

  // ---- keyboard: [ ] Home End choose, arrows move (shift: finer), Insert/+ add, Delete remove
  canvas.addEventListener("keydown", (e) => {
    if (!ed.basis || e.ctrlKey || e.metaKey || e.altKey) return;
    const n = ed.knots.length, k = ed.knots[ed.sel], fine = e.shiftKey;
    const dv = (hi() - lo()) / (fine ? 200 : 40), dt = fine ? 0.01 : 0.05;
    let kind = "preview";
    switch (e.key) {
      case "[": ed.sel = Math.max(0, ed.sel - 1); kind = ""; break;
      case "]": ed.sel = Math.min(n - 1, ed.sel + 1); kind = ""; break;
      case "Home": ed.sel = 0; kind = ""; break;
      case "End": ed.sel = n - 1; kind = ""; break;
      case "ArrowUp": k.t = clamp(Math.round((k.t + dt) * 1000) / 1000, 0, 1); break;
      case "ArrowDown": k.t = clamp(Math.round((k.t - dt) * 1000) / 1000, 0, 1); break;
      case "ArrowLeft": case "ArrowRight": {
        if (ed.sel === 0 || ed.sel === n - 1) return;
        const v = k.v + (e.key === "ArrowLeft" ? -dv : dv);
        k.v = clamp(v, ed.knots[ed.sel - 1].v + minGap(), ed.knots[ed.sel + 1].v - minGap());
        break;
      }
      case "Insert": case "+": {
        const j = Math.min(ed.sel, n - 2), a = ed.knots[j], c = ed.knots[j + 1];
        if (c.v - a.v < 3 * minGap() || n >= TF_MAX_KNOTS) return;
        ed.knots.splice(j + 1, 0, { v: (a.v + c.v) / 2, t: Math.round((a.t + c.t) * 500) / 1000 }); ed.sel = j + 1;
        kind = "commit"; break;
      }
      case "Delete": case "Backspace": if (!remove(ed.sel)) return; kind = "commit"; break;
      default: return;
    }
    e.preventDefault(); e.stopPropagation();
    changed(kind);
  });
  canvas.addEventListener("keyup", (e) => { if (e.key.startsWith("Arrow")) onCommit(); });
  window.addEventListener("resize", draw);
  return ed;
}
