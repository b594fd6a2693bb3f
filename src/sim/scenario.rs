//! Scenarios: distributions of episodes, one TOML file each under `data/scenarios/`, and the seeding
//! that turns an episode index into one fully resolved episode.
//!
//! A scenario file says *which* episodes a run is made of: weekdays, when the scored window starts
//! (fixed, a list, or a range sampled per episode), how long it is, the warm-up before it, whether
//! the window's requests are followed until they end (drain), demand and supply scales (fixed or
//! sampled), whether rates step at the 15-minute bins or are interpolated, demand shocks, and the
//! world rules (pairing threshold, cancellation, driver patience, fleet, speed, pickup cost).
//! Every field is documented in `data/scenarios/README.md`; unknown fields are errors.
//!
//! Episode `i` of a run with base seed `s` is [`episode_seed`]`(purpose, s, i)`; from that one seed
//! [`ScenarioSpec::resolve`] draws the episode's conditions ([`ScenarioConfig`]) from a stream of
//! its own, and [`DemandModel::sample_config`] the requests and drivers, so every policy of a
//! comparison runs on exactly the same episodes (common random numbers).

use crate::data::{CityData, ZoneId};
use crate::matching::{MatchParams, Mode, PickupCost, DEFAULT_MIN_DDR, DEFAULT_SPEED_KMH};
use crate::policy::baseline::Baseline;
use crate::policy::features::{Features, ObsScales};
use crate::sim::city::RoadNetwork;
use crate::sim::demand::{DemandModel, RateShape, Scenario, ScenarioConfig, Shock};
use crate::sim::world::{ApplyError, Fleet, World, WorldConfig};
use anyhow::{bail, ensure, Context, Result};
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

choices! {
    /// Which family of seeds: training, validation (choosing between trained configurations) and
    /// evaluation (the reported tables) episodes never coincide.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "lowercase")]
    pub enum SeedPurpose {
        Evaluation = "evaluation",
        Training = "training",
        Validation = "validation",
    }
}

impl SeedPurpose {
    pub fn as_str(&self) -> &'static str {
        match self {
            SeedPurpose::Evaluation => "evaluation",
            SeedPurpose::Training => "training",
            SeedPurpose::Validation => "validation",
        }
    }
}

/// SplitMix64 finaliser: a well-mixed 64-bit hash.
pub fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Seed of episode `index` of a run with base seed `base`.
pub fn episode_seed(purpose: SeedPurpose, base: u64, index: u64) -> u64 {
    let salt = match purpose {
        SeedPurpose::Evaluation => 0x6576_616c,
        SeedPurpose::Training => 0x7472_6169,
        SeedPurpose::Validation => 0x7661_6c69,
    };
    splitmix64(splitmix64(base ^ salt).wrapping_add(index))
}

/// A value that is fixed, or drawn per episode from a list or a uniform range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Sampled<T> {
    Fixed(T),
    List(Vec<T>),
    /// Uniform over `[from, to]` (whole seconds for times).
    Range {
        from: T,
        to: T,
    },
}

impl<T: Copy + PartialOrd + std::fmt::Debug> Sampled<T> {
    pub fn is_fixed(&self) -> bool {
        matches!(self, Sampled::Fixed(_))
    }

    fn check(&self, field: &str) -> Result<()> {
        match self {
            Sampled::List(v) => ensure!(!v.is_empty(), "field `{field}`: the list is empty"),
            Sampled::Range { from, to } => ensure!(
                from <= to,
                "field `{field}`: range reversed ({from:?} > {to:?})"
            ),
            Sampled::Fixed(_) => {}
        }
        Ok(())
    }

    /// The smallest and largest value the field can take.
    pub fn bounds(&self) -> (T, T) {
        match self {
            Sampled::Fixed(v) => (*v, *v),
            Sampled::List(v) => {
                let min = v
                    .iter()
                    .copied()
                    .fold(v[0], |a, b| if b < a { b } else { a });
                let max = v
                    .iter()
                    .copied()
                    .fold(v[0], |a, b| if b > a { b } else { a });
                (min, max)
            }
            Sampled::Range { from, to } => (*from, *to),
        }
    }
}

impl Sampled<u32> {
    fn draw(&self, rng: &mut Xoshiro256PlusPlus) -> u32 {
        match self {
            Sampled::Fixed(v) => *v,
            Sampled::List(v) => v[rng.random_range(0..v.len())],
            Sampled::Range { from, to } => rng.random_range(*from..=*to),
        }
    }
}

impl Sampled<f64> {
    fn draw(&self, rng: &mut Xoshiro256PlusPlus) -> f64 {
        match self {
            Sampled::Fixed(v) => *v,
            Sampled::List(v) => v[rng.random_range(0..v.len())],
            Sampled::Range { from, to } if from == to => *from,
            Sampled::Range { from, to } => rng.random_range(*from..=*to),
        }
    }

    fn check_scale(&self, field: &str) -> Result<()> {
        self.check(field)?;
        let (lo, hi) = self.bounds();
        ensure!(
            lo.is_finite() && hi.is_finite() && lo >= 0.0,
            "field `{field}`: scales must be finite and ≥ 0"
        );
        ensure!(
            hi <= MAX_SCALE,
            "field `{field}`: at most {MAX_SCALE}× the calibrated level (got {hi}): a city of that size does not fit a simulation here"
        );
        Ok(())
    }
}

/// Largest demand or supply scale a scenario may ask for: 20× the calibrated Manhattan level is
/// already ≈ 60,000 requests an hour; beyond it memory and time grow without bound.
pub const MAX_SCALE: f64 = 20.0;

/// A demand shock of a scenario: its start may be drawn per episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShockSpec {
    pub zones: Vec<ZoneId>,
    /// Seconds after the start of the scored window.
    pub start_s: Sampled<u32>,
    pub length_s: u32,
    pub multiplier: f64,
}

/// A distribution of episodes and the world rules they run under: a parsed, checked scenario file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScenarioSpec {
    /// File stem (`paper`, `day`, …) or `custom`.
    pub name: String,
    pub description: String,
    /// Weekdays drawn uniformly per episode (0 = Monday … 4 = Friday).
    pub weekdays: Vec<u8>,
    /// Start of the scored window, seconds after midnight.
    pub start_s: Sampled<u32>,
    pub duration_s: u32,
    pub warmup_s: u32,
    pub warmup_policy: Baseline,
    pub drain: bool,
    pub demand_scale: Sampled<f64>,
    pub supply_scale: Sampled<f64>,
    pub rates: RateShape,
    pub shocks: Vec<ShockSpec>,
    pub cancel_penalty_s: f64,
    /// The mode the file asks for, if any (`--mode` overrides it).
    pub mode: Option<Mode>,
    pub min_ddr: f64,
    pub cancel_after_s: u32,
    pub driver_patience_s: u32,
    pub fleet: Fleet,
    pub speed_kmh: f64,
    pub pickup_cost: PickupCost,
    /// The file it was read from (for error messages; not part of the scenario's identity).
    #[serde(skip)]
    pub source: Option<PathBuf>,
}

/// The file layout (see `data/scenarios/README.md`); [`ScenarioSpec::parse`] checks and converts it.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ScenarioFile {
    #[serde(default)]
    description: String,
    weekdays: Vec<String>,
    start: FileSampled<String>,
    duration_s: u32,
    #[serde(default)]
    warmup_s: u32,
    #[serde(default = "default_warmup_policy")]
    warmup_policy: String,
    #[serde(default)]
    drain: bool,
    #[serde(default = "one")]
    demand_scale: FileSampled<f64>,
    #[serde(default = "one")]
    supply_scale: FileSampled<f64>,
    #[serde(default)]
    rates: RateShape,
    #[serde(default)]
    shocks: Vec<ShockFile>,
    #[serde(default = "default_cancel_penalty")]
    cancel_penalty_s: f64,
    mode: Option<Mode>,
    #[serde(default = "default_min_ddr")]
    min_ddr: f64,
    #[serde(default = "default_cancel_after")]
    cancel_after_s: u32,
    #[serde(default = "default_patience")]
    driver_patience_s: u32,
    #[serde(default)]
    fleet: Fleet,
    #[serde(default = "default_speed")]
    speed_kmh: f64,
    #[serde(default)]
    pickup_cost: PickupCost,
    /// Written by `tune-pairing`: the sweep that chose `min_ddr` (kept for provenance).
    #[serde(default)]
    #[allow(dead_code)]
    pairing_sweep: Option<toml::Value>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ShockFile {
    zones: Vec<ZoneId>,
    start_s: FileSampled<u32>,
    length_s: u32,
    multiplier: f64,
}

/// One value, a list, or `{ from, to }`.
#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum FileSampled<T> {
    One(T),
    List(Vec<T>),
    Range(FileRange<T>),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileRange<T> {
    from: T,
    to: T,
}

impl<T> FileSampled<T> {
    fn map<U>(self, f: impl Fn(T) -> Result<U>) -> Result<Sampled<U>> {
        Ok(match self {
            FileSampled::One(v) => Sampled::Fixed(f(v)?),
            FileSampled::List(v) => Sampled::List(v.into_iter().map(f).collect::<Result<_>>()?),
            FileSampled::Range(r) => Sampled::Range {
                from: f(r.from)?,
                to: f(r.to)?,
            },
        })
    }
}

fn one() -> FileSampled<f64> {
    FileSampled::One(1.0)
}
fn default_warmup_policy() -> String {
    "fixed:30".into()
}
fn default_cancel_penalty() -> f64 {
    DEFAULT_CANCEL_PENALTY_S
}
fn default_min_ddr() -> f64 {
    DEFAULT_MIN_DDR
}
fn default_cancel_after() -> u32 {
    300
}
fn default_patience() -> u32 {
    600
}
fn default_speed() -> f64 {
    DEFAULT_SPEED_KMH
}

/// A cancelled request is charged its 300 s of waiting plus this much in the drained metric: a
/// lost rider costs at least as much again as the wait that lost them.
pub const DEFAULT_CANCEL_PENALTY_S: f64 = 300.0;

/// Parses `mon` … `fri` (or 0 … 4).
pub fn parse_weekday(s: &str) -> Result<u8, String> {
    match s.to_ascii_lowercase().as_str() {
        "mon" | "0" => Ok(0),
        "tue" | "1" => Ok(1),
        "wed" | "2" => Ok(2),
        "thu" | "3" => Ok(3),
        "fri" | "4" => Ok(4),
        _ => Err(format!(
            "`{s}` is not a weekday the data cover (mon, tue, wed, thu, fri)"
        )),
    }
}

/// Parses `HH:MM` into seconds after midnight.
pub fn parse_hhmm(s: &str) -> Result<u32, String> {
    let (h, m) = s
        .split_once(':')
        .ok_or_else(|| format!("`{s}`: expected HH:MM"))?;
    let (h, m): (u32, u32) = (
        h.parse().map_err(|_| format!("`{s}`: bad hour"))?,
        m.parse().map_err(|_| format!("`{s}`: bad minute"))?,
    );
    if h > 23 || m > 59 {
        return Err(format!("`{s}` is not a time of day"));
    }
    Ok(h * 3600 + m * 60)
}

fn hhmm(s: u32) -> String {
    format!("{:02}:{:02}", s / 3600, s / 60 % 60)
}

/// Salt of the stream that draws an episode's conditions (disjoint from the demand streams).
const CONDITIONS_SALT: u64 = 0x636f_6e64_6974_696f;

impl ScenarioSpec {
    /// The directory of the shipped scenario files.
    pub fn dir(data_dir: &Path) -> PathBuf {
        data_dir.join("scenarios")
    }

    /// `NAME` (a file `data/scenarios/NAME.toml`) or a path to a `.toml` file.
    pub fn locate(name_or_path: &str, data_dir: &Path) -> PathBuf {
        let p = Path::new(name_or_path);
        if name_or_path.ends_with(".toml") || p.components().count() > 1 {
            p.to_path_buf()
        } else {
            Self::dir(data_dir).join(format!("{name_or_path}.toml"))
        }
    }

    /// Loads a scenario by name or path; errors name the file and the field.
    pub fn load(name_or_path: &str, data_dir: &Path) -> Result<Self> {
        let path = Self::locate(name_or_path, data_dir);
        let text = std::fs::read_to_string(&path).with_context(|| {
            let shipped = std::fs::read_dir(Self::dir(data_dir))
                .map(|d| {
                    let mut v: Vec<String> = d
                        .filter_map(|e| {
                            e.ok()?
                                .path()
                                .file_stem()
                                .map(|s| s.to_string_lossy().into_owned())
                        })
                        .collect();
                    v.sort();
                    v.join(", ")
                })
                .unwrap_or_default();
            format!(
                "cannot read scenario {} (shipped scenarios: {shipped})",
                path.display()
            )
        })?;
        let name = path
            .file_stem()
            .map_or_else(|| "custom".into(), |s| s.to_string_lossy().into_owned());
        let mut spec = Self::parse(&name, &text)
            .with_context(|| format!("scenario file {}", path.display()))?;
        spec.source = Some(path);
        Ok(spec)
    }

    /// Parses and checks the text of a scenario file.
    pub fn parse(name: &str, text: &str) -> Result<Self> {
        let f: ScenarioFile = toml::from_str(text)?;
        let weekdays = f
            .weekdays
            .iter()
            .map(|w| parse_weekday(w).map_err(|e| anyhow::anyhow!("field `weekdays`: {e}")))
            .collect::<Result<Vec<u8>>>()?;
        let start_s = f
            .start
            .map(|s| parse_hhmm(&s).map_err(|e| anyhow::anyhow!("field `start`: {e}")))?;
        let spec = ScenarioSpec {
            name: name.to_string(),
            description: f.description,
            weekdays,
            start_s,
            duration_s: f.duration_s,
            warmup_s: f.warmup_s,
            warmup_policy: Baseline::parse_explicit(&f.warmup_policy)
                .context("field `warmup_policy`")?,
            drain: f.drain,
            demand_scale: f.demand_scale.map(Ok)?,
            supply_scale: f.supply_scale.map(Ok)?,
            rates: f.rates,
            shocks: f
                .shocks
                .into_iter()
                .map(|s| {
                    Ok(ShockSpec {
                        zones: s.zones,
                        start_s: s.start_s.map(Ok)?,
                        length_s: s.length_s,
                        multiplier: s.multiplier,
                    })
                })
                .collect::<Result<_>>()?,
            cancel_penalty_s: f.cancel_penalty_s,
            mode: f.mode,
            min_ddr: f.min_ddr,
            cancel_after_s: f.cancel_after_s,
            driver_patience_s: f.driver_patience_s,
            fleet: f.fleet,
            speed_kmh: f.speed_kmh,
            pickup_cost: f.pickup_cost,
            source: None,
        };
        spec.check()?;
        Ok(spec)
    }

    /// The scenario of one fixed episode configuration (no sampled field).
    pub fn fixed(config: &ScenarioConfig, world: &WorldConfig) -> Self {
        ScenarioSpec {
            name: "custom".into(),
            description: String::new(),
            weekdays: vec![config.weekday],
            start_s: Sampled::Fixed(config.start_s),
            duration_s: config.duration_s,
            warmup_s: config.warmup_s,
            warmup_policy: Baseline::Fixed(30),
            drain: config.drain,
            demand_scale: Sampled::Fixed(config.demand_scale),
            supply_scale: Sampled::Fixed(config.supply_scale),
            rates: config.rates,
            shocks: config
                .shocks
                .iter()
                .map(|s| ShockSpec {
                    zones: s.zones.clone(),
                    start_s: Sampled::Fixed(s.start_s),
                    length_s: s.length_s,
                    multiplier: s.multiplier,
                })
                .collect(),
            cancel_penalty_s: config.cancel_penalty_s,
            mode: Some(world.params.mode),
            min_ddr: world.params.min_ddr,
            cancel_after_s: world.cancel_after_s,
            driver_patience_s: world.driver_patience_s,
            fleet: world.fleet,
            speed_kmh: world.params.speed_mps * 3.6,
            pickup_cost: world.params.pickup_cost,
            source: None,
        }
    }

    /// Checks every field (also after command-line overrides).
    pub fn check(&self) -> Result<()> {
        ensure!(
            !self.weekdays.is_empty(),
            "field `weekdays`: at least one weekday"
        );
        self.start_s.check("start")?;
        ensure!(
            self.start_s.bounds().1 < 86_400,
            "field `start`: must be within the day"
        );
        ensure!(self.duration_s > 0, "field `duration_s`: must be positive");
        ensure!(self.warmup_s <= 86_400, "field `warmup_s`: at most a day");
        self.demand_scale.check_scale("demand_scale")?;
        self.supply_scale.check_scale("supply_scale")?;
        ensure!(
            self.cancel_penalty_s.is_finite() && self.cancel_penalty_s >= 0.0,
            "field `cancel_penalty_s`: must be finite and ≥ 0"
        );
        ensure!(
            (0.0..=1.0).contains(&self.min_ddr),
            "field `min_ddr`: must be within [0, 1]"
        );
        ensure!(
            self.cancel_after_s > 0,
            "field `cancel_after_s`: must be positive"
        );
        ensure!(
            self.driver_patience_s > 0,
            "field `driver_patience_s`: must be positive"
        );
        ensure!(
            self.speed_kmh.is_finite() && self.speed_kmh > 0.0,
            "field `speed_kmh`: must be positive"
        );
        for (i, s) in self.shocks.iter().enumerate() {
            let f = format!("shocks[{i}]");
            ensure!(!s.zones.is_empty(), "field `{f}.zones`: at least one zone");
            s.start_s.check(&format!("{f}.start_s"))?;
            ensure!(s.length_s > 0, "field `{f}.length_s`: must be positive");
            ensure!(
                s.multiplier.is_finite() && s.multiplier >= 0.0,
                "field `{f}.multiplier`: must be finite and ≥ 0"
            );
        }
        Ok(())
    }

    /// Checks the zones the file names against the data.
    pub fn check_zones(&self, data: &CityData) -> Result<()> {
        for (i, s) in self.shocks.iter().enumerate() {
            for z in &s.zones {
                if data.zone_index(*z).is_none() {
                    let file = self.source.as_ref().map_or_else(
                        || format!("scenario `{}`", self.name),
                        |p| format!("scenario file {}", p.display()),
                    );
                    bail!("{file}: field `shocks[{i}].zones`: zone {z} is not a zone of the data (see data/zones.csv)");
                }
            }
        }
        Ok(())
    }

    /// Whether every episode has the same conditions.
    pub fn is_fixed(&self) -> bool {
        self.weekdays.len() == 1
            && self.start_s.is_fixed()
            && self.demand_scale.is_fixed()
            && self.supply_scale.is_fixed()
            && self.shocks.iter().all(|s| s.start_s.is_fixed())
    }

    /// The world rules of `mode` (the file's mode when `None`, else hailing).
    pub fn world(&self, mode: Option<Mode>) -> WorldConfig {
        let mode = mode.or(self.mode).unwrap_or(Mode::Hailing);
        WorldConfig {
            params: MatchParams {
                mode,
                speed_mps: self.speed_kmh / 3.6,
                min_ddr: self.min_ddr,
                pickup_cost: self.pickup_cost,
            },
            cancel_after_s: self.cancel_after_s,
            driver_patience_s: self.driver_patience_s,
            fleet: self.fleet,
        }
    }

    /// The conditions of the episode of `seed`.
    pub fn resolve(&self, seed: u64) -> ScenarioConfig {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(splitmix64(seed ^ CONDITIONS_SALT));
        let weekday = if self.weekdays.len() == 1 {
            self.weekdays[0]
        } else {
            self.weekdays[rng.random_range(0..self.weekdays.len())]
        };
        let start_s = self.start_s.draw(&mut rng);
        let demand_scale = self.demand_scale.draw(&mut rng);
        let supply_scale = self.supply_scale.draw(&mut rng);
        let shocks = self
            .shocks
            .iter()
            .map(|s| Shock {
                zones: s.zones.clone(),
                start_s: s.start_s.draw(&mut rng),
                length_s: s.length_s,
                multiplier: s.multiplier,
            })
            .collect();
        ScenarioConfig {
            weekday,
            start_s,
            duration_s: self.duration_s,
            demand_scale,
            supply_scale,
            warmup_s: self.warmup_s,
            drain: self.drain,
            rates: self.rates,
            shocks,
            cancel_penalty_s: self.cancel_penalty_s,
        }
    }

    /// One line for table headings.
    pub fn describe(&self, mode: Mode) -> String {
        const DAYS: [&str; 5] = ["Mon", "Tue", "Wed", "Thu", "Fri"];
        let days: Vec<&str> = self.weekdays.iter().map(|&d| DAYS[d as usize]).collect();
        let start = match &self.start_s {
            Sampled::Fixed(s) => hhmm(*s),
            Sampled::List(v) => v.iter().map(|&s| hhmm(s)).collect::<Vec<_>>().join("/"),
            Sampled::Range { from, to } => format!("{}–{}", hhmm(*from), hhmm(*to)),
        };
        let scale = |s: &Sampled<f64>| match s {
            Sampled::Fixed(v) => format!("×{v}"),
            Sampled::List(v) => format!("×{v:?}"),
            Sampled::Range { from, to } => format!("×{from}–{to}"),
        };
        let mut out = format!(
            "scenario {} · ride-{} · {} {} · {} s{}{} · demand {} · supply {} · {:?} fleet",
            self.name,
            mode.as_str(),
            days.join("/"),
            start,
            self.duration_s,
            if self.warmup_s > 0 {
                format!(
                    " after {} s warm-up ({})",
                    self.warmup_s,
                    self.warmup_policy.name()
                )
            } else {
                String::new()
            },
            if self.drain { ", drained" } else { "" },
            scale(&self.demand_scale),
            scale(&self.supply_scale),
            self.fleet
        );
        if self.rates == RateShape::Interpolated {
            out += " · interpolated rates";
        }
        if !self.shocks.is_empty() {
            out += &format!(" · {} shock(s)", self.shocks.len());
        }
        if mode == Mode::Pooling {
            out += &format!(
                " · min DDR {} · pickup {}",
                self.min_ddr,
                self.pickup_cost.as_str()
            );
        }
        out
    }
}

/// The loaded city plus the scenario and world rules: everything needed to run its episodes.
pub struct Setup {
    pub net: Arc<RoadNetwork>,
    pub demand: DemandModel,
    pub spec: ScenarioSpec,
    pub world: WorldConfig,
}

impl Setup {
    /// A setup whose every episode has the conditions `config`.
    pub fn new(data: &CityData, config: ScenarioConfig, world: WorldConfig) -> Result<Self> {
        let spec = ScenarioSpec::fixed(&config, &world);
        Self::from_spec(data, spec, world)
    }

    /// A setup drawing its episodes from `spec`, under `world`'s rules.
    pub fn from_spec(data: &CityData, spec: ScenarioSpec, world: WorldConfig) -> Result<Self> {
        spec.check()?;
        spec.check_zones(data)?;
        let default = spec.resolve(0);
        let demand = DemandModel::for_weekdays(data, &spec.weekdays, default)?;
        Ok(Setup {
            net: Arc::new(RoadNetwork::cached(data, &crate::data::cache_dir())?),
            demand,
            spec,
            world,
        })
    }

    /// The default scenario (`paper`: Wednesday 08:30, 600 s) and world rules of `mode`.
    pub fn default_for(data: &CityData, mode: Mode) -> Result<Self> {
        Self::new(
            data,
            ScenarioConfig::default(),
            WorldConfig::new(MatchParams::new(mode)),
        )
    }

    /// The same episodes under other world rules (sharing the road network).
    pub fn with_world(&self, world: WorldConfig) -> Setup {
        let mut spec = self.spec.clone();
        spec.min_ddr = world.params.min_ddr;
        spec.pickup_cost = world.params.pickup_cost;
        spec.speed_kmh = world.params.speed_mps * 3.6;
        spec.cancel_after_s = world.cancel_after_s;
        spec.driver_patience_s = world.driver_patience_s;
        spec.fleet = world.fleet;
        Setup {
            net: self.net.clone(),
            demand: self.demand.clone(),
            spec,
            world,
        }
    }

    /// The conditions of the episode of `seed`.
    pub fn conditions(&self, seed: u64) -> ScenarioConfig {
        self.spec.resolve(seed)
    }

    /// World ticks whose arrivals an episode of `config` needs: warm-up, window, and with drain
    /// the longest a window request can stay unresolved.
    pub fn stream_ticks(&self, config: &ScenarioConfig) -> u32 {
        config.window_end()
            + if config.drain {
                self.world.cancel_after_s + 1
            } else {
                0
            }
    }

    /// The exogenous streams of the episode of `seed`.
    pub fn scenario(&self, seed: u64) -> Scenario {
        let config = self.conditions(seed);
        self.scenario_of(&config, seed)
    }

    /// The streams of the episode with conditions `config` and demand seed `seed`.
    pub fn scenario_of(&self, config: &ScenarioConfig, seed: u64) -> Scenario {
        self.demand
            .sample_config(&self.net, config, self.stream_ticks(config), seed)
            .expect("conditions come from the setup's own scenario")
    }

    pub fn world(&self, scenario: Scenario) -> World {
        World::new(self.net.clone(), self.world, scenario)
    }

    /// The world of `scenario` after its warm-up (run under the scenario's warm-up policy):
    /// positioned at the first tick of the scored window, where the evaluated policy takes over.
    pub fn warmed_up_world(&self, scenario: Scenario) -> Result<World, ApplyError> {
        let mut world = self.world(scenario);
        let warmup = self.spec.warmup_policy;
        while world.in_warmup() {
            world.step(|obs| warmup.decide(obs))?;
        }
        Ok(world)
    }

    /// The observation scales of a learned policy trained on this setup: they depend on the
    /// scenario only, never on the episode.
    pub fn obs_scales(&self) -> ObsScales {
        ObsScales {
            hide_time: false,
            features: Features::Paper,
            duration_s: self.spec.duration_s as f64,
            interval_s: 60.0,
            count: self.expected_requests_per_minute().max(1.0),
            wait_s: self.world.cancel_after_s as f64,
        }
    }

    /// Mean expected requests per minute of the scored window over the scenario's episodes (the
    /// scale of the policy network's count features).
    pub fn expected_requests_per_minute(&self) -> f64 {
        let configs: Vec<ScenarioConfig> = if self.spec.is_fixed() {
            vec![self.spec.resolve(0)]
        } else {
            (0..64).map(|i| self.spec.resolve(splitmix64(i))).collect()
        };
        let total: f64 = configs
            .iter()
            .map(|c| self.demand.expected_counts_of(c).map_or(0.0, |(r, _)| r))
            .sum();
        total / configs.len() as f64 / self.spec.duration_s as f64 * 60.0
    }

    /// Describes the setup for table headings.
    pub fn describe(&self) -> String {
        self.spec.describe(self.world.params.mode)
    }
}

/// One row of the pairing sweep: a min_ddr and the best of the timing policies under it.
#[derive(Debug, Clone, Serialize)]
pub struct PairingRow {
    pub min_ddr: f64,
    /// The timing policy with the lowest mean headline under this threshold.
    pub best_policy: String,
    pub headline: crate::sim::metrics::MeanCi,
    /// Share of served passengers who rode pooled.
    pub pooled_share: f64,
}

const SWEEP_COMMENT: [&str; 2] = [
    "# Written by `ridematch tune-pairing`: the sweep that chose min_ddr (training episodes; the best",
    "# timing policy under each threshold, its mean headline metric and the share of riders pooled).",
];

/// The text of a scenario file with `min_ddr` set to `min_ddr` and its `[pairing_sweep]` table
/// (the provenance of that value) replaced by one holding `command` and `rows`. Comments and
/// every other line are kept.
pub fn with_pairing_sweep(
    text: &str,
    min_ddr: f64,
    command: &str,
    rows: &[PairingRow],
) -> Result<String> {
    let mut lines: Vec<String> = Vec::new();
    let (mut in_sweep, mut replaced, mut in_table) = (false, false, false);
    for line in text.lines() {
        let trimmed = line.trim_start();
        if trimmed.starts_with('[') {
            in_table = true;
            in_sweep = trimmed.starts_with("[pairing_sweep]");
        }
        if in_sweep {
            continue;
        }
        if !in_table && trimmed.starts_with("min_ddr") && trimmed[7..].trim_start().starts_with('=')
        {
            lines.push(format!("min_ddr = {min_ddr}"));
            replaced = true;
            continue;
        }
        lines.push(line.to_string());
    }
    if !replaced {
        // Top-level keys must come before the first table.
        let at = lines
            .iter()
            .position(|l| l.trim_start().starts_with('['))
            .unwrap_or(lines.len());
        lines.insert(at, format!("min_ddr = {min_ddr}"));
    }
    // Drop trailing blank lines and the comment of an earlier sweep.
    while lines.last().is_some_and(|l| {
        l.trim().is_empty() || l.starts_with(SWEEP_COMMENT[0]) || l.starts_with(SWEEP_COMMENT[1])
    }) {
        lines.pop();
    }
    let mut out = lines.join("\n");
    out += &format!(
        "\n\n{}\n{}\n[pairing_sweep]\n",
        SWEEP_COMMENT[0], SWEEP_COMMENT[1]
    );
    out += &format!("command = {}\n", toml::Value::String(command.to_string()));
    out += &format!("chosen_min_ddr = {min_ddr}\nrows = [\n");
    for r in rows {
        out += &format!(
            "  {{ min_ddr = {}, best_policy = {}, headline_s = {:.3}, ci95_s = {:.3}, pooled_share = {:.4} }},\n",
            r.min_ddr,
            toml::Value::String(r.best_policy.clone()),
            r.headline.mean,
            r.headline.ci95,
            r.pooled_share
        );
    }
    out += "]\n";
    Ok(out)
}
