"""A genuine rclpy node (PyPI `ros-rclpy` on rmw_fastrtps_cpp) next to a live ridematch episode,
using the `ridematch_msgs` Python types the real rosidl generators built from msg/.

usage: rclpy_peer.py   (beside a live episode, in the environment of docs/ROS.md's rclpy recipe;
                        the test runs it in a private network namespace)

Before it subscribes (the world waits for its readers, so all nodes are up) it lists the nodes,
the writers of every topic with the node they belong to and their type hash, and reads every
node's parameters through the standard parameter services. Then it subscribes to every world
topic (reliable, KeepLast(16384), as the world offers them) and to /clock with use_sim_time
(/ride/tick last, once the other readers have matched their writers),
follows the episode to its last /ride/tick, and calls /match/match_batch with a pool taken from
what it received (the test keeps the matcher serving). Prints one JSON object.
"""
import json
import time

import rclpy
from rclpy_util import call, call_retrying, spin_until
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rcl_interfaces.srv import GetParameters, ListParameters
from rosgraph_msgs.msg import Clock
from ridematch_msgs.msg import DriverState, Episode, RideEvent, RideRequest, WorldTick
from ridematch_msgs.srv import MatchBatch

STREAM = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=16384, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
TOPICS = ["/ride/episode", "/ride/requests", "/ride/driver_states", "/ride/events", "/ride/tick", "/clock",
          "/match/decisions", "/match/assignments"]
NODES = ["demand_generator", "match_maker", "matcher", "recorder"]


def main():
    started = time.monotonic()
    rclpy.init()
    node = Node("rclpy_peer", parameter_overrides=[Parameter("use_sim_time", Parameter.Type.BOOL, True)])
    # Before subscribing (the world waits for this peer's readers, so every node is up): the
    # graph, every writer with its node and type hash, and each node's parameters.
    # When each node's name first appeared (seconds from start), for the test's failure message.
    seen_at = {}

    def all_named():
        now = round(time.monotonic() - started, 1)
        for n, _ns in node.get_node_names_and_namespaces():
            seen_at.setdefault(n, now)
        return set(NODES) <= set(seen_at)

    spin_until(node, all_named, 60)
    # A writer shows up (DDS discovery) before the node it belongs to is known (ros_discovery_info
    # comes separately): wait until every topic's writers are attributed to a node.
    def attributed(t):
        infos = node.get_publishers_info_by_topic(t)
        return infos and all(i.node_name in NODES for i in infos)

    spin_until(node, lambda: all(attributed(t) for t in TOPICS), 20)
    names = sorted(n for n, _ns in node.get_node_names_and_namespaces())
    writers = {}
    for t in TOPICS:
        writers[t] = [{"node": i.node_name, "namespace": i.node_namespace, "type": i.topic_type,
                       "type_hash": str(i.topic_type_hash)} for i in node.get_publishers_info_by_topic(t)]
    params, param_attempts = {}, {}
    for n in NODES:
        listed, tries = call_retrying(node, node.create_client(ListParameters, f"/{n}/list_parameters"),
                                      ListParameters.Request())
        param_attempts[n] = tries
        if listed is None:
            params[n] = None
            continue
        req = GetParameters.Request()
        req.names = list(listed.result.names)
        values, tries = call_retrying(node, node.create_client(GetParameters, f"/{n}/get_parameters"), req)
        param_attempts[n] += tries
        params[n] = {k: _value(v) for k, v in zip(req.names, values.values if values else [])}

    # How long the graph and parameter queries took (the world waits for this peer's readers).
    before_subscribing_s = time.monotonic() - started
    got = {"requests": [], "driver_states": [], "events": [], "ticks": [], "clock": [], "episode": []}
    subs = {
        "requests": node.create_subscription(RideRequest, "/ride/requests", got["requests"].append, STREAM),
        "driver_states": node.create_subscription(DriverState, "/ride/driver_states", got["driver_states"].append,
                                                  STREAM),
        "events": node.create_subscription(RideEvent, "/ride/events", got["events"].append, STREAM),
        "clock": node.create_subscription(Clock, "/clock", got["clock"].append, STREAM),
        "episode": node.create_subscription(Episode, "/ride/episode", got["episode"].append, LATCHED),
    }
    subscribed = time.monotonic()
    # The world starts once it has matched this peer's readers of its four streams; a match is
    # two-sided, so /ride/tick (the fourth) is only subscribed once Fast DDS has matched the
    # world's writers here too: then nothing the world sends can arrive before this side knows it.
    matched = lambda: {k: sub.get_publisher_count() for k, sub in subs.items()}
    spin_until(node, lambda: all(n >= 1 for n in matched().values()), 30)
    matched_before_tick = matched()
    subs["ticks"] = node.create_subscription(WorldTick, "/ride/tick", got["ticks"].append, STREAM)
    # The whole episode, then stragglers (the world publishes /clock right after its last tick).
    spin_until(node, lambda: got["ticks"] and got["ticks"][-1].done, 180)
    if not got["ticks"]:
        # Nothing to compare: say what this side saw, for the test's failure message.
        print(json.dumps({"failed": "no /ride/tick sample arrived", "after_subscribing_s": round(time.monotonic() - subscribed, 1),
                          "before_subscribing_s": round(before_subscribing_s, 1), "nodes": names, "writers": writers,
                          "matched_writers_before_tick": matched_before_tick, "matched_writers": matched(),
                          "counts": {k: len(v) for k, v in got.items()}}))
        node.destroy_node()
        rclpy.shutdown()
        return
    last = got["ticks"][-1]
    spin_until(node, lambda: len(got["requests"]) >= last.requests_total and len(got["driver_states"]) >= last.driver_states_total
               and len(got["events"]) >= last.events_total and len(got["clock"]) >= len(got["ticks"]), 10)
    sim_now = node.get_clock().now().nanoseconds

    # MatchBatch with a pool from what was seen: the first 20 requests, the first 20 idle drivers.
    pool_requests = got["requests"][:20]
    idle = [d for d in got["driver_states"] if d.status == DriverState.IDLE][:20]
    ep = got["episode"][0] if got["episode"] else None
    req = MatchBatch.Request()
    req.mode, req.speed_mps, req.min_ddr, req.pickup_cost = "hailing", 40 / 3.6, 0.5, "per-rider"
    req.requests, req.drivers = pool_requests, idle
    resp = call(node, node.create_client(MatchBatch, "/match/match_batch"), req)
    print(json.dumps({
        "before_subscribing_s": round(before_subscribing_s, 1),
        "nodes": names,
        "nodes_seen_at_s": seen_at,
        "writers": writers,
        "parameters": params,
        "parameter_attempts": param_attempts,
        "counts": {k: len(v) for k, v in got.items()},
        "totals": {"requests": last.requests_total, "driver_states": last.driver_states_total, "events": last.events_total,
                   "ticks": last.tick + 1, "done": last.done},
        "sim_now_ns": sim_now,
        "last_clock_ns": got["clock"][-1].clock.sec * 1_000_000_000 + got["clock"][-1].clock.nanosec if got["clock"] else None,
        "episode_run_id": ep.run_id if ep else None,
        "batch": {
            "mode": "hailing", "distance": "road", "speed_kmh": 40, "min_ddr": 0.5,
            "requests": [{"id": r.id, "origin": {"lon": r.origin_lon, "lat": r.origin_lat},
                          "destination": {"lon": r.destination_lon, "lat": r.destination_lat}} for r in pool_requests],
            "drivers": [{"id": d.id, "position": {"lon": d.lon, "lat": d.lat}} for d in idle],
        },
        "service": None if resp is None else {
            "ok": resp.ok, "error": resp.error, "f_pick_s": resp.f_pick_s,
            "assignments": sorted([a.driver, list(a.requests)] for a in resp.assignments),
        },
    }))
    node.destroy_node()
    rclpy.shutdown()


def _value(v):
    # rcl_interfaces/ParameterValue: the field named by its type.
    kinds = {1: "bool_value", 2: "integer_value", 3: "double_value", 4: "string_value"}
    return getattr(v, kinds[v.type]) if v.type in kinds else None


if __name__ == "__main__":
    main()
