"""Synthetic AIS traffic with the structure of a real port and strait, as NMEA lines.

:func:`simulate` makes a time-ordered stream of ``(time_ms, line)`` for a
bounding box. The traffic is built from the physical assumptions below, each
with its source or reasoning; none of them is fitted to a DECI value (the
point of the simulator is to see what the method gives on traffic shaped like
a real port, not to reproduce a number).

The area's geometry drives the layout. The bbox does not say where the coast
is, so the generator assumes one shore on the low side of the short axis (the
west side of a tall area, the south side of a wide one): a quay a quarter of
the way across, an anchorage between the quay and the lane, a traffic
separation scheme (TSS) along the long axis through the middle. The only
hand-placed data is the Strait of Messina's ferry route (Messina Rada San
Francesco - Villa San Giovanni), used when both terminals lie inside the
area; any other area gets a generic ferry route from its harbour across.

Assumptions
-----------
================================  ==========================================================
Reporting intervals (class A)      ITU-R M.1371-5 Annex 1 Table 1: at anchor or moored and
                                   SOG <= 3 kn 180 s; SOG <= 14 kn 10 s; <= 23 kn 6 s;
                                   above 2 s (the docs/method.md §5 table); jittered ±2 %. The
                                   rate follows the *reported* navigational status, so a
                                   moored ship whose status was left at 0 ("under way")
                                   reports every 10 s.
Reporting intervals (class B)      ITU-R M.1371-5 Table 2 (class B "CS"): SOG <= 2 kn
                                   180 s, faster 30 s.
Static data cadence                message 5 (class A) and message 24 A + B (class B)
                                   every 6 min (ITU-R M.1371-5 §4.3.4.3 / Table 5).
Wrong navigational status          10 % of moored or anchored class A ships report status 0
                                   ("under way using engine") while still: a round guess;
                                   wrong manual fields are common (Harati-Mokhtari et al.,
                                   J. Navigation 60(3), 2007).
GPS position noise                 σ = 3 m per axis on every fix, white between reports: 95 % of fixes
                                   within 7.3 m, about the GPS SPS performance standard's
                                   global 95 % horizontal accuracy (<= 7.8 m, US DoD GPS SPS
                                   PS 2008/2020); IEC 61108-1 asks <= 10 m (95 %).
SOG of still ships                 half of the receivers have a static-navigation filter and
                                   report 0.0 kn; the others report GNSS Doppler speed noise,
                                   Rayleigh with σ = 0.1 kn per axis, rounded to 0.1 kn,
                                   capped at 0.5 kn (typical Doppler velocity noise of a
                                   single-frequency receiver, about 0.05 m/s). COG of a still
                                   ship is noise (uniform); heading stays put.
Composition (share of ``ships``)   berthed 40 %, at anchor 12 %, through traffic in the TSS
                                   15 %, class B craft moored in the marina with AIS on 5 %,
                                   tugs one per 15 ships, pilot boats one (two from 40
                                   ships), plus ferries by timetable, ships arriving at or
                                   leaving berths and anchorage, and class B leisure craft
                                   (15 % at a summer weekday's peak). "Most ships berthed or
                                   at anchor" is the structure of any port area; the shares
                                   are round assumptions, not measurements.
Berth layout                       berths side by side along the quay, each the length of its
                                   design ship plus 10 % (at least 15 m) clearance, the usual
                                   berth-length rule of thumb of port planning (UNCTAD Port
                                   Development handbook, 1985); further rows 150 m inshore when
                                   the quay is full; design ship 90-300 m, a calling ship
                                   75-100 % of its berth's design length.
Berth occupancy                    stay lognormal, median 18 h (σ_ln 0.6): UNCTAD Review of
                                   Maritime Transport gives median port times of 0.7 d
                                   (container) to 2 d (dry bulk); idle gap between calls
                                   exponential, mean 5 h (occupancy ~0.8). Calls go on day and
                                   night (ports work round the clock).
Harbour manoeuvres                 arrival: lane -> pilot boarding point at 10 kn -> 6 kn
                                   with the pilot boat alongside (6 m off the hull) -> harbour
                                   mouth -> 3 kn -> last 80 m sideways at 0.4 kn; departures the same
                                   in reverse. One tug (ships up to 150 m) or two, alongside
                                   on the offshore side (8 m off the hull), from the harbour
                                   mouth to the berth (and back out); tugs wait rafted at
                                   their base 15 m apart, run at 8 kn; pilot boats at 13 kn.
Anchorage                          anchor spots on a grid, 900 m apart in a row and rows
                                   720 m apart, so that two swing circles never overlap;
                                   swing radius = half a length + 100-200 m of chain; the
                                   ship swings with the tide (semidiurnal, 12.42 h, ±90°);
                                   stay lognormal, median 18 h; arrive and leave via the lane.
Traffic separation scheme          two one-way lanes along the long axis, 700 m either side
                                   of the middle (less in small areas), right-hand traffic;
                                   ships within ±150 m of the lane axis (1 σ); a ship does not
                                   enter its lane closer than 1 nmi behind the one ahead
                                   (ships in file; COLREG Rule 10 sets the lanes, 1 nmi is the
                                   usual passage-plan safe distance); faster ones overtake.
                                   Port calls join and leave the lanes abeam the pilot point.
Speeds                             merchant ships 8-13.3 kn (65 %), 14.7-22.3 (28 %), 24-32
                                   (7 %); kept off the ITU thresholds so that speed noise
                                   (±0.2 kn) never flips the rate. 10 % of the through traffic
                                   is class B (fishing boats, yachts on passage) at 5-9 kn.
Ferries (Messina)                  Caronte & Tourist's pattern, rounded: departures from
                                   Messina every 20 min from 06:00 to 22:00 (Europe/Rome),
                                   every 40 min at night; each ferry leaves Villa San Giovanni
                                   40 min after it left Messina; 12.8 kn, last/first 350 m at
                                   4 kn; four ferries, each with its own slot; slots side by
                                   side 40 m apart (linkspans of a ro-ro terminal).
Ferries (other areas)              hourly from 06:00 to 22:00 local solar time across the
                                   area from the harbour (at most 20 km), same speeds and slots.
Day / night and week               class B leisure trips only from May to October (full from
                                   June to September; months shifted by six in the southern
                                   hemisphere), leaving between 09:00 and 16:00 local solar
                                   time for 1-5 h at 4-7 kn within 8 km of the marina (AIS
                                   on 2 min before, off 2 min after), twice as many on Saturdays and
                                   Sundays; through traffic ±15 % over the day (peak 14:00
                                   solar) and 10 % less on Sundays; local solar time is UTC +
                                   longitude / 15.
================================  ==========================================================

``ships`` therefore sets the scale of the port (berths, anchor spots, lane
traffic); the number of ships in the area varies around it over the day and
the season. Class A ships send position reports as message 1 (sometimes 3),
class B as message 18. Every sentence is encoded with pyais's encoder and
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

import bisect
import heapq
import math
import random
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, date, datetime, timedelta
from typing import Any, cast
from zoneinfo import ZoneInfo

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
THROUGH_CLASS_B_SHARE = 0.10
"""Share of class B (fishing boats, yachts on passage; 5-9 kn) in the through traffic."""

GPS_SIGMA_M = 3.0
"""Position noise of a fix, per axis (1 σ), metres."""
STILL_SOG_SIGMA_KNOTS = 0.1
"""Doppler speed noise of a still receiver, per axis (1 σ), knots."""
STILL_SOG_MAX_KNOTS = 0.5
"""Largest SOG a still ship reports."""
STATIC_FILTER_SHARE = 0.5
"""Share of receivers that report 0.0 kn when still."""
WRONG_STATUS_SHARE = 0.10
"""Share of moored or anchored class A ships that report status 0 while still."""

BERTHED_SHARE = 0.40
ANCHORED_SHARE = 0.12
THROUGH_SHARE = 0.15
MARINA_SHARE = 0.05
LEISURE_PEAK_SHARE = 0.15
SHIPS_PER_TUG = 15

BERTH_STAY_MEDIAN_H = 18.0
BERTH_STAY_SIGMA_LN = 0.6
BERTH_GAP_MEAN_H = 5.0
ANCHOR_STAY_MEDIAN_H = 18.0
BERTH_CLEARANCE = 0.10
BERTH_CLEARANCE_MIN_M = 15.0
BERTH_ROW_GAP_M = 150.0
FINAL_APPROACH_M = 80.0
FINAL_APPROACH_KNOTS = 0.4
HARBOUR_KNOTS = 3.0
PILOT_KNOTS = 6.0
APPROACH_KNOTS = 10.0
TUG_KNOTS = 8.0
TUG_OFF_HULL_M = 8.0
PILOT_OFF_HULL_M = 6.0
LANE_OFFSET_M = 700.0
LANE_SIGMA_M = 150.0
HEADWAY_M = 1852.0
TIDE_PERIOD_S = 12.42 * 3600
FERRY_KNOTS = 12.8
FERRY_SLOW_KNOTS = 4.0
FERRY_SLOW_M = 350.0
FERRY_SLOT_GAP_M = 40.0

MESSINA_TERMINALS = ((15.5640, 38.2050), (15.6355, 38.2175))
"""Messina Rada San Francesco and Villa San Giovanni (lon, lat), Caronte & Tourist's crossing."""
MESSINA_TZ = "Europe/Rome"

_METRES_PER_DEG_LAT = 111_194.92664455873  # sphere of 6 371 km
_MS_PER_KNOT = 1852.0 / 3600.0
_H_MS = 3_600_000
_DAY_MS = 86_400_000

_POSITION, _STATIC, _STATIC_B, _CALL, _LINE = range(5)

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


def _six(v: int) -> str:
    return chr(v + 48 if v < 40 else v + 56)


_ARMOR_12 = tuple(_six(v >> 6) + _six(v & 0x3F) for v in range(4096))


def _armor(value: int, n_bits: int) -> str:
    """ASCII-armoured AIS payload of the ``n_bits``-bit integer ``value`` (``n_bits`` divisible by 12)."""
    return "".join([_ARMOR_12[(value >> shift) & 0xFFF] for shift in range(n_bits - 12, -1, -12)])


def _bits(value: int, width: int) -> int:
    return value & ((1 << width) - 1)


def position_sentence(*, msg_type: int, mmsi: int, status: int, speed: float, lon: float, lat: float,
                      course: float, heading: int, second: int, accuracy: int, channel: str) -> str:
    """One ``!AIVDM`` sentence of a position report (message 1, 3 or 18), bit for bit what
    ``pyais.encode_dict`` makes of the same fields (the simulator's hot path; pyais is ~10x slower).

    Message 18 takes ``cs = dsc = band = msg22 = 1`` and ignores ``status``.
    """
    v = (msg_type << 2) << 30 | mmsi
    if msg_type == 18:
        v = v << 8
    else:
        v = ((v << 4) | status) << 8          # turn = 0
    v = (v << 10) | _bits(int(speed * 10.0), 10)
    v = (v << 1) | accuracy
    v = (v << 28) | _bits(round(float(lon) * 600000.0), 28)
    v = (v << 27) | _bits(round(float(lat) * 600000.0), 27)
    v = (v << 12) | _bits(int(course * 10.0), 12)
    v = (v << 9) | _bits(heading, 9)
    v = (v << 6) | second
    if msg_type == 18:
        # reserved 2, cs, display, dsc, band, msg22, assigned, raim, radio 20
        v = (((v << 2) << 7) | 0b1011100) << 20
    else:
        v = ((v << 2) | 3) << (3 + 1 + 19)   # maneuver (3 = not available, pyais's default), spare, raim, radio
    body = f"AIVDM,1,1,,{channel},{_armor(v, 168)},0"
    return f"!{body}*{nmea_checksum(body):02X}"


# ----------------------------------------------------------------------------- ships


@dataclass(slots=True)
class _Leg:
    """A piece of a track: straight from (x0, y0) at t0 to (x1, y1) at t1, or still (same point).

    A still leg with ``swing_m > 0`` is a ship at anchor swinging around (x0, y0).
    """

    t0_ms: int
    t1_ms: int
    x0_m: float
    y0_m: float
    x1_m: float
    y1_m: float
    status: int
    heading_deg: float = 0.0     # still legs: where the bow points
    swing_m: float = 0.0

    @property
    def still(self) -> bool:
        return self.x0_m == self.x1_m and self.y0_m == self.y1_m

    @property
    def sog_knots(self) -> float:
        dt_s = (self.t1_ms - self.t0_ms) / 1000.0
        if dt_s <= 0:
            return 0.0
        return math.hypot(self.x1_m - self.x0_m, self.y1_m - self.y0_m) / dt_s / _MS_PER_KNOT


@dataclass(slots=True)
class _Ship:
    mmsi: int
    ship_class: str        # "A" or "B"
    kind: str              # "berth", "anchor", "through", "ferry", "tug", "pilot", "marina", "leisure"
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
    length_m: float
    beam_m: float
    legs: list[_Leg] = field(default_factory=list)
    home: _Leg | None = None          # where it is when no leg covers the time (tugs at base, ferries laid up)
    t_end_ms: int | None = None       # stops transmitting (left the area, switched off)
    zero_sog_when_still: bool = True
    heading_bias_deg: float = 0.0
    tide_phase: float = 0.0
    eta_s: float = 0.0
    gen: int = 0
    gone: bool = False


@dataclass(slots=True)
class _State:
    x_m: float
    y_m: float
    sog_knots: float       # nominal (no noise)
    cog_deg: float
    heading_deg: float
    nav_status: int
    still: bool


def _course_deg(dx: float, dy: float) -> float:
    """Course (0 = north, clockwise) of a displacement in the local frame."""
    return math.degrees(math.atan2(dx, dy)) % 360.0


def _leg_at(ship: _Ship, t_ms: int) -> _Leg | None:
    for leg in ship.legs:
        if leg.t0_ms <= t_ms < leg.t1_ms:
            return leg
        if leg.t0_ms > t_ms:
            break
    return ship.home


def _state(ship: _Ship, t_ms: int) -> _State:
    """Where a ship is and what it would report at ``t_ms``, without noise."""
    leg = _leg_at(ship, t_ms)
    if leg is None:  # pragma: no cover - every ship has a home or legs covering its life
        leg = ship.legs[-1]
    if leg.still:
        if leg.swing_m > 0:
            a = leg.heading_deg + 90.0 * math.sin(2 * math.pi * t_ms / 1000.0 / TIDE_PERIOD_S + ship.tide_phase)
            ar = math.radians(a)
            # the ship lies down-current of its anchor, bow towards it
            x, y = leg.x0_m + leg.swing_m * math.sin(ar), leg.y0_m + leg.swing_m * math.cos(ar)
            return _State(x, y, 0.0, 0.0, (a + 180.0) % 360.0, leg.status, True)
        return _State(leg.x0_m, leg.y0_m, 0.0, 0.0, leg.heading_deg, leg.status, True)
    f = (t_ms - leg.t0_ms) / (leg.t1_ms - leg.t0_ms)
    dx, dy = leg.x1_m - leg.x0_m, leg.y1_m - leg.y0_m
    cog = _course_deg(dx, dy)
    return _State(leg.x0_m + f * dx, leg.y0_m + f * dy, leg.sog_knots, cog,
                  (cog + ship.heading_bias_deg) % 360.0, leg.status, False)


def _next_boundary(ship: _Ship, t_ms: int) -> int | None:
    for leg in ship.legs:
        if leg.t0_ms > t_ms:
            return leg.t0_ms
        if leg.t1_ms > t_ms:
            return leg.t1_ms
    return None


class _Route:
    """Builds consecutive legs from a start time and point."""

    def __init__(self, t_ms: int, x_m: float, y_m: float, status: int = 0) -> None:
        self.t_ms, self.x_m, self.y_m, self.status = t_ms, x_m, y_m, status
        self.legs: list[_Leg] = []

    def go(self, x_m: float, y_m: float, knots: float) -> _Route:
        dist = math.hypot(x_m - self.x_m, y_m - self.y_m)
        if dist < 0.5:
            return self
        dt = max(1000, int(dist / (knots * _MS_PER_KNOT) * 1000))
        self.legs.append(_Leg(self.t_ms, self.t_ms + dt, self.x_m, self.y_m, x_m, y_m, self.status))
        self.t_ms += dt
        self.x_m, self.y_m = x_m, y_m
        return self

    def stay(self, until_ms: int, status: int, heading_deg: float, swing_m: float = 0.0) -> _Route:
        if until_ms > self.t_ms:
            self.legs.append(_Leg(self.t_ms, until_ms, self.x_m, self.y_m, self.x_m, self.y_m, status,
                                  heading_deg, swing_m))
            self.t_ms = until_ms
        return self


@dataclass(slots=True)
class _Berth:
    x_m: float
    y_m: float
    design_length_m: float
    heading_deg: float


@dataclass(slots=True)
class _Lane:
    x0_m: float
    y0_m: float
    dx: float
    dy: float
    length_m: float
    entries: list[tuple[int, float]] = field(default_factory=list)   # (entry time, knots), by time


def _solar_offset_ms(lon_deg: float) -> int:
    return int(round(lon_deg / 15.0 * _H_MS))


class _Traffic:
    """The event-driven simulation behind :func:`simulate` (one instance per stream)."""

    def __init__(self, bbox: tuple[float, float, float, float], ships: int, seed: int, start_ms: int,
                 end_ms: int | None, duplicates: float, garbage: float, source: str) -> None:
        lon0, lat0, lon1, lat1 = bbox
        self.bbox = bbox
        self.rng = random.Random(seed)
        self.ships = ships
        self.start_ms = start_ms
        self.end_ms = end_ms
        self.duplicates = duplicates
        self.garbage = garbage
        self.source = source
        self.lat_c = (lat0 + lat1) / 2.0
        self.lon_c = (lon0 + lon1) / 2.0
        self.solar_ms = _solar_offset_ms(self.lon_c)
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
        self._static_cache: dict[tuple[int, int], list[tuple[str, str, str]]] = {}
        self._make_geography()
        self._populate()

    # ------------------------------------------------------------------ geography

    def _uv(self, u: float, v: float) -> tuple[float, float]:
        """Local (x, y) of a point given along (u) and across (v, from the shore out) the area."""
        return self.ua[0] * u + self.va[0] * v, self.ua[1] * u + self.va[1] * v

    def _make_geography(self) -> None:
        rng = self.rng
        w, h = self.xmax - self.xmin, self.ymax - self.ymin
        if w >= h:   # wide area: long axis east-west, shore on the south side
            self.ua, self.va = (1.0, 0.0), (0.0, 1.0)
            big_u, big_v = w, h
        else:        # tall area: long axis north-south, shore on the west side
            self.ua, self.va = (0.0, 1.0), (1.0, 0.0)
            big_u, big_v = h, w
        self.big_u, self.big_v = big_u, big_v
        self.v_quay = -big_v / 2 + 0.25 * big_v
        lane_off = min(LANE_OFFSET_M, 0.08 * big_v)
        self.lane_sigma_m = min(LANE_SIGMA_M, 0.3 * lane_off)
        # berths: enough for the berthed share at ~80 % occupancy
        stay_mean_h = BERTH_STAY_MEDIAN_H * math.exp(BERTH_STAY_SIGMA_LN**2 / 2)
        occupancy = stay_mean_h / (stay_mean_h + BERTH_GAP_MEAN_H)
        n_berths = max(1, round(BERTHED_SHARE * self.ships / occupancy))
        designs = [rng.uniform(90.0, 300.0) for _ in range(n_berths)]
        slots = [L + max(BERTH_CLEARANCE * L, BERTH_CLEARANCE_MIN_M) for L in designs]
        quay_len = 0.6 * big_u
        row_gap = min(BERTH_ROW_GAP_M, 0.04 * big_v)
        max_rows = max(1, int((self.v_quay - (-big_v / 2)) / max(row_gap, 1.0)))
        need_rows = math.ceil(sum(slots) / quay_len) if quay_len > 0 else 1
        squeeze = 1.0 if need_rows <= max_rows else max_rows * quay_len / sum(slots)
        self.berths: list[_Berth] = []
        row, s = 0, -quay_len / 2
        quay_heading = _course_deg(*self.ua)
        for L, slot in zip(designs, slots, strict=True):
            slot *= squeeze
            if s + slot > quay_len / 2 and s > -quay_len / 2:
                row, s = row + 1, -quay_len / 2
            x, y = self._uv(s + slot / 2, self.v_quay - row * row_gap)
            self.berths.append(_Berth(x, y, L, quay_heading))
            s += slot
        u_quay_end = quay_len / 2 if row > 0 else s
        self.quay_u_mid = (-quay_len / 2 + u_quay_end) / 2
        scale = min(1.0, big_v / 20_000.0)          # harbour features shrink in small areas
        self.mouth = self._uv(self.quay_u_mid, self.v_quay + max(30.0, 350.0 * scale))
        v_pilot = self.v_quay + 0.6 * ((-lane_off) - self.v_quay)
        self.pilot_point = self._uv(self.quay_u_mid, v_pilot)
        self.pilot_point_2 = self._uv(self.quay_u_mid, v_pilot - 0.4 * (v_pilot - self.v_quay) * 0.5)
        # tugs and pilot boats past the end of the quay, the marina before its start
        self.tug_base = self._uv(u_quay_end + max(10.0, 80.0 * scale), self.v_quay)
        self.pilot_base = self._uv(u_quay_end + max(15.0, 150.0 * scale), self.v_quay)
        self.marina_uv = (-quay_len / 2 - max(10.0, 150.0 * scale), self.v_quay)
        self.marina_mouth = self._uv(self.marina_uv[0], self.v_quay + max(20.0, 250.0 * scale))
        # the TSS: one lane each way, right-hand traffic, along the long axis
        self.lanes: list[_Lane] = []
        for sign in (1.0, -1.0):
            dx, dy = self.ua[0] * sign, self.ua[1] * sign
            right = (dy, -dx)
            px, py = lane_off * right[0], lane_off * right[1]
            span = self._clip(px, py, dx, dy)
            assert span is not None  # the middle of the area always crosses it
            s0, s1 = span
            self.lanes.append(_Lane(px + s0 * dx, py + s0 * dy, dx, dy, s1 - s0))
        # anchorage: a grid of spots beside the harbour mouth, between the quay and the pilot point
        n_spots = max(1, math.ceil(ANCHORED_SHARE * self.ships / 0.7))
        spacing = min(2 * (150.0 + 200.0 + 100.0), 0.05 * big_v)
        v_a = self.v_quay + 0.5 * (v_pilot - self.v_quay)
        u_a = self.quay_u_mid + min(0.2 * big_u, 6000.0)
        cols = max(1, math.ceil(math.sqrt(n_spots)))
        self.anchor_spots = [
            self._uv(u_a + (i % cols - (cols - 1) / 2) * spacing, v_a + (i // cols - (cols - 1) / 2) * spacing * 0.8)
            for i in range(n_spots)
        ]
        self.spot_free_ms = [0] * n_spots
        self._make_ferry_route()

    def _make_ferry_route(self) -> None:
        lon0, lat0, lon1, lat1 = self.bbox
        (alon, alat), (blon, blat) = MESSINA_TERMINALS
        margin = 0.005
        self.ferry_tz: ZoneInfo | None = None
        if all(lon0 + margin < lo < lon1 - margin and lat0 + margin < la < lat1 - margin
               for lo, la in MESSINA_TERMINALS):
            a, b = self.xy(alon, alat), self.xy(blon, blat)
            self.ferry_tz = ZoneInfo(MESSINA_TZ)
            self.ferry_headway_min, self.ferry_night_every = 20, 2
            n_ferries = 4
        else:
            a = self._uv(self.quay_u_mid - 0.15 * self.big_u, self.v_quay)
            dist = min(0.7 * self.big_v, 20_000.0)
            b = self._uv(self.quay_u_mid - 0.15 * self.big_u, self.v_quay + dist)
            self.ferry_headway_min, self.ferry_night_every = 60, 0
            n_ferries = 0
        if self.ships < 8:
            n_ferries = 0
        dx, dy = b[0] - a[0], b[1] - a[1]
        dist = math.hypot(dx, dy)
        ex, ey = dx / dist, dy / dist
        side = (ey, -ex)     # slots side by side across the crossing's direction
        self.ferry_a, self.ferry_b, self.ferry_dir = a, b, (ex, ey)
        self.ferry_side = side
        slow = min(FERRY_SLOW_M, 0.2 * dist)
        crossing_s = (dist - 2 * slow) / (FERRY_KNOTS * _MS_PER_KNOT) + 2 * slow / (FERRY_SLOW_KNOTS * _MS_PER_KNOT)
        if not n_ferries and self.ships >= 8:
            # enough ferries for the timetable with at least 12 minutes in each port
            n_ferries = max(1, math.ceil((2 * crossing_s + 2 * 720) / (self.ferry_headway_min * 60)))
        self.n_ferries = n_ferries
        self.ferry_crossing_ms = int(crossing_s * 1000)
        self.ferry_slow_m = slow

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

    def xy(self, lon: float, lat: float) -> tuple[float, float]:
        return (lon - self.lon_c) * self.m_per_deg_lon, (lat - self.lat_c) * _METRES_PER_DEG_LAT

    def lonlat(self, x_m: float, y_m: float) -> tuple[float, float]:
        return self.lon_c + x_m / self.m_per_deg_lon, self.lat_c + y_m / _METRES_PER_DEG_LAT

    # ------------------------------------------------------------------ time of day, season

    def _solar(self, t_ms: int) -> datetime:
        return datetime.fromtimestamp((t_ms + self.solar_ms) / 1000.0, tz=UTC)

    def _season(self, t_ms: int) -> float:
        """Leisure season factor: 1 in June-September, 0.5 in May and October, else 0."""
        month = self._solar(t_ms).month
        if self.lat_c < 0:
            month = (month + 5) % 12 + 1
        return 1.0 if 6 <= month <= 9 else 0.5 if month in (5, 10) else 0.0

    def _traffic_factor(self, t_ms: int) -> float:
        d = self._solar(t_ms)
        hour = d.hour + d.minute / 60.0
        f = 1.0 + 0.15 * math.cos(2 * math.pi * (hour - 14.0) / 24.0)
        return f * (0.9 if d.weekday() == 6 else 1.0)

    # ------------------------------------------------------------------ ship making

    def _new_mmsi(self, ship_class: str) -> int:
        mid = self.rng.choice(_MIDS_A if ship_class == "A" else _MIDS_B)
        if mid not in self.mid_bases:
            self.mid_bases[mid] = self.rng.randrange(1_000_000)
        k = self.mid_counters.get(mid, 0)
        self.mid_counters[mid] = k + 1
        # 7919 is prime, hence coprime to 10**6: a million distinct MMSIs per MID
        return mid * 1_000_000 + (self.mid_bases[mid] + k * 7919) % 1_000_000

    def _new_ship(self, ship_class: str, kind: str, length_m: float | None = None) -> _Ship:
        rng = self.rng
        if kind in ("marina", "leisure"):
            length = rng.uniform(6.0, 22.0)
            ship_type = rng.choice((36, 37, 37, 30))
        elif kind == "ferry":
            length = rng.uniform(100.0, 150.0) if self.ferry_tz else rng.uniform(80.0, 200.0)
            ship_type = rng.choice((60, 69))
        elif kind == "tug":
            length, ship_type = rng.uniform(25.0, 35.0), 52
        elif kind == "pilot":
            length, ship_type = rng.uniform(14.0, 20.0), 50
        else:
            ship_type = rng.choice((70, 70, 71, 79, 80, 80, 89, 60))
            length = length_m if length_m is not None else rng.uniform(90.0, 300.0)
        if ship_class == "B" and kind not in ("marina", "leisure"):
            length = rng.uniform(8.0, 22.0)
            ship_type = 30
        to_bow = max(1, round(length * rng.uniform(0.75, 0.9)))
        to_stern = max(1, round(length) - to_bow)
        beam = max(2, round(length / rng.uniform(5.5, 8.0)))
        to_port = min(63, max(1, beam // 2))
        name = f"{rng.choice(_NAME_WORDS_1)} {rng.choice(_NAME_WORDS_2)}"
        if rng.random() < 0.3:
            name += f" {rng.randint(1, 9)}"
        return _Ship(
            mmsi=self._new_mmsi(ship_class), ship_class=ship_class, kind=kind, name=name[:20],
            callsign="".join(rng.choice("ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789") for _ in range(rng.choice((4, 5, 6)))),
            imo=rng.randint(9_000_000, 9_899_999) if ship_class == "A" else 0,
            ship_type=ship_type, to_bow_m=min(511, to_bow), to_stern_m=min(511, to_stern), to_port_m=to_port,
            to_starboard_m=min(63, max(1, beam - to_port)),
            draught_m=round(rng.uniform(2.0, 14.0), 1) if ship_class == "A" else 0.0,
            destination=rng.choice(_DESTINATIONS), length_m=float(to_bow + to_stern), beam_m=float(beam),
            zero_sog_when_still=rng.random() < STATIC_FILTER_SHARE,
            heading_bias_deg=rng.uniform(-3.0, 3.0), tide_phase=rng.uniform(0, 2 * math.pi),
            eta_s=self.start_ms / 1000 + rng.uniform(6, 72) * 3600,
        )

    def _still_status(self, ship: _Ship, status: int) -> int:
        return 0 if ship.ship_class == "A" and self.rng.random() < WRONG_STATUS_SHARE else status

    def _cruise_knots(self) -> float:
        """A cruise speed away from the ITU thresholds (so noise never flips the rate)."""
        u = self.rng.random()
        if u < 0.65:
            return self.rng.uniform(8.0, 13.3)
        if u < 0.93:
            return self.rng.uniform(14.7, 22.3)
        return self.rng.uniform(24.0, 32.0)

    def _lane_point(self, lane: _Lane, s_m: float, off_m: float) -> tuple[float, float]:
        rx, ry = lane.dy, -lane.dx
        return lane.x0_m + s_m * lane.dx + off_m * rx, lane.y0_m + s_m * lane.dy + off_m * ry

    def _lane_s(self, lane: _Lane, x_m: float, y_m: float) -> float:
        return min(max((x_m - lane.x0_m) * lane.dx + (y_m - lane.y0_m) * lane.dy, 0.0), lane.length_m)

    def _enter_lane(self, lane: _Lane, t_ms: int, knots: float) -> tuple[int, float]:
        """Entry time of a ship joining ``lane`` at ``t_ms``: in file behind the one ahead.

        The ship ahead is the last one that entered at or before ``t_ms``; the new ship
        waits until it is ``HEADWAY_M`` ahead. Speeds are the ships' own: a faster ship
        overtakes further on, as it may in a real TSS.
        """
        entries = lane.entries
        i = bisect.bisect_right(entries, (t_ms, math.inf))
        if i > 0:
            lead_ms, lead_knots = entries[i - 1]
            t_ms = max(t_ms, lead_ms + int(HEADWAY_M / (lead_knots * _MS_PER_KNOT) * 1000))
        bisect.insort(entries, (t_ms, knots))
        if len(entries) > 64:
            del entries[:32]
        return t_ms, knots

    def _from_lane(self, t_ms: int, to_xy: tuple[float, float], status: int = 0) -> tuple[_Route, float]:
        """A route entering the area on a lane and leaving it at the point abeam ``to_xy``."""
        lane = self.rng.choice(self.lanes)
        knots = self._cruise_knots()
        t_ms, knots = self._enter_lane(lane, t_ms, knots)
        off = self.rng.gauss(0.0, self.lane_sigma_m)
        x0, y0 = self._lane_point(lane, 0.0, off)
        route = _Route(t_ms, x0, y0, status)
        s_turn = self._lane_s(lane, *to_xy)
        route.go(*self._lane_point(lane, s_turn, off), knots)
        return route, knots

    def _to_lane_exit(self, route: _Route, knots: float) -> None:
        lane = self.rng.choice(self.lanes)
        off = self.rng.gauss(0.0, self.lane_sigma_m)
        s = self._lane_s(lane, route.x_m, route.y_m)
        route.go(*self._lane_point(lane, s, off), APPROACH_KNOTS)
        route.go(*self._lane_point(lane, lane.length_m, off), knots)

    # ------------------------------------------------------------------ processes

    def _populate(self) -> None:
        rng = self.rng
        t = self.start_ms
        # service craft first, so that berth calls can book them
        self.tugs: list[_Ship] = []
        n_tugs = max(1, round(self.ships / SHIPS_PER_TUG)) if self.ships >= 6 else 0
        for i in range(n_tugs):
            tug = self._new_ship("A", "tug")
            x, y = self.tug_base[0] + self.va[0] * 15.0 * i, self.tug_base[1] + self.va[1] * 15.0 * i
            tug.home = _Leg(0, 0, x, y, x, y, self._still_status(tug, 5), _course_deg(*self.ua))
            self.tugs.append(tug)
            self._add(tug, t, already_there=True)
        self.pilots: list[_Ship] = []
        n_pilots = (2 if self.ships >= 40 else 1) if self.ships >= 8 else 0
        for i in range(n_pilots):
            boat = self._new_ship("A", "pilot")
            x, y = self.pilot_base[0] + self.va[0] * 10.0 * i, self.pilot_base[1] + self.va[1] * 10.0 * i
            boat.home = _Leg(0, 0, x, y, x, y, self._still_status(boat, 5), _course_deg(*self.ua))
            self.pilots.append(boat)
            self._add(boat, t, already_there=True)
        # berths: occupied now with the occupancy's probability, else the next call is on its way
        stay_mean_h = BERTH_STAY_MEDIAN_H * math.exp(BERTH_STAY_SIGMA_LN**2 / 2)
        occupancy = stay_mean_h / (stay_mean_h + BERTH_GAP_MEAN_H)
        for berth in self.berths:
            if rng.random() < occupancy:
                self._berth_call(berth, t, arrived_ms=t - int(rng.random() * stay_mean_h * _H_MS))
            else:   # the next ship is on its way: it enters the area up to its lead time before berthing
                lead_ms = int(max(la.length_m for la in self.lanes) / 2 / (12.0 * _MS_PER_KNOT) * 1000)
                self._berth_call(berth, t + int(rng.expovariate(1.0) * BERTH_GAP_MEAN_H * _H_MS) - lead_ms)
        # anchorage
        for i, _ in enumerate(self.anchor_spots):
            if rng.random() < 0.7:
                self._anchor_call(t, spot=i, arrived_ms=t - int(rng.random() * ANCHOR_STAY_MEDIAN_H * _H_MS))
        self._push(t + self._anchor_gap_ms(), _CALL, self._anchor_arrival)
        # marina: class B craft with AIS left on
        self.marina_slots = max(4, round(self.ships * (MARINA_SHARE + LEISURE_PEAK_SHARE) * 2))
        self.marina_next = 0
        for _ in range(round(self.ships * MARINA_SHARE)):
            boat = self._new_ship("B", "marina")
            x, y = self._marina_slot()
            boat.home = _Leg(0, 0, x, y, x, y, 15, _course_deg(*self.va))
            self._add(boat, t, already_there=True)
        # through traffic: warm up the lanes so that they are full at the start
        longest_ms = int(max(la.length_m for la in self.lanes) / (8.0 * _MS_PER_KNOT) * 1000)
        self.through_rate_per_ms = 0.0
        if self.ships >= 2:
            mean_ms = sum(la.length_m for la in self.lanes) / len(self.lanes) / (14.0 * _MS_PER_KNOT) * 1000
            self.through_rate_per_ms = THROUGH_SHARE * self.ships / mean_ms   # both directions together
            tw = t - longest_ms
            while True:
                tw += self._through_gap_ms()
                if tw >= t:
                    break
                self._through_ship(tw)
            self._push(tw, _CALL, self._through_arrival)
        # ferries and leisure craft
        for i in range(self.n_ferries):
            ferry = self._new_ship("A", "ferry")
            ax, ay = self._ferry_slot(self.ferry_a, i)
            ferry.home = _Leg(0, 0, ax, ay, ax, ay, 5, _course_deg(*self.ferry_dir))
            ferry.heading_bias_deg = self.rng.uniform(-2.0, 2.0)
            self._add(ferry, t, already_there=True)
            self._plan_ferry(ferry, i, t - 2 * _H_MS)
        self._plan_leisure_day(t)

    # -- berths

    def _stay_ms(self, median_h: float) -> int:
        return int(median_h * math.exp(self.rng.gauss(0.0, BERTH_STAY_SIGMA_LN)) * _H_MS)

    def _berth_call(self, berth: _Berth, entry_ms: int, arrived_ms: int | None = None) -> None:
        """One ship's call at ``berth``: arrival from a lane (entering at ``entry_ms``) or already
        alongside since ``arrived_ms``; the stay; the departure; then the next call is planned."""
        rng = self.rng
        ship = self._new_ship("A", "berth", berth.design_length_m * rng.uniform(0.75, 1.0))
        bx, by = berth.x_m, berth.y_m
        off_x, off_y = bx + self.va[0] * FINAL_APPROACH_M, by + self.va[1] * FINAL_APPROACH_M
        moored = self._still_status(ship, 5)
        arrival: tuple[int, int] | None = None
        if arrived_ms is None:
            route, _ = self._from_lane(entry_ms, self.pilot_point)
            t_mouth = self._approach(route, off_x, off_y, bx, by)
            arrival = (t_mouth, route.t_ms + 120_000)
        else:
            route = _Route(arrived_ms, bx, by)
        departure_ms = max(route.t_ms + self._stay_ms(BERTH_STAY_MEDIAN_H), self.start_ms + 60_000)
        route.stay(departure_ms, moored, berth.heading_deg)
        # departure: sideways off the berth, out of the harbour with the tugs, pilot off, to a lane
        route.status = 0
        route.go(off_x, off_y, FINAL_APPROACH_KNOTS)
        t_off = route.t_ms
        route.go(*self.mouth, HARBOUR_KNOTS)
        t_mouth_out = route.t_ms
        route.go(*self.pilot_point_2, PILOT_KNOTS).go(*self.pilot_point, PILOT_KNOTS)
        self._to_lane_exit(route, self._cruise_knots())
        ship.legs, ship.t_end_ms = route.legs, route.t_ms
        if arrival is not None:
            self._book_tugs(ship, *arrival)
        self._book_tugs(ship, departure_ms - 120_000, t_mouth_out)
        self._book_pilot(ship)
        self._add(ship, ship.legs[0].t0_ms, already_there=ship.legs[0].t0_ms <= self.start_ms)
        # the next call: the berth is free once this ship is off it, plus an idle gap
        next_berthing = t_off + int(rng.expovariate(1.0) * BERTH_GAP_MEAN_H * _H_MS)
        lead_ms = int(max(la.length_m for la in self.lanes) / 2 / (12.0 * _MS_PER_KNOT) * 1000) + 45 * 60_000
        self._push(max(departure_ms, next_berthing - lead_ms), _CALL,
                   lambda t, b=berth: self._berth_call(b, t))

    def _approach(self, route: _Route, off_x: float, off_y: float, bx: float, by: float) -> int:
        """Pilot point, harbour mouth, sideways to the berth; returns when the tugs take over."""
        route.go(*self.pilot_point, APPROACH_KNOTS).go(*self.pilot_point_2, PILOT_KNOTS)
        route.go(*self.mouth, PILOT_KNOTS)
        t_mouth = route.t_ms
        route.go(off_x, off_y, HARBOUR_KNOTS).go(bx, by, FINAL_APPROACH_KNOTS)
        return t_mouth

    def _escort(self, helper: _Ship, ship: _Ship, t0_ms: int, t1_ms: int,
                off: tuple[float, float], home: _Leg, knots: float) -> bool:
        """Book ``helper`` to run alongside ``ship`` from t0 to t1 at offset ``off`` (metres, fixed)."""
        pieces = [leg for leg in ship.legs if leg.t1_ms > t0_ms and leg.t0_ms < t1_ms]
        if not pieces:
            return False
        def at(t: int) -> tuple[float, float]:
            for leg in pieces:
                if leg.t0_ms <= t <= leg.t1_ms:
                    f = 0.0 if leg.t1_ms == leg.t0_ms else (t - leg.t0_ms) / (leg.t1_ms - leg.t0_ms)
                    return (leg.x0_m + f * (leg.x1_m - leg.x0_m) + off[0], leg.y0_m + f * (leg.y1_m - leg.y0_m) + off[1])
            last = pieces[-1] if t > pieces[-1].t1_ms else pieces[0]
            return last.x1_m + off[0], last.y1_m + off[1]
        t0_ms = max(t0_ms, pieces[0].t0_ms)
        t1_ms = min(t1_ms, pieces[-1].t1_ms)
        sx, sy = at(t0_ms)
        out_ms = int(math.hypot(sx - home.x0_m, sy - home.y0_m) / (knots * _MS_PER_KNOT) * 1000) + 1000
        ex, ey = at(t1_ms)
        back_ms = int(math.hypot(ex - home.x0_m, ey - home.y0_m) / (knots * _MS_PER_KNOT) * 1000) + 1000
        busy0, busy1 = t0_ms - out_ms - 60_000, t1_ms + back_ms + 60_000
        if busy0 < self.start_ms and t1_ms > self.start_ms:
            return False        # the job would have begun before the traffic: skip it
        if any(leg.t1_ms > busy0 and leg.t0_ms < busy1 for leg in helper.legs):
            return False
        new = [_Leg(t0_ms - out_ms, t0_ms, home.x0_m, home.y0_m, sx, sy, 0)]
        times = sorted({t0_ms, t1_ms, *(leg.t0_ms for leg in pieces if t0_ms < leg.t0_ms < t1_ms)})
        for a, b in zip(times, times[1:], strict=False):
            (ax, ay), (bx, by) = at(a), at(b)
            heading = ship.heading_bias_deg
            for leg in pieces:
                if leg.t0_ms <= a < leg.t1_ms:
                    heading = leg.heading_deg if leg.still else _course_deg(leg.x1_m - leg.x0_m, leg.y1_m - leg.y0_m)
            new.append(_Leg(a, b, ax, ay, bx, by, 0, heading))
        new.append(_Leg(t1_ms, t1_ms + back_ms, ex, ey, home.x0_m, home.y0_m, 0))
        helper.legs = sorted([*helper.legs, *new], key=lambda leg: leg.t0_ms)
        return True

    def _book_tugs(self, ship: _Ship, t0_ms: int, t1_ms: int) -> None:
        """One tug (two for ships over 150 m) alongside, offshore side, from t0 to t1."""
        need = 2 if ship.length_m > 150 else 1
        for tug in self.tugs:
            if need == 0:
                break
            side = TUG_OFF_HULL_M + ship.beam_m / 2 + tug.beam_m / 2
            along = (ship.length_m / 4) * (1 if need == 2 else -1)
            off = (self.va[0] * side + self.ua[0] * along, self.va[1] * side + self.ua[1] * along)
            assert tug.home is not None
            if self._escort(tug, ship, t0_ms, t1_ms, off, tug.home, TUG_KNOTS):
                need -= 1

    def _book_pilot(self, ship: _Ship) -> None:
        """The pilot boat runs alongside while the ship passes between the two pilot points."""
        ends = {self.pilot_point, self.pilot_point_2}
        side = -(PILOT_OFF_HULL_M + ship.beam_m / 2 + 2.5)
        off = (self.va[0] * side, self.va[1] * side)
        for leg in ship.legs:
            if {(leg.x0_m, leg.y0_m), (leg.x1_m, leg.y1_m)} == ends:
                for boat in self.pilots:
                    assert boat.home is not None
                    if self._escort(boat, ship, leg.t0_ms, leg.t1_ms, off, boat.home, 13.0):
                        break

    # -- anchorage

    def _anchor_gap_ms(self) -> int:
        rate_per_h = ANCHORED_SHARE * self.ships / (ANCHOR_STAY_MEDIAN_H * math.exp(BERTH_STAY_SIGMA_LN**2 / 2))
        return int(self.rng.expovariate(max(rate_per_h, 1e-6)) * _H_MS)

    def _anchor_arrival(self, t_ms: int) -> None:
        free = [i for i, f in enumerate(self.spot_free_ms) if f <= t_ms]
        if free:
            self._anchor_call(t_ms, spot=self.rng.choice(free))
        self._push(t_ms + self._anchor_gap_ms(), _CALL, self._anchor_arrival)

    def _anchor_call(self, t_ms: int, spot: int, arrived_ms: int | None = None) -> None:
        rng = self.rng
        ship = self._new_ship("A", "anchor")
        ax, ay = self.anchor_spots[spot]
        swing = min(ship.length_m / 2 + rng.uniform(100.0, 200.0), 0.02 * self.big_v)
        status = self._still_status(ship, 1)
        wind_deg = rng.uniform(0, 360)
        if arrived_ms is None:
            route, _ = self._from_lane(t_ms, (ax, ay))
            route.go(ax, ay, APPROACH_KNOTS)
            stay_from = route.t_ms
        else:
            route = _Route(arrived_ms, ax, ay)
            stay_from = arrived_ms
        leave_ms = max(stay_from + self._stay_ms(ANCHOR_STAY_MEDIAN_H), self.start_ms + 60_000)
        route.stay(leave_ms, status, wind_deg, swing)
        route.status = 0
        self._to_lane_exit(route, self._cruise_knots())
        ship.legs, ship.t_end_ms = route.legs, route.t_ms
        self.spot_free_ms[spot] = leave_ms + 600_000
        self._add(ship, ship.legs[0].t0_ms, already_there=arrived_ms is not None)

    # -- through traffic

    def _through_gap_ms(self) -> int:
        return max(1, int(self.rng.expovariate(self.through_rate_per_ms * 1.15)))

    def _through_arrival(self, t_ms: int) -> None:
        # thinning: the rate follows the time of day and the day of the week (max factor 1.15)
        if self.rng.random() < self._traffic_factor(t_ms) / 1.15:
            self._through_ship(t_ms)
        self._push(t_ms + self._through_gap_ms(), _CALL, self._through_arrival)

    def _through_ship(self, t_ms: int) -> None:
        ship = self._new_ship("B" if self.rng.random() < THROUGH_CLASS_B_SHARE else "A", "through")
        lane = self.rng.choice(self.lanes)
        t_ms, knots = self._enter_lane(lane, t_ms, self._cruise_knots() if ship.ship_class == "A"
                                       else self.rng.uniform(5.0, 9.0))
        off = self.rng.gauss(0.0, self.lane_sigma_m)
        route = _Route(t_ms, *self._lane_point(lane, 0.0, off))
        route.go(*self._lane_point(lane, lane.length_m, off), knots)
        ship.legs, ship.t_end_ms = route.legs, route.t_ms
        if ship.t_end_ms > self.start_ms:
            self._add(ship, max(t_ms, self.start_ms), already_there=t_ms < self.start_ms)

    # -- ferries

    def _ferry_slot(self, terminal: tuple[float, float], i: int) -> tuple[float, float]:
        k = i - (self.n_ferries - 1) / 2
        return terminal[0] + self.ferry_side[0] * FERRY_SLOT_GAP_M * k, terminal[1] + self.ferry_side[1] * FERRY_SLOT_GAP_M * k

    def ferry_departures(self, day: date, ferry: int) -> list[int]:
        """Departure times (unix ms) from the first terminal of ``ferry`` on a local ``day``."""
        per_day = 24 * 60 // self.ferry_headway_min
        out = []
        for j in range(per_day):
            if j % self.n_ferries != ferry:
                continue
            minutes = j * self.ferry_headway_min
            hour = minutes // 60
            day_service = 6 <= hour < 22
            if not day_service and not (self.ferry_night_every and j % self.ferry_night_every == 0):
                continue
            local = datetime(day.year, day.month, day.day, hour, minutes % 60)
            if self.ferry_tz is not None:
                t = local.replace(tzinfo=self.ferry_tz).timestamp() * 1000
            else:
                t = local.replace(tzinfo=UTC).timestamp() * 1000 - self.solar_ms
            out.append(int(t))
        return out

    def _local_day(self, t_ms: int) -> date:
        if self.ferry_tz is not None:
            return datetime.fromtimestamp(t_ms / 1000, tz=self.ferry_tz).date()
        return self._solar(t_ms).date()

    def _plan_ferry(self, ferry: _Ship, i: int, t_ms: int) -> None:
        """Append the ferry's crossings of the local day of ``t_ms``; plan the next day then."""
        day = self._local_day(t_ms)
        assert ferry.home is not None
        ferry.legs = [leg for leg in ferry.legs if leg.t1_ms > t_ms - _H_MS]
        ax, ay = self._ferry_slot(self.ferry_a, i)
        bx, by = self._ferry_slot(self.ferry_b, i)
        ex, ey = self.ferry_dir
        slow = self.ferry_slow_m
        dwell_b = max(12 * 60_000, self.ferry_headway_min * 60_000 * self.n_ferries // 2 - self.ferry_crossing_ms)
        heading_b = _course_deg(-ex, -ey)
        for dep in self.ferry_departures(day, i):
            r = _Route(dep, ax, ay)
            r.go(ax + ex * slow, ay + ey * slow, FERRY_SLOW_KNOTS)
            r.go(bx - ex * slow, by - ey * slow, FERRY_KNOTS).go(bx, by, FERRY_SLOW_KNOTS)
            r.stay(dep + self.ferry_crossing_ms + dwell_b, 5, heading_b)
            r.go(bx - ex * slow, by - ey * slow, FERRY_SLOW_KNOTS)
            r.go(ax + ex * slow, ay + ey * slow, FERRY_KNOTS).go(ax, ay, FERRY_SLOW_KNOTS)
            ferry.legs.extend(r.legs)
        next_day = datetime(day.year, day.month, day.day) + timedelta(days=1)
        if self.ferry_tz is not None:
            next_ms = int(next_day.replace(tzinfo=self.ferry_tz).timestamp() * 1000)
        else:
            next_ms = int(next_day.replace(tzinfo=UTC).timestamp() * 1000) - self.solar_ms
        self._push(max(next_ms - _H_MS, t_ms + 1), _CALL, lambda t, f=ferry, k=i, n=next_ms: self._plan_ferry(f, k, n))

    # -- leisure craft

    def _marina_slot(self) -> tuple[float, float]:
        k = self.marina_next % self.marina_slots
        self.marina_next += 1
        row, col = divmod(k, 20)
        return self._uv(self.marina_uv[0] - col * 8.0, self.marina_uv[1] - row * 30.0)

    def _plan_leisure_day(self, t_ms: int) -> None:
        """Plan the leisure trips of the solar day of ``t_ms``; at its end plan the next."""
        d = self._solar(t_ms).date()
        day0 = int(datetime(d.year, d.month, d.day, tzinfo=UTC).timestamp() * 1000) - self.solar_ms
        season = self._season(day0 + 12 * _H_MS)
        weekend = 2.0 if d.weekday() >= 5 else 1.0
        mean_trip_h = 3.0
        expected = season * weekend * LEISURE_PEAK_SHARE * self.ships * 7.0 / mean_trip_h
        n = self._poisson(expected)
        for _ in range(n):
            dep = day0 + int(self.rng.uniform(9.0, 16.0) * _H_MS)
            self._leisure_trip(dep, self.rng.uniform(1.0, 5.0))
        nxt = day0 + _DAY_MS
        self._push(max(nxt, t_ms + 1), _CALL, self._plan_leisure_day)

    def _poisson(self, lam: float) -> int:
        if lam <= 0:
            return 0
        if lam > 50:
            return max(0, round(self.rng.gauss(lam, math.sqrt(lam))))
        limit, k, p = math.exp(-lam), 0, 1.0
        while True:
            p *= self.rng.random()
            if p <= limit:
                return k
            k += 1

    def _leisure_trip(self, dep_ms: int, hours: float) -> None:
        rng = self.rng
        boat = self._new_ship("B", "leisure")
        sx, sy = self._marina_slot()
        route = _Route(dep_ms - 120_000, sx, sy).stay(dep_ms, 15, _course_deg(*self.va))
        route.go(*self.marina_mouth, HARBOUR_KNOTS)
        knots = rng.uniform(4.0, 7.0)
        radius = min(8000.0, 0.3 * self.big_v)
        back_ms = dep_ms + int(hours * _H_MS)
        mx, my = self.marina_mouth
        while route.t_ms < back_ms - int(radius / (knots * _MS_PER_KNOT) * 1000):
            a = rng.uniform(0, 2 * math.pi)
            r = radius * math.sqrt(rng.random())
            x, y = mx + r * math.cos(a), my + r * math.sin(a)
            u = x * self.ua[0] + y * self.ua[1]
            v = x * self.va[0] + y * self.va[1]
            v = max(v, self.v_quay + 50.0)     # stay off the shore side of the quay
            x, y = self._uv(u, v)
            x, y = min(max(x, self.xmin), self.xmax), min(max(y, self.ymin), self.ymax)
            route.go(x, y, knots)
        route.go(mx, my, knots).go(sx, sy, HARBOUR_KNOTS)
        route.stay(route.t_ms + 120_000, 15, _course_deg(*self.va))
        boat.legs, boat.t_end_ms = route.legs, route.t_ms
        if boat.t_end_ms > self.start_ms:
            self._add(boat, boat.legs[0].t0_ms, already_there=boat.legs[0].t0_ms < self.start_ms, switched_on=True)

    # ------------------------------------------------------------------ scheduling

    def _add(self, ship: _Ship, t_ms: int, *, already_there: bool, switched_on: bool = False) -> None:
        """Schedule a ship's first position report and first static report.

        A ship already in the area at the start, or entering it, reports within its
        interval; one whose AIS is ``switched_on`` at ``t_ms`` reports within 5 s.
        """
        t_ms = max(t_ms, self.start_ms)
        within = 5_000 if switched_on else None
        if already_there or t_ms == self.start_ms:
            self._first_reports(ship, t_ms, within)
        else:
            self._push(t_ms, _CALL, lambda t, s=ship, w=within: self._first_reports(s, t, w))

    def _first_reports(self, ship: _Ship, t_ms: int, within_ms: int | None) -> None:
        st = _state(ship, t_ms)
        interval_ms = int(itu_interval_s(ship.ship_class, st.sog_knots, st.nav_status) * 1000)
        ship.gen += 1
        self._push(t_ms + self.rng.randrange(max(1, within_ms or interval_ms)), _POSITION, (ship, ship.gen))
        self._push(t_ms + self.rng.randrange(within_ms or int(STATIC_INTERVAL_S * 1000)), _STATIC, ship)

    def _push(self, t_ms: int, kind: int, payload: object) -> None:
        self.seq += 1
        heapq.heappush(self.heap, (t_ms, self.seq, kind, payload))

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

    def _interval_ms(self, ship: _Ship, st: _State) -> float:
        return itu_interval_s(ship.ship_class, st.sog_knots, st.nav_status) * 1000.0

    def _position(self, ship: _Ship, t_ms: int, out: list[tuple[int, str]]) -> None:
        rng = self.rng
        if len(ship.legs) > 8 and ship.legs[1].t1_ms < t_ms:
            ship.legs = [leg for leg in ship.legs if leg.t1_ms >= t_ms]
        st = _state(ship, t_ms)
        # GPS noise on every fix; berths and swinging circles of tiny areas could reach past the edge
        x_m = min(max(st.x_m + rng.gauss(0.0, GPS_SIGMA_M), self.xmin), self.xmax)
        y_m = min(max(st.y_m + rng.gauss(0.0, GPS_SIGMA_M), self.ymin), self.ymax)
        lon, lat = self.lonlat(x_m, y_m)
        if st.still:
            if ship.zero_sog_when_still:
                sog = 0.0
            else:
                sog = min(STILL_SOG_MAX_KNOTS, math.hypot(rng.gauss(0.0, STILL_SOG_SIGMA_KNOTS),
                                                          rng.gauss(0.0, STILL_SOG_SIGMA_KNOTS)))
            cog = rng.uniform(0.0, 359.9)
            heading = round(st.heading_deg + rng.gauss(0.0, 0.5)) % 360
        else:
            sog = max(0.1, st.sog_knots + rng.uniform(-0.2, 0.2))
            cog = (st.cog_deg + rng.uniform(-0.8, 0.8)) % 360.0
            heading = round(st.heading_deg + rng.uniform(-1.0, 1.0)) % 360
        second = (t_ms // 1000) % 60
        channel = "A" if rng.random() < 0.5 else "B"
        if ship.ship_class == "A":
            sentence = position_sentence(
                msg_type=3 if rng.random() < 0.1 else 1, mmsi=ship.mmsi, status=st.nav_status,
                speed=round(sog, 1), lon=lon, lat=lat, course=round(cog, 1), heading=heading, second=second,
                accuracy=1, channel=channel)
        else:
            sentence = position_sentence(
                msg_type=18, mmsi=ship.mmsi, status=0, speed=round(sog, 1), lon=lon, lat=lat,
                course=round(cog, 1), heading=511 if ship.ship_type == 36 else heading, second=second,
                accuracy=0, channel=channel)
        self._emit(t_ms, [sentence], out)
        interval_ms = self._interval_ms(ship, st)
        nxt = t_ms + int(interval_ms * (1.0 + rng.uniform(-INTERVAL_JITTER, INTERVAL_JITTER)))
        # the rate changes as soon as the ship's regime does (starts moving, berths, anchors)
        b = _next_boundary(ship, t_ms)
        while b is not None and b < nxt:
            if self._interval_ms(ship, _state(ship, b)) != interval_ms:
                nxt = b
                break
            b = _next_boundary(ship, b)
        if ship.t_end_ms is not None and nxt >= ship.t_end_ms:
            ship.gone = True
            return
        self._push(nxt, _POSITION, (ship, ship.gen))

    def _static_parts(self, ship: _Ship, part: int) -> list[tuple[str, str, str]]:
        """(count, index, payload,fill) of the static message's sentences, encoded once per ship."""
        key = (ship.mmsi, part)
        parts = self._static_cache.get(key)
        if parts is not None:
            return parts
        if ship.ship_class == "A":
            eta = datetime.fromtimestamp(ship.eta_s, tz=UTC)
            data: dict[str, Any] = {
                "msg_type": 5, "mmsi": ship.mmsi, "ais_version": 0, "imo": ship.imo, "callsign": ship.callsign,
                "shipname": ship.name, "ship_type": ship.ship_type, "to_bow": ship.to_bow_m,
                "to_stern": ship.to_stern_m, "to_port": ship.to_port_m, "to_starboard": ship.to_starboard_m,
                "epfd": 1, "month": eta.month, "day": eta.day, "hour": eta.hour, "minute": eta.minute,
                "draught": ship.draught_m, "destination": ship.destination, "dte": 0,
            }
        elif part == 0:
            data = {"msg_type": 24, "mmsi": ship.mmsi, "partno": 0, "shipname": ship.name}
        else:
            data = {
                "msg_type": 24, "mmsi": ship.mmsi, "partno": 1, "ship_type": ship.ship_type, "vendorid": "SIM",
                "callsign": ship.callsign, "to_bow": ship.to_bow_m, "to_stern": ship.to_stern_m,
                "to_port": ship.to_port_m, "to_starboard": ship.to_starboard_m,
            }
        parts = []
        for sentence in pyais.encode_dict(data, talker_id="AI", sentence_type="VDM", radio_channel="A", seq_id=0):
            fields = sentence[: sentence.rindex("*")].split(",")
            parts.append((fields[1], fields[2], f"{fields[5]},{fields[6]}"))
        if len(self._static_cache) > 4096:
            self._static_cache.clear()
        self._static_cache[key] = parts
        return parts

    def _static(self, ship: _Ship, t_ms: int, out: list[tuple[int, str]], part_b: bool = False) -> None:
        channel = "A" if self.rng.random() < 0.5 else "B"
        parts = self._static_parts(ship, 1 if part_b else 0)
        seq = ""
        if len(parts) > 1:
            self.multipart_id = (self.multipart_id + 1) % 10
            seq = str(self.multipart_id)
        sentences = []
        for count, index, payload in parts:
            body = f"AIVDM,{count},{index},{seq},{channel},{payload}"
            sentences.append(f"!{body}*{nmea_checksum(body):02X}")
        if ship.ship_class == "B" and not part_b:
            # part B follows within a few seconds
            self._push(t_ms + self.rng.randint(500, 8000), _STATIC_B, ship)
        self._emit(t_ms, sentences, out)
        if not part_b:
            self._push(t_ms + int(STATIC_INTERVAL_S * 1000), _STATIC, ship)

    def run(self) -> Iterator[tuple[int, str]]:
        out: list[tuple[int, str]] = []
        heap = self.heap
        end_ms = self.end_ms
        start_ms = self.start_ms
        while heap:
            t_ms, _, kind, payload = heapq.heappop(heap)
            if end_ms is not None and t_ms >= end_ms:
                return
            if kind == _LINE:
                yield t_ms, cast(str, payload)
                continue
            if kind == _CALL:
                cast(Callable[[int], None], payload)(t_ms)
                continue
            if kind == _POSITION:
                ship, gen = cast(tuple[_Ship, int], payload)
                if ship.gone or gen != ship.gen:
                    continue
                self._position(ship, max(t_ms, start_ms), out)
            else:
                ship = cast(_Ship, payload)
                if ship.gone:
                    continue
                self._static(ship, max(t_ms, start_ms), out, part_b=kind == _STATIC_B)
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
        The scale of the port (default 30): berths, anchor spots and lane
        traffic are sized so that about this many ships are in the area on
        average; the count varies with the time of day and the season (see the
        module's assumptions).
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
