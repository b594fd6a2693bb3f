# The world's state for a match-maker or recorder that (re)joins an episode already running,
# published by demand_generator on /ride/snapshot when it accepts the JOINED of a new one (the old
# one went silent). The match-maker takes it instead of the stream history it missed and decides
# `tick` next; samples stamped at or before `tick` are in here already. A recorder records from
# tick + 1 on (the ticks it missed are a gap in its bag). Large pools travel in
# parts, like Assignments (`part` 0 to `parts`-1; parts 0 counts as 1).
builtin_interfaces/Time stamp
# The nonce of the episode (Episode.nonce).
uint64 episode
# The GUID prefix of the match-maker's participant the world takes decisions from now on.
uint8[12] match_maker
# The GUID prefix of the recorder's participant the world takes HOLDS from now on (zeros: none).
uint8[12] recorder
# The tick the world waits to be decided (published again on /ride/tick right after).
uint32 tick
# WorldTick totals at `tick`.
uint64 requests_total
uint64 driver_states_total
uint64 events_total
# The DDS writer sequence numbers of the last request, driver state and event the world's
# participant published before this snapshot (0: none): a recorder that resumes drops exactly
# the samples numbered up to these (a stamp cannot tell: a pickup at the matched driver's own
# node carries the snapshot's tick and still comes after it).
uint64 requests_seq
uint64 driver_states_seq
uint64 events_seq
# As in WorldTick: the last match decision and the last dispatching match before `tick`.
int64 last_match_tick
int64 last_dispatch_tick
# The pool at `tick`: unmatched requests and idle drivers (this part's share), in id order.
RideRequest[<=10000] waiting
DriverState[<=10000] idle
# The extended observation's history (part 0 only): request ticks of the last 60 s, and the
# decided ticks of the last 60 s with their idle-driver counts.
uint32[<=100000] recent_request_ticks
uint32[<=100] recent_decided_ticks
uint32[<=100] recent_idle_drivers
uint32 part
uint32 parts
