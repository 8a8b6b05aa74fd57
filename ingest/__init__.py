"""From raw AIS to per-minute snapshots of ships (docs/method.md §3-6).

This package knows AIS, NMEA, CSV exports, sea areas, units and the search
radius. It never imports ``service``, writes no store and imports no database
or web framework.

One module is not ingest's own but shared by every layer: :mod:`ingest.errors`,
the project's one exception tree. It sits here, at the bottom of the import
graph, so that every module can raise from it; it therefore also names the
failures of the layers above (``StoreError``) and the HTTP status and code the
API answers each error with.
"""
