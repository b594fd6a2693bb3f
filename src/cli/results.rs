//! `ridematch results`: regenerate docs/RESULTS.md and the training plots from run directories.

use anyhow::Result;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use ridematch::data;
use ridematch::eval::results::{write_results, ResultsConfig};
use std::path::PathBuf;

#[derive(Args)]
pub struct ResultsArgs {
    #[arg(long, default_value = "runs")]
    pub runs: PathBuf,
    #[arg(long, default_value = "docs")]
    pub out: PathBuf,
    /// Held-out evaluation episodes of the headline table.
    #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..))]
    pub episodes: u64,
    /// Validation episodes per checkpoint (choosing checkpoints, configurations and the best
    /// fixed interval).
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
    pub validation_episodes: u64,
    /// Evaluation episodes of the per-run table (seed spread, ablation).
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u64).range(1..))]
    pub spread_episodes: u64,
    /// Reject a checkpoint worse than this × the best fixed interval on one of the first 20
    /// validation episodes (degenerate greedy policies, e.g. one that never matches).
    #[arg(long, default_value_t = ridematch::eval::results::SCREEN_FACTOR)]
    pub screen_factor: f64,
    /// Copy each mode's chosen checkpoint to <data>/policies/ppo-<mode>.safetensors (+ .json):
    /// the shipped policy of `--policy ppo`, the demo and the nodes.
    #[arg(long)]
    pub ship: bool,
    /// Checkpoints per run validated on all --validation-episodes: the best by their mean on
    /// the first 20 (every checkpoint runs those).
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..))]
    pub validate_top: u64,
    /// Base seed of the evaluation and validation episodes.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long, env = data::DATA_ENV, default_value = "embedded", value_parser = data::parse_data_arg, help = data::DATA_HELP)]
    pub data: PathBuf,
}

pub fn run(args: ResultsArgs) -> Result<()> {
    let ResultsArgs {
        runs,
        out,
        episodes,
        validation_episodes,
        spread_episodes,
        screen_factor,
        ship,
        validate_top,
        seed,
        data,
    } = args;
    let command = format!(
        "ridematch results --runs {} --out {} --episodes {episodes} --validation-episodes {validation_episodes} --spread-episodes {spread_episodes} --screen-factor {screen_factor} --validate-top {validate_top} --seed {seed}{}",
        runs.display(),
        out.display(),
        if ship { " --ship" } else { "" }
    );
    let out_md = out.join("RESULTS.md");
    let spinner = ProgressBar::new_spinner();
    spinner.set_style(
        ProgressStyle::with_template("{spinner} {elapsed_precise} {msg}").expect("valid template"),
    );
    spinner.enable_steady_tick(std::time::Duration::from_millis(250));
    let cfg = ResultsConfig {
        runs_dir: runs,
        data_dir: data,
        out,
        eval_episodes: episodes,
        seed,
        validation_episodes,
        spread_episodes,
        screen_factor,
        validate_top: validate_top as usize,
        ship,
        command,
    };
    write_results(
        &cfg,
        &|what: &str| spinner.set_message(what.to_string()),
        &super::training_plot::draw,
    )?;
    spinner.finish_and_clear();
    println!("wrote {}", out_md.display());
    Ok(())
}
