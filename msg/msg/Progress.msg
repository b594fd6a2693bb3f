# How far a consumer has got: published by the recorder after it holds everything of a tick, so the
# world can bound how far it runs ahead of it (and no sample is ever overwritten unread).
builtin_interfaces/Time stamp
string node
# Last tick whose messages (world data, decision, assignments) the node holds in full.
uint32 tick
