/* scourwatch dashboard: bridges table, per-bridge figures (uPlot + canvas heat maps) and the
   live alarm list (EventSource on /v1/alarms/stream). No framework, no CDN. */
(function () {
  "use strict";

  const body = document.body;
  const IS_ADMIN = body.dataset.admin === "1";
  const BRIDGE = body.dataset.bridgeId || null;
  const PAGE = body.dataset.page;
  const REFRESH_MS = 4000;
  const charts = {};          // name -> uPlot (exposed for tests)
  window.scourwatch = { charts: charts, bridgeStateText: bridgeStateText, verdictOf: verdictOf,
                        alarmWhere: (a, piers) => alarmWhere(a, piers), metres: v => metres(v) };

  // ------------------------------------------------------------------ helpers
  async function api(path, opts) {
    opts = opts || {};
    const headers = Object.assign(
      { "Accept": "application/json", "X-Scourwatch-Dashboard": "1" }, opts.headers || {});
    const r = await fetch(path, Object.assign({ credentials: "same-origin" }, opts,
      { headers: headers }));
    if (r.status === 401) {
      location.href = "/login?next=" + encodeURIComponent(location.pathname);
      throw new Error("not logged in");
    }
    const doc = (r.headers.get("content-type") || "").includes("json") ? await r.json() : null;
    if (!r.ok) {
      const err = new Error((doc && doc.detail) || ("HTTP " + r.status));
      err.status = r.status;
      throw err;
    }
    return doc;
  }

  function el(tag, attrs, children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (k === "class") e.className = v;
      else if (k === "text") e.textContent = v;
      else if (k.startsWith("data-") || k.startsWith("aria-") || k === "role") e.setAttribute(k, v);
      else e[k] = v;
    }
    for (const c of children || []) e.append(c);
    return e;
  }

  function fmt(v, digits) {
    if (v === null || v === undefined || !isFinite(v)) return "–";
    const a = Math.abs(v);
    if (a !== 0 && (a >= 1e4 || a < 1e-2)) return v.toExponential(2);
    return v.toFixed(digits === undefined ? 2 : digits);
  }

  // a position [m] with at most 2 decimals, trailing zeros dropped: 40, 57.5, 33.33
  function metres(v) {
    if (v === null || v === undefined || !isFinite(v)) return "–";
    return String(+(+v).toFixed(2) || 0);
  }

  function pierName(piers, x) {
    if (x === null || x === undefined) return "–";
    const i = piers.findIndex(p => Math.abs(p - x) < 1e-6);
    return i >= 0 ? "pier " + (i + 1) + " (" + metres(x) + " m)" : metres(x) + " m";
  }

  // where the banner says the scour is: near the nearest pier, or on a bridge without piers
  // at the alarm's location from the bridge start
  function suspectedWhere(a, piers) {
    if (a.nearest_pier_m !== null && a.nearest_pier_m !== undefined) {
      return "near " + pierName(piers, a.nearest_pier_m) + " ";
    }
    if (a.location_m !== null && a.location_m !== undefined) {
      return "at " + fmt(a.location_m, 1) + " m from the bridge start ";
    }
    return "";
  }

  // The one-line state of a bridge from its status document: counts, where the bridge lies in
  // the records and whether that was given (registered bridge_start_m) or estimated from the
  // baseline, lost sequences, charts that can never alarm, and why processing is halted.
  function bridgeStateText(doc) {
    let text = doc.events_stored + " events stored, " + doc.events_processed + " processed";
    const ends = doc.bridge_ends;
    if (ends) {
      text += "; bridge " + (ends.method === "given" ? "given" : "estimated") + " from " +
        fmt(ends.bridge_start_m, 1) + " m to " + fmt(ends.bridge_end_m, 1) +
        " m after the recording start";
      if (ends.start_interval_m) {
        text += " (start's 90 % interval " + fmt(ends.start_interval_m[0], 1) + "–" +
          fmt(ends.start_interval_m[1], 1) + " m)";
      }
      if (ends.warning) text += "; " + ends.warning;
    } else if (doc.bridge_start_m !== null && doc.bridge_start_m !== undefined) {
      text += "; bridge start given at " + fmt(doc.bridge_start_m, 1) +
        " m after the recording start";
    }
    // lost_sequences lists at most the 100 highest: the count is lost_count (older services:
    // the list's length)
    const nLost = doc.lost_count !== undefined ? doc.lost_count : doc.lost_sequences.length;
    if (nLost) text += "; " + nLost + " sequences lost";
    // trains outside the baseline's speeds enter no batch (out_of_range_speeds "exclude")
    if (doc.events_excluded) {
      const range = doc.baseline_speed_range_m_s;
      text += "; " + doc.events_excluded + " trains left out, their speed outside the " +
        "baseline's" + (range ? " (" + fmt(range[0], 2) + "–" + fmt(range[1], 2) + " m/s)" : "");
    }
    if (doc.speed_warning) text += "; " + doc.speed_warning;
    const blind = doc.charts_that_cannot_alarm || [];
    if (blind.length) {
      text += "; " + blind.length + (blind.length > 1 ? " charts" : " chart") +
        " can never alarm, the limit being above what the indicator reaches (" +
        blind.join(", ") + "): a larger baseline or larger batches lower the limits";
    }
    if (doc.last_error) text += "; " + doc.last_error;
    return text;
  }

  // The charts of the alarm-driving indicator whose newest S.I. is above its limit, from the
  // status document's `latest` ("batches of 20, moving chart").
  function chartsOutOfControl(doc) {
    const indicator = (doc.engine_config && doc.engine_config.indicator) || "improved";
    return (doc.latest || [])
      .filter(p => p.indicator === indicator && p.limit !== null && p.limit !== undefined &&
                   p.si > p.limit)
      .sort((x, y) => x.batch_size - y.batch_size || (x.chart < y.chart ? -1 : 1))
      .map(p => "batches of " + p.batch_size + ", " + p.chart + " chart");
  }

  // The banner of a bridge page: {className, text} from the status document, its open
  // (unresolved) alarms and the pier positions. "Every chart is in control" only when it is:
  // an alarm resolved while its chart is still out of control leaves no open alarm, and the
  // banner says so instead.
  function verdictOf(doc, openAlarms, piers) {
    if (openAlarms.length) {
      const first = openAlarms.reduce(
        (x, y) => x.raised_at_sequence <= y.raised_at_sequence ? x : y);
      return { className: "verdict alarm",
               text: "Scour suspected " + suspectedWhere(first, piers) + "since event " +
                 first.raised_at_sequence + " (" + openAlarms.length +
                 " open alarm" + (openAlarms.length > 1 ? "s" : "") + ")" };
    }
    if (doc.last_error) {
      return { className: "verdict waiting", text: "Processing halted: " + doc.last_error };
    }
    if (doc.baseline_state !== "established") {
      return { className: "verdict waiting",
               text: "Collecting the healthy baseline: " +
                 Math.min(doc.events_processed, doc.baseline_events) + " of " +
                 doc.baseline_events + " events" };
    }
    const out = chartsOutOfControl(doc);
    if (out.length) {
      return { className: "verdict alarm",
               text: "No open alarm, but " + out.length + (out.length > 1 ? " charts are" :
                 " chart is") + " out of control now (" + out.join("; ") + "): an alarm " +
                 "was resolved while its chart was still above the limit" };
    }
    if (doc.speed_warning) {
      return { className: "verdict waiting",
               text: "No open alarm, but the charts see too few trains: " + doc.speed_warning };
    }
    const blind = (doc.charts_that_cannot_alarm || []).length;
    return { className: "verdict",
             text: blind ? "No open alarm; " + blind + " of the charts can never alarm (see below)"
                         : "No open alarm: every chart is in control" };
  }

  document.getElementById("logout").addEventListener("click", async () => {
    try { await fetch("/logout", { method: "POST", credentials: "same-origin",
                                   headers: { "X-Scourwatch-Dashboard": "1" } }); }
    finally { location.href = "/login"; }
  });

  // ------------------------------------------------------------------ alarm list (live)
  const alarms = new Map();   // id -> alarm document
  let piersOf = {};           // bridge id -> pier positions [m]
  const alarmListeners = [];
  // every change the page makes to `alarms` (feed, buttons) counts up `version`; a re-read
  // of the alarm documents leaves alone what changed after the re-read was sent
  let version = 0;
  const touched = new Map();  // id -> version of the page's newest change
  const FLASH_MS = 2000;      // the new-alarm highlight (tr.flash, dashboard.css)
  const flashUntil = new Map();
  let alarmQuery = null;      // "?bridge_id=…" once the alarm list has started

  // The rows of a table updated in place: a row whose content did not change stays the same
  // element (the highlight goes on, focus stays), and a focused row that was rebuilt gets the
  // focus back on the same button (or the next one of the row) or link.
  function rowKey(tr) { return tr.dataset.alarmId || tr.dataset.bridgeId || "empty"; }

  function sealRow(tr) { tr._sig = tr.className + "|" + tr.innerHTML; return tr; }

  function syncRows(tbody, fresh) {
    const active = document.activeElement;
    let focus = null;
    if (active && active !== tbody && tbody.contains(active)) {
      focus = { key: rowKey(active.closest("tr")), action: active.dataset.action || null,
                tag: active.tagName.toLowerCase() };
    }
    const old = new Map([...tbody.children].map(tr => [rowKey(tr), tr]));
    const want = fresh.map(tr => {
      const prev = old.get(rowKey(tr));
      return prev && prev._sig !== undefined && prev._sig === tr._sig ? prev : tr;
    });
    const keep = new Set(want);
    for (const tr of [...tbody.children]) if (!keep.has(tr)) tr.remove();
    want.forEach((tr, i) => {
      const at = tbody.children[i] || null;
      if (at !== tr) tbody.insertBefore(tr, at);
    });
    if (focus && !tbody.contains(document.activeElement)) {
      const tr = want.find(r => rowKey(r) === focus.key);
      const target = tr && (focus.action
        ? tr.querySelector("[data-action='" + focus.action + "']") || tr.querySelector("button")
        : tr.querySelector(focus.tag));
      if (target) target.focus({ preventScroll: true });
    }
  }

  // Where an alarm places the change: the nearest pier and the location of the maximum, or on
  // a bridge without piers the location from the bridge start; `advice` is the alarm's
  // `inspect` annotation (the nearest pier, then its neighbours).
  function alarmWhere(a, piers) {
    const hasPier = a.nearest_pier_m !== null && a.nearest_pier_m !== undefined;
    const text = hasPier ? pierName(piers, a.nearest_pier_m) + " · max at " +
        fmt(a.location_m, 1) + " m"
      : (a.location_m === null || a.location_m === undefined ? "–"
        : "max at " + fmt(a.location_m, 1) + " m from the bridge start");
    const inspect = a.annotations && a.annotations.inspect;
    return { text: text, advice: inspect ? "Inspect " + inspect : "" };
  }

  function alarmRow(a) {
    const tr = el("tr", { "data-alarm-id": String(a.id), "data-status": a.status });
    const bridge = a.labels.bridge;
    const where = alarmWhere(a, piersOf[bridge] || []);
    // who acknowledged, or who resolved (also an alarm resolved without an acknowledgement)
    const who = a.status === "resolved" ? a.resolved_by
      : a.status === "acknowledged" ? a.acknowledged_by : null;
    const whereTd = el("td", { class: "where" }, [el("span", { text: where.text })]);
    if (where.advice) {
      whereTd.title = where.advice;
      whereTd.append(el("div", { class: "advice", text: where.advice }));
    }
    tr.append(
      el("td", { class: "num", text: String(a.id) }),
      el("td", { class: "name" }, [el("a", { href: "/bridges/" + encodeURIComponent(bridge),
                                             text: bridge })]),
      el("td", { class: "num", text: String(a.raised_at_sequence) }),
      el("td", { text: a.labels.indicator + " " + a.labels.chart + ", batches of " +
                       a.labels.batch_size }),
      whereTd,
      el("td", { class: "num", text: fmt(a.si) + " / " + fmt(a.limit) }),
      el("td", { class: "status status-" + a.status, text: a.status + (who ? " by " + who : "") }),
      el("td", { text: a.engine_state +
                 (a.cleared_at_sequence ? " at " + a.cleared_at_sequence : "") }));
    if (IS_ADMIN) {
      const td = el("td");
      if (a.status === "firing") td.append(actionButton(a, "ack", "Acknowledge"));
      if (a.status !== "resolved") td.append(actionButton(a, "resolve", "Resolve"));
      tr.append(td);
    }
    sealRow(tr);
    // a row rebuilt while its highlight runs goes on with it where it was
    const until = flashUntil.get(a.id) || 0, left = until - Date.now();
    if (left > 0) {
      tr.classList.add("flash");
      tr.style.animationDelay = (left - FLASH_MS) + "ms";
      tr.addEventListener("animationend", () => {
        tr.classList.remove("flash"); tr.style.animationDelay = "";
      }, { once: true });
    }
    return tr;
  }

  function actionButton(a, action, label) {
    const b = el("button", { class: "act", type: "button", text: label,
                             "data-action": action });
    b.addEventListener("click", async () => {
      b.disabled = true;
      try {
        const doc = await api("/v1/alarms/" + a.id + "/" + action, {
          method: "POST", headers: { "Content-Type": "application/json" }, body: "{}" });
        upsertAlarm(doc, false);
      } catch (e) { b.disabled = false; alert(label + " failed: " + e.message); }
    });
    return b;
  }

  function renderAlarms() {
    const tbody = document.querySelector("#alarms tbody");
    if (!tbody) return;
    const rows = [...alarms.values()].sort((x, y) => {
      const ox = x.status === "resolved" ? 1 : 0, oy = y.status === "resolved" ? 1 : 0;
      return ox - oy || y.id - x.id;
    });
    const fresh = rows.map(alarmRow);
    if (!rows.length) {
      fresh.push(sealRow(el("tr", { class: "empty" }, [el("td", { colSpan: 9,
        text: "No alarms." })])));
    }
    syncRows(tbody, fresh);
    const open = rows.filter(a => a.status !== "resolved").length;
    document.getElementById("alarm-count").textContent = "(" + open + " open, " +
      rows.length + " in all)";
  }

  function notifyAlarms() { for (const f of alarmListeners) f(); }

  // a new alarm is said in the page's polite live region (screen readers)
  function announce(a) {
    const news = document.getElementById("alarm-news");
    if (!news) return;
    const where = alarmWhere(a, piersOf[a.labels.bridge] || []).text;
    news.textContent = "New alarm #" + a.id + " on " + a.labels.bridge + ": " +
      a.labels.indicator + " " + a.labels.chart + " chart, batches of " + a.labels.batch_size +
      ", raised at event " + a.raised_at_sequence + (where !== "–" ? ", " + where : "");
  }

  function upsertAlarm(a, flash) {
    if (BRIDGE && a.labels.bridge !== BRIDGE) return;
    alarms.set(a.id, a);
    touched.set(a.id, ++version);
    if (flash) { flashUntil.set(a.id, Date.now() + FLASH_MS); announce(a); }
    renderAlarms();
    notifyAlarms();
  }

  // Re-read the alarm documents: an open alarm's location follows its out-of-control batches
  // as events are processed, and the feed only says so when it comes to name another pier.
  async function reloadAlarms() {
    const since = version;
    const doc = await api("/v1/dashboard/alarms" + alarmQuery);
    let changed = false;
    for (const a of doc.alarms) {
      if ((touched.get(a.id) || 0) > since) continue;  // the feed or a button was newer
      const old = alarms.get(a.id);
      if (old && JSON.stringify(old) === JSON.stringify(a)) continue;
      alarms.set(a.id, a);
      changed = true;
    }
    if (changed) { renderAlarms(); notifyAlarms(); }
    return doc;
  }

  async function startAlarms() {
    alarmQuery = BRIDGE ? "?bridge_id=" + encodeURIComponent(BRIDGE) : "";
    const doc = await reloadAlarms();
    renderAlarms();
    const params = new URLSearchParams({ after: String(doc.cursor) });
    if (BRIDGE) params.set("bridge_id", BRIDGE);
    const live = document.getElementById("live");
    const source = new EventSource("/v1/alarms/stream?" + params.toString());
    source.onopen = () => { live.textContent = "● live"; live.classList.add("on"); };
    source.onerror = () => { live.textContent = "○ reconnecting"; live.classList.remove("on"); };
    for (const kind of ["raised", "cleared", "relocated", "acknowledged", "resolved"]) {
      source.addEventListener(kind, ev => {
        const change = JSON.parse(ev.data);
        upsertAlarm(change.alarm, kind === "raised");
      });
    }
  }

  // ------------------------------------------------------------------ bridges table
  async function refreshBridges() {
    const doc = await api("/v1/dashboard/bridges");
    const tbody = document.querySelector("#bridges tbody");
    const fresh = [];
    for (const b of doc.bridges) {
      piersOf[b.id] = b.pier_positions_m;
      const done = Math.min(b.events_processed, b.baseline_events);
      const pct = Math.round(100 * done / b.baseline_events);
      const baseline = b.baseline_state === "established"
        ? el("span", { text: "established (" + b.baseline_events + " events)" })
        : el("span", {}, [el("span", { class: "progress" }, [el("span",
            { style: "width:" + pct + "%" })]), pct + " % of " + b.baseline_events]);
      const open = b.open_alarms.length;
      const latest = b.latest.filter(p => p.indicator === b.driving_indicator &&
        p.chart === "moving").map(p => "B" + p.batch_size + ": " + fmt(p.si) + " / " +
        fmt(p.limit)).join(" · ");
      // events processed, not the sequence processed through: lost sequences are no events
      fresh.push(sealRow(el("tr", { "data-bridge-id": b.id }, [
        el("td", { class: "name" }, [el("a", { href: "/bridges/" + encodeURIComponent(b.id),
                                              text: b.name + " (" + b.id + ")" })]),
        el("td", {}, [baseline]),
        el("td", { class: "num", text: String(b.events_stored) }),
        el("td", { class: "num", text: String(b.events_processed) +
          (b.waiting_for_sequence ? " (waiting for " + b.waiting_for_sequence + ")" : "") }),
        el("td", {}, [el("span", { class: "badge" + (open ? " alarm" : ""),
                                   text: String(open) })]),
        el("td", { text: b.last_event ? b.last_event.recorded_at + " (#" +
                   b.last_event.sequence + ")" : "–" }),
        el("td", { class: "num", text: latest || "–" })])));
    }
    if (!doc.bridges.length) {
      fresh.push(sealRow(el("tr", { class: "empty" }, [el("td", { colSpan: 7,
        text: "No bridge registered yet." })])));
    }
    syncRows(tbody, fresh);
    renderAlarms();
  }

  // ------------------------------------------------------------------ canvas heat maps
  const VIRIDIS = [[68, 1, 84], [72, 40, 120], [62, 74, 137], [49, 104, 142], [38, 130, 142],
                   [31, 158, 137], [53, 183, 121], [110, 206, 88], [181, 222, 43],
                   [253, 231, 37]];

  function colour(t) {
    t = Math.max(0, Math.min(1, t)) * (VIRIDIS.length - 1);
    const i = Math.min(VIRIDIS.length - 2, Math.floor(t)), f = t - i;
    const a = VIRIDIS[i], b = VIRIDIS[i + 1];
    return [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2])];
  }

  function niceTicks(lo, hi, n) {
    const span = hi - lo;
    if (!(span > 0)) return [lo];
    const raw = span / n, mag = Math.pow(10, Math.floor(Math.log10(raw)));
    const step = [1, 2, 5, 10].map(m => m * mag).find(s => s >= raw);
    const out = [];
    for (let v = Math.ceil(lo / step) * step; v <= hi + 1e-9; v += step) out.push(+v.toFixed(6));
    return out;
  }

  function quantile(values, q) {
    const s = values.filter(isFinite).sort((a, b) => a - b);
    return s.length ? s[Math.min(s.length - 1, Math.floor(q * (s.length - 1)))] : 0;
  }

  /* opts: x[], y[] (increasing), z[y][x], xLabel, yLabel, zLabel, vlines [{x, label, colour,
     dash, width}], strip {x[], v[], label} drawn above the map. */
  function heatmap(canvas, opts) {
    const dpr = window.devicePixelRatio || 1;
    const W = canvas.clientWidth, H = canvas.clientHeight;
    canvas.width = Math.round(W * dpr); canvas.height = Math.round(H * dpr);
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, W, H);
    const stripH = opts.strip ? 60 : 0;
    const m = { l: 52, r: 78, t: 10 + stripH + (opts.strip ? 8 : 0), b: 38 };
    const pw = W - m.l - m.r, ph = H - m.t - m.b;
    const nx = opts.x.length, ny = opts.y.length;
    const flat = [].concat(...opts.z);
    const zmax = quantile(flat, 0.995) || 1;
    // the image, one cell per pixel, low frequencies at the bottom
    const img = ctx.createImageData(nx, ny);
    for (let j = 0; j < ny; j++) {
      const row = opts.z[j];
      for (let i = 0; i < nx; i++) {
        const c = colour(row[i] / zmax), k = 4 * ((ny - 1 - j) * nx + i);
        img.data[k] = c[0]; img.data[k + 1] = c[1]; img.data[k + 2] = c[2]; img.data[k + 3] = 255;
      }
    }
    const off = document.createElement("canvas");
    off.width = nx; off.height = ny;
    off.getContext("2d").putImageData(img, 0, 0);
    ctx.imageSmoothingEnabled = false;
    ctx.drawImage(off, m.l, m.t, pw, ph);
    const x0 = opts.x[0], x1 = opts.x[nx - 1], y0 = opts.y[0], y1 = opts.y[ny - 1];
    const X = v => m.l + (v - x0) / (x1 - x0) * pw;
    const Y = v => m.t + ph - (v - y0) / (y1 - y0) * ph;
    // axes
    ctx.strokeStyle = "#1d2330"; ctx.lineWidth = 1; ctx.strokeRect(m.l, m.t, pw, ph);
    ctx.fillStyle = "#1d2330"; ctx.font = "11px system-ui, sans-serif";
    ctx.textAlign = "center"; ctx.textBaseline = "top";
    for (const t of niceTicks(x0, x1, 8)) {
      ctx.fillText(String(t), X(t), m.t + ph + 4);
      ctx.beginPath(); ctx.moveTo(X(t), m.t + ph); ctx.lineTo(X(t), m.t + ph + 3); ctx.stroke();
    }
    ctx.fillText(opts.xLabel, m.l + pw / 2, m.t + ph + 20);
    ctx.textAlign = "right"; ctx.textBaseline = "middle";
    for (const t of niceTicks(y0, y1, 6)) {
      ctx.fillText(String(t), m.l - 5, Y(t));
    }
    ctx.save(); ctx.translate(13, m.t + ph / 2); ctx.rotate(-Math.PI / 2);
    ctx.textAlign = "center"; ctx.fillText(opts.yLabel, 0, 0); ctx.restore();
    // colour bar
    const cbx = m.l + pw + 14, cbw = 12;
    for (let k = 0; k < ph; k++) {
      const c = colour(1 - k / ph);
      ctx.fillStyle = "rgb(" + c.map(Math.round).join(",") + ")";
      ctx.fillRect(cbx, m.t + k, cbw, 1.5);
    }
    ctx.strokeRect(cbx, m.t, cbw, ph);
    ctx.fillStyle = "#1d2330"; ctx.textAlign = "left";
    ctx.fillText(fmt(zmax), cbx + cbw + 3, m.t + 5);
    ctx.fillText("0", cbx + cbw + 3, m.t + ph - 5);
    ctx.save(); ctx.translate(cbx + cbw + 12, m.t + ph / 2); ctx.rotate(-Math.PI / 2);
    ctx.textAlign = "center"; ctx.fillText(opts.zLabel, 0, 12); ctx.restore();
    // the S profile strip
    if (opts.strip) {
      const s = opts.strip, top = 10, vmax = Math.max(...s.v) || 1;
      ctx.strokeStyle = "#9aa3b5"; ctx.strokeRect(m.l, top, pw, stripH);
      ctx.strokeStyle = "#c62828"; ctx.lineWidth = 1.6; ctx.beginPath();
      s.x.forEach((xv, i) => {
        const px = X(xv), py = top + stripH - s.v[i] / vmax * (stripH - 4);
        if (i) ctx.lineTo(px, py); else ctx.moveTo(px, py);
      });
      ctx.stroke();
      let k = 0;
      s.v.forEach((v, i) => { if (v > s.v[k]) k = i; });
      ctx.fillStyle = "#c62828"; ctx.beginPath();
      ctx.arc(X(s.x[k]), top + stripH - s.v[k] / vmax * (stripH - 4), 4, 0, 2 * Math.PI);
      ctx.fill();
      ctx.textAlign = "center"; ctx.textBaseline = "bottom";
      ctx.fillText("max " + fmt(s.x[k], 0) + " m", Math.min(Math.max(X(s.x[k]), m.l + 30),
        m.l + pw - 30), top + stripH - 2);
      ctx.fillStyle = "#1d2330"; ctx.textAlign = "left"; ctx.textBaseline = "top";
      ctx.fillText(s.label, m.l + 4, top + 2);
    }
    // vertical markers (bridge ends, piers)
    for (const v of opts.vlines || []) {
      if (v.x < x0 || v.x > x1) continue;
      ctx.save();
      ctx.strokeStyle = v.colour || "#fff"; ctx.lineWidth = v.width || 1.5;
      ctx.setLineDash(v.dash || []);
      ctx.beginPath(); ctx.moveTo(X(v.x), opts.strip ? 10 : m.t); ctx.lineTo(X(v.x), m.t + ph);
      ctx.stroke(); ctx.restore();
      if (v.label) {
        ctx.save(); ctx.fillStyle = v.colour || "#fff"; ctx.font = "bold 11px system-ui";
        ctx.textAlign = "left"; ctx.textBaseline = "top";
        ctx.fillText(v.label, X(v.x) + 3, m.t + 3 + (v.row || 0) * 13); ctx.restore();
      }
    }
    canvas.dataset.rendered = "1";
    canvas.dataset.cells = String(nx * ny);
  }

  // ------------------------------------------------------------------ bridge page
  function alarmDrawHook(state, b) {
    return u => {
      const ctx = u.ctx;
      const raised = state.alarmsFor(b).map(a => a.raised_at_sequence);
      if (raised.length) {
        // shade everything since the first alarm: where the scour shows up
        const x0 = Math.max(u.bbox.left, u.valToPos(Math.min(...raised), "x", true));
        ctx.save(); ctx.fillStyle = "rgba(198,40,40,0.07)";
        ctx.fillRect(x0, u.bbox.top, u.bbox.left + u.bbox.width - x0, u.bbox.height);
        ctx.restore();
      }
      for (const a of state.alarmsFor(b)) {
        const x = u.valToPos(a.raised_at_sequence, "x", true);
        if (x < u.bbox.left || x > u.bbox.left + u.bbox.width) continue;
        ctx.save();
        ctx.strokeStyle = "rgba(198,40,40,0.8)"; ctx.lineWidth = 2 * devicePixelRatio;
        ctx.setLineDash([6 * devicePixelRatio, 4 * devicePixelRatio]);
        ctx.beginPath(); ctx.moveTo(x, u.bbox.top); ctx.lineTo(x, u.bbox.top + u.bbox.height);
        ctx.stroke(); ctx.restore();
      }
    };
  }

  function pierDrawHook(state) {
    return u => {
      const ctx = u.ctx, dpr = devicePixelRatio;
      const lines = [[0, "bridge start", "#5b6475", []], [state.length_m, "bridge end",
        "#5b6475", []]].concat(state.piers.map((p, i) => [p, "pier " + (i + 1), "#3f6fd8",
        [5 * dpr, 4 * dpr]]));
      for (const [v, label, col, dash] of lines) {
        const y = u.valToPos(v, "y", true);
        ctx.save(); ctx.strokeStyle = col; ctx.lineWidth = 1.2 * dpr; ctx.setLineDash(dash);
        ctx.beginPath(); ctx.moveTo(u.bbox.left, y); ctx.lineTo(u.bbox.left + u.bbox.width, y);
        ctx.stroke();
        ctx.fillStyle = col; ctx.font = (11 * dpr) + "px system-ui"; ctx.textBaseline = "bottom";
        ctx.textAlign = "right";
        ctx.fillText(label + " (" + metres(v) + " m)", u.bbox.left + u.bbox.width - 4 * dpr,
          y - 2 * dpr);
        ctx.restore();
      }
    };
  }

  // the width of a chart: its grid cell's (.chart has min-width 0, so that is the column's)
  function chartWidth(container) { return Math.max(200, container.clientWidth - 8); }

  function waitingText(doc) {
    return "Waiting for the baseline (" + Math.min(doc.events_processed, doc.baseline_events) +
      " of " + doc.baseline_events + " events)";
  }

  async function startBridge() {
    const bridge = await api("/v1/bridges/" + encodeURIComponent(BRIDGE));
    piersOf[BRIDGE] = bridge.pier_positions_m;
    renderAlarms();
    let lastDoc = bridge;
    const established = () => lastDoc.baseline_state === "established";
    const cfg = bridge.engine_config || {};
    const sizes = (cfg.batch_sizes || [20, 50, 100, 200]).slice().sort((a, b) => b - a);
    const indicator = cfg.indicator || "improved";
    const state = {
      piers: bridge.pier_positions_m, length_m: bridge.length_m, sizes: sizes,
      series: {}, si: {}, loc: {},
      alarmsFor: b => [...alarms.values()].filter(a => +a.labels.batch_size === b &&
        a.labels.indicator === indicator),
    };
    document.getElementById("bridge-title").textContent = bridge.name + " (" + bridge.id + ")";
    const siBox = document.getElementById("si-charts");
    const locBox = document.getElementById("loc-charts");
    const divs = {};
    // every chart's cell first, then the charts: a grid holding one cell gives it the whole
    // row, which made the first chart of each figure twice too wide
    for (const b of sizes) {
      state.series[b] = { seq: [], si: [], limit: [], loc: [], ewma: new Map() };
      const siDiv = el("div", { class: "chart", id: "si-" + b, "data-points": "0",
                                role: "img" },
        [el("div", { class: "title", text: "Batches of " + b + " events (" + indicator +
                     " S.I.)" }), el("p", { class: "note wait" })]);
      const locDiv = el("div", { class: "chart", id: "loc-" + b, "data-points": "0",
                                 role: "img" },
        [el("div", { class: "title", text: "Batches of " + b + " events" }),
         el("p", { class: "note wait" })]);
      siBox.append(siDiv); locBox.append(locDiv);
      divs[b] = { si: siDiv, loc: locDiv };
    }
    for (const b of sizes) {
      const siDiv = divs[b].si, locDiv = divs[b].loc;
      state.si[b] = new uPlot({
        width: chartWidth(siDiv), height: 220,
        scales: { x: { time: false }, y: { distr: 3 } },
        axes: [{ label: "event number" }, { label: "S.I.", size: 60, labelSize: 20 }],
        legend: { live: false },
        series: [{ label: "event" },
          { label: "S.I.", stroke: "#1d2330", width: 1.2 },
          { label: "control limit", stroke: "#c62828", width: 1.5, dash: [8, 5] },
          { label: "EWMA S.I.", stroke: "#ef6c00", width: 1.2, spanGaps: true,
            points: { show: true, size: 4, fill: "#ef6c00", stroke: "#ef6c00" } },
          { label: "EWMA limit", stroke: "#ef6c00", width: 1.2, dash: [2, 4], spanGaps: true },
          { label: "alarm raised (moving)", stroke: "#c62828", paths: () => null,
            points: { show: true, size: 11, fill: "#c62828", stroke: "#7f0000" } },
          { label: "alarm raised (EWMA)", stroke: "#c62828", paths: () => null,
            points: { show: true, size: 11, fill: "#c62828", stroke: "#ef6c00" } }],
        hooks: { draw: [alarmDrawHook(state, b)] },
      }, [[], [], [], [], [], [], []], siDiv);
      state.loc[b] = new uPlot({
        width: chartWidth(locDiv), height: 220,
        scales: { x: { time: false }, y: { range: [-5, bridge.length_m + 5] } },
        legend: { live: false },
        axes: [{ label: "event number" }, { label: "location of the max. [m]", size: 70,
                 labelSize: 20 }],
        series: [{ label: "event" },
          { label: "location", stroke: "#6b7385", paths: () => null,
            points: { show: true, size: 5, fill: "#6b7385", stroke: "#6b7385" } },
          { label: "since an alarm", stroke: "#c62828", paths: () => null,
            points: { show: true, size: 6, fill: "#c62828", stroke: "#c62828" } }],
        hooks: { draw: [pierDrawHook(state), alarmDrawHook(state, b)] },
      }, [[], [], []], locDiv);
      charts["si-" + b] = state.si[b];
      charts["loc-" + b] = state.loc[b];
    }

    function redraw(b) {
      const s = state.series[b];
      const own = state.alarmsFor(b);
      // each chart's alarms on its own series: the moving and the EWMA chart of one batch
      // size may alarm at the same event
      const moving = new Set(own.filter(a => a.labels.chart !== "ewma")
        .map(a => a.raised_at_sequence));
      const ewmaRaised = new Set(own.filter(a => a.labels.chart === "ewma")
        .map(a => a.raised_at_sequence));
      const first = Math.min(...own.map(a => a.raised_at_sequence), Infinity);
      // a log axis: a (numerically) zero S.I. -- the batch that is the baseline itself -- is
      // not drawn, it would stretch the axis over dozens of decades
      const top = s.si.reduce((m, v) => (v > m ? v : m), 0);
      const pos = v => (v !== null && v > top * 1e-9 ? v : null);
      const ew = s.seq.map(q => (s.ewma.has(q) ? s.ewma.get(q) : null));
      // the marker sits on the curve of the chart that raised the alarm
      const movingY = s.seq.map((q, i) => (moving.has(q) ? pos(s.si[i]) : null));
      const ewmaY = s.seq.map((q, i) => (ewmaRaised.has(q)
        ? (ew[i] ? pos(ew[i].si) : pos(s.si[i])) : null));
      state.si[b].setData([s.seq, s.si.map(pos), s.limit.map(pos),
        ew.map(e => (e ? pos(e.si) : null)), ew.map(e => (e ? pos(e.limit) : null)), movingY,
        ewmaY]);
      state.loc[b].setData([s.seq, s.loc.map((v, i) => s.seq[i] < first ? v : null),
                            s.loc.map((v, i) => s.seq[i] >= first ? v : null)]);
      const n = s.seq.length;
      const wait = n ? "" : established() ? "No batch of " + b + " events processed yet"
        : waitingText(lastDoc);
      for (const kind of ["si", "loc"]) {
        const div = divs[b][kind];
        div.dataset.points = String(n);
        const note = div.querySelector(".wait");
        note.textContent = wait; note.hidden = !wait;
        const span = n ? ": events " + s.seq[0] + " to " + s.seq[n - 1] : ": no points yet";
        div.setAttribute("aria-label", (kind === "si"
          ? "Scour indicator (" + indicator + " S.I.) against event number, batches of " + b +
            " events, with its control limit" + span + ", " + own.length + " alarm" +
            (own.length === 1 ? "" : "s")
          : "Location of the maximum against event number, batches of " + b + " events" +
            span + (own.length ? ", red since the first alarm at event " + first : "")) +
          (wait ? ". " + wait : ""));
      }
      divs[b].si.dataset.alarms = String(own.length);
    }

    async function pull(b) {
      const s = state.series[b];
      for (;;) {
        const after = s.seq.length ? s.seq[s.seq.length - 1] : 0;
        const doc = await api("/v1/bridges/" + encodeURIComponent(BRIDGE) +
          "/indicator?batch_size=" + b + "&indicator=" + indicator +
          "&chart=moving&limit=5000&after_sequence=" + after);
        for (const p of doc.points) {
          s.seq.push(p.sequence); s.si.push(p.si); s.limit.push(p.limit); s.loc.push(p.location_m);
        }
        if (doc.points.length < 5000) break;
      }
      const afterE = s.ewma.size ? Math.max(...s.ewma.keys()) : 0;
      const ed = await api("/v1/bridges/" + encodeURIComponent(BRIDGE) +
        "/indicator?batch_size=" + b + "&indicator=" + indicator +
        "&chart=ewma&limit=5000&after_sequence=" + afterE);
      for (const p of ed.points) s.ewma.set(p.sequence, { si: p.si, limit: p.limit });
      redraw(b);
    }

    // the banner is a polite live region: only a changed sentence is written (and said)
    function setText(id, text) {
      const e = document.getElementById(id);
      if (e.textContent !== text) e.textContent = text;
    }

    function verdict(doc) {
      const v = document.getElementById("verdict");
      const open = [...alarms.values()].filter(a => a.status !== "resolved");
      const out = verdictOf(doc, open, state.piers);
      v.className = out.className;
      setText("verdict", out.text);
      setText("bridge-state", bridgeStateText(doc));
    }

    const baselineCanvas = document.getElementById("baseline-heat");
    const deltaCanvas = document.getElementById("delta-heat");
    let baselineData = null;
    function paintBaseline() {
      const d = baselineData;
      const ends = d.bridge_ends_method === "given" ? "given" : "estimated";
      const vl = [
        { x: d.bridge_start_m, label: "bridge start " + fmt(d.bridge_start_m, 1) + " m",
          colour: "#ffffff", width: 2.5 },
        { x: d.bridge_end_m, label: "bridge end " + fmt(d.bridge_end_m, 1) + " m",
          colour: "#ffffff", width: 2.5, row: 1 }]
        .concat(d.pier_positions_m.map(p => ({ x: d.bridge_start_m + p, colour:
          "rgba(255,255,255,0.55)", width: 1, dash: [4, 4] })));
      heatmap(baselineCanvas, {
        x: d.positions_m, y: d.frequencies_hz, z: d.mean_moduli,
        xLabel: "distance from the recording start [m]", yLabel: "frequency [Hz]",
        zLabel: "mean |W|", vlines: vl });
      baselineCanvas.setAttribute("aria-label", "Heat map of the baseline's mean CWT moduli " +
        "over frequency and distance from the recording start; the " + ends + " bridge start " +
        fmt(d.bridge_start_m, 1) + " m and end " + fmt(d.bridge_end_m, 1) + " m");
      setText("baseline-ends", ends + " bridge ends");
      setText("baseline-note", "Mean of the " + d.baseline_events +
        " baseline events; dashed: the piers at the " + ends + " positions.");
    }

    async function drawBaseline() {
      if (baselineData) return;
      try {
        baselineData = await api("/v1/bridges/" + encodeURIComponent(BRIDGE) +
          "/baseline/moduli");
        paintBaseline();
      } catch (e) {
        if (e.status !== 409) throw e;
        setText("baseline-note", e.message);
      }
    }

    const select = document.getElementById("delta-batch");
    for (const b of sizes) select.append(el("option", { value: String(b), text: String(b) }));
    let deltaKey = null, deltaData = null;
    function paintDelta() {
      const d = deltaData;
      const vl = [{ x: 0, colour: "#ffffff", width: 2 }, { x: d.length_m, colour: "#ffffff",
        width: 2 }].concat(d.pier_positions_m.map((p, i) => ({ x: p, label: "P" + (i + 1),
          colour: "#ffffff", width: 1.2, dash: [5, 4] })));
      heatmap(deltaCanvas, {
        x: d.positions_m, y: d.frequencies_hz, z: d.delta_moduli,
        xLabel: "position on the bridge [m]", yLabel: "frequency [Hz]", zLabel: "|ΔM|",
        vlines: vl, strip: { x: d.profile_positions_m, v: d.profile,
                             label: "S = Σ_f |ΔM| (Eq. 11)" } });
      let k = 0;
      d.profile.forEach((v, i) => { if (v > d.profile[k]) k = i; });
      deltaCanvas.setAttribute("aria-label", "Heat map of |ΔM| of the newest batch of " +
        select.value + " events (events " + d.first_sequence + " to " + d.last_sequence +
        ") over frequency and position on the bridge; S is largest at " +
        metres(d.profile_positions_m[k]) + " m");
      setText("delta-note", "Events " + d.first_sequence + "–" + d.last_sequence +
        " against the baseline.");
    }

    async function drawDelta(force) {
      const b = +select.value;
      try {
        const d = await api("/v1/bridges/" + encodeURIComponent(BRIDGE) +
          "/delta-moduli?batch_size=" + b);
        const key = b + ":" + d.last_sequence;
        if (key === deltaKey && !force) return;
        deltaKey = key; deltaData = d;
        paintDelta();
      } catch (e) {
        if (e.status !== 409) throw e;
        setText("delta-note", e.message);
      }
    }
    select.addEventListener("change", () => {
      if (established()) drawDelta(true).catch(e => console.error(e));
    });

    // before the baseline is established there is nothing to draw: say so, fetch nothing
    function waitNotes() {
      const text = waitingText(lastDoc);
      setText("baseline-note", text + ": the mean moduli are drawn once it is established.");
      setText("delta-note", text + ": |ΔM| needs the baseline.");
    }

    alarmListeners.push(() => { for (const b of sizes) redraw(b); });

    async function refresh() {
      const doc = await api("/v1/bridges/" + encodeURIComponent(BRIDGE));
      lastDoc = doc;
      await reloadAlarms();
      verdict(doc);
      for (const b of sizes) await pull(b);
      if (established()) {
        await drawBaseline();
        await drawDelta(false);
      } else {
        waitNotes();
      }
    }
    alarmListeners.push(() => verdict(lastDoc));
    await refresh();
    setInterval(() => refresh().catch(e => console.error(e)), REFRESH_MS);
    // a resize redraws what is drawn at the new size, from the data it already has
    let resizing = null;
    window.addEventListener("resize", () => {
      clearTimeout(resizing);
      resizing = setTimeout(() => {
        for (const b of sizes) {
          state.si[b].setSize({ width: chartWidth(divs[b].si), height: 220 });
          state.loc[b].setSize({ width: chartWidth(divs[b].loc), height: 220 });
        }
        if (baselineData) paintBaseline();
        if (deltaData) paintDelta();
      }, 100);
    });
  }

  // ------------------------------------------------------------------ start
  async function main() {
    if (PAGE === "index") {
      await refreshBridges();
      await startAlarms();
      setInterval(() => refreshBridges().then(reloadAlarms).catch(e => console.error(e)),
        REFRESH_MS);
    } else if (PAGE === "bridge") {
      await startAlarms();
      await startBridge();
    }
    body.dataset.ready = "1";
  }
  main().catch(e => { console.error(e); body.dataset.error = String(e.message || e); });
})();
