# The batch matched in one tick, published by match_maker when its decision is to match.
builtin_interfaces/Time stamp
uint32 tick
Assignment[<=5000] assignments
# Batch objective terms (paper): total pickup time and total detour delay, seconds.
float64 f_pick_s
float64 f_detour_s
# Matcher wall time for this batch, seconds.
float64 solve_time_s
