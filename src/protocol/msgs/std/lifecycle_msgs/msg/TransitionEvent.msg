# Published on <node>/transition_event after every transition (timestamp in nanoseconds).
uint64 timestamp
Transition transition
State start_state
State goal_state
