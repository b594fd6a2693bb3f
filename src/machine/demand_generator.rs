//! The `demand_generator` node as a state machine, without DDS: it owns the world of one
//! episode (the "world" role of the protocol: it publishes what happens, applies decided batches).
//!
//! It publishes the [`rm::Episode`], waits until its match_maker (and recorder) joined, then runs
//! tick after tick as docs/ARCHITECTURE.md ("Lockstep protocol") describes, and finally waits
//! until the consumers confirm the end. Feed it the `Progress`, `MatchDecision` and
//! `Assignments` samples with their senders, and [`DemandGenerator::on_time`] whenever
//! [`DemandGenerator::wake_at`] has come; take what it publishes with [`DemandGenerator::take_output`].
//!
//! Two clocks ([`Clock`]): in **lockstep** (the default) tick t+1 starts only once tick t is
//! decided, so a distributed episode equals the in-process one. With **wall** pacing tick t starts
//! `t / factor` wall seconds after tick 0 and the world never waits: a tick whose decision has not
//! come by its end ends without a match (`decisions_missed`), and a decision or batch that comes
//! later is counted (`late_decisions`, `late_batches`) and its batch applied at the tick then
//! running, minus the assignments no longer valid (`late_assignments_dropped`).

use super::Journal;
use crate::protocol::msgs::{ridematch_msgs as rm, rosgraph_msgs, stamp};
use crate::protocol::parts::{Assembler, Order, Pushed};
use crate::protocol::topics;
use crate::protocol::wire::{self, Participant, Received, Reject};
use crate::sim::city::RoadNetwork;
use crate::sim::demand::RequestSpec;
use crate::sim::metrics::EpisodeMetrics;
use crate::sim::scenario::Setup;
use crate::sim::world::{ApplyError, Assignment, Event, Fleet, World};
use anyhow::{bail, Context as _, Result};
use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How the world's ticks are paced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Clock {
    /// Tick t+1 starts once tick t is decided (and the recorder keeps up).
    Lockstep,
    /// Tick t starts `t / factor` wall seconds after tick 0 (factor 1 = real time).
    Wall { factor: f64 },
}

impl Clock {
    /// `lockstep`, `wall` (= `wall:1`) or `wall:<factor>` with a finite factor > 0.
    pub fn parse(s: &str) -> Result<Clock, String> {
        match s.split_once(':') {
            None if s == "lockstep" => Ok(Clock::Lockstep),
            None if s == "wall" => Ok(Clock::Wall { factor: 1.0 }),
            Some(("wall", f)) => match f.parse::<f64>() {
                Ok(factor) if factor.is_finite() && factor > 0.0 => Ok(Clock::Wall { factor }),
                _ => Err(format!(
                    "`{f}` is not a pace factor (a number > 0, e.g. wall:10 for ten times real time)"
                )),
            },
            _ => Err(format!(
                "`{s}` is not a clock: lockstep, wall or wall:<factor>"
            )),
        }
    }

    /// The factor published in `Episode.clock_factor`: 0 for lockstep.
    pub fn factor(self) -> f64 {
        match self {
            Clock::Lockstep => 0.0,
            Clock::Wall { factor } => factor,
        }
    }
}

/// How the episode is run.
#[derive(Debug, Clone)]
pub struct Config {
    pub run_id: String,
    /// The episode seed (the scenario is `setup.scenario(seed)`).
    pub seed: u64,
    /// Also wait for a recorder: to join, and (lockstep) never more than
    /// [`crate::protocol::topics::RECORDER_MAX_LAG_TICKS`] ahead of its `Progress`.
    pub with_recorder: bool,
    pub clock: Clock,
    /// How long to wait for the joins.
    pub join_timeout: Duration,
    /// Lockstep: how long to wait for one tick's decision (or the recorder) before giving up;
    /// both clocks: how long to wait for the consumers to confirm the end.
    pub decision_timeout: Duration,
}

/// Something the world publishes, in order.
#[derive(Debug, Clone, PartialEq)]
pub enum Output {
    Episode(rm::Episode),
    Request(rm::RideRequest),
    DriverState(rm::DriverState),
    Event(rm::RideEvent),
    Tick(rm::WorldTick),
    Clock(rosgraph_msgs::Clock),
    /// The state at the tick being decided, for a match-maker that took over (whole: the shell
    /// splits it into parts).
    Snapshot(rm::WorldSnapshot),
    /// A decision, with its batch's parts as they came, that the world applied from a match-maker
    /// since replaced, in a tick the recorder has not said it holds: sent again on
    /// `/ride/applied_decisions` and `/ride/applied_assignments` for the recorder. (A killed
    /// match-maker's last samples can reach the world and not the recorder, and a dead writer
    /// never sends them again: the recorder would wait for ever for a tick the world has run.)
    AppliedDecision {
        decision: rm::MatchDecision,
        batch: Vec<rm::Assignments>,
    },
    /// Time to publish the counters (monitoring), at this tick.
    Counters(u32),
}

/// What an episode produced.
#[derive(Debug, serde::Serialize)]
pub struct Outcome {
    pub run_id: String,
    pub seed: u64,
    pub metrics: EpisodeMetrics,
    pub counters: wire::Counters,
    /// Wall seconds from tick 0 to the end.
    pub wall_s: f64,
    /// The tick-by-tick assignments the world applied (for equality tests).
    pub applied: Vec<(u32, Vec<Assignment>)>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// The episode is out; waiting for the JOINEDs until `deadline`.
    Joining {
        deadline: Instant,
        others: u32,
    },
    /// Tick `t` begins once the recorder is close enough (lockstep, waiting since `since`) or
    /// its time has come (wall).
    Begin {
        since: Instant,
    },
    /// Tick `t` is published; waiting for its decision (and batch) since `since`.
    Deciding {
        since: Instant,
    },
    /// The final tick is out; waiting for the consumers to confirm until `deadline`.
    Ending {
        deadline: Instant,
    },
    Finished,
}

/// One episode of the world (see the module doc).
pub struct DemandGenerator {
    cfg: Config,
    net: Arc<RoadNetwork>,
    warmup_policy: crate::policy::baseline::Baseline,
    world: World,
    requests_by_id: HashMap<u64, RequestSpec>,
    nonce: u64,
    owners: wire::Owners,
    journal: Journal,
    phase: Phase,
    /// The tick being run.
    t: u32,
    /// When tick 0 began (wall pacing counts from it).
    tick0: Option<Instant>,
    ended: Option<Instant>,
    /// Requests, driver states and events published so far (the WorldTick totals).
    totals: (u64, u64, u64),
    driver_node: HashMap<u64, u32>,
    driver_status: HashMap<u64, u8>,
    pending_decisions: BTreeMap<u32, rm::MatchDecision>,
    pending_batches: BTreeMap<u32, rm::Assignments>,
    batch_parts: Assembler<rm::Assignments>,
    /// Ticks whose decision came (wall: to tell a late one from a duplicate).
    decided: BTreeSet<u32>,
    /// Wall: batches of ended ticks, applied at the next chance.
    late: Vec<rm::Assignments>,
    recorder_tick: Option<u32>,
    /// Lockstep with a recorder: the parts of the current tick's batch, as they came.
    tick_parts: Vec<rm::Assignments>,
    /// Lockstep with a recorder: the decisions applied (with their batch's parts) in ticks the
    /// recorder has not said it holds, sent again when their match-maker is replaced
    /// ([`Output::AppliedDecision`]). The world runs at most
    /// [`crate::protocol::topics::RECORDER_MAX_LAG_TICKS`] ahead of the recorder's last `HOLDS`,
    /// so this stays a few ticks long.
    unrecorded: BTreeMap<u32, (rm::MatchDecision, Vec<rm::Assignments>)>,
    match_maker_done: bool,
    applied: Vec<(u32, Vec<Assignment>)>,
    final_tick: Option<u32>,
    /// When the match-maker was last heard from (a new one may take over after
    /// [`REJOIN_AFTER`] of silence).
    match_maker_heard: Option<Instant>,
    /// When the recorder was last heard from (a new one may take over after [`REJOIN_AFTER`]).
    recorder_heard: Option<Instant>,
    /// A match-maker took over between ticks: send it the snapshot at the next tick.
    snapshot_due: bool,
    /// A recorder took over between ticks: send the snapshot (without the tick again) at the
    /// next tick.
    recorder_snapshot_due: bool,
    /// The last `WorldTick` published (sent again after a snapshot).
    last_tick_msg: Option<rm::WorldTick>,
    out: Vec<Output>,
    /// The episode as published (sent again, from a new participant, in a handover).
    episode_msg: Option<rm::Episode>,
    /// The secret key whose lock the last `Episode` carries (revealed by the next handover).
    key: u64,
    /// What was published and may not have reached every consumer yet (a handover sends it
    /// again), in order, each with the tick whose `WorldTick` it precedes or is.
    log: VecDeque<(u32, Output)>,
    /// Requests, driver states and events published before the log's first entry.
    log_base: (u64, u64, u64),
    /// The tick of the next `WorldTick` to be published (the log's tag).
    log_tag: u32,
    /// The last tick whose decision came: the match_maker held every sample up to its tick.
    decided_through: Option<u32>,
    /// A handover waits for its peers' RESUMED before sending the log again.
    resuming: Option<Resuming>,
    /// The log sent again after a handover: published before anything new, never logged again.
    replay: Vec<Output>,
}

/// A handover waiting for the peers to take the world's new participant.
#[derive(Debug, Clone, Copy)]
struct Resuming {
    since: Instant,
    match_maker: bool,
    recorder: bool,
}

/// At most this many published samples are kept for a handover; beyond, the oldest are dropped
/// (a consumer that lags that far then ends at a handover, naming the samples lost). Lockstep never
/// comes near: the world runs at most [`crate::protocol::topics::RECORDER_MAX_LAG_TICKS`] ahead of its consumers.
pub const MAX_REPLAY_LOG: usize = 200_000;

/// Silence of the match-maker (recorder) after which the `JOINED` of another one takes over the
/// episode (the heartbeats' lease: a live match-maker decides every tick and a live recorder
/// reports every few ticks; a dead one is silent).
pub const REJOIN_AFTER: Duration = Duration::from_millis(1500);

impl DemandGenerator {
    /// A new episode; nothing is published before [`DemandGenerator::start`].
    pub fn new(setup: &Setup, cfg: Config) -> Self {
        let scenario = setup.scenario(cfg.seed);
        let requests_by_id = scenario.requests.iter().map(|r| (r.id, *r)).collect();
        let mut world = setup.world(scenario);
        world.record_events(true);
        let nonce = wire::new_nonce();
        DemandGenerator {
            net: setup.net.clone(),
            warmup_policy: setup.spec.warmup_policy,
            world,
            requests_by_id,
            nonce,
            owners: wire::Owners::of_world(nonce),
            journal: Journal::default(),
            phase: Phase::Finished,
            t: 0,
            tick0: None,
            ended: None,
            totals: (0, 0, 0),
            driver_node: HashMap::new(),
            driver_status: HashMap::new(),
            pending_decisions: BTreeMap::new(),
            pending_batches: BTreeMap::new(),
            batch_parts: batch_assembler(cfg.clock),
            decided: BTreeSet::new(),
            late: Vec::new(),
            recorder_tick: None,
            tick_parts: Vec::new(),
            unrecorded: BTreeMap::new(),
            match_maker_done: false,
            applied: Vec::new(),
            final_tick: None,
            match_maker_heard: None,
            recorder_heard: None,
            snapshot_due: false,
            recorder_snapshot_due: false,
            last_tick_msg: None,
            out: Vec::new(),
            episode_msg: None,
            key: wire::new_handover_key(),
            log: VecDeque::new(),
            log_base: (0, 0, 0),
            log_tag: 0,
            decided_through: None,
            resuming: None,
            replay: Vec::new(),
            cfg,
        }
    }

    /// Publishes the episode (`Episode` of `setup`'s scenario) and starts waiting for the joins.
    pub fn start(&mut self, setup: &Setup, now: Instant) {
        let cfg = setup.world;
        let sc = setup.conditions(self.cfg.seed);
        let episode = rm::Episode {
            run_id: self.cfg.run_id.clone(),
            nonce: self.nonce,
            mode: cfg.params.mode.as_str().into(),
            seed: self.cfg.seed,
            weekday: sc.weekday,
            start_s: sc.start_s,
            duration_s: sc.duration_s,
            demand_scale: sc.demand_scale,
            supply_scale: sc.supply_scale,
            fleet: match cfg.fleet {
                Fleet::Exogenous => "exogenous".into(),
                Fleet::Persistent => "persistent".into(),
            },
            cancel_after_s: cfg.cancel_after_s,
            driver_patience_s: cfg.driver_patience_s,
            speed_mps: cfg.params.speed_mps,
            min_ddr: cfg.params.min_ddr,
            pickup_cost: cfg.params.pickup_cost.as_str().into(),
            scenario: setup.spec.name.clone(),
            warmup_s: sc.warmup_s,
            warmup_policy: setup.spec.warmup_policy.name(),
            drain: sc.drain,
            rates: sc.rates.as_str().into(),
            cancel_penalty_s: sc.cancel_penalty_s,
            shocks: sc
                .shocks
                .iter()
                .map(|s| rm::DemandShock {
                    zones: s.zones.clone(),
                    start_s: s.start_s,
                    length_s: s.length_s,
                    multiplier: s.multiplier,
                })
                .collect(),
            road_nodes: self.net.node_count() as u32,
            clock_factor: self.cfg.clock.factor(),
            handover_lock: wire::handover_lock(self.key),
            ..Default::default()
        };
        self.episode_msg = Some(episode.clone());
        self.out.push(Output::Episode(episode));
        self.phase = Phase::Joining {
            deadline: now + self.cfg.join_timeout,
            others: 0,
        };
    }

    /// The episode's run id.
    pub fn run_id(&self) -> &str {
        &self.cfg.run_id
    }

    /// This episode's nonce (in its `Episode` and every `Progress` about it).
    pub fn nonce(&self) -> u64 {
        self.nonce
    }

    /// Whether the episode is over (the consumers confirmed the end, or the wait for them ran
    /// out).
    pub fn is_finished(&self) -> bool {
        self.phase == Phase::Finished && self.final_tick.is_some()
    }

    /// The tick being run.
    pub fn tick(&self) -> u32 {
        self.t
    }

    /// What to publish, in order.
    pub fn take_output(&mut self) -> Vec<Output> {
        let out = std::mem::take(&mut self.out);
        for o in &out {
            let tag = self.log_tag;
            match o {
                Output::Episode(_) | Output::Counters(_) | Output::AppliedDecision { .. } => {
                    continue
                }
                Output::Tick(t) => {
                    self.log.push_back((t.tick, o.clone()));
                    self.log_tag = self.log_tag.max(t.tick + 1);
                }
                _ => self.log.push_back((tag, o.clone())),
            }
        }
        if self.resuming.is_none() {
            self.trim_log();
        }
        let mut replay = std::mem::take(&mut self.replay);
        replay.extend(out);
        replay
    }

    /// Drops from the log what every consumer holds (it is never needed again). Not while a
    /// handover waits: its `Episode` said where the log starts.
    fn trim_log(&mut self) {
        let held = match (self.decided_through, self.cfg.with_recorder) {
            (d, false) => d,
            (d, true) => d.min(self.recorder_tick),
        };
        while let Some((tag, _)) = self.log.front() {
            let needed = held.is_none_or(|h| *tag > h) && self.log.len() <= MAX_REPLAY_LOG;
            if needed {
                break;
            }
            if let Some((_, o)) = self.log.pop_front() {
                match o {
                    Output::Request(_) => self.log_base.0 += 1,
                    Output::DriverState(_) => self.log_base.1 += 1,
                    Output::Event(_) => self.log_base.2 += 1,
                    _ => {}
                }
            }
        }
    }

    /// The world now publishes from a new DDS participant (its old one died): publishes the
    /// `Episode` again with the key of the last one's lock, so its peers take the new one as the
    /// world, and once they all said RESUMED sends again what they may have missed (they skip
    /// what they hold). Until then the episode holds.
    pub fn handover(&mut self, now: Instant) {
        let Some(mut e) = self.episode_msg.clone() else {
            return;
        };
        self.trim_log();
        let key = std::mem::replace(&mut self.key, wire::new_handover_key());
        e.handover += 1;
        e.handover_key = key;
        e.handover_lock = wire::handover_lock(self.key);
        e.handover_tick = self.t;
        (
            e.replay_requests_from,
            e.replay_driver_states_from,
            e.replay_events_from,
        ) = self.log_base;
        self.journal.info(format!(
            "handover {} of episode {} at tick {}: {} sample(s) to send again once the peers resumed",
            e.handover,
            self.cfg.run_id,
            self.t,
            self.log.len()
        ));
        self.journal.handled("handovers");
        // The log's Episode is the last one published: a late joiner gets this one.
        self.episode_msg = Some(e.clone());
        self.out.push(Output::Episode(e));
        let recorder_done = self.final_tick.is_some() && self.recorder_tick >= self.final_tick;
        let resuming = Resuming {
            since: now,
            match_maker: self.owners.has_match_maker() && !self.match_maker_done,
            recorder: self.cfg.with_recorder && self.owners.has_recorder() && !recorder_done,
        };
        match self.phase {
            // Nothing but the episode went out yet: peers join the new participant as they would
            // have the old one.
            Phase::Joining { .. } | Phase::Finished => {}
            _ => {
                self.resuming = Some(resuming);
                self.resume(now);
            }
        }
    }

    /// Ends a handover once no peer is awaited: the log goes out again and the phase's wait
    /// starts anew.
    fn resume(&mut self, now: Instant) {
        let Some(r) = self.resuming else {
            return;
        };
        if r.match_maker || r.recorder {
            return;
        }
        self.resuming = None;
        self.journal.info(format!(
            "the peers took handover {}: sending {} sample(s) again",
            self.handovers(),
            self.log.len()
        ));
        self.replay.extend(self.log.iter().map(|(_, o)| o.clone()));
        self.phase = match self.phase {
            Phase::Begin { .. } => Phase::Begin { since: now },
            Phase::Deciding { .. } => Phase::Deciding { since: now },
            Phase::Ending { .. } => Phase::Ending {
                deadline: now + self.cfg.decision_timeout,
            },
            p => p,
        };
        if self.match_maker_heard.is_some() {
            self.match_maker_heard = Some(now);
        }
        if self.recorder_heard.is_some() {
            self.recorder_heard = Some(now);
        }
    }

    /// Handovers so far (the number in the last `Episode` published).
    fn handovers(&self) -> u32 {
        self.episode_msg.as_ref().map_or(0, |e| e.handover)
    }

    /// Whether a handover waits for its peers.
    pub fn is_resuming(&self) -> bool {
        self.resuming.is_some()
    }

    pub fn journal(&mut self) -> &mut Journal {
        &mut self.journal
    }

    /// When [`DemandGenerator::on_time`] must be called next at the latest (a timeout, or with wall
    /// pacing the next tick's time); `None` once finished.
    pub fn wake_at(&self) -> Option<Instant> {
        if let Some(r) = self.resuming {
            return Some(r.since + self.cfg.decision_timeout);
        }
        match self.phase {
            Phase::Joining { deadline, .. } | Phase::Ending { deadline } => Some(deadline),
            Phase::Begin { since } => Some(match self.cfg.clock {
                Clock::Lockstep => since + self.cfg.decision_timeout,
                Clock::Wall { .. } => self.tick_time(self.t),
            }),
            Phase::Deciding { since } => Some(match self.cfg.clock {
                Clock::Lockstep => since + self.cfg.decision_timeout,
                Clock::Wall { .. } => self.tick_time(self.t + 1),
            }),
            Phase::Finished => None,
        }
    }

    /// Wall pacing: when tick `t` begins.
    fn tick_time(&self, t: u32) -> Instant {
        let factor = self.cfg.clock.factor().max(f64::MIN_POSITIVE);
        self.tick0.expect("ticking") + Duration::from_secs_f64(t as f64 / factor)
    }

    /// Time passes: timeouts and wall pacing. An error ends the episode (nobody joined, no
    /// decision or recorder progress within the timeout in lockstep).
    pub fn on_time(&mut self, now: Instant) -> Result<()> {
        if let Some(r) = self.resuming {
            if now >= r.since + self.cfg.decision_timeout {
                bail!(
                    "{} did not take the world's new participant (handover {}) within {:?}",
                    match (r.match_maker, r.recorder) {
                        (true, true) => "neither the match_maker nor the recorder",
                        (true, false) => "the match_maker",
                        _ => "the recorder",
                    },
                    self.handovers(),
                    self.cfg.decision_timeout
                );
            }
            return Ok(());
        }
        match self.phase {
            Phase::Joining { deadline, others } if now >= deadline => bail!(
                "no match_maker{} joined episode {} within {:?}{}",
                if self.cfg.with_recorder {
                    " and recorder"
                } else {
                    ""
                },
                self.cfg.run_id,
                self.cfg.join_timeout,
                if others > 0 {
                    format!(" ({others} node(s) joined another episode: a second world is running on this domain and namespace)")
                } else {
                    " (is a match_maker running, and not already serving another world on this domain and namespace?)".into()
                }
            ),
            Phase::Ending { deadline } if now >= deadline => {
                self.journal.warn(format!(
                    "consumers did not confirm the end (match_maker: {}, recorder at {:?})",
                    self.match_maker_done, self.recorder_tick
                ));
                self.finish(now);
            }
            Phase::Begin { since }
                if self.cfg.clock == Clock::Lockstep
                    && now >= since + self.cfg.decision_timeout =>
            {
                bail!(
                    "the recorder stopped at tick {:?} (world at {})",
                    self.recorder_tick,
                    self.t
                )
            }
            Phase::Deciding { since }
                if self.cfg.clock == Clock::Lockstep
                    && now >= since + self.cfg.decision_timeout =>
            {
                bail!(
                    "no decision for tick {} within {:?}: is match_maker running?",
                    self.t,
                    self.cfg.decision_timeout
                )
            }
            Phase::Deciding { .. } if now >= self.wake_at().expect("deciding") => {
                // Wall: the tick is over without its decision. Its batch, if here already,
                // becomes a late one.
                self.journal.handled("decisions_missed");
                let t = self.t;
                if let Some(b) = self.pending_batches.remove(&t) {
                    self.late.push(b);
                }
                self.pending_decisions.remove(&t);
                self.end_tick(now);
            }
            _ => {}
        }
        self.advance(now)
    }

    /// A `Progress` sample: JOINED makes its sender the role's owner (see [`crate::protocol::wire::Owners`]);
    /// HOLDS of the recorder advances its tick, DONE of the match_maker ends its part.
    pub fn on_progress(
        &mut self,
        p: Result<(rm::Progress, Participant), Reject>,
        now: Instant,
    ) -> Result<()> {
        if let (Ok((p, _)), Phase::Joining { others, deadline }) = (&p, self.phase) {
            if p.kind == rm::Progress::JOINED && p.episode != self.nonce {
                self.phase = Phase::Joining {
                    deadline,
                    others: others + 1,
                };
            }
        }
        if let Ok((p, from)) = &p {
            if self.may_take_over(p, *from, now) {
                match p.role {
                    rm::Progress::ROLE_RECORDER => self.take_over_recorder(*from, now),
                    _ => self.take_over(*from, now),
                }
                return self.advance(now);
            }
        }
        match p.and_then(|(p, from)| {
            self.owners.progress(from, &p)?;
            if self.owners.match_maker(from) == wire::Ownership::Owner {
                self.match_maker_heard = Some(now);
            }
            if self.owners.recorder(from) == wire::Ownership::Owner {
                self.recorder_heard = Some(now);
            }
            Ok(p)
        }) {
            Ok(p) => match (p.role, p.kind) {
                (rm::Progress::ROLE_RECORDER, rm::Progress::HOLDS) => {
                    self.recorder_tick = Some(self.recorder_tick.map_or(p.tick, |r| r.max(p.tick)));
                    self.forget_recorded();
                }
                (rm::Progress::ROLE_MATCH_MAKER, rm::Progress::DONE) => {
                    self.match_maker_done = true
                }
                (role, rm::Progress::RESUMED) if p.tick == self.handovers() => {
                    if let Some(r) = &mut self.resuming {
                        match role {
                            rm::Progress::ROLE_RECORDER => r.recorder = false,
                            _ => r.match_maker = false,
                        }
                    }
                    self.resume(now);
                }
                _ => {}
            },
            Err(r) => self.journal.reject("progress", r),
        }
        self.advance(now)
    }

    /// Whether `p` is the `JOINED` of a new match-maker (recorder) that may take over this
    /// episode: it is running, and the old one has been silent for [`REJOIN_AFTER`].
    fn may_take_over(&self, p: &rm::Progress, from: Participant, now: Instant) -> bool {
        let silent = |heard: Option<Instant>| {
            heard.is_some_and(|h| now.saturating_duration_since(h) >= REJOIN_AFTER)
        };
        p.kind == rm::Progress::JOINED
            && p.episode == self.nonce
            && matches!(self.phase, Phase::Begin { .. } | Phase::Deciding { .. })
            && match p.role {
                rm::Progress::ROLE_MATCH_MAKER => {
                    self.owners.match_maker(from) == wire::Ownership::Foreign
                        && silent(self.match_maker_heard)
                }
                rm::Progress::ROLE_RECORDER => {
                    self.cfg.with_recorder
                        && self.owners.recorder(from) == wire::Ownership::Foreign
                        && silent(self.recorder_heard)
                }
                _ => false,
            }
    }

    /// A new recorder takes over: it gets the snapshot of the tick being decided (its totals
    /// are where its recording resumes) and is taken to hold every tick published so far, so
    /// the world runs on at once; what it missed is a gap in its bag.
    fn take_over_recorder(&mut self, from: Participant, now: Instant) {
        // A handover waits for the old recorder no more: the new one resumes from the snapshot.
        if let Some(r) = &mut self.resuming {
            r.recorder = false;
        }
        self.resume(now);
        self.owners.take_over_recorder(from);
        self.recorder_heard = Some(now);
        // The new recorder resumes from the snapshot: the old one's missing decisions are its gap.
        self.unrecorded.clear();
        self.journal.handled("recorder_rejoined");
        self.journal.info(format!(
            "a new recorder (participant {from}) took over episode {} at tick {}",
            self.cfg.run_id, self.t
        ));
        match self.phase {
            Phase::Deciding { .. } => {
                self.recorder_tick = Some(self.t);
                let owner = self.owners.match_maker_participant().unwrap_or_default();
                self.out.push(Output::Snapshot(self.snapshot(owner)));
            }
            _ => {
                self.recorder_tick = self.t.checked_sub(1).or(self.recorder_tick);
                self.recorder_snapshot_due = true;
            }
        }
    }

    /// A new match-maker takes over: what the old one left half-sent is dropped, and the new one
    /// gets the state of the tick being decided.
    fn take_over(&mut self, from: Participant, now: Instant) {
        // A handover waits for the old match-maker no more; what it sends again goes out before
        // the snapshot (the new match-maker drops what the snapshot covers).
        if let Some(r) = &mut self.resuming {
            r.match_maker = false;
        }
        self.resume(now);
        self.owners.take_over_match_maker(from);
        self.match_maker_heard = Some(now);
        self.pending_decisions.clear();
        self.pending_batches.clear();
        self.late.clear();
        self.batch_parts = batch_assembler(self.cfg.clock);
        self.tick_parts.clear();
        // What the old one decided may not have reached the recorder: the recorder takes these
        // copies for the ticks it lacks and skips the rest.
        for (decision, batch) in std::mem::take(&mut self.unrecorded).into_values() {
            self.journal.handled("applied_decisions_sent_again");
            self.out.push(Output::AppliedDecision { decision, batch });
        }
        self.journal.handled("match_maker_rejoined");
        self.journal.info(format!(
            "a new match_maker (participant {from}) took over episode {} at tick {}",
            self.cfg.run_id, self.t
        ));
        match self.phase {
            Phase::Deciding { .. } => {
                self.out.push(Output::Snapshot(self.snapshot(from)));
                if let Some(t) = self.last_tick_msg.clone() {
                    self.out.push(Output::Tick(t));
                }
                // The wait for this tick's decision starts anew.
                self.phase = Phase::Deciding { since: now };
            }
            _ => self.snapshot_due = true,
        }
    }

    /// The state after `begin_tick` of the tick being decided.
    fn snapshot(&self, match_maker: Participant) -> rm::WorldSnapshot {
        let (requests, drivers) = self.world.pool_snapshot();
        let (request_ticks, decided) = self.world.recent_activity().history();
        let t = self.t;
        rm::WorldSnapshot {
            stamp: stamp(t),
            episode: self.nonce,
            match_maker: match_maker.0,
            recorder: self.owners.recorder_participant().unwrap_or_default().0,
            tick: t,
            requests_total: self.totals.0,
            driver_states_total: self.totals.1,
            events_total: self.totals.2,
            // Where the participant's writers stand is the shell's to say.
            requests_seq: 0,
            driver_states_seq: 0,
            events_seq: 0,
            last_match_tick: self.world.last_match_tick(),
            last_dispatch_tick: self.world.last_dispatch_tick(),
            waiting: requests
                .iter()
                .map(|r| wire::request_msg(&self.net, r))
                .collect(),
            idle: drivers
                .iter()
                .map(|&(id, node)| wire::driver_msg(&self.net, t, id, rm::DriverState::IDLE, node))
                .collect(),
            recent_request_ticks: request_ticks,
            recent_decided_ticks: decided.iter().map(|d| d.0).collect(),
            recent_idle_drivers: decided.iter().map(|d| d.1).collect(),
            part: 0,
            parts: 1,
        }
    }

    /// A `MatchDecision` sample.
    pub fn on_decision(
        &mut self,
        d: Result<(rm::MatchDecision, Participant), Reject>,
        now: Instant,
    ) -> Result<()> {
        let d = d.and_then(|(d, from)| {
            self.owners
                .require_match_maker(from, "decision")
                .map(|()| d)
        });
        if d.is_ok() {
            self.match_maker_heard = Some(now);
        }
        match d {
            Ok(d) if self.is_late(d.tick) => {
                if self.decided.insert(d.tick) {
                    self.journal.handled("late_decisions");
                } else {
                    self.journal.reject("decision", duplicate(d.tick));
                }
            }
            Ok(d) => buffer_for_tick(
                &mut self.pending_decisions,
                d.tick,
                self.t,
                d,
                "decision",
                &mut self.journal,
            ),
            Err(r) => self.journal.reject("decision", r),
        }
        self.advance(now)
    }

    /// An `Assignments` sample (a whole batch or one of its parts).
    pub fn on_assignments(
        &mut self,
        a: Result<(rm::Assignments, Participant), Reject>,
        now: Instant,
    ) -> Result<()> {
        let t = self.t;
        let a = a.and_then(|(a, from)| {
            self.owners
                .require_match_maker(from, "assignments")
                .map(|()| a)
        });
        if a.is_ok() {
            self.match_maker_heard = Some(now);
        }
        match a {
            // Parts of this tick's batch (and with wall pacing of ended ticks') are joined
            // first; other ticks are refused.
            Ok(a) if a.tick == t || self.is_late(a.tick) => {
                let part = self.keeps_unrecorded().then(|| a.clone());
                match self.batch_parts.push(a) {
                    Ok(Pushed::Complete(a)) if self.is_late(a.tick) => {
                        self.journal.handled("late_batches");
                        self.late.push(a);
                    }
                    Ok(Pushed::Complete(a)) => {
                        self.tick_parts.extend(part);
                        buffer_for_tick(
                            &mut self.pending_batches,
                            a.tick,
                            t,
                            a,
                            "assignments",
                            &mut self.journal,
                        )
                    }
                    Ok(Pushed::Stored { .. }) => {
                        self.tick_parts.extend(part);
                        self.journal.handled("assignment_parts")
                    }
                    Ok(Pushed::Repeat { part }) => self.journal.reject(
                        "assignments",
                        Reject::BadParts(format!("part {part} of tick {t} arrived twice")),
                    ),
                    Err(r) => self.journal.reject("assignments", r),
                }
            }
            Ok(a) => buffer_for_tick(
                &mut self.pending_batches,
                a.tick,
                t,
                a,
                "assignments",
                &mut self.journal,
            ),
            Err(r) => self.journal.reject("assignments", r),
        }
        self.advance(now)
    }

    /// Whether the world keeps the decisions the recorder may lack ([`Output::AppliedDecision`]):
    /// in lockstep with a recorder (a paced recorder does not wait for decisions).
    fn keeps_unrecorded(&self) -> bool {
        self.cfg.with_recorder && self.cfg.clock == Clock::Lockstep
    }

    /// Forgets the kept decisions of the ticks the recorder holds.
    fn forget_recorded(&mut self) {
        if let Some(r) = self.recorder_tick {
            self.unrecorded = self.unrecorded.split_off(&(r + 1));
        }
    }

    /// Wall pacing: a message for a tick that ended already (lockstep has none: such a message
    /// is refused as time going backwards).
    fn is_late(&self, tick: u32) -> bool {
        matches!(self.cfg.clock, Clock::Wall { .. }) && tick < self.t
    }

    /// Runs the world as far as it can go now.
    fn advance(&mut self, now: Instant) -> Result<()> {
        if self.resuming.is_some() {
            return Ok(());
        }
        loop {
            match self.phase {
                Phase::Joining { .. } => {
                    let joined = self.owners.has_match_maker()
                        && (!self.cfg.with_recorder || self.owners.has_recorder());
                    if !joined {
                        return Ok(());
                    }
                    self.journal.info(format!(
                        "episode {} ({:#018x}) joined by its match_maker{}",
                        self.cfg.run_id,
                        self.nonce,
                        if self.cfg.with_recorder {
                            " and recorder"
                        } else {
                            ""
                        }
                    ));
                    self.tick0 = Some(now);
                    self.match_maker_heard = Some(now);
                    self.recorder_heard = Some(now);
                    self.phase = Phase::Begin { since: now };
                }
                Phase::Begin { .. } => {
                    let t = self.t;
                    let ready = match self.cfg.clock {
                        // Never run too far ahead of the recorder.
                        Clock::Lockstep => {
                            !self.cfg.with_recorder
                                || t <= topics::RECORDER_MAX_LAG_TICKS
                                || self
                                    .recorder_tick
                                    .is_some_and(|r| r + topics::RECORDER_MAX_LAG_TICKS >= t)
                        }
                        Clock::Wall { .. } => now >= self.tick_time(t),
                    };
                    if !ready {
                        return Ok(());
                    }
                    self.begin_tick(now)?;
                }
                Phase::Deciding { .. } => {
                    self.apply_late()?;
                    let t = self.t;
                    let Some(d) = self.pending_decisions.get(&t) else {
                        return Ok(());
                    };
                    if d.r#match && !self.pending_batches.contains_key(&t) {
                        return Ok(());
                    }
                    let d = self.pending_decisions.remove(&t).expect("checked");
                    // Only wall pacing needs to tell a late decision from a duplicate.
                    if self.cfg.clock != Clock::Lockstep {
                        self.decided.insert(t);
                    }
                    self.journal.handled("decisions");
                    self.decided_through = Some(t);
                    if d.r#match {
                        let batch = self.pending_batches.remove(&t).expect("checked");
                        self.apply(t, &batch)?;
                    }
                    let parts = std::mem::take(&mut self.tick_parts);
                    if self.keeps_unrecorded() {
                        self.unrecorded.insert(t, (d, parts));
                    }
                    self.end_tick(now);
                }
                Phase::Ending { .. } => {
                    let recorder_done = !self.cfg.with_recorder
                        || self
                            .recorder_tick
                            .is_some_and(|r| Some(r) >= self.final_tick);
                    if !(self.match_maker_done && recorder_done) {
                        return Ok(());
                    }
                    self.finish(now);
                }
                Phase::Finished => return Ok(()),
            }
        }
    }

    /// Begins tick t and publishes it; in the warm-up the world also decides and ends it.
    fn begin_tick(&mut self, now: Instant) -> Result<()> {
        let t = self.t;
        let done = self.world.is_done();
        let (last_match_tick, last_dispatch_tick) = (
            self.world.last_match_tick(),
            self.world.last_dispatch_tick(),
        );
        let obs = (!done).then(|| self.world.begin_tick());
        self.publish_events()?;
        let tick = rm::WorldTick {
            stamp: stamp(t),
            tick: t,
            requests_total: self.totals.0,
            driver_states_total: self.totals.1,
            events_total: self.totals.2,
            done,
            last_match_tick,
            last_dispatch_tick,
        };
        self.out.push(Output::Tick(tick.clone()));
        self.out
            .push(Output::Clock(rosgraph_msgs::Clock { clock: stamp(t) }));
        let match_maker_due = std::mem::take(&mut self.snapshot_due) && !done;
        let recorder_due = std::mem::take(&mut self.recorder_snapshot_due) && !done;
        if match_maker_due || recorder_due {
            // A match-maker (recorder) took over since the last tick: the state at this tick.
            let owner = self.owners.match_maker_participant().unwrap_or_default();
            self.out.push(Output::Snapshot(self.snapshot(owner)));
            if recorder_due {
                // The recorder resumes after this tick.
                self.recorder_tick = Some(t);
            }
            if match_maker_due {
                // Then this tick again (DDS does not order the two topics; a match-maker
                // ignores a tick it already holds, a rejoining recorder one up to the snapshot's).
                self.out.push(Output::Tick(tick.clone()));
            }
        }
        self.last_tick_msg = Some(tick);
        if done {
            self.final_tick = Some(t);
            self.ended = Some(now);
            self.out.push(Output::Counters(t));
            self.phase = Phase::Ending {
                deadline: now + self.cfg.decision_timeout,
            };
            return Ok(());
        }
        // Warm-up: the world decides itself (no decision is expected from the match-maker).
        if self.world.in_warmup() {
            if self.warmup_policy.decide(&obs.expect("not done")) {
                self.world.act(true)?;
            }
            self.end_tick(now);
            return Ok(());
        }
        self.phase = Phase::Deciding { since: now };
        Ok(())
    }

    fn end_tick(&mut self, now: Instant) {
        let t = self.t;
        self.world.end_tick();
        let counters = &self.journal.counters;
        if t.is_multiple_of(50) || counters.rejected_total() > 0 && t.is_multiple_of(10) {
            self.out.push(Output::Counters(t));
        }
        self.t += 1;
        self.phase = Phase::Begin { since: now };
    }

    fn finish(&mut self, now: Instant) {
        self.phase = Phase::Finished;
        self.ended.get_or_insert(now);
    }

    /// Wall pacing: applies the batches of ended ticks that are complete (during a tick only:
    /// between `begin_tick` and `end_tick`).
    fn apply_late(&mut self) -> Result<()> {
        for batch in std::mem::take(&mut self.late) {
            let t = self.t;
            for _ in 0..self.apply(t, &batch)? {
                self.journal.handled("late_assignments_dropped");
            }
        }
        Ok(())
    }

    /// Applies what is valid of a batch at the current tick: each assignment the world refuses
    /// is dropped with its reason. Returns how many were dropped.
    fn apply(&mut self, t: u32, batch: &rm::Assignments) -> Result<usize> {
        let mut dropped = 0;
        let mode = self.world.config().params.mode;
        let mut list = Vec::with_capacity(batch.assignments.len());
        for a in &batch.assignments {
            match wire::parse_assignment(mode, a) {
                Ok(a) => list.push(a),
                Err(r) => {
                    dropped += 1;
                    self.journal.reject("assignment", r)
                }
            }
        }
        while let Err(e) = self.world.apply_assignments(&list) {
            let (bad, r) = match &e {
                ApplyError::DriverNotIdle(d) => (
                    list.iter().position(|a| a.driver == *d),
                    Reject::DriverNotIdle(*d),
                ),
                ApplyError::RequestNotWaiting(q) => (
                    list.iter().position(|a| a.requests.contains(q)),
                    Reject::UnknownId {
                        what: "waiting request",
                        id: *q,
                    },
                ),
                ApplyError::Duplicate(q) => (
                    list.iter().rposition(|a| a.requests.contains(q)),
                    Reject::DuplicateId {
                        what: "request",
                        id: *q,
                    },
                ),
                ApplyError::BadSize(d, _) => (
                    list.iter().position(|a| a.driver == *d),
                    Reject::BadField(e.to_string()),
                ),
                ApplyError::Matching(_) => (None, Reject::BadField(e.to_string())),
            };
            self.journal.reject("assignment", r);
            dropped += 1;
            match bad {
                Some(i) => {
                    list.remove(i);
                }
                None => bail!("cannot apply assignments: {e}"),
            }
        }
        self.journal.handled("assignments");
        self.applied.push((t, list));
        Ok(dropped)
    }

    /// Publishes everything the world did since the last call: requests, driver-state changes
    /// (real status changes only) and lifecycle events.
    fn publish_events(&mut self) -> Result<()> {
        let exogenous = self.world.config().fleet == Fleet::Exogenous;
        for e in self.world.drain_events() {
            let mut state = |t: u32, id: u64, status: u8, node: u32| {
                if self.driver_status.insert(id, status) != Some(status) {
                    self.out.push(Output::DriverState(wire::driver_msg(
                        &self.net, t, id, status, node,
                    )));
                    self.totals.1 += 1;
                }
            };
            match e {
                Event::Requested { request, .. } => {
                    let spec = self
                        .requests_by_id
                        .get(&request)
                        .context("world event for an unknown request")?;
                    self.out
                        .push(Output::Request(wire::request_msg(&self.net, spec)));
                    self.totals.0 += 1;
                }
                Event::DriverIdle { t, driver, node } => {
                    self.driver_node.insert(driver, node);
                    state(t, driver, rm::DriverState::IDLE, node);
                }
                Event::DriverLeft { t, driver } => {
                    let node = self.driver_node[&driver];
                    state(t, driver, rm::DriverState::OFFLINE, node)
                }
                Event::VehicleFree { t, driver, node } => {
                    self.driver_node.insert(driver, node);
                    if exogenous {
                        state(t, driver, rm::DriverState::OFFLINE, node);
                    }
                }
                Event::Matched { t, driver, .. } => {
                    let node = self.driver_node[&driver];
                    state(t, driver, rm::DriverState::EN_ROUTE, node)
                }
                Event::PickedUp { t, request, driver } => {
                    let origin = self.requests_by_id[&request].origin;
                    self.driver_node.insert(driver, origin);
                    state(t, driver, rm::DriverState::ON_TRIP, origin);
                }
                Event::DroppedOff { .. } | Event::Cancelled { .. } => {}
            }
            if let Some(m) = wire::event_msg(&e) {
                self.out.push(Output::Event(m));
                self.totals.2 += 1;
            }
        }
        Ok(())
    }

    /// The episode's result (once finished).
    pub fn outcome(self) -> Outcome {
        let wall_s = match (self.tick0, self.ended) {
            (Some(a), Some(b)) => (b - a).as_secs_f64(),
            _ => 0.0,
        };
        Outcome {
            run_id: self.cfg.run_id,
            seed: self.cfg.seed,
            metrics: self.world.metrics(),
            counters: self.journal.counters,
            wall_s,
            applied: self.applied,
        }
    }
}

/// Joins the parts of batches: wall pacing keeps a few late batches apart, lockstep takes only
/// the current tick's.
fn batch_assembler(clock: Clock) -> Assembler<rm::Assignments> {
    let open = if clock == Clock::Lockstep { 1 } else { 4 };
    Assembler::new(open, crate::sim::batch::MAX_BATCH_SIDE, Order::Any)
}

fn duplicate(tick: u32) -> Reject {
    Reject::DuplicateId {
        what: "message for tick",
        id: tick as u64,
    }
}

/// Keeps a message for the tick being decided until both of the tick's messages are here;
/// refuses older ones (time going backwards), later ones (the match_maker decides tick t only
/// after the world published it, so a later tick is forged or broken: never stored) and a second
/// one for the same tick.
fn buffer_for_tick<T>(
    pending: &mut BTreeMap<u32, T>,
    tick: u32,
    now: u32,
    msg: T,
    what: &str,
    journal: &mut Journal,
) {
    let refused = if tick < now {
        Some(Reject::TimeBackwards { got: tick, now })
    } else if tick > now {
        Some(Reject::FutureTick { got: tick, now })
    } else if let std::collections::btree_map::Entry::Vacant(e) = pending.entry(tick) {
        e.insert(msg);
        None
    } else {
        Some(duplicate(tick))
    };
    if let Some(r) = refused {
        journal.reject(what, r);
    }
}

/// An input of the world node.
pub enum Input {
    Decision(Received<rm::MatchDecision>),
    Assignments(Received<rm::Assignments>),
    /// The match-maker's or the recorder's progress (each says its role).
    Progress(Received<rm::Progress>),
}

/// One episode of the world as its node runs it: the match-maker's and the recorder's samples,
/// then the time (deadlines, pacing), until the episode is finished.
impl super::Machine for DemandGenerator {
    type Input = Input;
    type Output = Output;

    fn on_input(&mut self, input: Input, now: Instant) -> Result<()> {
        match input {
            Input::Decision(m) => self.on_decision(m, now),
            Input::Assignments(m) => self.on_assignments(m, now),
            Input::Progress(m) => self.on_progress(m, now),
        }
    }

    fn on_time(&mut self, now: Instant) -> Result<()> {
        DemandGenerator::on_time(self, now)
    }

    fn wake_at(&self) -> Option<Instant> {
        DemandGenerator::wake_at(self)
    }

    fn take_output(&mut self) -> Vec<Output> {
        DemandGenerator::take_output(self)
    }

    fn journal(&mut self) -> &mut Journal {
        DemandGenerator::journal(self)
    }

    fn is_finished(&self) -> bool {
        DemandGenerator::is_finished(self)
    }
}
