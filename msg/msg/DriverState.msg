# A driver's state changed. IDLE drivers form the pool the matcher assigns from.
uint8 IDLE=0
uint8 EN_ROUTE=1
uint8 ON_TRIP=2
uint8 OFFLINE=3

# Sim time of the change; the tick is stamp.sec.
builtin_interfaces/Time stamp
uint64 id
uint8 status
# Where the driver is: IDLE, where it waits; otherwise the node of the last stop reached.
uint32 node
uint16 zone
float64 lat
float64 lon
