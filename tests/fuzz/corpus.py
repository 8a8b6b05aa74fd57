"""Valid inputs to start from, made by the project's simulator and pyais's encoder (never copied corpora).

Everything is built once per process and cached: a few minutes of simulated
traffic (tag-blocked sentences, multipart type 5 and 24 messages, duplicates
by a second station), sentences of the other message types from pyais's
encoder (19, 27, 4, 9, 21 and out-of-range values), and the simulated
positions decoded back into rows for the export formats.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

import pyais

from ingest.nmea import NmeaDecoder
from ingest.simulate import simulate

BBOX = (14.0, 37.0, 15.5, 38.5)
START_MS = 1_700_000_000_000
SIM_SECONDS = 900


@dataclass(frozen=True)
class Message:
    """One AIS message as the sentences that carry it (one, or the fragments of a multipart)."""

    sentences: tuple[str, ...]
    time_ms: int


def _strip_tag(line: str) -> str:
    if line.startswith("\\"):
        end = line.find("\\", 1)
        return line[end + 1 :]
    return line


@functools.cache
def simulated_lines() -> tuple[tuple[int, str], ...]:
    """``(time_ms, line)`` of simulated traffic with tag blocks and duplicates (no garbage)."""
    traffic = simulate(BBOX, ships=25, seed=7, start_ms=START_MS, duration_s=SIM_SECONDS, duplicates=0.05)
    return tuple(itertools.islice(traffic, 20_000))


def _encoded(data: dict, talker: str = "AI", channel: str = "A") -> list[str]:
    return pyais.encode_dict(data, talker_id=talker, sentence_type="VDM", radio_channel=channel)


@functools.cache
def extra_messages() -> tuple[Message, ...]:
    """Sentences of message types the simulator does not send, and out-of-range values, via pyais."""
    base = {"mmsi": 247123456, "lon": 14.5, "lat": 37.5, "speed": 5.0, "course": 90.0, "heading": 88}
    specs = [
        {"type": 19, "shipname": "FUZZ B", "ship_type": 37, "to_bow": 5, "to_stern": 4},
        {"type": 27, "speed": 12, "course": 200},
        {"type": 27, "speed": 63, "course": 511},
        {"type": 4, "year": 2023, "month": 11, "day": 14},
        {"type": 9, "alt": 300},
        {"type": 21, "name": "BUOY", "aid_type": 1},
        {"type": 1, "lat": 91.0, "lon": 181.0},
        {"type": 1, "mmsi": 12345},
        {"type": 1, "speed": 102.3, "course": 360.0, "heading": 511},
        {"type": 3, "status": 5},
        {"type": 18, "speed": 0.1},
        {"type": 24, "partno": 0, "shipname": "FUZZ PART A"},
        {"type": 24, "partno": 1, "ship_type": 70, "to_bow": 100, "to_stern": 20},
        {"type": 5, "shipname": "FUZZ FIVE", "ship_type": 70, "to_bow": 150, "to_stern": 30,
         "destination": "NOWHERE"},
        {"type": 0},
    ]
    out = []
    for i, spec in enumerate(specs):
        data = {**base, **spec}
        if data["type"] == 0:  # type 0: pyais has no encoder; a type 1 layout with the type bits cleared
            s = _encoded({**base, "type": 1})[0]
            payload = s.split(",")[5]
            out.append(Message((_with_payload(s, "0" + payload[1:]),), START_MS + i))
            continue
        out.append(Message(tuple(_encoded(data, channel="AB"[i % 2])), START_MS + i))
    return tuple(out)


def _with_payload(sentence: str, payload: str) -> str:
    star = sentence.rindex("*")
    fields = sentence[1:star].split(",")
    fields[5] = payload
    body = ",".join(fields)
    return f"!{body}*{checksum(body):02X}"


def checksum(body: str) -> int:
    """NMEA checksum: XOR of the bytes (the body is ASCII; others are taken as UTF-8)."""
    value = 0
    for b in body.encode("utf-8", "surrogatepass"):
        value ^= b
    return value


@functools.cache
def messages() -> tuple[Message, ...]:
    """Every simulated message (fragments grouped) plus :func:`extra_messages`, without tag blocks."""
    out: list[Message] = []
    group: list[str] = []
    for t_ms, line in simulated_lines():
        s = _strip_tag(line)
        fields = s.split(",")
        n, i = fields[1], fields[2]
        if n == "1":
            out.append(Message((s,), t_ms))
            continue
        group.append(s)
        if i == n:
            out.append(Message(tuple(group), t_ms))
            group = []
    return tuple(out) + extra_messages()


@functools.cache
def multipart_messages() -> tuple[Message, ...]:
    return tuple(m for m in messages() if len(m.sentences) > 1)


@functools.cache
def position_rows() -> tuple[dict, ...]:
    """The simulated positions decoded back (our field names, times in ms), lengths from statics."""
    decoder = NmeaDecoder()
    for _t, line in simulated_lines():
        decoder.feed(line)
    decoder.finish()
    pos = decoder.take_positions()
    sta = decoder.take_statics()
    lengths = dict(zip(sta["mmsi"].tolist(), sta["length_m"].tolist(), strict=True))
    names = dict(zip(sta["mmsi"].tolist(), sta["name"].tolist(), strict=True))
    rows = []
    for r in pos.itertuples(index=False):
        rows.append({
            "time_ms": int(r.time_ms), "mmsi": int(r.mmsi), "lat": float(r.lat), "lon": float(r.lon),
            "sog_knots": float(r.sog_knots), "cog_deg": float(r.cog_deg), "heading_deg": float(r.heading_deg),
            "nav_status": int(r.nav_status), "ship_class": r.ship_class,
            "length_m": float(lengths.get(int(r.mmsi), float("nan"))), "name": names.get(int(r.mmsi)),
        })
    return tuple(rows)
