//! The exogenous streams of one episode: ride requests and drivers becoming idle.
//!
//! Requests: every tick, every zone draws Poisson(λ(zone, t) · demand_scale · shock · 1 s) new
//! requests; each draws its destination zone from P(dest | origin, bin) and its origin and
//! destination road nodes uniformly among the zone's nodes (a destination node equal to the origin
//! is redrawn, up to 64 times). Drivers: every tick, every zone draws
//! Poisson(supply(zone, t) · supply_scale · 1 s) drivers becoming idle at a uniform node of the zone.
//!
//! λ(zone, t) comes from the calibrated 15-minute bins ([`RateShape`]): either the rate of the bin
//! that contains the tick (`step`, the paper's setting: constant within a bin, jumping at bin
//! edges) or the piecewise-linear interpolation between the bins' centres (`interpolated`: rates
//! change smoothly within and across bins). Destinations always come from the bin that contains the
//! tick (or, if that bin has no trips from the zone, the nearest one that does).
//!
//! ## Timeline of an episode
//! World tick 0 is `warmup_s` seconds before the scored window starts at `start_s` (time of day);
//! the scored window is ticks `warmup_s .. warmup_s + duration_s`; with `drain`, arrivals go on
//! after it until every request of the window has ended (at most `cancel_after_s` more ticks).
//!
//! Both streams are drawn up front from the seed, with separate RNG streams for requests and
//! drivers, so an episode's demand does not depend on the policy (common random numbers) and
//! changing `supply_scale` leaves the requests unchanged.

use crate::data::{CityData, ZoneId, BINS_PER_DAY, BIN_SECONDS, WEEKDAYS};
use crate::sim::city::{NodeId, RoadNetwork};
use anyhow::{bail, ensure, Context, Result};
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use rand_distr::{weighted::WeightedAliasIndex, Distribution, Poisson};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};

const DAY_S: u32 = 86_400;

choices! {
    /// How request and idle-driver rates vary within an episode.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "lowercase")]
    pub enum RateShape {
        /// The rate of the 15-minute bin that contains the tick (the paper's setting).
        Step = "step",
        /// Linear between the centres of consecutive bins.
        Interpolated = "interpolated",
    }
    default = Step;
}

/// A demand shock: requests from `zones` arrive `multiplier` times as often during
/// `start_s .. start_s + length_s` (seconds from the start of the scored window).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Shock {
    pub zones: Vec<ZoneId>,
    pub start_s: u32,
    pub length_s: u32,
    pub multiplier: f64,
}

/// The conditions of one episode, fully resolved (what a scenario file draws per episode, and what
/// the `/ride/episode` message and a bag carry).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScenarioConfig {
    /// 0 = Monday … 4 = Friday.
    pub weekday: u8,
    /// Start of the scored window, seconds after midnight (default 08:30).
    pub start_s: u32,
    /// Length of the scored window in 1-second ticks (default 600).
    pub duration_s: u32,
    /// Multiplies every request rate (1 = early-2022 level).
    pub demand_scale: f64,
    /// Multiplies every idle-driver rate (1 = drivers become idle where and when trips end).
    pub supply_scale: f64,
    /// Seconds the world runs before the scored window (under the scenario's warm-up policy).
    #[serde(default)]
    pub warmup_s: u32,
    /// Follow the window's requests after it until each is served or cancelled.
    #[serde(default)]
    pub drain: bool,
    #[serde(default)]
    pub rates: RateShape,
    #[serde(default)]
    pub shocks: Vec<Shock>,
    /// Added to a cancelled request's wait in the drained metric, seconds.
    #[serde(default)]
    pub cancel_penalty_s: f64,
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        ScenarioConfig {
            weekday: 2,
            start_s: 8 * 3600 + 30 * 60,
            duration_s: 600,
            demand_scale: 1.0,
            supply_scale: 1.0,
            warmup_s: 0,
            drain: false,
            rates: RateShape::Step,
            shocks: Vec::new(),
            cancel_penalty_s: 0.0,
        }
    }
}

impl RateShape {
    pub fn as_str(self) -> &'static str {
        match self {
            RateShape::Step => "step",
            RateShape::Interpolated => "interpolated",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "step" | "" => Some(RateShape::Step),
            "interpolated" => Some(RateShape::Interpolated),
            _ => None,
        }
    }
}

impl ScenarioConfig {
    pub fn validate(&self) -> Result<()> {
        ensure!(
            (self.weekday as usize) < WEEKDAYS,
            "weekday must be 0 (Mon) … 4 (Fri), got {}",
            self.weekday
        );
        ensure!(self.start_s < DAY_S, "start must be within the day");
        ensure!(self.duration_s > 0, "duration must be positive");
        ensure!(self.warmup_s <= DAY_S, "warm-up must be at most a day");
        ensure!(
            self.demand_scale.is_finite() && self.demand_scale >= 0.0,
            "demand scale must be finite and ≥ 0"
        );
        ensure!(
            self.supply_scale.is_finite() && self.supply_scale >= 0.0,
            "supply scale must be finite and ≥ 0"
        );
        ensure!(
            self.cancel_penalty_s.is_finite() && self.cancel_penalty_s >= 0.0,
            "cancel penalty must be finite and ≥ 0"
        );
        for s in &self.shocks {
            ensure!(
                s.multiplier.is_finite() && s.multiplier >= 0.0,
                "shock multiplier must be finite and ≥ 0"
            );
            ensure!(!s.zones.is_empty(), "a shock needs at least one zone");
        }
        Ok(())
    }

    /// Time of day (seconds after midnight, wrapping) at world tick `t`.
    pub fn time_of_day(&self, t: u32) -> u32 {
        ((self.start_s as u64 + DAY_S as u64 * 2 - self.warmup_s as u64 + t as u64) % DAY_S as u64)
            as u32
    }

    /// 15-minute bin (of the weekday, wrapping past midnight) that world tick `t` falls in.
    pub fn bin_of_tick(&self, t: u32) -> usize {
        (self.time_of_day(t) / BIN_SECONDS) as usize % BINS_PER_DAY
    }

    /// First world tick after the scored window.
    pub fn window_end(&self) -> u32 {
        self.warmup_s + self.duration_s
    }

    /// Demand multiplier of `zone` at world tick `t` from the shocks (1 when none applies).
    fn shock_multiplier(&self, zone: ZoneId, t: u32) -> Option<f64> {
        let rel = t.checked_sub(self.warmup_s)?;
        let mut m = None;
        for s in &self.shocks {
            if (s.start_s..s.start_s.saturating_add(s.length_s)).contains(&rel)
                && s.zones.contains(&zone)
            {
                *m.get_or_insert(1.0) *= s.multiplier;
            }
        }
        m
    }
}

/// A ride request as generated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RequestSpec {
    pub id: u64,
    /// World tick of the request.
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

/// Everything exogenous about one episode, sorted by tick then id, with its timeline.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Scenario {
    /// Length of the scored window, ticks.
    pub duration_s: u32,
    /// Time of day at the scored window's start, seconds after midnight.
    #[serde(default)]
    pub start_s: u32,
    /// Ticks before the scored window (not scored, decided by the warm-up policy).
    #[serde(default)]
    pub warmup_s: u32,
    /// Keep running after the window until every scored request has ended.
    #[serde(default)]
    pub drain: bool,
    /// Added to a cancelled request's wait in the drained metric, seconds.
    #[serde(default)]
    pub cancel_penalty_s: f64,
    pub requests: Vec<RequestSpec>,
    pub drivers: Vec<DriverSpec>,
}

impl Scenario {
    /// First world tick after the scored window.
    pub fn window_end(&self) -> u32 {
        self.warmup_s + self.duration_s
    }

    /// Whether a request at world tick `t` is scored.
    pub fn in_window(&self, t: u32) -> bool {
        (self.warmup_s..self.window_end()).contains(&t)
    }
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
    Ok(Some(ZoneRate {
        zone,
        lambda,
        poisson: Poisson::new(lambda).context("invalid Poisson rate")?,
    }))
}

/// Destination zones and their alias table, per origin zone, of one (weekday, bin).
type Destinations = HashMap<ZoneId, (Vec<ZoneId>, WeightedAliasIndex<f64>)>;

/// Per-hour rates of every zone in every bin of one weekday.
#[derive(Clone)]
struct WeekdayRates {
    /// (zone, rate of each of the 96 bins), in zone order; zones with a positive rate somewhere.
    demand: Vec<(ZoneId, [f64; BINS_PER_DAY])>,
    supply: Vec<(ZoneId, [f64; BINS_PER_DAY])>,
    destinations: Vec<Destinations>,
}

/// The calibrated demand/supply model: samples the streams of any [`ScenarioConfig`].
#[derive(Clone)]
pub struct DemandModel {
    /// The configuration of [`DemandModel::sample`] (the model's default episode).
    config: ScenarioConfig,
    weekdays: BTreeMap<u8, WeekdayRates>,
}

fn rate_table<'a>(
    rows: impl Iterator<Item = (ZoneId, u8, f64)> + 'a,
) -> Vec<(ZoneId, [f64; BINS_PER_DAY])> {
    let mut by_zone: BTreeMap<ZoneId, [f64; BINS_PER_DAY]> = BTreeMap::new();
    for (zone, bin, rate) in rows {
        by_zone.entry(zone).or_insert([0.0; BINS_PER_DAY])[bin as usize % BINS_PER_DAY] = rate;
    }
    by_zone
        .into_iter()
        .filter(|(_, r)| r.iter().any(|&x| x > 0.0))
        .collect()
}

impl WeekdayRates {
    fn new(data: &CityData, w: u8) -> Result<Self> {
        let demand = rate_table(
            data.demand
                .iter()
                .filter(|r| r.weekday == w)
                .map(|r| (r.zone, r.bin, r.requests_per_hour)),
        );
        let supply = rate_table(
            data.supply
                .iter()
                .filter(|r| r.weekday == w)
                .map(|r| (r.zone, r.bin, r.idle_drivers_per_hour)),
        );
        // Per bin: origin zone → (destination zones, trip counts).
        type Counts = HashMap<ZoneId, (Vec<ZoneId>, Vec<f64>)>;
        let mut by_bin: Vec<Counts> = (0..BINS_PER_DAY).map(|_| HashMap::new()).collect();
        for c in data
            .destinations
            .iter()
            .filter(|c| c.weekday == w && c.trips_2018 > 0)
        {
            let e = by_bin[c.bin as usize % BINS_PER_DAY]
                .entry(c.origin)
                .or_default();
            e.0.push(c.dest);
            e.1.push(c.trips_2018 as f64);
        }
        let mut destinations = Vec::with_capacity(BINS_PER_DAY);
        for (bin, origins) in by_bin.into_iter().enumerate() {
            let mut table = HashMap::new();
            for (origin, (zones, weights)) in origins {
                let alias = WeightedAliasIndex::new(weights)
                    .with_context(|| format!("destination weights of zone {origin}, bin {bin}"))?;
                table.insert(origin, (zones, alias));
            }
            destinations.push(table);
        }
        Ok(WeekdayRates {
            demand,
            supply,
            destinations,
        })
    }

    /// The destination table of `zone` for `bin`, or of the nearest bin that has one.
    fn destinations(
        &self,
        zone: ZoneId,
        bin: usize,
    ) -> Option<&(Vec<ZoneId>, WeightedAliasIndex<f64>)> {
        (0..=BINS_PER_DAY / 2).find_map(|d| {
            let (later, earlier) = (
                (bin + d) % BINS_PER_DAY,
                (bin + BINS_PER_DAY - d) % BINS_PER_DAY,
            );
            self.destinations[later]
                .get(&zone)
                .or_else(|| self.destinations[earlier].get(&zone))
        })
    }
}

/// Rate of a zone at time of day `tod` (seconds), per hour.
fn rate_at(rates: &[f64; BINS_PER_DAY], shape: RateShape, tod: u32) -> f64 {
    let bin = (tod / BIN_SECONDS) as usize % BINS_PER_DAY;
    match shape {
        RateShape::Step => rates[bin],
        RateShape::Interpolated => {
            // Bin b's rate holds at its centre; linear in between (the tick's midpoint).
            let x = (tod as f64 + 0.5) / BIN_SECONDS as f64 - 0.5;
            let lo = x.floor();
            let frac = x - lo;
            let b0 = (lo as i64).rem_euclid(BINS_PER_DAY as i64) as usize;
            let b1 = (b0 + 1) % BINS_PER_DAY;
            rates[b0] + (rates[b1] - rates[b0]) * frac
        }
    }
}

impl DemandModel {
    /// The model for `config`'s weekday (and [`DemandModel::sample`] draws `config`'s episodes).
    pub fn new(data: &CityData, config: ScenarioConfig) -> Result<Self> {
        Self::for_weekdays(data, &[config.weekday], config)
    }

    /// The model for every weekday in `weekdays`; `config` is the default episode of [`DemandModel::sample`].
    pub fn for_weekdays(data: &CityData, weekdays: &[u8], config: ScenarioConfig) -> Result<Self> {
        config.validate()?;
        let mut model = BTreeMap::new();
        for &w in weekdays.iter().chain([&config.weekday]) {
            ensure!(
                (w as usize) < WEEKDAYS,
                "weekday must be 0 (Mon) … 4 (Fri), got {w}"
            );
            if let std::collections::btree_map::Entry::Vacant(e) = model.entry(w) {
                e.insert(WeekdayRates::new(data, w)?);
            }
        }
        for s in &config.shocks {
            for z in &s.zones {
                ensure!(
                    data.zone_index(*z).is_some(),
                    "shock zone {z} is not a zone of the data"
                );
            }
        }
        Ok(DemandModel {
            config,
            weekdays: model,
        })
    }

    pub fn config(&self) -> &ScenarioConfig {
        &self.config
    }

    fn weekday(&self, config: &ScenarioConfig) -> Result<&WeekdayRates> {
        match self.weekdays.get(&config.weekday) {
            Some(w) => Ok(w),
            None => bail!(
                "the demand model was not built for weekday {}",
                config.weekday
            ),
        }
    }

    /// Expected requests and idle drivers over the scored window of `config`.
    pub fn expected_counts_of(&self, config: &ScenarioConfig) -> Result<(f64, f64)> {
        let w = self.weekday(config)?;
        let (mut req, mut drv) = (0.0, 0.0);
        for t in config.warmup_s..config.window_end() {
            let tod = config.time_of_day(t);
            // Summed per tick, then over ticks: the order the step-rate totals were always added in.
            req += w
                .demand
                .iter()
                .map(|(zone, r)| {
                    rate_at(r, config.rates, tod) * config.demand_scale / 3600.0
                        * config.shock_multiplier(*zone, t).unwrap_or(1.0)
                })
                .sum::<f64>();
            drv += w
                .supply
                .iter()
                .map(|(_, r)| rate_at(r, config.rates, tod) * config.supply_scale / 3600.0)
                .sum::<f64>();
        }
        Ok((req, drv))
    }

    /// Draws the streams of the model's default episode over its scored window.
    pub fn sample(&self, net: &RoadNetwork, seed: u64) -> Scenario {
        self.sample_config(net, &self.config, self.config.window_end(), seed)
            .expect("the default weekday is loaded")
    }

    /// Draws one episode's streams for `config` over world ticks `0 .. ticks`. The same seed
    /// always gives the same scenario, and a longer `ticks` only appends.
    pub fn sample_config(
        &self,
        net: &RoadNetwork,
        config: &ScenarioConfig,
        ticks: u32,
        seed: u64,
    ) -> Result<Scenario> {
        config.validate()?;
        let w = self.weekday(config)?;
        let mut req_rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut drv_rng = Xoshiro256PlusPlus::seed_from_u64(seed ^ 0x9E37_79B9_7F4A_7C15);
        let mut scenario = Scenario {
            duration_s: config.duration_s,
            start_s: config.start_s,
            warmup_s: config.warmup_s,
            drain: config.drain,
            cancel_penalty_s: config.cancel_penalty_s,
            ..Default::default()
        };
        let pick = |rng: &mut Xoshiro256PlusPlus, zone: ZoneId| -> NodeId {
            let nodes = net.nodes_in_zone(zone).expect("validated zone has nodes");
            nodes[rng.random_range(0..nodes.len())]
        };
        // Step rates: one set of Poisson laws per bin, built once (as constant rates allow).
        let mut step_cache: HashMap<usize, (Vec<ZoneRate>, Vec<ZoneRate>)> = HashMap::new();
        let laws = |rates: &[(ZoneId, [f64; BINS_PER_DAY])],
                    scale: f64,
                    tod: u32|
         -> Result<Vec<ZoneRate>> {
            let mut out = Vec::new();
            for (zone, r) in rates {
                if let Some(z) = rate_per_tick(*zone, rate_at(r, config.rates, tod), scale)? {
                    out.push(z);
                }
            }
            Ok(out)
        };
        for t in 0..ticks {
            let tod = config.time_of_day(t);
            let bin = (tod / BIN_SECONDS) as usize % BINS_PER_DAY;
            let fresh;
            let (demand, supply) = match config.rates {
                RateShape::Step => {
                    if let std::collections::hash_map::Entry::Vacant(e) = step_cache.entry(bin) {
                        e.insert((
                            laws(&w.demand, config.demand_scale, tod)?,
                            laws(&w.supply, config.supply_scale, tod)?,
                        ));
                    }
                    let (d, s) = &step_cache[&bin];
                    (d, s)
                }
                RateShape::Interpolated => {
                    fresh = (
                        laws(&w.demand, config.demand_scale, tod)?,
                        laws(&w.supply, config.supply_scale, tod)?,
                    );
                    (&fresh.0, &fresh.1)
                }
            };
            for ZoneRate {
                zone,
                lambda,
                poisson,
            } in demand
            {
                let n = match config.shock_multiplier(*zone, t) {
                    None => poisson.sample(&mut req_rng) as u64,
                    Some(m) if lambda * m > 0.0 => Poisson::new(lambda * m)
                        .context("invalid shock rate")?
                        .sample(&mut req_rng)
                        as u64,
                    Some(_) => 0,
                };
                for _ in 0..n {
                    let (dests, alias) = w
                        .destinations(*zone, bin)
                        .with_context(|| format!("zone {zone} has no destinations"))?;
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
                    scenario.requests.push(RequestSpec {
                        id,
                        t,
                        origin,
                        destination,
                    });
                }
            }
            for ZoneRate { zone, poisson, .. } in supply {
                let n = poisson.sample(&mut drv_rng) as u64;
                for _ in 0..n {
                    let id = scenario.drivers.len() as u64 + 1;
                    scenario.drivers.push(DriverSpec {
                        id,
                        t,
                        node: pick(&mut drv_rng, *zone),
                    });
                }
            }
        }
        Ok(scenario)
    }
}
