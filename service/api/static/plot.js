// fmguard dashboard: a small hand-written canvas plotter (no dependencies, no build step).
//
// const p = new Plot(canvas, {title, yLabel, log: true});
// p.draw({x0, x1, series: [...], bands: [[k0, k1], ...], empty: "text"});
// series: {kind: "line"|"step"|"dots", label, color, dash, width, radius, data: [[x, y], ...]}
// A y of null breaks a line. Log scale clamps y to the lowest positive value shown.
"use strict";

(function (global) {
  const FONT = '12px "DejaVu Sans", "Liberation Sans", sans-serif';
  const SMALL = '11px "DejaVu Sans", "Liberation Sans", sans-serif';

  function niceStep(span, target) {
    const raw = span / Math.max(1, target);
    const mag = Math.pow(10, Math.floor(Math.log10(raw)));
    const n = raw / mag;
    return (n < 1.5 ? 1 : n < 3 ? 2 : n < 7 ? 5 : 10) * mag;
  }

  function fmtTick(v) {
    const a = Math.abs(v);
    if (a === 0) return "0";
    if (a >= 1e4 || a < 1e-2) return v.toExponential(0).replace("e+", "e");
    if (a >= 100) return v.toFixed(0);
    if (a >= 1) return String(+v.toFixed(2));
    return String(+v.toPrecision(2));
  }

  class Plot {
    constructor(canvas, opts) {
      this.canvas = canvas;
      this.opts = Object.assign({ title: "", yLabel: "", log: false, xLabel: "k" }, opts || {});
      this.pad = { l: 58, r: 12, t: 26, b: 30 };
      this._legendY = 13;
    }

    _size() {
      const dpr = global.devicePixelRatio || 1;
      const w = Math.max(50, this.canvas.clientWidth);
      const h = Math.max(50, this.canvas.clientHeight);
      if (this.canvas.width !== Math.round(w * dpr) || this.canvas.height !== Math.round(h * dpr)) {
        this.canvas.width = Math.round(w * dpr);
        this.canvas.height = Math.round(h * dpr);
      }
      const ctx = this.canvas.getContext("2d");
      ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
      return { ctx, w, h };
    }

    draw(spec) {
      const { ctx, w, h } = this._size();
      const o = this.opts;
      const P = this.pad;
      const css = getComputedStyle(this.canvas);
      const fg = css.getPropertyValue("--plot-fg").trim() || "#ddd";
      const grid = css.getPropertyValue("--plot-grid").trim() || "#333";
      const bg = css.getPropertyValue("--plot-bg").trim() || "#111";
      ctx.fillStyle = bg;
      ctx.fillRect(0, 0, w, h);
      ctx.font = FONT;
      ctx.fillStyle = fg;
      ctx.textBaseline = "middle";
      ctx.textAlign = "left";
      ctx.fillText(o.title, P.l, 13);
      // the legend goes beside the title, or on a second line when they would overlap
      const titleW = ctx.measureText(o.title).width;
      ctx.font = SMALL;
      this._legendY = P.l + titleW + 16 + this._legendWidth(ctx, spec.series || []) > w - P.r ? 31 : 13;
      P.t = this._legendY === 13 ? 26 : 42;
      ctx.font = FONT;

      const series = spec.series || [];
      let ymin = Infinity, ymax = -Infinity;
      for (const s of series) {
        for (const [x, y] of s.data) {
          if (y === null || y === undefined || !isFinite(y) || x < spec.x0 || x > spec.x1) continue;
          if (o.log && y <= 0) continue;
          if (y < ymin) ymin = y;
          if (y > ymax) ymax = y;
        }
      }
      const pw = w - P.l - P.r, ph = h - P.t - P.b;
      if (!isFinite(ymin)) {
        ctx.fillStyle = fg;
        ctx.textAlign = "center";
        ctx.fillText(spec.empty || "waiting for data", P.l + pw / 2, P.t + ph / 2);
        this._legend(ctx, series, w, fg);
        return;
      }
      // y range
      let ty;
      if (o.log) {
        let lo = Math.log10(ymin), hi = Math.log10(ymax);
        if (hi - lo < 1) { const c = (hi + lo) / 2; lo = c - 0.5; hi = c + 0.5; }
        lo -= 0.05 * (hi - lo); hi += 0.05 * (hi - lo);
        ty = (y) => P.t + ph * (1 - (Math.log10(Math.max(y, Math.pow(10, lo))) - lo) / (hi - lo));
        this._ylog = [lo, hi];
      } else {
        if (ymax - ymin < 1e-12) { ymin -= 0.5; ymax += 0.5; }
        const m = 0.06 * (ymax - ymin);
        ymin -= m; ymax += m;
        ty = (y) => P.t + ph * (1 - (y - ymin) / (ymax - ymin));
      }
      const x0 = spec.x0, x1 = spec.x1 > spec.x0 ? spec.x1 : spec.x0 + 1;
      const tx = (x) => P.l + pw * (x - x0) / (x1 - x0);

      // phase zones (warmup, calibration), labelled, under everything
      ctx.font = SMALL;
      ctx.textAlign = "left";
      ctx.textBaseline = "top";
      for (const z of spec.zones || []) {
        const xa = Math.max(P.l, tx(z.x0 - 0.5)), xb = Math.min(P.l + pw, tx(z.x1 + 0.5));
        if (xb <= xa) continue;
        ctx.fillStyle = z.color;
        ctx.fillRect(xa, P.t, xb - xa, ph);
        const label = [z.label, z.short].find((t) => t && xb - xa > ctx.measureText(t).width + 8);
        if (label) {
          ctx.fillStyle = z.text || fg;
          ctx.fillText(label, xa + 4, P.t + 4);
        }
      }
      ctx.textBaseline = "middle";
      // alarm bands
      ctx.fillStyle = "rgba(255, 59, 48, 0.22)";
      for (const [a, b] of spec.bands || []) {
        const xa = Math.max(P.l, tx(a - 0.5)), xb = Math.min(P.l + pw, tx(b + 0.5));
        if (xb > xa) ctx.fillRect(xa, P.t, Math.max(1, xb - xa), ph);
      }

      // grid and ticks
      ctx.strokeStyle = grid;
      ctx.lineWidth = 1;
      ctx.font = SMALL;
      ctx.fillStyle = fg;
      ctx.textAlign = "right";
      const yt = [];
      if (o.log) {
        const [lo, hi] = this._ylog;
        const dec = Math.ceil(hi) - Math.floor(lo);
        for (let e = Math.floor(lo); e <= Math.ceil(hi); e++) {
          for (const mlt of dec <= 2 ? [1, 2, 5] : [1]) {
            const v = mlt * Math.pow(10, e);
            if (Math.log10(v) >= lo && Math.log10(v) <= hi) yt.push(v);
          }
        }
      } else {
        const st = niceStep(ymax - ymin, Math.max(2, Math.floor(ph / 40)));
        for (let v = Math.ceil(ymin / st) * st; v <= ymax; v += st) yt.push(v);
      }
      for (const v of yt) {
        const y = Math.round(ty(v)) + 0.5;
        ctx.beginPath(); ctx.moveTo(P.l, y); ctx.lineTo(P.l + pw, y); ctx.stroke();
        ctx.fillText(fmtTick(v), P.l - 5, y);
      }
      ctx.textAlign = "center";
      ctx.textBaseline = "top";
      const xs = niceStep(x1 - x0, Math.max(2, Math.floor(pw / 80)));
      for (let v = Math.ceil(x0 / xs) * xs; v <= x1; v += xs) {
        const x = Math.round(tx(v)) + 0.5;
        ctx.beginPath(); ctx.moveTo(x, P.t); ctx.lineTo(x, P.t + ph); ctx.stroke();
        ctx.fillText(String(Math.round(v)), x, P.t + ph + 4);
      }
      ctx.textAlign = "right";
      ctx.fillText(o.xLabel, P.l + pw, P.t + ph + 16);
      ctx.save();
      ctx.translate(12, P.t + ph / 2);
      ctx.rotate(-Math.PI / 2);
      ctx.textAlign = "center";
      ctx.textBaseline = "middle";
      ctx.fillText(o.yLabel + (o.log ? " (log)" : ""), 0, 0);
      ctx.restore();
      ctx.strokeStyle = grid;
      ctx.strokeRect(P.l + 0.5, P.t + 0.5, pw, ph);

      // series
      ctx.save();
      ctx.beginPath(); ctx.rect(P.l, P.t, pw, ph); ctx.clip();
      for (const s of series) {
        ctx.strokeStyle = s.color; ctx.fillStyle = s.color;
        ctx.lineWidth = s.width || 1.5;
        ctx.setLineDash(s.dash || []);
        if (s.kind === "dots") {
          const r = s.radius || 3;
          for (const [x, y] of s.data) {
            if (y === null || !isFinite(y) || x < x0 || x > x1) continue;
            ctx.beginPath(); ctx.arc(tx(x), ty(y), r, 0, 2 * Math.PI); ctx.fill();
          }
          continue;
        }
        ctx.beginPath();
        let pen = false, lastY = null;
        for (const [x, y] of s.data) {
          if (y === null || y === undefined || !isFinite(y) || (o.log && y <= 0)) {
            pen = false; continue;
          }
          const X = tx(x), Y = ty(y);
          if (!pen) { ctx.moveTo(X, Y); pen = true; }
          else if (s.kind === "step") { ctx.lineTo(X, lastY); ctx.lineTo(X, Y); }
          else ctx.lineTo(X, Y);
          lastY = Y;
        }
        if (s.kind === "step" && pen) ctx.lineTo(P.l + pw, lastY);
        ctx.stroke();
      }
      ctx.restore();
      ctx.setLineDash([]);
      this._legend(ctx, series, w, fg);
    }

    _legendWidth(ctx, series) {
      let x = 0;
      for (const s of series) if (s.label) x += ctx.measureText(s.label).width + 36;
      return x;
    }

    _legend(ctx, series, w, fg) {
      const ly = this._legendY || 13;
      ctx.font = SMALL;
      ctx.textBaseline = "middle";
      ctx.textAlign = "left";
      let x = w - this.pad.r;
      const items = series.filter((s) => s.label).reverse();
      for (const s of items) {
        const tw = ctx.measureText(s.label).width;
        x -= tw;
        ctx.fillStyle = fg;
        ctx.fillText(s.label, x, ly);
        x -= 22;
        ctx.strokeStyle = s.color; ctx.fillStyle = s.color;
        ctx.setLineDash(s.dash || []);
        ctx.lineWidth = 2;
        if (s.kind === "dots") {
          ctx.beginPath(); ctx.arc(x + 9, ly, 3.5, 0, 2 * Math.PI); ctx.fill();
        } else {
          ctx.beginPath(); ctx.moveTo(x, ly); ctx.lineTo(x + 18, ly); ctx.stroke();
        }
        ctx.setLineDash([]);
        x -= 14;
      }
    }
  }

  global.FmPlot = Plot;
})(window);
