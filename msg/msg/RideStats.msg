# Per tick, the state of the episode in numbers, drawn from the world's topics by the recorder like
# /ride/map (into the bag, and live): what Foxglove's Plot panel shows of a run.
builtin_interfaces/Time stamp
uint32 tick
# Passengers waiting for a match; drivers idle in the pool, driving to a pickup, on a trip.
uint32 waiting_riders
uint32 idle_drivers
uint32 en_route_drivers
uint32 on_trip_drivers
# Since the episode's start: requests made, passengers matched, picked up (served), cancelled.
uint64 requests
uint64 matched
uint64 served
uint64 cancelled
# Mean wait from request to pickup of the passengers picked up so far, seconds (0 before the first).
float64 mean_wait_s
