# Published by the world after every message of a tick: the match-maker decides for `tick` once it
# holds as many requests, driver states and events as the totals say (DDS does not order messages
# across topics, so completeness is checked, not assumed).
builtin_interfaces/Time stamp
uint32 tick
# Messages the world published on /ride/requests, /ride/driver_states and /ride/events so far.
uint64 requests_total
uint64 driver_states_total
uint64 events_total
# The episode is over (the scored window has passed and, with drain, every scored request has
# ended): no decision is expected and nothing follows.
bool done
# Tick of the last match decision the world applied before this tick (-1: none yet). During the
# warm-up (tick < Episode.warmup_s) the world decides itself and no decision is expected; the
# match-maker takes over at tick warmup_s from this state.
int64 last_match_tick
# Tick of the last match that dispatched at least one request (-1: none yet); the match-maker
# adopts it with last_match_tick (the extended observation's time since the last dispatch).
int64 last_dispatch_tick
