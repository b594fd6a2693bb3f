"""An independent DDS peer for ridematch's interop tests: Cyclone DDS (PyPI `cyclonedds`), with
message classes built here from the `.msg`/`.srv` files of msg/ by this file's own parser (not
from the Rust code), so a layout mistake on either side shows up as a failed decode.

usage: dds_peer.py SCENARIO [--domain N]

Scenarios (each prints one JSON object on stdout; the Rust test asserts on it):
  crafted-world        plays the world towards a running match_maker + matcher: publishes an
                       episode, valid and malformed requests/driver states, ticks; reads the
                       decisions and assignments; calls MatchBatch directly (rmw_cyclonedds
                       request/reply mapping: 16-byte header of client guid + sequence number).
  observer             listens to a running episode's /ride/* topics like an rclpy tool would,
                       decodes everything, and calls MatchBatch with a pool taken from them.
  crafted-match-maker  plays the match_maker towards a running demand_generator, sending it bad
                       decisions and assignments among good ones.
  intruder             a foreign participant next to a real episode (all four nodes): it
                       pre-publishes decisions and batches, tries to join as a second
                       match_maker, assigns a real idle driver to a real waiting request, forges
                       a `done` tick at tick 300 and a tick stamped 1,000,000, and publishes an
                       episode whose run id is a path. Prints what it sent.
  fuzz-world           plays the world towards match_maker + matcher: joins properly, then 2,000
                       samples of random field values on each of requests, driver states,
                       events and ticks (ticks all from the future), then `done`. Seeded.
  fuzz-match-maker     joins a running demand_generator as its match_maker and sends, every
                       tick, random decisions and batches before the valid decision. Seeded.
  big-batch            a world of 10,000 idle drivers and 10,000 requests towards match_maker +
                       matcher: their MatchBatch and Assignments carry 10,000 assignments in
                       parts; then MatchBatch called in parts and as one fragmented sample.
  outsider             an unauthenticated participant next to a secured episode: reads every
                       world topic, sends decisions, assignments and a JOINED; prints what
                       it received.
  flood                a foreign participant that floods a real episode: 100,000 valid-looking
                       requests and 100,000 decisions for far-future ticks before it starts, as
                       many again at tick 100. Prints what it sent.
  unhearing            a participant that looks like a ROS 2 one (a ros_discovery_info writer
                       and reader) but never sends its ros_discovery_info, as a Fast DDS peer
                       that lost a node's first endpoints behaves towards that node; it stays
                       for --seconds. Prints how long it stayed.

Run inside the test's network namespace; discovery is configured for loopback unicast.
"""
import argparse
import collections.abc
import csv
import dataclasses
import json
import math
import os
import sys
import tempfile
import time
import types
import typing
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

CONFIG = """<CycloneDDS><Domain id="any"><General><Interfaces><NetworkInterface name="lo"/></Interfaces>
<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>
<MaxAutoParticipantIndex>30</MaxAutoParticipantIndex><Peers><Peer address="127.0.0.1"/></Peers></Discovery></Domain></CycloneDDS>"""
_cfg = Path(tempfile.gettempdir()) / f"ridematch-cyclone-{os.getpid()}.xml"
_cfg.write_text(CONFIG)
os.environ["CYCLONEDDS_URI"] = f"file://{_cfg}"

import cyclonedds.idl.types as T  # noqa: E402
from cyclonedds.core import Policy, Qos  # noqa: E402
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.idl import IdlStruct  # noqa: E402
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402
from cyclonedds.util import duration  # noqa: E402

PRIMITIVES = {
    "bool": bool, "byte": T.uint8, "char": T.uint8, "uint8": T.uint8, "int8": T.int8,
    "int16": T.int16, "uint16": T.uint16, "int32": T.int32, "uint32": T.uint32,
    "int64": T.int64, "uint64": T.uint64, "float32": T.float32, "float64": T.float64, "string": str,
}
CLASSES = {}


def make_class(pkg, kind, name, text):
    fields, consts = [], {}
    for line in text.splitlines():
        line = line.split("#")[0].strip()
        if not line:
            continue
        ty, rest = line.split(None, 1)
        if "=" in rest:
            k, v = rest.split("=")
            consts[k.strip()] = int(v)
            continue
        # T[], T[<=N]: sequences (bounds are checked by the nodes, not here); string<=N: a string.
        seq = "[" in ty
        base = ty.split("[")[0] if seq else ty
        base = base.split("<=")[0]
        if base in PRIMITIVES:
            py = PRIMITIVES[base]
        else:
            key = base if "/" in base else f"{pkg}/{base}"
            py = CLASSES[key]
        fields.append((rest.strip(), T.sequence[py] if seq else py))
    return fields, consts


def default_of(ty):
    """A field's zero value, as rosidl gives every field one (so a new field is never an error)."""
    if isinstance(ty, type) and issubclass(ty, IdlStruct):
        return dataclasses.field(default_factory=ty)
    base = typing.get_args(ty)[0] if typing.get_origin(ty) is typing.Annotated else ty
    if typing.get_origin(base) in (list, collections.abc.Sequence):
        return dataclasses.field(default_factory=list)
    return {str: "", bool: False, float: 0.0, int: 0}[base]


def define(pkg, kind, name, fields, consts):
    def body(ns):
        ns["__annotations__"] = dict(fields)
        ns.update({f: default_of(ty) for f, ty in fields})
        ns.update(consts)
    cls = types.new_class(name, (IdlStruct,), {"typename": f"{pkg}::{kind}::dds_::{name}_"}, body)
    cls = dataclasses.dataclass(cls)
    CLASSES[f"{pkg}/{name}"] = cls
    return cls


def load_types():
    define("builtin_interfaces", "msg", "Time", [("sec", T.int32), ("nanosec", T.uint32)], {})
    define("rosgraph_msgs", "msg", "Clock", [("clock", CLASSES["builtin_interfaces/Time"])], {})
    define("rcl_interfaces", "msg", "Log", [("stamp", CLASSES["builtin_interfaces/Time"]), ("level", T.uint8), ("name", str),
                                            ("msg", str), ("file", str), ("function", str), ("line", T.uint32)], {})
    pending = sorted((ROOT / "msg" / "msg").glob("*.msg"))
    while pending:  # define in dependency order
        rest = []
        for p in pending:
            try:
                f, c = make_class("ridematch_msgs", "msg", p.stem, p.read_text())
            except KeyError:
                rest.append(p)
                continue
            define("ridematch_msgs", "msg", p.stem, f, c)
        assert len(rest) < len(pending), f"unresolvable types: {rest}"
        pending = rest
    req, resp = (ROOT / "msg" / "srv" / "MatchBatch.srv").read_text().split("\n---\n")
    header = [("client_guid", T.uint64), ("sequence_number", T.int64)]
    for name, part in (("MatchBatch_Request", req), ("MatchBatch_Response", resp)):
        f, c = make_class("ridematch_msgs", "srv", name, part)
        define("ridematch_msgs", "srv", name, header + f, c)


load_types()
Msg = types.SimpleNamespace(**{k.split("/")[1]: v for k, v in CLASSES.items()})


def stamp(t):
    return Msg.Time(sec=t, nanosec=0)


class Peer:
    def __init__(self, domain):
        self.dp = DomainParticipant(domain)
        self.stream = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(16384), Policy.Durability.Volatile)
        self.latched = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(1), Policy.Durability.TransientLocal)
        # /ridematch/progress, /ridematch/recorder_progress: streams with history for late readers (JOINED).
        self.history = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(16384), Policy.Durability.TransientLocal)

    def qos(self, topic, latched):
        return self.history if topic in ("rt/ridematch/progress", "rt/ridematch/recorder_progress") else self.latched if latched else self.stream

    def writer(self, topic, cls, latched=False):
        return DataWriter(self.dp, Topic(self.dp, topic, cls), qos=self.qos(topic, latched))

    def reader(self, topic, cls, latched=False):
        return DataReader(self.dp, Topic(self.dp, topic, cls), qos=self.qos(topic, latched))


def wait_matched(endpoints, timeout=20.0):
    end = time.time() + timeout
    while time.time() < end:
        if all((e.get_matched_subscriptions() if isinstance(e, DataWriter) else e.get_matched_publications()) for e in endpoints):
            time.sleep(0.3)  # let the matches settle on both sides
            return
        time.sleep(0.02)
    raise SystemExit("peer: the ridematch nodes were not discovered")


def take(reader, n=10000):
    """Valid samples only (a writer going away delivers 'invalid' lifecycle samples)."""
    return [s for s in reader.take(N=n) if isinstance(s, IdlStruct)]


def take_until(reader, pred, timeout=20.0):
    end, got = time.time() + timeout, []
    while time.time() < end:
        for s in take(reader, 1000):
            got.append(s)
            if pred(s):
                return got
        time.sleep(0.002)
    raise SystemExit(f"peer: timed out on {reader.topic.name} after {len(got)} samples")


class MatchBatchClient:
    """rmw_cyclonedds request/reply: rq/<name>Request and rr/<name>Reply with a 16-byte header."""

    def __init__(self, peer, service="/match/match_batch"):
        self.w = DataWriter(peer.dp, Topic(peer.dp, f"rq{service}Request", Msg.MatchBatch_Request), qos=peer.stream)
        self.r = DataReader(peer.dp, Topic(peer.dp, f"rr{service}Reply", Msg.MatchBatch_Response), qos=peer.stream)
        self.guid, self.seq = 0x0123456789ABCDEF, 0
        wait_matched([self.w, self.r])

    def call(self, **fields):
        self.seq += 1
        self.w.write(Msg.MatchBatch_Request(client_guid=self.guid, sequence_number=self.seq, **fields))
        got = take_until(self.r, lambda s: s.sequence_number == self.seq and s.client_guid == self.guid)
        return got[-1]


def nodes():
    with open(ROOT / "data" / "road_nodes.csv") as f:
        return {int(r["node"]): r for r in csv.DictReader(f)}


NOWHERE = {"zone": 0, "lat": 0.0, "lon": 0.0}


def request(net, rid, t, o, d, **override):
    net = {**net, o: net.get(o, NOWHERE), d: net.get(d, NOWHERE)}
    m = Msg.RideRequest(stamp=stamp(t), id=rid, origin_node=o, destination_node=d,
                        origin_zone=int(net[o]["zone"]), destination_zone=int(net[d]["zone"]),
                        origin_lat=float(net[o]["lat"]), origin_lon=float(net[o]["lon"]),
                        destination_lat=float(net[d]["lat"]), destination_lon=float(net[d]["lon"]))
    for k, v in override.items():
        setattr(m, k, v)
    return m


def driver(net, did, t, node, status=0, **override):
    m = Msg.DriverState(stamp=stamp(t), id=did, status=status, node=node, zone=int(net[node]["zone"]),
                        lat=float(net[node]["lat"]), lon=float(net[node]["lon"]))
    for k, v in override.items():
        setattr(m, k, v)
    return m


def asdict(x):
    if dataclasses.is_dataclass(x):
        return {f.name: asdict(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, list):
        return [asdict(v) for v in x]
    return x


def episode(net, **kw):
    e = dict(run_id="peer", nonce=0x5EED0F0DD5EED, mode="hailing", seed=1, weekday=2, start_s=30600, duration_s=3, demand_scale=1.0,
             supply_scale=1.0, fleet="exogenous", cancel_after_s=300, driver_patience_s=600,
             speed_mps=40 / 3.6, min_ddr=0.5, pickup_cost="per-rider", scenario="custom", warmup_s=0, warmup_policy="fixed:30",
             drain=False, rates="step", cancel_penalty_s=0.0, shocks=[], road_nodes=len(net), clock_factor=0.0)
    e.update(kw)
    return Msg.Episode(**e)


def world_writers(peer):
    """The writers of a world: episode, requests, driver states, events, ticks."""
    return (peer.writer("rt/ride/episode", Msg.Episode, latched=True), peer.writer("rt/ride/requests", Msg.RideRequest),
            peer.writer("rt/ride/driver_states", Msg.DriverState), peer.writer("rt/ride/events", Msg.RideEvent),
            peer.writer("rt/ride/tick", Msg.WorldTick))


def crafted_world(peer):
    net = nodes()
    w_ep, w_req, w_drv, w_ev, w_tick = world_writers(peer)
    # A writer of a different layout under the request type's name: its samples cannot decode.
    Bogus = define("ridematch_msgs", "msg", "RideRequest", [("stamp", Msg.Time)], {})
    w_bogus = DataWriter(peer.dp, Topic(peer.dp, "rt/ride/requests", Bogus), qos=peer.stream)
    r_dec = peer.reader("rt/match/decisions", Msg.MatchDecision)
    r_asg = peer.reader("rt/match/assignments", Msg.Assignments)
    r_log = DataReader(peer.dp, Topic(peer.dp, "rt/rosout", Msg.Log), qos=Qos(
        Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(1000), Policy.Durability.TransientLocal))
    r_prog = peer.reader("rt/ridematch/progress", Msg.Progress)
    wait_matched([w_req, w_drv, w_ev, w_tick, r_dec, r_asg, w_bogus, r_prog])
    ep = episode(net)
    w_ep.write(ep)
    # As the world does: start only once the match_maker joined this episode.
    joined = take_until(r_prog, lambda p: p.kind == Msg.Progress.JOINED and p.episode == ep.nonce)
    sent = [0, 0, 0]

    def req(m):
        w_req.write(m)
        sent[0] += 1

    def drv(m):
        w_drv.write(m)
        sent[1] += 1

    # Tick 0: two good requests and drivers, then one bad sample per reason.
    req(request(net, 1, 0, 100, 2000))
    req(request(net, 2, 0, 3000, 500))
    drv(driver(net, 11, 0, 100))
    drv(driver(net, 12, 0, 3000))
    req(request(net, 3, 0, 999_999, 500))                      # unknown_node
    req(request(net, 4, 0, 100, 2000, origin_lat=math.nan))    # bad_coordinates
    req(request(net, 5, 0, 100, 2000, origin_zone=9999))       # zone_mismatch
    req(request(net, 1, 0, 100, 2000))                         # duplicate_id
    drv(driver(net, 13, 0, 100, status=9))                     # bad_field
    req(request(net, 6, 0, 100, 2000, stamp=Msg.Time(sec=0, nanosec=5)))  # bad_stamp
    w_bogus.write(Bogus(stamp=stamp(0)))                       # undecodable (no known sender: not in the totals)
    w_tick.write(Msg.WorldTick(stamp=stamp(0), tick=0, requests_total=sent[0], driver_states_total=sent[1], events_total=0, done=False, last_match_tick=-1, last_dispatch_tick=-1))
    asg = take_until(r_asg, lambda s: s.tick == 0)
    dec = take_until(r_dec, lambda s: s.tick == 0)
    # Tick 1: a request stamped in the past (time_backwards), a good one far from any driver.
    req(request(net, 7, 0, 100, 2000))
    req(request(net, 8, 1, 2500, 10))
    w_tick.write(Msg.WorldTick(stamp=stamp(1), tick=1, requests_total=sent[0], driver_states_total=sent[1], events_total=0, done=False, last_match_tick=-1, last_dispatch_tick=-1))
    dec += take_until(r_dec, lambda s: s.tick == 1)

    # The service, called directly: a good pool, then a malformed one.
    client = MatchBatchClient(peer)
    good = client.call(mode="hailing", speed_mps=40 / 3.6, min_ddr=0.5, pickup_cost="per-rider",
                       requests=[request(net, 21, 0, 100, 2000), request(net, 22, 0, 3000, 500)],
                       drivers=[driver(net, 31, 0, 3000), driver(net, 32, 0, 100)])
    bad = client.call(mode="hailing", speed_mps=40 / 3.6, min_ddr=0.5, pickup_cost="per-rider",
                      requests=[request(net, 21, 0, 100, 2000, destination_lon=math.inf)], drivers=[driver(net, 31, 0, 3000)])
    nomode = client.call(mode="teleport", speed_mps=1.0, min_ddr=0.5, pickup_cost="per-rider", requests=[], drivers=[])
    w_tick.write(Msg.WorldTick(stamp=stamp(2), tick=2, requests_total=sent[0], driver_states_total=sent[1], events_total=0, done=True, last_match_tick=-1, last_dispatch_tick=-1))
    time.sleep(0.2)
    logs = [f"{m.name}: {m.msg}" for m in take(r_log) if m.level == 30]
    print(json.dumps({
        "joined": asdict(joined[-1]),
        "rosout_warnings": logs,
        "assignments": [asdict(a) for a in asg[-1].assignments],
        "decisions": [asdict(d) for d in dec],
        "service_good": asdict(good),
        "service_bad": {"ok": bad.ok, "error": bad.error},
        "service_bad_mode": {"ok": nomode.ok, "error": nomode.error},
    }))


def observer(peer):
    r_req = peer.reader("rt/ride/requests", Msg.RideRequest)
    r_drv = peer.reader("rt/ride/driver_states", Msg.DriverState)
    r_ev = peer.reader("rt/ride/events", Msg.RideEvent)
    r_tick = peer.reader("rt/ride/tick", Msg.WorldTick)
    r_ep = peer.reader("rt/ride/episode", Msg.Episode, latched=True)
    r_clock = peer.reader("rt/clock", Msg.Clock)
    wait_matched([r_req, r_drv, r_ev, r_tick])
    reqs, drvs, evs, ticks, clock = [], [], [], [], []
    end = time.time() + 60
    while time.time() < end and not (ticks and ticks[-1].done):
        reqs += take(r_req, 10000)
        drvs += take(r_drv, 10000)
        evs += take(r_ev, 10000)
        ticks += take(r_tick, 10000)
        clock += take(r_clock, 10000)
        time.sleep(0.002)
    # DDS orders samples per writer, not across topics: like the match-maker, keep reading until
    # the last tick's totals are in (and /clock, published right after that tick), or 10 s.
    end = time.time() + 10
    while time.time() < end:
        reqs += take(r_req, 10000)
        drvs += take(r_drv, 10000)
        evs += take(r_ev, 10000)
        clock += take(r_clock, 10000)
        last = ticks[-1] if ticks else None
        if last and len(reqs) >= last.requests_total and len(drvs) >= last.driver_states_total and len(evs) >= last.events_total \
                and len(clock) >= len(ticks):
            break
        time.sleep(0.01)
    ep = take(r_ep, 1)
    # A pool from what was seen: the first 20 requests and the first 20 idle drivers.
    idle = [d for d in drvs if d.status == 0][:20]
    client = MatchBatchClient(peer)
    resp = client.call(mode="hailing", speed_mps=40 / 3.6, min_ddr=0.5, pickup_cost="per-rider", requests=reqs[:20], drivers=idle)
    last = ticks[-1]
    print(json.dumps({
        "episode": asdict(ep[0]) if ep else None,
        "requests": len(reqs), "driver_states": len(drvs), "events": len(evs), "ticks": len(ticks), "clock": len(clock),
        "totals": [last.requests_total, last.driver_states_total, last.events_total], "done": last.done,
        "request_ids_increase": all(a.id < b.id for a, b in zip(reqs, reqs[1:])),
        "service": {"ok": resp.ok, "error": resp.error, "assignments": len(resp.assignments), "pool": [len(reqs[:20]), len(idle)]},
    }))


def crafted_match_maker(peer):
    r_tick = peer.reader("rt/ride/tick", Msg.WorldTick)
    r_req = peer.reader("rt/ride/requests", Msg.RideRequest)
    r_drv = peer.reader("rt/ride/driver_states", Msg.DriverState)
    r_ev = peer.reader("rt/ride/events", Msg.RideEvent)
    w_dec = peer.writer("rt/match/decisions", Msg.MatchDecision)
    w_asg = peer.writer("rt/match/assignments", Msg.Assignments)
    w_prog = peer.writer("rt/ridematch/progress", Msg.Progress)
    r_ep = peer.reader("rt/ride/episode", Msg.Episode, latched=True)
    wait_matched([r_tick, r_req, r_drv, r_ev, w_dec, w_asg])
    # Join the episode as a match_maker does (the world starts tick 0 once it sees this).
    ep = take_until(r_ep, lambda e: True)[-1]
    progress = lambda kind, t: Msg.Progress(stamp=stamp(t), node="/match_maker", role=Msg.Progress.ROLE_MATCH_MAKER,
                                            kind=kind, episode=ep.nonce, tick=t)
    w_prog.write(progress(Msg.Progress.JOINED, 0))
    waiting, idle, busy = {}, {}, set()
    sent_bad, t_done = [], None
    while t_done is None:
        for r in take(r_req, 10000):
            waiting[r.id] = r
        for d in take(r_drv, 10000):
            if d.status == 0:
                idle[d.id] = d
            else:
                idle.pop(d.id, None)
                busy.add(d.id)
        for e in take(r_ev, 10000):
            if e.kind in (1, 4):
                waiting.pop(e.request, None)
        for tk in take(r_tick, 100):
            if tk.done:
                t_done = tk.tick
                break
            t = tk.tick
            decide = lambda m: Msg.MatchDecision(stamp=stamp(t), tick=t, match=m, policy="crafted", since_last_match_s=0,
                                                 unmatched=len(waiting), idle_drivers=len(idle), mean_wait_s=0.0, max_wait_s=0.0,
                                                 clock_s=0, arrivals_recent=0, idle_trend=0, since_dispatch_s=0, preview_riders=0,
                                                 preview_f_pick_s=0.0, preview_f_detour_s=0.0)
            if t in (10, 20) and waiting and idle:
                rid, did = min(waiting), min(idle)
                asg = [Msg.Assignment(driver=did, requests=[rid], sequence=0, pickup_s=0.0, detour_s=0.0)]
                asg.append(Msg.Assignment(driver=999_999, requests=[max(waiting)], sequence=0, pickup_s=0.0, detour_s=0.0))  # unknown driver
                asg.append(Msg.Assignment(driver=max(idle), requests=[rid], sequence=0, pickup_s=0.0, detour_s=0.0))       # request twice
                asg.append(Msg.Assignment(driver=max(idle), requests=[1, 2, 3], sequence=0, pickup_s=0.0, detour_s=0.0))  # 3 riders
                if busy:
                    asg.append(Msg.Assignment(driver=min(busy), requests=[max(waiting)], sequence=0, pickup_s=0.0, detour_s=0.0))  # busy driver
                sent_bad.append(len(asg) - 1)
                w_asg.write(Msg.Assignments(stamp=stamp(t), tick=t, assignments=asg, f_pick_s=0.0, f_detour_s=0.0, solve_time_s=0.0))
                w_dec.write(decide(True))
                waiting.pop(rid, None)
                idle.pop(did, None)
            else:
                w_dec.write(decide(False))
            if t == 5:
                old = decide(True)
                old.tick, old.stamp = t - 1, stamp(t - 1)
                w_dec.write(old)  # a decision for a past tick: time going backwards
        time.sleep(0.001)
    w_prog.write(progress(Msg.Progress.DONE, t_done))
    time.sleep(0.5)
    print(json.dumps({"bad_assignments_sent": sent_bad, "end": t_done}))


def wait_count(endpoint, n, timeout=30.0):
    end = time.time() + timeout
    get = endpoint.get_matched_subscriptions if isinstance(endpoint, DataWriter) else endpoint.get_matched_publications
    while time.time() < end:
        if len(get()) >= n:
            return
        time.sleep(0.02)
    raise SystemExit(f"peer: {endpoint.topic.name} matched only {len(get())} of {n}")


def intruder(peer):
    r_ep = peer.reader("rt/ride/episode", Msg.Episode, latched=True)
    r_tick = peer.reader("rt/ride/tick", Msg.WorldTick)
    r_req = peer.reader("rt/ride/requests", Msg.RideRequest)
    r_drv = peer.reader("rt/ride/driver_states", Msg.DriverState)
    w_ep = peer.writer("rt/ride/episode", Msg.Episode, latched=True)
    w_tick = peer.writer("rt/ride/tick", Msg.WorldTick)
    w_dec = peer.writer("rt/match/decisions", Msg.MatchDecision)
    w_asg = peer.writer("rt/match/assignments", Msg.Assignments)
    w_prog = peer.writer("rt/ridematch/progress", Msg.Progress)
    sent = {"decisions": 0, "assignments": 0, "ticks": 0, "episodes": 0, "joins": 0}

    def decision(t, match=True):
        w_dec.write(Msg.MatchDecision(stamp=stamp(t), tick=t, match=match, policy="intruder", since_last_match_s=0,
                                      unmatched=0, idle_drivers=0, mean_wait_s=0.0, max_wait_s=0.0, clock_s=0,
                                      arrivals_recent=0, idle_trend=0, since_dispatch_s=0, preview_riders=0,
                                      preview_f_pick_s=0.0, preview_f_detour_s=0.0))
        sent["decisions"] += 1

    def batch(t, pairs):
        w_asg.write(Msg.Assignments(stamp=stamp(t), tick=t, f_pick_s=0.0, f_detour_s=0.0, solve_time_s=0.0, assignments=[
            Msg.Assignment(driver=d, requests=[r], sequence=0, pickup_s=0.0, detour_s=0.0) for d, r in pairs]))
        sent["assignments"] += 1

    # The world's and the recorder's readers: publish "decisions" before the episode has begun.
    wait_count(w_dec, 2)
    wait_count(w_asg, 2)
    for t in range(20):
        batch(t, [(1, 1)])
        decision(t)
    ep = take_until(r_ep, lambda e: True)[-1]
    waiting, idle, forged, last = {}, {}, False, None
    end = time.time() + 120
    while time.time() < end and not (last and last.done):
        for r in take(r_req):
            waiting[r.id] = r
        for d in take(r_drv):
            if d.status == 0:
                idle[d.id] = d
            else:
                idle.pop(d.id, None)
        for tk in take(r_tick, 100):
            if forged and (tk.tick == 1_000_000 or (tk.tick == 300 and tk.done)):
                continue  # our own forgeries, delivered locally
            last = tk
            if tk.tick == 50:
                # Join as a second match_maker, and offer an episode whose run id is a path.
                w_prog.write(Msg.Progress(stamp=stamp(0), node="/match_maker", role=Msg.Progress.ROLE_MATCH_MAKER,
                                          kind=Msg.Progress.JOINED, episode=ep.nonce, tick=0))
                sent["joins"] += 1
                bad = dataclasses.replace(ep, run_id="../../intruder", nonce=ep.nonce + 1)
                w_ep.write(bad)
                sent["episodes"] += 1
            if tk.tick == 100 and waiting and idle:
                # A real idle driver for a real waiting request, decided for the current tick.
                batch(100, [(min(idle), min(waiting))])
                decision(100)
            if tk.tick == 300 and not forged:
                forged = True
                w_tick.write(dataclasses.replace(tk, done=True, requests_total=tk.requests_total))
                w_tick.write(dataclasses.replace(tk, tick=1_000_000, stamp=stamp(1_000_000)))
                sent["ticks"] += 2
        time.sleep(0.001)
    time.sleep(0.3)
    print(json.dumps({"sent": sent, "last_tick": last.tick if last else None, "done": bool(last and last.done)}))


def flood(peer, n=100_000):
    net = nodes()
    w_req = peer.writer("rt/ride/requests", Msg.RideRequest)
    w_dec = peer.writer("rt/match/decisions", Msg.MatchDecision)
    r_tick = peer.reader("rt/ride/tick", Msg.WorldTick)
    sent = {"requests": 0, "decisions": 0}

    def burst(base):
        for i in range(n):
            w_req.write(request(net, base + i, 0, 100 + i % 1000, 2000))
            w_dec.write(Msg.MatchDecision(stamp=stamp(1_000_000 + i), tick=1_000_000 + i, match=True, policy="flood",
                                          since_last_match_s=0, unmatched=0, idle_drivers=0, mean_wait_s=0.0, max_wait_s=0.0,
                                          clock_s=0, arrivals_recent=0, idle_trend=0, since_dispatch_s=0, preview_riders=0,
                                          preview_f_pick_s=0.0, preview_f_detour_s=0.0))
        sent["requests"] += n
        sent["decisions"] += n

    # match_maker and recorder read requests; demand_generator and recorder read decisions.
    wait_count(w_req, 2)
    wait_count(w_dec, 2)
    burst(10**12)
    last, flooded = None, False
    end = time.time() + 150
    while time.time() < end and not (last and last.done):
        for tk in take(r_tick, 1000):
            last = tk
            if tk.tick >= 100 and not flooded:
                flooded = True
                burst(2 * 10**12)
        time.sleep(0.001)
    print(json.dumps({"sent": sent, "last_tick": last.tick if last else None, "done": bool(last and last.done)}))


def rand_stamp(rng):
    return Msg.Time(sec=rng.choice([0, 1, -1, 2**31 - 1, rng.randrange(-10, 10**6)]), nanosec=rng.choice([0, 0, 1, 999_999_999, 2**32 - 1]))


def rand_f64(rng):
    return rng.choice([0.0, -1.0, math.nan, math.inf, -math.inf, 1e308, rng.uniform(-1e6, 1e6), 40.75, -73.98])


def rand_u(rng, bits):
    return rng.choice([0, 1, 2**bits - 1, rng.randrange(2**bits), rng.randrange(100), rng.randrange(5000)]) % 2**bits


def fuzz_world(peer, n=2000, seed=7):
    import random
    rng = random.Random(seed)
    net = nodes()
    w_ep, w_req, w_drv, w_ev, w_tick = world_writers(peer)
    r_prog = peer.reader("rt/ridematch/progress", Msg.Progress)
    wait_matched([w_req, w_drv, w_ev, w_tick, r_prog])
    ep = episode(net)
    w_ep.write(ep)
    take_until(r_prog, lambda p: p.kind == Msg.Progress.JOINED and p.episode == ep.nonce)
    for _ in range(n):
        w_req.write(Msg.RideRequest(stamp=rand_stamp(rng), id=rand_u(rng, 64), origin_node=rand_u(rng, 32),
                                    destination_node=rand_u(rng, 32), origin_zone=rand_u(rng, 16),
                                    destination_zone=rand_u(rng, 16), origin_lat=rand_f64(rng), origin_lon=rand_f64(rng),
                                    destination_lat=rand_f64(rng), destination_lon=rand_f64(rng)))
        w_drv.write(Msg.DriverState(stamp=rand_stamp(rng), id=rand_u(rng, 64), status=rand_u(rng, 8), node=rand_u(rng, 32),
                                    zone=rand_u(rng, 16), lat=rand_f64(rng), lon=rand_f64(rng)))
        w_ev.write(Msg.RideEvent(stamp=rand_stamp(rng), kind=rand_u(rng, 8), request=rand_u(rng, 64), driver=rand_u(rng, 64),
                                 pickup_s=rand_f64(rng), detour_s=rand_f64(rng)))
        t = rng.randrange(1000, 2**32)
        w_tick.write(Msg.WorldTick(stamp=stamp(t % 2**31), tick=t, requests_total=rand_u(rng, 64), driver_states_total=rand_u(rng, 64),
                                   events_total=rand_u(rng, 64), done=rng.random() < 0.5, last_match_tick=rand_u(rng, 32),
                                   last_dispatch_tick=rand_u(rng, 32)))
    w_tick.write(Msg.WorldTick(stamp=stamp(0), tick=0, requests_total=n, driver_states_total=n, events_total=n, done=True,
                               last_match_tick=-1, last_dispatch_tick=-1))
    time.sleep(1.0)
    print(json.dumps({"sent_per_topic": n}))


def fuzz_match_maker(peer, seed=11):
    import random
    rng = random.Random(seed)
    r_tick = peer.reader("rt/ride/tick", Msg.WorldTick)
    # The world waits for readers of all its streams.
    others = [peer.reader(t, c) for t, c in [("rt/ride/requests", Msg.RideRequest), ("rt/ride/driver_states", Msg.DriverState),
                                              ("rt/ride/events", Msg.RideEvent)]]
    r_ep = peer.reader("rt/ride/episode", Msg.Episode, latched=True)
    w_dec = peer.writer("rt/match/decisions", Msg.MatchDecision)
    w_asg = peer.writer("rt/match/assignments", Msg.Assignments)
    w_prog = peer.writer("rt/ridematch/progress", Msg.Progress)
    wait_matched([r_tick, w_dec, w_asg] + others)
    ep = take_until(r_ep, lambda e: True)[-1]
    w_prog.write(Msg.Progress(stamp=stamp(0), node="/match_maker", role=Msg.Progress.ROLE_MATCH_MAKER,
                              kind=Msg.Progress.JOINED, episode=ep.nonce, tick=0))

    def decision(t, match):
        return Msg.MatchDecision(stamp=stamp(t % 2**31), tick=t, match=match, policy="fuzz", since_last_match_s=rand_u(rng, 32),
                                 unmatched=rand_u(rng, 32), idle_drivers=rand_u(rng, 32), mean_wait_s=rand_f64(rng),
                                 max_wait_s=rand_f64(rng), clock_s=rand_u(rng, 32), arrivals_recent=rand_u(rng, 32),
                                 idle_trend=rng.randrange(-2**31, 2**31), since_dispatch_s=rand_u(rng, 32),
                                 preview_riders=rand_u(rng, 32), preview_f_pick_s=rand_f64(rng), preview_f_detour_s=rand_f64(rng))

    sent, done = 0, None
    while done is None:
        for r in others:
            take(r)
        for tk in take(r_tick, 100):
            if tk.done:
                done = tk.tick
                break
            t = tk.tick
            # Random stray decisions and batches for other ticks, and a random batch for this one.
            for _ in range(3):
                w_dec.write(decision(rng.choice([t + 1, t + 1000, 2**32 - 1] + ([t - 1] if t > 0 else [])), rng.random() < 0.5))
                sent += 1
            asg = [Msg.Assignment(driver=rand_u(rng, 64), requests=[rand_u(rng, 64) for _ in range(rng.randrange(0, 4))],
                                  sequence=rand_u(rng, 8), pickup_s=rand_f64(rng), detour_s=rand_f64(rng))
                   for _ in range(rng.randrange(0, 6))]
            match = rng.random() < 0.3
            if match:
                w_asg.write(Msg.Assignments(stamp=stamp(t), tick=t, assignments=asg, f_pick_s=rand_f64(rng), f_detour_s=rand_f64(rng),
                                            solve_time_s=rand_f64(rng)))
            w_dec.write(decision(t, match))
        time.sleep(0.001)
    w_prog.write(Msg.Progress(stamp=stamp(done), node="/match_maker", role=Msg.Progress.ROLE_MATCH_MAKER,
                              kind=Msg.Progress.DONE, episode=ep.nonce, tick=done))
    time.sleep(0.5)
    print(json.dumps({"stray_decisions": sent, "end": done}))

BIG = 10_000


def call_parts(client, runs, batch, fields):
    """MatchBatch in parts (msg/srv/MatchBatch.srv): part k of len(runs) per call, then the answer's parts."""
    acks = [client.call(**fields, requests=rq, drivers=dv, batch=batch, part=k, parts=len(runs))
            for k, (rq, dv) in enumerate(runs)]
    first = acks[-1]
    answer = [first] + [client.call(batch=batch, result_part=k) for k in range(1, first.parts)]
    return acks, answer


def big_batch(peer):
    """Tick 1 of a world with 10,000 idle drivers and 10,000 requests, each request waiting where
    one driver is: the match_maker's MatchBatch and its Assignments (both in parts) must carry
    10,000 assignments. Then the peer calls MatchBatch itself with the same pool, in parts below
    1,200 bytes, and once as one sample of about 1 MB (which Cyclone DDS fragments)."""
    import random
    net = nodes()
    ids = sorted(net)
    w_ep, w_req, w_drv, w_ev, w_tick = world_writers(peer)
    r_asg = peer.reader("rt/match/assignments", Msg.Assignments)
    r_dec = peer.reader("rt/match/decisions", Msg.MatchDecision)
    r_prog = peer.reader("rt/ridematch/progress", Msg.Progress)
    wait_matched([w_req, w_drv, w_tick, r_asg, r_dec, r_prog])
    ep = episode(net, run_id="big")
    w_ep.write(ep)
    take_until(r_prog, lambda p: p.kind == Msg.Progress.JOINED and p.episode == ep.nonce)
    # Tick 0: one rider and one driver, so the match_maker's writers have spoken to this reader
    # before the burst. (A Cyclone DDS volatile reader syncs on the first HEARTBEAT it gets from a
    # writer: if that one comes with a burst, it takes the burst's earlier samples for history and
    # drops them. Measured: 1 to 21 of 556 first parts lost in 2 of 5 runs without this.)
    at0, to0 = ids[0], ids[1]
    w_drv.write(driver(net, 50_000, 0, at0))
    w_req.write(request(net, 50_001, 0, at0, to0))
    w_tick.write(Msg.WorldTick(stamp=stamp(0), tick=0, requests_total=1, driver_states_total=1, events_total=0,
                               done=False, last_match_tick=-1, last_dispatch_tick=-1))
    first = take_until(r_asg, lambda s: s.tick == 0, timeout=30)[-1]
    take_until(r_dec, lambda s: s.tick == 0, timeout=30)
    rng = random.Random(7)
    reqs, drvs = [], []
    for i in range(1, BIG + 1):
        at, to = rng.sample(ids, 2)
        drvs.append(driver(net, i, 1, at))
        reqs.append(request(net, 100_000 + i, 1, at, to))
    for m in drvs:
        w_drv.write(m)
    for m in reqs:
        w_req.write(m)
    w_tick.write(Msg.WorldTick(stamp=stamp(1), tick=1, requests_total=BIG + 1, driver_states_total=BIG + 1, events_total=0,
                               done=False, last_match_tick=0, last_dispatch_tick=0))
    seen = set()

    def all_parts(s):  # a repaired sample may come after later ones: wait for every part
        if s.tick == 1:
            seen.add(s.part)
        return s.tick == 1 and len(seen) >= max(s.parts, 1)
    try:
        got = take_until(r_asg, all_parts, timeout=60)
    except SystemExit:
        raise SystemExit(f"peer: {len(seen)} assignment parts of tick 1 arrived; missing "
                         f"{sorted(set(range(max(seen, default=0) + 1)) - seen)[:50]}")
    parts = sorted((p for p in got if p.tick == 1), key=lambda p: p.part)
    dec = take_until(r_dec, lambda s: s.tick == 1, timeout=30)[-1]
    origin = {r.id: r.origin_node for r in reqs}
    node = {d.id: d.node for d in drvs}

    def summary(assignments):
        return {"assignments": len(assignments),
                "drivers": len({a.driver for a in assignments}),
                "requests": len({q for a in assignments for q in a.requests}),
                "at_the_driver": sum(len(a.requests) == 1 and origin.get(a.requests[0]) == node.get(a.driver) for a in assignments)}

    topic = {"first_batch": [(a.driver, list(a.requests)) for a in first.assignments],
             "parts": [p.part for p in parts], "parts_said": sorted({p.parts for p in parts}),
             "largest_part": max(len(p.assignments) for p in parts), "f_pick_s": parts[0].f_pick_s,
             **summary([a for p in parts for a in p.assignments]), "decision_match": dec.match}

    client = MatchBatchClient(peer)
    fields = dict(mode="hailing", speed_mps=40 / 3.6, min_ddr=0.5, pickup_cost="per-rider")
    # Below 1,200 bytes a call: 18 requests (≈ 64 B each) or 24 drivers (≈ 48 B each) per part.
    runs = [(reqs[i:i + 18], []) for i in range(0, BIG, 18)] + [([], drvs[i:i + 24]) for i in range(0, BIG, 24)]
    t0 = time.time()
    acks, answer = call_parts(client, runs, 0xB16B16, fields)
    in_parts = {"calls": len(runs), "acks_ok": sum(a.ok and a.parts == 0 for a in acks[:-1]), "answer_parts": len(answer),
                "answer_ok": all(a.ok for a in answer), "seconds": round(time.time() - t0, 2),
                "f_pick_s": answer[0].f_pick_s, **summary([a for p in answer for a in p.assignments])}
    # One sample of ≈ 1 MB: Cyclone sends it as DATAFRAG fragments; does the rustdds matcher take it?
    try:
        client.seq += 1
        client.w.write(Msg.MatchBatch_Request(client_guid=client.guid, sequence_number=client.seq, **fields,
                                              requests=reqs, drivers=drvs, batch=0xFA7, part=0, parts=1))
        first = take_until(client.r, lambda s: s.sequence_number == client.seq, timeout=30)[-1]
        rest = [client.call(batch=0xFA7, result_part=k) for k in range(1, first.parts)]
        whole = {"answered": True, **summary([a for p in [first] + rest for a in p.assignments])}
    except SystemExit as e:
        whole = {"answered": False, "why": str(e)}
    w_tick.write(Msg.WorldTick(stamp=stamp(2), tick=2, requests_total=BIG + 1, driver_states_total=BIG + 1, events_total=0,
                               done=True, last_match_tick=1, last_dispatch_tick=1))
    time.sleep(0.3)
    print(json.dumps({"topic": topic, "service_in_parts": in_parts, "service_whole_sample": whole}))


def outsider(peer, seconds=12.0):
    """An unauthenticated participant next to a secured episode: for `seconds` it reads every
    world topic and keeps sending decisions, assignments (drivers 1-50 to requests 1-50, ticks
    0-600) and a JOINED. Prints what it received (nothing, if security holds) and sent."""
    # (Not the topics it writes itself: its own writers would match its readers.)
    readers = {t: peer.reader(f"rt/{t}", cls, latched=(t == "ride/episode")) for t, cls in [
        ("ride/episode", Msg.Episode), ("ride/requests", Msg.RideRequest), ("ride/driver_states", Msg.DriverState),
        ("ride/events", Msg.RideEvent), ("ride/tick", Msg.WorldTick), ("clock", Msg.Clock)]}
    w_dec = peer.writer("rt/match/decisions", Msg.MatchDecision)
    w_asg = peer.writer("rt/match/assignments", Msg.Assignments)
    w_prog = peer.writer("rt/ridematch/progress", Msg.Progress)
    got = {t: 0 for t in readers}
    sent = 0
    end = time.time() + seconds
    while time.time() < end:
        for t, r in readers.items():
            got[t] += len(take(r))
        for tick in range(0, 601, 20):
            w_asg.write(Msg.Assignments(stamp=stamp(tick), tick=tick, assignments=[
                Msg.Assignment(driver=d, requests=[d], sequence=0, pickup_s=1.0, detour_s=0.0) for d in range(1, 51)]))
            w_dec.write(Msg.MatchDecision(stamp=stamp(tick), tick=tick, match=True, policy="outsider"))
            sent += 2
        w_prog.write(Msg.Progress(stamp=stamp(0), node="/match_maker", role=Msg.Progress.ROLE_MATCH_MAKER,
                                  kind=Msg.Progress.JOINED, episode=0, tick=0))
        time.sleep(0.2)
    matched = {t: len(r.get_matched_publications()) for t, r in readers.items()}
    print(json.dumps({"received": got, "matched_writers": matched, "sent": sent}))


def unhearing(peer, seconds):
    """A ros_discovery_info writer and reader that never write (the type only needs its name:
    nothing is ever sent), kept for `seconds`."""
    info = types.new_class("ParticipantEntitiesInfo", (IdlStruct,),
                           {"typename": "rmw_dds_common::msg::dds_::ParticipantEntitiesInfo_"},
                           lambda ns: ns.update({"__annotations__": {"gid": T.array[T.uint8, 16]}}))
    topic = Topic(peer.dp, "ros_discovery_info", info)
    endpoints = (DataWriter(peer.dp, topic, qos=peer.latched), DataReader(peer.dp, topic, qos=peer.latched))
    started = time.time()
    time.sleep(seconds)
    print(json.dumps({"stayed_s": round(time.time() - started, 1), "endpoints": len(endpoints)}))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", choices=["crafted-world", "observer", "crafted-match-maker", "intruder", "flood",
                                         "fuzz-world", "fuzz-match-maker", "big-batch", "outsider", "unhearing"])
    ap.add_argument("--domain", type=int, default=0)
    ap.add_argument("--seconds", type=float, default=60.0, help="how long `unhearing` stays")
    a = ap.parse_args()
    peer = Peer(a.domain)
    if a.scenario == "unhearing":
        return unhearing(peer, a.seconds)
    {"crafted-world": crafted_world, "observer": observer, "crafted-match-maker": crafted_match_maker,
     "intruder": intruder, "flood": flood, "fuzz-world": fuzz_world, "fuzz-match-maker": fuzz_match_maker,
     "big-batch": big_batch, "outsider": outsider}[a.scenario](peer)


if __name__ == "__main__":
    try:
        main()
    finally:
        _cfg.unlink(missing_ok=True)
