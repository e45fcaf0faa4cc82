# Alert rules for Regula. Unit tests: promtool test rules deploy/prometheus/tests/alerts_test.yml
# Every alert carries severity (page | warning) and a summary/description with the numbers.
groups:
  - name: regula.ticks
    rules:
      - alert: RegulaDown
        expr: up{job="regula"} == 0
        for: 5m
        labels:
          severity: page
        annotations:
          summary: "Regula {{ $labels.instance }} is not answering /metrics"
          description: >-
            Prometheus could not scrape {{ $labels.instance }} for 5 minutes. The BMS keeps its last
            written setpoints (or its own schedules after relinquish) while Regula is down.

      # No successful tick for 3 tick periods (27 min at the default 9-min tick). Before the first
      # tick the process start time stands in for the last success, and the default period
      # (540 s) stands in until the first tick reports the site's own.
      - alert: RegulaTickStalled
        expr: |
          (
            time()
            - max by (job, instance) (
                regula_last_successful_tick_timestamp_seconds > 0
                or on (job, instance) process_start_time_seconds{job="regula"}
              )
          )
          > on (job, instance)
          3 * max by (job, instance) (
            regula_tick_period_seconds > 0
            or on (job, instance) (0 * process_start_time_seconds{job="regula"} + 540)
          )
        for: 1m
        labels:
          severity: page
        annotations:
          summary: "Regula {{ $labels.instance }}: no successful tick for {{ $value | humanizeDuration }}"
          description: >-
            The control loop has not completed a tick for more than 3 tick periods. Setpoints are
            not being updated; check /readyz (ticks.last_error), the BMS and the store.

  - name: regula.control
    rules:
      # Share of the zone decisions where the policy was asked but Regula fell back to the RBC/hold.
      # Months outside [site] policy_months are the rule's by design, not a fault: left out.
      - alert: RegulaFallbackShareHigh
        expr: |
          sum by (job, instance) (rate(regula_fallbacks_total{reason!="outside_policy_months"}[30m]))
          /
          (
            sum by (job, instance) (rate(regula_decisions_total{source="policy"}[30m]))
            + sum by (job, instance) (rate(regula_fallbacks_total{reason!="outside_policy_months"}[30m]))
          )
          > 0.25
        for: 30m
        labels:
          severity: warning
        annotations:
          summary: "Regula {{ $labels.instance }}: {{ $value | humanizePercentage }} of policy decisions fell back"
          description: >-
            More than 25% of the zone decisions where a policy was asked fell back to the rule-based
            controller for 30 minutes (out of distribution, non-finite actions or policy errors; see
            regula_fallbacks_total by reason). The building stays safe; the policy may be stale.

      - alert: RegulaComfortViolationsSustained
        expr: |
          sum by (job, instance) (increase(regula_comfort_violation_zone_ticks_total[2h]))
          /
          sum by (job, instance) (increase(regula_occupied_zone_ticks_total[2h]))
          > 0.3
        for: 1h
        labels:
          severity: warning
        annotations:
          summary: "Regula {{ $labels.instance }}: {{ $value | humanizePercentage }} of occupied zone-ticks outside |PMV| <= 0.5"
          description: >-
            Over the last 2 hours more than 30% of the occupied zone-ticks had a predicted comfort
            index beyond +/-0.5, for an hour. Check the zone-detail dashboard for the zones concerned.

  - name: regula.bms
    rules:
      - alert: RegulaBmsErrors
        expr: sum by (job, instance, operation) (increase(regula_bms_errors_total[30m])) > 2
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Regula {{ $labels.instance }}: {{ $value | printf \"%.0f\" }} BMS {{ $labels.operation }} errors in 30 min"
          description: >-
            BMS {{ $labels.operation }} requests are failing. Failed reads skip the tick (nothing is
            written); failed writes leave the BMS on its previous setpoint for the zone.

  - name: regula.store
    rules:
      - alert: RegulaStoreWriteFailures
        expr: sum by (job, instance) (increase(regula_store_write_failures_total[30m])) > 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Regula {{ $labels.instance }}: store writes failing"
          description: >-
            Ticks could not be written to the replay store for 10 minutes. Control goes on; rows wait
            in the local spool (see RegulaSpoolFilling) and are replayed when the store returns.

      - alert: RegulaSpoolFilling
        expr: regula_spool_bytes / (regula_spool_max_bytes > 0) > 0.5
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "Regula {{ $labels.instance }}: local spool {{ $value | humanizePercentage }} full"
          description: >-
            The store has been unreachable long enough that the local spool is over half full
            (regula_spool_pending_ticks says how many ticks wait). Bring the store back.

      - alert: RegulaSpoolFull
        expr: |
          regula_spool_bytes / (regula_spool_max_bytes > 0) > 0.9
          or increase(regula_spool_full_total[30m]) > 0
        labels:
          severity: page
        annotations:
          summary: "Regula {{ $labels.instance }}: local spool (nearly) full, ticks are being lost"
          description: >-
            The spool is over 90% of its limit or refused ticks: once full, ticks that the store
            cannot take are lost from the replay store. Bring the store back or raise the limit.

  - name: regula.models
    rules:
      # A bundle refused at load (bad checksum, bad format): the group's previous policy or the RBC
      # serves. Counted once per bundle: a refusal at start-up (first scrape already 1) counts too.
      - alert: RegulaPolicyLoadFailed
        expr: |
          increase(regula_policy_load_failures_total[1h]) > 0
          or (
            regula_policy_load_failures_total > 0
            and on (job, instance) (time() - process_start_time_seconds{job="regula"}) < 3600
          )
        labels:
          severity: warning
        annotations:
          summary: "Regula {{ $labels.instance }}: a promoted policy bundle was refused at load"
          description: >-
            The registry refused a promoted policy (see the daemon log for the reason); the zones
            of its group run on the previous policy or the rule-based controller.

      # A nightly retrain or an online fine-tune failed (crash, time or memory budget, store
      # error): the incumbent keeps serving, but the policy stops learning until it is fixed.
      - alert: RegulaRetrainFailed
        expr: sum by (job, instance, kind) (increase(regula_retrain_runs_total{outcome="failed"}[1d])) > 0
        labels:
          severity: warning
        annotations:
          summary: "Regula {{ $labels.instance }}: a {{ $labels.kind }} run failed"
          description: >-
            A {{ $labels.kind }} run failed in the last day; the incumbent policy keeps serving.
            The daemon log and `regula retrain --json` give the reason.

      # The GBDT comfort model could not load at start-up: ISO 7730 PMV serves until a restart.
      - alert: RegulaComfortModelFallback
        expr: regula_comfort_model_fallback_total > 0
        labels:
          severity: warning
        annotations:
          summary: "Regula {{ $labels.instance }}: comfort model fell back to ISO PMV"
          description: >-
            The GBDT comfort artifact could not be loaded; comfort is predicted with ISO 7730 PMV.
            Fix the artifact (regula comfort train) and restart.
