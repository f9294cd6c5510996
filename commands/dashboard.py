"""Every query of the Grafana dashboard, run against a real Prometheus: which panels have data.

    dmpc dashboard check --prometheus http://127.0.0.1:9090              # one JSON object: panels with data
    dmpc dashboard check --prometheus http://prometheus:9090 --watch-s 30 --offline-note   # the offline compose's "grafana"

Grafana's variables are replaced as Grafana would with "All" selected ($swarm, $codec, $agent ->
regex .*, or the values given), $__rate_interval by 1m (four scrape intervals of 5 s and more),
$__interval by 15s and $__range by the range given. A panel "has data" when each of its queries
returns at least one series. `make e2e` runs this from outside the containers.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

DASHBOARD = Path(__file__).resolve().parent.parent / "deploy" / "grafana" / "dashboards" / "dmpc.json"
OFFLINE_NOTE = ("grafana: no Grafana image or package can be had without a registry, so this offline swarm has no "
                "Grafana. deploy/grafana/ provisions a real one (compose.yaml without the offline override). This "
                "container runs every dashboard query against Prometheus instead and logs which panels have data.")


def panel_queries(dashboard: dict) -> list[tuple[str, list[str]]]:
    """Returns [(panel title, [PromQL expression, ...])] for every panel with queries (rows have none)."""
    return [(p.get("title", "?"), [t["expr"] for t in p["targets"] if t.get("expr")])
            for p in dashboard.get("panels", []) if any(t.get("expr") for t in p.get("targets", []))]


def substitute(expr: str, variables: dict[str, str], range_s: int = 900) -> str:
    """Returns `expr` with Grafana's variables replaced ($name and ${name}; a missing one means All: .*)."""
    builtins = {"__rate_interval": "1m", "__interval": "15s", "__range": f"{range_s}s"}

    def value(match: re.Match) -> str:
        name = match.group(1) or match.group(2)
        return builtins.get(name) or variables.get(name) or ".*"

    return re.sub(r"\$\{(\w+)\}|\$(\w+)", value, expr)


def instant_query(prometheus: str, expr: str, timeout_s: float = 10.0) -> list[dict]:
    """Returns the result vector of one instant query; raises RuntimeError with Prometheus's error."""
    url = f"{prometheus.rstrip('/')}/api/v1/query?{urllib.parse.urlencode({'query': expr})}"
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as reply:
            body = json.load(reply)
    except urllib.error.HTTPError as err:  # 400 with Prometheus's own error for a bad expression
        body = json.load(err)
    if body.get("status") != "success":
        raise RuntimeError(f"{expr}: {body.get('errorType')}: {body.get('error')}")
    return body["data"]["result"]


def check(prometheus: str, dashboard: dict, variables: dict[str, str] | None = None, range_s: int = 900) -> dict:
    """Returns {panels, panels_with_data, queries, empty: [titles], errors: [..]} of one pass over the dashboard."""
    variables = variables or {}
    empty, errors, queries, with_data = [], [], 0, 0
    panels = panel_queries(dashboard)
    for title, exprs in panels:
        ok = True
        for expr in exprs:
            queries += 1
            try:
                series = instant_query(prometheus, substitute(expr, variables, range_s))
            except (RuntimeError, OSError) as err:
                errors.append(f"{title}: {err}")
                ok = False
                continue
            ok = ok and bool(series)
        with_data += ok
        if not ok:
            empty.append(title)
    return {"panels": len(panels), "panels_with_data": with_data, "queries": queries, "empty": empty, "errors": errors}


def parser() -> argparse.ArgumentParser:
    """Returns the parser of `dmpc dashboard`."""
    p = argparse.ArgumentParser(allow_abbrev=False,
                                prog="dmpc dashboard", description="check the Grafana dashboard against Prometheus")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("check", allow_abbrev=False, help="run every panel's queries; print which panels have data")
    c.add_argument("--prometheus", default="http://127.0.0.1:9090", help="Prometheus base URL")
    c.add_argument("--dashboard", type=Path, default=DASHBOARD, help="Grafana dashboard JSON")
    c.add_argument("--swarm", default=None, help="value of $swarm (default: All)")
    c.add_argument("--codec", default=None, help="value of $codec (default: All)")
    c.add_argument("--range-s", type=int, default=900, help="the dashboard's time range, for $__range")
    c.add_argument("--watch-s", type=float, default=0, help="check again every this many seconds (0: once)")
    c.add_argument("--offline-note", action="store_true", help="first say that there is no Grafana here")
    return p


def main(argv: list[str] | None = None) -> int:
    """Returns 0 when every panel has data (or, with --watch-s, runs until stopped)."""
    args = parser().parse_args(argv)
    try:
        dashboard = json.loads(args.dashboard.read_text())
    except (OSError, json.JSONDecodeError) as err:
        print(f"dmpc dashboard: cannot read {args.dashboard}: {err}", file=sys.stderr)
        return 2
    if args.offline_note:
        print(OFFLINE_NOTE, file=sys.stderr, flush=True)
    variables = {k: v for k, v in (("swarm", args.swarm), ("codec", args.codec)) if v}
    while True:
        try:
            result = check(args.prometheus, dashboard, variables, args.range_s)
        except OSError as err:
            result = {"error": f"Prometheus at {args.prometheus}: {err}"}
        print(json.dumps(result), flush=True)
        if not args.watch_s:
            return 0 if result.get("panels") and result["panels_with_data"] == result["panels"] else 1
        time.sleep(args.watch_s)


if __name__ == "__main__":
    sys.exit(main())
