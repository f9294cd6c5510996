# Alert rules of a dmpc swarm (prometheus.yml loads this file as /etc/prometheus/alerts.yml).
#   promtool check rules deploy/prometheus/alerts.yml
#   promtool test rules deploy/prometheus/alerts.test.yml     (tests/test_deploy.py runs both)
# Every alert carries the swarm (and codec) of its series, so two swarms on one Prometheus alert apart.
groups:
  - name: dmpc
    rules:
      # The metrics service sees every agent's Zenoh liveliness token through the router, wherever the
      # agent runs (container or Pi): 0 for an agent of the last run, or one seen before, that is gone.
      - alert: DmpcAgentDown
        expr: dmpc_swarm_agent_up == 0
        for: 10s
        labels:
          severity: critical
        annotations:
          summary: "agent {{ $labels.agent }} of swarm {{ $labels.swarm }} is gone"
          description: "Its liveliness token vanished from the router. The formation cannot finish its task without it."

      # A scrape target (an agent container or a Pi in targets/*.yml) that does not answer.
      - alert: DmpcTargetDown
        expr: up{job=~"dmpc-.*"} == 0
        for: 30s
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }} target {{ $labels.instance }} does not answer Prometheus"

      - alert: DmpcInfoReceivedLow
        expr: dmpc_info_received_ratio < 0.9
        for: 30s
        labels:
          severity: warning
        annotations:
          summary: "agent {{ $labels.agent }} ({{ $labels.swarm }}, {{ $labels.codec }}) receives {{ $value | humanizePercentage }} of the plans in time"
          description: "Below 0.9 the controller works from stale plans; look at the channel (Wi-Fi load) and the codec."

      # Iterations that overrun their share of the control period (dt / p_bar) miss the exchange deadline.
      - alert: DmpcIterationOverBudget
        expr: |
          histogram_quantile(0.99, sum by (le, swarm, codec, agent) (rate(dmpc_iteration_seconds_bucket[1m])))
            > on (swarm, codec, agent) dmpc_iteration_budget_seconds
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "agent {{ $labels.agent }} ({{ $labels.swarm }}): iteration p99 {{ $value | humanizeDuration }} is over its budget"

      # A scraped service whose process started again (a crash, a kill, its host restarting) within 2 minutes:
      # the restart policy brought it back, and someone should know why it went.
      - alert: DmpcServiceRestarted
        expr: changes(process_start_time_seconds{job=~"dmpc-.*"}[2m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }} {{ $labels.instance }} restarted in the last 2 minutes"

      # Steps whose records never reached the metrics service (the router or a link was down): `lost` lines in the
      # run record. Resolves a minute after the last one.
      - alert: DmpcStepsLost
        expr: increase(dmpc_swarm_steps_lost_total[1m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "swarm {{ $labels.swarm }} lost step records in the last minute"
          description: "The simulator made them but they never reached the metrics service: the router or a link was down."

      # A run that ended without the simulator's stop message (the simulator died or was restarted mid-run).
      - alert: DmpcRunUnfinished
        expr: increase(dmpc_swarm_runs_total{reason!="finished"}[5m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "swarm {{ $labels.swarm }}: a run ended {{ $labels.reason }} in the last 5 minutes"

      # The metrics service cannot write its run records (a full disk): they wait in its memory meanwhile.
      - alert: DmpcRecordWriteFailing
        expr: increase(dmpc_swarm_record_write_errors_total[1m]) > 0
        labels:
          severity: critical
        annotations:
          summary: "swarm {{ $labels.swarm }}: the run record cannot be written (disk full?)"
          description: "The lines wait in the metrics service's memory and are written once there is space; a restart of it loses them."

      # Malformed messages counted and dropped by the metrics service or the agents: a broken or hostile client.
      - alert: DmpcInvalidMessages
        expr: |
          sum by (swarm) (increase(dmpc_swarm_invalid_messages_total[1m])) > 0
            or sum by (swarm) (increase(dmpc_plans_received_total{outcome="invalid"}[1m])) > 0
            or sum by (swarm) (increase(dmpc_invalid_messages_total[1m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "swarm {{ $labels.swarm }}: malformed messages dropped in the last minute"

      # A codec version the trainer published that no codec server has announced for 30 s (the server is down):
      # the trainer puts it again, backing off, until one does.
      - alert: DmpcCodecVersionUnconfirmed
        expr: dmpc_trainer_unconfirmed_version > 0
        for: 30s
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.codec }}@{{ $value }} of swarm {{ $labels.swarm }} is published but not served"

      # An agent whose inputs stopped coming while its liveliness token may still be there: the router keeps the
      # session of a robot whose link went down until the link is back (seen in the soak, docs/RELIABILITY.md), so
      # DmpcAgentDown does not fire for it; its silence does. 20 steps are 5 s at dt = 0.25 s.
      - alert: DmpcAgentSilent
        expr: dmpc_swarm_agent_missing_steps >= 20
        for: 5s
        labels:
          severity: critical
        annotations:
          summary: "agent {{ $labels.agent }} of swarm {{ $labels.swarm }} has sent no input for 20 steps or more"
          description: "The swarm drives it with its last input meanwhile. A link down, or an agent that hangs."
