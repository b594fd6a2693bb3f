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


def call_retrying(node, client, request, attempts=3, timeout=10.0):
    """`call`, asked again when no reply comes; returns (reply or None, attempts used).

    A DDS service is two topics, and a reply written before the server has matched this client's
    reply reader is lost for good: rmw_fastrtps servers wait a moment for that match, ros2-client's
    do not, and on a loaded machine the match can lag the request. A client that hears nothing
    asks again, as `ros2 param get` users do."""
    for attempt in range(1, attempts + 1):
        reply = call(node, client, request, timeout)
        if reply is not None:
            return reply, attempt
    return None, attempts
