# The batch matched in one tick, published by match_maker when its decision is to match.
builtin_interfaces/Time stamp
uint32 tick
# A tick's assignments travel in `parts` samples, part 0 to parts-1 in that order, when they do
# not fit one UDP datagram (ridematch's nodes split them below --max-sample-bytes). The other
# fields repeat in every part. parts = 0 or 1: this sample holds them all.
uint32 part
uint32 parts
Assignment[<=10000] assignments
# Batch objective terms (paper): total pickup time and total detour delay, seconds.
float64 f_pick_s
float64 f_detour_s
# Matcher wall time for this batch, seconds.
float64 solve_time_s
