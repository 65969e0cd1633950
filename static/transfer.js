// fvr-numba: the transfer-function editor of a basis volume (uploaded with basis=K), drawn over
// the histogram of the volume's values.  No framework: app.js makes one (new TransferEditor(canvas, callbacks)).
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

const tfClamp = (x, a, b) => Math.max(a, Math.min(b, x));
const tfFmtT = (t) => String(Math.round(t * 1000) / 1000);
const tfFmtTick = (v) => String(Number(v.toPrecision(4)));

class TransferEditor {
  // callbacks: onPreview() while dragging, onCommit() for a full frame, onChange(text) with the transfer= string
  constructor(canvas, { onPreview, onCommit, onChange }) {
    Object.assign(this, { canvas, onPreview, onCommit, onChange });
    Object.assign(this, { basis: null, hist: null, knots: [], sel: 0, drag: null, lastTap: null });
    this.listenPointer(); this.listenKeys();
    canvas.addEventListener("focus", () => { this.draw(); this.describe(); });
    canvas.addEventListener("blur", () => this.draw());
    window.addEventListener("resize", () => this.draw());
  }

  // ---- geometry: canvas CSS pixels <-> (value, t)
  box() { const r = this.canvas.getBoundingClientRect(); return { w: r.width, h: r.height }; }
  get lo() { return this.basis[0]; }
  get hi() { return this.basis[this.basis.length - 1]; }
  minGap() { return (this.hi - this.lo) / 1000; }
  xOf(v, b = this.box()) { return TF_PAD.l + (v - this.lo) / (this.hi - this.lo) * (b.w - TF_PAD.l - TF_PAD.r); }
  yOf(t, b = this.box()) { return TF_PAD.t + (1 - t) * (b.h - TF_PAD.t - TF_PAD.b); }
  vOf(x, b = this.box()) { return this.lo + (x - TF_PAD.l) / (b.w - TF_PAD.l - TF_PAD.r) * (this.hi - this.lo); }
  tOf(y, b = this.box()) { return 1 - (y - TF_PAD.t) / (b.h - TF_PAD.t - TF_PAD.b); }

  // ---- the transfer= string: a basis knot's value exactly (so that the server sees a basis knot), others to 6 digits
  fmtV(v) { return this.basis.includes(v) ? String(v) : String(Number(v.toPrecision(6))); }
  value() { return this.knots.map((k) => `${this.fmtV(k.v)}:${tfFmtT(k.t)}`).join(","); }
  ramp() { return [{ v: this.lo, t: 0 }, { v: this.hi, t: 1 }]; }
  snapExact(v) { return this.basis.find((b) => Math.abs(b - v) <= 1e-9 * (this.hi - this.lo)) ?? v; }

  changed(kind) {  // kind: "preview" (while dragging), "commit" (a full frame) or "" (redraw only)
    this.draw(); this.describe(); this.onChange(this.value());
    if (kind === "preview") this.onPreview(); else if (kind === "commit") this.onCommit();
  }
  // a new volume: its basis knots and (once fetched) its histogram; the curve starts as the ramp
  setVolume(basis, hist) {
    Object.assign(this, { basis: basis.slice(), hist: hist || null, sel: 0, drag: null });
    this.knots = this.ramp(); this.changed("");
  }
  setHistogram(hist) { this.hist = hist; this.draw(); }
  reset() { this.knots = this.ramp(); this.sel = 0; this.changed("commit"); }
  // "v0:t0,v1:t1,...": strictly increasing finite values inside the basis' range, t in [0, 1]; the
  // curve is extended flat to the range's ends (as the server's interpolation does).  Returns ""
  // when applied, else what is wrong.
  setFromString(text) {
    const pairs = String(text).split(",").map((p) => p.trim()).filter(Boolean).map((p) => p.split(":").map((s) => Number(s.trim())));
    if (pairs.length < 2 || pairs.some((p) => p.length !== 2 || !p.every(Number.isFinite))) return "give at least two value:t pairs, e.g. 0:0,100:1";
    if (pairs.some((p, i) => i && p[0] <= pairs[i - 1][0])) return "the values must be strictly increasing";
    if (pairs.some((p) => p[0] < this.lo || p[0] > this.hi)) return `the values must lie in ${this.fmtV(this.lo)} … ${this.fmtV(this.hi)}`;
    if (pairs.some((p) => p[1] < 0 || p[1] > 1)) return "t must lie in 0 … 1";
    const ks = pairs.map(([v, t]) => ({ v: this.snapExact(v), t }));
    if (ks[0].v > this.lo) ks.unshift({ v: this.lo, t: ks[0].t });
    if (ks[ks.length - 1].v < this.hi) ks.push({ v: this.hi, t: ks[ks.length - 1].t });
    if (ks.length > TF_MAX_KNOTS) return `at most ${TF_MAX_KNOTS} knots`;
    this.knots = ks; this.sel = tfClamp(this.sel, 0, ks.length - 1); this.changed("commit");
    return "";
  }

  // ---- drawing: the histogram (log counts), the basis knots on the axis, the curve and its knots
  draw() {
    if (!this.basis) return;
    const b = this.box(), dpr = Math.min(window.devicePixelRatio || 1, 2);
    if (!b.w || !b.h) return;
    this.canvas.width = Math.round(b.w * dpr); this.canvas.height = Math.round(b.h * dpr);
    const g = this.canvas.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, b.w, b.h);
    const y0 = this.yOf(0, b), y1 = this.yOf(1, b);
    g.fillStyle = "#0d131d"; g.fillRect(TF_PAD.l, y1, b.w - TF_PAD.l - TF_PAD.r, y0 - y1);
    this.drawHistogram(g, b, y0, y1);
    this.drawAxis(g, b, y0, y1);
    this.drawCurve(g, b);
  }
  drawHistogram(g, b, y0, y1) {
    const h = this.hist;
    if (!h || !h.counts || !h.counts.length) return;
    const c = h.counts, e = h.edges, top = Math.log1p(Math.max(...c)) || 1;
    g.beginPath(); g.moveTo(this.xOf(e[0], b), y0);  // one step outline (no seams between the bins)
    for (let i = 0; i < c.length; i++) {
      const y = y0 - (y0 - y1) * Math.log1p(c[i]) / top;
      g.lineTo(this.xOf(e[i], b), y); g.lineTo(this.xOf(e[i + 1], b), y);
    }
    g.lineTo(this.xOf(e[c.length], b), y0); g.closePath();
    g.fillStyle = "#2f4a72"; g.fill();
  }
  drawAxis(g, b, y0, y1) {
    g.strokeStyle = "#243047"; g.lineWidth = 1; g.setLineDash([2, 3]);
    g.beginPath(); g.moveTo(TF_PAD.l, y1 + 0.5); g.lineTo(b.w - TF_PAD.r, y1 + 0.5); g.stroke();  // t = 1
    g.setLineDash([]);
    g.fillStyle = "#8592a8"; g.strokeStyle = "#8592a8";
    for (const v of this.basis) {  // the basis knots: triangles under the axis (a faint line up the plot)
      const x = Math.round(this.xOf(v, b)) + 0.5;
      g.globalAlpha = 0.25; g.beginPath(); g.moveTo(x, y1); g.lineTo(x, y0); g.stroke(); g.globalAlpha = 1;
      g.beginPath(); g.moveTo(x, y0 + 1); g.lineTo(x - 3.5, y0 + 7); g.lineTo(x + 3.5, y0 + 7); g.closePath(); g.fill();
    }
    g.font = "10.5px ui-monospace, 'DejaVu Sans Mono', monospace"; g.textBaseline = "bottom";
    g.textAlign = "left"; g.fillText(tfFmtTick(this.lo), TF_PAD.l, b.h - 1);
    g.textAlign = "right"; g.fillText(tfFmtTick(this.hi), b.w - TF_PAD.r, b.h - 1);
    const k = this.knots[this.sel], active = k && (this.drag || document.activeElement === this.canvas);  // the chosen knot
    const label = !active ? "value" : this.drag && this.drag.off ? "release to remove" : `value ${tfFmtTick(k.v)} · t ${tfFmtT(k.t)}`;
    if (active) g.fillStyle = "#e6edf7";
    g.textAlign = "center"; g.fillText(label, b.w / 2, b.h - 1);
  }
  drawCurve(g, b) {
    const pts = this.knots.map((k) => [this.xOf(k.v, b), this.yOf(k.t, b)]);
    const path = () => { g.beginPath(); pts.forEach(([x, y], i) => (i ? g.lineTo(x, y) : g.moveTo(x, y))); };
    path(); g.lineTo(pts[pts.length - 1][0], this.yOf(0, b)); g.lineTo(pts[0][0], this.yOf(0, b)); g.closePath();
    g.fillStyle = "rgba(79, 157, 255, 0.14)"; g.fill();
    path(); g.strokeStyle = "#4f9dff"; g.lineWidth = 2; g.stroke();
    pts.forEach(([x, y], i) => {
      const off = this.drag && this.drag.i === i && this.drag.off, sel = i === this.sel && document.activeElement === this.canvas;
      g.beginPath(); g.arc(x, y, sel ? 6 : 4.5, 0, 2 * Math.PI);
      g.fillStyle = off ? "rgba(255, 92, 108, 0.5)" : this.basis.includes(this.knots[i].v) ? "#e6edf7" : "#ffd75e";
      g.fill(); g.lineWidth = sel ? 2 : 1; g.strokeStyle = sel ? "#4f9dff" : "#000"; g.stroke();
    });
  }
  // the canvas's text for screen readers and the tests: the knots, and the chosen one
  describe() {
    const k = this.knots[this.sel], c = this.canvas;
    c.dataset.knots = String(this.knots.length);
    if (k) c.setAttribute("aria-valuenow", tfFmtT(k.t));
    c.setAttribute("aria-valuetext", k ? `knot ${this.sel + 1} of ${this.knots.length}: value ${tfFmtTick(k.v)}, t ${tfFmtT(k.t)}` : "");
  }

  // ---- editing
  hit(x, y, type) {  // the knot under (x, y), or -1
    const b = this.box(); let best = -1, bd = TF_HIT_PX[type] || TF_HIT_PX.mouse;
    this.knots.forEach((k, i) => { const d = Math.hypot(this.xOf(k.v, b) - x, this.yOf(k.t, b) - y); if (d <= bd) { bd = d; best = i; } });
    return best;
  }
  place(i, x, y, free) {  // knot i to the pointer: between its neighbours, snapped to a basis knot unless free
    const b = this.box(), ks = this.knots, k = ks[i];
    k.t = tfClamp(Math.round(this.tOf(y, b) * 1000) / 1000, 0, 1);
    if (i === 0 || i === ks.length - 1) return;
    let v = tfClamp(this.vOf(x, b), ks[i - 1].v + this.minGap(), ks[i + 1].v - this.minGap());
    if (!free) {
      const near = this.basis.find((bv) => Math.abs(this.xOf(bv, b) - this.xOf(v, b)) <= TF_SNAP_PX);
      if (near !== undefined && near > ks[i - 1].v && near < ks[i + 1].v) v = near;
    }
    k.v = v;
  }
  addAt(x, y) {  // a knot at (x, y) (its index), or -1 where there is no room
    const ks = this.knots, v = this.vOf(x), i = ks.findIndex((k) => k.v > v);
    if (ks.length >= TF_MAX_KNOTS || i <= 0 || v - ks[i - 1].v < this.minGap() || ks[i].v - v < this.minGap()) return -1;
    ks.splice(i, 0, { v, t: 0 }); this.place(i, x, y, false);
    return i;
  }
  remove(i) {
    if (i <= 0 || i >= this.knots.length - 1) return false;  // the end knots stay
    this.knots.splice(i, 1); this.sel = Math.min(this.sel, this.knots.length - 1);
    return true;
  }

  // ---- pointer: drag a knot, double-tap to add, drag off or right-click to remove
  local(e) { const r = this.canvas.getBoundingClientRect(); return [e.clientX - r.left, e.clientY - r.top]; }
  listenPointer() {
    const c = this.canvas;
    c.addEventListener("pointerdown", (e) => this.down(e));
    c.addEventListener("pointermove", (e) => this.move(e));
    c.addEventListener("pointerup", (e) => this.release(e));
    c.addEventListener("pointercancel", (e) => this.release(e));
    c.addEventListener("contextmenu", (e) => {
      e.preventDefault();
      const [x, y] = this.local(e), i = this.hit(x, y, "mouse");
      if (i >= 0 && this.remove(i)) this.changed("commit");
    });
    c.addEventListener("dblclick", (e) => e.preventDefault());  // pointerdown handles it (touch too)
  }
  down(e) {
    if (!this.basis || e.button > 0) return;
    e.preventDefault(); this.canvas.focus();
    const [x, y] = this.local(e), now = performance.now(), tap = this.lastTap;
    let i = this.hit(x, y, e.pointerType);
    const double = tap && now - tap.at < 400 && Math.hypot(tap.x - x, tap.y - y) < 14;
    this.lastTap = { at: now, x, y };
    if (i < 0 && double) {
      i = this.addAt(x, y); this.lastTap = null;
      if (i >= 0) { this.sel = i; this.changed("commit"); }
      return;
    }
    if (i < 0) return;
    try { this.canvas.setPointerCapture(e.pointerId); } catch (_) { /* a synthetic pointer */ }
    this.sel = i; this.drag = { i, id: e.pointerId, moved: false, off: false };
    this.draw(); this.describe();
  }
  move(e) {
    const d = this.drag;
    if (!d || e.pointerId !== d.id) return;
    const [x, y] = this.local(e), b = this.box(), inner = d.i > 0 && d.i < this.knots.length - 1;
    d.off = inner && (x < -TF_OFF_PX || x > b.w + TF_OFF_PX || y < -TF_OFF_PX || y > b.h + TF_OFF_PX);
    if (!d.off) this.place(d.i, x, y, e.shiftKey);
    d.moved = true; this.lastTap = null;
    this.changed(d.off ? "" : "preview");
  }
  release(e) {
    const d = this.drag;
    if (!d || e.pointerId !== d.id) return;
    this.drag = null;
    if (d.off) this.remove(d.i);
    this.changed(d.moved ? "commit" : "");
  }

  // ---- keyboard: [ ] Home End choose, arrows move (shift: finer), Insert/+ add, Delete remove
  listenKeys() {
    this.canvas.addEventListener("keydown", (e) => {
      if (!this.basis || e.ctrlKey || e.metaKey || e.altKey) return;
      const kind = this.key(e.key, e.shiftKey);
      if (kind === null) return;
      e.preventDefault(); e.stopPropagation();
      this.changed(kind);
    });
    this.canvas.addEventListener("keyup", (e) => { if (this.basis && e.key.startsWith("Arrow")) this.onCommit(); });
  }
  key(name, fine) {  // what a key did: "" (a knot chosen), "preview", "commit", or null (nothing)
    const ks = this.knots, n = ks.length, k = ks[this.sel];
    const dv = (this.hi - this.lo) / (fine ? 200 : 40), dt = fine ? 0.01 : 0.05;
    switch (name) {
      case "[": this.sel = Math.max(0, this.sel - 1); return "";
      case "]": this.sel = Math.min(n - 1, this.sel + 1); return "";
      case "Home": this.sel = 0; return "";
      case "End": this.sel = n - 1; return "";
      case "ArrowUp": case "ArrowDown":
        k.t = tfClamp(Math.round((k.t + (name === "ArrowUp" ? dt : -dt)) * 1000) / 1000, 0, 1); return "preview";
      case "ArrowLeft": case "ArrowRight":
        if (this.sel === 0 || this.sel === n - 1) return null;
        k.v = tfClamp(k.v + (name === "ArrowLeft" ? -dv : dv), ks[this.sel - 1].v + this.minGap(), ks[this.sel + 1].v - this.minGap());
        return "preview";
      case "Insert": case "+": {
        const j = Math.min(this.sel, n - 2), a = ks[j], c = ks[j + 1];
        if (c.v - a.v < 3 * this.minGap() || n >= TF_MAX_KNOTS) return null;
        ks.splice(j + 1, 0, { v: (a.v + c.v) / 2, t: Math.round((a.t + c.t) * 500) / 1000 }); this.sel = j + 1;
        return "commit";
      }
      case "Delete": case "Backspace": return this.remove(this.sel) ? "commit" : null;
      default: return null;
    }
  }
}
