//! `ridematch match`: solve one batch given as JSON, outside any simulation.

use anyhow::{Context, Result};
use clap::Args;
use ridematch::data;
use ridematch::sim::batch::{BatchInput, CityBounds, DistanceKind};
use ridematch::sim::city::RoadNetwork;
use std::io::Read;
use std::path::PathBuf;

#[derive(Args)]
pub struct MatchArgs {
    pub file: Option<PathBuf>,
    #[arg(long, env = data::DATA_ENV, default_value = "embedded", value_parser = data::parse_data_arg, help = data::DATA_HELP)]
    pub data: PathBuf,
}

pub fn run(args: MatchArgs) -> Result<()> {
    let MatchArgs { file, data } = args;
    let text = match &file {
        Some(f) => {
            std::fs::read_to_string(f).with_context(|| format!("cannot read {}", f.display()))?
        }
        None => {
            let mut s = String::new();
            std::io::stdin()
                .read_to_string(&mut s)
                .context("cannot read stdin")?;
            s
        }
    };
    let input = BatchInput::from_json(&text)?;
    let roads = data::RoadData::load(&data)?;
    // In every distance mode: a point outside the city is an error, not a trip.
    if let Some(bounds) = CityBounds::of(&roads) {
        input.check_within(&bounds)?;
    }
    let net = match input.distance {
        DistanceKind::Road => Some(RoadNetwork::cached(&roads, &data::cache_dir())?),
        DistanceKind::Haversine => None,
    };
    println!(
        "{}",
        serde_json::to_string_pretty(&input.solve(net.as_ref())?)?
    );
    Ok(())
}
