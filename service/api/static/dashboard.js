// fmguard operator dashboard: the stream list and one stream's live view, fed by Server-Sent
// Events from the service itself (/events, /streams/{id}/events). No dependencies, no build.
"use strict";

(function () {
  const ALARM_HOLD_MS = 5000;
  const IDLE_S = 5;  // a stream with no step for this long is flagged idle in the list
  const TOKEN_KEY = "fmguard.token";
  const $ = (id) => document.getElementById(id);

  const S = {
    rows: new Map(),      // id -> <tr>
    selected: null,       // stream id
    channel: 0,
    N: 300,
    log: true,
    pts: [],              // points sorted by k: {k, step, phase, g_s, tau_s, alarm, missing, test, y, y_hat, estimate}
    prim: [],             // primary points sorted by k: {k, g_p, tau_p, alarm}
    status: null,
    alarmState: null,
    lastAlarmSeenMs: -Infinity,
    es: null,
    listEs: null,
    updates: 0,           // SSE messages received for the selected stream
    connects: 0,          // live-view feeds opened (the browser reconnects after a drop)
    dirty: false,
    cfgFilled: false,
  };
  window.fmguard = S;  // for the browser test and for curious operators

  const plots = {
    gs: new FmPlot($("gs-plot"), { title: "Secondary detector (fmguard): g_s against τ_s", yLabel: "g_s", log: true }),
    gp: new FmPlot($("gp-plot"), { title: "Primary detector (operator): g_p against τ_p", yLabel: "g_p", log: true }),
    ch: new FmPlot($("ch-plot"), { title: "Channel", yLabel: "value", log: false }),
  };

  // ------------------------------------------------------------------ formatting
  const fmt = (v, d = 3) => (v === null || v === undefined || !isFinite(v)) ? "—"
    : Math.abs(v) >= 1e4 || (Math.abs(v) < 1e-3 && v !== 0) ? v.toExponential(2) : (+v.toFixed(d)).toString();
  const pct = (v) => (v === null || v === undefined) ? "—" : (100 * v).toFixed(v < 0.01 ? 2 : 1) + " %";
  function el(tag, attrs, text) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    return e;
  }
  function phaseBadge(e, phase) {
    e.className = "badge phase phase-" + (phase || "none");
    e.textContent = phase || "—";
  }
  function alarmPill(e, on, phase) {
    if (on) { e.className = "pill alarm"; e.textContent = "ALARM"; }
    else if (phase === "online") { e.className = "pill ok"; e.textContent = "normal"; }
    else { e.className = "pill na"; e.textContent = "not armed"; }
  }
  function setConn(state, text) { const c = $("conn"); c.dataset.state = state; c.textContent = text; }

  // ------------------------------------------------------------------ stream list
  function connectList() {
    const es = new EventSource("/events");
    S.listEs = es;
    es.addEventListener("open", () => { setConn("live", "live"); });
    es.addEventListener("error", () => { setConn("down", "disconnected: retrying…"); });
    es.addEventListener("streams", (ev) => {
      setConn("live", "live · " + new Date().toLocaleTimeString());
      renderList(JSON.parse(ev.data).streams);
    });
  }

  function renderList(streams) {
    const body = $("stream-rows");
    const seen = new Set();
    $("no-streams").hidden = streams.length > 0;
    $("stream-count").textContent = streams.length ? `(${streams.length})` : "";
    for (const r of streams) {
      seen.add(r.id);
      let tr = S.rows.get(r.id);
      if (!tr) {
        tr = el("tr", { "data-stream": r.id, "data-testid": "stream-row" });
        for (const c of ["id", "phase", "alarm", "primary", "rate", "alarms", "k", "lag", "forecaster"]) {
          const td = el("td", { "data-col": c });
          if (["rate", "alarms", "k", "lag"].includes(c)) td.className = "num";
          tr.appendChild(td);
        }
        tr.children[1].appendChild(el("span"));
        tr.children[2].appendChild(el("span"));
        tr.children[3].appendChild(el("span"));
        tr.tabIndex = 0;
        tr.addEventListener("click", () => select(r.id));
        tr.addEventListener("keydown", (ev) => { if (ev.key === "Enter" || ev.key === " ") select(r.id); });
        body.appendChild(tr);
        S.rows.set(r.id, tr);
      }
      const on = !!r.alarm_active;
      tr.dataset.phase = r.phase;
      tr.dataset.alarm = on ? "1" : "0";
      tr.classList.toggle("selected", r.id === S.selected);
      const td = tr.children;
      td[0].textContent = r.id;
      phaseBadge(td[1].firstChild, r.phase);
      if (r.phase === "calibration") td[1].firstChild.textContent = `calibration ${r.calibration_progress}/${r.T_c}`;
      alarmPill(td[2].firstChild, on, r.phase);
      const pp = td[3].firstChild;
      if (!r.primary) { pp.className = "pill na"; pp.textContent = "none"; }
      else alarmPill(pp, r.primary_alarm_active, "online");
      td[4].textContent = pct(r.recent_alarm_rate);
      td[5].textContent = r.alarms;
      td[6].textContent = r.last_seq === null ? "—" : r.last_seq;
      const idle = r.idle_s !== null && r.idle_s !== undefined && r.idle_s > IDLE_S;
      td[6].classList.toggle("stale", idle);
      td[6].title = idle ? `no sample for ${Math.round(r.idle_s)} s` : "";
      if (idle) td[6].textContent += ` · idle ${Math.round(r.idle_s)} s`;
      tr.dataset.idle = idle ? "1" : "0";
      td[7].textContent = `${fmt(r.lag_s * 1000, 1)} ms / ${r.queued}`;
      td[8].textContent = r.forecaster;
      body.appendChild(tr);  // keep the service's order (sorted by id)
    }
    for (const [id, tr] of S.rows) {
      if (!seen.has(id)) { tr.remove(); S.rows.delete(id); }
    }
    if (!S.selected && streams.length === 1 && !location.hash) select(streams[0].id);
  }

  // ------------------------------------------------------------------ live view
  function select(id) {
    if (S.selected !== id) { S.cfgFilled = false; S.channel = 0; }
    S.selected = id;
    if (location.hash !== "#/stream/" + encodeURIComponent(id)) {
      history.replaceState(null, "", "#/stream/" + encodeURIComponent(id));
    }
    for (const [sid, tr] of S.rows) tr.classList.toggle("selected", sid === id);
    $("live").hidden = false;
    $("live-title").textContent = id;
    showResult(null);
    connectStream();
  }

  function connectStream() {
    if (S.es) S.es.close();
    S.pts = []; S.prim = []; S.updates = 0; S.lastAlarmSeenMs = -Infinity; S.alarmState = null;
    const id = S.selected;
    const q = new URLSearchParams({ channel: S.channel, n: S.N });
    const es = new EventSource(`/streams/${encodeURIComponent(id)}/events?${q}`);
    S.es = es;
    es.addEventListener("history", (ev) => {
      const d = JSON.parse(ev.data);
      S.connects++;
      S.pts = [];
      merge(S.pts, d.points);
      merge(S.pts, d.alarms, true);
      S.prim = [];
      merge(S.prim, d.primary);
      const fsel = $("configure").elements.forecaster;
      if (d.forecasters && fsel.options.length !== d.forecasters.length + 1) {
        for (const name of d.forecasters) fsel.appendChild(el("option", { value: name }, name));
      }
      setStatus(d.status);
      S.updates++;
      S.dirty = true;
    });
    es.addEventListener("update", (ev) => {
      const d = JSON.parse(ev.data);
      if (d.points) merge(S.pts, d.points);
      if (d.alarms) { merge(S.pts, d.alarms, true); S.lastAlarmSeenMs = performance.now(); }
      if (d.primary) merge(S.prim, d.primary);
      if (d.alarm_state) S.alarmState = d.alarm_state;
      if (d.status) setStatus(d.status);
      if (d.gone) showResult({ ok: false, status: 404, text: `stream ${id} was deleted` });
      S.updates++;
      S.dirty = true;
    });
    es.addEventListener("error", () => {
      if (es.readyState === EventSource.CLOSED) {  // e.g. 404: the stream is gone
        showResult({ ok: false, status: 0, text: `live view of ${id} closed by the service` });
      }
    });
  }

  // sorted insert by k (new points almost always go at the end); alarms replace their step
  function merge(arr, items, replace) {
    for (const p of items || []) {
      const n = arr.length;
      if (!n || arr[n - 1].k < p.k) { arr.push(p); continue; }
      let lo = 0, hi = n;
      while (lo < hi) { const mid = (lo + hi) >> 1; if (arr[mid].k < p.k) lo = mid + 1; else hi = mid; }
      if (lo < n && arr[lo].k === p.k) { if (replace) arr[lo] = p; }
      else arr.splice(lo, 0, p);
    }
    const last = arr.length ? arr[arr.length - 1].k : 0;
    let cut = 0;
    while (cut < arr.length && arr[cut].k <= last - S.N) cut++;
    if (cut) arr.splice(0, cut);
  }

  function setStatus(st) {
    S.status = st;
    const m = st.config && st.config.channels;
    const sel = $("channel");
    if (m && sel.options.length !== m) {
      sel.innerHTML = "";
      for (let i = 0; i < m; i++) sel.appendChild(el("option", { value: i }, `y[${i}]`));
      sel.value = String(S.channel);
    }
    if (!S.cfgFilled && st.config) {
      const f = $("configure");
      for (const k of ["profile", "L", "T_w", "T_c", "alpha_s", "theta", "threshold"]) {
        if (f.elements[k]) f.elements[k].value = st.config[k] ?? "";
      }
      f.elements.forecaster.value = st.config.forecaster ?? "";
      S.cfgFilled = true;
    }
  }

  function alarmOn() {
    const recent = performance.now() - S.lastAlarmSeenMs < ALARM_HOLD_MS;
    return recent || !!(S.alarmState && S.alarmState.alarm_active);
  }

  // the status's alarm count plus the alarms pushed since that status was taken
  function liveAlarms(st) {
    return st.alarms + S.pts.filter((p) => p.alarm && p.k > (st.last_seq ?? Infinity)).length;
  }

  function lastAlarmPoint() {
    for (let i = S.pts.length - 1; i >= 0; i--) if (S.pts[i].alarm) return S.pts[i];
    return null;
  }

  function bandsOf(pts) {
    const out = [];
    let run = null;
    for (const p of pts) {
      if (!p.alarm) continue;
      if (run && p.k - run[1] <= 1) run[1] = p.k;
      else { if (run) out.push(run); run = [p.k, p.k]; }
    }
    if (run) out.push(run);
    return out;
  }

  // contiguous runs of the warmup and calibration phases, for shading
  const ZONE = {
    warmup: { color: "rgba(140, 150, 165, 0.13)", text: "#9aa6b2", label: "warmup" },
    calibration: { color: "rgba(224, 165, 38, 0.13)", text: "#e0b860", label: "calibration", short: "cal." },
  };
  function zonesOf(pts) {
    const out = [];
    let z = null;
    for (const p of pts) {
      if (z && z.phase === p.phase) { z.x1 = p.k; continue; }
      if (z && ZONE[z.phase]) out.push(Object.assign({}, ZONE[z.phase], { x0: z.x0, x1: z.x1 }));
      z = { phase: p.phase, x0: p.k, x1: p.k };
    }
    if (z && ZONE[z.phase]) out.push(Object.assign({}, ZONE[z.phase], { x0: z.x0, x1: z.x1 }));
    return out;
  }

  function render() {
    if (!S.dirty) return;
    S.dirty = false;
    const st = S.status;
    if (!st) return;
    const phase = st.phase;
    phaseBadge($("live-phase"), phase);
    if (phase === "calibration") $("live-phase").textContent = `calibration ${st.calibration.progress}/${st.calibration.T_c}`;
    const ind = $("alarm-indicator");
    const on = alarmOn();
    ind.dataset.alarm = on ? "on" : phase === "online" ? "off" : "unknown";
    ind.textContent = on ? "ALARM" : phase === "online" ? "NORMAL" : "NOT ARMED (" + phase + ")";
    const lastAlarm = lastAlarmPoint();
    $("alarm-detail").textContent = lastAlarm
      ? `last alarm k=${lastAlarm.k}: ${lastAlarm.test || "step"} (g_s ${fmt(lastAlarm.g_s, 2)}, τ_s ${fmt(lastAlarm.tau_s, 2)})`
      : phase === "online" ? "no alarm in view" : "alarms start once calibrated";

    const pts = S.pts;
    const last = pts.length ? pts[pts.length - 1] : null;
    const x1 = last ? last.k : 1, x0 = Math.max(0, x1 - S.N + 1);
    const g = last && last.g_s, tau = (last && last.tau_s) ?? st.tau_s;
    $("readout").innerHTML = "";
    const parts = [["k", last ? last.k : "—"], ["g_s", fmt(g)], ["τ_s", fmt(tau)],
      ["g_s/τ_s", g !== null && g !== undefined && tau ? fmt(g / tau, 2) : "—"],
      ["alarms", liveAlarms(st)],
      ["updates", S.updates]];
    for (const [k, v] of parts) {
      $("readout").append(k + " ");
      const b = el("b", {}, String(v));
      if (k === "g_s/τ_s" && g > tau) b.className = "over";
      $("readout").append(b, "   ");
    }

    const bands = bandsOf(pts);
    const zones = zonesOf(pts);
    const gsData = pts.map((p) => [p.k, p.g_s]);
    const gsEmpty = phase === "online" ? "waiting for steps"
      : phase === "calibration" ? `calibrating: ${st.calibration.progress}/${st.calibration.T_c} residuals, g_s starts online`
      : `warmup: filling the context buffer (k=${st.k})`;
    plots.gs.opts.log = S.log;
    plots.gs.draw({
      x0, x1, bands, zones, empty: gsEmpty,
      series: [
        { kind: "line", label: "g_s", color: "#4aa3ff", width: 1.6, data: gsData },
        { kind: "step", label: "τ_s", color: "#ffb020", dash: [6, 4], width: 1.6, data: pts.map((p) => [p.k, p.tau_s]) },
        { kind: "dots", label: "alarm", color: "#ff3b30", radius: 3, data: pts.filter((p) => p.alarm).map((p) => [p.k, p.g_s]) },
      ],
    });
    const gsCanvas = $("gs-plot");
    gsCanvas.dataset.points = String(pts.filter((p) => p.g_s !== null).length);
    gsCanvas.dataset.lastK = last ? String(last.k) : "";
    gsCanvas.dataset.alarms = String(pts.filter((p) => p.alarm).length);

    const pr = S.prim;
    const plast = pr.length ? pr[pr.length - 1].k : 1;
    plots.gp.opts.log = S.log;
    plots.gp.draw({
      x0: Math.max(0, plast - S.N + 1), x1: plast, bands: bandsOf(pr),
      empty: `no primary detector publishing on …/${S.selected}/primary`,
      series: [
        { kind: "line", label: "g_p", color: "#c08cff", width: 1.6, data: pr.map((p) => [p.k, p.g_p]) },
        { kind: "step", label: "τ_p", color: "#ffb020", dash: [6, 4], width: 1.6, data: pr.map((p) => [p.k, p.tau_p]) },
        { kind: "dots", label: "alarm", color: "#ff3b30", radius: 3, data: pr.filter((p) => p.alarm).map((p) => [p.k, p.g_p]) },
      ],
    });
    $("gp-plot").dataset.points = String(pr.length);

    plots.ch.opts.title = `Channel y[${S.channel}]: measurement, forecast and mitigated estimate`;
    plots.ch.draw({
      x0, x1, bands, zones, empty: "waiting for samples",
      series: [
        { kind: "line", label: "estimate (mitigated)", color: "rgba(47, 211, 123, 0.75)", width: 4, data: pts.map((p) => [p.k, p.estimate]) },
        { kind: "line", label: "measurement y", color: "#f2f4f6", width: 1.2, data: pts.map((p) => [p.k, p.y]) },
        { kind: "line", label: "forecast y_hat", color: "#4aa3ff", dash: [5, 3], width: 1.4, data: pts.map((p) => [p.k, p.y_hat]) },
      ],
    });
    $("ch-plot").dataset.points = String(pts.filter((p) => p.y !== null).length);

    renderInfo(st);
  }

  function kv(table, rows) {
    table.innerHTML = "";
    for (const [k, v, mono] of rows) {
      const tr = el("tr");
      tr.appendChild(el("td", {}, k));
      const td = el("td", mono ? { class: "mono" } : {}, String(v));
      tr.appendChild(td);
      table.appendChild(tr);
    }
  }

  // the detection section of the status: tests, alarms by test, resyncs, margins, what is off and why
  function detectionRows(d) {
    if (!d) return [];
    const byTest = Object.entries(d.alarms_by_test || {}).map(([k, v]) => `${k} ${v}`).join(", ");
    const off = Object.entries(d.tests_off || {}).map(([k, v]) => `${k}: ${v}`).join("; ");
    // each test's newest statistic over its threshold (fmguard.engine.margins)
    const margins = Object.entries(d.margins || {}).map(([k, v]) => `${k} ${fmt(v, 2)}`).join(", ");
    return [
      ["profile / tests", `${d.profile}: ${d.tests.join(", ")}`, true],
      ["alarms by test", byTest || "—", true],
      ["resyncs (level shifts)", `${d.resyncs} (${d.level_shifts ?? 0})`],
      ["corrections", `step ${fmt(d.threshold_factor, 3)}, cusum ${fmt(d.cusum_factor, 3)}, lower ${fmt(d.lower_factor, 3)}, horizon ${fmt(d.horizon_factor, 3)}`],
      // the rate the step test targets now: its share plus what the others leave (handover)
      ...(d.step_rate != null ? [["step rate", `${fmt(d.step_rate, 6)} (budget handover)`]] : []),
      // calibrations the stream started again itself after a window louder than the feed
      ...(d.low_recalibrations ? [["recalibrated (loud window)", d.low_recalibrations]] : []),
      // holds (exact repeats) the stream learned are part of its feed, from holds that ended
      ...(d.learned_repeats ? [["holds learned (samples)", d.learned_repeats]] : []),
      // bad-data spikes the calibration window held, left out of sigma_hat and the thresholds
      ...(d.calibration_spikes ? [["calibration spikes set aside", d.calibration_spikes]] : []),
      ...(margins ? [["margins (> 1 fires)", margins, true]] : []),
      ...(off ? [["tests off", off, true]] : []),
      ...(d.parity ? [["parity", d.parity, true]] : []),
      ...(d.degenerate_channels.length ? [["constant channels", d.degenerate_channels.join(", ")]] : []),
      ...((d.held_channels || []).length ? [["held channels", d.held_channels.join(", ")]] : []),
      ...(d.warning ? [["warning", d.warning, true]] : []),
    ];
  }

  function renderInfo(st) {
    const c = st.calibration || {};
    const diag = c.sigma_hat_diag;
    const at = c.at ? `k=${c.at.seq} (step ${c.at.step})` + (c.at.t ? `, ${new Date(c.at.t * 1000).toLocaleTimeString()}` : "") : "—";
    kv($("calibration"), [
      ["phase", st.phase],
      ["residuals", st.phase === "calibration" ? `${c.progress ?? 0} / ${c.T_c} collected`
        : st.phase === "online" ? `T_c = ${c.T_c} (done)` : `T_c = ${c.T_c} (after warmup)`],
      ["threshold", `${c.threshold} (α_s = ${st.config ? st.config.alpha_s : "?"})`],
      ["τ_s", fmt(c.tau_s, 4)],
      ["σ_hat diagonal", diag ? diag.slice(0, 8).map((v) => fmt(v, 4)).join(", ") + (diag.length > 8 ? ` … (${diag.length})` : "") : "—", true],
      ["log det σ_hat", fmt(c.sigma_hat_logdet, 3)],
      ["calibrations", c.calibrations ?? 0],
      ["calibrated at", at, true],
      ...(c.error ? [["error", c.error]] : []),
      ...detectionRows(st.detection),
    ]);
    const lag = st.lag || {};
    const fc = st.forecaster || {};
    const rej = st.rejected_total ? `${st.rejected_total} (${Object.entries(st.rejected).map(([k, v]) => `${k} ${v}`).join(", ")})` : "0";
    kv($("counters"), [
      ["samples", `${st.samples} (received ${st.received})`],
      ["rejected", rej],
      ["gaps / missing", `${st.gaps} / ${st.missing}`],
      ["alarms", `${liveAlarms(st)} · rate ${pct(st.alarm_rate)} of ${st.online_steps} online steps · recent ${pct(st.recent_alarm_rate)}`],
      ["lag", `${fmt((lag.lag_s ?? 0) * 1000, 1)} ms, ${lag.queued ?? 0} queued (max ${fmt((lag.max_lag_s ?? 0) * 1000, 1)} ms)`],
      ["forecaster", fc.name ? `${fc.name}` + (fc.calls !== undefined ? ` · ${fc.calls} calls` : "") : (st.config && st.config.forecaster) || "—"],
      ["config", st.config ? `m=${st.config.channels} L=${st.config.L} T_w=${st.config.T_w} T_c=${st.config.T_c} θ=${st.config.theta}` : "—", true],
    ]);
  }

  function loop() { render(); requestAnimationFrame(loop); }

  // ------------------------------------------------------------------ controls
  function token() { return $("token").value.trim(); }
  function showResult(r) {
    const e = $("result");
    if (!r) { e.className = "result"; e.textContent = ""; e.dataset.status = ""; return; }
    e.className = "result " + (r.ok ? "ok" : "err");
    e.textContent = r.text;
    e.dataset.status = String(r.status);
  }
  function describeError(code, detail) {
    if (code === 401) return "401 Unauthorized: this service needs an API token for changes. Enter it in “API token” (top right) and try again.";
    if (code === 403) return "403 Forbidden: the service refused this API token. Check the token and try again.";
    if (code === 404) return "404: the service does not know this stream (deleted?).";
    if (code === 422) {
      const d = Array.isArray(detail) ? detail.map((x) => `${(x.loc || []).slice(1).join(".")}: ${x.msg}`).join("; ") : detail;
      return "422 Invalid configuration: " + d;
    }
    return `${code}: ${typeof detail === "string" ? detail : JSON.stringify(detail)}`;
  }
  async function call(method, path, body) {
    const headers = { "Accept": "application/json" };
    if (token()) headers["Authorization"] = "Bearer " + token();
    if (body !== undefined) headers["Content-Type"] = "application/json";
    let resp;
    try {
      resp = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
    } catch (e) {
      return { ok: false, status: 0, text: "the service is unreachable: " + e };
    }
    let data = null;
    try { data = await resp.json(); } catch (e) { /* empty body */ }
    if (!resp.ok) return { ok: false, status: resp.status, text: describeError(resp.status, data && data.detail) };
    return { ok: true, status: resp.status, data };
  }

  $("recalibrate").addEventListener("click", async () => {
    const id = S.selected;
    if (!id) return;
    const r = await call("POST", `/streams/${encodeURIComponent(id)}/recalibrate`);
    if (r.ok) { r.text = `Recalibrating ${id}: back in calibration (${r.data.calibration.progress}/${r.data.calibration.T_c}).`; setStatus(r.data); S.dirty = true; }
    showResult(r);
  });

  $("configure").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const id = S.selected;
    if (!id || !S.status) return;
    const f = ev.target.elements;
    const body = { channels: S.status.config.channels };
    for (const k of ["L", "T_w", "T_c"]) if (f[k].value !== "") body[k] = parseInt(f[k].value, 10);
    for (const k of ["alpha_s", "theta"]) if (f[k].value !== "") body[k] = parseFloat(f[k].value);
    body.profile = f.profile.value;
    if (f.threshold.value) body.threshold = f.threshold.value;
    if (f.forecaster.value) body.forecaster = f.forecaster.value;
    const r = await call("PUT", `/streams/${encodeURIComponent(id)}`, body);
    if (r.ok) { r.text = `Configuration of ${id} applied (${r.status}): warmup restarted.`; setStatus(r.data); S.dirty = true; }
    showResult(r);
  });

  $("token").value = sessionStorage.getItem(TOKEN_KEY) || "";
  $("token").addEventListener("input", () => sessionStorage.setItem(TOKEN_KEY, token()));
  $("channel").addEventListener("change", (ev) => { S.channel = parseInt(ev.target.value, 10); connectStream(); });
  $("window").addEventListener("change", (ev) => { S.N = parseInt(ev.target.value, 10); connectStream(); });
  $("logscale").addEventListener("change", (ev) => { S.log = ev.target.checked; S.dirty = true; });
  window.addEventListener("resize", () => { S.dirty = true; });
  setInterval(() => { S.dirty = true; }, 1000);  // the alarm hold expires even without data

  connectList();
  const m = location.hash.match(/^#\/stream\/(.+)$/);
  if (m) select(decodeURIComponent(m[1]));
  requestAnimationFrame(loop);
})();
