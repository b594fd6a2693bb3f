"""What the rclpy peers share: spinning until a condition holds, and a service call with a bound."""
import time

import rclpy


def spin_until(node, cond, timeout):
    end = time.time() + timeout
    while time.time() < end and not cond():
        rclpy.spin_once(node, timeout_sec=0.05)
    return cond()


def call(node, client, request, timeout=10.0):
    if not client.wait_for_service(timeout_sec=timeout):
        return None
    fut = client.call_async(request)
    spin_until(node, fut.done, timeout)
    return fut.result() if fut.done() else None
