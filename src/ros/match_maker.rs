//! `match_maker`: a thin DDS shell over [`crate::machine::match_maker::MatchMaker`]: keeps the
//! pool of unmatched requests and idle drivers from the topics, runs the timing policy once per
//! simulated second, calls the matcher's `MatchBatch` when it matches, and publishes every
//! decision (with its observation) and batch; episode after episode.

use super::driver::{drive, input, inputs, Ended, Flow, Inputs};
use super::{call_match_batch, publisher, put, samples, subscription, RosOptions};
use crate::data::RoadData;
pub use crate::machine::match_maker::EpisodeSummary;
use crate::machine::match_maker::{Config, Input, MatchMaker, Output};
use crate::protocol::msgs::ridematch_msgs as rm;
use crate::protocol::topics;
use crate::protocol::wire::{Counters, Participant};
use anyhow::Result;
use futures::StreamExt;
use ros2_client::{ParameterValue, Publisher, Subscription};
use std::path::PathBuf;
use std::time::{Duration, Instant};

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
    matcher_deadline: &mut Option<Instant>,
    outcome: &mut Outcome,
    keep: &mut Option<super::lifecycle::LifecycleHandle>,
    report: &mut impl FnMut(&EpisodeSummary),
) -> Result<()> {
    let (ctx, watch) = ros.context(NODE)?;
    let episodes = ParameterValue::Integer(opts.episodes.map_or(0, |n| n as i64));
    let params = [
        ("policy", ParameterValue::String(opts.policy.clone())),
        ("sample", ParameterValue::Boolean(opts.sample)),
        ("episodes", episodes),
    ];
    let mut node = ros.node(&ctx, NODE, &params)?;
    let client = super::match_batch_client(&mut node, ros)?;
    let call = super::MatchCall {
        timeout: opts.match_timeout,
        sample_budget: ros.sample_budget(),
    };
    let roles = (
        rm::Progress::ROLE_MATCH_MAKER,
        &[rm::Progress::ROLE_WORLD, rm::Progress::ROLE_MATCHER][..],
    );
    let on_shutdown = super::lifecycle::OnShutdown::Terminate;
    let up = super::start_node(&mut node, ros, NODE, roles, on_shutdown, (watch, keep))?;
    let (lifecycle, log) = (&up.lifecycle, &up.log);
    if !lifecycle.wait_until_active(log) {
        log.info("shut down (lifecycle) before any episode");
        return Ok(());
    }
    // Only join the episode's topics once the matcher is there: the world starts when it sees us.
    find_matcher(&client, &node, opts, matcher_deadline)?;
    let subs = Readers::new(&mut node)?;
    let out = Writers::new(&mut node, &client, &call)?;
    // This node's participant, as the world names it in a snapshot.
    let my_participant = super::own_participant(&ctx);

    let mut mm = MatchMaker::new(
        Config {
            policy: opts.policy.clone(),
            sample: opts.sample,
            data_dir: opts.data_dir.clone(),
            node: out.me.clone(),
            idle_timeout: opts.idle_timeout,
        },
        data.clone(),
    );
    // The counts go on from the participant before (if any).
    mm.journal().counters = std::mem::take(&mut outcome.counters);
    let mut inputs = subs.inputs(my_participant);
    let mut stops = up.stops().fuse();
    // The join waits until every stream topic's writer is matched.
    let heard = || subs.writers_matched(&node);
    let served = smol::block_on(drive(
        &mut mm,
        &mut inputs,
        &mut stops,
        &|l| log.lines(l),
        async |mm: &mut MatchMaker, o| {
            let Some(summary) = out.carry_out(mm, o, log, &heard).await? else {
                return Ok(Flow::Go);
            };
            outcome.episodes += 1;
            outcome.decisions += summary.decisions;
            outcome.matches += summary.matches;
            super::return_free_memory();
            report(&summary);
            if opts.episodes.is_some_and(|n| outcome.episodes >= n) {
                return Ok(Flow::Done);
            }
            // Deactivated: no new episode until active again.
            if !lifecycle.wait_until_active(log) {
                log.info("shut down (lifecycle)");
                return Ok(Flow::Done);
            }
            Ok(Flow::Go)
        },
    ));
    match served {
        Ok(Ended::Stopped(sig)) if mm.in_episode() => log.warn(&format!(
            "stopping on {sig} in the middle of an episode (at tick {})",
            mm.next_tick()
        )),
        Ok(Ended::Stopped(sig)) => log.info(&format!("stopping on {sig}")),
        _ => {}
    }
    outcome.counters = std::mem::take(&mut mm.journal().counters);
    served?;
    // Let the last samples be acknowledged before the writers go away.
    std::thread::sleep(Duration::from_millis(300));
    Ok(())
}

/// Waits for the matcher's service within the start-up budget `deadline` (one budget across
/// participants; found, the next wait gets a new one). A matcher not discovered within
/// [`super::DISCOVERY_RETRY`] may be one whose discovery stalled (seen in a soak: the matcher up
/// and serving, this node never matched its service): the participant counts as lost, and a new
/// one discovers it from scratch.
fn find_matcher(
    client: &super::MatchBatchClient,
    node: &ros2_client::Node,
    opts: &Options,
    deadline: &mut Option<Instant>,
) -> Result<()> {
    let budget_end = *deadline.get_or_insert_with(|| Instant::now() + opts.startup_timeout);
    let left = budget_end.saturating_duration_since(Instant::now());
    if let Err(e) = super::wait_for_matcher(client, node, left.min(super::DISCOVERY_RETRY)) {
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
    *deadline = None;
    Ok(())
}

/// The match-maker's subscriptions.
struct Readers {
    episode: Subscription<rm::Episode>,
    requests: Subscription<rm::RideRequest>,
    drivers: Subscription<rm::DriverState>,
    events: Subscription<rm::RideEvent>,
    tick: Subscription<rm::WorldTick>,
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
            snapshot: subscription(node, &topics::SNAPSHOT)?,
        })
    }

    /// Every subscription as the match-maker's inputs (`me`: this node's participant, which a
    /// snapshot for it names).
    fn inputs(&self, me: Participant) -> Inputs<'_, Input> {
        inputs(vec![
            input(samples(&self.episode), Input::Episode),
            input(samples(&self.requests), Input::Request),
            input(samples(&self.drivers), Input::Driver),
            input(samples(&self.events), Input::Event),
            input(samples(&self.tick), Input::Tick),
            input(samples(&self.snapshot), move |m| {
                Input::Snapshot(m, Some(me))
            }),
        ])
    }

    /// Matched writers of the world's stream topics.
    fn writers_matched(&self, node: &ros2_client::Node) -> Vec<usize> {
        vec![
            self.requests.get_publisher_count(node),
            self.drivers.get_publisher_count(node),
            self.events.get_publisher_count(node),
            self.tick.get_publisher_count(node),
        ]
    }
}

/// The match-maker's writers and its client of the matcher.
struct Writers<'a> {
    decisions: Publisher<rm::MatchDecision>,
    assignments: Publisher<rm::Assignments>,
    progress: Publisher<rm::Progress>,
    counters: Publisher<rm::NodeCounters>,
    me: String,
    client: &'a super::MatchBatchClient,
    call: &'a super::MatchCall,
}

impl<'a> Writers<'a> {
    fn new(
        node: &mut ros2_client::Node,
        client: &'a super::MatchBatchClient,
        call: &'a super::MatchCall,
    ) -> Result<Self> {
        Ok(Writers {
            decisions: publisher(node, &topics::DECISIONS)?,
            assignments: publisher(node, &topics::ASSIGNMENTS)?,
            progress: publisher(node, &topics::PROGRESS)?,
            counters: publisher(node, &topics::COUNTERS)?,
            me: node.fully_qualified_name(),
            client,
            call,
        })
    }
}

impl Writers<'_> {
    /// Carries out one output (a call's answer goes back to `mm`; a JOINED waits until `heard`
    /// says every stream topic's writer is matched); an episode's end is the shell's.
    async fn carry_out(
        &self,
        mm: &mut MatchMaker,
        o: Output,
        log: &super::NodeLog,
        heard: &impl Fn() -> Vec<usize>,
    ) -> Result<Option<EpisodeSummary>> {
        match o {
            Output::Join { progress, run_id } => {
                super::await_writers(log, &run_id, heard);
                put(&self.progress, &topics::PROGRESS, progress)?;
            }
            Output::Call { tick, pool } => {
                let (what, counters) = (format!("tick {tick}"), &mut mm.journal().counters);
                let answer =
                    call_match_batch(self.client, pool, &what, self.call, log, counters).await?;
                mm.on_answer(answer)?;
            }
            Output::Assignments(whole) => {
                let t = whole.tick;
                // In parts when larger than one sample; the world joins them.
                for part in
                    crate::protocol::parts::assignments_parts(whole, self.call.sample_budget)
                        .map_err(|r| anyhow::anyhow!("assignments of tick {t}: {r}"))?
                {
                    put(&self.assignments, &topics::ASSIGNMENTS, part)?;
                }
            }
            Output::Decision(d) => put(&self.decisions, &topics::DECISIONS, d)?,
            Output::Done(p) | Output::Progress(p) => put(&self.progress, &topics::PROGRESS, p)?,
            // Monitoring only: a failure to send is not the episode's.
            Output::Counters(t) => {
                let _ = self
                    .counters
                    .publish(mm.journal().counters.to_msg(&self.me, t));
            }
            Output::Ended(summary) => return Ok(Some(summary)),
        }
        Ok(None)
    }
}
