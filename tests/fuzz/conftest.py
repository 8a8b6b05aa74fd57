"""Hypothesis settings of the bounded fuzz tests: fixed example counts, no deadline, repeatable."""

from __future__ import annotations

from hypothesis import HealthCheck, settings

FUZZ = settings(
    deadline=None,
    derandomize=True,  # the same examples on every run and machine (CI repeatable)
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)
