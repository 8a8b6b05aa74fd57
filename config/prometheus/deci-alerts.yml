# Example Prometheus alerting rules on DECI's /metrics, for sites that route alerts
# through Alertmanager instead of (or as well as) DECI's own webhooks.
#
# Load it from prometheus.yml:
#   rule_files: ["deci-alerts.yml"]
# and scrape every API replica's /metrics (the figures are read from the store, so one
# replica is enough). Check it with: promtool check rules deci-alerts.yml
#
# deci_area_level: 0 normal, 1 elevated, 2 high, -1 unknown (baseline too short), for the
# area's newest stored minute; deci_alerts_open{area,rule}: DECI's own open episodes;
# deci_webhook_deliveries_total{result}: the webhook outbox by result (delivered, failed,
# pending).
groups:
  - name: deci-risk
    rules:
      - alert: DeciAreaHigh
        # Prometheus-side episodes: "high" for 3 scrapes in a row (about for_minutes = 3).
        expr: deci_area_level == 2
        for: 3m
        labels:
          severity: critical
        annotations:
          summary: "DECI high in {{ $labels.area }}"
          description: >-
            The newest minute of {{ $labels.area }} is at the high level for its hour of day
            (deci_area_percentile); GET /api/v1/areas/{{ $labels.area }}/live names the ships
            that carry it.
      - alert: DeciAreaElevated
        expr: deci_area_level == 1
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "DECI elevated in {{ $labels.area }} for 10 minutes"
          description: "The newest minute of {{ $labels.area }} is at the elevated level; see /api/v1/overview."
      - alert: DeciEpisodeOpen
        # DECI's own episodes (the [[alerts.rules]] state machine), forwarded to Alertmanager.
        expr: deci_alerts_open > 0
        for: 0m
        labels:
          severity: warning
        annotations:
          summary: "DECI alert {{ $labels.rule }} open in {{ $labels.area }}"
          description: "GET /api/v1/alerts?area={{ $labels.area }}&state=open lists it."

  - name: deci-operations
    rules:
      - alert: DeciAreaStale
        # No new minute for 10 minutes: the live worker or its feed is down.
        expr: deci_store_last_minute_age_seconds > 600
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "No new DECI minute for {{ $labels.area }} in 10 minutes"
          description: "The newest stored minute is {{ $value | humanizeDuration }} old; see /readyz."
      - alert: DeciWebhooksFailing
        # Deliveries given up after alerts.max_attempts since the last evaluation window.
        expr: increase(deci_webhook_deliveries_total{result="failed"}[30m]) > 0
        for: 0m
        labels:
          severity: warning
        annotations:
          summary: "DECI webhook deliveries are failing"
          description: "/readyz details.webhooks.last_error names the receiver and the error."
      - alert: DeciWebhooksBacklog
        expr: deci_webhook_deliveries_total{result="pending"} > 20
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "{{ $value }} DECI webhook deliveries are waiting"
          description: "A receiver is slow or down; deliveries are retried with backoff."
      - alert: DeciStoreDown
        expr: deci_store_up == 0
        for: 2m
        labels:
          severity: critical
        annotations:
          summary: "DECI's store does not answer the metrics scrape"
          description: "See /readyz details.store."
