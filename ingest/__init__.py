"""From raw AIS to per-minute snapshots of ships (METHOD.md §3-6).

This package knows AIS, NMEA, CSV exports, sea areas, units and the search
radius. It knows nothing of storage or HTTP and never imports ``service``.
"""
