"""Load test of the whole service on loopback: a real ``deci serve`` and a real ``deci ingest``.

:mod:`tests.load.feeder` paces simulated NMEA traffic into the worker over TCP,
:mod:`tests.load.clients` holds the HTTP, SSE and WebSocket clients,
:mod:`tests.load.probes` samples the server process and watches the store, and
:mod:`tests.load.driver` runs a load and checks its figures. Entry points:
``python -m tests.benchmarks load`` (``make load``) and
``tests/integration/test_load.py``.
"""
