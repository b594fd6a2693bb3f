# Counters a node keeps (inputs rejected by reason, messages handled), published when they change.
builtin_interfaces/Time stamp
# Fully qualified node name.
string<=256 node
string<=64[<=64] names
uint64[<=64] counts
