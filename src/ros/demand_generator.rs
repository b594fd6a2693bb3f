//! `demand_generator`: the world as a ROS 2 node, a thin DDS shell over
//! [`crate::machine::demand_generator::DemandGenerator`]: runs episode after episode (see [`super`]),
//! publishing what happens and applying the assignments it receives, in lockstep or paced by the
//! wall clock.

use super::driver::{drive, input, inputs, Ended, Flow};
use super::{publisher, put, samples, subscription, RosOptions};
pub use crate::machine::demand_generator::{Clock, Outcome};
use crate::machine::demand_generator::{Config, DemandGenerator, Input, Output};
use crate::protocol::msgs::{ridematch_msgs as rm, rosgraph_msgs};
use crate::protocol::topics;
use crate::protocol::wire::Counters;
use crate::sim::scenario::Setup;
use anyhow::{bail, Result};
use futures::StreamExt;
use ros2_client::{ParameterValue, Publisher};
use std::cell::Cell;
use std::time::{Duration, Instant};

pub const NODE: &str = "demand_generator";

/// How the episodes are run.
#[derive(Debug, Clone)]
pub struct Options {
    /// The episodes, in order: run id and episode seed (the scenario is `setup.scenario(seed)`).
    pub episodes: Vec<(String, u64)>,
    /// Also wait for a recorder: at start, and never more than RECORDER_MAX_LAG_TICKS ahead of it.
    pub with_recorder: bool,
    /// Also wait for this many more readers of the stream topics (e.g. monitoring tools).
    pub extra_readers: usize,
    /// How long to wait for the other nodes to appear (and to join each episode).
    pub startup_timeout: Duration,
    /// How long to wait for one tick's decision before giving up (lockstep).
    pub decision_timeout: Duration,
    pub clock: Clock,
}

/// Runs the episodes back to back; `report` gets each one's outcome as it ends. A participant
/// that dies is replaced ([`super::healing`]): mid-episode the world hands its episode over to the
/// new one ([`DemandGenerator::handover`]), so the episode, its nonce and its bag go on exactly.
pub fn run(
    ros: &RosOptions,
    setup: &Setup,
    opts: &Options,
    mut report: impl FnMut(Outcome) -> Result<()>,
) -> Result<()> {
    let mut lifecycle = None;
    let mut at = Position {
        next: 0,
        running: None,
    };
    super::healing(NODE, |_| {
        serve(ros, setup, opts, &mut report, &mut at, &mut lifecycle)
    })
}

/// Where the episodes are, across participants.
struct Position {
    /// The index of the next episode to start.
    next: usize,
    /// The episode running when the participant was lost (handed over to the next one).
    running: Option<DemandGenerator>,
}

/// One participant's life: the episodes from `at` on, until done, stopped, or the participant is
/// lost.
fn serve(
    ros: &RosOptions,
    setup: &Setup,
    opts: &Options,
    report: &mut impl FnMut(Outcome) -> Result<()>,
    at: &mut Position,
    keep: &mut Option<super::lifecycle::LifecycleHandle>,
) -> Result<()> {
    let (ctx, watch) = ros.context(NODE)?;
    let mut node = ros.node(&ctx, NODE, &parameters(setup, opts))?;
    let out = Writers::new(&mut node, ros)?;
    let sub_decisions = subscription::<rm::MatchDecision>(&mut node, &topics::DECISIONS)?;
    let sub_assignments = subscription::<rm::Assignments>(&mut node, &topics::ASSIGNMENTS)?;
    let sub_progress = subscription::<rm::Progress>(&mut node, &topics::PROGRESS)?;
    let sub_recorder_progress =
        subscription::<rm::Progress>(&mut node, &topics::RECORDER_PROGRESS)?;
    let peers = &[
        rm::Progress::ROLE_MATCH_MAKER,
        rm::Progress::ROLE_RECORDER,
        rm::Progress::ROLE_MATCHER,
    ];
    let on_shutdown = super::lifecycle::OnShutdown::AtNextEpisode;
    let roles = (rm::Progress::ROLE_WORLD, &peers[..]);
    let up = super::start_node(&mut node, ros, NODE, roles, on_shutdown, (watch, keep))?;
    let (lifecycle, log) = (&up.lifecycle, &up.log);
    // Configured and activated first (a managed world), then it looks for its peers.
    if at.running.is_none() && !lifecycle.wait_until_active(log) {
        log.info("shut down (lifecycle) before any episode");
        return Ok(());
    }
    await_peers(opts, || {
        let listened = [
            sub_decisions.get_publisher_count(&node),
            sub_assignments.get_publisher_count(&node),
            sub_recorder_progress.get_publisher_count(&node),
        ];
        (out.stream_readers(&node), listened)
    })?;
    // A reader matched a moment ago may still miss a volatile sample: let the matches settle.
    // Under DDS Security a pair is matched before its crypto tokens have arrived, and a sample
    // sent in between can be lost for good (seen in CI: the recorder never held tick 0), so a
    // secured world waits longer.
    let secured = ros.keystore()?.is_some();
    std::thread::sleep(Duration::from_millis(if secured { 2000 } else { 300 }));

    // The match-maker's and the recorder's progress come as one input (each says its role).
    let mut inputs = inputs(vec![
        input(samples(&sub_decisions), Input::Decision),
        input(samples(&sub_assignments), Input::Assignments),
        input(samples(&sub_progress), Input::Progress),
        input(samples(&sub_recorder_progress), Input::Progress),
    ]);
    // A signal ends the episode with an error naming it; the loss of this participant ends it
    // with ParticipantLost, and the next participant takes the episode over.
    let mut stops = up.stops().fuse();
    while at.running.is_some() || at.next < opts.episodes.len() {
        let mut world = match at.running.take() {
            Some(mut world) => {
                log.info(&format!(
                    "handing episode {} over to this participant at tick {}",
                    world.run_id(),
                    world.tick()
                ));
                world.handover(Instant::now());
                world
            }
            // Deactivated: the next episode waits until the world is active again.
            None if !lifecycle.wait_until_active(log) => {
                log.info("shut down (lifecycle): no more episodes");
                break;
            }
            None => {
                at.next += 1;
                new_episode(setup, opts, &opts.episodes[at.next - 1])
            }
        };
        let run_id = world.run_id().to_string();
        let ran = smol::block_on(drive(
            &mut world,
            &mut inputs,
            &mut stops,
            &|l| log.lines(l),
            async |world: &mut DemandGenerator, o| {
                out.publish(o, &world.journal().counters)?;
                Ok(Flow::Go)
            },
        ));
        match ran {
            Ok(Ended::Done) => {}
            Ok(Ended::Stopped(sig)) => bail!("stopped by {sig} in episode {run_id}"),
            Err(e) if e.downcast_ref::<super::ParticipantLost>().is_some() => {
                log.warn(&format!(
                    "{e} in episode {run_id} at tick {}: handing it over to a new participant",
                    world.tick()
                ));
                world.journal().handled("participant_restarts");
                at.running = Some(world);
                return Err(e);
            }
            Err(e) => return Err(e),
        }
        super::return_free_memory();
        report(world.outcome())?;
    }
    // Our writers must outlive the retransmissions of the last samples.
    std::thread::sleep(Duration::from_millis(50));
    Ok(())
}

/// The world node's parameters (`ros2 param list /demand_generator`): its first episode's.
fn parameters(setup: &Setup, opts: &Options) -> Vec<(&'static str, ParameterValue)> {
    let (run_id, first_seed) = opts.episodes.first().cloned().unwrap_or_default();
    let mode = setup.world.params.mode.as_str().into();
    vec![
        ("run_id", ParameterValue::String(run_id)),
        (
            "episodes",
            ParameterValue::Integer(opts.episodes.len() as i64),
        ),
        ("mode", ParameterValue::String(mode)),
        // A string: ROS integers are i64 and the seed is a u64.
        ("seed", ParameterValue::String(first_seed.to_string())),
        (
            "duration_s",
            ParameterValue::Integer(setup.conditions(first_seed).duration_s as i64),
        ),
        ("clock_factor", ParameterValue::Double(opts.clock.factor())),
    ]
}

/// The world of episode `(run_id, seed)`, started (its `Episode` is out).
fn new_episode(setup: &Setup, opts: &Options, (run_id, seed): &(String, u64)) -> DemandGenerator {
    let mut world = DemandGenerator::new(
        setup,
        Config {
            run_id: run_id.clone(),
            seed: *seed,
            with_recorder: opts.with_recorder,
            clock: opts.clock,
            join_timeout: opts.startup_timeout,
            decision_timeout: opts.decision_timeout,
        },
    );
    world.start(setup, Instant::now());
    world
}

/// Waits until every reader of the world's streams and every writer it listens to is matched:
/// `matched` says the readers per stream topic and the writers of decisions, assignments and the
/// recorder's progress.
fn await_peers(opts: &Options, matched: impl Fn() -> ([usize; 4], [usize; 3])) -> Result<()> {
    let readers = 1 + opts.with_recorder as usize + opts.extra_readers;
    let deadline = Instant::now() + opts.startup_timeout;
    loop {
        let (subs, [decisions, assignments, recorder]) = matched();
        let ready = subs.iter().all(|&n| n >= readers)
            && decisions >= 1
            && assignments >= 1
            && (!opts.with_recorder || recorder >= 1);
        if ready {
            return Ok(());
        }
        if Instant::now() > deadline {
            bail!(
                "no match_maker{} appeared within {:?} (readers per stream topic: {subs:?}, decision writers: {decisions})",
                if opts.with_recorder { " and recorder" } else { "" },
                opts.startup_timeout,
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The world's writers, and what they published so far.
struct Writers {
    episode: Publisher<rm::Episode>,
    requests: Publisher<rm::RideRequest>,
    drivers: Publisher<rm::DriverState>,
    events: Publisher<rm::RideEvent>,
    tick: Publisher<rm::WorldTick>,
    clock: Publisher<rosgraph_msgs::Clock>,
    counters: Publisher<rm::NodeCounters>,
    snapshot: Publisher<rm::WorldSnapshot>,
    applied_decisions: Publisher<rm::MatchDecision>,
    applied_assignments: Publisher<rm::Assignments>,
    /// Largest sample: a snapshot travels in parts below it.
    budget: usize,
    me: String,
    /// Requests, driver states and events this participant's writers published so far: DDS
    /// numbers their samples 1, 2, …, and a snapshot says where it stands (a resuming recorder
    /// drops exactly what it covers).
    published: Cell<(u64, u64, u64)>,
}

impl Writers {
    fn new(node: &mut ros2_client::Node, ros: &RosOptions) -> Result<Self> {
        Ok(Writers {
            episode: publisher(node, &topics::EPISODE)?,
            requests: publisher(node, &topics::REQUESTS)?,
            drivers: publisher(node, &topics::DRIVER_STATES)?,
            events: publisher(node, &topics::EVENTS)?,
            tick: publisher(node, &topics::TICK)?,
            clock: publisher(node, &topics::CLOCK)?,
            counters: publisher(node, &topics::COUNTERS)?,
            snapshot: publisher(node, &topics::SNAPSHOT)?,
            applied_decisions: publisher(node, &topics::APPLIED_DECISIONS)?,
            applied_assignments: publisher(node, &topics::APPLIED_ASSIGNMENTS)?,
            budget: ros.sample_budget(),
            me: node.fully_qualified_name(),
            published: Cell::new((0, 0, 0)),
        })
    }

    /// Matched readers of the stream topics (requests, driver states, events, ticks).
    fn stream_readers(&self, node: &ros2_client::Node) -> [usize; 4] {
        [
            self.requests.get_subscription_count(node),
            self.drivers.get_subscription_count(node),
            self.events.get_subscription_count(node),
            self.tick.get_subscription_count(node),
        ]
    }

    /// Publishes one output of the world (`counters`: the world's, for [`Output::Counters`]).
    fn publish(&self, o: Output, counters: &Counters) -> Result<()> {
        let count = |f: fn(&mut (u64, u64, u64)) -> &mut u64| {
            let mut p = self.published.get();
            *f(&mut p) += 1;
            self.published.set(p);
        };
        match o {
            Output::Episode(m) => put(&self.episode, &topics::EPISODE, m)?,
            Output::Request(m) => {
                put(&self.requests, &topics::REQUESTS, m)?;
                count(|p| &mut p.0);
            }
            Output::DriverState(m) => {
                put(&self.drivers, &topics::DRIVER_STATES, m)?;
                count(|p| &mut p.1);
            }
            Output::Event(m) => {
                put(&self.events, &topics::EVENTS, m)?;
                count(|p| &mut p.2);
            }
            Output::Tick(m) => put(&self.tick, &topics::TICK, m)?,
            Output::Clock(m) => put(&self.clock, &topics::CLOCK, m)?,
            Output::Snapshot(mut m) => {
                (m.requests_seq, m.driver_states_seq, m.events_seq) = self.published.get();
                let tick = m.tick;
                for part in crate::protocol::parts::snapshot_parts(m, self.budget)
                    .map_err(|r| anyhow::anyhow!("the snapshot of tick {tick}: {r}"))?
                {
                    put(&self.snapshot, &topics::SNAPSHOT, part)?;
                }
            }
            Output::AppliedDecision { decision, batch } => {
                put(
                    &self.applied_decisions,
                    &topics::APPLIED_DECISIONS,
                    decision,
                )?;
                for part in batch {
                    put(
                        &self.applied_assignments,
                        &topics::APPLIED_ASSIGNMENTS,
                        part,
                    )?;
                }
            }
            // Monitoring only: a failure to send is not the episode's.
            Output::Counters(t) => {
                let _ = self.counters.publish(counters.to_msg(&self.me, t));
            }
        }
        Ok(())
    }
}
