# promtool test rules deploy/prometheus/alerts.test.yml: each alert fires on the series that should
# fire it, and stays quiet on the healthy ones.
rule_files: [alerts.yml]
evaluation_interval: 5s
tests:
  - interval: 5s
    input_series:
      - series: 'dmpc_swarm_agent_up{swarm="lab", codec="shred", agent="2"}'
        values: '1 1 1 0 0 0 0 0'
      - series: 'dmpc_swarm_agent_up{swarm="lab", codec="shred", agent="1"}'
        values: '1 1 1 1 1 1 1 1'
      - series: 'up{job="dmpc-agent", instance="10.0.0.5:9100"}'
        values: '1 0 0 0 0 0 0 0 0 0'
    alert_rule_test:
      - alertname: DmpcAgentDown
        eval_time: 10s
        exp_alerts: []
      - alertname: DmpcAgentDown
        eval_time: 30s
        exp_alerts:
          - exp_labels: {severity: critical, swarm: lab, codec: shred, agent: "2"}
            exp_annotations:
              summary: "agent 2 of swarm lab is gone"
              description: "Its liveliness token vanished from the router. The formation cannot finish its task without it."
      - alertname: DmpcTargetDown
        eval_time: 45s
        exp_alerts:
          - exp_labels: {severity: warning, job: dmpc-agent, instance: "10.0.0.5:9100"}
            exp_annotations:
              summary: "dmpc-agent target 10.0.0.5:9100 does not answer Prometheus"
  - interval: 5s
    input_series:
      - series: 'dmpc_info_received_ratio{swarm="lab", codec="none", agent="0"}'
        values: '0.95 0.8 0.8 0.8 0.8 0.8 0.8 0.8 0.8'
      - series: 'dmpc_info_received_ratio{swarm="lab", codec="none", agent="1"}'
        values: '0.95 0.95 0.95 0.95 0.95 0.95 0.95 0.95 0.95'
    alert_rule_test:
      - alertname: DmpcInfoReceivedLow
        eval_time: 40s
        exp_alerts:
          - exp_labels: {severity: warning, swarm: lab, codec: none, agent: "0"}
            exp_annotations:
              summary: "agent 0 (lab, none) receives 80% of the plans in time"
              description: "Below 0.9 the controller works from stale plans; look at the channel (Wi-Fi load) and the codec."
  - interval: 15s
    input_series:
      # agent 0: every iteration in the 0.1 s bucket, budget 0.083 s (dt 0.25 s, p_bar 3): over budget.
      - series: 'dmpc_iteration_seconds_bucket{swarm="lab", codec="shred", agent="0", le="0.05"}'
        values: '0+0x20'
      - series: 'dmpc_iteration_seconds_bucket{swarm="lab", codec="shred", agent="0", le="0.1"}'
        values: '0+100x20'
      - series: 'dmpc_iteration_seconds_bucket{swarm="lab", codec="shred", agent="0", le="+Inf"}'
        values: '0+100x20'
      - series: 'dmpc_iteration_budget_seconds{swarm="lab", codec="shred", agent="0"}'
        values: '0.0833+0x20'
      # agent 1: every iteration under 1 ms: quiet.
      - series: 'dmpc_iteration_seconds_bucket{swarm="lab", codec="shred", agent="1", le="0.001"}'
        values: '0+100x20'
      - series: 'dmpc_iteration_seconds_bucket{swarm="lab", codec="shred", agent="1", le="+Inf"}'
        values: '0+100x20'
      - series: 'dmpc_iteration_budget_seconds{swarm="lab", codec="shred", agent="1"}'
        values: '0.0833+0x20'
    alert_rule_test:
      - alertname: DmpcIterationOverBudget
        eval_time: 3m
        exp_alerts:
          - exp_labels: {severity: warning, swarm: lab, codec: shred, agent: "0"}
            exp_annotations:
              summary: "agent 0 (lab): iteration p99 99.5ms is over its budget"
  # A clean run, the compose swarm's and the Pi fleet's: nothing fires, during the run or after it.
  # - the one-shot simulator finishes: its container leaves Docker's DNS, so DNS discovery drops its target and
  #   its `up` series ends (stale) instead of turning 0 for good;
  # - a Pi fleet (no `local` profile) has no simulator or agent container at all: no such series;
  # - the agents stay alive after the run (they wait for the next one), in time and within their budget.
  - interval: 5s
    input_series:
      - series: 'up{job="dmpc-simulator", instance="172.18.0.9:9100"}'
        values: '1 1 1 1 1 1 stale'
      - series: 'up{job="dmpc-agent", instance="172.18.0.5:9100"}'
        values: '1+0x40'
      - series: 'up{job="dmpc-agent-remote", instance="192.168.1.20:9100", fleet="lab"}'
        values: '1+0x40'
      - series: 'up{job="dmpc-metrics", instance="metrics:9100"}'
        values: '1+0x40'
      - series: 'dmpc_swarm_agent_up{swarm="lab", codec="shred", agent="0"}'
        values: '1+0x40'
      - series: 'dmpc_info_received_ratio{swarm="lab", codec="shred", agent="0"}'
        values: '1 0.97 0.98 0.99 1+0x36'
      - series: 'dmpc_iteration_seconds_bucket{swarm="lab", codec="shred", agent="0", le="0.01"}'
        values: '0+100x6 600+0x33'
      - series: 'dmpc_iteration_seconds_bucket{swarm="lab", codec="shred", agent="0", le="+Inf"}'
        values: '0+100x6 600+0x33'
      - series: 'dmpc_iteration_budget_seconds{swarm="lab", codec="shred", agent="0"}'
        values: '0.0833+0x40'
    alert_rule_test:
      - {alertname: DmpcTargetDown, eval_time: 20s, exp_alerts: []}
      - {alertname: DmpcTargetDown, eval_time: 3m, exp_alerts: []}
      - {alertname: DmpcAgentDown, eval_time: 3m, exp_alerts: []}
      - {alertname: DmpcInfoReceivedLow, eval_time: 3m, exp_alerts: []}
      - {alertname: DmpcIterationOverBudget, eval_time: 20s, exp_alerts: []}
      - {alertname: DmpcIterationOverBudget, eval_time: 3m, exp_alerts: []}
  # ... and each alert still fires for its fault in the same setting: a Pi of the fleet (file discovery) that stops
  # answering, and a simulator that hangs in the middle of its run (its container still up, so still in DNS).
  - interval: 5s
    input_series:
      - series: 'up{job="dmpc-agent-remote", instance="192.168.1.20:9100", fleet="lab"}'
        values: '1 1 0 0 0 0 0 0 0 0 0 0'
      - series: 'up{job="dmpc-simulator", instance="172.18.0.9:9100"}'
        values: '1 1 0 0 0 0 0 0 0 0 0 0'
    alert_rule_test:
      - alertname: DmpcTargetDown
        eval_time: 50s
        exp_alerts:
          - exp_labels: {severity: warning, job: dmpc-agent-remote, instance: "192.168.1.20:9100", fleet: lab}
            exp_annotations:
              summary: "dmpc-agent-remote target 192.168.1.20:9100 does not answer Prometheus"
          - exp_labels: {severity: warning, job: dmpc-simulator, instance: "172.18.0.9:9100"}
            exp_annotations:
              summary: "dmpc-simulator target 172.18.0.9:9100 does not answer Prometheus"
  # The soak's faults (issue 28): a restart, lost step records, an unfinished run, a full disk, garbage, a version
  # published while no codec server runs. Each fires on its series and resolves once the window has passed.
  - interval: 5s
    input_series:
      - series: 'process_start_time_seconds{job="dmpc-agent", instance="127.0.0.1:9101"}'
        values: '100+0x3 200+0x80'
      - series: 'process_start_time_seconds{job="dmpc-agent", instance="127.0.0.1:9102"}'
        values: '100+0x83'
      - series: 'dmpc_swarm_steps_lost_total{swarm="lab", codec="shred", codec_version="1"}'
        values: '0+0x3 12+0x80'
      - series: 'dmpc_swarm_runs_total{swarm="lab", codec="shred", codec_version="1", reason="finished"}'
        values: '0+1x83'
      - series: 'dmpc_swarm_runs_total{swarm="lab", codec="shred", codec_version="1", reason="unfinished"}'
        values: '0+0x3 1+0x80'
      - series: 'dmpc_swarm_record_write_errors_total{swarm="lab", codec="shred", codec_version="1"}'
        values: '0+0x3 5+5x4 25+0x75'
      - series: 'dmpc_plans_received_total{swarm="lab", codec="shred", agent="0", peer="2", outcome="invalid"}'
        values: '0+0x3 100+0x80'
      - series: 'dmpc_plans_received_total{swarm="lab", codec="shred", agent="0", peer="2", outcome="in_time"}'
        values: '0+50x83'
      - series: 'dmpc_trainer_unconfirmed_version{swarm="lab", codec="shred"}'
        values: '0+0x3 3+0x10 0+0x70'
    alert_rule_test:
      - alertname: DmpcServiceRestarted
        eval_time: 30s
        exp_alerts:
          - exp_labels: {severity: warning, job: dmpc-agent, instance: "127.0.0.1:9101"}
            exp_annotations:
              summary: "dmpc-agent 127.0.0.1:9101 restarted in the last 2 minutes"
      - alertname: DmpcServiceRestarted
        eval_time: 3m
        exp_alerts: []
      - alertname: DmpcStepsLost
        eval_time: 30s
        exp_alerts:
          - exp_labels: {severity: warning, swarm: lab, codec: shred, codec_version: "1"}
            exp_annotations:
              summary: "swarm lab lost step records in the last minute"
              description: "The simulator made them but they never reached the metrics service: the router or a link was down."
      - alertname: DmpcStepsLost
        eval_time: 2m
        exp_alerts: []
      - alertname: DmpcRunUnfinished
        eval_time: 30s
        exp_alerts:
          - exp_labels: {severity: warning, swarm: lab, codec: shred, codec_version: "1", reason: unfinished}
            exp_annotations:
              summary: "swarm lab: a run ended unfinished in the last 5 minutes"
      - alertname: DmpcRunUnfinished
        eval_time: 6m
        exp_alerts: []
      - alertname: DmpcRecordWriteFailing
        eval_time: 30s
        exp_alerts:
          - exp_labels: {severity: critical, swarm: lab, codec: shred, codec_version: "1"}
            exp_annotations:
              summary: "swarm lab: the run record cannot be written (disk full?)"
              description: "The lines wait in the metrics service's memory and are written once there is space; a restart of it loses them."
      - alertname: DmpcRecordWriteFailing
        eval_time: 3m
        exp_alerts: []
      - alertname: DmpcInvalidMessages
        eval_time: 30s
        exp_alerts:
          - exp_labels: {severity: warning, swarm: lab}
            exp_annotations:
              summary: "swarm lab: malformed messages dropped in the last minute"
      - alertname: DmpcInvalidMessages
        eval_time: 2m
        exp_alerts: []
      - alertname: DmpcCodecVersionUnconfirmed
        eval_time: 25s
        exp_alerts: []
      - alertname: DmpcCodecVersionUnconfirmed
        eval_time: 55s
        exp_alerts:
          - exp_labels: {severity: warning, swarm: lab, codec: shred}
            exp_annotations:
              summary: "shred@3 of swarm lab is published but not served"
      - alertname: DmpcCodecVersionUnconfirmed
        eval_time: 2m
        exp_alerts: []
  # An agent silent on the bus (its inputs missing step after step) while its token stays: DmpcAgentSilent.
  - interval: 5s
    input_series:
      - series: 'dmpc_swarm_agent_missing_steps{swarm="lab", codec="shred", codec_version="1", agent="3"}'
        values: '0 0 8 28 48 68 88 0 0 0 0'
      - series: 'dmpc_swarm_agent_missing_steps{swarm="lab", codec="shred", codec_version="1", agent="1"}'
        values: '0 1 0 2 0 1 0 0 0 0 0'
    alert_rule_test:
      - alertname: DmpcAgentSilent
        eval_time: 15s
        exp_alerts: []
      - alertname: DmpcAgentSilent
        eval_time: 25s
        exp_alerts:
          - exp_labels: {severity: critical, swarm: lab, codec: shred, codec_version: "1", agent: "3"}
            exp_annotations:
              summary: "agent 3 of swarm lab has sent no input for 20 steps or more"
              description: "The swarm drives it with its last input meanwhile. A link down, or an agent that hangs."
      - alertname: DmpcAgentSilent
        eval_time: 45s
        exp_alerts: []
