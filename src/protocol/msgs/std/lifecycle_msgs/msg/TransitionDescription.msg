# A transition a node offers, from and to which state.
Transition transition
State start_state
State goal_state
