"""Fuzzing of the ingest: NMEA framing, tag blocks, multipart reassembly, export readers.

Valid inputs come from the project's own simulator and pyais's encoder
(:mod:`tests.fuzz.corpus`); :mod:`tests.fuzz.nmea_cases` and
:mod:`tests.fuzz.export_cases` damage them in a structured way. Their every
choice goes through a :class:`~tests.fuzz.draw.Draw`: hypothesis in the
bounded tests (:mod:`tests.fuzz.strategies`, failures shrink), a seeded
``random.Random`` in the long run (``python -m tests.fuzz --count 1000000``,
``make fuzz``). :mod:`tests.fuzz.invariants` holds the checks made on every
input, :mod:`tests.fuzz.targets` the targets, :mod:`tests.fuzz.atheris_fuzz`
the coverage-guided harness, ``regressions/`` the inputs that once failed
(each with the outcome it must give).
"""
