//! The generated streams reproduce the calibrated rates (statistically) and are deterministic.

mod common;

use ridematch::data::BIN_SECONDS;
use ridematch::sim::demand::{DemandModel, ScenarioConfig};
use std::collections::HashMap;

const EPISODES: u64 = 300;

fn bin_0830_wed() -> (u8, u8) {
    (2, ((8 * 3600 + 30 * 60) / BIN_SECONDS) as u8)
}

#[test]
fn request_and_driver_counts_match_the_calibrated_poisson_rates() {
    let (data, net) = common::manhattan();
    let config = ScenarioConfig::default();
    let model = DemandModel::new(data, config.clone()).unwrap();
    let (weekday, bin) = bin_0830_wed();
    let hours = config.duration_s as f64 / 3600.0;
    let in_bin = |w: u8, b: u8| w == weekday && b == bin;
    let expected_req: HashMap<u16, f64> = data
        .demand
        .iter()
        .filter(|r| in_bin(r.weekday, r.bin))
        .map(|r| (r.zone, r.requests_per_hour * hours))
        .collect();
    let expected_drv: HashMap<u16, f64> = data
        .supply
        .iter()
        .filter(|r| in_bin(r.weekday, r.bin))
        .map(|r| (r.zone, r.idle_drivers_per_hour * hours))
        .collect();
    let mut req_by_zone: HashMap<u16, f64> = HashMap::new();
    let mut drv_by_zone: HashMap<u16, f64> = HashMap::new();
    let mut totals = Vec::new();
    for seed in 0..EPISODES {
        let s = model.sample(net, seed);
        totals.push(s.requests.len() as f64);
        for r in &s.requests {
            *req_by_zone.entry(net.zone_of(r.origin)).or_default() += 1.0;
        }
        for d in &s.drivers {
            *drv_by_zone.entry(net.zone_of(d.node)).or_default() += 1.0;
        }
    }
    // Episode totals: Poisson with mean Σλ·T, so mean and variance both ≈ Σλ·T.
    let lambda: f64 = expected_req.values().sum();
    let mean = totals.iter().sum::<f64>() / EPISODES as f64;
    let var = totals.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (EPISODES - 1) as f64;
    let z = (mean - lambda) / (lambda / EPISODES as f64).sqrt();
    assert!(
        z.abs() < 4.0,
        "mean requests/episode {mean:.1} vs λT {lambda:.1} (z = {z:.2})"
    );
    assert!(
        (var / lambda - 1.0).abs() < 0.3,
        "Poisson dispersion: var/mean = {:.3}",
        var / lambda
    );
    assert!(
        (1400.0..1800.0).contains(&lambda),
        "≈ 1,600 requests per 10 min at 08:30, got {lambda:.0}"
    );

    // Per zone: Pearson χ² over zones with enough expected counts.
    for (what, expected, observed) in [
        ("requests", &expected_req, &req_by_zone),
        ("drivers", &expected_drv, &drv_by_zone),
    ] {
        let mut chi2 = 0.0;
        let mut dof = 0;
        for (zone, &e) in expected.iter() {
            let e = e * EPISODES as f64;
            if e >= 20.0 {
                let o = observed.get(zone).copied().unwrap_or(0.0);
                chi2 += (o - e).powi(2) / e;
                dof += 1;
            }
        }
        // χ² with ~60 dof: mean 60, sd ≈ 11; 130 is far beyond p = 1e-6.
        assert!(dof > 40, "{what}: only {dof} zones checked");
        assert!(chi2 < 130.0, "{what}: χ² = {chi2:.1} over {dof} zones");
    }
}

#[test]
fn destinations_follow_p_dest_given_origin() {
    let (data, net) = common::manhattan();
    let model = DemandModel::new(data, ScenarioConfig::default()).unwrap();
    let (weekday, bin) = bin_0830_wed();
    // The busiest origin zone at 08:30.
    let origin = data
        .demand
        .iter()
        .filter(|r| r.weekday == weekday && r.bin == bin)
        .max_by(|a, b| a.requests_per_hour.total_cmp(&b.requests_per_hour))
        .unwrap()
        .zone;
    let counts: Vec<_> = data
        .destinations
        .iter()
        .filter(|c| c.weekday == weekday && c.bin == bin && c.origin == origin)
        .collect();
    let total: f64 = counts.iter().map(|c| c.trips_2018 as f64).sum();
    let mut observed: HashMap<u16, f64> = HashMap::new();
    let mut n = 0.0;
    for seed in 0..EPISODES {
        for r in model.sample(net, seed).requests {
            if net.zone_of(r.origin) == origin {
                *observed.entry(net.zone_of(r.destination)).or_default() += 1.0;
                n += 1.0;
            }
        }
    }
    let mut chi2 = 0.0;
    let mut dof = 0;
    for c in &counts {
        let e = n * c.trips_2018 as f64 / total;
        if e >= 20.0 {
            chi2 += (observed.get(&c.dest).copied().unwrap_or(0.0) - e).powi(2) / e;
            dof += 1;
        }
    }
    assert!(dof >= 10, "only {dof} destinations checked");
    assert!(
        chi2 < dof as f64 + 6.0 * (2.0 * dof as f64).sqrt(),
        "χ² = {chi2:.1} over {dof} destinations"
    );
}

#[test]
fn scenarios_are_deterministic_and_demand_does_not_depend_on_supply_scale() {
    let (data, net) = common::manhattan();
    let base = DemandModel::new(data, ScenarioConfig::default()).unwrap();
    let a = base.sample(net, 42);
    assert_eq!(a, base.sample(net, 42));
    assert_ne!(a, base.sample(net, 43));
    assert!(a.requests.iter().all(|r| r.origin != r.destination));
    assert!(a
        .requests
        .windows(2)
        .all(|w| w[0].t <= w[1].t && w[0].id < w[1].id));
    let more_supply = DemandModel::new(
        data,
        ScenarioConfig {
            supply_scale: 2.0,
            ..Default::default()
        },
    )
    .unwrap();
    let b = more_supply.sample(net, 42);
    assert_eq!(
        a.requests, b.requests,
        "common random numbers across supply scales"
    );
    let ratio = b.drivers.len() as f64 / a.drivers.len() as f64;
    assert!(
        (1.6..2.4).contains(&ratio),
        "doubling supply gave ×{ratio:.2} drivers"
    );
}

#[test]
fn scenario_config_rejects_bad_values() {
    let (data, _) = common::manhattan();
    for bad in [
        ScenarioConfig {
            weekday: 5,
            ..Default::default()
        },
        ScenarioConfig {
            duration_s: 0,
            ..Default::default()
        },
        ScenarioConfig {
            demand_scale: f64::NAN,
            ..Default::default()
        },
        ScenarioConfig {
            supply_scale: -1.0,
            ..Default::default()
        },
        ScenarioConfig {
            start_s: 90_000,
            ..Default::default()
        },
    ] {
        assert!(
            DemandModel::new(data, bad.clone()).is_err(),
            "{bad:?} accepted"
        );
    }
}
