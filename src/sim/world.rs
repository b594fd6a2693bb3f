//! The 1-second time-stepped world (docs/ARCHITECTURE.md, "The world").
//!
//! Passenger: REQUESTED → MATCHED → PICKED_UP → DROPPED_OFF, or REQUESTED → CANCELLED when still
//! unmatched `cancel_after_s` (300) seconds after the request. Driver: IDLE → EN_ROUTE → ON_TRIP →
//! leaves (exogenous supply, the paper's model) or IDLE again at the last drop-off (`persistent`
//! fleet). Idle drivers leave after `driver_patience_s` (600) seconds without a match.
//!
//! ## Tick order (tick t covers simulated time [t, t+1))
//! 1. **arrivals**: requests with request tick t and drivers becoming idle at t join the pools;
//! 2. **expiries**: requests waiting ≥ 300 s are cancelled, drivers idle ≥ 600 s leave;
//! 3. **observe**: the policy's observation s_t ([`Observation`]);
//! 4. **decide**: the timing policy returns match / skip;
//! 5. **match**: on "match", one batch over the whole pool ([`crate::matching::solve_batch`]);
//! 6. **advance**: vehicles drive their shortest paths; pickups and drop-offs at times ≤ t+1 happen;
//! 7. **metrics**: matched passengers' times were recorded at step 5; t ← t+1.
//!
//! ## Timeline and scoring
//! Ticks count from the world's start. The scenario's first `warmup_s` ticks are a warm-up: the
//! world runs (under the caller's warm-up policy) but nothing is scored and no decision counts. The
//! scored window is the next `duration_s` ticks: its requests are the *scored* ones. Without drain
//! the episode ends with the window; with drain it goes on — arrivals continue, the same policy
//! decides — until every scored request is matched or cancelled. Requests arriving after the
//! window are served like any other but never scored. Driver tallies cover the ticks from the
//! window's start on. The observation's T_t is counted from the window's start.
//!
//! Vehicles drive at constant speed along shortest road paths and nothing re-routes a busy
//! vehicle, so a dispatch fixes every stop time at the moment of matching: the world keeps the
//! stop schedule and fires each stop in the tick that contains its time.

use crate::matching::{solve_batch, AssignmentError, BatchOutcome, MatchParams, Sequence};
use crate::policy::{MatchPreview, Observation, RECENT_S};
use crate::sim::city::{NodeId, RoadNetwork};
use crate::sim::demand::{RequestSpec, Scenario};
use crate::sim::metrics::EpisodeMetrics;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::sync::Arc;
use thiserror::Error;

choices! {
    /// What happens to drivers after their last drop-off.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "lowercase")]
    pub enum Fleet {
        /// Drivers leave after the trip; supply is the exogenous idle-driver stream (paper).
        Exogenous = "exogenous",
        /// Drivers become idle again at the drop-off (needed for long horizons).
        Persistent = "persistent",
    }
    default = Exogenous;
}

/// World rules.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WorldConfig {
    pub params: MatchParams,
    pub cancel_after_s: u32,
    pub driver_patience_s: u32,
    pub fleet: Fleet,
}

impl WorldConfig {
    pub fn new(params: MatchParams) -> Self {
        WorldConfig {
            params,
            cancel_after_s: 300,
            driver_patience_s: 600,
            fleet: Fleet::Exogenous,
        }
    }
}

/// The recent history behind the extended observation's fields. The world and the `match_maker`
/// node both keep one, fed the same way, so both compute bit-identical observations:
/// [`RecentActivity::request_arrived`] for every request, [`RecentActivity::dispatched`] for
/// every match that dispatched someone, and [`RecentActivity::decision_tick`] once per decided
/// tick (the scored window and the drain; warm-up ticks are not recorded).
#[derive(Debug, Clone)]
pub struct RecentActivity {
    /// Request ticks of (at least) the last [`RECENT_S`] seconds.
    request_ticks: VecDeque<u32>,
    /// (tick, idle drivers) of the decided ticks of the last [`RECENT_S`] seconds.
    idle: VecDeque<(u32, u32)>,
    last_dispatch: i64,
    /// Seconds after midnight of world tick 0.
    clock_at_tick0_s: u32,
}

/// An empty history; the clock is set when the episode's description arrives.
impl Default for RecentActivity {
    fn default() -> Self {
        RecentActivity::new(0)
    }
}

impl RecentActivity {
    /// History of a world whose tick 0 is `clock_at_tick0_s` seconds after midnight.
    pub fn new(clock_at_tick0_s: u32) -> Self {
        RecentActivity {
            request_ticks: VecDeque::new(),
            idle: VecDeque::new(),
            last_dispatch: -1,
            clock_at_tick0_s,
        }
    }

    /// Seconds after midnight of world tick 0 for a window starting at `start_s` after `warmup_s`.
    pub fn clock_at_tick0(start_s: u32, warmup_s: u32) -> u32 {
        (start_s + 86_400 - warmup_s % 86_400) % 86_400
    }

    pub fn request_arrived(&mut self, t: u32) {
        self.request_ticks.push_back(t);
        while self
            .request_ticks
            .front()
            .is_some_and(|&f| f + RECENT_S <= t)
        {
            self.request_ticks.pop_front();
        }
    }

    pub fn dispatched(&mut self, t: u32) {
        self.last_dispatch = t as i64;
    }

    /// Tick of the last match that dispatched someone (−1 before any).
    pub fn last_dispatch(&self) -> i64 {
        self.last_dispatch
    }

    /// Sets the time of day of world tick 0 (known once the episode's description arrives).
    pub fn set_clock_at_tick0(&mut self, clock_at_tick0_s: u32) {
        self.clock_at_tick0_s = clock_at_tick0_s;
    }

    /// Adopts the last dispatch of a world decided elsewhere (the node taking over after warm-up).
    pub fn set_last_dispatch(&mut self, tick: i64) {
        self.last_dispatch = tick;
    }

    /// The history as plain lists: request ticks, and (decided tick, idle drivers) pairs.
    pub fn history(&self) -> (Vec<u32>, Vec<(u32, u32)>) {
        (
            self.request_ticks.iter().copied().collect(),
            self.idle.iter().copied().collect(),
        )
    }

    /// Takes over a history sent by another copy (a world's, in a snapshot at tick `t`): the
    /// decided ticks before `t` only, since tick `t` is recorded again when it is decided.
    pub fn restore(
        &mut self,
        request_ticks: &[u32],
        decided: &[(u32, u32)],
        t: u32,
        last_dispatch: i64,
    ) {
        self.request_ticks = request_ticks.iter().copied().collect();
        self.idle = decided.iter().copied().filter(|&(d, _)| d < t).collect();
        self.last_dispatch = last_dispatch;
    }

    /// Records the idle drivers of decided tick `t`.
    pub fn decision_tick(&mut self, t: u32, idle_drivers: u32) {
        self.idle.push_back((t, idle_drivers));
        while self.idle.front().is_some_and(|&(f, _)| f + RECENT_S < t) {
            self.idle.pop_front();
        }
    }

    /// Fills the extended fields of `obs`, the observation of world tick `t`.
    pub fn fill(&self, obs: &mut Observation, t: u32) {
        obs.clock_s = (self.clock_at_tick0_s + t % 86_400) % 86_400;
        obs.arrivals_recent = self
            .request_ticks
            .iter()
            .filter(|&&r| r <= t && r + RECENT_S > t)
            .count() as u32;
        let then = self.idle.front().map_or(obs.idle_drivers, |&(_, n)| n);
        obs.idle_trend = obs.idle_drivers as i32 - then as i32;
        obs.since_dispatch_s = (t as i64 - self.last_dispatch) as u32;
    }
}

/// A lifecycle event, in the order the world produced it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Event {
    Requested {
        t: u32,
        request: u64,
    },
    DriverIdle {
        t: u32,
        driver: u64,
        node: NodeId,
    },
    /// `pickup_s` / `detour_s`: the planned drive to this rider's pickup and its detour delay.
    Matched {
        t: u32,
        request: u64,
        driver: u64,
        pickup_s: f64,
        detour_s: f64,
    },
    PickedUp {
        t: u32,
        request: u64,
        driver: u64,
    },
    DroppedOff {
        t: u32,
        request: u64,
        driver: u64,
    },
    Cancelled {
        t: u32,
        request: u64,
    },
    /// An idle driver left unmatched (patience ran out).
    DriverLeft {
        t: u32,
        driver: u64,
    },
    /// A driver completed its last stop at `node` (exogenous fleet: and leaves; persistent: becomes
    /// idle again at the next whole tick).
    VehicleFree {
        t: u32,
        driver: u64,
        node: NodeId,
    },
}

/// One driver sent to one or two requests (ids, pickup order), as the matcher returns it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Assignment {
    pub driver: u64,
    pub requests: Vec<u64>,
    /// Drop-off order for a pair (ignored for one request).
    pub sequence: Option<Sequence>,
}

/// Why an assignment cannot be applied.
#[derive(Debug, Error, PartialEq)]
pub enum ApplyError {
    #[error("driver {0} is not idle")]
    DriverNotIdle(u64),
    #[error("request {0} is not waiting to be matched")]
    RequestNotWaiting(u64),
    #[error("assignment for driver {0} has {1} requests (allowed: 1, or 2 when pooling)")]
    BadSize(u64, usize),
    #[error("request {0} appears twice in one batch")]
    Duplicate(u64),
    #[error("matching failed: {0}")]
    Matching(#[from] AssignmentError),
}

/// What one step's action did.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct StepReport {
    pub matched: bool,
    /// f_pick of the batch (0 when skipped), seconds.
    pub f_pick_s: f64,
    /// f_detour of the batch (0 when skipped), seconds.
    pub f_detour_s: f64,
    /// Unmatched requests after the action (R_m = Δt · this).
    pub unmatched_after: u32,
    /// Requests dispatched by this action.
    pub requests_matched: u32,
    /// The same for scored requests only (what the headline metric counts): unmatched scored
    /// requests after the action, and the pickup (per rider) and detour seconds of the scored
    /// riders dispatched.
    pub scored_unmatched_after: u32,
    pub scored_pick_s: f64,
    pub scored_detour_s: f64,
}

#[derive(Debug, Clone, Copy)]
struct Waiting {
    spec: RequestSpec,
    /// Arrived in the scored window.
    scored: bool,
}

#[derive(Debug, Clone, Copy)]
struct IdleDriver {
    id: u64,
    node: NodeId,
    since: u32,
}

#[derive(Debug, Clone, Copy)]
struct Stop {
    /// Absolute simulated time of arrival, seconds.
    time: f64,
    request: u64,
    pickup: bool,
    node: NodeId,
    scored: bool,
}

#[derive(Debug, Clone)]
struct Vehicle {
    driver: u64,
    stops: VecDeque<Stop>,
}

/// The world of one episode. A clone runs on exactly as the original would (same future demand,
/// same pools and vehicles): the lookahead reference uses this.
#[derive(Clone)]
pub struct World {
    net: Arc<RoadNetwork>,
    config: WorldConfig,
    /// Shared, so a clone of the world does not copy the whole episode's streams.
    scenario: Arc<Scenario>,
    t: u32,
    next_request: usize,
    next_driver: usize,
    waiting: Vec<Waiting>,
    idle: Vec<IdleDriver>,
    /// Drivers becoming idle again at a drop-off (persistent fleet), by tick.
    returning: Vec<IdleDriver>,
    vehicles: Vec<Vehicle>,
    last_match: i64,
    metrics: EpisodeMetrics,
    events: Vec<Event>,
    record_events: bool,
    /// Bumped whenever the pools change; keys the cached hypothetical batch.
    pool_version: u64,
    /// Scored requests in `waiting` (kept, not counted: the scored reward needs it every tick).
    scored_waiting: u32,
    cached: Option<(u64, BatchOutcome)>,
    activity: RecentActivity,
}

impl World {
    pub fn new(net: Arc<RoadNetwork>, config: WorldConfig, scenario: Scenario) -> Self {
        let metrics = EpisodeMetrics::new(config.params.mode);
        let activity = RecentActivity::new(RecentActivity::clock_at_tick0(
            scenario.start_s,
            scenario.warmup_s,
        ));
        World {
            net,
            config,
            scenario: Arc::new(scenario),
            t: 0,
            next_request: 0,
            next_driver: 0,
            waiting: Vec::new(),
            idle: Vec::new(),
            returning: Vec::new(),
            vehicles: Vec::new(),
            last_match: -1,
            metrics,
            events: Vec::new(),
            record_events: false,
            pool_version: 0,
            scored_waiting: 0,
            cached: None,
            activity,
        }
    }

    /// Keep lifecycle events for [`World::drain_events`] (off by default: the trainer needs none).
    pub fn record_events(&mut self, on: bool) {
        self.record_events = on;
    }

    pub fn drain_events(&mut self) -> Vec<Event> {
        std::mem::take(&mut self.events)
    }

    pub fn config(&self) -> &WorldConfig {
        &self.config
    }

    pub fn network(&self) -> &RoadNetwork {
        &self.net
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// Current tick.
    pub fn tick(&self) -> u32 {
        self.t
    }

    /// Whether the episode is over: the window has passed and, with drain, no scored request
    /// is still waiting.
    pub fn is_done(&self) -> bool {
        let end = self.scenario.window_end();
        self.t >= end
            && (!self.scenario.drain
                || self.scored_waiting == 0
                || self.t > end + self.config.cancel_after_s)
    }

    /// Tick of the last match decision (−1 before the first).
    pub fn last_match_tick(&self) -> i64 {
        self.last_match
    }

    /// Whether the current tick belongs to the warm-up (decided by the warm-up policy, unscored).
    pub fn in_warmup(&self) -> bool {
        self.t < self.scenario.warmup_s
    }

    /// First tick at which driver tallies count.
    fn scored_from(&self) -> u32 {
        self.scenario.warmup_s
    }

    fn emit(&mut self, e: Event) {
        if self.record_events {
            self.events.push(e);
        }
    }

    /// Steps 1–3 of the tick: arrivals, expiries, then the observation.
    pub fn begin_tick(&mut self) -> Observation {
        let t = self.t;
        let mut changed = false;
        while let Some(r) = self
            .scenario
            .requests
            .get(self.next_request)
            .filter(|r| r.t <= t)
            .copied()
        {
            self.next_request += 1;
            self.activity.request_arrived(r.t);
            let scored = self.scenario.in_window(r.t);
            self.waiting.push(Waiting { spec: r, scored });
            if scored {
                self.metrics.requests += 1;
                self.scored_waiting += 1;
            }
            self.emit(Event::Requested { t, request: r.id });
            changed = true;
        }
        while let Some(d) = self
            .scenario
            .drivers
            .get(self.next_driver)
            .filter(|d| d.t <= t)
            .copied()
        {
            self.next_driver += 1;
            self.idle.push(IdleDriver {
                id: d.id,
                node: d.node,
                since: t,
            });
            if t >= self.scored_from() {
                self.metrics.drivers_arrived += 1;
                self.metrics.idle_spells += 1;
            }
            self.emit(Event::DriverIdle {
                t,
                driver: d.id,
                node: d.node,
            });
            changed = true;
        }
        if !self.returning.is_empty() {
            let (ready, later): (Vec<_>, Vec<_>) =
                self.returning.iter().partition(|d| d.since <= t);
            self.returning = later;
            for d in ready {
                self.idle.push(IdleDriver { since: t, ..d });
                if t >= self.scored_from() {
                    self.metrics.idle_spells += 1;
                }
                self.emit(Event::DriverIdle {
                    t,
                    driver: d.id,
                    node: d.node,
                });
                changed = true;
            }
        }
        let cancel_after = self.config.cancel_after_s;
        let before = self.waiting.len();
        let mut cancelled = Vec::new();
        let mut scored_cancelled = 0u32;
        self.waiting.retain(|w| {
            let keep = t - w.spec.t < cancel_after;
            if !keep {
                cancelled.push(w.spec.id);
                scored_cancelled += w.scored as u32;
            }
            keep
        });
        self.metrics.cancelled += scored_cancelled as u64;
        self.scored_waiting -= scored_cancelled;
        self.metrics.unserved_wait_s += (scored_cancelled * cancel_after) as f64;
        for request in cancelled {
            self.emit(Event::Cancelled { t, request });
        }
        let patience = self.config.driver_patience_s;
        let mut left = Vec::new();
        self.idle.retain(|d| {
            let keep = t - d.since < patience;
            if !keep {
                left.push((d.id, d.since));
            }
            keep
        });
        let from = self.scored_from();
        for (driver, since) in left {
            if t >= from {
                self.metrics.drivers_left += 1;
                self.metrics.driver_idle_s += (t - since.max(from)) as f64;
            }
            self.emit(Event::DriverLeft { t, driver });
            changed = true;
        }
        if changed || before != self.waiting.len() {
            self.pool_version += 1;
        }
        if !self.in_warmup() {
            self.activity.decision_tick(t, self.idle.len() as u32);
        }
        self.observe()
    }

    /// Scored requests cancelled so far.
    pub fn scored_cancelled(&self) -> u64 {
        self.metrics.cancelled
    }

    /// Tick of the last match that dispatched at least one request (−1 before any).
    pub fn last_dispatch_tick(&self) -> i64 {
        self.activity.last_dispatch()
    }

    /// The history behind the extended observation (what a snapshot hands a rejoining
    /// match-maker).
    pub fn recent_activity(&self) -> &RecentActivity {
        &self.activity
    }

    /// The batch a match now would make ([`Observation::preview`]); shares the PBRS cache.
    pub fn preview(&mut self) -> Result<MatchPreview, AssignmentError> {
        let b = self.hypothetical_batch()?;
        Ok(MatchPreview {
            riders: b.dispatches.iter().map(|d| d.riders.len() as u32).sum(),
            f_pick_s: b.f_pick_s,
            f_detour_s: b.f_detour_s,
        })
    }

    /// The observation of the current pools (no side effects).
    pub fn observe(&self) -> Observation {
        let mut obs = Observation::of_pool(
            self.t,
            self.last_match,
            self.waiting.iter().map(|w| w.spec.t),
            self.idle.len(),
        );
        self.activity.fill(&mut obs, self.t);
        obs.t = self.t.saturating_sub(self.scenario.warmup_s);
        obs
    }

    /// The batch the matcher would compute on the current pools (for PBRS), cached until they change.
    pub fn hypothetical_batch(&mut self) -> Result<&BatchOutcome, AssignmentError> {
        if self
            .cached
            .as_ref()
            .is_none_or(|(v, _)| *v != self.pool_version)
        {
            let outcome = self.solve_current()?;
            self.cached = Some((self.pool_version, outcome));
        }
        Ok(&self.cached.as_ref().expect("just filled").1)
    }

    fn solve_current(&self) -> Result<BatchOutcome, AssignmentError> {
        let (requests, drivers) = self.pool_snapshot();
        let net = &*self.net;
        let trips: Vec<(NodeId, NodeId)> =
            requests.iter().map(|r| (r.origin, r.destination)).collect();
        let positions: Vec<NodeId> = drivers.iter().map(|d| d.1).collect();
        solve_batch(&self.config.params, &trips, &positions, |&a, &b| {
            net.distance_m(a, b)
        })
    }

    /// Unmatched requests (by id) and idle drivers (id, node) (by id): the canonical batch order.
    pub fn pool_snapshot(&self) -> (Vec<RequestSpec>, Vec<(u64, NodeId)>) {
        let mut requests: Vec<RequestSpec> = self.waiting.iter().map(|w| w.spec).collect();
        requests.sort_by_key(|r| r.id);
        let mut drivers: Vec<(u64, NodeId)> = self.idle.iter().map(|d| (d.id, d.node)).collect();
        drivers.sort_by_key(|d| d.0);
        (requests, drivers)
    }

    /// Steps 4–5 with the world's own matcher: `do_match` is the policy's decision.
    pub fn act(&mut self, do_match: bool) -> Result<StepReport, ApplyError> {
        if !do_match {
            return Ok(StepReport {
                unmatched_after: self.waiting.len() as u32,
                scored_unmatched_after: self.scored_waiting,
                ..Default::default()
            });
        }
        let outcome = match self.cached.take() {
            Some((v, o)) if v == self.pool_version => o,
            _ => self.solve_current()?,
        };
        let (requests, drivers) = self.pool_snapshot();
        let assignments: Vec<Assignment> = outcome
            .dispatches
            .iter()
            .map(|d| Assignment {
                driver: drivers[d.driver].0,
                requests: d.riders.iter().map(|r| requests[r.request].id).collect(),
                sequence: d.sequence,
            })
            .collect();
        self.apply_assignments(&assignments)
    }

    /// Step 5 with assignments computed elsewhere (e.g. by the `matcher` node): validates all of them
    /// first (nothing is applied when one is invalid), then dispatches. Pickup and detour times are
    /// recomputed from the world's own road distances.
    pub fn apply_assignments(
        &mut self,
        assignments: &[Assignment],
    ) -> Result<StepReport, ApplyError> {
        let max_riders = match self.config.params.mode {
            crate::matching::Mode::Hailing => 1,
            crate::matching::Mode::Pooling => 2,
        };
        let mut seen_req = std::collections::HashSet::new();
        let mut seen_drv = std::collections::HashSet::new();
        for a in assignments {
            if a.requests.is_empty() || a.requests.len() > max_riders {
                return Err(ApplyError::BadSize(a.driver, a.requests.len()));
            }
            if !seen_drv.insert(a.driver) || !self.idle.iter().any(|d| d.id == a.driver) {
                return Err(ApplyError::DriverNotIdle(a.driver));
            }
            for &r in &a.requests {
                if !seen_req.insert(r) {
                    return Err(ApplyError::Duplicate(r));
                }
                if !self.waiting.iter().any(|w| w.spec.id == r) {
                    return Err(ApplyError::RequestNotWaiting(r));
                }
            }
        }
        let t = self.t;
        let speed = self.config.params.speed_mps;
        let mut report = StepReport {
            matched: true,
            ..Default::default()
        };
        for a in assignments {
            let di = self
                .idle
                .iter()
                .position(|d| d.id == a.driver)
                .expect("validated");
            let driver = self.idle.swap_remove(di);
            if t >= self.scored_from() {
                self.metrics.driver_idle_s += (t - driver.since.max(self.scored_from())) as f64;
                self.metrics.driver_matches += 1;
            }
            let riders: Vec<Waiting> = a
                .requests
                .iter()
                .map(|&r| {
                    let wi = self
                        .waiting
                        .iter()
                        .position(|w| w.spec.id == r)
                        .expect("validated");
                    self.waiting.swap_remove(wi)
                })
                .collect();
            self.scored_waiting -= riders.iter().filter(|w| w.scored).count() as u32;
            let specs: Vec<RequestSpec> = riders.iter().map(|w| w.spec).collect();
            // Stop sequence and distances along it.
            let order = crate::matching::stop_order(specs.len(), a.sequence);
            let mut at = driver.node;
            let mut travelled = 0.0;
            let mut stops = VecDeque::with_capacity(order.len());
            let mut board_m = [0.0; 2];
            let mut ride_m = [0.0; 2];
            for &(k, pickup) in order {
                let node = if pickup {
                    specs[k].origin
                } else {
                    specs[k].destination
                };
                travelled += self.net.distance_m(at, node);
                at = node;
                if pickup {
                    board_m[k] = travelled;
                } else {
                    ride_m[k] = travelled - board_m[k];
                }
                stops.push_back(Stop {
                    time: t as f64 + travelled / speed,
                    request: specs[k].id,
                    pickup,
                    node,
                    scored: riders[k].scored,
                });
            }
            report.f_pick_s += match self.config.params.pickup_cost {
                crate::matching::PickupCost::PerRider => (board_m[0] + board_m[1]) / speed,
                crate::matching::PickupCost::PerVehicle => board_m[0] / speed,
            };
            for (k, s) in specs.iter().enumerate() {
                let direct = self.net.distance_m(s.origin, s.destination);
                let detour_s = if specs.len() == 2 {
                    (ride_m[k] - direct).max(0.0) / speed
                } else {
                    0.0
                };
                report.f_detour_s += detour_s;
                if riders[k].scored {
                    report.scored_pick_s += board_m[k] / speed;
                    report.scored_detour_s += detour_s;
                    self.metrics
                        .record_served((t - s.t) as f64, board_m[k] / speed, detour_s);
                    self.metrics.pooled += (specs.len() == 2) as u64;
                }
                self.emit(Event::Matched {
                    t,
                    request: s.id,
                    driver: a.driver,
                    pickup_s: board_m[k] / speed,
                    detour_s,
                });
            }
            report.requests_matched += specs.len() as u32;
            self.vehicles.push(Vehicle {
                driver: a.driver,
                stops,
            });
        }
        if !self.in_warmup() {
            self.metrics
                .record_decision_after(t, (t as i64 - self.last_match) as u32);
        }
        self.last_match = t as i64;
        if !assignments.is_empty() {
            self.activity.dispatched(t);
        }
        self.pool_version += 1;
        self.cached = None;
        report.unmatched_after = self.waiting.len() as u32;
        report.scored_unmatched_after = self.scored_waiting;
        Ok(report)
    }

    /// Steps 6–7: vehicles reach the stops due by t+1; the clock advances.
    pub fn end_tick(&mut self) {
        let horizon = (self.t + 1) as f64;
        let mut finished = Vec::new();
        let mut fired = Vec::new();
        for (vi, v) in self.vehicles.iter_mut().enumerate() {
            while v.stops.front().is_some_and(|s| s.time <= horizon) {
                let s = v.stops.pop_front().expect("checked");
                fired.push((s, v.driver));
                if v.stops.is_empty() {
                    finished.push((vi, s));
                }
            }
        }
        fired.sort_by(|a, b| a.0.time.total_cmp(&b.0.time).then(a.1.cmp(&b.1)));
        for (s, driver) in fired {
            let t = s.time.ceil() as u32;
            if s.pickup {
                self.emit(Event::PickedUp {
                    t,
                    request: s.request,
                    driver,
                });
            } else {
                self.metrics.dropped_off += s.scored as u64;
                self.emit(Event::DroppedOff {
                    t,
                    request: s.request,
                    driver,
                });
            }
        }
        for &(vi, last) in finished.iter().rev() {
            let v = self.vehicles.swap_remove(vi);
            self.emit(Event::VehicleFree {
                t: last.time.ceil() as u32,
                driver: v.driver,
                node: last.node,
            });
            if self.config.fleet == Fleet::Persistent {
                // Idle from the first whole tick at or after the drop-off.
                self.returning.push(IdleDriver {
                    id: v.driver,
                    node: last.node,
                    since: last.time.ceil() as u32,
                });
            }
        }
        self.t += 1;
    }

    /// One whole tick with a decision function; returns the observation and what the action did.
    pub fn step(
        &mut self,
        decide: impl FnOnce(&Observation) -> bool,
    ) -> Result<(Observation, StepReport), ApplyError> {
        self.step_previewed(false, decide)
    }

    /// [`World::begin_tick`], with [`Observation::preview`] filled when `preview` is set.
    pub fn begin_tick_previewed(&mut self, preview: bool) -> Result<Observation, AssignmentError> {
        let mut obs = self.begin_tick();
        if preview {
            obs.preview = Some(self.preview()?);
        }
        Ok(obs)
    }

    /// [`World::step`], with [`Observation::preview`] filled when `preview` is set.
    pub fn step_previewed(
        &mut self,
        preview: bool,
        decide: impl FnOnce(&Observation) -> bool,
    ) -> Result<(Observation, StepReport), ApplyError> {
        let obs = self.begin_tick_previewed(preview)?;
        let report = self.act(decide(&obs))?;
        self.end_tick();
        Ok((obs, report))
    }

    /// The episode's metrics so far; at the end, scored requests still unmatched are counted as
    /// waiting (unresolved) and idle drivers' censored idle time is added.
    pub fn metrics(&self) -> EpisodeMetrics {
        let mut m = self.metrics.clone();
        let scored = || self.waiting.iter().filter(|w| w.scored);
        m.still_waiting = scored().count() as u64;
        m.unserved_wait_s += scored().map(|w| (self.t - w.spec.t) as f64).sum::<f64>();
        let from = self.scored_from();
        m.driver_idle_s += self
            .idle
            .iter()
            .map(|d| self.t.saturating_sub(d.since.max(from)) as f64)
            .sum::<f64>();
        m.ticks = self.t.saturating_sub(from);
        m.cancel_penalty_s = self.scenario.cancel_penalty_s;
        m
    }
}
