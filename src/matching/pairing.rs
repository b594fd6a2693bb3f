//! Passenger–passenger pairing for ride-pooling (paper §4-B, with case (a) corrected).
//!
//! For requests i (picked up first) and j, with d(·) the shortest distance through a sequence:
//!
//! * case (a) `Oi → Oj → Di → Dj`: DDRᵃ = min( d(Oi,Di)/d(Oi,Oj,Di), d(Oj,Dj)/d(Oj,Di,Dj) )
//! * case (b) `Oi → Oj → Dj → Di`: DDRᵇ = d(Oi,Di)/d(Oi,Oj,Dj,Di)  (j rides direct)
//!
//! DDR(i,j) is the best of the four sequences (both cases, both pickup orders); detour
//! Δdᵢ = d(Oi…Di | σ*) − d(Oi,Di). The pairing maximises Σ DDR over a matching of the graph whose
//! edges are the pairs with DDR ≥ `min_ddr` (Edmonds' blossom algorithm, `mwmatching`).

/// Resolution of the integer edge weights given to the blossom solver: DDR is rounded to 1e-6.
/// The pairing is exactly optimal for the rounded weights; its true Σ DDR is within
/// `pairs × 1e-6` of the true optimum.
pub const DDR_WEIGHT_SCALE: f64 = 1e6;

/// Which of the two pooled passengers leaves the vehicle first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Sequence {
    /// Case (a): `O_first → O_second → D_first → D_second`.
    FirstDroppedFirst,
    /// Case (b): `O_first → O_second → D_second → D_first` (the second rides direct).
    SecondDroppedFirst,
}

/// The best way to pool two requests.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PairPlan {
    /// Index (into the request slice) of the request picked up first.
    pub first: usize,
    pub second: usize,
    pub sequence: Sequence,
    pub ddr: f64,
    /// Detour distance of `first` and `second`, metres.
    pub detour_m: [f64; 2],
    /// Distance `O_first → O_second`, metres (the second rider's extra wait for pickup).
    pub between_pickups_m: f64,
}

/// Ratio `direct / via`, with a zero-length trip counting as undisturbed only when `via` is 0 too.
fn ratio(direct: f64, via: f64) -> f64 {
    if via <= 0.0 {
        1.0
    } else {
        direct / via
    }
}

/// Evaluates one pickup order (i first) in both cases and keeps the better.
fn plan_ordered<P>(
    i: usize,
    j: usize,
    trips: &[(P, P)],
    dist: &impl Fn(&P, &P) -> f64,
) -> PairPlan {
    let ((oi, di), (oj, dj)) = (&trips[i], &trips[j]);
    let (d_ii, d_jj) = (dist(oi, di), dist(oj, dj));
    let oi_oj = dist(oi, oj);
    // (a) Oi Oj Di Dj
    let via_i_a = oi_oj + dist(oj, di);
    let via_j_a = dist(oj, di) + dist(di, dj);
    let ddr_a = ratio(d_ii, via_i_a).min(ratio(d_jj, via_j_a));
    // (b) Oi Oj Dj Di
    let via_i_b = oi_oj + d_jj + dist(dj, di);
    let ddr_b = ratio(d_ii, via_i_b);
    if ddr_a >= ddr_b {
        PairPlan {
            first: i,
            second: j,
            sequence: Sequence::FirstDroppedFirst,
            ddr: ddr_a,
            detour_m: [via_i_a - d_ii, via_j_a - d_jj],
            between_pickups_m: oi_oj,
        }
    } else {
        PairPlan {
            first: i,
            second: j,
            sequence: Sequence::SecondDroppedFirst,
            ddr: ddr_b,
            detour_m: [via_i_b - d_ii, 0.0],
            between_pickups_m: oi_oj,
        }
    }
}

/// Best plan for pooling requests `i` and `j` (trips are `(origin, destination)`); ties keep `i` first.
pub fn plan_pair<P>(
    i: usize,
    j: usize,
    trips: &[(P, P)],
    dist: &impl Fn(&P, &P) -> f64,
) -> PairPlan {
    let ij = plan_ordered(i, j, trips, dist);
    let ji = plan_ordered(j, i, trips, dist);
    if ji.ddr > ij.ddr {
        ji
    } else {
        ij
    }
}

/// All feasible pairs (DDR ≥ `min_ddr`) as plans, for i < j in index order.
pub fn feasible_pairs<P>(
    trips: &[(P, P)],
    dist: &impl Fn(&P, &P) -> f64,
    min_ddr: f64,
) -> Vec<PairPlan> {
    let mut plans = Vec::new();
    for i in 0..trips.len() {
        for j in i + 1..trips.len() {
            let plan = plan_pair(i, j, trips, dist);
            if plan.ddr.is_finite() && plan.ddr >= min_ddr && plan.ddr > 0.0 {
                plans.push(plan);
            }
        }
    }
    plans
}

/// Maximum-weight pairing (weight = DDR) over the given candidate plans. Returns the chosen plans
/// sorted by their smaller request index.
pub fn max_ddr_pairing(candidates: &[PairPlan]) -> Vec<PairPlan> {
    if candidates.is_empty() {
        return Vec::new();
    }
    let edges: Vec<(usize, usize, i32)> = candidates
        .iter()
        .map(|p| (p.first, p.second, (p.ddr * DDR_WEIGHT_SCALE).round() as i32))
        .collect();
    let mate = mwmatching::Matching::new(edges).solve();
    let mut chosen: Vec<PairPlan> = candidates
        .iter()
        .filter(|p| mate.get(p.first) == Some(&p.second))
        .copied()
        .collect();
    chosen.sort_by_key(|p| p.first.min(p.second));
    chosen
}
