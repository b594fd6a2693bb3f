//! The ROS 2 managed-node state machine (the design of <https://design.ros2.org/articles/node_lifecycle.html>
//! and `lifecycle_msgs`), as every node offers it: four primary states and the seven transitions
//! between them, asked for by id or label. What a state means to a node is its shell's business:
//! ours take part in episodes only while active (a deactivated node finishes the episode it is in
//! and takes no new one) and stop cleanly on shutdown.

use crate::protocol::msgs::lifecycle_msgs as lc;

/// A primary state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum State {
    Unconfigured,
    Inactive,
    Active,
    Finalized,
}

impl State {
    pub const ALL: [State; 4] = [
        State::Unconfigured,
        State::Inactive,
        State::Active,
        State::Finalized,
    ];

    /// `lifecycle_msgs/State` id.
    pub fn id(self) -> u8 {
        match self {
            State::Unconfigured => lc::State::PRIMARY_STATE_UNCONFIGURED,
            State::Inactive => lc::State::PRIMARY_STATE_INACTIVE,
            State::Active => lc::State::PRIMARY_STATE_ACTIVE,
            State::Finalized => lc::State::PRIMARY_STATE_FINALIZED,
        }
    }

    /// The label rcl gives it.
    pub fn label(self) -> &'static str {
        match self {
            State::Unconfigured => "unconfigured",
            State::Inactive => "inactive",
            State::Active => "active",
            State::Finalized => "finalized",
        }
    }

    pub fn msg(self) -> lc::State {
        lc::State {
            id: self.id(),
            label: self.label().into(),
        }
    }
}

/// A transition a client may ask for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Transition {
    pub id: u8,
    pub label: &'static str,
    pub start: State,
    pub goal: State,
}

impl Transition {
    pub fn msg(&self) -> lc::Transition {
        lc::Transition {
            id: self.id,
            label: self.label.into(),
        }
    }

    pub fn description(&self) -> lc::TransitionDescription {
        lc::TransitionDescription {
            transition: self.msg(),
            start_state: self.start.msg(),
            goal_state: self.goal.msg(),
        }
    }
}

/// Every transition of the graph (ids and labels as rcl_lifecycle names them).
pub const TRANSITIONS: [Transition; 7] = [
    Transition {
        id: lc::Transition::TRANSITION_CONFIGURE,
        label: "configure",
        start: State::Unconfigured,
        goal: State::Inactive,
    },
    Transition {
        id: lc::Transition::TRANSITION_CLEANUP,
        label: "cleanup",
        start: State::Inactive,
        goal: State::Unconfigured,
    },
    Transition {
        id: lc::Transition::TRANSITION_ACTIVATE,
        label: "activate",
        start: State::Inactive,
        goal: State::Active,
    },
    Transition {
        id: lc::Transition::TRANSITION_DEACTIVATE,
        label: "deactivate",
        start: State::Active,
        goal: State::Inactive,
    },
    Transition {
        id: lc::Transition::TRANSITION_UNCONFIGURED_SHUTDOWN,
        label: "shutdown",
        start: State::Unconfigured,
        goal: State::Finalized,
    },
    Transition {
        id: lc::Transition::TRANSITION_INACTIVE_SHUTDOWN,
        label: "shutdown",
        start: State::Inactive,
        goal: State::Finalized,
    },
    Transition {
        id: lc::Transition::TRANSITION_ACTIVE_SHUTDOWN,
        label: "shutdown",
        start: State::Active,
        goal: State::Finalized,
    },
];

/// A node's lifecycle.
#[derive(Debug, Clone)]
pub struct Lifecycle {
    state: State,
}

impl Lifecycle {
    /// A managed node starts unconfigured and waits to be configured and activated; an unmanaged
    /// one starts active (it still answers, so a tool can deactivate or shut it down).
    pub fn new(managed: bool) -> Self {
        Lifecycle {
            state: if managed {
                State::Unconfigured
            } else {
                State::Active
            },
        }
    }

    pub fn state(&self) -> State {
        self.state
    }

    /// The transitions available now.
    pub fn available(&self) -> impl Iterator<Item = &'static Transition> + '_ {
        TRANSITIONS.iter().filter(move |t| t.start == self.state)
    }

    /// Takes the transition `requested` names: by its label when it has one (as rcl does), else
    /// by its id. `None` (nothing changes) when no available transition matches.
    pub fn change(&mut self, requested: &lc::Transition) -> Option<Transition> {
        let t = *self.available().find(|t| {
            if requested.label.is_empty() {
                t.id == requested.id
            } else {
                t.label == requested.label
            }
        })?;
        self.state = t.goal;
        Some(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ask(id: u8, label: &str) -> lc::Transition {
        lc::Transition {
            id,
            label: label.into(),
        }
    }

    #[test]
    fn a_managed_node_goes_through_the_graph_and_refuses_what_its_state_does_not_offer() {
        let mut l = Lifecycle::new(true);
        assert_eq!(l.state(), State::Unconfigured);
        let labels: Vec<&str> = l.available().map(|t| t.label).collect();
        assert_eq!(labels, ["configure", "shutdown"]);
        assert!(l
            .change(&ask(lc::Transition::TRANSITION_ACTIVATE, ""))
            .is_none());
        assert_eq!(l.state(), State::Unconfigured);
        assert_eq!(
            l.change(&ask(0, "configure")).unwrap().goal,
            State::Inactive
        );
        assert_eq!(
            l.change(&ask(lc::Transition::TRANSITION_ACTIVATE, ""))
                .unwrap()
                .goal,
            State::Active
        );
        assert_eq!(
            l.change(&ask(0, "deactivate")).unwrap().goal,
            State::Inactive
        );
        // The label decides, as in rcl: "shutdown" from inactive is transition 6.
        let t = l
            .change(&ask(lc::Transition::TRANSITION_ACTIVE_SHUTDOWN, "shutdown"))
            .unwrap();
        assert_eq!(
            (t.id, t.goal),
            (
                lc::Transition::TRANSITION_INACTIVE_SHUTDOWN,
                State::Finalized
            )
        );
        assert_eq!(l.available().count(), 0);
        assert!(l.change(&ask(0, "configure")).is_none());
    }

    #[test]
    fn an_unmanaged_node_starts_active() {
        let mut l = Lifecycle::new(false);
        assert_eq!(l.state(), State::Active);
        assert!(l.change(&ask(0, "bogus")).is_none());
        assert_eq!(
            l.change(&ask(lc::Transition::TRANSITION_ACTIVE_SHUTDOWN, ""))
                .unwrap()
                .goal,
            State::Finalized
        );
    }
}
