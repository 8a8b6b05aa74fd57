/* DECI dashboard: plain JavaScript and SVG over the public REST API (/api/v1) and its SSE feed.
 *
 * Panels: the live minute (SSE /areas/{area}/stream), the ships of the minute with their search
 * radii (/areas/{area}/minutes/{minute}, thesis Figure 21), the last 24 h (/minutes), the hour of
 * day by month (/hourly, Figure 20) and the monthly table (/monthly, Table 10).
 * No external assets; map tiles only when the service is configured with a tile URL.
 * Errors are shown in the page's status line, never thrown to the console.
 */
(function () {
  "use strict";

  var SVG_NS = "http://www.w3.org/2000/svg";
  var LN_LABEL = "ln DECI (natural log; DECI = 0 shown as 0)";
  var SERIES_HOURS = 24;
  var HEAT_MONTHS = 12;
  var AGG_REFRESH_MS = 10 * 60 * 1000;
  var M_PER_DEG = 6371000 * Math.PI / 180;   // METHOD.md §3: sphere of 6 371 km

  var state = {
    areas: [],
    area: null,        // the /areas item
    config: {},
    es: null,
    lastMinute: null,  // ISO string of the newest minute shown
    live: null,
    series: [],        // /minutes items within the last 24 h of lastMinute
    aggAt: 0,
    generation: 0      // bumped when the area changes, so late answers of the old one are ignored
  };

  // ------------------------------------------------------------------ helpers

  function $(id) { return document.getElementById(id); }

  // API keys: a browser's EventSource cannot send headers, so a token given to the page as
  // ?access_token=... is passed on to every request as the same query parameter.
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

  // Text in viewBox-scaled SVG: set the font size in user units so that it renders at `px` CSS pixels.
  function fitFont(svg, viewWidth, px) {
    var shown = svg.getBoundingClientRect().width || viewWidth;
    var root = parseFloat(getComputedStyle(document.documentElement).fontSize) || 16;
    px = px * root / 16;   // follow the page's type scale (larger on a wall display)
    svg.style.fontSize = (px * viewWidth / shown).toFixed(2) + "px";
  }

  function clear(node) { while (node.firstChild) node.removeChild(node.firstChild); }

  function fmt(v, digits) {
    if (v === null || v === undefined || !isFinite(v)) return "–";
    return Number(v).toFixed(digits === undefined ? 3 : digits);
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

  function niceStep(span, target) {
    var raw = span / Math.max(target, 1), p = Math.pow(10, Math.floor(Math.log10(raw)));
    var steps = [1, 2, 2.5, 5, 10];
    for (var i = 0; i < steps.length; i++) if (steps[i] * p >= raw) return steps[i] * p;
    return 10 * p;
  }

  // ------------------------------------------------------------------ projection (Web Mercator, in degrees)

  function mercY(lat) {
    var phi = Math.max(-85, Math.min(85, lat)) * Math.PI / 180;
    return Math.log(Math.tan(Math.PI / 4 + phi / 2)) * 180 / Math.PI;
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

  function geometryRings(geom) {
    var g = geom && (geom.geometry || geom);
    if (!g || !g.coordinates) return [];
    if (g.type === "Polygon") return g.coordinates;
    if (g.type === "MultiPolygon") return [].concat.apply([], g.coordinates);
    return [];
  }

  function invMercY(y) { return (2 * Math.atan(Math.exp(y * Math.PI / 180)) - Math.PI / 2) * 180 / Math.PI; }

  // Fit `bounds` (lon/lat) into a width x height box, centred; the visible extent fills the whole box.
  function makeProjection(bounds, width, height) {
    var padX = (bounds[2] - bounds[0]) * 0.04 || 0.01, padY = (bounds[3] - bounds[1]) * 0.04 || 0.01;
    var x0 = bounds[0] - padX, x1 = bounds[2] + padX;
    var y0 = mercY(bounds[1] - padY), y1 = mercY(bounds[3] + padY);
    var k = Math.min(width / (x1 - x0), height / (y1 - y0));
    var lonMin = (x0 + x1) / 2 - width / 2 / k, yTop = (y0 + y1) / 2 + height / 2 / k;
    return {
      width: width, height: height, k: k,
      x: function (lon) { return (lon - lonMin) * k; },
      y: function (lat) { return (yTop - mercY(lat)) * k; },
      X: function (mx) { return (mx - lonMin) * k; },          // from a Mercator x (degrees of lon)
      Y: function (my) { return (yTop - my) * k; },            // from a Mercator y (degrees)
      lon0: lonMin, lon1: lonMin + width / k,
      lat0: invMercY(yTop - height / k), lat1: invMercY(yTop)
    };
  }

  // ------------------------------------------------------------------ the map (Figure 21)

  function shipRows(snapshot) {
    var s = snapshot && snapshot.ships;
    if (!s) return [];
    if (Array.isArray(s)) return s;
    return (s.features || []).map(function (f) {
      var p = Object.assign({}, f.properties || {});
      var c = f.geometry && f.geometry.coordinates;
      if (c) { p.lon = c[0]; p.lat = c[1]; }
      return p;
    });
  }

  function drawTiles(svg, proj, tileUrl) {
    if (!tileUrl) return;
    var pxWidth = svg.getBoundingClientRect().width || proj.width;
    var z = Math.round(Math.log2(360 * proj.k * (pxWidth / proj.width) / 256));
    z = Math.max(0, Math.min(18, z));
    var n = Math.pow(2, z), size = 360 / n;
    var tx0 = Math.floor((proj.lon0 + 180) / size), tx1 = Math.floor((proj.lon1 + 180) / size);
    var ty0 = Math.floor((180 - mercY(proj.lat1)) / size), ty1 = Math.floor((180 - mercY(proj.lat0)) / size);
    if ((tx1 - tx0 + 1) * (ty1 - ty0 + 1) > 64) return;
    var g = el("g", { class: "tiles", opacity: "0.75" }, svg);
    for (var tx = tx0; tx <= tx1; tx++) {
      for (var ty = ty0; ty <= ty1; ty++) {
        var url = tileUrl.replace("{z}", z).replace("{x}", ((tx % n) + n) % n).replace("{y}", ty).replace("{s}", "a");
        var img = el("image", {
          x: proj.X(-180 + tx * size), y: proj.Y(180 - ty * size),
          width: size * proj.k + 0.5, height: size * proj.k + 0.5, preserveAspectRatio: "none"
        }, g);
        img.setAttribute("href", url);
        img.addEventListener("error", function () { this.remove(); });
      }
    }
  }

  function drawGraticule(svg, proj) {
    var g = el("g", { class: "graticule" }, svg);
    var step = niceStep(Math.max(proj.lon1 - proj.lon0, proj.lat1 - proj.lat0), 6);
    var digits = Math.max(0, -Math.floor(Math.log10(step) + 1e-9));
    for (var lon = Math.ceil(proj.lon0 / step) * step; lon <= proj.lon1; lon += step) {
      var x = proj.x(lon);
      el("line", { class: "grat", x1: x, x2: x, y1: 0, y2: proj.height }, g);
      if (x < proj.width - 70) text(g, x + 3, proj.height - 5, Math.abs(lon).toFixed(digits) + "°" + (lon < 0 ? "W" : "E"));
    }
    for (var lat = Math.ceil(proj.lat0 / step) * step; lat <= proj.lat1; lat += step) {
      var y = proj.y(lat);
      el("line", { class: "grat", x1: 0, x2: proj.width, y1: y, y2: y }, g);
      if (y > 20) text(g, 4, y - 3, Math.abs(lat).toFixed(digits) + "°" + (lat < 0 ? "S" : "N"));
    }
  }

  function drawScaleBar(svg, proj) {
    var latC = (proj.lat0 + proj.lat1) / 2;
    var mPerUnit = M_PER_DEG * Math.cos(latC * Math.PI / 180) / proj.k;   // metres per SVG unit at mid-latitude
    var target = proj.width * 0.22 * mPerUnit, len = niceStep(target, 1);
    if (len > target * 1.01) len = niceStep(target / 2, 1);
    var w = len / mPerUnit, x = proj.width - w - 18, y = proj.height - 26;
    var g = el("g", { class: "scalebar" }, svg);
    el("rect", { x: x, y: y, width: w, height: 4 }, g);
    el("rect", { x: x, y: y - 4, width: 1.5, height: 12 }, g);
    el("rect", { x: x + w - 1.5, y: y - 4, width: 1.5, height: 12 }, g);
    var label = len >= 1000 ? (len / 1000) + " km" : len + " m";
    text(g, x + w / 2, y - 7, label + " (at " + fmt(latC, 2) + "°)", { "text-anchor": "middle" });
  }

  function drawMap(snapshot) {
    var svg = $("map"), area = state.area;
    state.snapshot = snapshot;
    clear(svg);
    var rows = shipRows(snapshot);
    var bounds = geometryBounds(area && area.geometry);
    if (!bounds) {
      bounds = rows.length ? rows.reduce(function (b, r) {
        return [Math.min(b[0], r.lon), Math.min(b[1], r.lat), Math.max(b[2], r.lon), Math.max(b[3], r.lat)];
      }, [Infinity, Infinity, -Infinity, -Infinity]) : [-1, -1, 1, 1];
    }
    var rect = svg.getBoundingClientRect();
    var aspect = rect.width > 0 && rect.height > 0 ? rect.height / rect.width : 1;
    var proj = makeProjection(bounds, 1000, Math.round(1000 * aspect));
    svg.setAttribute("viewBox", "0 0 " + proj.width + " " + proj.height);
    fitFont(svg, proj.width, 12);
    var defs = el("defs", null, svg);
    var clip = el("clipPath", { id: "map-clip" }, defs);
    el("rect", { x: 0, y: 0, width: proj.width, height: proj.height }, clip);

    drawTiles(svg, proj, state.config.tile_url);
    drawGraticule(svg, proj);
    var outline = el("g", { class: "outline" }, svg);
    geometryRings(area && area.geometry).forEach(function (ring) {
      var d = ring.map(function (c, i) { return (i ? "L" : "M") + proj.x(c[0]).toFixed(1) + "," + proj.y(c[1]).toFixed(1); }).join("") + "Z";
      el("path", { class: "area-outline", d: d }, outline);
    });

    var lnVals = rows.filter(function (r) { return r.deci > 0; }).map(function (r) { return Math.log(r.deci); });
    var lo = lnVals.length ? Math.min.apply(null, lnVals) : 0, hi = lnVals.length ? Math.max.apply(null, lnVals) : 1;
    if (hi - lo < 1e-9) { lo -= 0.5; hi += 0.5; }
    function colour(r) { return r.deci > 0 ? viridis((Math.log(r.deci) - lo) / (hi - lo)) : ZERO_COLOUR; }

    var local = (snapshot && snapshot.coord_mode || area && area.coord_mode) === "local";
    var radii = el("g", { class: "radii", "clip-path": "url(#map-clip)" }, svg);
    var ships = el("g", { class: "ships" }, svg);
    var dot = 6 * proj.width / (rect.width || proj.width);   // about 6 px on screen
    rows.forEach(function (r) {
      var x = proj.x(r.lon), y = proj.y(r.lat), c = colour(r);
      var rad = r.radius_deg !== undefined ? r.radius_deg : r.radius;
      if (rad > 0 && isFinite(rad)) {
        // degrees mode: a circle in (lon, lat) degrees; local mode: a circle on the ground.
        var sec = 1 / Math.cos(r.lat * Math.PI / 180);
        var rx = (local ? rad * sec : rad) * proj.k, ry = rad * sec * proj.k;
        el("ellipse", { class: "radius", cx: x, cy: y, rx: rx, ry: ry, stroke: c }, radii);
      }
      var circle = el("circle", { class: "ship", cx: x, cy: y, r: dot, fill: c, "data-mmsi": r.mmsi }, ships);
      titled(circle, "MMSI " + r.mmsi +
        "\nSOG " + fmt(r.sog_knots, 1) + " kn, length " + fmt(r.length_m, 0) + " m" +
        "\nreport interval " + fmt(r.interval_s, 1) + " s" +
        "\nsearch radius " + fmt(rad, 5) + "° (" + fmt(rad * M_PER_DEG / 1000, 2) + " km)" +
        "\nk = " + (r.k !== undefined ? r.k : "–") + ", h = " + fmt(r.entropy !== undefined ? r.entropy : r.h, 3) + " nats" +
        "\ndeci " + fmt(r.deci, 4));
    });
    drawScaleBar(svg, proj);

    var legend = $("map-legend");
    legend.innerHTML = "";
    legend.hidden = !rows.length;
    var item = document.createElement("span");
    item.innerHTML = "ship colour: ln deci of the ship <span class='ramp' style='background:" + RAMP_CSS + "'></span> " +
      fmt(lo, 2) + " … " + fmt(hi, 2);
    legend.appendChild(item);
    var zero = document.createElement("span");
    zero.innerHTML = "<span class='dot' style='background:" + ZERO_COLOUR + "'></span> deci = 0 (not moving or alone)";
    legend.appendChild(zero);
    var rings = document.createElement("span");
    rings.textContent = "rings: search radius r (" + (local ? "on the ground" : "in lon/lat degrees, as the engine") + ")";
    legend.appendChild(rings);
    var n = document.createElement("span");
    n.id = "map-count";
    n.textContent = rows.length + " ships";
    legend.appendChild(n);

    $("map-minute").textContent = snapshot ? minuteLabel(snapshot.minute) : "";
    if (snapshot) svg.setAttribute("data-minute", snapshot.minute); else svg.removeAttribute("data-minute");
    $("map-empty").hidden = !!snapshot;   // the empty map still shows the area and its graticule
  }

  // ------------------------------------------------------------------ live value

  function minuteLabel(iso) {
    if (!iso) return "";
    var tz = (state.area && state.area.timezone) || "UTC";
    var d = new Date(iso);
    return tzFormat(tz, { dateStyle: "medium", timeStyle: "short" }).format(d) + " " + tz;
  }

  function showLive(item) {
    state.live = item;
    var v = $("live-ln");
    v.textContent = fmt(item.ln_deci, 3);
    v.setAttribute("data-minute", item.minute);
    v.classList.remove("flash"); void v.offsetWidth; v.classList.add("flash");
    $("live-deci").textContent = fmt(item.deci, 4);
    $("live-ships").textContent = item.n_ships + " ships";
    $("live-moving").textContent = item.n_moving + " ships";
    $("live-minute").textContent = minuteLabel(item.minute);
    tickAge();
  }

  function tickAge() {
    if (!state.live) { $("live-age").textContent = "–"; return; }
    var age = (Date.now() - (new Date(state.live.minute).getTime() + 60000)) / 1000;
    $("live-age").textContent = age < 0 ? "0 s" : age < 120 ? Math.round(age) + " s" :
      age < 7200 ? Math.round(age / 60) + " min" : age < 172800 ? Math.round(age / 3600) + " h" : Math.round(age / 86400) + " d";
  }

  function clearLive() {
    state.live = null;
    ["live-deci", "live-ships", "live-moving", "live-minute", "live-age"].forEach(function (id) { $(id).textContent = "–"; });
    $("live-ln").textContent = "–";
    $("live-ln").setAttribute("data-minute", "");
  }

  // ------------------------------------------------------------------ last 24 h series

  function drawSeries() {
    var svg = $("series"), items = state.series;
    clear(svg);
    if (!items.length) { showEmpty("series", true, "No data yet."); return; }
    showEmpty("series", false);
    var W = 720, H = 300, m = { l: 52, r: 52, t: 20, b: 40 };
    svg.setAttribute("viewBox", "0 0 " + W + " " + H);
    fitFont(svg, W, 12);
    var tEnd = new Date(state.lastMinute).getTime() + 60000, tStart = tEnd - SERIES_HOURS * 3600000;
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
      text(axis, m.l - 6, Y(v) + 4, fmt(v, step < 0.1 ? 2 : 1), { "text-anchor": "end" });
    }
    var sStep = niceStep(maxShips, 4);
    for (var s = 0; s <= maxShips * 1.1; s += sStep) text(axis, W - m.r + 6, YS(s) + 4, String(Math.round(s)));
    var tz = (state.area && state.area.timezone) || "UTC", hm = tzFormat(tz, { hour: "2-digit", minute: "2-digit" });
    for (var h = 0; h <= SERIES_HOURS; h += 3) {
      var t = tStart + h * 3600000;
      el("line", { x1: X(t), x2: X(t), y1: H - m.b, y2: H - m.b + 4 }, axis);
      text(axis, X(t), H - m.b + 16, hm.format(new Date(t)), { "text-anchor": "middle" });
    }
    el("line", { x1: m.l, x2: W - m.r, y1: H - m.b, y2: H - m.b }, axis);
    text(axis, (m.l + W - m.r) / 2, H - 4, "local time (" + tz + ")", { "text-anchor": "middle" });
    text(axis, 12, (m.t + H - m.b) / 2, "ln DECI", { "text-anchor": "middle", transform: "rotate(-90 12 " + (m.t + H - m.b) / 2 + ")" });
    text(axis, W - 4, (m.t + H - m.b) / 2, "ships", { "text-anchor": "middle", transform: "rotate(90 " + (W - 4) + " " + (m.t + H - m.b) / 2 + ")" });

    function path(valueOf, yOf) {
      var d = "", prev = null;
      items.forEach(function (it) {
        var t = new Date(it.minute).getTime();
        var xy = X(t).toFixed(1) + "," + yOf(valueOf(it)).toFixed(1);
        // a new segment after a gap starts with a dot, so that isolated minutes stay visible
        d += prev === null || t - prev > 180000 ? "M" + xy + "h0.01" : "L" + xy;
        prev = t;
      });
      return d;
    }
    el("path", { class: "line-ships", d: path(function (d) { return d.n_ships; }, YS) }, svg);
    el("path", { class: "line-ln", d: path(function (d) { return d.ln_deci; }, Y) }, svg);
    var key = el("g", { class: "axis" }, svg);
    el("line", { class: "line-ln", x1: m.l + 6, x2: m.l + 26, y1: 10, y2: 10 }, key);
    text(key, m.l + 30, 14, "ln DECI");
    el("line", { class: "line-ships", x1: m.l + 100, x2: m.l + 120, y1: 10, y2: 10 }, key);
    text(key, m.l + 124, 14, "ships (right axis)");
    var last = items[items.length - 1];
    el("circle", { cx: X(new Date(last.minute).getTime()), cy: Y(last.ln_deci), r: 3.5, fill: "var(--accent)" }, svg);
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
      var params = cursor ? { cursor: cursor } : { start: isoZ(start), end: isoZ(end), limit: 1440 };
      if (cursor) { params.start = isoZ(start); params.end = isoZ(end); params.limit = 1440; }
      return getJSON("areas/" + encodeURIComponent(state.area.name) + "/minutes", params).then(function (body) {
        items = items.concat(body.items || []);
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

  function drawHeat(body) {
    var svg = $("heat");
    state.hourly = body;
    clear(svg);
    var items = (body && body.items) || [];
    $("heat-tz").textContent = "mean ln DECI, hours in " + ((body && body.timezone) || (state.area && state.area.timezone) || "UTC");
    if (!items.length) { showEmpty("heat", true, "No data yet."); return; }
    showEmpty("heat", false);
    var months = Array.from(new Set(items.map(function (d) { return d.month; }))).sort();
    var vals = items.map(function (d) { return d.mean; });
    var lo = Math.min.apply(null, vals), hi = Math.max.apply(null, vals);
    if (hi - lo < 1e-9) { lo -= 0.5; hi += 0.5; }
    var W = 720, m = { l: 74, r: 10, t: 8, b: 62 }, cw = (W - m.l - m.r) / 24;
    var ch = Math.max(12, Math.min(28, 240 / months.length)), H = m.t + ch * months.length + m.b;
    svg.setAttribute("viewBox", "0 0 " + W + " " + H);
    svg.style.aspectRatio = W + " / " + H;
    fitFont(svg, W, 11);
    var g = el("g", { class: "cells" }, svg);
    items.forEach(function (d) {
      var row = months.indexOf(d.month);
      var rect = el("rect", {
        x: m.l + d.hour * cw + 0.5, y: m.t + row * ch + 0.5, width: cw - 1, height: ch - 1,
        fill: viridis((d.mean - lo) / (hi - lo)), class: "cell"
      }, g);
      titled(rect, d.month + " " + String(d.hour).padStart(2, "0") + ":00: mean ln DECI " + fmt(d.mean, 3) + " over " + d.minutes + " minutes");
    });
    var axis = el("g", { class: "axis" }, svg);
    months.forEach(function (mo, i) { text(axis, m.l - 6, m.t + i * ch + ch / 2 + 4, mo, { "text-anchor": "end" }); });
    for (var h = 0; h < 24; h += 2) text(axis, m.l + h * cw + cw / 2, m.t + months.length * ch + 14, String(h).padStart(2, "0"), { "text-anchor": "middle" });
    var yb = m.t + months.length * ch + 22;
    text(axis, m.l, yb + 24, "hour of day", {});
    var gid = "heat-ramp";
    var defs = el("defs", null, svg), lg = el("linearGradient", { id: gid }, defs);
    VIRIDIS.forEach(function (c, i) { el("stop", { offset: (i / (VIRIDIS.length - 1) * 100) + "%", "stop-color": c }, lg); });
    var rx = W - m.r - 190;
    el("rect", { x: rx, y: yb + 6, width: 150, height: 10, fill: "url(#" + gid + ")" }, axis);
    text(axis, rx - 6, yb + 15, fmt(lo, 2), { "text-anchor": "end" });
    text(axis, rx + 156, yb + 15, fmt(hi, 2), {});
    text(axis, W - m.r, yb + 32, "mean " + LN_LABEL, { "text-anchor": "end" });
  }

  // ------------------------------------------------------------------ monthly table

  function drawMonthly(logBody, linBody, reportsBody) {
    var tbody = $("monthly").querySelector("tbody");
    tbody.innerHTML = "";
    var items = ((logBody && logBody.items) || []).slice().reverse().slice(0, 24);   // the newest two years
    var linear = {};
    ((linBody && linBody.items) || []).forEach(function (d) { linear[d.month] = d.mean; });
    var reports = {};   // month -> URL of the report deci report wrote (GET /areas/{area}/reports)
    ((reportsBody && reportsBody.items) || []).forEach(function (f) { if (f.html) reports[f.period] = f.html; });
    if (!items.length) { showEmpty("monthly", true, "No data yet."); return; }
    showEmpty("monthly", false);
    items.forEach(function (d) {
      var tr = document.createElement("tr");
      [d.month, fmt(d.max), fmt(d.min), fmt(d.mean), fmt(linear[d.month]), String(d.minutes) + " min"].forEach(function (c, i) {
        var td = document.createElement("td");
        if (i === 0 && reports[d.month]) {
          var a = document.createElement("a");
          a.href = apiUrl(reports[d.month]);
          a.textContent = c;
          a.title = "monthly report of " + c;
          a.target = "_blank";
          a.rel = "noopener";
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
      getJSON("areas/" + name + "/reports", {}).catch(function () { return null; })   // links only
    ]).then(function (r) {
      if (gen !== state.generation) return;
      drawHeat(r[0]);
      drawMonthly(r[1], r[2], r[3]);
    });
  }

  // ------------------------------------------------------------------ snapshot of a minute

  function loadSnapshot(minute, gen) {
    return getJSON("areas/" + encodeURIComponent(state.area.name) + "/minutes/" + encodeURIComponent(minute)).then(function (snap) {
      if (gen !== state.generation || minute !== state.lastMinute) return;
      drawMap(snap);
    });
  }

  // ------------------------------------------------------------------ live feed

  function onMinute(item, gen) {
    if (gen !== state.generation || !item || !item.minute) return;
    if (state.lastMinute && item.minute <= state.lastMinute) return;   // replayed or duplicate
    var first = !state.lastMinute;
    state.lastMinute = item.minute;
    showLive(item);
    if (first) { loadAll(gen, item); return; }
    state.series.push({ minute: item.minute, deci: item.deci, ln_deci: item.ln_deci, n_ships: item.n_ships, n_moving: item.n_moving });
    trimSeries();
    drawSeries();
    var jobs = [loadSnapshot(item.minute, gen)];
    if (Date.now() - state.aggAt > AGG_REFRESH_MS) jobs.push(loadAggregates(gen));
    Promise.all(jobs).then(function () { status("updated " + minuteLabel(item.minute)); }, report);
  }

  function openStream(gen) {
    if (state.es) { state.es.close(); state.es = null; }
    if (typeof EventSource === "undefined") return;
    var es = new EventSource(apiUrl("areas/" + encodeURIComponent(state.area.name) + "/stream"));
    state.es = es;
    var feed = $("feed");
    feed.dataset.state = "connecting"; feed.textContent = "feed: connecting";
    function handle(ev) {
      var item;
      try { item = JSON.parse(ev.data); } catch (e) { return; }
      if (item && item.items) item.items.forEach(function (it) { onMinute(it, gen); });
      else onMinute(item, gen);
    }
    es.onmessage = handle;
    es.addEventListener("minute", handle);
    es.onopen = function () { feed.dataset.state = "open"; feed.textContent = "feed: live"; };
    es.onerror = function () {
      if (gen !== state.generation) return;
      feed.dataset.state = "error"; feed.textContent = es.readyState === 2 ? "feed: closed" : "feed: reconnecting";
    };
  }

  // ------------------------------------------------------------------ loading an area

  function report(err) {
    status("could not load: " + (err && err.message ? err.message : String(err)));
  }

  function showNoData() {
    clearLive();
    state.series = [];
    drawMap(null);
    showEmpty("series", true, "No data yet.");
    showEmpty("heat", true, "No data yet.");
    showEmpty("monthly", true, "No data yet.");
    $("heat-tz").textContent = "";
  }

  function loadAll(gen, liveItem) {
    var jobs = [loadSnapshot(state.lastMinute, gen), loadSeries(gen), loadAggregates(gen)];
    if (!liveItem) {
      jobs.push(getJSON("areas/" + encodeURIComponent(state.area.name) + "/live").then(function (live) {
        if (gen !== state.generation || live.minute < state.lastMinute) return;
        state.lastMinute = live.minute;
        showLive(live);
      }));
    }
    return Promise.all(jobs).then(function () { status("loaded " + state.area.name); }, report);
  }

  function selectArea(name) {
    var area = state.areas.find(function (a) { return a.name === name; }) || state.areas[0];
    state.generation += 1;
    var gen = state.generation;
    state.area = area;
    state.lastMinute = null;
    state.series = [];
    if (history.replaceState) history.replaceState(null, "", "#area=" + encodeURIComponent(area.name));
    $("area").value = area.name;
    showNoData();
    if (area.last_minute) {
      state.lastMinute = area.last_minute;
      loadAll(gen, null);
    } else {
      status("no minutes stored yet for " + area.name + "; waiting for the live feed");
    }
    openStream(gen);
  }

  function init() {
    setInterval(tickAge, 1000);
    // The tile URL (settings.dashboard.tile_url) comes from GET /api/v1/config when the API offers it;
    // the OpenAPI document says whether it does, so an older API costs no failed request.
    var cfg = getJSON("/openapi.json").then(function (doc) {
      return doc && doc.paths && doc.paths["/api/v1/config"] ? getJSON("config") : {};
    }).catch(function () { return {}; });
    Promise.all([getJSON("areas"), cfg]).then(function (r) {
      state.areas = r[0] || [];
      state.config = (r[1] && r[1].dashboard) || r[1] || {};
      var sel = $("area");
      state.areas.forEach(function (a) {
        var o = document.createElement("option"); o.value = a.name; o.textContent = a.name; sel.appendChild(o);
      });
      if (!state.areas.length) { status("no areas configured"); showNoData(); return; }
      sel.addEventListener("change", function () { selectArea(sel.value); });
      var m = /area=([^&]+)/.exec(location.hash);
      selectArea(m ? decodeURIComponent(m[1]) : state.areas[0].name);
    }, report);
    var resizeTimer = null;
    window.addEventListener("resize", function () {
      clearTimeout(resizeTimer);
      resizeTimer = setTimeout(function () {
        if (state.series.length) drawSeries();
        if (state.snapshot !== undefined) drawMap(state.snapshot);
        if (state.hourly) drawHeat(state.hourly);
      }, 200);
    });
  }

  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", init);
  else init();
})();
