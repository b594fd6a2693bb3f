# One driver sent to one request, or to two pooled requests.
uint8 SINGLE=0
# Pair, O1 -> O2 -> D1 -> D2.
uint8 FIRST_DROPPED_FIRST=1
# Pair, O1 -> O2 -> D2 -> D1 (the second rider rides direct).
uint8 SECOND_DROPPED_FIRST=2

uint64 driver
# Request ids in pickup order (one, or two when pooling).
uint64[] requests
uint8 sequence
# Drive to the first pickup, and the summed detour delay of the riders, seconds.
float64 pickup_s
float64 detour_s
