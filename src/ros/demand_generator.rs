//! `demand_generator`: the world as a ROS 2 node, a thin DDS shell over
//! [`crate::machine::demand_generator::DemandGenerator`]: runs episode after episode (see [`super`]),
//! publishing what happens and applying the assignments it receives, in lockstep or paced by the
//! wall clock.

use super::{after, publisher, samples, subscription, RosOptions};
pub use crate::machine::demand_generator::{Clock, Outcome};
use crate::machine::demand_generator::{Config, DemandGenerator, Output};
use crate::protocol::msgs::{ridematch_msgs as rm, rosgraph_msgs};
use crate::protocol::topics;
use crate::sim::scenario::Setup;
use anyhow::{bail, Context as _, Result};
use futures::{FutureExt, StreamExt};
use ros2_client::ParameterValue;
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
    let (ctx, threads) = ros.context(NODE)?;
    let cfg = setup.world;
    let first_seed = opts.episodes.first().map_or(0, |e| e.1);
    let sc = setup.conditions(first_seed);
    let mut node = ros.node(
        &ctx,
        NODE,
        &[
            (
                "run_id",
                ParameterValue::String(
                    opts.episodes
                        .first()
                        .map(|e| e.0.clone())
                        .unwrap_or_default(),
                ),
            ),
            (
                "episodes",
                ParameterValue::Integer(opts.episodes.len() as i64),
            ),
            (
                "mode",
                ParameterValue::String(cfg.params.mode.as_str().into()),
            ),
            // A string: ROS integers are i64 and the seed is a u64.
            ("seed", ParameterValue::String(first_seed.to_string())),
            ("duration_s", ParameterValue::Integer(sc.duration_s as i64)),
            ("clock_factor", ParameterValue::Double(opts.clock.factor())),
        ],
    )?;
    let pub_episode = publisher::<rm::Episode>(&mut node, &topics::EPISODE)?;
    let pub_requests = publisher::<rm::RideRequest>(&mut node, &topics::REQUESTS)?;
    let pub_drivers = publisher::<rm::DriverState>(&mut node, &topics::DRIVER_STATES)?;
    let pub_events = publisher::<rm::RideEvent>(&mut node, &topics::EVENTS)?;
    let pub_tick = publisher::<rm::WorldTick>(&mut node, &topics::TICK)?;
    let pub_clock = publisher::<rosgraph_msgs::Clock>(&mut node, &topics::CLOCK)?;
    let pub_counters = publisher::<rm::NodeCounters>(&mut node, &topics::COUNTERS)?;
    let pub_snapshot = publisher::<rm::WorldSnapshot>(&mut node, &topics::SNAPSHOT)?;
    let budget = ros.sample_budget();
    let sub_decisions = subscription::<rm::MatchDecision>(&mut node, &topics::DECISIONS)?;
    let sub_assignments = subscription::<rm::Assignments>(&mut node, &topics::ASSIGNMENTS)?;
    let sub_progress = subscription::<rm::Progress>(&mut node, &topics::PROGRESS)?;
    let sub_recorder_progress =
        subscription::<rm::Progress>(&mut node, &topics::RECORDER_PROGRESS)?;
    let up = super::start_node(
        &mut node,
        ros,
        NODE,
        (
            rm::Progress::ROLE_WORLD,
            &[
                rm::Progress::ROLE_MATCH_MAKER,
                rm::Progress::ROLE_RECORDER,
                rm::Progress::ROLE_MATCHER,
            ],
        ),
        super::lifecycle::OnShutdown::AtNextEpisode,
        (threads, keep),
    )?;
    let (lifecycle, log) = (&up.lifecycle, &up.log);
    // Configured and activated first (a managed world), then it looks for its peers.
    if at.running.is_none() && !lifecycle.wait_until_active(log) {
        log.info("shut down (lifecycle) before any episode");
        return Ok(());
    }

    // Wait until every reader of the world's streams and every writer it listens to is matched.
    let readers = 1 + opts.with_recorder as usize + opts.extra_readers;
    let deadline = Instant::now() + opts.startup_timeout;
    loop {
        let subs = [
            pub_requests.get_subscription_count(&node),
            pub_drivers.get_subscription_count(&node),
            pub_events.get_subscription_count(&node),
            pub_tick.get_subscription_count(&node),
        ];
        let ready = subs.iter().all(|&n| n >= readers)
            && sub_decisions.get_publisher_count(&node) >= 1
            && sub_assignments.get_publisher_count(&node) >= 1
            && (!opts.with_recorder || sub_recorder_progress.get_publisher_count(&node) >= 1);
        if ready {
            break;
        }
        if Instant::now() > deadline {
            bail!(
                "no match_maker{} appeared within {:?} (readers per stream topic: {subs:?}, decision writers: {})",
                if opts.with_recorder { " and recorder" } else { "" },
                opts.startup_timeout,
                sub_decisions.get_publisher_count(&node)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // A reader matched a moment ago may still miss a volatile sample: let the matches settle.
    // Under DDS Security a pair is matched before its crypto tokens have arrived, and a sample
    // sent in between can be lost for good (seen in CI: the recorder never held tick 0), so a
    // secured world waits longer.
    let secured = ros.keystore()?.is_some();
    std::thread::sleep(Duration::from_millis(if secured { 2000 } else { 300 }));

    let mut decisions = samples(&sub_decisions).fuse();
    let mut assignments = samples(&sub_assignments).fuse();
    // The match-maker's and the recorder's progress, as one stream (each says its role).
    let mut progress =
        futures::stream::select(samples(&sub_progress), samples(&sub_recorder_progress)).fuse();
    let me = node.fully_qualified_name();
    // A signal ends the episode with an error naming it; the loss of this participant ends it
    // with ParticipantLost, and the next participant takes the episode over.
    let mut stops = up.stops().fuse();
    // What this participant's writers published so far: DDS numbers their samples 1, 2, …, and
    // a snapshot says where it stands (a resuming recorder drops exactly what it covers).
    let published = std::cell::Cell::new((0u64, 0u64, 0u64));
    let count = |i: usize| {
        let mut p = published.get();
        match i {
            0 => p.0 += 1,
            1 => p.1 += 1,
            _ => p.2 += 1,
        }
        published.set(p);
    };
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
            None => {
                // Deactivated: the next episode waits until the world is active again.
                if !lifecycle.wait_until_active(log) {
                    log.info("shut down (lifecycle): no more episodes");
                    break;
                }
                let (run_id, seed) = &opts.episodes[at.next];
                at.next += 1;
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
        };
        let run_id = world.run_id().to_string();
        // Publishes what the machine produced, in order, and logs its lines.
        let flush = |world: &mut DemandGenerator| -> Result<()> {
            for o in world.take_output() {
                let failed = |topic: &str, e: &dyn std::fmt::Debug| {
                    anyhow::anyhow!("cannot publish on {topic}: {e:?}")
                };
                match o {
                    Output::Episode(m) => pub_episode
                        .publish(m)
                        .map_err(|e| failed(topics::EPISODE.name, &e))?,
                    Output::Request(m) => {
                        pub_requests
                            .publish(m)
                            .map_err(|e| failed(topics::REQUESTS.name, &e))?;
                        count(0);
                    }
                    Output::DriverState(m) => {
                        pub_drivers
                            .publish(m)
                            .map_err(|e| failed(topics::DRIVER_STATES.name, &e))?;
                        count(1);
                    }
                    Output::Event(m) => {
                        pub_events
                            .publish(m)
                            .map_err(|e| failed(topics::EVENTS.name, &e))?;
                        count(2);
                    }
                    Output::Tick(m) => pub_tick
                        .publish(m)
                        .map_err(|e| failed(topics::TICK.name, &e))?,
                    Output::Clock(m) => pub_clock
                        .publish(m)
                        .map_err(|e| failed(topics::CLOCK.name, &e))?,
                    Output::Snapshot(mut m) => {
                        (m.requests_seq, m.driver_states_seq, m.events_seq) = published.get();
                        let tick = m.tick;
                        for part in crate::protocol::parts::snapshot_parts(m, budget)
                            .map_err(|r| anyhow::anyhow!("the snapshot of tick {tick}: {r}"))?
                        {
                            pub_snapshot
                                .publish(part)
                                .map_err(|e| failed(topics::SNAPSHOT.name, &e))?;
                        }
                    }
                    // Monitoring only: a failure to send is not the episode's.
                    Output::Counters(t) => {
                        let _ = pub_counters.publish(world.journal().counters.to_msg(&me, t));
                    }
                }
            }
            log.lines(world.journal().take_lines());
            Ok(())
        };
        flush(&mut world)?;
        let ran = smol::block_on(async {
            while !world.is_finished() {
                let wait = world.wake_at().map_or(super::FOREVER, |w| {
                    w.saturating_duration_since(Instant::now())
                });
                futures::select! {
                    d = decisions.next() => world.on_decision(d.context("decision stream closed")?, Instant::now())?,
                    a = assignments.next() => world.on_assignments(a.context("assignment stream closed")?, Instant::now())?,
                    p = progress.next() => world.on_progress(p.context("progress stream closed")?, Instant::now())?,
                    stop = stops.next() => {
                        let sig = super::signal_or_lost(stop)?;
                        bail!("stopped by {sig} in episode {run_id}");
                    },
                    _ = after(wait).fuse() => {}
                }
                // Deadlines and pacing are checked after every input: a busy stream never
                // starves them.
                world.on_time(Instant::now())?;
                flush(&mut world)?;
            }
            Ok::<(), anyhow::Error>(())
        });
        if let Err(e) = ran {
            if e.downcast_ref::<super::ParticipantLost>().is_some() {
                log.warn(&format!(
                    "{e} in episode {run_id} at tick {}: handing it over to a new participant",
                    world.tick()
                ));
                world.journal().handled("participant_restarts");
                at.running = Some(world);
            }
            return Err(e);
        }
        super::return_free_memory();
        report(world.outcome())?;
    }
    // Our writers must outlive the retransmissions of the last samples.
    std::thread::sleep(Duration::from_millis(50));
    Ok(())
}
