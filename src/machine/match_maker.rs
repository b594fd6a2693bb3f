//! The match-maker as a state machine (the `match_maker` node without DDS), episode after
//! episode.
//!
//! It takes an `Episode`, asks the shell to join it ([`Output::Join`]), rebuilds the pool of
//! unmatched requests and idle drivers from the world's samples, and decides every tick once it
//! holds as many samples as the tick's totals say ([`MatchMaker::step`]). A match (or a policy that previews the batch)
//! asks the shell for one `MatchBatch` call ([`Output::Call`]); the answer comes back through
//! [`MatchMaker::on_answer`]. The final tick ends the episode ([`Output::Done`]) and the machine
//! waits for the next one.
//!
//! The pool follows the world: a request or driver the match-maker dispatched is held out of the
//! pool until the world confirms the match (the request's MATCHED event, the driver's EN_ROUTE
//! state; in lockstep they come with the next tick) and goes back into it when no confirmation
//! came within [`HOLD_TICKS`] decided ticks (the world refused that assignment, or with wall
//! pacing dropped it as late), so the two never disagree for long. With wall pacing a match-maker that fell behind
//! decides only the newest complete tick and skips the older ones (`ticks_skipped`): the world
//! does not wait for them.

use super::Journal;
use crate::data::RoadData;
use crate::matching::Mode;
use crate::policy::{MatchPreview, Observation};
use crate::policy::{PolicySpec, TimingPolicy};
use crate::protocol::msgs::{ridematch_msgs as rm, stamp};
use crate::protocol::parts::{Assembler, Order, Pushed};
use crate::protocol::wire::{self, Participant, Received, Reject};
use crate::sim::demand::RequestSpec;
use crate::sim::world::RecentActivity;
use anyhow::{bail, Result};
use std::collections::{BTreeMap, HashSet, VecDeque};
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(Debug, Clone)]
pub struct Config {
    /// Timing policy spec (see [`crate::policy`]); parsed once the episode's mode is known.
    pub policy: String,
    pub sample: bool,
    pub data_dir: PathBuf,
    /// This node's name, in its `Progress` messages.
    pub node: String,
    /// Silence during an episode after which the world counts as dead (the node's loop ends).
    pub idle_timeout: Duration,
}

/// Something the match-maker does, in order.
#[derive(Debug, Clone, PartialEq)]
pub enum Output {
    /// Join this episode: publish `progress` once the node hears every topic it reads.
    Join {
        progress: rm::Progress,
        run_id: String,
    },
    /// Call `MatchBatch` with this pool and give the answer to [`MatchMaker::on_answer`] (no
    /// output follows a call until then).
    Call {
        tick: u32,
        pool: rm::MatchBatchRequest,
    },
    /// The batch of a tick (whole: the shell splits it into parts).
    Assignments(rm::Assignments),
    Decision(rm::MatchDecision),
    /// The episode's end.
    Done(rm::Progress),
    /// Publish this progress now (RESUMED: this node took the world's handover).
    Progress(rm::Progress),
    /// Time to publish the counters (monitoring), at this tick.
    Counters(u32),
    /// An episode is over.
    Ended(EpisodeSummary),
}

/// Decided ticks a dispatched request or driver stays out of the pool without the world's
/// confirmation.
pub const HOLD_TICKS: u32 = 10;

/// One episode as the match-maker saw it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EpisodeSummary {
    pub run_id: String,
    pub seed: u64,
    pub decisions: u64,
    pub matches: u64,
    pub ticks_skipped: u64,
}

/// The match-maker's view of the world, rebuilt from messages only.
#[derive(Default)]
struct Pool {
    /// Unmatched requests by id, with the message they came in.
    waiting: BTreeMap<u64, (RequestSpec, rm::RideRequest)>,
    /// Idle drivers by id.
    idle: BTreeMap<u64, rm::DriverState>,
    /// Every id seen, to refuse duplicates.
    seen_requests: HashSet<u64>,
    /// Requests whose MATCHED or CANCELLED event came before the request itself: DDS does not
    /// order across topics, and during the warm-up the world matches without waiting for us.
    ended_early: HashSet<u64>,
    /// Dispatched, not yet confirmed by the world: by the tick of the dispatch.
    held: VecDeque<Held>,
    received: (u64, u64, u64),
    /// The history behind the extended observation, fed as the world feeds its own.
    activity: RecentActivity,
}

/// What one tick's batch took out of the pool, until the world confirms it.
struct Held {
    tick: u32,
    requests: BTreeMap<u64, (RequestSpec, rm::RideRequest)>,
    drivers: BTreeMap<u64, rm::DriverState>,
}

impl Pool {
    /// The world confirmed (or ended) the request: it is no longer held.
    fn confirm_request(&mut self, id: u64) -> bool {
        self.held
            .iter_mut()
            .any(|h| h.requests.remove(&id).is_some())
    }

    fn confirm_driver(&mut self, id: u64) {
        for h in &mut self.held {
            h.drivers.remove(&id);
        }
    }

    /// Takes a dispatched batch out of the pool until the world confirms it.
    fn hold(&mut self, tick: u32, assignments: &[rm::Assignment]) {
        let mut held = Held {
            tick,
            requests: BTreeMap::new(),
            drivers: BTreeMap::new(),
        };
        for a in assignments {
            if let Some(d) = self.idle.remove(&a.driver) {
                held.drivers.insert(a.driver, d);
            }
            for r in &a.requests {
                if let Some(q) = self.waiting.remove(r) {
                    held.requests.insert(*r, q);
                }
            }
        }
        self.held.push_back(held);
    }

    /// What the world has not confirmed within [`HOLD_TICKS`] goes back into the pool.
    fn release_unconfirmed(&mut self, now: u32) -> usize {
        let mut released = 0;
        while self.held.front().is_some_and(|h| h.tick + HOLD_TICKS < now) {
            let h = self.held.pop_front().expect("checked");
            released += h.requests.len() + h.drivers.len();
            self.waiting.extend(h.requests);
            self.idle.extend(h.drivers);
        }
        self.held
            .retain(|h| !(h.requests.is_empty() && h.drivers.is_empty()));
        released
    }
}

/// The episode being served.
struct Episode {
    msg: rm::Episode,
    mode: Mode,
    policy: Box<dyn TimingPolicy>,
    owners: wire::Owners,
    pool: Pool,
    /// World ticks received, not yet decided.
    ticks: VecDeque<rm::WorldTick>,
    last_match: i64,
    next_tick: u32,
    summary: EpisodeSummary,
    /// The call whose answer is due.
    awaiting: Option<Pending>,
    /// Whether the pool follows the world: from tick 0 of a fresh episode, or from the
    /// snapshot of a running one this match-maker took over. Until then the world's samples
    /// wait in `early`.
    synced: bool,
    early: Vec<(Early, Participant)>,
    /// Ticks after tick 0 that came before the match-maker was synced (the newest few).
    early_ticks: VecDeque<rm::WorldTick>,
    /// Not synced: when to say JOINED again (the world takes over an episode only once its old
    /// match-maker has been silent a while).
    next_join: Option<Instant>,
    snapshot_parts: Assembler<rm::WorldSnapshot>,
    /// The last tick received (a copy of it, re-sent after a snapshot, is ignored).
    last_tick: Option<rm::WorldTick>,
    /// After the world's handover: how many of the requests, driver states and events it sends
    /// again this node holds already (skipped).
    replay_skip: (u64, u64, u64),
    /// The last decision published, with its batch: sent again after a handover whose world
    /// has not got it.
    last_sent: Option<(u32, Vec<Output>)>,
}

/// A world sample that came before the match-maker was synced.
enum Early {
    Request(rm::RideRequest),
    Driver(rm::DriverState),
    Event(rm::RideEvent),
}

impl Early {
    fn tick(&self) -> Option<u32> {
        let stamp = match self {
            Early::Request(m) => &m.stamp,
            Early::Driver(m) => &m.stamp,
            Early::Event(m) => &m.stamp,
        };
        wire::tick_of_stamp(stamp).ok()
    }
}

/// Samples held before the match-maker is synced, at most (more are refused).
pub const MAX_EARLY: usize = 100_000;
/// Ticks kept before the match-maker is synced (the newest).
pub const MAX_EARLY_TICKS: usize = 64;
/// How often a match-maker not yet synced says JOINED again.
pub const REJOIN_EVERY: Duration = Duration::from_secs(1);

/// A decision waiting for its `MatchBatch` answer.
struct Pending {
    t: u32,
    obs: Observation,
    /// The answer is the preview (the policy has not decided yet); else it is the batch.
    preview: bool,
}

/// The match-maker (see the module doc).
pub struct MatchMaker {
    cfg: Config,
    data: RoadData,
    journal: Journal,
    episode: Option<Episode>,
    /// The last few episodes that ended, with their DONE.
    ended: super::Ended,
    out: Vec<Output>,
}

impl MatchMaker {
    pub fn new(cfg: Config, data: RoadData) -> Self {
        MatchMaker {
            cfg,
            data,
            journal: Journal::default(),
            episode: None,
            ended: super::Ended::default(),
            out: Vec::new(),
        }
    }

    /// What to do, in order.
    pub fn take_output(&mut self) -> Vec<Output> {
        std::mem::take(&mut self.out)
    }

    pub fn journal(&mut self) -> &mut Journal {
        &mut self.journal
    }

    /// Whether an episode is being served (silence then means the world died).
    pub fn in_episode(&self) -> bool {
        self.episode.is_some()
    }

    /// The next tick to decide (0 between episodes).
    pub fn next_tick(&self) -> u32 {
        self.episode.as_ref().map_or(0, |e| e.next_tick)
    }

    /// An `Episode` sample: the first one from a world starts serving it.
    pub fn on_episode(&mut self, m: Result<(rm::Episode, Participant), Reject>) -> Result<()> {
        let (e, from) = match m {
            Ok(x) => x,
            Err(r) => {
                self.journal.reject("episode", r);
                return Ok(());
            }
        };
        if let Some(ep) = &mut self.episode {
            // The same episode again (a transient-local copy) is nothing to do; another one is
            // refused until this one ended.
            match ep.owners.episode(from, &e) {
                Ok(wire::EpisodeNews::HandedOver) => return self.take_handover(&e, from),
                Ok(_) => {}
                Err(r) => self.journal.reject("episode", r),
            }
            return Ok(());
        }
        if let Some(say) = self.ended.on_episode(&e, from, &mut self.journal) {
            self.out.extend(say.into_iter().map(Output::Progress));
            return Ok(());
        }
        let mode = match e.mode.as_str() {
            "hailing" => Mode::Hailing,
            "pooling" => Mode::Pooling,
            other => {
                self.journal.reject(
                    "episode",
                    Reject::BadField(format!("unknown mode `{other}`")),
                );
                return Ok(());
            }
        };
        if e.road_nodes as usize != self.data.nodes.len() {
            bail!(
                "the world routes on {} road nodes, {} has {}",
                e.road_nodes,
                self.cfg.data_dir.display(),
                self.data.nodes.len()
            );
        }
        let spec = PolicySpec::parse(&self.cfg.policy, mode, &self.cfg.data_dir)?
            .sampling(self.cfg.sample);
        let mut pool = Pool::default();
        pool.activity
            .set_clock_at_tick0(RecentActivity::clock_at_tick0(e.start_s, e.warmup_s));
        let mut policy = spec.build();
        policy.reset(e.seed);
        self.journal.info(format!(
            "episode {} ({}, seed {}) with policy {}",
            e.run_id,
            e.mode,
            e.seed,
            policy.name()
        ));
        let mut owners = wire::Owners::default();
        owners.episode(from, &e).expect("no episode yet");
        // Join it: the world starts once it sees this, and listens to us only.
        self.out.push(Output::Join {
            progress: progress(&self.cfg.node, rm::Progress::JOINED, e.nonce, 0),
            run_id: e.run_id.clone(),
        });
        self.episode = Some(Episode {
            summary: EpisodeSummary {
                run_id: e.run_id.clone(),
                seed: e.seed,
                decisions: 0,
                matches: 0,
                ticks_skipped: 0,
            },
            msg: e,
            mode,
            policy,
            owners,
            pool,
            ticks: VecDeque::new(),
            last_match: -1,
            next_tick: 0,
            awaiting: None,
            synced: false,
            early: Vec::new(),
            early_ticks: VecDeque::new(),
            next_join: None,
            snapshot_parts: Assembler::new(1, crate::sim::batch::MAX_BATCH_SIDE, Order::Any),
            last_tick: None,
            replay_skip: (0, 0, 0),
            last_sent: None,
        });
        Ok(())
    }

    /// The episode's world moved to participant `from` (its handover `e`, checked): answers
    /// RESUMED, skips what the world sends again that this node holds, and sends its decision
    /// again if the world waits for it.
    fn take_handover(&mut self, e: &rm::Episode, from: Participant) -> Result<()> {
        let node = self.cfg.node.clone();
        let ep = self.episode.as_mut().expect("in an episode");
        ep.replay_skip = wire::replay_skip(e, ep.pool.received)
            .map_err(|lost| anyhow::anyhow!("{lost}: this match_maker's pool would be wrong"))?;
        self.journal.handled("world_handovers");
        self.journal.info(format!(
            "the world of episode {} moved to participant {from} (handover {}, at tick {}); skipping the {:?} samples it sends again that this node holds",
            e.run_id, e.handover, e.handover_tick, ep.replay_skip
        ));
        self.out.push(Output::Progress(progress(
            &node,
            rm::Progress::RESUMED,
            e.nonce,
            e.handover,
        )));
        if let Some((t, sent)) = &ep.last_sent {
            if *t >= e.handover_tick {
                self.journal.handled("decisions_sent_again");
                self.out.extend(sent.iter().cloned());
            }
        }
        Ok(())
    }

    /// Before the pool is synced, a world sample is also remembered: should a snapshot come
    /// (this match-maker joined a running episode), the samples it does not cover are taken
    /// again on top of it.
    fn remember_early<T: Clone>(
        &mut self,
        m: &Result<(T, Participant), Reject>,
        wrap: fn(T) -> Early,
    ) {
        let Some(ep) = self.episode.as_mut().filter(|e| !e.synced) else {
            return;
        };
        if let Ok((x, from)) = m {
            if ep.owners.world(*from) == wire::Ownership::Owner && ep.early.len() < MAX_EARLY {
                ep.early.push((wrap(x.clone()), *from));
            }
        }
    }

    /// The pool follows the world from here. After a snapshot (`covered` = its tick) the
    /// remembered samples stamped later are taken again on top of it; after tick 0 of a fresh
    /// episode they were taken already.
    fn sync(&mut self, covered: Option<u32>) -> Result<()> {
        let Some(ep) = self.episode.as_mut() else {
            return Ok(());
        };
        ep.synced = true;
        ep.next_join = None;
        let early = std::mem::take(&mut ep.early);
        let Some(c) = covered else {
            return Ok(());
        };
        for (sample, from) in early {
            if sample.tick().is_none_or(|t| t <= c) {
                continue;
            }
            match sample {
                Early::Request(m) => self.on_request(Ok((m, from)))?,
                Early::Driver(m) => self.on_driver(Ok((m, from)))?,
                Early::Event(m) => self.on_event(Ok((m, from)))?,
            }
        }
        // Ticks that came before the snapshot, from its tick on.
        let ep = self.episode.as_mut().expect("in an episode");
        for t in std::mem::take(&mut ep.early_ticks) {
            let expected = ep.ticks.back().map_or(ep.next_tick, |b| b.tick + 1);
            if t.tick == expected {
                ep.last_tick = Some(t.clone());
                ep.ticks.push_back(t);
            }
        }
        Ok(())
    }

    /// A `WorldSnapshot` sample (or one of its parts): the world's state for a match-maker that
    /// took over a running episode. Taken only from the episode's world, only while not synced,
    /// and only when it names this match-maker (`me`, when known).
    pub fn on_snapshot(
        &mut self,
        m: Result<(rm::WorldSnapshot, Participant), Reject>,
        me: Option<Participant>,
    ) -> Result<()> {
        let Some(ep) = self.episode.as_mut() else {
            if let Err(r) = m {
                self.journal.reject("snapshot", r);
            }
            return Ok(());
        };
        let s = match m.and_then(|(s, from)| ep.owners.require_world(from, "snapshot").map(|()| s))
        {
            Ok(s) => s,
            Err(r) => {
                self.journal.reject("snapshot", r);
                return Ok(());
            }
        };
        if ep.synced || s.episode != ep.msg.nonce || me.is_some_and(|me| me.0 != s.match_maker) {
            // Another match-maker's, or this one follows the world already.
            self.journal.handled("snapshots_not_for_us");
            return Ok(());
        }
        let s = match ep.snapshot_parts.push(s) {
            Ok(Pushed::Complete(s)) => s,
            Ok(_) => return Ok(()),
            Err(r) => {
                self.journal.reject("snapshot", r);
                return Ok(());
            }
        };
        let mut pool = Pool::default();
        pool.activity
            .set_clock_at_tick0(RecentActivity::clock_at_tick0(
                ep.msg.start_s,
                ep.msg.warmup_s,
            ));
        if s.recent_decided_ticks.len() != s.recent_idle_drivers.len() {
            self.journal.reject(
                "snapshot",
                Reject::BadField("recent decided ticks and idle counts differ in length".into()),
            );
            return Ok(());
        }
        let decided: Vec<(u32, u32)> = s
            .recent_decided_ticks
            .iter()
            .copied()
            .zip(s.recent_idle_drivers.iter().copied())
            .collect();
        pool.activity.restore(
            &s.recent_request_ticks,
            &decided,
            s.tick,
            s.last_dispatch_tick,
        );
        for r in s.waiting {
            match wire::parse_request(&self.data, &r) {
                Ok(spec) => {
                    pool.seen_requests.insert(spec.id);
                    pool.waiting.insert(spec.id, (spec, r));
                }
                Err(e) => self.journal.reject("snapshot request", e),
            }
        }
        for d in s.idle {
            match wire::parse_driver(&self.data, &d) {
                Ok((_, id, _, _)) => {
                    pool.idle.insert(id, d);
                }
                Err(e) => self.journal.reject("snapshot driver", e),
            }
        }
        pool.received = (s.requests_total, s.driver_states_total, s.events_total);
        ep.pool = pool;
        ep.last_match = s.last_match_tick;
        ep.next_tick = s.tick;
        ep.ticks.clear();
        ep.last_tick = None;
        self.journal.handled("snapshots");
        self.journal.info(format!(
            "took over episode {} at tick {} from the world's snapshot ({} waiting, {} idle)",
            ep.msg.run_id,
            s.tick,
            ep.pool.waiting.len(),
            ep.pool.idle.len()
        ));
        self.sync(Some(s.tick))
    }

    /// Time passes: a match-maker that joined but is not synced says JOINED again every
    /// [`REJOIN_EVERY`] (the world takes over an episode from a silent match-maker only).
    pub fn on_time(&mut self, now: Instant) {
        let node = self.cfg.node.clone();
        let Some(ep) = self.episode.as_mut().filter(|e| !e.synced) else {
            return;
        };
        match ep.next_join {
            None => ep.next_join = Some(now + REJOIN_EVERY),
            Some(at) if now >= at => {
                ep.next_join = Some(now + REJOIN_EVERY);
                self.out.push(Output::Join {
                    progress: progress(&node, rm::Progress::JOINED, ep.msg.nonce, 0),
                    run_id: ep.msg.run_id.clone(),
                });
            }
            Some(_) => {}
        }
    }

    pub fn on_request(&mut self, m: Result<(rm::RideRequest, Participant), Reject>) -> Result<()> {
        self.remember_early(&m, Early::Request);
        let Some((r, ep)) = world_sample(&mut self.journal, &mut self.episode, m, "request", |e| {
            (&mut e.pool.received.0, &mut e.replay_skip.0)
        }) else {
            return Ok(());
        };
        let refused = match wire::parse_request(&self.data, &r) {
            Err(r) => Some(r),
            Ok(spec) if ep.summary.decisions > 0 && spec.t < ep.next_tick => {
                Some(Reject::TimeBackwards {
                    got: spec.t,
                    now: ep.next_tick,
                })
            }
            Ok(spec) if !ep.pool.seen_requests.insert(spec.id) => Some(Reject::DuplicateId {
                what: "request",
                id: spec.id,
            }),
            Ok(spec) => {
                ep.pool.activity.request_arrived(spec.t);
                if !ep.pool.ended_early.remove(&spec.id) {
                    ep.pool.waiting.insert(spec.id, (spec, r));
                }
                None
            }
        };
        match refused {
            Some(r) => self.journal.reject("request", r),
            None => self.journal.handled("requests"),
        }
        Ok(())
    }

    pub fn on_driver(&mut self, m: Result<(rm::DriverState, Participant), Reject>) -> Result<()> {
        self.remember_early(&m, Early::Driver);
        let Some((d, ep)) = world_sample(
            &mut self.journal,
            &mut self.episode,
            m,
            "driver state",
            |e| (&mut e.pool.received.1, &mut e.replay_skip.1),
        ) else {
            return Ok(());
        };
        let refused = match wire::parse_driver(&self.data, &d) {
            Err(r) => Some(r),
            Ok((_, id, status, _)) if status == rm::DriverState::IDLE => {
                ep.pool.confirm_driver(id);
                ep.pool.idle.insert(id, d).map(|_| Reject::DuplicateId {
                    what: "idle driver",
                    id,
                })
            }
            Ok((_, id, _, _)) => {
                ep.pool.confirm_driver(id);
                ep.pool.idle.remove(&id);
                None
            }
        };
        match refused {
            Some(r) => self.journal.reject("driver state", r),
            None => self.journal.handled("driver_states"),
        }
        Ok(())
    }

    pub fn on_event(&mut self, m: Result<(rm::RideEvent, Participant), Reject>) -> Result<()> {
        self.remember_early(&m, Early::Event);
        let Some((e, ep)) = world_sample(&mut self.journal, &mut self.episode, m, "event", |e| {
            (&mut e.pool.received.2, &mut e.replay_skip.2)
        }) else {
            return Ok(());
        };
        let pool = &mut ep.pool;
        if (e.kind == rm::RideEvent::MATCHED || e.kind == rm::RideEvent::CANCELLED)
            && pool.waiting.remove(&e.request).is_none()
            && !pool.confirm_request(e.request)
            && !pool.seen_requests.contains(&e.request)
        {
            pool.ended_early.insert(e.request);
        }
        self.journal.handled("events");
        Ok(())
    }

    pub fn on_tick(&mut self, m: Result<(rm::WorldTick, Participant), Reject>) -> Result<()> {
        let Some(ep) = self.episode.as_mut() else {
            self.journal.reject(
                "tick",
                m.err().unwrap_or(Reject::ForeignParticipant {
                    what: "tick",
                    owner: "the world",
                }),
            );
            return Ok(());
        };
        match m.and_then(|(t, from)| ep.owners.require_world(from, "tick").map(|()| t)) {
            // Not synced: tick 0 starts a fresh episode; a later tick is of an episode this
            // match-maker joins while it runs (or forged), and waits for the world's snapshot.
            // Refused (to a node that has not seen tick 0 it is from the future), but kept in
            // case the world's snapshot makes it current.
            Ok(t) if !ep.synced && t.tick > 0 => {
                if ep.early_ticks.len() >= MAX_EARLY_TICKS {
                    ep.early_ticks.pop_front();
                }
                let got = t.tick;
                ep.early_ticks.push_back(t);
                self.journal
                    .reject("tick", Reject::FutureTick { got, now: 0 });
            }
            Ok(t) if !ep.synced => {
                self.sync(None)?;
                let ep = self.episode.as_mut().expect("in an episode");
                ep.last_tick = Some(t.clone());
                ep.ticks.push_back(t);
            }
            // The copy of a tick the world sends again after a snapshot.
            Ok(t) if ep.last_tick.as_ref() == Some(&t) => self.journal.handled("tick_repeats"),
            Ok(t) => {
                // The world publishes every tick once, in order: the next one is the only one
                // that can come.
                let expected = ep.ticks.back().map_or(ep.next_tick, |b| b.tick + 1);
                if t.tick < expected && ep.owners.handovers() > 0 {
                    // Sent again after the world's handover: held already.
                    self.journal.handled("replayed_duplicates");
                } else if t.tick < expected {
                    self.journal.reject(
                        "tick",
                        Reject::TimeBackwards {
                            got: t.tick,
                            now: expected,
                        },
                    );
                } else if t.tick > expected {
                    self.journal.reject(
                        "tick",
                        Reject::FutureTick {
                            got: t.tick,
                            now: expected,
                        },
                    );
                } else {
                    ep.last_tick = Some(t.clone());
                    ep.ticks.push_back(t);
                }
            }
            Err(r) => self.journal.reject("tick", r),
        }
        Ok(())
    }

    /// The answer to the last [`Output::Call`]; `None` when the matcher refused the batch (it
    /// then matches nobody).
    pub fn on_answer(&mut self, answer: Option<rm::MatchBatchResponse>) -> Result<()> {
        let ep = self
            .episode
            .as_mut()
            .filter(|e| e.awaiting.is_some())
            .ok_or_else(|| anyhow::anyhow!("a MatchBatch answer without a call"))?;
        let Pending {
            t,
            mut obs,
            preview,
        } = ep.awaiting.take().expect("checked");
        let answer = answer.unwrap_or_default();
        if preview {
            obs.preview = Some(MatchPreview {
                riders: answer
                    .assignments
                    .iter()
                    .map(|a| a.requests.len() as u32)
                    .sum(),
                f_pick_s: answer.f_pick_s,
                f_detour_s: answer.f_detour_s,
            });
            // A match dispatches exactly the previewed batch (as in the world).
            self.decide(t, obs, Some(answer));
        } else {
            self.publish(t, obs, Some(answer));
        }
        self.decide_ready()
    }

    /// Decides every tick whose samples are all here, until a call is due. The `on_*` inputs
    /// only take samples in; the shell steps once it has taken every sample at hand, so that
    /// with wall pacing a match-maker that fell behind sees the newest tick and skips the stale
    /// ones.
    pub fn step(&mut self) -> Result<()> {
        self.decide_ready()
    }

    fn decide_ready(&mut self) -> Result<()> {
        loop {
            let Some(ep) = self.episode.as_mut() else {
                return Ok(());
            };
            if ep.awaiting.is_some() {
                return Ok(());
            }
            let received = ep.pool.received;
            let complete = |tick: &rm::WorldTick| {
                received.0 >= tick.requests_total
                    && received.1 >= tick.driver_states_total
                    && received.2 >= tick.events_total
            };
            let Some(tick) = ep.ticks.front() else {
                return Ok(());
            };
            if !complete(tick) {
                return Ok(());
            }
            let tick = ep.ticks.pop_front().expect("checked");
            let t = tick.tick;
            if tick.done {
                self.out.push(Output::Counters(t));
                let done = progress(&self.cfg.node, rm::Progress::DONE, ep.msg.nonce, t);
                self.out.push(Output::Done(done.clone()));
                let ep = self.episode.take().expect("checked");
                self.ended.remember(ep.owners.clone(), done);
                self.out.push(Output::Ended(ep.summary));
                return Ok(());
            }
            if t <= ep.msg.warmup_s {
                // The world decided the warm-up itself; take over from its last match.
                ep.last_match = tick.last_match_tick;
                ep.pool.activity.set_last_dispatch(tick.last_dispatch_tick);
            }
            ep.next_tick = t + 1;
            if t < ep.msg.warmup_s {
                continue;
            }
            // Wall pacing: the world does not wait, so a tick with a newer complete one behind
            // it is stale: skip it.
            if ep.msg.clock_factor > 0.0 && ep.ticks.front().is_some_and(complete) {
                ep.summary.ticks_skipped += 1;
                self.journal.handled("ticks_skipped");
                continue;
            }
            let pool = &mut ep.pool;
            let released = pool.release_unconfirmed(t);
            if released > 0 {
                self.journal.warn(format!(
                    "the world did not confirm {released} dispatched request(s)/driver(s) within {HOLD_TICKS} ticks: back in the pool at tick {t}"
                ));
                self.journal.handled("unconfirmed_released");
            }
            let mut obs = Observation::of_pool(
                t,
                ep.last_match,
                pool.waiting.values().map(|(s, _)| s.t),
                pool.idle.len(),
            );
            pool.activity.decision_tick(t, obs.idle_drivers);
            pool.activity.fill(&mut obs, t);
            // T_t counts from the scored window's start, as in the world.
            obs.t = t - ep.msg.warmup_s;
            // A policy that looks at the batch a match would make gets it before deciding.
            if ep.policy.wants_preview() {
                self.call(t, obs, true);
            } else {
                self.decide(t, obs, None);
            }
        }
    }

    /// Asks the shell for a `MatchBatch` of the current pool.
    fn call(&mut self, t: u32, obs: Observation, preview: bool) {
        let ep = self.episode.as_mut().expect("in an episode");
        let pool = rm::MatchBatchRequest {
            mode: ep.mode.as_str().into(),
            speed_mps: ep.msg.speed_mps,
            min_ddr: ep.msg.min_ddr,
            pickup_cost: ep.msg.pickup_cost.clone(),
            // By id: the world's canonical batch order.
            requests: ep.pool.waiting.values().map(|(_, m)| m.clone()).collect(),
            drivers: ep.pool.idle.values().cloned().collect(),
            ..Default::default()
        };
        ep.awaiting = Some(Pending { t, obs, preview });
        self.out.push(Output::Call { tick: t, pool });
    }

    /// The policy's decision; a match without a batch in hand first calls for one.
    fn decide(&mut self, t: u32, obs: Observation, batch: Option<rm::MatchBatchResponse>) {
        let ep = self.episode.as_mut().expect("in an episode");
        let do_match = ep.policy.decide(&obs);
        match (do_match, batch) {
            (true, None) => self.call(t, obs, false),
            (true, Some(b)) => self.publish(t, obs, Some(b)),
            (false, _) => self.publish(t, obs, None),
        }
    }

    /// Publishes tick t's batch (when it matches) and decision.
    fn publish(&mut self, t: u32, obs: Observation, batch: Option<rm::MatchBatchResponse>) {
        let ep = self.episode.as_mut().expect("in an episode");
        ep.summary.decisions += 1;
        let do_match = batch.is_some();
        let first = self.out.len();
        if let Some(b) = batch {
            ep.summary.matches += 1;
            if !b.assignments.is_empty() {
                ep.pool.activity.dispatched(t);
            }
            ep.pool.hold(t, &b.assignments);
            ep.last_match = t as i64;
            self.out.push(Output::Assignments(rm::Assignments {
                stamp: stamp(t),
                tick: t,
                assignments: b.assignments,
                f_pick_s: b.f_pick_s,
                f_detour_s: b.f_detour_s,
                solve_time_s: b.solve_time_s,
                ..Default::default()
            }));
        }
        self.out.push(Output::Decision(rm::MatchDecision {
            stamp: stamp(t),
            tick: t,
            r#match: do_match,
            policy: ep.policy.name(),
            since_last_match_s: obs.since_last_match_s,
            unmatched: obs.unmatched,
            idle_drivers: obs.idle_drivers,
            mean_wait_s: obs.mean_wait_s,
            max_wait_s: obs.max_wait_s,
            clock_s: obs.clock_s,
            arrivals_recent: obs.arrivals_recent,
            idle_trend: obs.idle_trend,
            since_dispatch_s: obs.since_dispatch_s,
            preview_riders: obs.preview.map_or(0, |p| p.riders),
            preview_f_pick_s: obs.preview.map_or(0.0, |p| p.f_pick_s),
            preview_f_detour_s: obs.preview.map_or(0.0, |p| p.f_detour_s),
        }));
        ep.last_sent = Some((t, self.out[first..].to_vec()));
        if t.is_multiple_of(50) {
            self.out.push(Output::Counters(t));
        }
    }
}

/// A match-maker's `Progress`.
fn progress(node: &str, kind: u8, episode: u64, tick: u32) -> rm::Progress {
    rm::Progress {
        stamp: stamp(tick),
        node: node.into(),
        role: rm::Progress::ROLE_MATCH_MAKER,
        kind,
        episode,
        tick,
    }
}

/// A world sample, taken only from the participant whose episode this is (none before it):
/// `counts` gives the topic's count of those (what the world's totals count: its own samples,
/// never anybody else's nor undecodable ones, which have no known sender) and how many of what a
/// handed-over world sends again are still to skip.
fn world_sample<'a, T>(
    journal: &mut Journal,
    episode: &'a mut Option<Episode>,
    m: Result<(T, Participant), Reject>,
    what: &'static str,
    counts: fn(&mut Episode) -> (&mut u64, &mut u64),
) -> Option<(T, &'a mut Episode)> {
    let checked = m.and_then(|(x, from)| match episode.as_ref() {
        Some(ep) => ep.owners.require_world(from, what).map(|()| x),
        // Before an episode, the world's samples are nobody's yet.
        None => Err(Reject::ForeignParticipant {
            what,
            owner: "the world",
        }),
    });
    match checked {
        Ok(x) => {
            let ep = episode.as_mut().expect("checked");
            // After a handover, what the world sends again that this node holds (in order).
            let (count, skip) = counts(ep);
            if *skip > 0 {
                *skip -= 1;
                journal.handled("replayed_duplicates");
                return None;
            }
            *count += 1;
            Some((x, ep))
        }
        Err(r) => {
            journal.reject(what, r);
            None
        }
    }
}

/// An input of the match-maker node.
pub enum Input {
    Episode(Received<rm::Episode>),
    Request(Received<rm::RideRequest>),
    Driver(Received<rm::DriverState>),
    Event(Received<rm::RideEvent>),
    Tick(Received<rm::WorldTick>),
    /// A snapshot, with this node's own participant (a snapshot for another is not ours).
    Snapshot(Received<rm::WorldSnapshot>, Option<Participant>),
}

/// The match-maker as its node runs it: the samples, then the time (JOINED again while not
/// synced) and a decision step; silence during an episode for [`Config::idle_timeout`] means the
/// world died.
impl super::Machine for MatchMaker {
    type Input = Input;
    type Output = Output;

    fn on_input(&mut self, input: Input, _: Instant) -> Result<()> {
        match input {
            Input::Episode(m) => self.on_episode(m),
            Input::Request(m) => self.on_request(m),
            Input::Driver(m) => self.on_driver(m),
            Input::Event(m) => self.on_event(m),
            Input::Tick(m) => self.on_tick(m),
            Input::Snapshot(m, me) => self.on_snapshot(m, me),
        }
    }

    fn on_time(&mut self, now: Instant) -> Result<()> {
        MatchMaker::on_time(self, now);
        self.step()
    }

    /// Not synced: when to say JOINED again.
    fn wake_at(&self) -> Option<Instant> {
        let ep = self.episode.as_ref().filter(|e| !e.synced)?;
        Some(ep.next_join.unwrap_or_else(Instant::now))
    }

    fn idle_limit(&self) -> Option<Duration> {
        self.in_episode().then_some(self.cfg.idle_timeout)
    }

    fn on_silence(&mut self, _: Duration) -> anyhow::Error {
        anyhow::anyhow!(
            "nothing arrived for {:?} (waiting for tick {})",
            self.cfg.idle_timeout,
            self.next_tick()
        )
    }

    fn take_output(&mut self) -> Vec<Output> {
        MatchMaker::take_output(self)
    }

    fn journal(&mut self) -> &mut Journal {
        MatchMaker::journal(self)
    }
}
