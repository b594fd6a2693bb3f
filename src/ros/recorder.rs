//! `recorder`: a thin DDS shell over [`crate::machine::recorder::Recorder`]: subscribes to every
//! topic of [`crate::protocol::topics::RECORDED`] and writes them to a rosbag2-compatible bag ([`crate::bag`]) as
//! they arrive, like `ros2 bag record`. It knows the episode protocol, so it also reports its
//! progress (the world never runs far ahead of it) and finishes a bag by itself once it holds the
//! whole episode; episode after episode.

use super::now_ns;
use super::{after, numbered_samples, publisher, samples, subscription, RosOptions};
use crate::bag::BagWriter;
use crate::machine::recorder::{Config, Output, Recorder, Sample, REJOIN_EVERY};
use crate::protocol::msgs::{ridematch_msgs as rm, rosgraph_msgs};
use crate::protocol::topics;
use crate::protocol::wire::{Counters, Participant, Reject};
use anyhow::{bail, Context as _, Result};
use futures::{FutureExt, StreamExt};
use ros2_client::ParameterValue;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

pub const NODE: &str = "recorder";

#[derive(Debug, serde::Serialize)]
pub struct Outcome {
    pub bag: PathBuf,
    pub messages: Vec<(String, u64)>,
    pub counters: Counters,
    pub complete: bool,
}

/// Where and how the recorder writes.
#[derive(Debug, Clone)]
pub struct Options {
    /// One bag directory per run id in here.
    pub bags_dir: PathBuf,
    /// Exactly this bag directory (one episode).
    pub out: Option<PathBuf>,
    /// During an episode, give up after this long without a sample.
    pub idle_timeout: Duration,
    /// Episodes to record (`None`: until SIGINT/SIGTERM).
    pub episodes: Option<u64>,
    /// A new file every this many simulated seconds (0: one file per bag).
    pub max_bag_duration_s: u32,
}

/// Records episode after episode, each into `<bags_dir>/<run_id>/` (or exactly `out` when
/// given, for one episode), until `episodes` are recorded (`None`: until SIGHUP/SIGINT/SIGTERM,
/// which also finish the bag being written); `report` gets each bag's outcome. A participant
/// that dies is replaced ([`super::healing`]): the bag so far is finished, and the recorder
/// continues it in the next file as a restarted recorder does (the ticks it could not hear are
/// a gap in `metadata.yaml`).
pub fn run(ros: &RosOptions, opts: &Options, mut report: impl FnMut(&Outcome)) -> Result<()> {
    anyhow::ensure!(
        opts.out.is_none() || opts.episodes == Some(1),
        "--out names one bag: record one episode (--episodes 1), or use --bags-dir"
    );
    let mut recorded = 0u64;
    let mut lifecycle = None;
    super::healing(NODE, |restarts| {
        serve(
            ros,
            opts,
            restarts,
            &mut recorded,
            &mut lifecycle,
            &mut report,
        )
    })
}

/// One participant's life: bags until done, stopped, or the participant is lost.
fn serve(
    ros: &RosOptions,
    opts: &Options,
    restarts: u32,
    recorded: &mut u64,
    keep: &mut Option<super::lifecycle::LifecycleHandle>,
    report: &mut impl FnMut(&Outcome),
) -> Result<()> {
    let (bags_dir, out, idle_timeout, episodes) = (
        opts.bags_dir.as_path(),
        opts.out.as_deref(),
        opts.idle_timeout,
        opts.episodes,
    );
    let (ctx, threads) = ros.context(NODE)?;
    let mut node = ros.node(
        &ctx,
        NODE,
        &[(
            "bags_dir",
            ParameterValue::String(bags_dir.display().to_string()),
        )],
    )?;
    let sub_episode = subscription::<rm::Episode>(&mut node, &topics::EPISODE)?;
    let sub_requests = subscription::<rm::RideRequest>(&mut node, &topics::REQUESTS)?;
    let sub_drivers = subscription::<rm::DriverState>(&mut node, &topics::DRIVER_STATES)?;
    let sub_events = subscription::<rm::RideEvent>(&mut node, &topics::EVENTS)?;
    let sub_tick = subscription::<rm::WorldTick>(&mut node, &topics::TICK)?;
    let sub_clock = subscription::<rosgraph_msgs::Clock>(&mut node, &topics::CLOCK)?;
    let sub_decisions = subscription::<rm::MatchDecision>(&mut node, &topics::DECISIONS)?;
    let sub_assignments = subscription::<rm::Assignments>(&mut node, &topics::ASSIGNMENTS)?;
    let pub_progress = publisher::<rm::Progress>(&mut node, &topics::RECORDER_PROGRESS)?;
    let sub_progress = subscription::<rm::Progress>(&mut node, &topics::PROGRESS)?;
    let sub_snapshot = subscription::<rm::WorldSnapshot>(&mut node, &topics::SNAPSHOT)?;
    let up = super::start_node(
        &mut node,
        ros,
        NODE,
        (
            rm::Progress::ROLE_RECORDER,
            &[rm::Progress::ROLE_WORLD, rm::Progress::ROLE_MATCH_MAKER],
        ),
        super::lifecycle::OnShutdown::Terminate,
        (threads, keep),
    )?;
    let (lifecycle, log) = (&up.lifecycle, &up.log);
    let mut rec = Recorder::new(Config {
        node: node.fully_qualified_name(),
        participant: super::own_participant(&ctx),
    });
    if restarts > 0 {
        rec.journal().handled("participant_restarts");
    }

    let publish = |p: rm::Progress| {
        pub_progress
            .publish(p)
            .map_err(|e| anyhow::anyhow!("publish progress: {e:?}"))
    };
    let closed = |what: &str| anyhow::anyhow!("the {what} stream closed");

    let mut s_episode = samples(&sub_episode).fuse();
    let mut s_requests = numbered_samples(&sub_requests).fuse();
    let mut s_drivers = numbered_samples(&sub_drivers).fuse();
    let mut s_events = numbered_samples(&sub_events).fuse();
    let mut s_tick = numbered_samples(&sub_tick).fuse();
    let mut s_clock = numbered_samples(&sub_clock).fuse();
    let mut s_decisions = numbered_samples(&sub_decisions).fuse();
    let mut s_assignments = numbered_samples(&sub_assignments).fuse();
    let mut s_progress = samples(&sub_progress).fuse();
    let mut s_snapshot = samples(&sub_snapshot).fuse();

    let mut stops = up.stops().fuse();
    // One bag per episode; the subscriptions stay.
    loop {
        if !lifecycle.wait_until_active(log) {
            log.info("shut down (lifecycle)");
            return Ok(());
        }
        let mut sink: Option<BagWriter> = None;
        // Ok(Some(..)): the episode is whole; Ok(None): stopped by a signal.
        let result: Result<Option<(rm::Progress, Counters)>> = smol::block_on(async {
            loop {
                futures::select! {
                    m = s_episode.next() => rec.on_episode(m.ok_or_else(|| closed("episode"))?)?,
                    m = s_requests.next() => take(&mut rec, m, Sample::Requests)?,
                    m = s_drivers.next() => take(&mut rec, m, Sample::Drivers)?,
                    m = s_events.next() => take(&mut rec, m, Sample::Events)?,
                    m = s_tick.next() => take(&mut rec, m, Sample::Tick)?,
                    m = s_clock.next() => take(&mut rec, m, Sample::Clock)?,
                    m = s_decisions.next() => take(&mut rec, m, Sample::Decisions)?,
                    m = s_assignments.next() => take(&mut rec, m, Sample::Assignments)?,
                    m = s_progress.next() => rec.on_progress(m.ok_or_else(|| closed("progress"))?),
                    m = s_snapshot.next() => rec.on_snapshot(m.ok_or_else(|| closed("snapshot"))?),
                    // Wait for an episode as long as it takes (like `ros2 bag record`); during
                    // one, silence means the world died.
                    _ = after(if rec.resyncing() {
                        REJOIN_EVERY
                    } else if rec.in_episode() {
                        idle_timeout
                    } else {
                        super::FOREVER
                    }).fuse() => {
                        if !rec.resyncing() {
                            bail!("nothing arrived for {idle_timeout:?}")
                        }
                    },
                    // SIGHUP / SIGINT / SIGTERM: stop recording and finish the bag (footer,
                    // summary, metadata). A lost participant: finish it too, then `healing`
                    // continues it on a new participant.
                    stop = stops.next() => {
                        let sig = super::signal_or_lost(stop)?;
                        log.info(&format!("stopping on {sig}: finishing the bag"));
                        return Ok(None);
                    },
                };
                rec.step(Instant::now(), now_ns())?;
                // Carry out what the machine asked for; opening a bag asks for more.
                loop {
                    let todo = rec.take_output();
                    log.lines(rec.journal().take_lines());
                    if todo.is_empty() {
                        break;
                    }
                    for o in todo {
                        match o {
                            Output::Open(e) => {
                                let dir = out
                                    .map(Path::to_path_buf)
                                    .unwrap_or_else(|| bags_dir.join(&e.run_id));
                                let earlier = crate::eval::replay::continuable_bag(&dir, e.nonce)?;
                                match earlier {
                                    Some(last) => log.info(&format!("continuing the bag of episode {} in {} (its files hold ticks up to {last:?}): waiting for the world to take this recorder", e.run_id, dir.display())),
                                    None => log.info(&format!("recording episode {} to {}", e.run_id, dir.display())),
                                }
                                let mut bag = BagWriter::for_recording(&dir, earlier.is_some())?;
                                bag.split_every(opts.max_bag_duration_s);
                                sink = Some(bag);
                                rec.on_bag(earlier, Instant::now(), now_ns())?;
                            }
                            Output::Join { progress, run_id } => {
                                super::await_writers(log, &run_id, || {
                                    vec![
                                        sub_requests.get_publisher_count(&node),
                                        sub_drivers.get_publisher_count(&node),
                                        sub_events.get_publisher_count(&node),
                                        sub_tick.get_publisher_count(&node),
                                        sub_clock.get_publisher_count(&node),
                                        sub_decisions.get_publisher_count(&node),
                                        sub_assignments.get_publisher_count(&node),
                                    ]
                                });
                                publish(progress)?;
                            }
                            Output::Progress(p) => publish(p)?,
                            Output::Write {
                                channel,
                                sim_ns,
                                wall_ns,
                                data,
                            } => writer(&mut sink)?.write(channel, sim_ns, wall_ns, &data)?,
                            Output::Flush => writer(&mut sink)?.flush()?,
                            Output::Gap { first, last } => {
                                writer(&mut sink)?.record_gap(first, last)?
                            }
                            Output::Complete { last, counters } => {
                                return Ok(Some((last, counters)))
                            }
                        }
                    }
                }
            }
        });
        let Some(writer) = sink else {
            // No bag was opened: only a signal ends the wait for an episode.
            if result?.is_none() {
                return Ok(());
            }
            bail!("no episode was seen: nothing recorded");
        };
        let messages = writer.counts();
        match result {
            Ok(Some((last, counters))) => {
                let bag = writer.finish()?;
                super::return_free_memory();
                publish(last)?;
                report(&Outcome {
                    bag,
                    messages,
                    counters,
                    complete: true,
                });
            }
            Ok(None) => {
                let counters = rec.abandon();
                let bag = writer.finish()?;
                log.info(&format!(
                    "stopped before the episode's end; {} is finished and holds what arrived",
                    bag.display()
                ));
                report(&Outcome {
                    bag,
                    messages,
                    counters,
                    complete: false,
                });
                return Ok(());
            }
            Err(e) => {
                rec.abandon();
                let bag = writer.finish()?;
                return Err(e.context(format!(
                    "recording stopped early; {} holds what arrived",
                    bag.display()
                )));
            }
        }
        *recorded += 1;
        if episodes.is_some_and(|n| *recorded >= n) {
            // Let the last HOLDS be acknowledged before the writer goes away.
            std::thread::sleep(Duration::from_millis(300));
            return Ok(());
        }
    }
}

/// The bag being written.
fn writer(sink: &mut Option<BagWriter>) -> Result<&mut BagWriter> {
    sink.as_mut().context("no bag is open")
}

/// A received sample goes to the recorder as a [`Sample`] with its sender and sequence number (a
/// refused one keeps its reason).
fn take<T>(
    rec: &mut Recorder,
    m: Option<Result<(T, Participant, u64), Reject>>,
    wrap: fn(T) -> Sample,
) -> Result<()> {
    let m = m.ok_or_else(|| anyhow::anyhow!("a subscription stream closed"))?;
    let seq = m.as_ref().ok().map(|(_, _, seq)| *seq);
    rec.on_sample(m.map(|(msg, from, _)| (wrap(msg), from)), seq, now_ns());
    Ok(())
}
