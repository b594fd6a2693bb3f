//! `recorder`: a thin DDS shell over [`crate::machine::recorder::Recorder`]: subscribes to every
//! topic of [`crate::protocol::topics::RECORDED`] and writes them to a rosbag2-compatible bag ([`crate::bag`]) as
//! they arrive, like `ros2 bag record`. It knows the episode protocol, so it also reports its
//! progress (the world never runs far ahead of it) and finishes a bag by itself once it holds the
//! whole episode; episode after episode.

use super::driver::{drive, input, inputs, Ended, Flow, Inputs};
use super::now_ns;
use super::{numbered_samples, publisher, put, samples, subscription, RosOptions};
use crate::bag::BagWriter;
use crate::machine::recorder::{Config, Input, Output, Recorder, Sample};
use crate::protocol::msgs::{ridematch_msgs as rm, rosgraph_msgs};
use crate::protocol::topics;
use crate::protocol::wire::{Counters, Participant, Reject};
use anyhow::{bail, Context as _, Result};
use futures::StreamExt;
use ros2_client::{ParameterValue, Subscription};
use std::path::PathBuf;
use std::time::{Duration, Instant};

pub const NODE: &str = "recorder";

#[derive(Debug, serde::Serialize)]
pub struct Outcome {
    pub bag: PathBuf,
    pub messages: Vec<(String, u64)>,
    pub counters: Counters,
    pub complete: bool,
    /// The live view's totals so far (with `--live`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub live: Option<crate::live::LiveStats>,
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
    /// Stream what is recorded to viewers over WebSocket (feature `live`).
    pub live: Option<crate::live::LiveOptions>,
}

/// The live view's server while the recorder runs (`None`: no `--live`).
type Live = Option<crate::live::LiveServer>;

/// Starts the live view if asked for.
fn start_live(ros: &RosOptions, opts: &Options) -> Result<Live> {
    let Some(live) = opts.live else {
        return Ok(None);
    };
    live.check(ros.keystore.is_some())
        .map_err(anyhow::Error::msg)?;
    let server = crate::live::LiveServer::start(
        live.addr,
        crate::live::recording_channels(),
        live.limits,
        live.page,
        |line| eprintln!("[{NODE}] {line}"),
    )?;
    eprintln!(
        "[{NODE}] live view on ws://{} (Foxglove: open a connection, Foxglove WebSocket, this URL){}",
        server.local_addr(),
        if live.page {
            format!("; the live page: http://{}/", server.local_addr())
        } else {
            String::new()
        }
    );
    Ok(Some(server))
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
    // The live view outlives a participant that is replaced: viewers stay connected.
    let live = start_live(ros, opts)?;
    let mut recorded = 0u64;
    let mut lifecycle = None;
    let ended = super::healing(NODE, |restarts| {
        serve(
            ros,
            opts,
            restarts,
            &mut recorded,
            &mut lifecycle,
            &live,
            &mut report,
        )
    });
    if let Some(server) = live {
        let s = server.close();
        eprintln!(
            "[{NODE}] live view closed: {} viewers, {} messages sent, {} dropped",
            s.viewers, s.sent, s.dropped
        );
    }
    ended
}

/// One participant's life: bags until done, stopped, or the participant is lost.
fn serve(
    ros: &RosOptions,
    opts: &Options,
    restarts: u32,
    recorded: &mut u64,
    keep: &mut Option<super::lifecycle::LifecycleHandle>,
    live: &Live,
    report: &mut impl FnMut(&Outcome),
) -> Result<()> {
    let (idle_timeout, episodes) = (opts.idle_timeout, opts.episodes);
    let (ctx, watch) = ros.context(NODE)?;
    let bags_dir = ParameterValue::String(opts.bags_dir.display().to_string());
    let mut node = ros.node(&ctx, NODE, &[("bags_dir", bags_dir)])?;
    let subs = Readers::new(&mut node)?;
    let pub_progress = publisher::<rm::Progress>(&mut node, &topics::RECORDER_PROGRESS)?;
    let roles = (
        rm::Progress::ROLE_RECORDER,
        &[rm::Progress::ROLE_WORLD, rm::Progress::ROLE_MATCH_MAKER][..],
    );
    let on_shutdown = super::lifecycle::OnShutdown::Terminate;
    let up = super::start_node(&mut node, ros, NODE, roles, on_shutdown, (watch, keep))?;
    let (lifecycle, log) = (&up.lifecycle, &up.log);
    let mut rec = Recorder::new(Config {
        node: node.fully_qualified_name(),
        participant: super::own_participant(&ctx),
        idle_timeout,
    });
    if restarts > 0 {
        rec.journal().handled("participant_restarts");
    }

    let publish = |p: rm::Progress| put(&pub_progress, &topics::RECORDER_PROGRESS, p);
    let mut inputs = subs.inputs();
    // A JOINED waits until every recorded topic's writer is matched.
    let heard = || subs.writers_matched(&node);
    let mut stops = up.stops().fuse();
    // One bag per episode; the subscriptions stay.
    loop {
        if !lifecycle.wait_until_active(log) {
            log.info("shut down (lifecycle)");
            return Ok(());
        }
        let mut bag = Bag::default();
        // Waits for an episode as long as it takes (like `ros2 bag record`); during one, silence
        // means the world died. SIGHUP / SIGINT / SIGTERM stop recording and finish the bag
        // (footer, summary, metadata); a lost participant finishes it too, then `healing`
        // continues it on a new participant.
        let ended = smol::block_on(drive(
            &mut rec,
            &mut inputs,
            &mut stops,
            &|l| log.lines(l),
            async |rec: &mut Recorder, o| match o {
                Output::Join { progress, run_id } => {
                    super::await_writers(log, &run_id, heard);
                    publish(progress)?;
                    Ok(Flow::Go)
                }
                Output::Progress(p) => {
                    publish(p)?;
                    Ok(Flow::Go)
                }
                o => bag.carry_out(rec, o, opts, live, log),
            },
        ));
        // Ok(Some(..)): the episode is whole; Ok(None): stopped by a signal.
        let result = ended.map(|ended| match ended {
            Ended::Done => bag.whole.take(),
            Ended::Stopped(sig) => {
                log.info(&format!("stopping on {sig}: finishing the bag"));
                None
            }
        });
        let Some(writer) = bag.sink else {
            // No bag was opened: only a signal ends the wait for an episode.
            if result?.is_none() {
                return Ok(());
            }
            bail!("no episode was seen: nothing recorded");
        };
        let mut outcome = finish_bag(result, writer, &mut rec, log)?;
        outcome.outcome.live = live.as_ref().map(|l| l.stats());
        let complete = outcome.complete;
        if complete {
            publish(outcome.last.clone())?;
        }
        report(&outcome.outcome);
        if !complete {
            return Ok(());
        }
        *recorded += 1;
        if episodes.is_some_and(|n| *recorded >= n) {
            // Let the last HOLDS be acknowledged before the writer goes away.
            std::thread::sleep(Duration::from_millis(300));
            return Ok(());
        }
    }
}

/// Opens the bag of episode `e` (a new one, or the next file of the one its directory holds):
/// the writer, and the last tick the earlier files hold when it continues one.
fn open_bag(
    opts: &Options,
    e: &rm::Episode,
    log: &super::NodeLog,
) -> Result<(BagWriter, Option<Option<u32>>)> {
    let dir = opts
        .out
        .clone()
        .unwrap_or_else(|| opts.bags_dir.join(&e.run_id));
    let earlier = crate::eval::replay::continuable_bag(&dir, e.nonce)?;
    log.info(&match earlier {
        Some(last) => format!("continuing the bag of episode {} in {} (its files hold ticks up to {last:?}): waiting for the world to take this recorder", e.run_id, dir.display()),
        None => format!("recording episode {} to {}", e.run_id, dir.display()),
    });
    let mut bag = BagWriter::for_recording(&dir, earlier.is_some())?;
    bag.split_every(opts.max_bag_duration_s);
    Ok((bag, earlier))
}

/// A finished bag's outcome, and the final HOLDS to publish when the episode is whole.
struct Finished {
    outcome: Outcome,
    complete: bool,
    last: rm::Progress,
}

/// Finishes the bag of an episode whose recording ended with `result` (`Some`: whole, with its
/// final HOLDS and counters; `None`: stopped by a signal); an error is returned with where the bag
/// is.
fn finish_bag(
    result: Result<Option<(rm::Progress, Counters)>>,
    writer: BagWriter,
    rec: &mut Recorder,
    log: &super::NodeLog,
) -> Result<Finished> {
    let messages = writer.counts();
    match result {
        Ok(Some((last, counters))) => {
            let bag = writer.finish()?;
            super::return_free_memory();
            Ok(Finished {
                outcome: Outcome {
                    bag,
                    messages,
                    counters,
                    complete: true,
                    live: None,
                },
                complete: true,
                last,
            })
        }
        Ok(None) => {
            let counters = rec.abandon();
            let bag = writer.finish()?;
            log.info(&format!(
                "stopped before the episode's end; {} is finished and holds what arrived",
                bag.display()
            ));
            Ok(Finished {
                outcome: Outcome {
                    bag,
                    messages,
                    counters,
                    complete: false,
                    live: None,
                },
                complete: false,
                last: rm::Progress::default(),
            })
        }
        Err(e) => {
            rec.abandon();
            let bag = writer.finish()?;
            Err(e.context(format!(
                "recording stopped early; {} holds what arrived",
                bag.display()
            )))
        }
    }
}

/// The recorder's subscriptions.
struct Readers {
    episode: Subscription<rm::Episode>,
    requests: Subscription<rm::RideRequest>,
    drivers: Subscription<rm::DriverState>,
    events: Subscription<rm::RideEvent>,
    tick: Subscription<rm::WorldTick>,
    clock: Subscription<rosgraph_msgs::Clock>,
    decisions: Subscription<rm::MatchDecision>,
    assignments: Subscription<rm::Assignments>,
    applied_decisions: Subscription<rm::MatchDecision>,
    applied_assignments: Subscription<rm::Assignments>,
    progress: Subscription<rm::Progress>,
    snapshot: Subscription<rm::WorldSnapshot>,
}

impl Readers {
    fn new(node: &mut ros2_client::Node) -> Result<Self> {
        Ok(Readers {
            episode: subscription(node, &topics::EPISODE)?,
            requests: subscription(node, &topics::REQUESTS)?,
            drivers: subscription(node, &topics::DRIVER_STATES)?,
            events: subscription(node, &topics::EVENTS)?,
            tick: subscription(node, &topics::TICK)?,
            clock: subscription(node, &topics::CLOCK)?,
            decisions: subscription(node, &topics::DECISIONS)?,
            assignments: subscription(node, &topics::ASSIGNMENTS)?,
            applied_decisions: subscription(node, &topics::APPLIED_DECISIONS)?,
            applied_assignments: subscription(node, &topics::APPLIED_ASSIGNMENTS)?,
            progress: subscription(node, &topics::PROGRESS)?,
            snapshot: subscription(node, &topics::SNAPSHOT)?,
        })
    }

    /// Every subscription as the recorder's inputs.
    fn inputs(&self) -> Inputs<'_, Input> {
        inputs(vec![
            input(samples(&self.episode), Input::Episode),
            recorded_topic(&self.requests, Sample::Requests),
            recorded_topic(&self.drivers, Sample::Drivers),
            recorded_topic(&self.events, Sample::Events),
            recorded_topic(&self.tick, Sample::Tick),
            recorded_topic(&self.clock, Sample::Clock),
            recorded_topic(&self.decisions, Sample::Decisions),
            recorded_topic(&self.assignments, Sample::Assignments),
            recorded_topic(&self.applied_decisions, Sample::AppliedDecision),
            recorded_topic(&self.applied_assignments, Sample::AppliedAssignments),
            input(samples(&self.progress), Input::Progress),
            input(samples(&self.snapshot), Input::Snapshot),
        ])
    }

    /// Matched writers of every recorded topic (the world's copies are sent only at a
    /// match-maker's take-over, so they are not waited for).
    fn writers_matched(&self, node: &ros2_client::Node) -> Vec<usize> {
        vec![
            self.requests.get_publisher_count(node),
            self.drivers.get_publisher_count(node),
            self.events.get_publisher_count(node),
            self.tick.get_publisher_count(node),
            self.clock.get_publisher_count(node),
            self.decisions.get_publisher_count(node),
            self.assignments.get_publisher_count(node),
        ]
    }
}

/// A recorded topic's samples as the recorder's inputs (`wrap` says which topic).
fn recorded_topic<'a, T: crate::protocol::msgs::RosMessage + 'static>(
    sub: &'a ros2_client::Subscription<T>,
    wrap: fn(T) -> Sample,
) -> futures::stream::LocalBoxStream<'a, Option<Input>> {
    input(numbered_samples(sub), move |m| sample_input(m, wrap))
}

/// The bag of one episode, as the recorder machine writes it.
#[derive(Default)]
struct Bag {
    sink: Option<BagWriter>,
    /// The episode is whole: its final HOLDS and counters.
    whole: Option<(rm::Progress, Counters)>,
}

impl Bag {
    /// Carries out one of the recorder's file outputs; the episode's end says [`Flow::Done`].
    fn carry_out(
        &mut self,
        rec: &mut Recorder,
        o: Output,
        opts: &Options,
        live: &Live,
        log: &super::NodeLog,
    ) -> Result<Flow> {
        match o {
            Output::Open(e) => {
                let (bag, earlier) = open_bag(opts, &e, log)?;
                if let Some(server) = live.as_ref().filter(|_| earlier.is_none()) {
                    server.new_episode(&format!("{}-{}", e.run_id, e.nonce));
                }
                self.sink = Some(bag);
                rec.on_bag(earlier, Instant::now(), now_ns())?;
            }
            Output::Write {
                channel,
                sim_ns,
                wall_ns,
                data,
            } => {
                self.writer()?.write(channel, sim_ns, wall_ns, &data)?;
                if let Some(server) = live {
                    server.log(channel as u32, sim_ns, &data);
                }
            }
            Output::Flush => self.writer()?.flush()?,
            Output::Gap { first, last } => self.writer()?.record_gap(first, last)?,
            Output::Complete { last, counters } => {
                self.whole = Some((last, counters));
                return Ok(Flow::Done);
            }
            // The shell publishes these.
            Output::Join { .. } | Output::Progress(_) => {}
        }
        Ok(Flow::Go)
    }

    /// The bag being written.
    fn writer(&mut self) -> Result<&mut BagWriter> {
        self.sink.as_mut().context("no bag is open")
    }
}

/// A received sample of a recorded topic as the recorder's input, with its sender, its writer's
/// sequence number and when it arrived (a refused one keeps its reason).
fn sample_input<T>(m: Result<(T, Participant, u64), Reject>, wrap: fn(T) -> Sample) -> Input {
    let seq = m.as_ref().ok().map(|(_, _, seq)| *seq);
    Input::Sample(m.map(|(msg, from, _)| (wrap(msg), from)), seq, now_ns())
}
