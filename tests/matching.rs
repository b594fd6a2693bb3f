//! Matching: DDR/detour formulas on hand-computed cases, optimality against brute force.

use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use ridematch::matching::pairing::{feasible_pairs, max_ddr_pairing, plan_pair, DDR_WEIGHT_SCALE};
use ridematch::matching::{
    min_cost_assignment, solve_batch, AssignmentError, MatchParams, Mode, PickupCost, Sequence,
};

/// Points on a line; distance = |a − b| (a metric, symmetric).
fn line(a: &f64, b: &f64) -> f64 {
    (a - b).abs()
}

#[test]
fn ddr_case_a_hand_computed() {
    // i: 0 → 10, j: 2 → 12. Best: i first, Oi Oj Di Dj:
    //   DDR_i = 10 / (2 + 8) = 1, DDR_j = 10 / (8 + 2) = 1 → DDR = 1, no detour.
    let trips = [(0.0, 10.0), (2.0, 12.0)];
    let p = plan_pair(0, 1, &trips, &line);
    assert_eq!(
        (p.first, p.second, p.sequence),
        (0, 1, Sequence::FirstDroppedFirst)
    );
    assert_eq!(p.ddr, 1.0);
    assert_eq!(p.detour_m, [0.0, 0.0]);
    assert_eq!(p.between_pickups_m, 2.0);
}

#[test]
fn ddr_case_b_hand_computed() {
    // i: 0 → 10 and j: 3 → 5 (j nested inside i). Case (b) i first: Oi Oj Dj Di = 3 + 2 + 5 = 10,
    // DDR = 10/10 = 1 with j riding direct. Case (a) would give min(10/(3+2), 2/(2+5)) < 1.
    let trips = [(0.0, 10.0), (3.0, 5.0)];
    let p = plan_pair(0, 1, &trips, &line);
    assert_eq!(
        (p.first, p.second, p.sequence),
        (0, 1, Sequence::SecondDroppedFirst)
    );
    assert_eq!(p.ddr, 1.0);
    assert_eq!(p.detour_m, [0.0, 0.0]);
}

#[test]
fn ddr_with_real_detours_hand_computed() {
    // A 2-D Manhattan metric. i: (0,0) → (10,0); j: (0,4) → (10,4).
    let d = |a: &(f64, f64), b: &(f64, f64)| (a.0 - b.0).abs() + (a.1 - b.1).abs();
    let trips = [((0.0, 0.0), (10.0, 0.0)), ((0.0, 4.0), (10.0, 4.0))];
    let p = plan_pair(0, 1, &trips, &d);
    // Case (a), i first: d(Oi,Oj,Di) = 4 + 14 = 18 → 10/18; d(Oj,Di,Dj) = 14 + 4 = 18 → 10/18.
    // Case (b), i first: d(Oi,Oj,Dj,Di) = 4 + 10 + 4 = 18 → 10/18. All equal 5/9: keeps (a), i first.
    assert_eq!((p.first, p.sequence), (0, Sequence::FirstDroppedFirst));
    assert!((p.ddr - 10.0 / 18.0).abs() < 1e-12);
    assert_eq!(p.detour_m, [8.0, 8.0]);
    // With min_ddr above 5/9 the pair is infeasible.
    assert!(feasible_pairs(&trips, &d, 0.6).is_empty());
    assert_eq!(feasible_pairs(&trips, &d, 0.5).len(), 1);
}

#[test]
fn ddr_prefers_the_better_pickup_order() {
    // j: 0 → 10 lies "before" i: 3 → 5; only j-first case (b) avoids detours.
    let trips = [(3.0, 5.0), (0.0, 10.0)];
    let p = plan_pair(0, 1, &trips, &line);
    assert_eq!(
        (p.first, p.second, p.sequence),
        (1, 0, Sequence::SecondDroppedFirst)
    );
    assert_eq!(p.ddr, 1.0);
}

fn brute_force_assignment(rows: usize, cols: usize, cost: &[f64]) -> f64 {
    // Minimum over all injective maps of the smaller side into the larger.
    fn rec(
        k: usize,
        small: usize,
        large: usize,
        used: &mut Vec<bool>,
        c: &dyn Fn(usize, usize) -> f64,
    ) -> f64 {
        if k == small {
            return 0.0;
        }
        let mut best = f64::INFINITY;
        for j in 0..large {
            if !used[j] {
                used[j] = true;
                best = best.min(c(k, j) + rec(k + 1, small, large, used, c));
                used[j] = false;
            }
        }
        best
    }
    if rows <= cols {
        rec(0, rows, cols, &mut vec![false; cols], &|i, j| {
            cost[i * cols + j]
        })
    } else {
        rec(0, cols, rows, &mut vec![false; rows], &|j, i| {
            cost[i * cols + j]
        })
    }
}

#[test]
fn assignment_is_optimal_against_brute_force() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
    for trial in 0..400 {
        let rows = rng.random_range(1..=6);
        let cols = rng.random_range(1..=6);
        // Small integer costs force many ties, the hard case for tie handling.
        let cost: Vec<f64> = (0..rows * cols)
            .map(|_| {
                if trial % 2 == 0 {
                    rng.random_range(0..5) as f64
                } else {
                    rng.random_range(0.0..1000.0)
                }
            })
            .collect();
        let pairs = min_cost_assignment(rows, cols, &cost).unwrap();
        assert_eq!(pairs.len(), rows.min(cols), "maximum cardinality");
        let mut seen_r = std::collections::HashSet::new();
        let mut seen_c = std::collections::HashSet::new();
        for &(r, c) in &pairs {
            assert!(
                seen_r.insert(r) && seen_c.insert(c),
                "each side used at most once"
            );
        }
        let total: f64 = pairs.iter().map(|&(r, c)| cost[r * cols + c]).sum();
        let best = brute_force_assignment(rows, cols, &cost);
        assert!(
            (total - best).abs() < 1e-9,
            "trial {trial}: {rows}×{cols} got {total}, optimum {best}"
        );
    }
}

#[test]
fn assignment_agrees_with_pathfinding_kuhn_munkres_on_larger_instances() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(2);
    for _ in 0..30 {
        let rows = rng.random_range(1..=40);
        let cols = rng.random_range(rows..=60);
        let cost: Vec<i64> = (0..rows * cols)
            .map(|_| rng.random_range(0..10_000))
            .collect();
        let as_f64: Vec<f64> = cost.iter().map(|&c| c as f64).collect();
        let ours: f64 = min_cost_assignment(rows, cols, &as_f64)
            .unwrap()
            .iter()
            .map(|&(r, c)| as_f64[r * cols + c])
            .sum();
        let neg =
            pathfinding::matrix::Matrix::from_vec(rows, cols, cost.iter().map(|c| -c).collect())
                .unwrap();
        let (theirs, _) = pathfinding::kuhn_munkres::kuhn_munkres(&neg);
        assert_eq!(ours, -theirs as f64);
    }
}

#[test]
fn assignment_rejects_non_finite_costs_and_bad_shapes() {
    assert!(matches!(
        min_cost_assignment(1, 2, &[1.0, f64::NAN]),
        Err(AssignmentError::NotFinite { row: 0, col: 1, .. })
    ));
    assert!(matches!(
        min_cost_assignment(1, 1, &[f64::INFINITY]),
        Err(AssignmentError::NotFinite { .. })
    ));
    assert!(matches!(
        min_cost_assignment(2, 2, &[1.0]),
        Err(AssignmentError::Shape { .. })
    ));
    assert_eq!(min_cost_assignment(0, 3, &[]).unwrap(), vec![]);
}

/// All matchings of a general graph on `n` vertices, maximum total integer weight.
fn brute_force_pairing(n: usize, w: &dyn Fn(usize, usize) -> Option<i64>) -> i64 {
    fn rec(free: &mut Vec<bool>, w: &dyn Fn(usize, usize) -> Option<i64>) -> i64 {
        let Some(i) = free.iter().position(|&f| f) else {
            return 0;
        };
        free[i] = false;
        let mut best = rec(free, w); // i stays single
        for j in i + 1..free.len() {
            if free[j] {
                if let Some(wij) = w(i, j) {
                    free[j] = false;
                    best = best.max(wij + rec(free, w));
                    free[j] = true;
                }
            }
        }
        free[i] = true;
        best
    }
    rec(&mut vec![true; n], w)
}

#[test]
fn pairing_is_optimal_against_brute_force() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
    let d = |a: &(f64, f64), b: &(f64, f64)| ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt();
    for trial in 0..300 {
        let n = rng.random_range(2..=9);
        let trips: Vec<((f64, f64), (f64, f64))> = (0..n)
            .map(|_| {
                let o = (rng.random_range(0.0..10.0), rng.random_range(0.0..10.0));
                let dd = (rng.random_range(0.0..10.0), rng.random_range(0.0..10.0));
                (o, dd)
            })
            .collect();
        let min_ddr = [0.0, 0.5, 0.7][trial % 3];
        let candidates = feasible_pairs(&trips, &d, min_ddr);
        let chosen = max_ddr_pairing(&candidates);
        let weight = |p: &ridematch::matching::PairPlan| (p.ddr * DDR_WEIGHT_SCALE).round() as i64;
        let got: i64 = chosen.iter().map(weight).sum();
        let best = brute_force_pairing(n, &|i, j| {
            candidates
                .iter()
                .find(|p| p.first.min(p.second) == i && p.first.max(p.second) == j)
                .map(weight)
        });
        assert_eq!(got, best, "trial {trial}: n = {n}");
        let mut used = std::collections::HashSet::new();
        for p in &chosen {
            assert!(p.ddr >= min_ddr);
            assert!(
                used.insert(p.first) && used.insert(p.second),
                "a request in two pairs"
            );
        }
    }
}

#[test]
fn pooling_batch_dispatches_pairs_and_singles_with_consistent_totals() {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(4);
    let d = |a: &(f64, f64), b: &(f64, f64)| (a.0 - b.0).abs() + (a.1 - b.1).abs();
    for trial in 0..400 {
        let n = rng.random_range(1..=8);
        let m = rng.random_range(0..=6);
        let pt = |rng: &mut Xoshiro256PlusPlus| {
            (rng.random_range(0.0..5000.0), rng.random_range(0.0..5000.0))
        };
        let trips: Vec<_> = (0..n).map(|_| (pt(&mut rng), pt(&mut rng))).collect();
        let drivers: Vec<_> = (0..m).map(|_| pt(&mut rng)).collect();
        let mut params = MatchParams::new(Mode::Pooling);
        let per_rider = trial % 2 == 0;
        params.pickup_cost = if per_rider {
            PickupCost::PerRider
        } else {
            PickupCost::PerVehicle
        };
        let out = solve_batch(&params, &trips, &drivers, d).unwrap();
        // Units = pairs + singles; dispatches = min(units, drivers).
        let units = out.pairs.len() + (n - 2 * out.pairs.len());
        assert_eq!(out.dispatches.len(), units.min(m));
        let dispatched: usize = out.dispatches.iter().map(|d| d.riders.len()).sum();
        assert_eq!(dispatched + out.unassigned_requests.len(), n);
        // f_pick = Σ every rider's drive to pickup (per rider) or Σ drive to the first pickup
        // (per vehicle); the optimum over units × drivers (brute force).
        let f_pick: f64 = out
            .dispatches
            .iter()
            .map(|d| {
                if per_rider {
                    d.riders.iter().map(|r| r.to_pickup_m).sum()
                } else {
                    d.riders[0].to_pickup_m
                }
            })
            .sum::<f64>()
            / params.speed_mps;
        assert!(
            (f_pick - out.f_pick_s).abs() < 1e-6,
            "{f_pick} vs {}",
            out.f_pick_s
        );
        // (first request, extra metres of the second rider's wait) per unit.
        let mut unit_first: Vec<(usize, Option<f64>)> = out
            .pairs
            .iter()
            .map(|p| (p.first, Some(p.between_pickups_m)))
            .collect();
        let paired: std::collections::HashSet<usize> =
            out.pairs.iter().flat_map(|p| [p.first, p.second]).collect();
        unit_first.extend((0..n).filter(|r| !paired.contains(r)).map(|r| (r, None)));
        if m > 0 {
            let cost: Vec<f64> = unit_first
                .iter()
                .flat_map(|&u| drivers.iter().map(move |dr| (u, dr)))
                .map(|((u, between), dr)| {
                    let to_first = d(dr, &trips[u].0);
                    match between {
                        Some(b) if per_rider => (2.0 * to_first + b) / params.speed_mps,
                        _ => to_first / params.speed_mps,
                    }
                })
                .collect();
            let best = brute_force_assignment(unit_first.len(), m, &cost);
            assert!(
                (best - out.f_pick_s).abs() < 1e-6,
                "f_pick {} vs optimum {best}",
                out.f_pick_s
            );
        }
        let f_detour: f64 = out
            .dispatches
            .iter()
            .flat_map(|d| &d.riders)
            .map(|r| r.detour_m)
            .sum::<f64>()
            / params.speed_mps;
        assert!((f_detour - out.f_detour_s).abs() < 1e-9);
    }
}

#[test]
fn hailing_batch_serves_min_of_requests_and_drivers() {
    let trips = [(0.0, 5.0), (10.0, 20.0), (30.0, 31.0)];
    let out = solve_batch(&MatchParams::new(Mode::Hailing), &trips, &[9.0, 29.0], line).unwrap();
    // Optimal: driver 9 → request at 10 (1 m), driver 29 → request at 30 (1 m).
    assert_eq!(out.dispatches.len(), 2);
    assert_eq!(out.unassigned_requests, vec![0]);
    assert!((out.f_pick_s - 2.0 / (40.0 / 3.6)).abs() < 1e-12);
    assert!(out.pairs.is_empty() && out.f_detour_s == 0.0);
}
