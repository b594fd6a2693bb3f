# The episode a world runs, published once by demand_generator on /ride/episode (transient local,
# so late joiners still get it). Everything a reader needs to interpret the other topics.
string<=64 run_id
# Drawn at random when the world starts: with run_id it names this episode. Two worlds with the
# same run id differ in it, and every node's Progress carries it.
uint64 nonce
# "hailing" (one request per vehicle) or "pooling" (up to two).
string<=16 mode
# The episode seed: with the scenario below it fixes every request and driver of the episode.
uint64 seed
# 0 = Monday ... 4 = Friday.
uint8 weekday
# Episode start, seconds after midnight.
uint32 start_s
# Number of 1-second ticks; sim time runs from 0 to duration_s.
uint32 duration_s
float64 demand_scale
float64 supply_scale
# "exogenous" (drivers leave after their trip, the paper's model) or "persistent".
string<=16 fleet
# A request still unmatched this many seconds after its request is cancelled.
uint32 cancel_after_s
# An idle driver unmatched this many seconds leaves.
uint32 driver_patience_s
# Vehicle speed, m/s.
float64 speed_mps
# Pooling: a pair needs a detour-to-distance ratio >= this.
float64 min_ddr
# Pooling: how a pair's wait for pickup counts in f_pick: "per-rider" (the paper's: every matched
# passenger's wait) or "per-vehicle" (the drive to the first pickup only).
string<=16 pickup_cost
# Name of the scenario the episode was drawn from (a file under data/scenarios/, or "custom").
string<=64 scenario
# World ticks before the scored window (unscored warm-up); the window is warmup_s .. warmup_s + duration_s.
uint32 warmup_s
# The baseline that decides during the warm-up (first-dispatch, fixed:<k> or rule:<n>,<k>).
string<=64 warmup_policy
# true: the window's requests are followed after it until each is served or cancelled.
bool drain
# "step" (rates constant within each 15-minute bin) or "interpolated".
string<=16 rates
# Seconds added to each cancelled request in the drained metric.
float64 cancel_penalty_s
# Demand shocks of the episode.
DemandShock[<=64] shocks
# Number of road nodes of the network the world routes on (node ids are 0 .. road_nodes-1).
uint32 road_nodes
# How the world paces its ticks: 0 = lockstep (tick t+1 starts once tick t is decided); F > 0 =
# wall clock, F simulated seconds per wall second, and the world never waits for a decision.
float64 clock_factor
# Handover: a world that had to replace its DDS participant mid-episode publishes its Episode again
# from the new one. The world keeps a secret key; handover_lock is lock(key) (the first 8 bytes of
# SHA-256 over "ridematch handover" and the key's 8 little-endian bytes). A handover reveals the
# key in handover_key (0 in the first Episode) and brings the lock of the next one: a peer takes
# the new participant for the episode's world only if lock(handover_key) equals the lock it holds.
uint64 handover_lock
uint64 handover_key
# The number of this handover (0: the first Episode, no handover); peers answer with a Progress
# RESUMED whose tick is this number.
uint32 handover
# In a handover: the tick whose decision the world waits for (a match_maker that decided it sends
# its decision again), and how many requests, driver states and events the world published before
# the samples it sends again (a reader skips those it holds already).
uint32 handover_tick
uint64 replay_requests_from
uint64 replay_driver_states_from
uint64 replay_events_from
