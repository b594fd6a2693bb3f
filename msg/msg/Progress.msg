# How far a node has got in an episode, on /ridematch/progress. Each node announces itself with
# JOINED once it has the episode; the world starts tick 0 only after the match_maker (and, when it
# records, the recorder) joined, and from then on takes decisions, batches and progress only from
# the DDS participants that joined. Then the recorder reports HOLDS after it holds everything of a
# tick (so the world can bound how far it runs ahead of it and no sample is ever overwritten
# unread), and the match_maker DONE after the final tick.
# RESUMED answers a world's handover (Episode.handover = tick): the node took the world's new
# participant; the world sends again what its peers may have missed only after every one did.
# On /ridematch/heartbeat every node sends kind ALIVE twice a second (episode 0, tick 0), so its
# peers notice within 2 s when it is gone.
uint8 JOINED=0
uint8 HOLDS=1
uint8 DONE=2
uint8 ALIVE=3
uint8 RESUMED=4
uint8 ROLE_MATCH_MAKER=0
uint8 ROLE_RECORDER=1
uint8 ROLE_WORLD=2
uint8 ROLE_MATCHER=3

builtin_interfaces/Time stamp
# Fully qualified node name (informational: the role says what the node is).
string<=256 node
uint8 role
uint8 kind
# The episode's nonce (Episode.nonce): progress of another episode is ignored.
uint64 episode
# HOLDS: last tick whose messages (world data, decision, assignments) the node holds in full;
# DONE: the final tick; RESUMED: the handover number; JOINED: 0.
uint32 tick
