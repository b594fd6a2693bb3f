//! The recorder as a state machine (the `recorder` node without DDS or files), episode after
//! episode.
//!
//! An `Episode` asks the shell to open its bag ([`Output::Open`]); the shell answers with
//! [`Recorder::on_bag`], saying whether the directory already held part of this episode (a
//! recorder restarted mid-episode continues it). The machine then writes every sample of the
//! recorded topics that comes from the topic's owner (the episode's world, or the match-maker that
//! joined it) as [`Output::Write`], holds samples whose owner is not known yet (DDS does not order
//! across writers), refuses the rest, and confirms tick after tick once the tick's world data are
//! all there and (in lockstep) it is decided. Every [`crate::protocol::topics::RECORDER_MAX_LAG_TICKS`] confirmed
//! ticks it promises what is on disk ([`Output::Flush`], then a `HOLDS` progress): the world never
//! runs further ahead. The final tick ends the episode ([`Output::Complete`]).
//!
//! A recorder that continues a bag holds every sample until the world takes it (its
//! `WorldSnapshot` names this recorder), saying `JOINED` again every second meanwhile; the ticks
//! between the earlier files' last one and the snapshot's are a gap ([`Output::Gap`]), and the
//! samples the snapshot covers are dropped (`gap_samples_dropped`): those stamped in the gap,
//! except the batch of the snapshot's tick, which reaches the world after the snapshot.

use super::Journal;
use crate::protocol::mapview::MapView;
use crate::protocol::msgs::{
    cdr_encode, foxglove_msgs, ridematch_msgs as rm, rosgraph_msgs, stamp,
};
use crate::protocol::topics;
use crate::protocol::wire::{self, Counters, Ownership, Participant, Reject};
use anyhow::{bail, Result};
use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::time::{Duration, Instant};

/// Samples whose writer's role nobody holds yet (DDS does not order across writers: a decision
/// may overtake its match_maker's JOINED), kept until it is known. At most this many; more are
/// refused.
pub const MAX_PENDING: usize = 10_000;

/// JOINED messages kept while the recorder waits for the episode they name.
const MAX_EARLY_JOINS: usize = 64;

/// How long a recorder that continues a bag waits for the world to take it (its snapshot).
pub const REJOIN_WAIT: Duration = Duration::from_secs(10);

/// How often a recorder waiting to be taken says JOINED again (the world takes a new recorder
/// only once the old one has been silent for a while).
pub const REJOIN_EVERY: Duration = Duration::from_secs(1);

/// A sample of a recorded topic, decoded.
#[derive(Debug, Clone)]
pub enum Sample {
    Requests(rm::RideRequest),
    Drivers(rm::DriverState),
    Events(rm::RideEvent),
    Tick(rm::WorldTick),
    Clock(rosgraph_msgs::Clock),
    Decisions(rm::MatchDecision),
    Assignments(rm::Assignments),
    /// The world's copy of a decision it applied from a match-maker since replaced
    /// (`/ride/applied_decisions`): written as the decision when the recorder lacks it.
    AppliedDecision(rm::MatchDecision),
    /// The world's copy of a part of such a decision's batch (`/ride/applied_assignments`).
    AppliedAssignments(rm::Assignments),
}

impl Sample {
    /// The tick the sample belongs to (its stamp's whole seconds), if it has a stamp.
    fn tick(&self) -> Option<u32> {
        self.sim_stamp().map(|t| t.sec.max(0) as u32)
    }

    fn sim_stamp(&self) -> Option<&crate::protocol::msgs::builtin_interfaces::Time> {
        use crate::protocol::msgs::RosMessage;
        match self {
            Sample::Requests(m) => m.sim_stamp(),
            Sample::Drivers(m) => m.sim_stamp(),
            Sample::Events(m) => m.sim_stamp(),
            Sample::Tick(m) => m.sim_stamp(),
            Sample::Clock(m) => m.sim_stamp(),
            Sample::Decisions(m) | Sample::AppliedDecision(m) => m.sim_stamp(),
            Sample::Assignments(m) | Sample::AppliedAssignments(m) => m.sim_stamp(),
        }
    }

    /// Whether the world published it after its snapshot of tick `s` (so the snapshot's totals
    /// do not count it): stamped later, or part of the batch of tick `s` itself, which the world
    /// applies after the snapshot (its MATCHED events and EN_ROUTE driver states are stamped `s`
    /// and come with tick `s + 1`; every other sample stamped `s` came with tick `s`).
    fn after_snapshot(&self, s: u32) -> bool {
        match self.tick() {
            None => true,
            Some(t) if t != s => t > s,
            Some(_) => match self {
                Sample::Drivers(d) => d.status == rm::DriverState::EN_ROUTE,
                Sample::Events(e) => e.kind == rm::RideEvent::MATCHED,
                _ => false,
            },
        }
    }

    /// Whether it is the world's copy of a match-maker's sample.
    fn is_worlds_copy(&self) -> bool {
        matches!(
            self,
            Sample::AppliedDecision(_) | Sample::AppliedAssignments(_)
        )
    }

    /// Whether the match_maker (not the world) is the topic's writer.
    fn is_match_makers(&self) -> bool {
        matches!(self, Sample::Decisions(_) | Sample::Assignments(_))
    }

    /// The topic whose bag channel it goes to (the world's copies go where the match-maker's
    /// samples go).
    fn topic(&self) -> &'static topics::Topic {
        match self {
            Sample::Requests(_) => &topics::REQUESTS,
            Sample::Drivers(_) => &topics::DRIVER_STATES,
            Sample::Events(_) => &topics::EVENTS,
            Sample::Tick(_) => &topics::TICK,
            Sample::Clock(_) => &topics::CLOCK,
            Sample::Decisions(_) | Sample::AppliedDecision(_) => &topics::DECISIONS,
            Sample::Assignments(_) | Sample::AppliedAssignments(_) => &topics::ASSIGNMENTS,
        }
    }

    fn encode(&self) -> Result<Vec<u8>> {
        match self {
            Sample::Requests(m) => cdr_encode(m),
            Sample::Drivers(m) => cdr_encode(m),
            Sample::Events(m) => cdr_encode(m),
            Sample::Tick(m) => cdr_encode(m),
            Sample::Clock(m) => cdr_encode(m),
            Sample::Decisions(m) | Sample::AppliedDecision(m) => cdr_encode(m),
            Sample::Assignments(m) | Sample::AppliedAssignments(m) => cdr_encode(m),
        }
    }
}

/// The bag channel of a recorded topic (the order of [`crate::protocol::topics::RECORDED`]).
fn channel(t: &topics::Topic) -> usize {
    topics::recorded_channel(t).expect("the recorder records this topic")
}

/// The channel of `/ride/map`, after the recorded topics.
pub const MAP_CHANNEL: usize = topics::RECORDED.len();
/// The channel of `/ride/stats`, after the map.
pub const STATS_CHANNEL: usize = MAP_CHANNEL + 1;

/// Nanoseconds of a stamp (negative stamps, refused elsewhere, count as 0).
fn stamp_ns(t: &crate::protocol::msgs::builtin_interfaces::Time) -> u64 {
    (t.sec.max(0) as u64) * 1_000_000_000 + t.nanosec as u64
}

/// Something the recorder does, in order.
#[derive(Debug, Clone, PartialEq)]
pub enum Output {
    /// A new episode: open its bag (a new one, or the next file of the one in its directory) and
    /// answer with [`Recorder::on_bag`] before anything else.
    Open(Box<rm::Episode>),
    /// Join the episode: publish `progress` once the node hears every topic it records.
    Join {
        progress: rm::Progress,
        run_id: String,
    },
    /// Publish this progress now (JOINED again while waiting to be taken, or HOLDS).
    Progress(rm::Progress),
    /// Write one message into the open bag: `sim_ns` is its place on the bag's timeline
    /// (simulated time), `wall_ns` when it arrived.
    Write {
        channel: usize,
        sim_ns: u64,
        wall_ns: u64,
        data: Vec<u8>,
    },
    /// Close the chunk being written (a HOLDS that promises what is on disk follows).
    Flush,
    /// Ticks `first..=last` are missing from the bag (recorded in its metadata).
    Gap { first: u32, last: u32 },
    /// The episode is whole: finish the bag, then publish `last` (the final HOLDS).
    Complete {
        last: rm::Progress,
        counters: Counters,
    },
}

#[derive(Debug, Clone)]
pub struct Config {
    /// This node's name, in its `Progress` messages.
    pub node: String,
    /// This node's participant, as the world names it in a snapshot.
    pub participant: Participant,
    /// Silence during an episode after which the world counts as dead (the node's loop ends).
    pub idle_timeout: Duration,
}

/// A recorder that continues a bag, until the world takes it.
#[derive(Debug)]
struct Resync {
    since: Instant,
    last_join: Instant,
    /// The last tick the earlier files hold.
    earlier_last_tick: Option<u32>,
}

/// What the recorder knows of the episode it records (or waits for).
#[derive(Default)]
struct Session {
    owners: wire::Owners,
    /// The episode whose bag the shell is opening.
    opening: Option<rm::Episode>,
    /// A bag is open (the episode is being recorded).
    open: bool,
    nonce: u64,
    /// Samples waiting for their writer's role to be known, with the wall time they arrived and
    /// their writer's sequence number (when the transport says it).
    pending: Vec<(Sample, Participant, u64, Option<u64>)>,
    /// Only a change of owners can settle the older kept samples.
    owners_changed: bool,
    /// The first this many of `pending` were looked at and wait for an owner: only a change of
    /// owners settles them.
    examined: usize,
    /// JOINED messages that overtook the episode they name.
    early_joins: Vec<(rm::Progress, Participant)>,
    /// Participants that said JOINED as match_maker after the owner did: maybe a match_maker
    /// about to take over (the world's snapshot will say), so their samples wait.
    candidates: HashSet<Participant>,
    /// World samples written: (requests, driver states, events).
    received: (u64, u64, u64),
    /// World ticks not yet confirmed, by tick.
    world_ticks: BTreeMap<u32, rm::WorldTick>,
    /// Decisions of ticks not yet confirmed: whether the tick matched.
    decided: BTreeMap<u32, bool>,
    /// Ticks not yet confirmed whose batch is here.
    batches: BTreeSet<u32>,
    confirmed: Option<u32>,
    /// Ticks before this are the world's warm-up: no decision is expected for them.
    warmup_s: u32,
    /// A world paced by the wall clock does not wait for decisions: a tick is whole with its
    /// world data, and a decision that comes (late or never) is recorded as it arrives.
    paced: bool,
    /// The latest simulated time seen: the bag time of a message without a stamp.
    sim_now_ns: u64,
    map: MapView,
    /// The map needs the whole history of the vehicles: it is drawn only from tick 0 on (not
    /// after a rejoin).
    draw_map: bool,
    resync: Option<Resync>,
    /// Samples at or before this tick belong to the gap (the world's snapshot tick).
    resumed_after: Option<u32>,
    /// The writer sequence numbers of the world's last request, driver state and event before
    /// the snapshot that took this recorder.
    snapshot_seqs: Option<(u64, u64, u64)>,
    /// After the world's handover: how many of the requests, driver states and events it sends
    /// again this recorder holds already (skipped).
    replay_skip: (u64, u64, u64),
    /// The newest tick and clock written (after a handover, older ones are sent-again copies).
    newest_tick: Option<u32>,
    newest_clock_ns: Option<u64>,
    /// Batch parts of ticks not yet confirmed: (tick, part).
    batch_parts: BTreeSet<(u32, u32)>,
    /// The last HOLDS published (sent again after a handover).
    last_holds: Option<rm::Progress>,
}

/// The recorder (see the module doc).
pub struct Recorder {
    cfg: Config,
    journal: Journal,
    session: Session,
    /// Recently completed episodes, with their final HOLDS.
    ended: super::Ended,
    out: Vec<Output>,
    /// When the latest sample arrived (wall ns).
    last_wall_ns: u64,
}

impl Recorder {
    pub fn new(cfg: Config) -> Self {
        Recorder {
            cfg,
            journal: Journal::default(),
            session: Session::default(),
            ended: super::Ended::default(),
            out: Vec::new(),
            last_wall_ns: 0,
        }
    }

    /// What to do, in order.
    pub fn take_output(&mut self) -> Vec<Output> {
        std::mem::take(&mut self.out)
    }

    pub fn journal(&mut self) -> &mut Journal {
        &mut self.journal
    }

    /// Whether an episode is being recorded (silence then means the world died).
    pub fn in_episode(&self) -> bool {
        self.session.open
    }

    /// Whether it waits for the world to take it (it continues a bag).
    pub fn resyncing(&self) -> bool {
        self.session.resync.is_some()
    }

    /// The last tick held whole, if any.
    pub fn confirmed(&self) -> Option<u32> {
        self.session.confirmed
    }

    /// An `Episode` sample: the first one of a world starts recording it ([`Output::Open`]); a
    /// handover of its world moves the recording to the world's new participant. An error ends
    /// the episode's recording (a handover that would leave a hole in the bag).
    pub fn on_episode(&mut self, m: Result<(rm::Episode, Participant), Reject>) -> Result<()> {
        let (e, from) = match m.and_then(|(e, from)| {
            // Never a path from the network: the run id names a directory under the bags dir.
            wire::check_run_id(&e.run_id)?;
            Ok((e, from))
        }) {
            Ok(x) => x,
            Err(r) => {
                self.journal.reject("episode", r);
                return Ok(());
            }
        };
        if self.session.owners.nonce().is_none() {
            if let Some(say) = self.ended.on_episode(&e, from, &mut self.journal) {
                self.out.extend(say.into_iter().map(Output::Progress));
                return Ok(());
            }
        }
        let s = &self.session;
        if s.open && s.opening.is_none() && s.resync.is_none() {
            // What came from the old participant is the old world's: take it first.
            self.take_pending()?;
        }
        match self.session.owners.episode(from, &e) {
            Ok(wire::EpisodeNews::First) => {
                self.session.warmup_s = e.warmup_s;
                self.session.paced = e.clock_factor > 0.0;
                self.session.opening = Some(e.clone());
                self.out.push(Output::Open(Box::new(e)));
            }
            // The same episode again (a transient-local copy).
            Ok(wire::EpisodeNews::Again) => {}
            Ok(wire::EpisodeNews::HandedOver) => self.take_handover(&e, from)?,
            Err(r) => self.journal.reject("episode", r),
        }
        Ok(())
    }

    /// The episode's world moved to participant `from` (its handover `e`, checked): answers
    /// RESUMED (and its last HOLDS again) and skips what the world sends again that it holds.
    fn take_handover(&mut self, e: &rm::Episode, from: Participant) -> Result<()> {
        let s = &mut self.session;
        s.replay_skip = wire::replay_skip(e, s.received)
            .map_err(|lost| anyhow::anyhow!("{lost}: the bag would have a hole"))?;
        s.owners_changed = true;
        self.journal.handled("world_handovers");
        self.journal.info(format!(
            "the world of episode {} moved to participant {from} (handover {}, at tick {}); skipping the {:?} samples it sends again that the bag holds",
            e.run_id, e.handover, e.handover_tick, s.replay_skip
        ));
        self.out.push(Output::Progress(progress(
            &self.cfg.node,
            rm::Progress::RESUMED,
            e.nonce,
            e.handover,
        )));
        if let Some(h) = s.last_holds.clone() {
            self.out.push(Output::Progress(h));
        }
        Ok(())
    }

    /// Whether a world sample is a copy that the world's handover sent again and the bag holds
    /// (counted, not written).
    fn sent_again(s: &mut Session, sample: &Sample) -> bool {
        // A tick's decision and batch parts are written once, whoever sent them again.
        match sample {
            Sample::Decisions(d) if s.decided.contains_key(&d.tick) => return true,
            Sample::Assignments(a) if s.batch_parts.contains(&(a.tick, a.part)) => return true,
            _ => {}
        }
        if s.owners.handovers() == 0 {
            return false;
        }
        let skip = |n: &mut u64| {
            let dup = *n > 0;
            *n = n.saturating_sub(1);
            dup
        };
        let older = |t: u32, newest: Option<u32>| newest.is_some_and(|n| t <= n);
        match sample {
            Sample::Requests(_) => skip(&mut s.replay_skip.0),
            Sample::Drivers(_) => skip(&mut s.replay_skip.1),
            Sample::Events(_) => skip(&mut s.replay_skip.2),
            Sample::Tick(t) => older(t.tick, s.newest_tick),
            Sample::Clock(c) => s.newest_clock_ns.is_some_and(|n| stamp_ns(&c.clock) <= n),
            Sample::Decisions(d) => older(d.tick, s.confirmed) || s.decided.contains_key(&d.tick),
            Sample::Assignments(a) => {
                older(a.tick, s.confirmed) || s.batch_parts.contains(&(a.tick, a.part))
            }
            // Made the match-maker's by `as_recorded` before.
            Sample::AppliedDecision(_) | Sample::AppliedAssignments(_) => false,
        }
    }

    /// A sample as the bag takes it: the world's copy of a replaced match-maker's decision (or
    /// batch part) becomes the match-maker's sample, unless its tick is confirmed (the recorder
    /// held it then); every other sample is itself. Whether it is held already is
    /// [`Recorder::sent_again`]'s to say.
    fn as_recorded(s: &Session, sample: Sample) -> Option<Sample> {
        let confirmed = |t: u32| s.confirmed.is_some_and(|c| t <= c);
        match sample {
            Sample::AppliedDecision(d) => (!confirmed(d.tick)).then_some(Sample::Decisions(d)),
            Sample::AppliedAssignments(a) => (!confirmed(a.tick)).then_some(Sample::Assignments(a)),
            other => Some(other),
        }
    }

    /// The shell opened the bag of the episode of [`Output::Open`]: `earlier` is `None` for a new
    /// bag, `Some(last)` when it continues one whose files hold ticks up to `last`. `now` and
    /// `wall_ns` are the time.
    pub fn on_bag(
        &mut self,
        earlier: Option<Option<u32>>,
        now: Instant,
        wall_ns: u64,
    ) -> Result<()> {
        let s = &mut self.session;
        let Some(e) = s.opening.take() else {
            bail!("a bag was opened without an episode to record");
        };
        s.draw_map = earlier.is_none();
        if let Some(last) = earlier {
            s.resync = Some(Resync {
                since: now,
                last_join: now,
                earlier_last_tick: last,
            });
        }
        self.out.push(Output::Write {
            channel: channel(&topics::EPISODE),
            sim_ns: s.sim_now_ns,
            wall_ns,
            data: cdr_encode(&e)?,
        });
        self.journal.handled("messages");
        self.out.push(Output::Join {
            progress: progress(&self.cfg.node, rm::Progress::JOINED, e.nonce, 0),
            run_id: e.run_id.clone(),
        });
        s.open = true;
        s.nonce = e.nonce;
        s.owners_changed = true;
        for (p, from) in std::mem::take(&mut s.early_joins) {
            if p.episode == e.nonce {
                if let Err(r) = s.owners.progress(from, &p) {
                    self.journal.reject("progress", r);
                }
            }
        }
        Ok(())
    }

    /// A sample of a recorded topic that arrived at `wall_ns`, with its writer's sequence number
    /// `seq` (1 for a writer's first sample) when the transport says it; [`Recorder::step`] takes
    /// it.
    pub fn on_sample(
        &mut self,
        m: Result<(Sample, Participant), Reject>,
        seq: Option<u64>,
        wall_ns: u64,
    ) {
        match m {
            Ok((sample, from)) => self.session.pending.push((sample, from, wall_ns, seq)),
            Err(r) => self.journal.reject("sample", r),
        }
    }

    /// A `Progress` sample: who the episode's match_maker is (the participant that joined it).
    pub fn on_progress(&mut self, m: Result<(rm::Progress, Participant), Reject>) {
        let s = &mut self.session;
        match m {
            Ok((p, from))
                if s.owners.nonce() == Some(p.episode)
                    && p.role == rm::Progress::ROLE_MATCH_MAKER =>
            {
                match s.owners.progress(from, &p) {
                    Ok(joined) => s.owners_changed |= joined,
                    Err(r) => {
                        if p.kind == rm::Progress::JOINED && s.candidates.len() < MAX_EARLY_JOINS {
                            s.candidates.insert(from);
                        }
                        self.journal.reject("progress", r)
                    }
                }
            }
            // A JOINED may overtake the episode it joins (DDS orders per writer only): keep it
            // (a few) until the episode is here.
            Ok((p, from))
                if s.owners.nonce().is_none()
                    && p.role == rm::Progress::ROLE_MATCH_MAKER
                    && p.kind == rm::Progress::JOINED =>
            {
                if s.early_joins.len() < MAX_EARLY_JOINS {
                    s.early_joins.push((p, from));
                }
            }
            // Our own reports, and other episodes' (not ours to judge).
            Ok(_) => {}
            Err(r) => self.journal.reject("progress", r),
        }
    }

    /// A `WorldSnapshot` sample (or part) of the episode's world: it names the match_maker that
    /// took over, or this recorder, taken to continue its bag.
    pub fn on_snapshot(&mut self, m: Result<(rm::WorldSnapshot, Participant), Reject>) {
        let snap = match m {
            Ok((snap, from))
                if self.session.owners.world(from) == Ownership::Owner
                    && self.session.owners.nonce() == Some(snap.episode) =>
            {
                snap
            }
            // Other episodes' snapshots are not ours to judge.
            Ok(_) => return,
            Err(r) => {
                self.journal.reject("snapshot", r);
                return;
            }
        };
        let s = &mut self.session;
        let new = Participant(snap.match_maker);
        if s.owners.match_maker(new) != Ownership::Owner {
            self.journal.info(format!(
                "a new match_maker (participant {new}) took over at tick {}",
                snap.tick
            ));
            s.owners.take_over_match_maker(new);
            s.owners_changed = true;
            self.journal.handled("match_maker_rejoined");
        }
        if snap.recorder != self.cfg.participant.0 {
            return;
        }
        let Some(resync) = s.resync.take() else {
            return;
        };
        // Taken: it records from the snapshot's tick on; what came before is a gap.
        s.resumed_after = Some(snap.tick);
        s.snapshot_seqs = Some((snap.requests_seq, snap.driver_states_seq, snap.events_seq));
        s.received = (
            snap.requests_total,
            snap.driver_states_total,
            snap.events_total,
        );
        s.confirmed = Some(snap.tick);
        s.world_ticks.clear();
        self.journal.info(format!(
            "the world took this recorder at tick {}",
            snap.tick
        ));
        let first = resync.earlier_last_tick.map_or(0, |t| t + 1);
        if first <= snap.tick {
            self.out.push(Output::Gap {
                first,
                last: snap.tick,
            });
            self.journal
                .info(format!("ticks {first}–{} are a gap in the bag", snap.tick));
        }
        self.journal.handled("rejoined");
        s.owners_changed = true;
    }

    /// Takes what came in: writes the samples of known owners, confirms the ticks that are whole
    /// and, while waiting to be taken, says JOINED again. An error ends the episode's recording.
    pub fn step(&mut self, now: Instant, wall_ns: u64) -> Result<()> {
        if let Some(r) = &mut self.session.resync {
            // Everything waits for the snapshot, which says what belongs to the gap.
            let waiting = self.session.pending.len();
            anyhow::ensure!(
                waiting <= MAX_PENDING && now.duration_since(r.since) < REJOIN_WAIT,
                "the world did not take this recorder within {REJOIN_WAIT:?} ({waiting} samples wait): is the episode over, or another recorder recording it?"
            );
            if now.duration_since(r.last_join) >= REJOIN_EVERY {
                r.last_join = now;
                let nonce = self.session.nonce;
                self.out.push(Output::Progress(progress(
                    &self.cfg.node,
                    rm::Progress::JOINED,
                    nonce,
                    0,
                )));
            }
            return Ok(());
        }
        if self.session.opening.is_some() {
            // The shell answers Open first.
            return Ok(());
        }
        self.take_pending()?;
        self.confirm(wall_ns)
    }

    /// Writes the kept samples whose owner is known, in arrival order; refuses the foreign ones.
    fn take_pending(&mut self) -> Result<()> {
        let s = &mut self.session;
        let mut i = if std::mem::take(&mut s.owners_changed) {
            0
        } else {
            s.examined.min(s.pending.len())
        };
        while i < s.pending.len() {
            let (sample, from, ..) = &s.pending[i];
            let ownership = if sample.is_match_makers() {
                s.owners.match_maker(*from)
            } else {
                s.owners.world(*from)
            };
            let room = s.pending.len() <= MAX_PENDING;
            match ownership {
                Ownership::Unknown if room => i += 1,
                Ownership::Foreign
                    if sample.is_match_makers() && s.candidates.contains(from) && room =>
                {
                    i += 1
                }
                Ownership::Unknown | Ownership::Foreign => {
                    let (sample, ..) = s.pending.remove(i);
                    self.journal
                        .reject("sample", foreign(sample.is_match_makers()));
                }
                Ownership::Owner => {
                    let (sample, _, wall_ns, seq) = s.pending.remove(i);
                    if s.covered_by_snapshot(&sample, seq) {
                        // Of a tick in the gap (the bag resumes after the snapshot).
                        self.journal.handled("gap_samples_dropped");
                        continue;
                    }
                    let copy = sample.is_worlds_copy();
                    let recorded = Self::as_recorded(s, sample);
                    let Some(sample) = recorded.filter(|x| !Self::sent_again(s, x)) else {
                        self.journal.handled(if copy {
                            "applied_copies_held"
                        } else {
                            "replayed_duplicates"
                        });
                        continue;
                    };
                    if copy {
                        self.journal.handled("applied_copies_taken");
                    }
                    match &sample {
                        Sample::Requests(r) => {
                            s.received.0 += 1;
                            s.map.request(r);
                        }
                        Sample::Drivers(d) => {
                            s.received.1 += 1;
                            s.map.driver(d);
                        }
                        Sample::Events(e) => {
                            s.received.2 += 1;
                            s.map.event(e);
                        }
                        Sample::Tick(t) => {
                            s.world_ticks.insert(t.tick, t.clone());
                            s.newest_tick = s.newest_tick.max(Some(t.tick));
                        }
                        Sample::Clock(c) => {
                            s.newest_clock_ns = s.newest_clock_ns.max(Some(stamp_ns(&c.clock)));
                        }
                        Sample::Decisions(d) => {
                            s.decided.insert(d.tick, d.r#match);
                        }
                        Sample::Assignments(a) => {
                            s.batches.insert(a.tick);
                            s.batch_parts.insert((a.tick, a.part));
                        }
                        // Made the match-maker's by `as_recorded` before.
                        Sample::AppliedDecision(_) | Sample::AppliedAssignments(_) => {}
                    }
                    // The bag's timeline is simulated time: the message's own stamp, else the
                    // latest simulated time seen. Wall receive time is kept too.
                    let sim_ns = sample.sim_stamp().map_or(s.sim_now_ns, stamp_ns);
                    s.sim_now_ns = s.sim_now_ns.max(sim_ns);
                    self.out.push(Output::Write {
                        channel: channel(sample.topic()),
                        sim_ns,
                        wall_ns,
                        data: sample.encode()?,
                    });
                    self.journal.handled("messages");
                }
            }
        }
        s.examined = s.pending.len();
        Ok(())
    }

    /// Advances the confirmed tick: world data of t complete, and t decided (with its batch).
    fn confirm(&mut self, wall_ns: u64) -> Result<()> {
        let s = &mut self.session;
        if !s.open {
            return Ok(());
        }
        loop {
            let next = s.confirmed.map_or(0, |c| c + 1);
            let Some(wt) = s.world_ticks.get(&next) else {
                return Ok(());
            };
            let data_complete = s.received.0 >= wt.requests_total
                && s.received.1 >= wt.driver_states_total
                && s.received.2 >= wt.events_total;
            let decision_complete = wt.done
                || next < s.warmup_s
                || s.paced
                || s.decided
                    .get(&next)
                    .is_some_and(|&m| !m || s.batches.contains(&next));
            if !(data_complete && decision_complete) {
                return Ok(());
            }
            let done = wt.done;
            s.confirmed = Some(next);
            // What is confirmed is never looked at again: a day-long episode must not pile up.
            s.world_ticks.remove(&next);
            s.decided.remove(&next);
            s.batches.remove(&next);
            s.batch_parts = s.batch_parts.split_off(&(next + 1, 0));
            // A tick's matches reach the world after its WorldTick, so the map of tick t is
            // complete once tick t + 1 is (or at the end).
            let drawable = if done {
                Some(next)
            } else {
                next.checked_sub(1)
            };
            if s.draw_map {
                let from = s.map.next_tick();
                for t in drawable.into_iter().flat_map(|d| from..=d) {
                    if let Some(snap) = s.map.render(t) {
                        let msg = foxglove_msgs::GeoJSON {
                            geojson: snap.geojson(),
                        };
                        let sim_ns = t as u64 * 1_000_000_000;
                        self.out.push(Output::Write {
                            channel: MAP_CHANNEL,
                            sim_ns,
                            wall_ns,
                            data: cdr_encode(&msg)?,
                        });
                        self.out.push(Output::Write {
                            channel: STATS_CHANNEL,
                            sim_ns,
                            wall_ns,
                            data: cdr_encode(&snap.stats())?,
                        });
                    }
                }
            }
            if done {
                let last = progress(&self.cfg.node, rm::Progress::HOLDS, s.nonce, next);
                self.ended
                    .remember(self.session.owners.clone(), last.clone());
                let counters = self.abandon();
                self.out.push(Output::Complete { last, counters });
                return Ok(());
            }
            if next.is_multiple_of(topics::RECORDER_MAX_LAG_TICKS) {
                // Progress promises what is on disk: close the chunk first.
                self.out.push(Output::Flush);
                let holds = progress(&self.cfg.node, rm::Progress::HOLDS, s.nonce, next);
                s.last_holds = Some(holds.clone());
                self.out.push(Output::Progress(holds));
            }
        }
    }

    /// The episode's recording ends (whole, or stopped by a signal or an error): what still waits
    /// for an owner is nobody's and is refused; the counters of the episode are returned and the
    /// recorder waits for the next one.
    pub fn abandon(&mut self) -> Counters {
        for (sample, ..) in std::mem::take(&mut self.session.pending) {
            self.journal
                .reject("sample", foreign(sample.is_match_makers()));
        }
        self.session = Session::default();
        std::mem::take(&mut self.journal.counters)
    }
}

impl Session {
    /// Whether the snapshot that took this recorder covers a sample of the world's (its totals
    /// count it: it belongs to the gap). A request, driver state or event is covered when its
    /// writer sequence number is at most the snapshot's for its topic: exact, whatever its stamp
    /// (a pickup at the matched driver's own node fires in the very tick it was matched, so its
    /// PICKED_UP and ON_TRIP carry the snapshot's tick and still come after it; deciding by the
    /// stamp dropped them, and the recorder then waited for ever for a tick it counted one
    /// sample short of). Without a sequence number, and for the other topics, the stamp decides
    /// ([`Sample::after_snapshot`]).
    fn covered_by_snapshot(&self, sample: &Sample, seq: Option<u64>) -> bool {
        let Some(r) = self.resumed_after else {
            return false;
        };
        let by_number = match (sample, self.snapshot_seqs, seq) {
            (Sample::Requests(_), Some(s), Some(n)) => Some(n <= s.0),
            (Sample::Drivers(_), Some(s), Some(n)) => Some(n <= s.1),
            (Sample::Events(_), Some(s), Some(n)) => Some(n <= s.2),
            _ => None,
        };
        by_number.unwrap_or_else(|| !sample.after_snapshot(r))
    }
}

/// The refusal of a sample from a participant that does not own its topic.
fn foreign(match_makers: bool) -> Reject {
    Reject::ForeignParticipant {
        what: "sample",
        owner: if match_makers {
            "the match_maker"
        } else {
            "the world"
        },
    }
}

/// A recorder's `Progress`.
fn progress(me: &str, kind: u8, episode: u64, tick: u32) -> rm::Progress {
    rm::Progress {
        stamp: stamp(tick),
        node: me.into(),
        role: rm::Progress::ROLE_RECORDER,
        kind,
        episode,
        tick,
    }
}

/// An input of the recorder node.
pub enum Input {
    Episode(Result<(rm::Episode, Participant), Reject>),
    /// A recorded topic's sample, with its writer's sequence number (when the transport says
    /// it) and when it arrived (wall ns).
    Sample(Result<(Sample, Participant), Reject>, Option<u64>, u64),
    Progress(Result<(rm::Progress, Participant), Reject>),
    Snapshot(Result<(rm::WorldSnapshot, Participant), Reject>),
}

/// The recorder as its node runs it: the samples, then a step (write, confirm; JOINED again while
/// waiting to be taken); silence during an episode for [`Config::idle_timeout`] means the world
/// died.
impl super::Machine for Recorder {
    type Input = Input;
    type Output = Output;

    fn on_input(&mut self, input: Input, _: Instant) -> Result<()> {
        match input {
            Input::Episode(m) => self.on_episode(m)?,
            Input::Sample(m, seq, wall_ns) => {
                self.last_wall_ns = wall_ns;
                self.on_sample(m, seq, wall_ns)
            }
            Input::Progress(m) => self.on_progress(m),
            Input::Snapshot(m) => self.on_snapshot(m),
        }
        Ok(())
    }

    /// A step, at the wall time of the latest sample (what the map messages it writes say).
    fn on_time(&mut self, now: Instant) -> Result<()> {
        self.step(now, self.last_wall_ns)
    }

    /// While waiting to be taken: the next JOINED, or the end of the wait.
    fn wake_at(&self) -> Option<Instant> {
        let r = self.session.resync.as_ref()?;
        Some((r.last_join + REJOIN_EVERY).min(r.since + REJOIN_WAIT))
    }

    fn idle_limit(&self) -> Option<Duration> {
        (self.in_episode() && !self.resyncing()).then_some(self.cfg.idle_timeout)
    }

    fn on_silence(&mut self, _: Duration) -> anyhow::Error {
        anyhow::anyhow!("nothing arrived for {:?}", self.cfg.idle_timeout)
    }

    fn take_output(&mut self) -> Vec<Output> {
        Recorder::take_output(self)
    }

    fn journal(&mut self) -> &mut Journal {
        Recorder::journal(self)
    }
}
