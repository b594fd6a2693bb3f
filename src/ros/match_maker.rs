//! `match_maker`: a thin DDS shell over [`crate::machine::match_maker::MatchMaker`]: keeps the
//! pool of unmatched requests and idle drivers from the topics, runs the timing policy once per
//! simulated second, calls the matcher's `MatchBatch` when it matches, and publishes every
//! decision (with its observation) and batch; episode after episode.

use super::{after, call_match_batch, publisher, samples, subscription, RosOptions};
use crate::data::RoadData;
pub use crate::machine::match_maker::EpisodeSummary;
use crate::machine::match_maker::{Config, MatchMaker, Output};
use crate::protocol::msgs::ridematch_msgs as rm;
use crate::protocol::topics;
use crate::protocol::wire::Counters;
use anyhow::{bail, Result};
use futures::{FutureExt, StreamExt};
use ros2_client::ParameterValue;
use std::path::PathBuf;
use std::time::Duration;

pub const NODE: &str = "match_maker";

#[derive(Debug, Clone)]
pub struct Options {
    /// Timing policy spec (see [`crate::policy`]); parsed once the episode's mode is known.
    pub policy: String,
    pub sample: bool,
    pub data_dir: PathBuf,
    /// Episodes to serve before exiting; `None`: until stopped (SIGINT/SIGTERM).
    pub episodes: Option<u64>,
    /// Give up when nothing arrives for this long during an episode.
    pub idle_timeout: Duration,
    /// How long to wait for the matcher service at start.
    pub startup_timeout: Duration,
    /// How long one `MatchBatch` call may take before it is sent again (twice in all; then the
    /// matcher counts as gone).
    pub match_timeout: Duration,
}

/// How often the node looks at the time when nothing arrives (re-joins, the idle timeout).
const TIME_STEP: Duration = Duration::from_millis(250);

/// Samples taken in before each decision step at most.
const MAX_SAMPLES_PER_STEP: usize = 100_000;

/// One sample of any topic the match-maker reads.
enum Input {
    Episode(Sample<rm::Episode>),
    Request(Sample<rm::RideRequest>),
    Driver(Sample<rm::DriverState>),
    Event(Sample<rm::RideEvent>),
    Tick(Sample<rm::WorldTick>),
    Snapshot(Sample<rm::WorldSnapshot>),
}

type Sample<T> = Result<(T, crate::protocol::wire::Participant), crate::protocol::wire::Reject>;

#[derive(Debug, serde::Serialize)]
pub struct Outcome {
    pub counters: Counters,
    pub episodes: u64,
    pub decisions: u64,
    pub matches: u64,
}

/// Serves episodes until `opts.episodes` are done or a signal stops it between episodes;
/// `report` gets each episode's summary as it ends. A participant that dies is replaced
/// ([`super::healing`]) and the node rejoins its episode as a restarted match_maker does (the
/// world's snapshot), so a lockstep episode goes on exactly.
pub fn run(
    ros: &RosOptions,
    opts: &Options,
    mut report: impl FnMut(&EpisodeSummary),
) -> Result<Outcome> {
    let data = RoadData::load(&opts.data_dir)?;
    let mut outcome = Outcome {
        counters: Counters::default(),
        episodes: 0,
        decisions: 0,
        matches: 0,
    };
    let mut lifecycle = None;
    // A wait for the matcher is one budget (the start-up timeout), however many participants it
    // takes; once found, a later wait (after a heal) gets a budget of its own.
    let mut matcher_deadline = None;
    super::healing(NODE, |restarts| {
        if restarts > 0 {
            outcome.counters.handled("participant_restarts");
        }
        serve(
            ros,
            opts,
            &data,
            &mut matcher_deadline,
            &mut outcome,
            &mut lifecycle,
            &mut report,
        )
    })?;
    Ok(outcome)
}

/// One participant's life: episodes until done, stopped, or the participant is lost.
fn serve(
    ros: &RosOptions,
    opts: &Options,
    data: &RoadData,
    matcher_deadline: &mut Option<std::time::Instant>,
    outcome: &mut Outcome,
    keep: &mut Option<super::lifecycle::LifecycleHandle>,
    report: &mut impl FnMut(&EpisodeSummary),
) -> Result<()> {
    let (ctx, threads) = ros.context(NODE)?;
    let mut node = ros.node(
        &ctx,
        NODE,
        &[
            ("policy", ParameterValue::String(opts.policy.clone())),
            ("sample", ParameterValue::Boolean(opts.sample)),
            (
                "episodes",
                ParameterValue::Integer(opts.episodes.map_or(0, |n| n as i64)),
            ),
        ],
    )?;
    let client = super::match_batch_client(&mut node, ros)?;
    let call = super::MatchCall {
        timeout: opts.match_timeout,
        sample_budget: ros.sample_budget(),
    };
    let up = super::start_node(
        &mut node,
        ros,
        NODE,
        (
            rm::Progress::ROLE_MATCH_MAKER,
            &[rm::Progress::ROLE_WORLD, rm::Progress::ROLE_MATCHER],
        ),
        super::lifecycle::OnShutdown::Terminate,
        (threads, keep),
    )?;
    let (lifecycle, log) = (&up.lifecycle, &up.log);
    if !lifecycle.wait_until_active(log) {
        log.info("shut down (lifecycle) before any episode");
        return Ok(());
    }
    // Only join the episode's topics once the matcher is there: the world starts when it sees us.
    // A matcher not discovered within DISCOVERY_RETRY may be one whose discovery stalled (seen
    // in a soak: the matcher up and serving, this node never matched its service): a new
    // participant discovers it from scratch.
    let deadline =
        *matcher_deadline.get_or_insert_with(|| std::time::Instant::now() + opts.startup_timeout);
    let left = deadline.saturating_duration_since(std::time::Instant::now());
    if let Err(e) = super::wait_for_matcher(&client, &node, left.min(super::DISCOVERY_RETRY)) {
        if left <= super::DISCOVERY_RETRY {
            return Err(e);
        }
        return Err(super::ParticipantLost {
            why: super::LostBecause::NotDiscovered(format!(
                "no matcher serving {} within {:?}",
                topics::MATCH_BATCH_SERVICE,
                super::DISCOVERY_RETRY
            )),
        }
        .into());
    }
    *matcher_deadline = None;
    let sub_episode = subscription::<rm::Episode>(&mut node, &topics::EPISODE)?;
    let sub_requests = subscription::<rm::RideRequest>(&mut node, &topics::REQUESTS)?;
    let sub_drivers = subscription::<rm::DriverState>(&mut node, &topics::DRIVER_STATES)?;
    let sub_events = subscription::<rm::RideEvent>(&mut node, &topics::EVENTS)?;
    let sub_tick = subscription::<rm::WorldTick>(&mut node, &topics::TICK)?;
    let sub_snapshot = subscription::<rm::WorldSnapshot>(&mut node, &topics::SNAPSHOT)?;
    let pub_decisions = publisher::<rm::MatchDecision>(&mut node, &topics::DECISIONS)?;
    let pub_assignments = publisher::<rm::Assignments>(&mut node, &topics::ASSIGNMENTS)?;
    let pub_progress = publisher::<rm::Progress>(&mut node, &topics::PROGRESS)?;
    let pub_counters = publisher::<rm::NodeCounters>(&mut node, &topics::COUNTERS)?;
    let me = node.fully_qualified_name();
    // This node's participant, as the world names it in a snapshot.
    let my_participant = super::own_participant(&ctx);

    let mut mm = MatchMaker::new(
        Config {
            policy: opts.policy.clone(),
            sample: opts.sample,
            data_dir: opts.data_dir.clone(),
            node: me.clone(),
        },
        data.clone(),
    );
    // The counts go on from the participant before (if any).
    mm.journal().counters = std::mem::take(&mut outcome.counters);
    let mut s_episode = samples(&sub_episode).fuse();
    let mut s_requests = samples(&sub_requests).fuse();
    let mut s_drivers = samples(&sub_drivers).fuse();
    let mut s_events = samples(&sub_events).fuse();
    let mut s_tick = samples(&sub_tick).fuse();
    let mut s_snapshot = samples(&sub_snapshot).fuse();
    let mut last_input = std::time::Instant::now();
    let mut stops = up.stops().fuse();
    let closed = |what: &str| anyhow::anyhow!("the {what} stream closed");
    let mut stop = false;
    let served = smol::block_on(async {
        loop {
            let got_input = futures::select! {
                m = s_episode.next() => { mm.on_episode(m.ok_or_else(|| closed("episode"))?)?; true },
                m = s_requests.next() => { mm.on_request(m.ok_or_else(|| closed("request"))?)?; true },
                m = s_drivers.next() => { mm.on_driver(m.ok_or_else(|| closed("driver-state"))?)?; true },
                m = s_events.next() => { mm.on_event(m.ok_or_else(|| closed("event"))?)?; true },
                m = s_tick.next() => { mm.on_tick(m.ok_or_else(|| closed("tick"))?)?; true },
                m = s_snapshot.next() => { mm.on_snapshot(m.ok_or_else(|| closed("snapshot"))?, Some(my_participant))?; true },
                _ = after(TIME_STEP).fuse() => {
                    // Between episodes the node waits as long as it takes; during one, silence
                    // means the world died.
                    if mm.in_episode() && last_input.elapsed() > opts.idle_timeout {
                        bail!("nothing arrived for {:?} (waiting for tick {})", opts.idle_timeout, mm.next_tick());
                    }
                    mm.on_time(std::time::Instant::now());
                    false
                },
                stop = stops.next() => {
                    // A lost participant: the error makes `healing` replace it.
                    let sig = super::signal_or_lost(stop)?;
                    if mm.in_episode() {
                        log.warn(&format!("stopping on {sig} in the middle of an episode (at tick {})", mm.next_tick()));
                    } else {
                        log.info(&format!("stopping on {sig}"));
                    }
                    break;
                },
            };
            if got_input {
                last_input = std::time::Instant::now();
            }
            // Take every sample at hand (at most a bounded number: a flood must not stall the
            // decisions), then decide.
            for _ in 0..MAX_SAMPLES_PER_STEP {
                let took = match futures::future::select_all([
                    s_episode
                        .next()
                        .map(|m| m.map(Input::Episode))
                        .boxed_local(),
                    s_requests
                        .next()
                        .map(|m| m.map(Input::Request))
                        .boxed_local(),
                    s_drivers.next().map(|m| m.map(Input::Driver)).boxed_local(),
                    s_events.next().map(|m| m.map(Input::Event)).boxed_local(),
                    s_tick.next().map(|m| m.map(Input::Tick)).boxed_local(),
                    s_snapshot
                        .next()
                        .map(|m| m.map(Input::Snapshot))
                        .boxed_local(),
                ])
                .now_or_never()
                {
                    Some((Some(input), _, _)) => input,
                    Some((None, _, _)) => bail!("a subscription stream closed"),
                    None => break,
                };
                match took {
                    Input::Episode(m) => mm.on_episode(m)?,
                    Input::Request(m) => mm.on_request(m)?,
                    Input::Driver(m) => mm.on_driver(m)?,
                    Input::Event(m) => mm.on_event(m)?,
                    Input::Tick(m) => mm.on_tick(m)?,
                    Input::Snapshot(m) => mm.on_snapshot(m, Some(my_participant))?,
                }
            }
            mm.step()?;
            // Carry out what the machine asked for; a call's answer may ask for more.
            loop {
                let todo = mm.take_output();
                log.lines(mm.journal().take_lines());
                if todo.is_empty() {
                    break;
                }
                for o in todo {
                    let failed = |topic: &str, e: &dyn std::fmt::Debug| {
                        anyhow::anyhow!("cannot publish on {topic}: {e:?}")
                    };
                    match o {
                        Output::Join {
                            progress: p,
                            run_id,
                        } => {
                            super::await_writers(log, &run_id, || {
                                vec![
                                    sub_requests.get_publisher_count(&node),
                                    sub_drivers.get_publisher_count(&node),
                                    sub_events.get_publisher_count(&node),
                                    sub_tick.get_publisher_count(&node),
                                ]
                            });
                            pub_progress
                                .publish(p)
                                .map_err(|e| failed(topics::PROGRESS.name, &e))?;
                        }
                        Output::Call { tick, pool } => {
                            let answer = call_match_batch(
                                &client,
                                pool,
                                &format!("tick {tick}"),
                                &call,
                                log,
                                &mut mm.journal().counters,
                            )
                            .await?;
                            mm.on_answer(answer)?;
                        }
                        Output::Assignments(whole) => {
                            let t = whole.tick;
                            // In parts when larger than one sample; the world joins them.
                            for part in
                                crate::protocol::parts::assignments_parts(whole, call.sample_budget)
                                    .map_err(|r| anyhow::anyhow!("assignments of tick {t}: {r}"))?
                            {
                                pub_assignments
                                    .publish(part)
                                    .map_err(|e| failed(topics::ASSIGNMENTS.name, &e))?;
                            }
                        }
                        Output::Decision(d) => pub_decisions
                            .publish(d)
                            .map_err(|e| failed(topics::DECISIONS.name, &e))?,
                        Output::Done(p) | Output::Progress(p) => pub_progress
                            .publish(p)
                            .map_err(|e| failed(topics::PROGRESS.name, &e))?,
                        Output::Counters(t) => {
                            let _ = pub_counters.publish(mm.journal().counters.to_msg(&me, t));
                        }
                        Output::Ended(summary) => {
                            outcome.episodes += 1;
                            outcome.decisions += summary.decisions;
                            outcome.matches += summary.matches;
                            super::return_free_memory();
                            report(&summary);
                            // Deactivated: no new episode until active again.
                            if !lifecycle.wait_until_active(log) {
                                log.info("shut down (lifecycle)");
                                stop = true;
                            }
                        }
                    }
                }
            }
            if stop || opts.episodes.is_some_and(|n| outcome.episodes >= n) {
                break;
            }
        }
        Ok::<(), anyhow::Error>(())
    });
    outcome.counters = std::mem::take(&mut mm.journal().counters);
    served?;
    // Let the last samples be acknowledged before the writers go away.
    std::thread::sleep(Duration::from_millis(300));
    Ok(())
}
