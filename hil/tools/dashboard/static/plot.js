// Strip charts on a <canvas>: a scrolling time window, several traces, auto-scaled Y.
// No dependencies. Each trace is a fixed-size ring buffer (Float64Array), so memory
// stays bounded however long the page runs. Used by dashboard.js.
"use strict";

class Ring {
  constructor(capacity) {
    this.t = new Float64Array(capacity);
    this.v = new Float64Array(capacity);
    this.cap = capacity;
    this.start = 0;
    this.len = 0;
  }
  push(t, v) {
    const i = (this.start + this.len) % this.cap;
    this.t[i] = t;
    this.v[i] = v;
    if (this.len < this.cap) this.len++;
    else this.start = (this.start + 1) % this.cap;
  }
  clear() { this.start = 0; this.len = 0; }
  at(k) { const i = (this.start + k) % this.cap; return [this.t[i], this.v[i]]; }
  last() { return this.len ? this.at(this.len - 1) : null; }
}

function niceStep(span, target) {
  const raw = span / Math.max(1, target);
  const p = Math.pow(10, Math.floor(Math.log10(raw)));
  const m = raw / p;
  return (m < 1.5 ? 1 : m < 3.5 ? 2 : m < 7.5 ? 5 : 10) * p;
}

function fmtTick(v, step) {
  const d = Math.max(0, -Math.floor(Math.log10(step) + 1e-9));
  return v.toFixed(Math.min(d, 4));
}

class StripChart {
  // opts: {windowS, traces: [{key, label, color, dash}], unit, capacity, minSpan, fixed: [lo, hi]}
  constructor(canvas, opts) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.windowS = opts.windowS || 30;
    this.unit = opts.unit || "";
    this.minSpan = opts.minSpan || 1e-9;
    this.fixed = opts.fixed || null;
    this.traces = opts.traces.map(t => ({...t, ring: new Ring(opts.capacity || 2400)}));
    this.byKey = {};
    for (const t of this.traces) this.byKey[t.key] = t;
    this.draws = 0;
  }
  push(key, t, v) {
    const tr = this.byKey[key];
    if (tr && Number.isFinite(v)) tr.ring.push(t, v);
  }
  clear() { for (const t of this.traces) t.ring.clear(); }
  last(key) { const tr = this.byKey[key]; return tr ? tr.ring.last() : null; }
  newestT() {
    let m = -Infinity;
    for (const t of this.traces) { const l = t.ring.last(); if (l && l[0] > m) m = l[0]; }
    return m;
  }
  _size() {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(50, this.canvas.clientWidth), h = Math.max(40, this.canvas.clientHeight);
    if (this.canvas.width !== Math.round(w * dpr) || this.canvas.height !== Math.round(h * dpr)) {
      this.canvas.width = Math.round(w * dpr);
      this.canvas.height = Math.round(h * dpr);
    }
    this.ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    return [w, h];
  }
  draw(tNow) {
    const [w, h] = this._size();
    const c = this.ctx;
    const L = 54, R = 8, B = 18;
    c.font = "11px system-ui, sans-serif";
    // legend with the latest values, wrapped over as many lines as it needs
    const legend = [];
    let lx = L + 4, line = 0;
    for (const tr of this.traces) {
      const l = tr.ring.last();
      const txt = `${tr.label} ${l ? l[1].toFixed(Math.abs(l[1]) >= 100 ? 1 : 3) : "-"}`;
      const tw = c.measureText(txt).width;
      if (lx + tw > w - R && lx > L + 4) { lx = L + 4; line++; }
      legend.push([txt, tr.color, lx, 3 + 14 * line]);
      lx += tw + 12;
    }
    const T = 18 + 14 * line;
    const pw = w - L - R, ph = h - T - B;
    const t0 = tNow - this.windowS;
    c.clearRect(0, 0, w, h);
    // Y range over the visible points
    let lo = Infinity, hi = -Infinity;
    if (this.fixed) { [lo, hi] = this.fixed; }
    else {
      for (const tr of this.traces) {
        const r = tr.ring;
        for (let k = 0; k < r.len; k++) {
          const [t, v] = r.at(k);
          if (t < t0) continue;
          if (v < lo) lo = v;
          if (v > hi) hi = v;
        }
      }
      if (!Number.isFinite(lo)) { lo = -1; hi = 1; }
      if (hi - lo < this.minSpan) { const m = (hi + lo) / 2; lo = m - this.minSpan / 2; hi = m + this.minSpan / 2; }
      const pad = 0.08 * (hi - lo); lo -= pad; hi += pad;
    }
    const X = t => L + (t - t0) / this.windowS * pw;
    const Y = v => T + (hi - v) / (hi - lo) * ph;
    // grid and labels
    c.strokeStyle = "#2c3440"; c.fillStyle = "#8b97a6"; c.lineWidth = 1;
    const ys = niceStep(hi - lo, Math.max(2, Math.floor(ph / 28)));
    c.textAlign = "right"; c.textBaseline = "middle";
    for (let v = Math.ceil(lo / ys) * ys; v <= hi; v += ys) {
      const y = Math.round(Y(v)) + 0.5;
      c.beginPath(); c.moveTo(L, y); c.lineTo(L + pw, y); c.stroke();
      c.fillText(fmtTick(v, ys), L - 4, y);
    }
    c.textAlign = "center"; c.textBaseline = "top";
    for (let s = 0; s <= this.windowS; s += 5) {
      const x = Math.round(X(tNow - s)) + 0.5;
      c.beginPath(); c.moveTo(x, T); c.lineTo(x, T + ph); c.stroke();
      c.fillText(s === 0 ? "now" : `-${s} s`, x, T + ph + 3);
    }
    if (this.unit) { c.textAlign = "left"; c.textBaseline = "top"; c.fillText(this.unit, 2, 3); }
    // traces
    c.save();
    c.beginPath(); c.rect(L, T, pw, ph); c.clip();
    for (const tr of this.traces) {
      const r = tr.ring;
      // dashes and wide anti-aliased lines cost a software rasteriser dearly: a second
      // trace of a pair is drawn thinner and translucent instead
      c.strokeStyle = tr.color; c.lineWidth = tr.dash ? 1 : 1.25; c.globalAlpha = tr.dash ? 0.6 : 1;
      // at most one vertical stroke per pixel column: min and max of the points in it
      c.beginPath();
      let col = NaN, ylo = 0, yhi = 0, yfirst = 0, ylast = 0, started = false;
      const flush = () => {
        if (!started) { c.moveTo(col, yfirst); started = true; } else c.lineTo(col, yfirst);
        if (ylo !== yhi) { c.lineTo(col, ylo); c.lineTo(col, yhi); }
        c.lineTo(col, ylast);
      };
      for (let k = 0; k < r.len; k++) {
        const [t, v] = r.at(k);
        if (t < t0 - 1) continue;
        const x = Math.round(X(t)), y = Y(v);
        if (x !== col) {
          if (col === col) flush();                  // not NaN: a column to close
          col = x; ylo = yhi = yfirst = ylast = y;
        } else {
          if (y < ylo) ylo = y;
          if (y > yhi) yhi = y;
          ylast = y;
        }
      }
      if (col === col) flush();
      c.stroke();
    }
    c.restore();
    c.globalAlpha = 1;
    c.textAlign = "left"; c.textBaseline = "top";
    for (const [txt, color, x, y] of legend) { c.fillStyle = color; c.fillText(txt, x, y); }
    this.draws++;
  }
}

window.StripChart = StripChart;
