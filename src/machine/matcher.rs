//! The matcher's work without DDS: one `MatchBatch` pool solved exactly
//! ([`crate::matching::solve_batch`]) on the road network's shortest distances, or refused with
//! the reason ([`solve`]); which episode is served and what ends it ([`Serving`]); and the two as
//! the matcher node's machine ([`Matcher`]). The `matcher` node runs it; the in-memory tests call
//! [`solve`] directly.

use crate::machine::{Journal, Machine};
use crate::matching::{solve_batch, MatchParams, Mode, PickupCost};
use crate::protocol::msgs::ridematch_msgs as rm;
use crate::protocol::parts::{BatchServer, Serve};
use crate::protocol::wire::{self, Received, Reject};
use crate::sim::city::RoadNetwork;
use std::collections::HashSet;
use std::time::{Duration, Instant};

/// Largest pool side served: bounds the memory one request can make the matcher use (an
/// assignment of n × m costs n·m·8 bytes; a pooling batch checks n² pairs).
pub const MAX_POOL: usize = crate::sim::batch::MAX_BATCH_SIDE;

/// Solves one service request; a malformed pool is refused with the reason (never a panic).
pub fn solve(
    net: &RoadNetwork,
    req: &rm::MatchBatchRequest,
) -> Result<rm::MatchBatchResponse, Reject> {
    use crate::protocol::msgs::RosMessage;
    req.check_bounds().map_err(Reject::OverBound)?;
    let started = Instant::now();
    let mode = match req.mode.as_str() {
        "hailing" => Mode::Hailing,
        "pooling" => Mode::Pooling,
        m => {
            return Err(Reject::BadField(format!(
                "mode `{m}` is neither hailing nor pooling"
            )))
        }
    };
    if !(req.speed_mps.is_finite() && req.speed_mps > 0.0) {
        return Err(Reject::BadField(format!(
            "speed_mps {} must be finite and positive",
            req.speed_mps
        )));
    }
    if !(0.0..=1.0).contains(&req.min_ddr) {
        return Err(Reject::BadField(format!(
            "min_ddr {} must be within [0, 1]",
            req.min_ddr
        )));
    }
    if req.requests.len() > MAX_POOL || req.drivers.len() > MAX_POOL {
        return Err(Reject::BadField(format!(
            "pool of {} requests × {} drivers exceeds the matcher's limit of {MAX_POOL} per side",
            req.requests.len(),
            req.drivers.len()
        )));
    }
    if mode == Mode::Pooling && req.requests.len() > crate::sim::batch::MAX_POOLING_REQUESTS {
        return Err(Reject::BadField(format!(
            "a pooling pool of {} requests exceeds the matcher's limit of {} (pairing checks every pair)",
            req.requests.len(),
            crate::sim::batch::MAX_POOLING_REQUESTS
        )));
    }
    let mut requests = Vec::with_capacity(req.requests.len());
    let mut ids = HashSet::new();
    for r in &req.requests {
        let spec = wire::parse_request(net, r)?;
        if !ids.insert(spec.id) {
            return Err(Reject::DuplicateId {
                what: "request",
                id: spec.id,
            });
        }
        requests.push(spec);
    }
    let mut drivers = Vec::with_capacity(req.drivers.len());
    let mut dids = HashSet::new();
    for d in &req.drivers {
        let (_, id, status, node) = wire::parse_driver(net, d)?;
        if status != rm::DriverState::IDLE {
            return Err(Reject::DriverNotIdle(id));
        }
        if !dids.insert(id) {
            return Err(Reject::DuplicateId { what: "driver", id });
        }
        drivers.push((id, node));
    }
    // The canonical batch order (the world's `pool_snapshot`): by id.
    requests.sort_by_key(|r| r.id);
    drivers.sort_by_key(|d| d.0);
    let Some(pickup_cost) = PickupCost::parse(&req.pickup_cost) else {
        return Err(Reject::BadField(format!(
            "pickup_cost `{}` is neither per-rider nor per-vehicle",
            req.pickup_cost
        )));
    };
    let params = MatchParams {
        mode,
        speed_mps: req.speed_mps,
        min_ddr: req.min_ddr,
        pickup_cost,
    };
    let trips: Vec<_> = requests.iter().map(|r| (r.origin, r.destination)).collect();
    let positions: Vec<_> = drivers.iter().map(|d| d.1).collect();
    let out = solve_batch(&params, &trips, &positions, |&a, &b| net.distance_m(a, b))
        .map_err(|e| Reject::BadField(e.to_string()))?;
    let assignments = out
        .dispatches
        .iter()
        .map(|d| rm::Assignment {
            driver: drivers[d.driver].0,
            requests: d.riders.iter().map(|r| requests[r.request].id).collect(),
            sequence: wire::sequence_code(d.sequence),
            pickup_s: d
                .riders
                .first()
                .map_or(0.0, |r| r.to_pickup_m / params.speed_mps),
            detour_s: d.riders.iter().map(|r| r.detour_m / params.speed_mps).sum(),
        })
        .collect();
    Ok(rm::MatchBatchResponse {
        ok: true,
        error: String::new(),
        assignments,
        f_pick_s: out.f_pick_s,
        f_detour_s: out.f_detour_s,
        solve_time_s: started.elapsed().as_secs_f64(),
        ..Default::default()
    })
}

/// Longest `MatchBatch` error text (`string<=1024 error` in MatchBatch.srv).
pub const MAX_ERROR_LEN: usize = 1024;

/// An error text cut to [`MAX_ERROR_LEN`] bytes at a character boundary.
pub fn bounded_error(mut e: String) -> String {
    if e.len() > MAX_ERROR_LEN {
        let mut end = MAX_ERROR_LEN - 3;
        while !e.is_char_boundary(end) {
            end -= 1;
        }
        e.truncate(end);
        e.push_str("...");
    }
    e
}

/// Episodes remembered while none is joined (a flood of episodes is refused beyond this).
pub const MAX_CANDIDATE_EPISODES: usize = 64;

/// Which episode a matcher serves: the one a match_maker joined first. Ticks count only from the
/// participant that published that episode, so a stray `done` or a second world on the domain
/// ends nothing. DDS does not order samples across writers, so a match_maker's JOINED may come
/// before or after the episode it joined.
#[derive(Debug, Default)]
pub struct Serving {
    owners: wire::Owners,
    /// Episodes seen, by nonce, until a match_maker joins one of them.
    candidates: std::collections::HashMap<u64, (wire::Participant, rm::Episode)>,
    /// Episodes a match_maker joined before their `Episode` arrived here.
    joined: std::collections::HashMap<u64, wire::Participant>,
    /// The match_maker whose episode this matcher serves: its DONE (transient local, so it
    /// arrives however late this matcher matched the world's ticks) also ends `--once`.
    served_by: Option<wire::Participant>,
    last_tick: Option<u32>,
    /// The served episode's world is paced by the wall clock.
    paced: bool,
}

/// What an input means for the matcher's service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Served {
    /// Nothing changes.
    Going,
    /// With `--once`: the served episode is over; the matcher exits.
    Finished,
    /// Serving on: the served episode ended at this tick; the next is whichever a match_maker
    /// joins next.
    EpisodeEnded { tick: u32 },
}

impl Serving {
    /// The nonce of the episode served, once a match_maker joined one.
    pub fn episode(&self) -> Option<u64> {
        self.owners.nonce()
    }

    pub fn last_tick(&self) -> Option<u32> {
        self.last_tick
    }

    /// Episodes seen that no match_maker joined (yet).
    pub fn unjoined(&self) -> usize {
        self.candidates.len()
    }

    /// Starts serving `e`, published by `world`, for the match_maker `by`.
    fn serve(
        &mut self,
        world: wire::Participant,
        e: &rm::Episode,
        by: Option<wire::Participant>,
        j: &mut Journal,
    ) {
        match self.owners.episode(world, e) {
            Ok(_) => {
                self.served_by = by;
                self.paced = e.clock_factor > 0.0;
                j.info(format!("serving episode {}", e.run_id));
                self.candidates.clear();
            }
            Err(r) => j.reject("episode", r),
        }
    }

    pub fn on_episode(&mut self, m: Received<rm::Episode>, j: &mut Journal) {
        match m {
            Ok((e, from)) if self.owners.nonce().is_some() => match self.owners.episode(from, &e) {
                Ok(wire::EpisodeNews::HandedOver) => j.info(format!(
                    "the world of episode {} moved to participant {from} (handover {})",
                    e.run_id, e.handover
                )),
                Ok(_) => {}
                Err(r) => j.reject("episode", r),
            },
            Ok((e, from)) if self.joined.contains_key(&e.nonce) => {
                let by = self.joined.get(&e.nonce).copied();
                self.serve(from, &e, by, j);
            }
            Ok((e, from)) => {
                if self.candidates.len() < MAX_CANDIDATE_EPISODES {
                    self.candidates.insert(e.nonce, (from, e));
                } else {
                    j.reject(
                        "episode",
                        Reject::BadField(format!(
                            "more than {MAX_CANDIDATE_EPISODES} episodes without a match_maker"
                        )),
                    );
                }
            }
            Err(r) => j.reject("episode", r),
        }
    }

    /// A match_maker's progress: its JOINED picks the episode to serve; with `once`, the DONE of
    /// the served episode's match_maker ends the service.
    pub fn on_progress(
        &mut self,
        m: Received<rm::Progress>,
        once: bool,
        j: &mut Journal,
    ) -> Served {
        let Ok((p, from)) = m else {
            return Served::Going;
        };
        if p.role != rm::Progress::ROLE_MATCH_MAKER {
            return Served::Going;
        }
        if self.owners.nonce().is_none() && p.kind == rm::Progress::JOINED {
            if let Some((world, e)) = self.candidates.remove(&p.episode) {
                self.serve(world, &e, Some(from), j);
            } else if self.joined.len() < MAX_CANDIDATE_EPISODES {
                self.joined.insert(p.episode, from);
            }
        } else if once
            && p.kind == rm::Progress::DONE
            && self.owners.nonce() == Some(p.episode)
            && self.served_by == Some(from)
        {
            j.info("the episode's match_maker is done");
            return Served::Finished;
        }
        Served::Going
    }

    /// A world tick: only the served episode's world counts.
    pub fn on_tick(&mut self, m: Received<rm::WorldTick>, once: bool, j: &mut Journal) -> Served {
        match m {
            Ok((t, from)) if self.owners.world(from) == wire::Ownership::Owner => {
                self.last_tick = Some(t.tick);
                // A paced world ends before its match_maker has caught up (its calls may be due
                // still): then only the match_maker's DONE ends `--once`.
                if once && t.done && !self.paced {
                    return Served::Finished;
                }
                if t.done && !once {
                    self.owners = wire::Owners::default();
                    self.served_by = None;
                    self.last_tick = None;
                    self.paced = false;
                    return Served::EpisodeEnded { tick: t.tick };
                }
                Served::Going
            }
            // Before this node knows its episode, ticks are not its business yet.
            Ok((_, from)) if self.owners.world(from) == wire::Ownership::Unknown => Served::Going,
            Ok(_) => {
                j.reject(
                    "tick",
                    Reject::ForeignParticipant {
                        what: "tick",
                        owner: "the world",
                    },
                );
                Served::Going
            }
            Err(r) => {
                j.reject("tick", r);
                Served::Going
            }
        }
    }
}

/// The bounds of a matcher that serves one episode (`--once`).
#[derive(Clone, Copy, Debug)]
pub struct Once {
    /// No episode joined by a match_maker within this: an error.
    pub startup: Duration,
    /// The served episode's world silent for this: an error.
    pub idle: Duration,
}

/// An input of the matcher node; `Id` names a service call (the shell's request id).
pub enum Input<Id> {
    /// A `MatchBatch` call, or one that could not be decoded (it cannot be answered: its id is
    /// unknown).
    Call(Result<(Id, rm::MatchBatchRequest), Reject>),
    /// Boxed: an episode is far larger than the other inputs.
    Episode(Box<Received<rm::Episode>>),
    Progress(Received<rm::Progress>),
    Tick(Received<rm::WorldTick>),
}

/// What the matcher node does.
#[derive(Debug)]
pub enum Output<Id> {
    /// Answer call `Id`.
    Reply(Id, rm::MatchBatchResponse),
    /// Serving on: the served episode ended at this tick (the shell returns free memory and
    /// waits while deactivated).
    EpisodeEnded { tick: u32 },
}

/// The matcher node as a machine: serves `MatchBatch` (pools and answers larger than one sample
/// in parts) and follows which episode it serves ([`Serving`]); with [`Once`], finished at that
/// episode's end, an error when none starts in time or its world goes silent.
pub struct Matcher<'a, Id> {
    net: &'a RoadNetwork,
    once: Option<Once>,
    started: Instant,
    serving: Serving,
    parts: BatchServer,
    journal: Journal,
    out: Vec<Output<Id>>,
    finished: bool,
}

impl<'a, Id> Matcher<'a, Id> {
    /// A matcher on `net` whose `--once` start-up wait began at `started`; answers are split below
    /// `sample_budget` bytes.
    pub fn new(net: &'a RoadNetwork, once: Option<Once>, started: Instant, budget: usize) -> Self {
        Matcher {
            net,
            once,
            started,
            serving: Serving::default(),
            parts: BatchServer::new(MAX_POOL, budget),
            journal: Journal::default(),
            out: Vec::new(),
            finished: false,
        }
    }

    /// One call: a part is stored (its answer says so), a whole pool solved, a bad one refused
    /// with the reason.
    fn call(&mut self, id: Id, req: rm::MatchBatchRequest) {
        let j = &mut self.journal;
        let (net, parts) = (self.net, &mut self.parts);
        let batch = req.batch;
        let resp = parts.receive(req).and_then(|serve| match serve {
            Serve::Reply(resp) => {
                j.handled("batch_parts");
                Ok(resp)
            }
            Serve::Solve(pool) => solve(net, &pool).map(|resp| {
                j.handled("batches");
                parts.answer(batch, resp)
            }),
        });
        let resp = resp.unwrap_or_else(|r| {
            let refusal = BatchServer::refusal(&r, bounded_error(r.to_string()));
            j.reject("batch", r);
            refusal
        });
        self.out.push(Output::Reply(id, resp));
    }

    fn served(&mut self, s: Served) {
        match s {
            Served::Going => {}
            Served::Finished => self.finished = true,
            Served::EpisodeEnded { tick } => self.out.push(Output::EpisodeEnded { tick }),
        }
    }
}

impl<Id> Machine for Matcher<'_, Id> {
    type Input = Input<Id>;
    type Output = Output<Id>;

    fn on_input(&mut self, input: Input<Id>, _: Instant) -> anyhow::Result<()> {
        let once = self.once.is_some();
        match input {
            Input::Call(Ok((id, req))) => self.call(id, req),
            Input::Call(Err(r)) => self.journal.reject("batch", r),
            Input::Episode(m) => self.serving.on_episode(*m, &mut self.journal),
            Input::Progress(m) => {
                let s = self.serving.on_progress(m, once, &mut self.journal);
                self.served(s)
            }
            Input::Tick(m) => {
                let s = self.serving.on_tick(m, once, &mut self.journal);
                self.served(s)
            }
        }
        Ok(())
    }

    fn on_time(&mut self, now: Instant) -> anyhow::Result<()> {
        match self.once {
            Some(o) if self.serving.episode().is_none() && now >= self.started + o.startup => {
                anyhow::bail!(
                    "no episode started within {:?} ({} seen without a match_maker): is a demand_generator with its match_maker running on this domain and namespace? exiting",
                    o.startup,
                    self.serving.unjoined()
                )
            }
            _ => Ok(()),
        }
    }

    /// `--once`: the end of the start-up wait, until an episode is served.
    fn wake_at(&self) -> Option<Instant> {
        let o = self.once?;
        self.serving
            .episode()
            .is_none()
            .then(|| self.started + o.startup)
    }

    /// `--once`: the served episode's world may be silent this long.
    fn idle_limit(&self) -> Option<Duration> {
        let o = self.once?;
        self.serving.episode().map(|_| o.idle)
    }

    fn on_silence(&mut self, silent: Duration) -> anyhow::Error {
        let limit = self.once.map_or(silent, |o| o.idle);
        anyhow::anyhow!(
            "the episode's world sent nothing for {limit:?} (last tick {:?}): it died or lost contact; exiting",
            self.serving.last_tick()
        )
    }

    fn take_output(&mut self) -> Vec<Output<Id>> {
        std::mem::take(&mut self.out)
    }

    fn journal(&mut self) -> &mut Journal {
        &mut self.journal
    }

    fn is_finished(&self) -> bool {
        self.finished
    }
}
