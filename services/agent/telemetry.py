"""Prometheus metrics of one agent process (DESIGN section 8); names are what the Grafana dashboard reads.

    curl -s localhost:9100/metrics | grep ^dmpc_      # while `dmpc agent ... --metrics-port 9100` runs

Module-level objects, labels bounded: `swarm` and `codec` (this process's, on every metric, so that two
swarms or two codecs on one Prometheus never sum together), `agent` (this process's id), `peer`
(0..N-1 or `unknown`), `outcome` (in_time, late, stale, invalid).
"""

from __future__ import annotations

from dataclasses import dataclass

from prometheus_client import Counter, Gauge, Histogram

IDS = ["swarm", "codec", "agent"]  # the labels every metric starts with: AgentNode.ids
LATENCY_BUCKETS_S = (1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0)

PLANS_SENT = Counter("dmpc_plans_sent_total", "Plan messages published (republished ones included)", IDS)
PLANS_REPUBLISHED = Counter("dmpc_plans_republished_total", "Plans republished at half the budget", IDS)
PLANS_RECEIVED = Counter("dmpc_plans_received_total", "Plan messages received, by outcome",
                         [*IDS, "peer", "outcome"])
INFO_RECEIVED = Gauge("dmpc_info_received_ratio", "Plans used in time / plans expected, this run", IDS)
ITERATION_SECONDS = Histogram("dmpc_iteration_seconds", "Wall time of one DMPC iteration", IDS,
                              buckets=LATENCY_BUCKETS_S)
SOLVE_SECONDS = Histogram("dmpc_solve_seconds", "Wall time of propose + combine in one iteration", IDS,
                          buckets=LATENCY_BUCKETS_S)
ENCODE_SECONDS = Histogram("dmpc_encode_seconds", "Codec encode time of one plan", IDS,
                           buckets=LATENCY_BUCKETS_S)
DECODE_SECONDS = Histogram("dmpc_decode_seconds", "Codec decode time of one plan", IDS,
                           buckets=LATENCY_BUCKETS_S)
PLAN_BYTES = Counter("dmpc_plan_bytes_total", "Bytes of plan messages published", IDS)
PLAN_MESSAGE_BYTES = Gauge("dmpc_plan_message_bytes", "Wire size of one plan message", IDS)
VALUE_FUNCTION = Gauge("dmpc_value_function", "Value function J at the last iterate of the step", IDS)
INVALID_MESSAGES = Counter("dmpc_invalid_messages_total", "Malformed state or run messages dropped",
                           [*IDS, "key"])
ITERATION_BUDGET_SECONDS = Gauge("dmpc_iteration_budget_seconds", "Wall time one iteration may take: dt / p_bar of the run", IDS)
CODEC_BUNDLES_REFUSED = Counter("dmpc_codec_bundles_refused_total",
                                "Codec bundles refused: unsigned, or not signed by the swarm's key", [*IDS, "source"])
TIME_STEP = Gauge("dmpc_time_step", "Current time step t", IDS)


def declare(ids: tuple[str, str, str], peers: list[int], outcomes: tuple[str, ...]) -> None:
    """Returns nothing; creates every series of one agent at zero, so that Prometheus (and a dashboard's
    "late" or "invalid" panel) sees them before the first such event."""
    for metric in (PLANS_SENT, PLANS_REPUBLISHED, PLAN_BYTES, ITERATION_SECONDS, SOLVE_SECONDS, ENCODE_SECONDS,
                   DECODE_SECONDS):
        metric.labels(*ids)
    for peer in peers:
        for outcome in outcomes:
            PLANS_RECEIVED.labels(*ids, str(peer), outcome)


@dataclass(frozen=True)
class Bound:
    """The series of one agent that the hot path updates, looked up once (a `labels()` call costs microseconds)."""

    plans_sent: Counter
    plans_republished: Counter
    plan_bytes: Counter
    plan_message_bytes: Gauge
    iteration_seconds: Histogram
    solve_seconds: Histogram
    encode_seconds: Histogram
    decode_seconds: Histogram


def bound(ids: tuple[str, str, str]) -> Bound:
    """Returns the hot-path series of agent `ids`."""
    return Bound(*(m.labels(*ids) for m in (PLANS_SENT, PLANS_REPUBLISHED, PLAN_BYTES, PLAN_MESSAGE_BYTES,
                                            ITERATION_SECONDS, SOLVE_SECONDS, ENCODE_SECONDS, DECODE_SECONDS)))
