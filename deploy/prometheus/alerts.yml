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
