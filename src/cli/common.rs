//! What several commands share: the scenario and world flags, the episode family, the progress bar.

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use ridematch::data::{self, CityData};
use ridematch::matching::{Mode, PickupCost};
use ridematch::sim::demand::RateShape;
use ridematch::sim::scenario::{self, ScenarioSpec, SeedPurpose, Setup};
use ridematch::sim::world::Fleet;
use std::path::PathBuf;

/// A flag's parser for one of the library's enums (its `CHOICES`): the names are the possible
/// values, each with its help (the value's doc comment, as clap's derive would show it).
pub fn choice<T: Copy + Send + Sync + 'static>(
    choices: &'static [(T, &'static str, &'static str)],
) -> impl clap::builder::TypedValueParser<Value = T> {
    use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
    let values = choices.iter().map(|&(_, name, help)| {
        let help = help.trim().trim_end_matches('.');
        let value = PossibleValue::new(name);
        if help.is_empty() {
            value
        } else {
            value.help(help)
        }
    });
    PossibleValuesParser::new(values).try_map(move |name: String| {
        choices
            .iter()
            .find(|c| c.1 == name)
            .map(|c| c.0)
            .ok_or_else(|| format!("`{name}` is none of the possible values"))
    })
}

/// Scenario and world options shared by the commands that simulate. The scenario file gives every
/// field; an explicit flag overrides it.
#[derive(Args, Clone)]
pub struct WorldArgs {
    /// Scenario: a name under data/scenarios/ (paper, day, shock) or a path to a .toml file.
    #[arg(long, default_value = "paper")]
    pub scenario: String,
    /// Service mode [default: the scenario's, else hailing].
    #[arg(long, value_parser = choice(Mode::CHOICES))]
    pub mode: Option<Mode>,
    /// Weekday: mon, tue, wed, thu or fri [overrides the scenario's weekdays].
    #[arg(long, value_parser = scenario::parse_weekday)]
    pub weekday: Option<u8>,
    /// Start of the scored window, HH:MM [overrides the scenario's].
    #[arg(long, value_parser = scenario::parse_hhmm)]
    pub start: Option<u32>,
    /// Length of the scored window, seconds (one tick = 1 s).
    #[arg(long)]
    pub duration: Option<u32>,
    /// Seconds of warm-up before the scored window (unscored, under the scenario's warm-up policy).
    #[arg(long)]
    pub warmup: Option<u32>,
    /// Follow the window's requests until each is served or cancelled: on or off.
    #[arg(long, value_parser = clap::builder::BoolishValueParser::new())]
    pub drain: Option<bool>,
    /// Seconds added to each cancelled request in the drained metric.
    #[arg(long)]
    pub cancel_penalty: Option<f64>,
    /// Rates: step (constant within each 15-minute bin) or interpolated.
    #[arg(long, value_parser = choice(RateShape::CHOICES))]
    pub rates: Option<RateShape>,
    /// Multiplies request rates (1 = early-2022 level).
    #[arg(long, allow_hyphen_values = true)]
    pub demand_scale: Option<f64>,
    /// Multiplies idle-driver rates (1 = drivers become idle where trips end).
    #[arg(long, allow_hyphen_values = true)]
    pub supply_scale: Option<f64>,
    /// What drivers do after the last drop-off.
    #[arg(long, value_parser = choice(Fleet::CHOICES))]
    pub fleet: Option<Fleet>,
    /// Vehicle speed, km/h.
    #[arg(long)]
    pub speed_kmh: Option<f64>,
    /// Pooling: minimum DDR for two requests to share a vehicle.
    #[arg(long)]
    pub min_ddr: Option<f64>,
    /// Pooling: per-rider (the paper's f_pick) or per-vehicle (one pickup per vehicle, as before).
    #[arg(long, value_parser = choice(PickupCost::CHOICES))]
    pub pickup_cost: Option<PickupCost>,
    /// Unmatched requests cancel after this many seconds.
    #[arg(long)]
    pub cancel_after: Option<u32>,
    /// Idle drivers leave after this many seconds without a match.
    #[arg(long)]
    pub driver_patience: Option<u32>,
    #[arg(long, env = data::DATA_ENV, default_value = "embedded", value_parser = data::parse_data_arg, help = data::DATA_HELP)]
    pub data: PathBuf,
}

impl WorldArgs {
    /// The scenario file with the explicit flags applied, checked.
    pub fn spec(&self) -> Result<ScenarioSpec> {
        use ridematch::sim::scenario::Sampled;
        let mut s = ScenarioSpec::load(&self.scenario, &self.data)?;
        if let Some(w) = self.weekday {
            s.weekdays = vec![w];
        }
        // A flag pins a sampled field to its value.
        fn pin<T>(field: &mut Sampled<T>, flag: Option<T>) {
            if let Some(v) = flag {
                *field = Sampled::Fixed(v);
            }
        }
        pin(&mut s.start_s, self.start);
        pin(&mut s.demand_scale, self.demand_scale);
        pin(&mut s.supply_scale, self.supply_scale);
        s.duration_s = self.duration.unwrap_or(s.duration_s);
        s.warmup_s = self.warmup.unwrap_or(s.warmup_s);
        s.drain = self.drain.unwrap_or(s.drain);
        s.cancel_penalty_s = self.cancel_penalty.unwrap_or(s.cancel_penalty_s);
        s.rates = self.rates.unwrap_or(s.rates);
        s.fleet = self.fleet.unwrap_or(s.fleet);
        s.speed_kmh = self.speed_kmh.unwrap_or(s.speed_kmh);
        s.min_ddr = self.min_ddr.unwrap_or(s.min_ddr);
        s.pickup_cost = self.pickup_cost.unwrap_or(s.pickup_cost);
        s.cancel_after_s = self.cancel_after.unwrap_or(s.cancel_after_s);
        s.driver_patience_s = self.driver_patience.unwrap_or(s.driver_patience_s);
        s.mode = self.mode.or(s.mode);
        s.check().context("after the command-line overrides")?;
        Ok(s)
    }

    pub fn setup(&self) -> Result<Setup> {
        let data = CityData::cached(&self.data, &data::cache_dir())?;
        let spec = self.spec()?;
        let world = spec.world(None);
        Setup::from_spec(&data, spec, world)
    }
}

/// Which episodes: a base seed and a seed family.
#[derive(Args)]
pub struct EpisodeFamily {
    /// Base seed of the episodes.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Which seed family the episodes come from: evaluation (the reported tables) or validation
    /// (for choosing between trained configurations without touching evaluation episodes).
    #[arg(long, value_parser = choice(SeedPurpose::CHOICES), default_value = "evaluation")]
    pub split: SeedPurpose,
}

pub fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template(
            "{msg} [{bar:40}] {pos}/{len} episodes · {per_sec} · eta {eta}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}
