"""The swarm's Zenoh access-control policy: least privilege, default deny, derived from the key layout (keys.py).

    python -c "import json; from schemas.policy import access_control; print(json.dumps(access_control('lab', 4), indent=1))"

Each service is one subject, matched by its TLS certificate's common name AND its user name (both are
the service name: `agent-0`, `simulator`, ...), so a stolen password without the key, or a key
without the password, is nothing. What each may do, in Zenoh's terms (flows are the router's view:
`ingress` = from that client, `egress` = to it):

| service | puts | subscribes to | queries | answers | liveliness |
|---|---|---|---|---|---|
| agent-i | plan/i, input/i, stats/i, sample/i | plan/*, state, run, codec-version/* | run, codec/*, codec-version/* | - | |
| | | | | | alive/agent/i; |
| | | | | | watches alive/agent/* |
| simulator | state, run, stats/simulator | input/* | - | run | alive/simulator/0; watches alive/** |
| | <domain>/**/Twist, TwistStamped | <domain>/**/Odometry, PoseStamped | - | - | @ros2_lv/<domain>/** (ros2 plant) |
| metrics | nothing | run, stats/* | - | - | alive/metrics/0; watches alive/agent/* |
| codec-server | codec-version/* | codec-upload/* | - | codec/*, codec-version/* | alive/codec-server/0; watches |
| | | | | | its own (health check) |
| codec-trainer | codec-upload/* | everything (sample/* is for it alone) | codec/*, codec-version/* | - | alive/codec-trainer/0 |
| launcher | train | stats/simulator | - | - | watches alive/** (`dmpc swarm`) |
| monitor | nothing | - | - | - | watches alive/** (health checks) |
| ros2-bridge | <domain>/<swarm>/**, <domain>/tf/** | state, input/*, run | run | - | @ros2_lv/<domain>/** |
| ros2-client | <domain>/** | <domain>/** | <domain>/** | <domain>/** | @ros2_lv/<domain>/**; watches it |

The ROS 2 bridge puts ROS 2 data keys (schemas/ros2.py: `<domain>/<topic>/<type>/<hash>`) of the ROS domain
`ros_domain` only, under its swarm's namespace and /tf, and declares tokens under `@ros2_lv/<domain>/`; it also
learns which of those keys ROS subscribers want (egress declare_subscriber), as every publisher must. The simulator's
ros2 plant (services/simulator/ros2_plant.py) drives robots whose topics are theirs, anywhere on that domain: it may
put only the command types (geometry_msgs Twist, TwistStamped) and take only the pose types (nav_msgs Odometry,
geometry_msgs PoseStamped), on any topic of `ros_domain`. `ros2-client` is a ROS 2 machine with rmw_zenoh (a robot's
base, RViz, `ros2 topic echo`) on the secured router: anything on its ROS domain, none of the swarm's own keys.

Every client may learn which key expressions others subscribe to (egress declare_subscriber on the
swarm's keys): Zenoh clients only send a put that has a subscriber, so a publisher needs it. That
reveals key expressions, never data.
"""

from __future__ import annotations

from schemas import keys, ros2

SERVICES = ("simulator", "metrics", "codec-server", "codec-trainer", "launcher", "monitor", "ros2-bridge", "ros2-client")


def service_names(agents: int) -> list[str]:
    """Returns every identity of a swarm of `agents` agents: agent-0..agent-(N-1), then SERVICES."""
    return [f"agent-{i}" for i in range(agents)] + list(SERVICES)


def _rule(rule_id: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict:
    return {"id": rule_id, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": key_exprs}


Grant = tuple[list[str], str, list[str]]  # (Zenoh messages, flow, key expressions)


def _publish(*exprs: str) -> list[Grant]:
    return [(["put"], "ingress", list(exprs))]


def _subscribe(*exprs: str) -> list[Grant]:
    return [(["declare_subscriber"], "ingress", list(exprs)), (["put"], "egress", list(exprs))]


def _query(*exprs: str) -> list[Grant]:
    return [(["query"], "ingress", list(exprs)), (["reply"], "egress", list(exprs))]


def _answer(*exprs: str) -> list[Grant]:
    return [(["declare_queryable", "reply"], "ingress", list(exprs)), (["query"], "egress", list(exprs))]


def _token(expr: str) -> list[Grant]:
    return [(["liveliness_token"], "ingress", [expr])]


def _watch(expr: str) -> list[Grant]:
    return [(["declare_liveliness_subscriber", "liveliness_query"], "ingress", [expr]),
            (["liveliness_token"], "egress", [expr])]


def ros2_keys(swarm: str, ros_domain: int = 0) -> list[str]:
    """Returns the ROS 2 data keys the bridge may put: its swarm's namespace and /tf, on one ROS domain."""
    domain = int(ros_domain)
    return [f"{domain}{ros2.swarm_namespace(swarm)}/**", f"{domain}/tf/**"]


def ros2_plant_keys(ros_domain: int = 0) -> tuple[list[str], list[str]]:
    """Returns (the command keys the ros2 plant may put, the pose keys it may take) on one ROS domain: every topic, of
    the plant's message types only (`<domain>/<topic...>/<DDS type name>/<type hash>`)."""
    domain = int(ros_domain)

    def any_topic(*types: type) -> list[str]:
        return [f"{domain}/**/{ros2.dds_type_name(t.ros_type)}/*" for t in types]

    return any_topic(ros2.Twist, ros2.TwistStamped), any_topic(ros2.Odometry, ros2.PoseStamped)


def _grants(swarm: str, name: str, ros_domain: int = 0) -> list[Grant]:
    """Returns what one service may do (the bridge: on ROS domain `ros_domain`)."""
    p = keys.swarm_prefix(swarm)
    if name.startswith("agent-"):
        i = int(name.split("-", 1)[1])
        return (_publish(keys.plan_key(swarm, i), keys.input_key(swarm, i), keys.stats_key(swarm, i),
                         keys.sample_key(swarm, i))
                + _subscribe(keys.plan_key(swarm), keys.state_key(swarm), keys.run_key(swarm),
                             keys.codec_version_key(swarm))
                + _query(keys.run_key(swarm), keys.codec_key(swarm), keys.codec_version_key(swarm))
                + _token(keys.alive_key(swarm, "agent", i)) + _watch(keys.alive_key(swarm, "agent")))
    if name == "simulator":
        commands, poses = ros2_plant_keys(ros_domain)
        return (_publish(keys.state_key(swarm), keys.run_key(swarm), keys.stats_key(swarm, "simulator"))
                + _subscribe(keys.input_key(swarm)) + _answer(keys.run_key(swarm))
                + _token(keys.alive_key(swarm, "simulator", 0)) + _watch(f"{p}/alive/**")
                + _publish(*commands) + [(["declare_subscriber"], "egress", commands)] + _subscribe(*poses)
                + _token(f"{ros2.LIVELINESS_PREFIX}/{int(ros_domain)}/**"))
    if name == "metrics":
        return (_subscribe(keys.run_key(swarm), keys.stats_key(swarm))
                + _token(keys.alive_key(swarm, "metrics", 0)) + _watch(keys.alive_key(swarm, "agent")))
    if name == "codec-server":
        return (_answer(keys.codec_key(swarm), keys.codec_version_key(swarm))
                + _publish(keys.codec_version_key(swarm)) + _subscribe(keys.codec_upload_key(swarm))
                + _token(keys.alive_key(swarm, "codec-server", 0))
                + _watch(keys.alive_key(swarm, "codec-server")))
    if name == "codec-trainer":
        return (_subscribe(f"{p}/**") + _publish(keys.codec_upload_key(swarm))
                + _query(keys.codec_key(swarm), keys.codec_version_key(swarm)) + _token(f"{p}/alive/codec-trainer/0"))
    if name == "launcher":
        return _publish(keys.train_key(swarm)) + _subscribe(keys.stats_key(swarm, "simulator")) + _watch(f"{p}/alive/**")
    if name == "monitor":
        return _watch(f"{p}/alive/**")
    if name == "ros2-bridge":
        ros = ros2_keys(swarm, ros_domain)
        return (_subscribe(keys.state_key(swarm), keys.input_key(swarm), keys.run_key(swarm)) + _query(keys.run_key(swarm))
                + _publish(*ros)
                + [(["declare_subscriber"], "egress", ros)] + _token(f"{ros2.LIVELINESS_PREFIX}/{int(ros_domain)}/**"))
    if name == "ros2-client":
        domain, lv = f"{int(ros_domain)}/**", f"{ros2.LIVELINESS_PREFIX}/{int(ros_domain)}/**"
        return (_publish(domain) + _subscribe(domain) + [(["declare_subscriber"], "egress", [domain])]
                + _query(domain) + _answer(domain) + _token(lv) + _watch(lv))
    raise ValueError(f"unknown service {name!r}; known: agent-<i>, {', '.join(SERVICES)}")


def access_control(swarm: str, agents: int, ros_domain: int = 0) -> dict:
    """Returns Zenoh's `access_control` section for the swarm: default deny, one subject and policy per service (the
    ROS 2 bridge's on ROS domain `ros_domain`)."""
    p = keys.swarm_prefix(swarm)
    rules, subjects, policies = [], [], []
    for name in service_names(agents):
        ids = []
        grants = _grants(swarm, name, ros_domain) + [(["declare_subscriber"], "egress", [f"{p}/**"])]
        for n, (messages, flow, key_exprs) in enumerate(grants):
            rule_id = f"{name}-{n}"
            rules.append(_rule(rule_id, messages, flow, key_exprs))
            ids.append(rule_id)
        subjects.append({"id": name, "cert_common_names": [name], "usernames": [name]})
        policies.append({"id": f"policy-{name}", "rules": ids, "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
