"""Drives ridematch's nodes through their ROS 2 lifecycle services with rclpy (PyPI `ros-rclpy`
on rmw_fastrtps_cpp, ROS 2's own lifecycle_msgs), as `ros2 lifecycle` or a launch system would.

usage: lifecycle_peer.py   (in the test's network namespace, in the environment of docs/ROS.md's rclpy recipe)

The match_maker and demand_generator run with --lifecycle (start unconfigured), the matcher
without (starts active). The peer checks their states and transitions, refuses an unavailable
one, configures and activates match_maker then demand_generator, follows /match_maker's
transition events, waits until the world has run its episode and left, shuts the match_maker and
the matcher down, and prints one JSON object.
"""
import json

import rclpy
from rclpy_util import call, spin_until
from rclpy.node import Node
from lifecycle_msgs.msg import Transition, TransitionEvent
from lifecycle_msgs.srv import ChangeState, GetAvailableStates, GetAvailableTransitions, GetState


def main():
    rclpy.init()
    node = Node("lifecycle_peer")
    clients = {}

    def client(kind, target, service):
        key = (target, service)
        if key not in clients:
            clients[key] = node.create_client(kind, f"/{target}/{service}")
        return clients[key]

    def state(target):
        r = call(node, client(GetState, target, "get_state"), GetState.Request())
        return None if r is None else [r.current_state.id, r.current_state.label]

    def transitions(target, service="get_available_transitions"):
        r = call(node, client(GetAvailableTransitions, target, service), GetAvailableTransitions.Request())
        return None if r is None else [[t.transition.id, t.transition.label, t.start_state.label, t.goal_state.label]
                                       for t in r.available_transitions]

    def change(target, tid=0, label=""):
        req = ChangeState.Request()
        req.transition = Transition(id=tid, label=label)
        r = call(node, client(ChangeState, target, "change_state"), req)
        return None if r is None else r.success

    events = []
    node.create_subscription(TransitionEvent, "/match_maker/transition_event",
                             lambda e: events.append([e.transition.label, e.start_state.label, e.goal_state.label]), 10)
    out = {}
    out["initial"] = {n: state(n) for n in ["match_maker", "demand_generator", "matcher"]}
    out["match_maker_transitions"] = transitions("match_maker")
    r = call(node, client(GetAvailableStates, "match_maker", "get_available_states"), GetAvailableStates.Request())
    out["states"] = None if r is None else [s.label for s in r.available_states]
    out["graph"] = transitions("matcher", "get_transition_graph")
    out["activate_unconfigured"] = change("match_maker", Transition.TRANSITION_ACTIVATE)
    out["configure"] = change("match_maker", Transition.TRANSITION_CONFIGURE)
    out["activate"] = change("match_maker", label="activate")
    out["match_maker_active"] = state("match_maker")
    out["world"] = [change("demand_generator", label="configure"), change("demand_generator", label="activate")]
    # The world runs its one episode and exits: its services go away.
    gone = spin_until(node, lambda: "demand_generator" not in {n for n, _ in node.get_node_names_and_namespaces()}, 240)
    out["world_left"] = gone
    out["shutdown"] = change("match_maker", label="shutdown")
    out["matcher_shutdown"] = change("matcher", Transition.TRANSITION_ACTIVE_SHUTDOWN)
    spin_until(node, lambda: len(events) >= 3, 5)
    out["events"] = events
    print(json.dumps(out))
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
