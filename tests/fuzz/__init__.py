"""Fuzzing of the ingest: NMEA framing, tag blocks, multipart reassembly, export readers.

Valid inputs come from the project's own simulator and pyais's encoder
(:mod:`tests.fuzz.corpus`); :mod:`tests.fuzz.mutations` turns them into
malformed ones with explicit, replayable edit operations; the same operations
are drawn by hypothesis (:mod:`tests.fuzz.strategies`, the bounded tests) and
by a plain seeded generator (:mod:`tests.fuzz.randgen`, the long run
``python -m tests.fuzz --count 1000000``). :mod:`tests.fuzz.invariants` holds
the checks made on every input; ``regressions/`` the inputs that once crashed.
"""
