# A passenger asks for a ride. Published once, in the tick of the request.
# Sim time of the request; the tick is stamp.sec (nanosec is 0).
builtin_interfaces/Time stamp
uint64 id
# Road node ids of the network (see Episode.road_nodes) and their taxi zones.
uint32 origin_node
uint32 destination_node
uint16 origin_zone
uint16 destination_zone
# WGS84 coordinates of the two nodes, degrees.
float64 origin_lat
float64 origin_lon
float64 destination_lat
float64 destination_lon
