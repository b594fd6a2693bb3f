//! The exogenous streams of one episode: ride requests and drivers becoming idle.
//!
//! Requests: every tick, every zone draws Poisson(λ(zone, bin) · demand_scale · 1 s) new requests;
//! each draws its destination zone from P(dest | origin, bin) and its origin and destination road
//! nodes uniformly among the zone's nodes (a destination node equal to the origin is redrawn, up to
//! 64 times). Drivers: every tick, every zone draws Poisson(supply(zone, bin) · supply_scale · 1 s)
//! drivers becoming idle at a uniform node of the zone.
//!
//! Both streams are drawn up front from the seed, with separate RNG streams for requests and
//! drivers, so an episode's demand does not depend on the policy (common random numbers) and
//! changing `supply_scale` leaves the requests unchanged.

use crate::city::{NodeId, RoadNetwork};
use crate::data::{CityData, ZoneId, BINS_PER_DAY, BIN_SECONDS, WEEKDAYS};
use anyhow::{ensure, Context, Result};
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, Poisson, weighted::WeightedAliasIndex};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// When and how much: the scenario an episode is drawn from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScenarioConfig {
    /// 0 = Monday … 4 = Friday.
    pub weekday: u8,
    /// Episode start, seconds after midnight (default 08:30).
    pub start_s: u32,
    /// Episode length in 1-second ticks (default 600).
    pub duration_s: u32,
    /// Multiplies every request rate (1 = early-2022 level).
    pub demand_scale: f64,
    /// Multiplies every idle-driver rate (1 = drivers become idle where and when trips end).
    pub supply_scale: f64,
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        ScenarioConfig { weekday: 2, start_s: 8 * 3600 + 30 * 60, duration_s: 600, demand_scale: 1.0, supply_scale: 1.0 }
    }
}

impl ScenarioConfig {
    pub fn validate(&self) -> Result<()> {
        ensure!((self.weekday as usize) < WEEKDAYS, "weekday must be 0 (Mon) … 4 (Fri), got {}", self.weekday);
        ensure!(self.start_s < 86_400, "start must be within the day");
        ensure!(self.duration_s > 0, "duration must be positive");
        ensure!(self.demand_scale.is_finite() && self.demand_scale >= 0.0, "demand scale must be finite and ≥ 0");
        ensure!(self.supply_scale.is_finite() && self.supply_scale >= 0.0, "supply scale must be finite and ≥ 0");
        Ok(())
    }

    /// 15-minute bin (of the weekday, wrapping past midnight) that tick `t` falls in.
    pub fn bin_of_tick(&self, t: u32) -> usize {
        ((self.start_s + t) / BIN_SECONDS) as usize % BINS_PER_DAY
    }
}

/// A ride request as generated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RequestSpec {
    pub id: u64,
    /// Tick of the request.
    pub t: u32,
    pub origin: NodeId,
    pub destination: NodeId,
}

/// A driver becoming idle (joining the pool) at tick `t`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct DriverSpec {
    pub id: u64,
    pub t: u32,
    pub node: NodeId,
}

/// Everything exogenous about one episode, sorted by tick then id.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Scenario {
    pub duration_s: u32,
    pub requests: Vec<RequestSpec>,
    pub drivers: Vec<DriverSpec>,
}

/// Rates of one bin, ready to sample.
struct BinModel {
    /// Zones with positive request rate, in zone order.
    demand: Vec<ZoneRate>,
    /// Zones with positive idle-driver rate, in zone order.
    supply: Vec<ZoneRate>,
    /// Destination zones and their alias table per origin zone.
    destinations: HashMap<ZoneId, (Vec<ZoneId>, WeightedAliasIndex<f64>)>,
}

/// The demand/supply model of one scenario, built once and sampled per seed.
pub struct DemandModel {
    config: ScenarioConfig,
    bins: HashMap<usize, BinModel>,
}

/// Arrivals per tick in one zone.
struct ZoneRate {
    zone: ZoneId,
    lambda: f64,
    poisson: Poisson<f64>,
}

fn rate_per_tick(zone: ZoneId, rate_per_hour: f64, scale: f64) -> Result<Option<ZoneRate>> {
    let lambda = rate_per_hour * scale / 3600.0;
    if lambda <= 0.0 {
        return Ok(None);
    }
    Ok(Some(ZoneRate { zone, lambda, poisson: Poisson::new(lambda).context("invalid Poisson rate")? }))
}

impl DemandModel {
    pub fn new(data: &CityData, config: ScenarioConfig) -> Result<Self> {
        config.validate()?;
        let w = config.weekday;
        let mut bins = HashMap::new();
        for t in 0..config.duration_s {
            let bin = config.bin_of_tick(t);
            if bins.contains_key(&bin) {
                continue;
            }
            let b = bin as u8;
            let mut demand = Vec::new();
            for r in data.demand.iter().filter(|r| r.weekday == w && r.bin == b) {
                if let Some(z) = rate_per_tick(r.zone, r.requests_per_hour, config.demand_scale)? {
                    demand.push(z);
                }
            }
            let mut supply = Vec::new();
            for r in data.supply.iter().filter(|r| r.weekday == w && r.bin == b) {
                if let Some(z) = rate_per_tick(r.zone, r.idle_drivers_per_hour, config.supply_scale)? {
                    supply.push(z);
                }
            }
            demand.sort_by_key(|d| d.zone);
            supply.sort_by_key(|d| d.zone);
            let mut by_origin: HashMap<ZoneId, (Vec<ZoneId>, Vec<f64>)> = HashMap::new();
            for c in data.destinations.iter().filter(|c| c.weekday == w && c.bin == b && c.trips_2018 > 0) {
                let e = by_origin.entry(c.origin).or_default();
                e.0.push(c.dest);
                e.1.push(c.trips_2018 as f64);
            }
            let mut destinations = HashMap::new();
            for (origin, (zones, weights)) in by_origin {
                let alias = WeightedAliasIndex::new(weights).context("destination weights")?;
                destinations.insert(origin, (zones, alias));
            }
            for ZoneRate { zone, .. } in &demand {
                ensure!(destinations.contains_key(zone), "zone {zone} has requests but no destinations in bin {bin}");
            }
            bins.insert(bin, BinModel { demand, supply, destinations });
        }
        Ok(DemandModel { config, bins })
    }

    pub fn config(&self) -> &ScenarioConfig {
        &self.config
    }

    /// Expected requests and idle drivers over the whole episode.
    pub fn expected_counts(&self) -> (f64, f64) {
        let (mut req, mut drv) = (0.0, 0.0);
        for t in 0..self.config.duration_s {
            let bin = &self.bins[&self.config.bin_of_tick(t)];
            req += bin.demand.iter().map(|z| z.lambda).sum::<f64>();
            drv += bin.supply.iter().map(|z| z.lambda).sum::<f64>();
        }
        (req, drv)
    }

    /// Draws one episode's streams. The same seed always gives the same scenario.
    pub fn sample(&self, net: &RoadNetwork, seed: u64) -> Scenario {
        let mut req_rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut drv_rng = Xoshiro256PlusPlus::seed_from_u64(seed ^ 0x9E37_79B9_7F4A_7C15);
        let mut scenario = Scenario { duration_s: self.config.duration_s, ..Default::default() };
        let pick = |rng: &mut Xoshiro256PlusPlus, zone: ZoneId| -> NodeId {
            let nodes = net.nodes_in_zone(zone).expect("validated zone has nodes");
            nodes[rng.random_range(0..nodes.len())]
        };
        for t in 0..self.config.duration_s {
            let bin = &self.bins[&self.config.bin_of_tick(t)];
            for ZoneRate { zone, poisson, .. } in &bin.demand {
                let n = poisson.sample(&mut req_rng) as u64;
                for _ in 0..n {
                    let (dests, alias) = &bin.destinations[zone];
                    let dest_zone = dests[alias.sample(&mut req_rng)];
                    let origin = pick(&mut req_rng, *zone);
                    let mut destination = pick(&mut req_rng, dest_zone);
                    for _ in 0..64 {
                        if destination != origin {
                            break;
                        }
                        destination = pick(&mut req_rng, dest_zone);
                    }
                    let id = scenario.requests.len() as u64 + 1;
                    scenario.requests.push(RequestSpec { id, t, origin, destination });
                }
            }
            for ZoneRate { zone, poisson, .. } in &bin.supply {
                let n = poisson.sample(&mut drv_rng) as u64;
                for _ in 0..n {
                    let id = scenario.drivers.len() as u64 + 1;
                    scenario.drivers.push(DriverSpec { id, t, node: pick(&mut drv_rng, *zone) });
                }
            }
        }
        scenario
    }
}
