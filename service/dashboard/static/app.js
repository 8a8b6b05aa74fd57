/* DECI dashboard: plain JavaScript over the public REST API (/api/v1) and its SSE feed, Leaflet
 * (vendored) for the map, SVG for the charts.
 *
 * Parts: the overview of every area (/overview), the headline of the latest minute with its level,
 * percentile, trend and explanation (/live: `context`, `top`, `explanation`), the feed's honest state
 * (stale banner), open alerts (/alerts and the SSE `alert` event; acknowledged ones hidden in this
 * browser), the map of the minute's ships (/areas/{area}/minutes/{minute}: per ship `share`,
 * `neighbours`, `nearest_m`, and the collection's `top`) over an offline coastline
 * (coastlines/<area>.geojson), the last 24 h, the typical day by month (/hourly) and the monthly table
 * (/monthly). Colours of ships and heat map use one scale per area: the 5th to 99th percentile of its
 * stored minutes' ln DECI over the last SCALE_DAYS days (/minutes?format=csv).
 * Nulls the API gives on purpose are said in words (level "unknown" while the baseline is short, no
 * explanation when the store keeps no ships); any failed request is shown on the status line.
 */
(function () {
  "use strict";

  var SVG_NS = "http://www.w3.org/2000/svg";
  var SERIES_HOURS = 24;
  var HEAT_MONTHS = 12;
  var MINUTE_S = 60;
  var STALE_AFTER_S = 2 * MINUTE_S;
  var AGG_REFRESH_MS = 10 * 60 * 1000;
  var OVERVIEW_REFRESH_MS = 15 * 1000;
  var SCALE_DAYS = 28;                       // window of the fixed colour scale (the default context.baseline_days)
  var SCALE_LO_PCT = 5, SCALE_HI_PCT = 99;   // its ends: these percentiles of the window's ln DECI
  var TREND_FLAT = 0.05;                     // |trend_15m| below this (ln units) is drawn as a flat arrow
  var M_PER_DEG = 6371000 * Math.PI / 180;   // docs/method.md §3: sphere of 6 371 km
  var M_PER_NM = 1852;
  var LEVELS = { normal: "●", elevated: "▲", high: "◆", unknown: "?" };
  var LEVEL_RANK = { high: 0, elevated: 1, normal: 2, unknown: 3 };

  var state = {
    areas: [],
    area: null,
    config: {},
    context: {},       // area name -> its context settings, when /config gives them (baseline_days)
    coastlines: {},    // area name -> true when the package has its coastline
    es: null,
    feed: "idle",      // idle | connecting | open | reconnecting
    lastMinute: null,  // ISO string of the newest minute shown
    arrivedAt: null,   // ms (browser clock) when the newest minute became known to the page
    live: null,
    snapshot: null,
    series: [],
    scale: null,       // fixed colour scale of the area: {lo, hi, note}
    selected: null,    // MMSI of the ship whose panel is open
    alerts: [],
    overview: null,
    overviewAt: 0,     // ms (browser clock) of the last /overview answer
    openAlerts: [],    // open alerts of every area (the banner)
    aggAt: 0,
    generation: 0
  };

  // ------------------------------------------------------------------ helpers

  function $(id) { return document.getElementById(id); }

  var TOKEN = new URLSearchParams(location.search).get("access_token");

  function apiUrl(path, params) {
    var url = new URL(path.charAt(0) === "/" ? path.slice(1) : "api/v1/" + path, document.baseURI);
    if (TOKEN) url.searchParams.set("access_token", TOKEN);
    if (params) {
      Object.keys(params).forEach(function (k) {
        if (params[k] !== undefined && params[k] !== null) url.searchParams.set(k, params[k]);
      });
    }
    return url.toString();
  }

  function getJSON(path, params) {
    return fetch(apiUrl(path, params), { headers: { Accept: "application/json" } }).then(function (resp) {
      if (resp.ok) return resp.json();
      return resp.json().catch(function () { return {}; }).then(function (body) {
        var err = new Error((body && body.message) || ("HTTP " + resp.status));
        err.status = resp.status;
        throw err;
      });
    });
  }

  function status(text) { $("status").textContent = text || ""; }

  function el(name, attrs, parent) {
    var node = document.createElementNS(SVG_NS, name);
    if (attrs) Object.keys(attrs).forEach(function (k) { node.setAttribute(k, attrs[k]); });
    if (parent) parent.appendChild(node);
    return node;
  }

  function text(parent, x, y, content, attrs) {
    var t = el("text", Object.assign({ x: x, y: y }, attrs || {}), parent);
    t.textContent = content;
    return t;
  }

  function titled(node, content) { el("title", null, node).textContent = content; return node; }

  function html(tag, attrs, content) {
    var n = document.createElement(tag);
    if (attrs) Object.keys(attrs).forEach(function (k) { n.setAttribute(k, attrs[k]); });
    if (content !== undefined) n.textContent = content;
    return n;
  }

  // The font size in SVG user units that renders at `px` CSS pixels (scaled with the page's type).
  function fontUnits(svg, viewWidth, px) {
    var shown = svg.getBoundingClientRect().width || viewWidth;
    var root = parseFloat(getComputedStyle(document.documentElement).fontSize) || 16;
    var units = px * root / 16 * viewWidth / shown;
    svg.style.fontSize = units.toFixed(2) + "px";
    return units;
  }

  function clear(node) { while (node.firstChild) node.removeChild(node.firstChild); }

  function fmt(v, digits) {
    if (v === null || v === undefined || !isFinite(v)) return "–";
    return Number(v).toFixed(digits === undefined ? 3 : digits);
  }

  function pct(share) {
    if (share === null || share === undefined || !isFinite(share)) return "–";
    var p = share * 100;
    return (p >= 99.95 && p < 100 ? ">99.9" : p > 0 && p < 0.1 ? "<0.1" : p.toFixed(p >= 10 ? 0 : 1)) + " %";
  }

  function km(m) {
    if (m === null || m === undefined || !isFinite(m)) return "–";
    return m < 1000 ? Math.round(m) + " m" : (m / 1000).toFixed(m < 10000 ? 2 : 1) + " km";
  }

  function kmNm(m) {
    if (m === null || m === undefined || !isFinite(m)) return "–";
    return km(m) + " (" + (m / M_PER_NM).toFixed(m < M_PER_NM * 10 ? 2 : 1) + " NM)";
  }

  function ageText(s) {
    if (s === null || s === undefined || !isFinite(s)) return "–";
    if (s < 0) s = 0;
    return s < 120 ? Math.round(s) + " s" : s < 7200 ? Math.round(s / 60) + " min" :
      s < 172800 ? Math.round(s / 3600) + " h" : Math.round(s / 86400) + " days";
  }

  function showEmpty(id, empty, message) {
    var p = $(id + "-empty");
    p.hidden = !empty;
    if (message) p.textContent = message;
    $(id).style.display = empty ? "none" : "";
  }

  function tzFormat(tz, opts) {
    try { return new Intl.DateTimeFormat("en-GB", Object.assign({ timeZone: tz }, opts)); }
    catch (e) { return new Intl.DateTimeFormat("en-GB", Object.assign({ timeZone: "UTC" }, opts)); }
  }

  function localMonth(date, tz) {
    var parts = tzFormat(tz, { year: "numeric", month: "2-digit" }).formatToParts(date);
    var y = parts.find(function (p) { return p.type === "year"; }).value;
    var m = parts.find(function (p) { return p.type === "month"; }).value;
    return y + "-" + m;
  }

  function addMonths(month, n) {
    var y = parseInt(month.slice(0, 4), 10), m = parseInt(month.slice(5, 7), 10) - 1 + n;
    y += Math.floor(m / 12); m = ((m % 12) + 12) % 12;
    return String(y).padStart(4, "0") + "-" + String(m + 1).padStart(2, "0");
  }

  function isoZ(date) { return date.toISOString().replace(".000Z", "Z"); }

  function tz() { return (state.area && state.area.timezone) || "UTC"; }

  function minuteLabel(iso) {
    if (!iso) return "";
    return tzFormat(tz(), { dateStyle: "medium", timeStyle: "short" }).format(new Date(iso)) + " " + tz();
  }

  function hourLabel(iso) {
    var h = parseInt(tzFormat(tz(), { hour: "2-digit", hourCycle: "h23" }).format(new Date(iso)), 10);
    var p = function (x) { return String(x % 24).padStart(2, "0") + ":00"; };
    return p(h) + "–" + p(h + 1);
  }

  // viridis, 9 stops (matplotlib's), linear in between
  var VIRIDIS = ["#440154", "#472d7b", "#3b528b", "#2c728e", "#21918c", "#28ae80", "#5ec962", "#addc30", "#fde725"];
  function hexRgb(h) { return [parseInt(h.slice(1, 3), 16), parseInt(h.slice(3, 5), 16), parseInt(h.slice(5, 7), 16)]; }
  function viridis(t) {
    t = Math.max(0, Math.min(1, isFinite(t) ? t : 0)) * (VIRIDIS.length - 1);
    var i = Math.min(Math.floor(t), VIRIDIS.length - 2), f = t - i;
    var a = hexRgb(VIRIDIS[i]), b = hexRgb(VIRIDIS[i + 1]);
    return "rgb(" + [0, 1, 2].map(function (k) { return Math.round(a[k] + (b[k] - a[k]) * f); }).join(",") + ")";
  }
  var RAMP_CSS = "linear-gradient(to right," + VIRIDIS.join(",") + ")";
  var ZERO_COLOUR = "#8a8f98";

  function scaleColour(v) {
    var s = state.scale;
    if (!s || v === null || v === undefined || !isFinite(v)) return ZERO_COLOUR;
    return viridis((v - s.lo) / (s.hi - s.lo));
  }

  function niceStep(span, target) {
    var raw = span / Math.max(target, 1), p = Math.pow(10, Math.floor(Math.log10(raw)));
    var steps = [1, 2, 2.5, 5, 10];
    for (var i = 0; i < steps.length; i++) if (steps[i] * p >= raw) return steps[i] * p;
    return 10 * p;
  }

  function geometryBounds(geom) {
    var b = [Infinity, Infinity, -Infinity, -Infinity];
    (function walk(c) {
      if (!c) return;
      if (typeof c[0] === "number") {
        b[0] = Math.min(b[0], c[0]); b[1] = Math.min(b[1], c[1]);
        b[2] = Math.max(b[2], c[0]); b[3] = Math.max(b[3], c[1]);
      } else c.forEach(walk);
    })(geom && (geom.coordinates || (geom.geometry && geom.geometry.coordinates)));
    return isFinite(b[0]) ? b : null;
  }

  function haversineM(lat1, lon1, lat2, lon2) {
    var r = Math.PI / 180, dlat = (lat2 - lat1) * r, dlon = (lon2 - lon1) * r;
    var a = Math.sin(dlat / 2) * Math.sin(dlat / 2) + Math.cos(lat1 * r) * Math.cos(lat2 * r) * Math.sin(dlon / 2) * Math.sin(dlon / 2);
    return 2 * 6371000 * Math.asin(Math.min(1, Math.sqrt(a)));
  }

  function latLabel(lat) { return Math.abs(lat).toFixed(2) + (lat < 0 ? " S" : " N"); }
  function lonLabel(lon) { return Math.abs(lon).toFixed(2) + (lon < 0 ? " W" : " E"); }

  // ------------------------------------------------------------------ the feed's honest state

  function ageOfNewest() {
    if (!state.arrivedAt) return null;
    return (Date.now() - state.arrivedAt) / 1000;
  }

  // live: the stream is open and a minute arrived within 2 x minute. Everything else is said in the banner.
  function feedState() {
    if (state.feed === "reconnecting" || state.feed === "closed") return "reconnecting";
    if (!state.lastMinute) return "no-source";
    var age = ageOfNewest();
    if (age === null || age > STALE_AFTER_S) return "stale";
    return state.feed === "open" ? "live" : "connecting";
  }

  function renderFeedState() {
    var s = feedState(), pill = $("feed"), banner = $("stale-banner"), name = state.area ? state.area.name : "";
    var words = { live: "feed: live", reconnecting: "feed: reconnecting", "no-source": "feed: no source",
      stale: "feed: not live", connecting: "feed: connecting" };
    pill.dataset.state = s;
    pill.textContent = words[s] || "feed: " + s;
    var age = state.live ? minuteAge(state.live.minute) : null;
    var msg = "";
    if (s === "reconnecting") {
      msg = "Not live: the connection to the server is lost and being retried. The values below are from " +
        (state.live ? ageText(age) + " ago." : "before the loss.");
    } else if (s === "no-source") {
      msg = "Not live: nothing has fed " + name + " yet (no minute stored). Values will appear when a source sends AIS data for this area.";
    } else if (s === "stale") {
      msg = "Not live: no new minute for " + ageText(ageOfNewest()) + " (expected one every " + MINUTE_S +
        " s). The newest minute shown closed " + ageText(age) + " ago.";
    }
    banner.hidden = !msg;
    banner.textContent = msg;
    banner.dataset.state = s;
    $("headline").classList.toggle("stale", s !== "live" && s !== "connecting");
  }

  function minuteAge(iso) {
    if (!iso) return null;
    return (Date.now() - (new Date(iso).getTime() + MINUTE_S * 1000)) / 1000;
  }

  function tick() {
    $("live-age").textContent = state.live ? ageText(minuteAge(state.live.minute)) : "–";
    renderFeedState();
  }

  // ------------------------------------------------------------------ headline

  function trendArrow(t) {
    if (t === null || t === undefined || !isFinite(t)) return "";
    return t > TREND_FLAT ? "↑" : t < -TREND_FLAT ? "↓" : "→";
  }

  function trendText(t) {
    return trendArrow(t) + " " + (t >= 0 ? "+" : "−") + fmt(Math.abs(t), 2);
  }

  function baselineDays() {
    var c = state.area && state.context[state.area.name];
    return c && isFinite(c.baseline_days) ? c.baseline_days : null;
  }

  // "Higher than 97 % of 14:00–15:00 minutes in the last 28 days" (the hour in the area's local time).
  function percentileSentence(ctx, minute) {
    var days = baselineDays();
    var span = days ? " in the last " + days + " day" + (days === 1 ? "" : "s") : " on earlier days";
    if (ctx.level === "unknown" || ctx.percentile === null) {
      return "Not enough history to compare yet: " + ctx.baseline_minutes + " stored " + hourLabel(minute) +
        " minute" + (ctx.baseline_minutes === 1 ? "" : "s") + span + ".";
    }
    return "Higher than " + Math.round(ctx.percentile) + " % of " + hourLabel(minute) + " minutes" + span + ".";
  }

  function showLive(item) {
    state.live = item;
    var v = $("live-ln");
    v.textContent = fmt(item.ln_deci, 3);
    v.setAttribute("data-minute", item.minute);
    v.title = "ln DECI = " + item.ln_deci + " (DECI " + item.deci + ")";
    v.classList.remove("flash"); void v.offsetWidth; v.classList.add("flash");
    $("live-deci").textContent = fmt(item.deci, 4);
    $("live-ships").textContent = String(item.n_ships);
    $("live-moving").textContent = String(item.n_moving);
    $("live-minute").textContent = minuteLabel(item.minute);
    showContext(item);
    tick();
  }

  function setLevel(node, level, word) {
    node.dataset.level = level;
    node.querySelector(".level-icon").textContent = LEVELS[level];
    node.querySelector(".level-word").textContent = word || level;
  }

  function showContext(item) {
    var lv = $("level"), pc = $("percentile"), tr = $("trend"), ex = $("explain");
    if (!item) {
      setLevel(lv, "unknown", "no data");
      pc.textContent = "No minute stored for this area yet.";
      pc.title = "";
      tr.textContent = ""; tr.title = "";
      ex.textContent = "";
      return;
    }
    var ctx = item.context;
    setLevel(lv, ctx.level);
    lv.title = "level of this minute against the same local hour of day on earlier days: " + ctx.level +
      (ctx.percentile !== null ? " (percentile " + ctx.percentile + ")" : "");
    pc.textContent = percentileSentence(ctx, item.minute);
    pc.title = "percentile " + ctx.percentile + " (mid-rank) among " + ctx.baseline_minutes + " baseline minutes";
    var t = ctx.trend_15m;
    if (t !== null && isFinite(t)) {
      tr.textContent = trendText(t) + " in 15 min";
      tr.title = "ln DECI minus the mean of the previous 15 stored minutes: " + t;
    } else {
      tr.textContent = "no trend yet";
      tr.title = "no stored minute in the 15 minutes before this one";
    }
    ex.textContent = item.explanation !== null && item.explanation !== undefined ? item.explanation :
      "Which ships make this minute is not known: the store keeps no per-ship rows for it.";
  }

  function clearLive() {
    state.live = null;
    ["live-deci", "live-ships", "live-moving", "live-minute", "live-age"].forEach(function (id) { $(id).textContent = "–"; });
    $("live-ln").textContent = "–";
    $("live-ln").setAttribute("data-minute", "");
    showContext(null);
  }

  // ------------------------------------------------------------------ overview of every area

  function loadOverview() {
    return Promise.all([getJSON("overview"), getJSON("alerts", { state: "open" })]).then(function (r) {
      state.overview = r[0].items;
      state.overviewAt = Date.now();
      state.openAlerts = r[1].items;
      drawOverview();
      drawBanner();
    }, report);
  }

  function drawOverview() {
    var nav = $("overview");
    clear(nav);
    var elapsed = (Date.now() - state.overviewAt) / 1000;
    (state.overview || []).forEach(function (it) {
      var ctx = it.context, level = ctx ? ctx.level : "unknown";
      var b = html("button", { type: "button", class: "ov-item", "data-area": it.area, "data-level": level,
        "data-minute": it.minute || "" });
      if (state.area && it.area === state.area.name) b.setAttribute("aria-current", "true");
      b.appendChild(html("span", { class: "ov-name" }, it.area));
      b.appendChild(html("span", { class: "ov-level" }, LEVELS[level] + " " + (ctx ? level : "no data")));
      var trend = ctx ? ctx.trend_15m : null;
      b.appendChild(html("span", { class: "ov-value" }, it.ln_deci !== null ? fmt(it.ln_deci, 2) +
        (trend !== null ? " " + trendText(trend) : "") : "no value"));
      var meta = [];
      if (it.minute) {
        var age = it.age_s + elapsed;
        meta.push(it.n_ships + " ship" + (it.n_ships === 1 ? "" : "s"));
        meta.push(ageText(age) + " old" + (age > STALE_AFTER_S ? " (not live)" : ""));
        if (age > STALE_AFTER_S) b.setAttribute("data-stale", "true");
      } else {
        meta.push("nothing stored");
      }
      if (it.open_alerts) meta.push(it.open_alerts + " open alert" + (it.open_alerts > 1 ? "s" : ""));
      b.appendChild(html("span", { class: "ov-meta" }, meta.join(", ")));
      if (it.open_alerts) b.setAttribute("data-alerts", it.open_alerts);
      b.title = it.area + ": level " + level + (ctx && ctx.percentile !== null ? " (percentile " + ctx.percentile + ")" : "") +
        (it.ln_deci !== null ? ", ln DECI " + it.ln_deci : "") + (trend !== null ? ", change over 15 min " + trend : "");
      b.addEventListener("click", function () { selectArea(it.area); });
      nav.appendChild(b);
    });
  }

  // ------------------------------------------------------------------ alerts

  var ACK_KEY = "deci.acknowledged";

  function acked() {
    try { return JSON.parse(localStorage.getItem(ACK_KEY) || "{}"); } catch (e) { return {}; }
  }

  function acknowledge(id) {
    var a = acked();
    a[id] = Date.now();
    try { localStorage.setItem(ACK_KEY, JSON.stringify(a)); } catch (e) { /* private mode: hidden until reload */ }
    state.ackedNow = Object.assign(state.ackedNow || {}, a);
    drawBanner();
    drawAlerts();
  }

  function isAcked(id) { return !!(acked()[id] || (state.ackedNow && state.ackedNow[id])); }

  // The history of the open area (newest first), one page of /alerts.
  function loadAlerts(gen) {
    return getJSON("alerts", { area: state.area.name }).then(function (body) {
      if (gen !== state.generation) return;
      state.alerts = body.items;
      drawAlerts();
    }, report);
  }

  // An SSE `alert` event: the alert as of the change; shown at once, then the lists are read again.
  function onAlertEvent(alert, gen) {
    if (gen !== state.generation || !alert || !alert.id) return;
    function upsert(list, keep) {
      var out = list.filter(function (a) { return a.id !== alert.id; });
      if (keep) out.unshift(alert);
      return out;
    }
    state.openAlerts = upsert(state.openAlerts, alert.state === "open");
    state.alerts = upsert(state.alerts, true).sort(function (a, b) { return a.opened_minute < b.opened_minute ? 1 : -1; });
    drawBanner();
    drawAlerts();
    loadAlerts(gen);
    loadOverview();
  }

  function alertText(a) {
    return (a.rule || "alert") + ": since " + minuteLabel(a.opened_minute) +
      (a.peak_ln_deci !== null && a.peak_ln_deci !== undefined ? ", peak ln DECI " + fmt(a.peak_ln_deci, 2) : "") +
      (a.peak_percentile !== null && a.peak_percentile !== undefined ? " (higher than " + Math.round(a.peak_percentile) +
        " % of its baseline)" : "");
  }

  function drawAlerts() {
    var list = $("alert-list");
    clear(list);
    var open = state.alerts.filter(function (a) { return a.state === "open"; });
    $("alerts-sub").textContent = (open.length ? open.length + " open" : "none open") + ", newest first";
    if (!state.alerts.length) list.appendChild(html("li", { class: "closed" }, "No alert for this area yet."));
    state.alerts.forEach(function (a) {
      var li = html("li", { class: a.state === "open" ? "open" : "closed", "data-alert": a.id });
      li.appendChild(html("strong", null, a.state === "open" ? "open" : "closed"));
      li.appendChild(document.createTextNode(" " + alertText(a) + (a.closed_minute ? ", closed " + minuteLabel(a.closed_minute) : "") +
        (a.state === "open" && isAcked(a.id) ? " (acknowledged here)" : "")));
      list.appendChild(li);
    });
  }

  // Open alerts of every area not acknowledged in this browser.
  function drawBanner() {
    var banner = $("alert-banner");
    clear(banner);
    var shown = state.openAlerts.filter(function (a) { return a.state === "open" && !isAcked(a.id); });
    banner.hidden = !shown.length;
    shown.forEach(function (a) {
      var row = html("div", { class: "alert-row", "data-alert": a.id });
      row.appendChild(html("span", { class: "alert-icon", "aria-hidden": "true" }, "⚠"));
      row.appendChild(html("span", null, "Alert on " + a.area + ": " + alertText(a)));
      var btn = html("button", { type: "button", "data-ack": a.id, title: "hide this alert in this browser (others still see it)" },
        "acknowledge");
      btn.addEventListener("click", function () { acknowledge(a.id); });
      row.appendChild(btn);
      if (state.area && a.area !== state.area.name) {
        var go = html("button", { type: "button", "data-open-area": a.area }, "open " + a.area);
        go.addEventListener("click", function () { selectArea(a.area); });
        row.appendChild(go);
      }
      banner.appendChild(row);
    });
  }

  // ------------------------------------------------------------------ the map (Leaflet)

  var map = null, layers = {}, markers = {};

  function initMap() {
    map = L.map("map", { zoomSnap: 0.25, zoomDelta: 0.5, attributionControl: true, tap: true });
    map.attributionControl.setPrefix(false);
    var pane = map.createPane("coastline");
    pane.setAttribute("data-testid", "coastline");
    pane.style.zIndex = 350;
    map.createPane("rings").style.zIndex = 380;
    layers.coast = L.layerGroup().addTo(map);
    layers.outline = L.layerGroup().addTo(map);
    layers.rings = L.layerGroup().addTo(map);
    layers.ships = L.layerGroup().addTo(map);
    ScaleControl().addTo(map);
    if (state.config.tile_url) {
      L.tileLayer(state.config.tile_url, { maxZoom: 18, attribution: "map tiles: " + new URL(state.config.tile_url, location.href).host })
        .addTo(map);
    }
    map.on("click", function () { selectShip(null); });
    $("all-radii").addEventListener("change", drawShips);
  }

  // A scale bar in km and in nautical miles.
  function ScaleControl() {
    var C = L.Control.extend({
      options: { position: "bottomleft" },
      onAdd: function (m) {
        var div = L.DomUtil.create("div", "scale-nm");
        div.setAttribute("data-testid", "scale");
        function update() {
          var y = m.getSize().y / 2, maxPx = Math.min(120, m.getSize().x / 3);
          var a = m.containerPointToLatLng([0, y]), b = m.containerPointToLatLng([maxPx, y]);
          var mPerPx = m.distance(a, b) / maxPx;
          var kmLen = niceStep(mPerPx * maxPx / 1000, 1); if (kmLen * 1000 / mPerPx > maxPx) kmLen = niceStep(kmLen / 2, 1);
          var nmLen = niceStep(mPerPx * maxPx / M_PER_NM, 1); if (nmLen * M_PER_NM / mPerPx > maxPx) nmLen = niceStep(nmLen / 2, 1);
          div.innerHTML = "";
          [[kmLen * 1000, (kmLen >= 1 ? kmLen + " km" : kmLen * 1000 + " m")], [nmLen * M_PER_NM, nmLen + " NM"]].forEach(function (p) {
            var row = L.DomUtil.create("div", "", div);
            row.textContent = p[1];
            var bar = L.DomUtil.create("div", "bar-line", div);
            bar.style.width = Math.round(p[0] / mPerPx) + "px";
          });
          div.title = "scale at the map's centre latitude";
        }
        m.on("load zoomend moveend resize", function () { if (m._loaded) update(); });
        return div;
      }
    });
    return new C();
  }

  function showCoastline(area) {
    layers.coast.clearLayers();
    if (!state.coastlines[area.name]) return;
    var gen = state.generation;
    fetch(apiUrl("/coastlines/" + encodeURIComponent(area.name) + ".geojson")).then(function (r) { return r.json(); }).then(function (gj) {
      if (gen !== state.generation) return;
      L.geoJSON(gj, { pane: "coastline", interactive: false,
        style: { className: "coast", weight: 1, fillOpacity: 1, color: "#6d8a74", fillColor: "#34463a" } }).addTo(layers.coast);
    }, function () { status("no coastline for " + area.name); });
  }

  function showArea(area) {
    layers.outline.clearLayers();
    if (area.geometry) {
      L.geoJSON(area.geometry, { interactive: false, style: { color: "#8fa8c0", weight: 1.2, dashArray: "5 4", fill: false } })
        .addTo(layers.outline);
    }
    var b = geometryBounds(area.geometry) || [-1, -1, 1, 1];
    map.invalidateSize();
    map.fitBounds([[b[1], b[0]], [b[3], b[2]]], { padding: [8, 8] });
    showCoastline(area);
  }

  // The snapshot's ship features as flat rows (properties with lon, lat).
  function shipRows(snapshot) {
    if (!snapshot) return [];
    return snapshot.ships.features.map(function (f) {
      return Object.assign({ lon: f.geometry.coordinates[0], lat: f.geometry.coordinates[1] }, f.properties);
    });
  }

  function radiusDeg(r) { return r.radius_deg; }

  function lnOfShip(r) { return r.deci > 0 ? Math.log(r.deci) : null; }

  function shipIcon(r, isTop, isSelected) {
    var course = isFinite(r.heading_deg) && r.heading_deg !== null && r.heading_deg < 360 ? r.heading_deg :
      isFinite(r.cog_deg) && r.cog_deg !== null && r.cog_deg < 360 ? r.cog_deg : null;
    var fill = scaleColour(lnOfShip(r));
    var shape = course === null || !(r.sog_knots > 0.5)
      ? "<circle class='hull' cx='11' cy='11' r='5.5' fill='" + fill + "' stroke='#0b1118' stroke-width='1.2'/>"
      : "<path class='hull' d='M11 2 L17 19 L11 15.5 L5 19 Z' fill='" + fill + "' stroke='#0b1118' stroke-width='1.2' transform='rotate(" + course.toFixed(0) + " 11 11)'/>";
    return L.divIcon({
      className: "ship-icon" + (isTop ? " top" : "") + (isSelected ? " selected" : ""),
      html: "<svg viewBox='0 0 22 22' aria-hidden='true'>" + shape + "</svg>",
      iconSize: [22, 22], iconAnchor: [11, 11]
    });
  }

  function ringOf(r, local) {
    var rad = radiusDeg(r);
    if (!(rad > 0) || !isFinite(rad)) return null;
    if (local) return L.circle([r.lat, r.lon], { radius: rad * M_PER_DEG, pane: "rings", interactive: false, weight: 1.2, fill: false, color: scaleColour(lnOfShip(r)) });
    var pts = [];   // degrees mode: the engine's circle in (lon, lat) degrees
    for (var i = 0; i < 72; i++) { var t = i / 72 * 2 * Math.PI; pts.push([r.lat + rad * Math.sin(t), r.lon + rad * Math.cos(t)]); }
    return L.polygon(pts, { pane: "rings", interactive: false, weight: 1.2, fill: false, color: scaleColour(lnOfShip(r)) });
  }

  function drawShips() {
    var snap = state.snapshot, rows = shipRows(snap);
    layers.ships.clearLayers(); layers.rings.clearLayers(); markers = {};
    var top = snap ? snap.top : [], topSet = {};
    top.forEach(function (t) { topSet[t.mmsi] = true; });
    var local = (snap && snap.coord_mode || state.area && state.area.coord_mode) === "local";
    var all = $("all-radii").checked;
    rows.forEach(function (r) {
      if (!isFinite(r.lat) || !isFinite(r.lon)) return;
      var isSel = String(r.mmsi) === String(state.selected);
      var m = L.marker([r.lat, r.lon], { icon: shipIcon(r, topSet[r.mmsi], isSel), keyboard: true,
        title: "MMSI " + r.mmsi, riseOnHover: true, zIndexOffset: topSet[r.mmsi] ? 500 : 0 });
      m.on("click", function (ev) { L.DomEvent.stopPropagation(ev); selectShip(r.mmsi); });
      m.on("add", function () { var e = m.getElement(); if (e) { e.setAttribute("data-mmsi", r.mmsi); e.setAttribute("role", "button"); } });
      m.addTo(layers.ships);
      markers[r.mmsi] = m;
      if (all || isSel) { var ring = ringOf(r, local); if (ring) ring.addTo(layers.rings); }
    });
    $("map-count").textContent = rows.length + " ship" + (rows.length === 1 ? "" : "s") + (snap ? ", minute " + minuteLabel(snap.minute) : "");
    drawMapLegend(rows.length, top.length);
    var still = rows.find(function (r) { return String(r.mmsi) === String(state.selected); });
    if (state.selected !== null && !still) selectShip(null); else if (still) drawPanel(still);
  }

  function drawMapLegend(n, nTop) {
    var legend = $("map-legend");
    legend.innerHTML = "";
    legend.hidden = !n;
    var s = state.scale;
    var item = html("span", { title: s ? s.note : "", "data-testid": "colour-scale" });
    if (s) { item.dataset.lo = s.lo; item.dataset.hi = s.hi; item.dataset.end = s.end; item.dataset.days = s.days; }
    item.innerHTML = "ship colour: the ship's own risk (ln of its deci) <span class='ramp' style='background:" + RAMP_CSS + "'></span> " +
      (s ? fmt(s.lo, 2) + " … " + fmt(s.hi, 2) + ", fixed: the " + SCALE_LO_PCT + "th–" + SCALE_HI_PCT + "th percentile of this area's " +
        "minutes in the last " + s.days + " days" : "scale not known yet");
    legend.appendChild(item);
    var zero = html("span", { title: "deci = 0: the ship is not moving, has no known length, or has no neighbour" });
    zero.innerHTML = "<span class='dot' style='display:inline-block;width:0.7rem;height:0.7rem;border-radius:50%;vertical-align:middle;background:" + ZERO_COLOUR + "'></span> no contribution";
    legend.appendChild(zero);
    if (nTop) legend.appendChild(html("span", null, "white outline: the " + nTop + " largest contributors"));
    legend.appendChild(html("span", null, "arrow: heading or course; dot: stopped or unknown"));
  }

  function selectShip(mmsi) {
    state.selected = mmsi;
    drawShips();
    if (mmsi === null) { $("ship-panel").hidden = true; $("ship-panel").removeAttribute("data-mmsi"); }
  }

  function drawPanel(r) {
    var p = $("ship-panel"), rad = radiusDeg(r), local = (state.snapshot && state.snapshot.coord_mode) === "local";
    var rank = state.snapshot.top.findIndex(function (t) { return String(t.mmsi) === String(r.mmsi); });
    clear(p);
    p.hidden = false;
    p.setAttribute("data-mmsi", r.mmsi);
    var h = html("h3", null);
    h.appendChild(html("span", null, (r.name ? r.name + " · " : "") + "MMSI " + r.mmsi));
    var close = html("button", { type: "button", "aria-label": "close" }, "×");
    close.addEventListener("click", function (ev) { ev.stopPropagation(); selectShip(null); });
    h.appendChild(close);
    p.appendChild(h);
    var dl = html("dl");
    var radM = rad > 0 && isFinite(rad) ? rad * M_PER_DEG : (rad === 0 ? 0 : null);
    [
      ["MMSI", String(r.mmsi), "mmsi"],
      ["name", r.name || "not known", "name"],
      ["speed", fmt(r.sog_knots, 1) + " kn", "sog_knots", "speed over ground " + r.sog_knots + " knots"],
      ["length", r.length_m ? fmt(r.length_m, 0) + " m" : "not known", "length_m"],
      ["report interval", fmt(r.interval_s, 1) + " s", "interval_s", "mean time between its AIS reports: " + r.interval_s + " s"],
      ["search radius", radM === null ? "–" : kmNm(radM), "radius", "radius " + rad + "° " + (local ? "(on the ground)" : "of latitude (the engine works in lon/lat degrees)") + " = " + radM + " m"],
      ["ships counted (k)", r.k !== undefined && r.k !== null ? String(r.k) : "–", "k", "points inside the search radius, the ship itself included"],
      ["share of the minute", pct(r.share) + (rank >= 0 ? " (no. " + (rank + 1) + " of the minute)" : ""), "share",
        "this ship's deci / the sum over the minute's ships = " + r.share],
      ["nearest ship", r.nearest_m !== null ? kmNm(r.nearest_m) : "none (alone)", "nearest_m",
        "great-circle distance to the nearest other ship: " + r.nearest_m + " m"],
      ["neighbours (" + r.neighbours.length + ")", r.neighbours.length ? r.neighbours.join(", ") : "none", "neighbours",
        "MMSIs of the ships inside its search radius (k counts them and the ship itself)"],
      ["ship's deci", fmt(r.deci, 4), "deci", "deci of the ship: " + r.deci]
    ].forEach(function (row) {
      var dt = html("dt", null, row[0]), dd = html("dd", { "data-field": row[2] }, row[1]);
      if (row[3]) dd.title = row[3];
      dl.appendChild(dt); dl.appendChild(dd);
    });
    p.appendChild(dl);
  }

  function drawMap(snapshot) {
    state.snapshot = snapshot;
    var mapEl = $("map");
    if (snapshot) mapEl.setAttribute("data-minute", snapshot.minute); else mapEl.removeAttribute("data-minute");
    $("map-minute").textContent = snapshot ? minuteLabel(snapshot.minute) : "";
    $("map-empty").hidden = !!(snapshot && shipRows(snapshot).length) || !!snapshot;
    drawShips();
  }

  // ------------------------------------------------------------------ last 24 h series

  function drawSeries() {
    var svg = $("series"), items = state.series;
    clear(svg);
    var legend = $("series-legend");
    legend.innerHTML = "<span><span class='swatch ln'></span>risk index (ln DECI, left axis)</span>" +
      "<span><span class='swatch ships'></span>ships in the area (right axis)</span>";
    if (!items.length) { showEmpty("series", true, "No data yet."); legend.hidden = true; return; }
    legend.hidden = false;
    showEmpty("series", false);
    var W = 720, H = 300;
    svg.setAttribute("viewBox", "0 0 " + W + " " + H);
    var fu = fontUnits(svg, W, 12);
    var m = { l: fu * 4.2, r: fu * 3.8, t: fu * 1, b: fu * 3.4 };
    var HOUR = 3600000;
    var tLast = new Date(items[items.length - 1].minute).getTime() + 60000;
    var tFirst = new Date(items[0].minute).getTime();
    var tEnd = Math.ceil(tLast / HOUR) * HOUR;
    var tStart = Math.max(Math.floor(tFirst / HOUR) * HOUR, tEnd - SERIES_HOURS * HOUR);
    if (tEnd - tStart < HOUR) tStart = tEnd - HOUR;
    var lns = items.map(function (d) { return d.ln_deci; });
    var lo = Math.min(0, Math.min.apply(null, lns)), hi = Math.max.apply(null, lns);
    if (hi - lo < 1e-9) hi = lo + 1;
    var pad = (hi - lo) * 0.08; lo -= pad; hi += pad;
    var maxShips = Math.max(1, Math.max.apply(null, items.map(function (d) { return d.n_ships; })));
    function X(t) { return m.l + (t - tStart) / (tEnd - tStart) * (W - m.l - m.r); }
    function Y(v) { return H - m.b - (v - lo) / (hi - lo) * (H - m.t - m.b); }
    function YS(v) { return H - m.b - v / (maxShips * 1.1) * (H - m.t - m.b); }

    var axis = el("g", { class: "axis" }, svg);
    var step = niceStep(hi - lo, 5);
    for (var v = Math.ceil(lo / step) * step; v <= hi; v += step) {
      el("line", { class: "gridline", x1: m.l, x2: W - m.r, y1: Y(v), y2: Y(v) }, axis);
      text(axis, m.l - fu * 0.4, Y(v) + fu * 0.35, fmt(v, step < 0.1 ? 2 : 1), { "text-anchor": "end" });
    }
    var sStep = Math.max(1, niceStep(maxShips, 4));
    for (var s = 0; s <= maxShips * 1.1; s += sStep) text(axis, W - m.r + fu * 0.4, YS(s) + fu * 0.35, String(Math.round(s)));
    var hm = tzFormat(tz(), { hour: "2-digit", minute: "2-digit", hourCycle: "h23" });
    var spanH = (tEnd - tStart) / HOUR, maxTicks = Math.max(2, Math.floor((W - m.l - m.r) / (fu * 4)));
    var hStep = [1, 2, 3, 4, 6, 12, 24].find(function (k) { return spanH / k <= maxTicks; }) || 24;
    for (var t = tStart; t <= tEnd; t += HOUR) {
      var localHour = parseInt(tzFormat(tz(), { hour: "2-digit", hourCycle: "h23" }).format(new Date(t)), 10);
      if (localHour % hStep !== 0) continue;
      el("line", { x1: X(t), x2: X(t), y1: H - m.b, y2: H - m.b + fu * 0.3 }, axis);
      text(axis, X(t), H - m.b + fu * 1.3, hm.format(new Date(t)), { "text-anchor": "middle" });
    }
    el("line", { x1: m.l, x2: W - m.r, y1: H - m.b, y2: H - m.b }, axis);
    text(axis, (m.l + W - m.r) / 2, H - fu * 0.4, "local time (" + tz() + ")", { "text-anchor": "middle" });
    var midY = (m.t + H - m.b) / 2;
    text(axis, fu * 0.9, midY, "ln DECI", { "text-anchor": "middle", transform: "rotate(-90 " + fu * 0.9 + " " + midY + ")" });
    text(axis, W - fu * 1.1, midY, "ships", { "text-anchor": "middle", transform: "rotate(90 " + (W - fu * 1.1) + " " + midY + ")" });

    function path(valueOf, yOf) {
      var d = "", prev = null;
      items.forEach(function (it) {
        var tt = new Date(it.minute).getTime();
        if (tt < tStart) return;
        var xy = X(tt).toFixed(1) + "," + yOf(valueOf(it)).toFixed(1);
        d += prev === null || tt - prev > 180000 ? "M" + xy + "h0.01" : "L" + xy;
        prev = tt;
      });
      return d;
    }
    el("path", { class: "line-ships", d: path(function (d) { return d.n_ships; }, YS) }, svg);
    el("path", { class: "line-ln", d: path(function (d) { return d.ln_deci; }, Y) }, svg);
    var last = items[items.length - 1];
    titled(el("circle", { cx: X(new Date(last.minute).getTime()), cy: Y(last.ln_deci), r: fu * 0.3, fill: "var(--accent)" }, svg),
      minuteLabel(last.minute) + ": ln DECI " + last.ln_deci + ", " + last.n_ships + " ships");
  }

  function trimSeries() {
    if (!state.lastMinute) return;
    var cut = new Date(state.lastMinute).getTime() + 60000 - SERIES_HOURS * 3600000;
    state.series = state.series.filter(function (d) { return new Date(d.minute).getTime() >= cut; });
  }

  function loadSeries(gen) {
    var end = new Date(new Date(state.lastMinute).getTime() + 60000);
    var start = new Date(end.getTime() - SERIES_HOURS * 3600000);
    var items = [];
    function page(cursor, n) {
      var params = { start: isoZ(start), end: isoZ(end), limit: 1440 };
      if (cursor) params.cursor = cursor;
      return getJSON("areas/" + encodeURIComponent(state.area.name) + "/minutes", params).then(function (body) {
        items = items.concat(body.items);
        if (body.next_cursor && n < 10) return page(body.next_cursor, n + 1);
        return items;
      });
    }
    return page(null, 0).then(function (all) {
      if (gen !== state.generation) return;
      var seen = {};
      state.series = all.concat(state.series).filter(function (d) {
        if (seen[d.minute]) return false; seen[d.minute] = true; return true;
      }).sort(function (a, b) { return a.minute < b.minute ? -1 : 1; });
      trimSeries();
      drawSeries();
    });
  }

  // ------------------------------------------------------------------ hour of day by month (heat map)

  function monthShort(mo) {
    var names = ["Jan", "Feb", "Mar", "Apr", "May", "Jun", "Jul", "Aug", "Sep", "Oct", "Nov", "Dec"];
    return names[parseInt(mo.slice(5, 7), 10) - 1] + " " + mo.slice(0, 4);
  }

  function drawHeat(body) {
    var svg = $("heat");
    state.hourly = body;
    clear(svg);
    var items = (body && body.items) || [];
    $("heat-tz").textContent = "average risk index, hours in " + ((body && body.timezone) || tz());
    if (!items.length || !state.scale) { showEmpty("heat", true, "No data yet."); return; }
    showEmpty("heat", false);
    var months = Array.from(new Set(items.map(function (d) { return d.month; }))).sort();
    var W = 720;
    svg.setAttribute("viewBox", "0 0 " + W + " 100");
    var fu = fontUnits(svg, W, 11);
    var m = { l: fu * 5.2, r: fu * 0.6, t: fu * 0.6, b: fu * 5.2 }, cw = (W - m.l - m.r) / 24;
    var ch = Math.max(fu * 1.4, Math.min(fu * 2.6, 240 / months.length)), H = m.t + ch * months.length + m.b;
    svg.setAttribute("viewBox", "0 0 " + W + " " + H);
    svg.style.aspectRatio = W + " / " + H;
    var g = el("g", { class: "cells" }, svg);
    items.forEach(function (d) {
      var row = months.indexOf(d.month);
      var rect = el("rect", {
        x: m.l + d.hour * cw + 0.5, y: m.t + row * ch + 0.5, width: cw - 1, height: ch - 1,
        fill: scaleColour(d.mean), class: "cell"
      }, g);
      titled(rect, d.month + " " + String(d.hour).padStart(2, "0") + ":00–" + String((d.hour + 1) % 24).padStart(2, "0") +
        ":00: average ln DECI " + fmt(d.mean, 3) + " over " + d.minutes + " minutes");
    });
    var axis = el("g", { class: "axis" }, svg);
    months.forEach(function (mo, i) { text(axis, m.l - fu * 0.4, m.t + i * ch + ch / 2 + fu * 0.35, monthShort(mo), { "text-anchor": "end" }); });
    var hStep = cw < fu * 1.6 ? 3 : 2;
    for (var h = 0; h < 24; h += hStep) text(axis, m.l + h * cw + cw / 2, m.t + months.length * ch + fu * 1.2, String(h).padStart(2, "0"), { "text-anchor": "middle" });
    var yb = m.t + months.length * ch + fu * 1.5;
    text(axis, m.l, yb + fu * 1.5, "hour of day", {});
    var gid = "heat-ramp";
    var defs = el("defs", null, svg), lg = el("linearGradient", { id: gid }, defs);
    VIRIDIS.forEach(function (c, i) { el("stop", { offset: (i / (VIRIDIS.length - 1) * 100) + "%", "stop-color": c }, lg); });
    var rw = Math.min(150, W * 0.25), rx = W - m.r - rw - fu * 2.2;
    el("rect", { x: rx, y: yb + fu * 0.6, width: rw, height: fu * 0.8, fill: "url(#" + gid + ")" }, axis);
    text(axis, rx - fu * 0.4, yb + fu * 1.35, fmt(state.scale.lo, 2), { "text-anchor": "end" });
    text(axis, rx + rw + fu * 0.4, yb + fu * 1.35, fmt(state.scale.hi, 2), {});
    titled(text(axis, W - m.r, yb + fu * 3, "ln DECI; fixed: " + SCALE_LO_PCT + "th–" + SCALE_HI_PCT + "th pct., last " +
      state.scale.days + " days", { "text-anchor": "end", class: "scale-note" }), state.scale.note);
  }

  // The percentile p (0..100) of sorted values, linear between closest ranks (numpy's default).
  function quantile(sorted, p) {
    var h = (sorted.length - 1) * p / 100, i = Math.floor(h);
    return i + 1 < sorted.length ? sorted[i] + (h - i) * (sorted[i + 1] - sorted[i]) : sorted[i];
  }

  // A colour scale that stays the same while the page is open: the 5th to 99th percentile of the area's
  // stored minutes' ln DECI over the last SCALE_DAYS days (days: context.baseline_days when /config says
  // it), read once per area; values outside are drawn at the ends.
  function loadScale(gen) {
    var days = baselineDays() || SCALE_DAYS;
    var end = new Date(new Date(state.lastMinute).getTime() + 60000), start = new Date(end.getTime() - days * 86400000);
    var url = apiUrl("areas/" + encodeURIComponent(state.area.name) + "/minutes", { start: isoZ(start), end: isoZ(end), format: "csv" });
    return fetch(url).then(function (resp) {
      if (!resp.ok) throw new Error("colour scale: HTTP " + resp.status);
      return resp.text();
    }).then(function (csv) {
      if (gen !== state.generation) return;
      var lines = csv.split("\n"), col = lines[0].split(",").indexOf("ln_deci"), vals = [];
      for (var i = 1; i < lines.length; i++) {
        if (!lines[i]) continue;
        var v = parseFloat(lines[i].split(",")[col]);
        if (isFinite(v)) vals.push(v);
      }
      vals.sort(function (x, y) { return x - y; });
      if (!vals.length) throw new Error("colour scale: no stored minute of " + state.area.name + " in the last " + days + " days");
      var lo = quantile(vals, SCALE_LO_PCT), hi = quantile(vals, SCALE_HI_PCT);
      if (!(hi - lo > 1e-6)) { lo -= 0.5; hi += 0.5; }
      state.scale = { lo: lo, hi: hi, minutes: vals.length, days: days, end: isoZ(end),
        note: "fixed for " + state.area.name + ": the " + SCALE_LO_PCT + "th to " + SCALE_HI_PCT + "th percentile of the ln DECI of its " +
          vals.length + " stored minutes in the last " + days + " days (" + fmt(lo, 2) + " … " + fmt(hi, 2) +
          "); values outside are drawn at the ends; brighter = higher" };
    });
  }

  // ------------------------------------------------------------------ monthly table

  function drawMonthly(logBody, linBody, reportsBody) {
    var tbody = $("monthly").querySelector("tbody");
    tbody.innerHTML = "";
    var items = ((logBody && logBody.items) || []).slice().reverse().slice(0, 24);
    var linear = {};
    ((linBody && linBody.items) || []).forEach(function (d) { linear[d.month] = d.mean; });
    var reports = {};
    ((reportsBody && reportsBody.items) || []).forEach(function (f) { if (f.html) reports[f.period] = f.html; });
    if (!items.length) { showEmpty("monthly", true, "No data yet."); return; }
    showEmpty("monthly", false);
    items.forEach(function (d) {
      var tr = document.createElement("tr");
      [d.month, fmt(d.max, 2), fmt(d.min, 2), fmt(d.mean, 2), fmt(linear[d.month], 2), String(d.minutes) + " min"].forEach(function (c, i) {
        var td = document.createElement("td");
        var exact = [d.month, d.max, d.min, d.mean, linear[d.month], d.minutes][i];
        if (i > 0) td.title = String(exact);
        if (i === 0 && reports[d.month]) {
          var a = html("a", { href: apiUrl(reports[d.month]), title: "monthly report of " + c, target: "_blank", rel: "noopener" }, c);
          td.appendChild(a);
        } else {
          td.textContent = c;
        }
        tr.appendChild(td);
      });
      tbody.appendChild(tr);
    });
  }

  function loadAggregates(gen) {
    var a = state.area, name = encodeURIComponent(a.name);
    var endMonth = localMonth(new Date(state.lastMinute), a.timezone || "UTC");
    var startMonth = addMonths(endMonth, -(HEAT_MONTHS - 1));
    state.aggAt = Date.now();
    return Promise.all([
      getJSON("areas/" + name + "/hourly", { start: startMonth, end: endMonth }),
      getJSON("areas/" + name + "/monthly", {}),
      getJSON("areas/" + name + "/monthly", { scale: "linear" }),
      getJSON("areas/" + name + "/reports", {}),
      state.scale ? null : loadScale(gen)
    ]).then(function (r) {
      if (gen !== state.generation) return;
      drawHeat(r[0]);
      drawMonthly(r[1], r[2], r[3]);
      drawShips();
    });
  }

  // ------------------------------------------------------------------ the newest minute (header and map together)

  // /live (level, percentile, trend, explanation) and the snapshot of the same minute, drawn in one go so
  // that header and map always name one minute. `want`: the minute an SSE event announced; a /live that
  // is still older (a worker may push before the store shows it) is asked again, a few times.
  function refreshLive(gen, want, tries) {
    var name = encodeURIComponent(state.area.name);
    return getJSON("areas/" + name + "/live").then(function (live) {
      if (gen !== state.generation) return null;
      if (want && live.minute < want && (tries || 0) < 3) {
        return new Promise(function (ok) { setTimeout(ok, 1000); }).then(function () { return refreshLive(gen, want, (tries || 0) + 1); });
      }
      if (state.live && live.minute <= state.live.minute) return null;
      return getJSON("areas/" + name + "/minutes/" + encodeURIComponent(live.minute)).then(function (snap) {
        if (gen !== state.generation || (state.live && live.minute <= state.live.minute)) return;
        drawMap(snap);
        showLive(live);
      });
    });
  }

  // ------------------------------------------------------------------ live feed

  function onMinute(item, gen) {
    if (gen !== state.generation || !item || !item.minute) return;
    if (state.lastMinute && item.minute <= state.lastMinute) return;   // replayed or duplicate
    var first = !state.lastMinute;
    state.lastMinute = item.minute;
    state.arrivedAt = Date.now();
    if (first) { loadAll(gen); return; }
    state.series.push({ minute: item.minute, deci: item.deci, ln_deci: item.ln_deci, n_ships: item.n_ships, n_moving: item.n_moving });
    trimSeries();
    drawSeries();
    var jobs = [refreshLive(gen, item.minute), loadOverview()];
    if (Date.now() - state.aggAt > AGG_REFRESH_MS) jobs.push(loadAggregates(gen));
    Promise.all(jobs).then(function () { if (gen === state.generation) status("updated " + minuteLabel(item.minute)); }, report);
  }

  function openStream(gen) {
    if (state.es) { state.es.close(); state.es = null; }
    if (typeof EventSource === "undefined") return;
    var es = new EventSource(apiUrl("areas/" + encodeURIComponent(state.area.name) + "/stream"));
    state.es = es;
    state.feed = "connecting";
    es.addEventListener("minute", function (ev) {
      var item;
      try { item = JSON.parse(ev.data); } catch (e) { report(new Error("a minute event that is not JSON")); return; }
      onMinute(item, gen);
    });
    es.addEventListener("alert", function (ev) {
      var alert;
      try { alert = JSON.parse(ev.data); } catch (e) { report(new Error("an alert event that is not JSON")); return; }
      onAlertEvent(alert, gen);
    });
    es.onopen = function () { if (gen === state.generation) { state.feed = "open"; renderFeedState(); } };
    es.onerror = function () {
      if (gen !== state.generation) return;
      state.feed = es.readyState === 2 ? "closed" : "reconnecting";
      renderFeedState();
    };
    renderFeedState();
  }

  // ------------------------------------------------------------------ loading an area

  function report(err) {
    status("could not load: " + (err && err.message ? err.message : String(err)));
  }

  function showNoData() {
    clearLive();
    state.series = [];
    state.scale = null;
    drawMap(null);
    showEmpty("series", true, "No data yet.");
    $("series-legend").hidden = true;
    showEmpty("heat", true, "No data yet.");
    showEmpty("monthly", true, "No data yet.");
    $("heat-tz").textContent = "";
  }

  function loadAll(gen) {
    return Promise.all([loadAggregates(gen), loadSeries(gen)]).then(function () {
      return refreshLive(gen, state.lastMinute);
    }).then(function () {
      if (gen === state.generation) status("loaded " + state.area.name);
    }).catch(report);
  }

  // The newest stored minute of an area as far as the page knows (/overview, else /areas at start).
  function knownLastMinute(area) {
    var it = (state.overview || []).find(function (o) { return o.area === area.name; });
    return it ? it.minute : area.last_minute;
  }

  function selectArea(name) {
    var area = state.areas.find(function (a) { return a.name === name; }) || state.areas[0];
    state.generation += 1;
    var gen = state.generation;
    state.area = area;
    state.lastMinute = null;
    state.arrivedAt = null;
    state.series = [];
    state.alerts = [];
    state.selected = null;
    $("ship-panel").hidden = true;
    if (history.replaceState) history.replaceState(null, "", location.search + "#area=" + encodeURIComponent(area.name));
    $("area").value = area.name;
    showNoData();
    showArea(area);
    drawOverview();
    drawBanner();
    loadAlerts(gen);
    var last = knownLastMinute(area);
    if (last) {
      state.lastMinute = last;
      state.arrivedAt = Math.min(Date.now(), new Date(last).getTime() + MINUTE_S * 1000);
      loadAll(gen);
    } else {
      status("no minutes stored yet for " + area.name);
    }
    openStream(gen);
    renderFeedState();
  }

  function init() {
    Promise.all([getJSON("areas"), getJSON("/coastlines/index.json"), getJSON("config")]).then(function (r) {
      state.areas = r[0];
      r[1].areas.forEach(function (a) { state.coastlines[a] = true; });
      state.config = r[2].dashboard;
      state.context = r[2].context || {};   // per-area context settings, when the server gives them
      initMap();
      var sel = $("area");
      state.areas.forEach(function (a) { sel.appendChild(html("option", { value: a.name }, a.name)); });
      if (!state.areas.length) { status("no areas configured"); showNoData(); return; }
      sel.addEventListener("change", function () { selectArea(sel.value); });
      var m = /area=([^&]+)/.exec(location.hash);
      selectArea(m ? decodeURIComponent(m[1]) : state.areas[0].name);
      loadOverview();
      setInterval(loadOverview, OVERVIEW_REFRESH_MS);
      setInterval(tick, 1000);
    }).catch(report);
    var resizeTimer = null;
    window.addEventListener("resize", function () {
      clearTimeout(resizeTimer);
      resizeTimer = setTimeout(function () {
        if (state.series.length) drawSeries();
        if (state.hourly) drawHeat(state.hourly);
        if (map) map.invalidateSize();
      }, 200);
    });
  }

  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", init);
  else init();
})();
