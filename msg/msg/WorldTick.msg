# Published by the world after every message of a tick: the match-maker decides for `tick` once it
# holds as many requests, driver states and events as the totals say (DDS does not order messages
# across topics, so completeness is checked, not assumed).
builtin_interfaces/Time stamp
uint32 tick
# Messages the world published on /ride/requests, /ride/driver_states and /ride/events so far.
uint64 requests_total
uint64 driver_states_total
uint64 events_total
# The episode is over (tick = duration_s): no decision is expected and nothing follows.
bool done
