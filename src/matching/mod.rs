//! Batched matching (paper §4-B): one call decides which idle driver serves which request(s).
//!
//! * Hailing: requests × idle drivers, minimum total pickup time over the maximum number of pairs.
//! * Pooling: first a maximum-DDR pairing of the requests ([`pairing`]); pairs and unpaired
//!   requests then become *units* assigned to drivers the same way, a unit's pickup cost being its
//!   riders' waits for pickup (the second rider of a pair waits for the first pickup plus the leg
//!   between the origins; [`PickupCost`]).
//!
//! The functions are generic over the location type `P` and a distance function in metres, so the
//! same code serves road-node ids (the world) and raw coordinates (`ridematch match --distance haversine`).

pub mod assignment;
pub mod lap;
pub mod pairing;

pub use assignment::{min_cost_assignment, AssignmentError};
pub use pairing::{PairPlan, Sequence};
use serde::{Deserialize, Serialize};

choices! {
    /// Service mode.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "lowercase")]
    pub enum Mode {
        /// One request per vehicle.
        Hailing = "hailing",
        /// Up to two requests per vehicle.
        Pooling = "pooling",
    }
}

impl Mode {
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Hailing => "hailing",
            Mode::Pooling => "pooling",
        }
    }
}

choices! {
    /// How a pooled pair's wait for pickup enters f_pick (the assignment objective, R_w and the
    /// potential). Hailing is the same either way.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "kebab-case")]
    pub enum PickupCost {
        /// The paper's f_pick: every matched passenger's wait for pickup; the second rider of a pair
        /// waits for the drive to the first origin plus the leg between the origins.
        PerRider = "per-rider",
        /// One pickup per vehicle (the drive to the first origin only): what ridematch computed before
        /// the paper's definition was adopted; kept so earlier pooling numbers can be reproduced.
        PerVehicle = "per-vehicle",
    }
    default = PerRider;
}

impl PickupCost {
    pub fn as_str(self) -> &'static str {
        match self {
            PickupCost::PerRider => "per-rider",
            PickupCost::PerVehicle => "per-vehicle",
        }
    }

    /// Parses [`PickupCost::as_str`] (message fields; empty = the default, per rider).
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "per-rider" | "" => Some(PickupCost::PerRider),
            "per-vehicle" => Some(PickupCost::PerVehicle),
            _ => None,
        }
    }

    /// Serde default of files written before the field existed: they were computed per vehicle.
    fn legacy() -> Self {
        PickupCost::PerVehicle
    }
}

/// Parameters of one batch.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MatchParams {
    pub mode: Mode,
    /// Vehicle speed, m/s (paper: 40 km/h).
    pub speed_mps: f64,
    /// Pooling feasibility: a pair needs DDR ≥ this.
    pub min_ddr: f64,
    /// Pooling: how a pair's pickup waiting counts (absent in older files = per vehicle).
    #[serde(default = "PickupCost::legacy")]
    pub pickup_cost: PickupCost,
}

/// Paper's vehicle speed, 40 km/h.
pub const DEFAULT_SPEED_KMH: f64 = 40.0;
/// Default pooling feasibility threshold: no rider's distance more than doubles.
pub const DEFAULT_MIN_DDR: f64 = 0.5;

impl MatchParams {
    pub fn new(mode: Mode) -> Self {
        MatchParams {
            mode,
            speed_mps: DEFAULT_SPEED_KMH / 3.6,
            min_ddr: DEFAULT_MIN_DDR,
            pickup_cost: PickupCost::PerRider,
        }
    }
}

/// One rider of a dispatch, in pickup order.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Rider {
    /// Index into the batch's request slice.
    pub request: usize,
    /// Road distance the vehicle drives from its position to this rider's origin, metres.
    pub to_pickup_m: f64,
    /// Extra in-vehicle distance over riding alone, metres (0 when not pooled).
    pub detour_m: f64,
}

/// A driver sent to one request or one pooled pair.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Dispatch {
    /// Index into the batch's driver slice.
    pub driver: usize,
    pub riders: Vec<Rider>,
    /// Pooling order of the drop-offs (None for a single rider).
    pub sequence: Option<Sequence>,
}

/// Visiting order of a vehicle's stops as (rider position in pickup order, is_pickup), for one
/// rider or a pair in `sequence`. The one definition the world and its users share.
pub fn stop_order(riders: usize, sequence: Option<Sequence>) -> &'static [(usize, bool)] {
    match (riders, sequence) {
        (1, _) => &[(0, true), (0, false)],
        (_, Some(Sequence::SecondDroppedFirst)) => &[(0, true), (1, true), (1, false), (0, false)],
        _ => &[(0, true), (1, true), (0, false), (1, false)],
    }
}

/// The result of one batch.
#[derive(Debug, Clone, PartialEq, Serialize, Default)]
pub struct BatchOutcome {
    pub dispatches: Vec<Dispatch>,
    /// The pairing's pairs (pooling), dispatched or not.
    pub pairs: Vec<PairPlan>,
    /// Requests left in the pool.
    pub unassigned_requests: Vec<usize>,
    /// f_pick, seconds (the optimum): Σ over dispatched riders of their drive-to-pickup / speed
    /// ([`PickupCost::PerRider`]), or Σ over dispatches of the drive to the first pickup
    /// ([`PickupCost::PerVehicle`]).
    pub f_pick_s: f64,
    /// f_detour: Σ over dispatched pooled riders of detour / speed, seconds.
    pub f_detour_s: f64,
    /// Σ DDR of the pairing.
    pub total_ddr: f64,
}

/// A unit to dispatch: one request or a pooled pair.
enum Unit {
    Single(usize),
    Pair(PairPlan),
}

impl Unit {
    fn first_request(&self) -> usize {
        match self {
            Unit::Single(r) => *r,
            Unit::Pair(p) => p.first,
        }
    }

    /// Pickup waiting of this unit's riders when its driver is `to_first_m` from the first origin.
    fn pickup_s(&self, to_first_m: f64, params: &MatchParams) -> f64 {
        match (self, params.pickup_cost) {
            // Written as the world sums its riders' boarding distances, so both give the same bits.
            (Unit::Pair(p), PickupCost::PerRider) => {
                (to_first_m + (to_first_m + p.between_pickups_m)) / params.speed_mps
            }
            _ => to_first_m / params.speed_mps,
        }
    }
}

/// Solves one batch. `requests` are `(origin, destination)`; `dist(a, b)` is metres from a to b.
pub fn solve_batch<P>(
    params: &MatchParams,
    requests: &[(P, P)],
    drivers: &[P],
    dist: impl Fn(&P, &P) -> f64,
) -> Result<BatchOutcome, AssignmentError> {
    let mut outcome = BatchOutcome::default();
    if requests.is_empty() {
        return Ok(outcome);
    }
    let mut units: Vec<Unit> = Vec::with_capacity(requests.len());
    match params.mode {
        Mode::Hailing => units.extend((0..requests.len()).map(Unit::Single)),
        Mode::Pooling => {
            let candidates = pairing::feasible_pairs(requests, &dist, params.min_ddr);
            let pairs = pairing::max_ddr_pairing(&candidates);
            let mut paired = vec![false; requests.len()];
            for p in &pairs {
                paired[p.first] = true;
                paired[p.second] = true;
            }
            outcome.total_ddr = pairs.iter().map(|p| p.ddr).sum();
            // Units in order of their lowest request index, so ties resolve by arrival order.
            let mut pair_iter = pairs.iter().peekable();
            for (r, &is_paired) in paired.iter().enumerate() {
                while let Some(p) = pair_iter.peek() {
                    if p.first.min(p.second) == r {
                        units.push(Unit::Pair(**p));
                        pair_iter.next();
                    } else {
                        break;
                    }
                }
                if !is_paired {
                    units.push(Unit::Single(r));
                }
            }
            outcome.pairs = pairs;
        }
    }
    if drivers.is_empty() {
        outcome.unassigned_requests = (0..requests.len()).collect();
        return Ok(outcome);
    }

    let (rows, cols) = (units.len(), drivers.len());
    let mut cost = Vec::with_capacity(rows * cols);
    for u in &units {
        let origin = &requests[u.first_request()].0;
        cost.extend(drivers.iter().map(|d| u.pickup_s(dist(d, origin), params)));
    }
    let assignment = min_cost_assignment(rows, cols, &cost)?;
    let mut assigned = vec![false; requests.len()];
    for (unit, driver) in assignment {
        let to_first = dist(&drivers[driver], &requests[units[unit].first_request()].0);
        outcome.f_pick_s += units[unit].pickup_s(to_first, params);
        let dispatch = match &units[unit] {
            Unit::Single(r) => {
                assigned[*r] = true;
                Dispatch {
                    driver,
                    riders: vec![Rider {
                        request: *r,
                        to_pickup_m: to_first,
                        detour_m: 0.0,
                    }],
                    sequence: None,
                }
            }
            Unit::Pair(p) => {
                assigned[p.first] = true;
                assigned[p.second] = true;
                outcome.f_detour_s += (p.detour_m[0] + p.detour_m[1]) / params.speed_mps;
                Dispatch {
                    driver,
                    riders: vec![
                        Rider {
                            request: p.first,
                            to_pickup_m: to_first,
                            detour_m: p.detour_m[0],
                        },
                        Rider {
                            request: p.second,
                            to_pickup_m: to_first + p.between_pickups_m,
                            detour_m: p.detour_m[1],
                        },
                    ],
                    sequence: Some(p.sequence),
                }
            }
        };
        outcome.dispatches.push(dispatch);
    }
    outcome.dispatches.sort_by_key(|d| {
        d.riders[0]
            .request
            .min(d.riders.last().map_or(usize::MAX, |r| r.request))
    });
    outcome.unassigned_requests = (0..requests.len()).filter(|&r| !assigned[r]).collect();
    Ok(outcome)
}
