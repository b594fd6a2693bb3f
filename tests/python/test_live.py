"""The recorder's live view, seen by a viewer of the Foxglove WebSocket protocol (`websockets`).

Run by tests/ros_live.rs inside a private network namespace, beside a four-node episode whose
recorder has `--live`; without LIVE_URL in the environment the tests are skipped.

  LIVE_URL     ws://HOST:PORT of the recorder's live view
  LIVE_BAG     the bag directory the recorder writes (read once the live view has closed)
  LIVE_READY   a file to create once subscribed (the episode starts after it)

`python test_live.py --stall` is the other viewer: it subscribes to everything, then never reads
again, until the recorder stops listening.
"""

import json
import os
import socket
import struct
import sys
import time
from pathlib import Path

import pytest

SUBPROTOCOL = "foxglove.sdk.v1"


def connect(url, **kwargs):
    """Connects, retrying while the recorder is still starting."""
    from websockets.sync.client import connect as ws_connect

    deadline = time.monotonic() + 30
    while True:
        try:
            return ws_connect(url, subprotocols=[SUBPROTOCOL], max_size=None, compression=None, **kwargs)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def subscribe_all(ws):
    """Reads serverInfo and advertise, subscribes to every channel (subscription id = channel id +
    100); returns (serverInfo, channels by id)."""
    info = json.loads(ws.recv())
    advertise = json.loads(ws.recv())
    channels = {c["id"]: c for c in advertise["channels"]}
    ws.send(json.dumps({
        "op": "subscribe",
        "subscriptions": [{"id": cid + 100, "channelId": cid} for cid in channels],
    }))
    return info, advertise, channels


def bag_messages(bag):
    """Per topic, the bag's (log time, data) in file order; and per topic its schema."""
    from mcap.reader import make_reader

    messages, schemas = {}, {}
    for path in sorted(Path(bag).glob("*.mcap")):
        with open(path, "rb") as f:
            for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
                messages.setdefault(channel.topic, []).append((message.log_time, bytes(message.data)))
                schemas[channel.topic] = (schema.name, schema.encoding, schema.data.decode(), channel.message_encoding)
    return messages, schemas


live = pytest.mark.skipif("LIVE_URL" not in os.environ, reason="run by tests/ros_live.rs beside an episode")


@live
def test_a_viewer_connected_for_the_whole_episode_gets_every_bag_message_on_simulated_time():
    from websockets.exceptions import ConnectionClosed

    with connect(os.environ["LIVE_URL"]) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        info, advertise, channels = subscribe_all(ws)
        assert info["op"] == "serverInfo"
        assert "time" in info["capabilities"]
        assert advertise["op"] == "advertise"
        time.sleep(0.5)  # the server takes the subscription within its 20-ms poll
        Path(os.environ["LIVE_READY"]).touch()

        received, clock, statuses, sessions, behind_clock = {}, None, [], [], 0
        while True:
            try:
                frame = ws.recv(timeout=120)
            except ConnectionClosed:
                break  # the recorder finished its bag and stopped listening
            if isinstance(frame, str):
                m = json.loads(frame)
                if m["op"] == "serverInfo":
                    # The episode's bag opened: a new session, its clock starts over.
                    sessions.append(m["sessionId"])
                    clock = None
                elif m["op"] == "advertise":
                    assert {c["id"]: c for c in m["channels"]} == channels, "the channels changed"
                else:
                    statuses.append(m)
                continue
            op = frame[0]
            if op == 2:  # time
                (t,) = struct.unpack_from("<Q", frame, 1)
                assert clock is None or t >= clock, "the server's clock went back"
                clock = t
            elif op == 1:  # message data
                sub, log_time = struct.unpack_from("<IQ", frame, 1)
                topic = channels[sub - 100]["topic"]
                received.setdefault(topic, []).append((log_time, frame[13:]))
                behind_clock += clock is not None and log_time <= clock
            else:
                pytest.fail(f"unknown binary opcode {op}")

    assert not statuses, f"the server warned: {statuses}"
    assert len(sessions) == 1 and sessions[0].startswith("live-"), f"one episode, one new session: {sessions}"
    bag, schemas = bag_messages(os.environ["LIVE_BAG"])
    # Every bag topic is advertised with the bag's schema, as CDR with a ros2msg schema.
    assert {c["topic"] for c in channels.values()} == set(schemas)
    for c in channels.values():
        name, encoding, text, message_encoding = schemas[c["topic"]]
        assert (c["encoding"], c["schemaEncoding"]) == ("cdr", "ros2msg") == (message_encoding, encoding)
        assert (c["schemaName"], c["schema"]) == (name, text), c["topic"]
    # The map and the ticks, and every other topic: the same messages, bytes and log times.
    for topic in ["/ride/map", "/ride/tick", "/ride/stats"]:
        assert len(received.get(topic, [])) > 100, topic
    for topic, messages in bag.items():
        assert received.get(topic, []) == messages, f"{topic}: {len(received.get(topic, []))} live, {len(messages)} in the bag"
    # Simulated time: seconds since the episode's start, not the wall clock.
    last = max(t for m in bag.values() for t, _ in m)
    assert clock == last < 10**13
    total = sum(len(m) for m in received.values())
    assert behind_clock == total, "every message came at or after the server's clock reached it"


def listening(port):
    """Whether something listens on TCP `port` (this network namespace's /proc/net/tcp)."""
    want = f":{port:04X}"
    for table in ["/proc/net/tcp", "/proc/net/tcp6"]:
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        if any(r.split()[1].endswith(want) and r.split()[3] == "0A" for r in rows):
            return True
    return False


def stall(url):
    """Subscribes to everything, then reads nothing more until the server stops listening."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    # A tiny receive window: what the viewer does not read stays with the server.
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    host, port = url.removeprefix("ws://").rstrip("/").rsplit(":", 1)
    deadline = time.monotonic() + 30
    while True:
        try:
            sock.connect((host, int(port)))
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    # max_queue=1: websockets stops reading the socket once one frame waits unread.
    ws = connect(url, sock=sock, max_queue=1)
    subscribe_all(ws)
    print(json.dumps({"subscribed": True}), flush=True)
    while listening(int(port)):
        time.sleep(0.5)
    sock.close()


if __name__ == "__main__":
    if sys.argv[1:2] == ["--stall"]:
        stall(os.environ["LIVE_URL"])
    else:
        sys.exit(pytest.main([__file__, *sys.argv[1:]]))
