//! The managed-node services every node offers (`<node>/change_state`, `get_state`,
//! `get_available_states`, `get_available_transitions`, `get_transition_graph`, and the topic
//! `<node>/transition_event`), served on a thread of their own around the plain
//! [`Lifecycle`] machine, so `ros2 lifecycle`, rclpy's lifecycle clients or a launch system drive
//! our nodes as they drive any managed node. The node asks [`LifecycleHandle::wait_until_active`]
//! where it would start an episode; `shutdown` stops it as SIGTERM does.

use super::{NodeLog, RosOptions};
use crate::machine::lifecycle::{Lifecycle, State, TRANSITIONS};
use crate::protocol::msgs::lifecycle_msgs as lc;
use anyhow::{Context as _, Result};
use futures::{FutureExt, StreamExt};
use ros2_client::{Name, Node, ServiceTypeName};
use std::sync::{Arc, Condvar, Mutex};

/// How a node stops when a client shuts it down.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OnShutdown {
    /// Raise SIGTERM: the node's own handler finishes what it holds (the recorder its bag).
    Terminate,
    /// Nothing at once: the node stops where it next asks
    /// [`LifecycleHandle::wait_until_active`] (the world: before its next episode).
    AtNextEpisode,
}

struct Shared {
    lifecycle: Mutex<Lifecycle>,
    changed: Condvar,
}

/// The node's side of its lifecycle.
#[derive(Clone)]
pub struct LifecycleHandle {
    shared: Arc<Shared>,
}

impl LifecycleHandle {
    /// Returns at once when active; else logs why it waits and blocks until a client activates
    /// the node (true) or shuts it down (false: the node stops).
    pub fn wait_until_active(&self, log: &NodeLog) -> bool {
        let mut l = self.shared.lifecycle.lock().expect("lifecycle lock");
        if l.state() != State::Active && l.state() != State::Finalized {
            log.info(&format!(
                "{}: waiting to be activated (lifecycle services under {})",
                l.state().label(),
                log.name
            ));
        }
        while !matches!(l.state(), State::Active | State::Finalized) {
            l = self.shared.changed.wait(l).expect("lifecycle lock");
        }
        l.state() == State::Active
    }
}

type Srv<Req, Resp> = ros2_client::Server<Req, Resp>;

/// `<node's fully qualified name>/<leaf>`.
fn private_name(node: &Node, leaf: &str) -> Result<Name> {
    let full = format!("{}/{leaf}", node.fully_qualified_name());
    Name::parse(&full).with_context(|| format!("bad service name {full}"))
}

fn server<Req, Resp>(
    node: &mut Node,
    ros: &RosOptions,
    leaf: &str,
    ty: &str,
) -> Result<Srv<Req, Resp>>
where
    Req: ros2_client::Message + Clone + 'static,
    Resp: ros2_client::Message + 'static,
{
    node.create_server(
        ros.service_mapping.to_ros(),
        &private_name(node, leaf)?,
        &ServiceTypeName::new("lifecycle_msgs", ty),
        super::service_qos(),
        super::service_qos(),
    )
    .with_context(|| format!("cannot create the lifecycle service {leaf}"))
}

/// Starts the lifecycle services of `node` (our node `name`): a managed node (`--lifecycle`)
/// starts unconfigured, any other active; a node that replaced its participant
/// ([`super::healing`]) serves the state it had (`keep`). The services stop when `stop`'s sender
/// is dropped.
pub fn serve(
    node: &mut Node,
    ros: &RosOptions,
    name: &'static str,
    on_shutdown: OnShutdown,
    keep: Option<LifecycleHandle>,
    stop: smol::channel::Receiver<()>,
) -> Result<LifecycleHandle> {
    let log = NodeLog::new(name, node);
    let change: Srv<lc::ChangeStateRequest, lc::ChangeStateResponse> =
        server(node, ros, "change_state", "ChangeState")?;
    let get_state: Srv<lc::GetStateRequest, lc::GetStateResponse> =
        server(node, ros, "get_state", "GetState")?;
    let get_states: Srv<lc::GetAvailableStatesRequest, lc::GetAvailableStatesResponse> =
        server(node, ros, "get_available_states", "GetAvailableStates")?;
    let get_transitions: Srv<
        lc::GetAvailableTransitionsRequest,
        lc::GetAvailableTransitionsResponse,
    > = server(
        node,
        ros,
        "get_available_transitions",
        "GetAvailableTransitions",
    )?;
    let get_graph: Srv<lc::GetAvailableTransitionsRequest, lc::GetAvailableTransitionsResponse> =
        server(node, ros, "get_transition_graph", "GetAvailableTransitions")?;
    let events_topic = node
        .create_topic(
            &private_name(node, "transition_event")?,
            ros2_client::MessageTypeName::new("lifecycle_msgs", "TransitionEvent"),
            &super::qos(EVENTS_QOS),
        )
        .context("cannot create the transition_event topic")?;
    let events = node
        .create_publisher::<lc::TransitionEvent>(&events_topic, Some(super::qos(EVENTS_QOS)))
        .context("cannot publish transition_event")?;
    let shared = keep.map_or_else(
        || {
            Arc::new(Shared {
                lifecycle: Mutex::new(Lifecycle::new(ros.lifecycle)),
                changed: Condvar::new(),
            })
        },
        |h| h.shared,
    );
    let handle = LifecycleHandle {
        shared: shared.clone(),
    };
    std::thread::Builder::new()
        .name("lifecycle".into())
        .spawn(move || {
            let result = smol::block_on(async {
                let mut change_rq = change.receive_request_stream().fuse();
                let mut state_rq = get_state.receive_request_stream().fuse();
                let mut states_rq = get_states.receive_request_stream().fuse();
                let mut transitions_rq = get_transitions.receive_request_stream().fuse();
                let mut graph_rq = get_graph.receive_request_stream().fuse();
                let mut stopped = Box::pin(stop.recv().fuse());
                let current = || shared.lifecycle.lock().expect("lifecycle lock").clone();
                loop {
                    // A malformed request is the client's problem: skipped, never fatal.
                    futures::select! {
                        r = change_rq.next() => if let Some(Ok((id, req))) = r {
                            let taken = shared.lifecycle.lock().expect("lifecycle lock").change(&req.transition);
                            let _ = change.async_send_response(id, lc::ChangeStateResponse { success: taken.is_some() }).await;
                            match taken {
                                Some(t) => {
                                    log.info(&format!("lifecycle: {} → {}", t.label, t.goal.label()));
                                    let _ = events.publish(lc::TransitionEvent {
                                        timestamp: super::now_ns(),
                                        transition: t.msg(),
                                        start_state: t.start.msg(),
                                        goal_state: t.goal.msg(),
                                    });
                                    shared.changed.notify_all();
                                    if t.goal == State::Finalized {
                                        // Let the response and the event go out first.
                                        std::thread::sleep(std::time::Duration::from_millis(200));
                                        return Some(on_shutdown);
                                    }
                                }
                                None => log.warn(&format!(
                                    "lifecycle: transition {} ({:?}) is not available in state {}",
                                    req.transition.id, req.transition.label, current().state().label()
                                )),
                            }
                        },
                        r = state_rq.next() => if let Some(Ok((id, _))) = r {
                            let _ = get_state.async_send_response(id, lc::GetStateResponse { current_state: current().state().msg() }).await;
                        },
                        r = states_rq.next() => if let Some(Ok((id, _))) = r {
                            let available_states = State::ALL.iter().map(|s| s.msg()).collect();
                            let _ = get_states.async_send_response(id, lc::GetAvailableStatesResponse { available_states }).await;
                        },
                        r = transitions_rq.next() => if let Some(Ok((id, _))) = r {
                            let available_transitions = current().available().map(|t| t.description()).collect();
                            let _ = get_transitions.async_send_response(id, lc::GetAvailableTransitionsResponse { available_transitions }).await;
                        },
                        r = graph_rq.next() => if let Some(Ok((id, _))) = r {
                            let available_transitions = TRANSITIONS.iter().map(|t| t.description()).collect();
                            let _ = get_graph.async_send_response(id, lc::GetAvailableTransitionsResponse { available_transitions }).await;
                        },
                        // The node let go of this participant: its services go with it.
                        _ = stopped => return None,
                    }
                }
            });
            if result == Some(OnShutdown::Terminate) {
                // SAFETY: sends a signal to this very process.
                unsafe {
                    libc::kill(libc::getpid(), libc::SIGTERM);
                }
            }
        })
        .context("cannot spawn the lifecycle thread")?;
    Ok(handle)
}

/// `transition_event`: reliable, volatile, as rclcpp offers it.
const EVENTS_QOS: crate::protocol::topics::Qos = crate::protocol::topics::Qos {
    reliable: true,
    transient_local: false,
    depth: 10,
};
