# The timing policy's decision for one tick, with the observation s_t it saw (raw units).
builtin_interfaces/Time stamp
uint32 tick
# true: a batch is matched in this tick (its Assignments follow on /match/assignments).
bool match
# The policy spec, e.g. "fixed:30", "rule:96,40", "ppo:data/policies/ppo-hailing.safetensors".
string<=1024 policy
# Seconds since the last match decision (the episode starts as if one was taken at t = -1).
uint32 since_last_match_s
# Unmatched requests and idle drivers in the pool.
uint32 unmatched
uint32 idle_drivers
# Mean and longest wait of the unmatched requests, seconds.
float64 mean_wait_s
float64 max_wait_s
# What the extended observation adds (filled for every policy; the preview only for policies
# that use it, else zero): time of day (seconds after midnight), requests of the last 60 s,
# idle drivers now minus 60 s ago, seconds since the last dispatch, and the batch a match now
# would make (riders dispatched, f_pick and f_detour in seconds).
uint32 clock_s
uint32 arrivals_recent
int32 idle_trend
uint32 since_dispatch_s
uint32 preview_riders
float64 preview_f_pick_s
float64 preview_f_detour_s
