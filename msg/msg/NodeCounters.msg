# Counters a node keeps (inputs rejected by reason, messages handled), published when they change.
builtin_interfaces/Time stamp
# Fully qualified node name.
string node
string[] names
uint64[] counts
