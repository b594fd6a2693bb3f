# A passenger's lifecycle event, published by the world in the order it happens.
uint8 MATCHED=1
uint8 PICKED_UP=2
uint8 DROPPED_OFF=3
uint8 CANCELLED=4

# Sim time of the event; the tick is stamp.sec.
builtin_interfaces/Time stamp
uint8 kind
uint64 request
# The serving driver (0 for CANCELLED).
uint64 driver
# MATCHED only: the planned drive to the pickup and the detour delay, seconds (0 otherwise).
float64 pickup_s
float64 detour_s
