"""Realistic synthetic AIS traffic for an area, as NMEA lines (the project's test and demo data).

:func:`simulate` makes a time-ordered stream of ``(time_ms, line)`` for a
bounding box: ships transiting on a few two-way shipping lanes that cross the
area, ferries shuttling between two shores (moored at each terminal between
crossings), and ships at anchor or moored. Ships leave the area at the end of
their lane and are replaced by new ones entering it, so the area holds about
``ships`` ships at any time.

Reporting follows the nominal rates of ITU-R M.1371 (docs/method.md §5):

=========================================  ==============
Class A, anchored or moored, SOG <= 3 kn   180 s
Class A, SOG <= 14 kn                      10 s
Class A, SOG <= 23 kn                      6 s
Class A, SOG > 23 kn                       2 s
Class B, SOG <= 2 kn                       180 s
Class B, SOG > 2 kn                        30 s
=========================================  ==============

(each interval jittered by up to ±2 %). Class A ships send position reports
as message 1 (sometimes 3) and static and voyage data (message 5, two
sentences) every 6 minutes; class B ships send message 18 and the two parts of
message 24 every 6 minutes. Every sentence is encoded with pyais's encoder and
carries an NMEA 4 tag block with its source and its unix time in seconds::

    \\s:deci-sim,c:1700000000*5C\\!AIVDM,1,1,,A,13cc>00P1s17JD0Ek@p4lSnIP000,0*61

Options add the dirt of real feeds: ``duplicates`` makes a fraction of the
messages heard a second time a few milliseconds later by another station
(talker ``AB``, source ``deci-sim-2``; identical payload), ``garbage`` adds a
fraction of junk lines (bad checksums, truncated sentences, other NMEA
sentences, text, broken tag blocks).

The stream is lazy (memory stays flat however long it runs) and deterministic
for a seed. Positions are computed in a local flat frame in metres around the
area's centre (equirectangular, fine for areas of tens of kilometres).
"""

from __future__ import annotations

import heapq
import math
import random
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, cast

import pyais

from ingest.errors import InputError

SOURCE = "deci-sim"
"""``s:`` of the tag block of every original sentence."""
DUPLICATE_SOURCE = "deci-sim-2"
"""``s:`` of the second station that hears duplicates (talker ``AB``)."""
STATIC_INTERVAL_S = 360.0
"""Message 5 / 24 repetition interval (ITU-R M.1371: every 6 minutes)."""
INTERVAL_JITTER = 0.02
"""Relative jitter of every report interval (uniform, ±)."""
CLASS_B_SHARE = 0.25
"""Share of class B among the ships in transit (replacements keep the class)."""

_METRES_PER_DEG_LAT = 111_194.92664455873  # sphere of 6 371 km
_MS_PER_KNOT = 1852.0 / 3600.0

_POSITION, _STATIC, _STATIC_B, _SPAWN, _LINE = range(5)

_MIDS_A = (247, 256, 209, 636, 538, 311, 229, 255, 232, 366, 477, 563, 240, 215)
_MIDS_B = (247, 232, 366, 227, 211, 224)
_NAME_WORDS_1 = (
    "NORDIC", "MARE", "BLUE", "OCEAN", "STELLA", "GRANDE", "ATLANTIC", "GOLDEN", "SILVER", "CAPE",
    "POLAR", "COSTA", "SEA", "STAR", "AURORA", "LIBERTY", "MAERSK", "CMA", "ZIM", "EVER",
)
_NAME_WORDS_2 = (
    "SPIRIT", "TRADER", "EXPRESS", "PIONEER", "VOYAGER", "HARMONY", "GLORY", "WIND", "BREEZE", "QUEEN",
    "PRIDE", "HOPE", "DAWN", "ARROW", "FALCON", "HERON", "CARRIER", "NAVIGATOR", "MERIDIAN", "HORIZON",
)
_DESTINATIONS = ("MESSINA", "GIOIA TAURO", "PIRAEUS", "GENOVA", "VALLETTA", "NAPOLI", "SOUTHAMPTON",
                 "ROTTERDAM", "LOS ANGELES", "LONG BEACH", "BOSTON", "MARSEILLE", "ALGECIRAS", "PORT SAID")


def itu_interval_s(ship_class: str, sog_knots: float, nav_status: int) -> float:
    """Nominal report interval of ITU-R M.1371 as docs/method.md §5 states it.

    Parameters
    ----------
    ship_class : str
        ``"A"`` or ``"B"``.
    sog_knots : float
        Speed over ground in knots.
    nav_status : int
        Navigational status (1 = at anchor, 5 = moored); ignored for class B.

    Returns
    -------
    float
        Seconds between two position reports.

    Examples
    --------
    >>> itu_interval_s("A", 12.0, 0), itu_interval_s("A", 0.1, 1), itu_interval_s("B", 6.0, 15)
    (10.0, 180.0, 30.0)
    """
    if ship_class == "B":
        return 180.0 if sog_knots <= 2.0 else 30.0
    if nav_status in (1, 5) and sog_knots <= 3.0:
        return 180.0
    if sog_knots <= 14.0:
        return 10.0
    if sog_knots <= 23.0:
        return 6.0
    return 2.0


def nmea_checksum(body: str) -> int:
    """XOR of the characters of ``body`` (what lies between ``!``/``$``/``\\`` and ``*``)."""
    value = 0
    for byte in body.encode("ascii", "replace"):
        value ^= byte
    return value


def tag_block(source: str, time_s: int) -> str:
    """The NMEA 4 tag block ``\\s:SOURCE,c:SECONDS*hh\\`` with its checksum."""
    body = f"s:{source},c:{time_s}"
    return f"\\{body}*{nmea_checksum(body):02X}\\"


# ----------------------------------------------------------------------------- ships


@dataclass(slots=True)
class _Ship:
    mmsi: int
    ship_class: str        # "A" or "B"
    kind: str              # "transit", "ferry", "anchored", "moored"
    name: str
    callsign: str
    imo: int
    ship_type: int
    to_bow_m: int
    to_stern_m: int
    to_port_m: int
    to_starboard_m: int
    draught_m: float
    destination: str
    speed_knots: float     # cruise speed (0 for anchored/moored)
    # motion: straight leg from (x0, y0) at t0 with velocity (vx, vy) m/s until t_end;
    # ferries shuttle between (x0, y0) and (x1, y1); anchored ships swing around (x0, y0)
    x0_m: float
    y0_m: float
    x1_m: float = 0.0
    y1_m: float = 0.0
    vx_ms: float = 0.0
    vy_ms: float = 0.0
    t0_ms: int = 0
    t_end_ms: int | None = None
    dwell_ms: int = 0
    travel_ms: int = 0
    swing_m: float = 0.0
    heading_bias_deg: float = 0.0
    gone: bool = False
    statics_sent: int = field(default=0)


@dataclass(slots=True)
class _State:
    x_m: float
    y_m: float
    sog_knots: float
    cog_deg: float
    heading_deg: int
    nav_status: int
    change_ms: int | None   # next time the reporting regime changes (ferry departs/arrives, ship leaves)


def _course_deg(vx: float, vy: float) -> float:
    """Course over ground (0 = north, clockwise) of a velocity in the local frame."""
    return math.degrees(math.atan2(vx, vy)) % 360.0


class _Traffic:
    """The event-driven simulation behind :func:`simulate` (one instance per stream)."""

    def __init__(self, bbox: tuple[float, float, float, float], ships: int, seed: int, start_ms: int,
                 end_ms: int | None, duplicates: float, garbage: float, source: str) -> None:
        lon0, lat0, lon1, lat1 = bbox
        self.rng = random.Random(seed)
        self.start_ms = start_ms
        self.end_ms = end_ms
        self.duplicates = duplicates
        self.garbage = garbage
        self.source = source
        self.lat_c = (lat0 + lat1) / 2.0
        self.lon_c = (lon0 + lon1) / 2.0
        self.m_per_deg_lon = _METRES_PER_DEG_LAT * math.cos(math.radians(self.lat_c))
        # the area in the local frame, inset so that rounding never puts a report outside
        half_w = (lon1 - lon0) / 2.0 * self.m_per_deg_lon
        half_h = (lat1 - lat0) / 2.0 * _METRES_PER_DEG_LAT
        inset = 0.02
        self.xmin, self.xmax = -half_w * (1 - inset), half_w * (1 - inset)
        self.ymin, self.ymax = -half_h * (1 - inset), half_h * (1 - inset)
        self.heap: list[tuple[int, int, int, object]] = []
        self.seq = 0
        self.mid_counters: dict[int, int] = {}
        self.mid_bases: dict[int, int] = {}
        self.multipart_id = 0
        self._tag_cache: dict[tuple[str, int], str] = {}
        self._make_geography(ships)
        self._populate(ships)

    # ------------------------------------------------------------------ geography

    def _make_geography(self, ships: int) -> None:
        rng = self.rng
        w, h = self.xmax - self.xmin, self.ymax - self.ymin
        n_lanes = 2 if ships < 20 else 3
        self.lanes: list[tuple[float, float, float]] = []   # (px, py, angle_rad)
        base_angle = rng.uniform(0, math.pi)
        for i in range(n_lanes):
            px = rng.uniform(self.xmin + 0.3 * w, self.xmax - 0.3 * w)
            py = rng.uniform(self.ymin + 0.3 * h, self.ymax - 0.3 * h)
            angle = base_angle + i * math.pi / n_lanes + rng.uniform(-0.2, 0.2)
            self.lanes.append((px, py, angle))
        # ferries cross the shorter dimension, between two terminals near opposite edges
        if w <= h:
            ty = rng.uniform(self.ymin + 0.25 * h, self.ymax - 0.25 * h)
            self.terminals = ((self.xmin + 0.02 * w, ty), (self.xmax - 0.02 * w, ty + rng.uniform(-0.1, 0.1) * h))
        else:
            tx = rng.uniform(self.xmin + 0.25 * w, self.xmax - 0.25 * w)
            self.terminals = ((tx, self.ymin + 0.02 * h), (tx + rng.uniform(-0.1, 0.1) * w, self.ymax - 0.02 * h))
        # an anchorage and a harbour, in two corners
        corner = rng.randrange(4)
        cx = self.xmin + 0.12 * w if corner in (0, 3) else self.xmax - 0.12 * w
        cy = self.ymin + 0.12 * h if corner in (0, 1) else self.ymax - 0.12 * h
        self.anchorage = (cx, cy, 0.08 * min(w, h))
        hx = self.xmax - 0.05 * w if corner in (0, 3) else self.xmin + 0.05 * w
        hy = self.ymax - 0.05 * h if corner in (0, 1) else self.ymin + 0.05 * h
        self.harbour = (hx, hy, 0.03 * min(w, h))

    def _clip(self, px: float, py: float, dx: float, dy: float) -> tuple[float, float] | None:
        """Parameter interval of the line p + s*d inside the (inset) area (Liang-Barsky)."""
        s0, s1 = -math.inf, math.inf
        for p, d, lo, hi in ((px, dx, self.xmin, self.xmax), (py, dy, self.ymin, self.ymax)):
            if abs(d) < 1e-12:
                if not lo <= p <= hi:
                    return None
                continue
            a, b = (lo - p) / d, (hi - p) / d
            if a > b:
                a, b = b, a
            s0, s1 = max(s0, a), min(s1, b)
        return (s0, s1) if s1 - s0 > 1.0 else None

    # ------------------------------------------------------------------ ship making

    def _new_mmsi(self, ship_class: str) -> int:
        mid = self.rng.choice(_MIDS_A if ship_class == "A" else _MIDS_B)
        if mid not in self.mid_bases:
            self.mid_bases[mid] = self.rng.randrange(1_000_000)
        k = self.mid_counters.get(mid, 0)
        self.mid_counters[mid] = k + 1
        # 7919 is prime, hence coprime to 10**6: a million distinct MMSIs per MID
        return mid * 1_000_000 + (self.mid_bases[mid] + k * 7919) % 1_000_000

    def _identity(self, ship_class: str, kind: str) -> dict:
        rng = self.rng
        if ship_class == "B":
            length = rng.uniform(6.0, 22.0)
            ship_type = rng.choice((36, 37, 37, 30))
        elif kind == "ferry":
            length = rng.uniform(80.0, 200.0)
            ship_type = rng.choice((60, 69))
        else:
            ship_type = rng.choice((70, 70, 71, 79, 80, 80, 89, 60, 52))
            length = rng.uniform(25.0, 40.0) if ship_type == 52 else rng.uniform(90.0, 330.0)
        to_bow = max(1, round(length * rng.uniform(0.75, 0.9)))
        to_stern = max(1, round(length) - to_bow)
        beam = max(2, round(length / rng.uniform(5.5, 8.0)))
        to_port = min(63, max(1, beam // 2))
        name = f"{rng.choice(_NAME_WORDS_1)} {rng.choice(_NAME_WORDS_2)}"
        if rng.random() < 0.3:
            name += f" {rng.randint(1, 9)}"
        return dict(
            ship_class=ship_class,
            kind=kind,
            mmsi=self._new_mmsi(ship_class),
            name=name[:20],
            callsign="".join(rng.choice("ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789") for _ in range(rng.choice((4, 5, 6)))),
            imo=rng.randint(9_000_000, 9_899_999) if ship_class == "A" else 0,
            ship_type=ship_type,
            to_bow_m=min(511, to_bow),
            to_stern_m=min(511, to_stern),
            to_port_m=to_port,
            to_starboard_m=min(63, max(1, beam - to_port)),
            draught_m=round(rng.uniform(2.0, 14.0), 1) if ship_class == "A" else 0.0,
            destination=rng.choice(_DESTINATIONS),
        )

    def _cruise_speed(self, ship_class: str, kind: str) -> float:
        """A cruise speed away from the ITU thresholds (so noise never flips the rate)."""
        rng = self.rng
        if ship_class == "B":
            return rng.uniform(3.5, 9.0)
        if kind == "ferry":
            return rng.uniform(24.5, 30.0) if rng.random() < 0.3 else rng.uniform(15.0, 21.5)
        u = rng.random()
        if u < 0.65:
            return rng.uniform(8.0, 13.3)
        if u < 0.93:
            return rng.uniform(14.7, 22.3)
        return rng.uniform(24.0, 32.0)

    def _transit(self, ship_class: str, t_ms: int, *, already_inside: bool) -> _Ship:
        rng = self.rng
        for _ in range(50):
            px, py, angle = rng.choice(self.lanes)
            if rng.random() < 0.5:
                angle += math.pi
            dx, dy = math.sin(angle), math.cos(angle)          # unit vector along the course
            offset = 600.0 + rng.uniform(-250.0, 250.0)        # keep to starboard of the lane's axis
            ox, oy = px + offset * dy, py - offset * dx
            span = self._clip(ox, oy, dx, dy)
            if span is not None:
                break
        else:  # pragma: no cover - only for degenerate, tiny areas
            px, py, dx, dy = 0.0, 0.0, 1.0, 0.0
            ox, oy, span = 0.0, 0.0, (self.xmin, self.xmax)
        s0, s1 = span
        speed = self._cruise_speed(ship_class, "transit")
        v = speed * _MS_PER_KNOT
        length_m = s1 - s0
        travel_ms = int(length_m / v * 1000)
        done = rng.uniform(0.0, 0.95) if already_inside else 0.0
        t0 = t_ms - int(done * travel_ms)
        ship = _Ship(
            **self._identity(ship_class, "transit"),
            speed_knots=speed,
            x0_m=ox + s0 * dx, y0_m=oy + s0 * dy,
            vx_ms=v * dx, vy_ms=v * dy,
            t0_ms=t0, t_end_ms=t0 + travel_ms,
            heading_bias_deg=rng.uniform(-3.0, 3.0),
        )
        return ship

    def _ferry(self, t_ms: int, index: int) -> _Ship:
        rng = self.rng
        (ax, ay), (bx, by) = self.terminals
        # each ferry has its own berths, a little apart
        jitter = min(150.0, 0.02 * (self.ymax - self.ymin)) * index
        speed = self._cruise_speed("A", "ferry")
        dist = math.hypot(bx - ax, by - ay)
        travel_ms = int(dist / (speed * _MS_PER_KNOT) * 1000)
        dwell_ms = int(rng.uniform(8, 20) * 60_000)
        period = 2 * (travel_ms + dwell_ms)
        return _Ship(
            **self._identity("A", "ferry"),
            speed_knots=speed,
            x0_m=ax, y0_m=ay + jitter, x1_m=bx, y1_m=by + jitter,
            t0_ms=t_ms - rng.randrange(period), dwell_ms=dwell_ms, travel_ms=travel_ms,
            heading_bias_deg=rng.uniform(-2.0, 2.0),
        )

    def _stationary(self, ship_class: str, kind: str, t_ms: int, *, already_there: bool) -> _Ship:
        rng = self.rng
        cx, cy, radius = self.anchorage if kind == "anchored" else self.harbour
        r = radius * math.sqrt(rng.random())
        a = rng.uniform(0, 2 * math.pi)
        stay_ms = int(rng.uniform(4, 48) * 3_600_000)
        t0 = t_ms - (rng.randrange(stay_ms) if already_there else 0)
        return _Ship(
            **self._identity(ship_class, kind),
            speed_knots=0.0,
            x0_m=cx + r * math.cos(a), y0_m=cy + r * math.sin(a),
            t0_ms=t0, t_end_ms=t0 + stay_ms,
            swing_m=rng.uniform(20.0, 60.0) if kind == "anchored" else 0.0,
            heading_bias_deg=rng.uniform(0, 360),
        )

    def _populate(self, ships: int) -> None:
        rng = self.rng
        n_anchored = max(0, round(ships * 0.10))
        n_moored = max(0, round(ships * 0.05))
        n_ferries = min(3, ships // 10) if ships >= 6 else 0
        n_transit = max(1, ships - n_anchored - n_moored - n_ferries)
        t = self.start_ms
        for i in range(n_ferries):
            self._add(self._ferry(t, i), t)
        for _ in range(n_anchored):
            self._add(self._stationary("A", "anchored", t, already_there=True), t)
        for _ in range(n_moored):
            self._add(self._stationary("B" if rng.random() < 0.4 else "A", "moored", t, already_there=True), t)
        n_class_b = round(n_transit * CLASS_B_SHARE)
        for i in range(n_transit):
            self._add(self._transit("B" if i < n_class_b else "A", t, already_inside=True), t)

    def _add(self, ship: _Ship, t_ms: int) -> None:
        """Schedule a new ship's first position report and first static report."""
        first = self.state(ship, t_ms)
        interval_ms = int(itu_interval_s(ship.ship_class, first.sog_knots, first.nav_status) * 1000)
        self._push(t_ms + self.rng.randrange(max(1, interval_ms)), _POSITION, ship)
        self._push(t_ms + self.rng.randrange(int(STATIC_INTERVAL_S * 1000)), _STATIC, ship)

    def _push(self, t_ms: int, kind: int, payload: object) -> None:
        self.seq += 1
        heapq.heappush(self.heap, (t_ms, self.seq, kind, payload))

    # ------------------------------------------------------------------ motion

    def state(self, ship: _Ship, t_ms: int) -> _State:
        """Where a ship is and what it reports at ``t_ms``."""
        rng = self.rng
        if ship.kind == "transit":
            dt_s = (t_ms - ship.t0_ms) / 1000.0
            cog = _course_deg(ship.vx_ms, ship.vy_ms)
            return _State(
                ship.x0_m + ship.vx_ms * dt_s, ship.y0_m + ship.vy_ms * dt_s,
                ship.speed_knots + rng.uniform(-0.2, 0.2),
                (cog + rng.uniform(-0.8, 0.8)) % 360.0,
                round(cog + ship.heading_bias_deg + rng.uniform(-1.0, 1.0)) % 360,
                0, ship.t_end_ms,
            )
        if ship.kind == "ferry":
            period = 2 * (ship.travel_ms + ship.dwell_ms)
            k, phase = divmod(t_ms - ship.t0_ms, period)
            base = ship.t0_ms + k * period
            legs = (  # (leg start offset, at berth?, from, to)
                (0, True, (ship.x0_m, ship.y0_m), None),
                (ship.dwell_ms, False, (ship.x0_m, ship.y0_m), (ship.x1_m, ship.y1_m)),
                (ship.dwell_ms + ship.travel_ms, True, (ship.x1_m, ship.y1_m), None),
                (2 * ship.dwell_ms + ship.travel_ms, False, (ship.x1_m, ship.y1_m), (ship.x0_m, ship.y0_m)),
            )
            i = 0
            while i + 1 < len(legs) and phase >= legs[i + 1][0]:
                i += 1
            start, at_berth, (fx, fy), to = legs[i]
            change = base + (legs[i + 1][0] if i + 1 < len(legs) else period)
            if at_berth:
                return _State(fx, fy, 0.0, rng.uniform(0, 359.9), round(ship.heading_bias_deg) % 360, 5, change)
            assert to is not None  # a leg under way has a destination
            tx, ty = to
            frac = (phase - start) / ship.travel_ms
            vx, vy = tx - fx, ty - fy
            cog = _course_deg(vx, vy)
            return _State(
                fx + frac * vx, fy + frac * vy,
                ship.speed_knots + rng.uniform(-0.3, 0.3),
                (cog + rng.uniform(-1.0, 1.0)) % 360.0,
                round(cog + ship.heading_bias_deg + rng.uniform(-1.0, 1.0)) % 360,
                0, change,
            )
        # anchored: swinging slowly around the anchor; moored: still
        if ship.swing_m > 0:
            a = 2 * math.pi * ((t_ms - ship.t0_ms) / 3_600_000.0) + ship.heading_bias_deg
            x, y = ship.x0_m + ship.swing_m * math.cos(a), ship.y0_m + ship.swing_m * math.sin(a)
            heading = round(math.degrees(a)) % 360
            return _State(x, y, round(rng.uniform(0.0, 0.4), 1), rng.uniform(0, 359.9), heading, 1, ship.t_end_ms)
        return _State(ship.x0_m, ship.y0_m, 0.0, rng.uniform(0, 359.9), round(ship.heading_bias_deg) % 360, 5,
                      ship.t_end_ms)

    def lonlat(self, x_m: float, y_m: float) -> tuple[float, float]:
        return self.lon_c + x_m / self.m_per_deg_lon, self.lat_c + y_m / _METRES_PER_DEG_LAT

    # ------------------------------------------------------------------ lines

    def _tag(self, source: str, t_ms: int) -> str:
        key = (source, t_ms // 1000)
        tag = self._tag_cache.get(key)
        if tag is None:
            if len(self._tag_cache) > 64:
                self._tag_cache.clear()
            tag = self._tag_cache[key] = tag_block(source, t_ms // 1000)
        return tag

    def _emit(self, t_ms: int, sentences: list[str], out: list[tuple[int, str]]) -> None:
        """Tag ``sentences`` (one message) for time ``t_ms``; add duplicates and garbage."""
        tag = self._tag(self.source, t_ms)
        for s in sentences:
            out.append((t_ms, tag + s))
            if self.garbage and self.rng.random() < self.garbage:
                out.append((t_ms, self._junk(tag, s)))
        if self.duplicates and self.rng.random() < self.duplicates:
            dt = self.rng.randint(2, 40)
            dtag = self._tag(DUPLICATE_SOURCE, t_ms + dt)
            for s in sentences:
                self._push(t_ms + dt, _LINE, dtag + _retalk(s, "AB"))

    def _junk(self, tag: str, sentence: str) -> str:
        rng = self.rng
        kind = rng.randrange(6)
        if kind == 0:  # bad checksum
            star = sentence.rindex("*")
            good = int(sentence[star + 1:star + 3], 16)
            return f"{tag}{sentence[:star]}*{(good ^ rng.randint(1, 255)):02X}"
        if kind == 1:  # truncated in the middle of the payload
            return tag + sentence[: rng.randint(8, max(9, len(sentence) - 8))]
        if kind == 2:  # a GPS sentence from the same receiver
            body = "GPGGA,123519,3807.038,N,01536.000,E,1,08,0.9,5.4,M,46.9,M,,"
            return f"${body}*{nmea_checksum(body):02X}"
        if kind == 3:  # a tag block whose checksum is wrong
            body = tag[1:tag.index("*")]
            return f"\\{body}*{nmea_checksum(body) ^ 0x55:02X}\\{sentence}"
        if kind == 4:  # receiver chatter
            return rng.choice(("# receiver restarted", "ERROR: buffer overrun", "hello", "!AIVDM,,,"))
        return "".join(rng.choice("!,*0123456789ABCDEF@<>?`abcdefwxyz") for _ in range(rng.randint(5, 60)))

    def _position(self, ship: _Ship, t_ms: int, out: list[tuple[int, str]]) -> None:
        st = self.state(ship, t_ms)
        # berths and swinging circles of tiny areas could reach past the edge: never report outside
        x_m = min(max(st.x_m, self.xmin), self.xmax)
        y_m = min(max(st.y_m, self.ymin), self.ymax)
        lon, lat = self.lonlat(x_m, y_m)
        second = (t_ms // 1000) % 60
        channel = "A" if self.rng.random() < 0.5 else "B"
        if ship.ship_class == "A":
            data: dict[str, Any] = {
                "msg_type": 3 if self.rng.random() < 0.1 else 1,
                "mmsi": ship.mmsi, "status": st.nav_status, "turn": 0, "speed": round(st.sog_knots, 1),
                "accuracy": 1, "lon": lon, "lat": lat, "course": round(st.cog_deg, 1),
                "heading": st.heading_deg, "second": second,
            }
        else:
            data = {
                "msg_type": 18, "mmsi": ship.mmsi, "speed": round(st.sog_knots, 1), "accuracy": 0,
                "lon": lon, "lat": lat, "course": round(st.cog_deg, 1),
                "heading": 511 if ship.ship_type == 36 else st.heading_deg, "second": second,
                "cs": 1, "display": 0, "dsc": 1, "band": 1, "msg22": 1,
            }
        self._emit(t_ms, pyais.encode_dict(data, talker_id="AI", sentence_type="VDM", radio_channel=channel), out)
        interval_ms = itu_interval_s(ship.ship_class, st.sog_knots, st.nav_status) * 1000.0
        nxt = t_ms + int(interval_ms * (1.0 + self.rng.uniform(-INTERVAL_JITTER, INTERVAL_JITTER)))
        if st.change_ms is not None and t_ms < st.change_ms < nxt:
            nxt = st.change_ms
        self._push(nxt, _POSITION, ship)

    def _static(self, ship: _Ship, t_ms: int, out: list[tuple[int, str]], part_b: bool = False) -> None:
        channel = "A" if self.rng.random() < 0.5 else "B"
        if ship.ship_class == "A":
            eta = datetime.fromtimestamp(t_ms / 1000 + 3600 * (6 + ship.mmsi % 40), tz=UTC)
            data: dict[str, Any] = {
                "msg_type": 5, "mmsi": ship.mmsi, "ais_version": 0, "imo": ship.imo, "callsign": ship.callsign,
                "shipname": ship.name, "ship_type": ship.ship_type, "to_bow": ship.to_bow_m,
                "to_stern": ship.to_stern_m, "to_port": ship.to_port_m, "to_starboard": ship.to_starboard_m,
                "epfd": 1, "month": eta.month, "day": eta.day, "hour": eta.hour, "minute": eta.minute,
                "draught": ship.draught_m, "destination": ship.destination, "dte": 0,
            }
            self.multipart_id = (self.multipart_id + 1) % 10
            sentences = pyais.encode_dict(data, talker_id="AI", sentence_type="VDM", radio_channel=channel,
                                          seq_id=self.multipart_id)
        elif not part_b:
            data = {"msg_type": 24, "mmsi": ship.mmsi, "partno": 0, "shipname": ship.name}
            sentences = pyais.encode_dict(data, talker_id="AI", sentence_type="VDM", radio_channel=channel)
            # part B follows within a few seconds
            self._push(t_ms + self.rng.randint(500, 8000), _STATIC_B, ship)
        else:
            data = {
                "msg_type": 24, "mmsi": ship.mmsi, "partno": 1, "ship_type": ship.ship_type, "vendorid": "SIM",
                "callsign": ship.callsign, "to_bow": ship.to_bow_m, "to_stern": ship.to_stern_m,
                "to_port": ship.to_port_m, "to_starboard": ship.to_starboard_m,
            }
            sentences = pyais.encode_dict(data, talker_id="AI", sentence_type="VDM", radio_channel=channel)
        self._emit(t_ms, sentences, out)
        if not part_b:
            self._push(t_ms + int(STATIC_INTERVAL_S * 1000), _STATIC, ship)

    def _leave(self, ship: _Ship, t_ms: int) -> None:
        """The ship has left the area (or weighed anchor): a new one of its kind comes."""
        ship.gone = True
        delay_ms = self.rng.randint(0, 120_000)
        self._push(t_ms + delay_ms, _SPAWN, (ship.kind, ship.ship_class))

    def run(self) -> Iterator[tuple[int, str]]:
        out: list[tuple[int, str]] = []
        heap = self.heap
        end_ms = self.end_ms
        while heap:
            t_ms, _, kind, payload = heapq.heappop(heap)
            if end_ms is not None and t_ms >= end_ms:
                return
            if kind == _LINE:
                yield t_ms, cast(str, payload)
                continue
            if kind == _SPAWN:
                ship_kind, ship_class = cast(tuple[str, str], payload)
                if ship_kind == "transit":   # a ship of the same class replaces it: the mix stays
                    new = self._transit(ship_class, t_ms, already_inside=False)
                else:
                    new = self._stationary(ship_class, ship_kind, t_ms, already_there=False)
                self._add(new, t_ms)
                continue
            ship: _Ship = payload  # type: ignore[assignment]
            if ship.gone:
                continue
            if ship.t_end_ms is not None and t_ms >= ship.t_end_ms:
                self._leave(ship, t_ms)
                continue
            if kind == _POSITION:
                self._position(ship, t_ms, out)
            else:
                self._static(ship, t_ms, out, part_b=kind == _STATIC_B)
            yield from out
            out.clear()


def _retalk(sentence: str, talker: str) -> str:
    """The same sentence from another talker, with its checksum fixed (payload unchanged)."""
    star = sentence.rindex("*")
    body = talker + sentence[3:star]
    return f"!{body}*{nmea_checksum(body):02X}"


def _check_bbox(area_bbox) -> tuple[float, float, float, float]:
    try:
        lon0, lat0, lon1, lat1 = (float(v) for v in area_bbox)
    except (TypeError, ValueError):
        raise InputError(
            f"area_bbox must be four numbers (lon_min, lat_min, lon_max, lat_max); got {area_bbox!r}"
        ) from None
    if not (-180 <= lon0 < lon1 <= 180 and -90 < lat0 < lat1 < 90):
        raise InputError(
            "area_bbox must be (lon_min, lat_min, lon_max, lat_max) in degrees with min < max; "
            f"got {area_bbox!r}"
        )
    return lon0, lat0, lon1, lat1


def simulate(
    area_bbox: tuple[float, float, float, float],
    *,
    ships: int = 30,
    seed: int = 1,
    start_ms: int,
    duration_s: float | None = None,
    duplicates: float = 0.0,
    garbage: float = 0.0,
    source: str = SOURCE,
) -> Iterator[tuple[int, str]]:
    """Synthetic AIS traffic for an area, as time-ordered NMEA lines with tag blocks.

    Parameters
    ----------
    area_bbox : (lon_min, lat_min, lon_max, lat_max)
        The area, in degrees. Every reported position lies inside it.
    ships : int, optional
        About how many ships are in the area at any time (default 30).
    seed : int, optional
        Random seed: the same seed and arguments give the same lines.
    start_ms : int
        Unix time in ms of the start of the traffic.
    duration_s : float or None, optional
        Length of the traffic in seconds; ``None`` (default) streams for ever.
    duplicates : float, optional
        Fraction in [0, 1] of messages heard a second time, 2-40 ms later, by
        another station (talker ``AB``, tag-block source ``deci-sim-2``).
    garbage : float, optional
        Probability in [0, 1] that a junk line (bad checksum, truncated
        sentence, another NMEA sentence, text, broken tag block) follows a
        sentence.
    source : str, optional
        The tag block's ``s:`` of original sentences (default ``deci-sim``).

    Yields
    ------
    (int, str)
        ``(time_ms, line)`` in non-decreasing time order, without line ending.
        ``time_ms`` is the exact (millisecond) time; the line's tag block
        carries it in whole seconds.

    Raises
    ------
    InputError
        For a malformed bbox or an out-of-range argument.
    """
    bbox = _check_bbox(area_bbox)
    if not isinstance(ships, int) or ships < 1:
        raise InputError(f"ships must be a whole number >= 1; got {ships!r}")
    for name, value in (("duplicates", duplicates), ("garbage", garbage)):
        if not 0.0 <= float(value) <= 1.0:
            raise InputError(f"{name} must be a fraction between 0 and 1; got {value!r}")
    if duration_s is not None and duration_s < 0:
        raise InputError(f"duration_s must be >= 0 or None (endless); got {duration_s!r}")
    start_ms = int(start_ms)
    end_ms = None if duration_s is None else start_ms + int(round(duration_s * 1000))
    traffic = _Traffic(bbox, ships, seed, start_ms, end_ms, float(duplicates), float(garbage), source)
    return traffic.run()
