"""The router config's rules, read as zenoh 1.10 parses them: who may publish which key of schemas/keys.py.

`permitted` follows zenoh's decision order (an explicit deny wins, then an allow, then the default); the
loopback tests in test_router_acl.py check the same decisions on a running router.
"""

from __future__ import annotations

import pytest
import zenoh

from schemas import keys
from tests.deploy.helpers import USERS, router_config

SERVICES = tuple(u for u in USERS if u != "laptop")
CFG = router_config()
ACL = CFG["access_control"]


def example_key(stream: keys.Stream, name: str = "x") -> str:
    fill = {"bus": "vehicle", "antenna": "1", "service": name}
    return stream.key(**{c[1:-1]: fill.get(c[1:-1], "x") for c in stream.template.split("/") if c[0] == "{"})


def permitted(user: str, message: str, key: str, flow: str = "ingress") -> bool:
    subjects = {s["id"] for s in ACL["subjects"] if user in (s.get("usernames") or [])}
    rule_ids = {r for p in ACL["policies"] if subjects & set(p["subjects"]) for r in p["rules"]}
    target = zenoh.KeyExpr(key)
    matching = [
        r["permission"] for r in ACL["rules"]
        if r["id"] in rule_ids and message in r["messages"] and flow in (r.get("flows") or [flow])
        and any(zenoh.KeyExpr(k).includes(target) for k in r["key_exprs"])
    ]
    if "deny" in matching:
        return False
    return "allow" in matching or ACL["default_permission"] == "allow"


def test_closed_by_default_with_passwords_and_no_scouting() -> None:
    assert ACL["enabled"] is True
    assert ACL["default_permission"] == "deny"
    assert CFG["transport"]["auth"]["usrpwd"]["dictionary_file"]
    assert CFG["scouting"]["multicast"]["enabled"] is False
    assert CFG["scouting"]["gossip"]["enabled"] is False
    assert CFG["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"]


def test_every_user_has_exactly_one_subject_and_a_policy() -> None:
    named = [u for s in ACL["subjects"] for u in (s.get("usernames") or [])]
    assert sorted(named) == sorted(USERS)
    with_policy = {s for p in ACL["policies"] for s in p["subjects"]}
    assert {s["id"] for s in ACL["subjects"]} == with_policy


# Who publishes each stream (the architecture's table, plus the VN-300's own GNSS time and reference origin).
PUBLISHERS: dict[str, set[str]] = {
    keys.RAW_CAN.template: {"gateway"},
    keys.RAW_VN300.template: {"ins"},
    keys.RAW_OUSTER_LIDAR.template: {"lidar"},
    keys.RAW_OUSTER_IMU.template: {"lidar"},
    keys.RAW_OUSTER_META.template: {"lidar", "sim"},
    keys.WHEELS.template: {"gateway"},
    keys.STEERING.template: {"gateway"},
    keys.BRAKES.template: {"gateway"},
    keys.CORREVIT.template: {"gateway"},
    keys.GNSS_TIME.template: {"gateway", "ins"},
    keys.IMU.template: {"ins"},
    keys.GNSS_FIX.template: {"ins"},
    keys.ENU_REF.template: {"ins"},
    keys.HEADING.template: {"ins"},
    keys.INS.template: {"ins"},
    keys.LIDAR_POINTS.template: {"lidar"},
    keys.LIDAR_IMU.template: {"lidar"},
    keys.CONES.template: {"lidar"},
    keys.LIDAR_ODOMETRY.template: {"lidar"},
    keys.LIDAR_OBSTACLES.template: {"lidar"},
    keys.STATE.template: {"estimator"},
    keys.ESTIMATOR_FILTER.template: {"estimator"},
    keys.SLAM_MAP.template: {"slam"},
    keys.SLAM_POSE.template: {"slam"},
    keys.TRUTH_STATE.template: {"sim"},
    keys.TRUTH_CONES.template: {"sim"},
    keys.TRUTH_ORIGIN.template: {"sim"},
    keys.CLOCK.template: {"sim"},
    keys.CAN_COMMAND.template: {"control"},  # the only commanding service; never the laptop
    keys.CAN_TX.template: {"gateway"},
    keys.PLANNED_PATH.template: {"planner"},
    keys.AS_STATUS.template: {"control"},
}


def test_every_stream_has_a_publisher_entry() -> None:
    assert {s.template for s in keys.STREAMS} - {keys.HEALTH.template} == set(PUBLISHERS)


@pytest.mark.parametrize("stream", [s for s in keys.STREAMS if s.template in PUBLISHERS], ids=lambda s: s.template)
def test_each_key_is_publishable_by_its_services_only_and_readable_by_all(stream: keys.Stream) -> None:
    key = example_key(stream)
    assert {u for u in USERS if permitted(u, "put", key)} == PUBLISHERS[stream.template]
    assert all(permitted(u, "declare_subscriber", stream.pattern) for u in USERS)
    assert all(permitted(u, "put", key, flow="egress") for u in USERS)
    # publishers learn of subscribers through these; without them a declared publisher stops sending
    assert all(permitted(u, "declare_subscriber", stream.pattern, flow="egress") for u in USERS)


@pytest.mark.parametrize("user", USERS)
def test_health_and_liveliness_only_under_ones_own_name(user: str) -> None:
    own = {u: permitted(user, "put", example_key(keys.HEALTH, u)) for u in SERVICES}
    tokens = {u: permitted(user, "liveliness_token", keys.ALIVE.format(service=u)) for u in SERVICES}
    expected = {u: u == user for u in SERVICES}
    assert own == expected
    assert tokens == expected
    assert permitted(user, "liveliness_query", keys.ALIVE_PATTERN)
    assert permitted(user, "liveliness_token", keys.ALIVE.format(service="gateway"), flow="egress")


def test_the_laptop_may_note_but_not_serve_queries() -> None:
    assert permitted("laptop", "put", "fsd/laptop/marker")
    assert not permitted("laptop", "declare_queryable", "fsd/state")
    assert not permitted("laptop", "delete", "fsd/state")


@pytest.mark.parametrize("stream", keys.LATCHED, ids=lambda s: s.template)
def test_every_latched_key_may_be_asked_for_and_answered_by_the_services(stream: keys.Stream) -> None:
    key = example_key(stream)
    for user in ("gateway", "ins", "lidar", "estimator", "slam", "sim", "recorder"):
        assert permitted(user, "query", key) and permitted(user, "declare_queryable", key), (user, key)
    assert not permitted("laptop", "query", key) and not permitted("laptop", "declare_queryable", key)
