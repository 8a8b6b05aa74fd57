"""Risk the duty officer can act on: context, explanation and alerts of stored minutes.

* :mod:`service.risk.context`: baseline, percentile, level and trend of a minute
  (one minute, an in-memory per-area window, or many minutes at once);
* :mod:`service.risk.explain`: each ship's share of a minute's DECI, its
  neighbours and nearest ship, the top contributors and a plain sentence;
* :mod:`service.risk.alerts`: alert rules and the episode state machine;
* :mod:`service.risk.webhooks`: Standard Webhooks signing and a delivery loop
  over a persistent outbox.

Every module here is pure computation or talks only through small protocols:
the store, the live worker, the backfill and the API wire them in.
"""
