//! `ridematch train`: PPO on libtorch (feature `rl`).

use super::common::{choice, WorldArgs};
use anyhow::Result;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use ridematch::rl::ppo_config::{PpoConfig, HYPERPARAMETERS};
use std::path::PathBuf;

#[derive(Args)]
pub struct TrainArgs {
    #[command(flatten)]
    pub world: WorldArgs,
    #[command(flatten)]
    pub ppo: PpoFlags,
    /// Potential-based reward shaping.
    #[arg(long, value_parser = ["on", "off"], default_value = "on")]
    pub pbrs: String,
    /// Show the policy T_t (paper: on). `off` hides the time, so the policy cannot learn to stop
    /// matching as the horizon nears.
    #[arg(long, value_parser = ["on", "off"], default_value = "on")]
    pub observe_time: String,
    /// φ: weight of waiting to be matched (paper: 1).
    #[arg(long, default_value_t = 1.0)]
    pub phi: f64,
    /// τ: weight of detour delay in pooling (paper: 1).
    #[arg(long, default_value_t = 1.0)]
    pub tau: f64,
    /// Charge requests left unmatched at the horizon their pickup cost (paper: off).
    #[arg(long, value_parser = ["on", "off"], default_value = "off")]
    pub terminal_cost: String,
    /// What the reward counts: `paper` (R^H/R^P over every request in the world) or `scored`
    /// (exactly the headline metric: Σ reward = −Σ drained wait of the scored requests)
    /// [default: scored when the scenario drains, else paper].
    #[arg(long, value_parser = choice(ridematch::rl::env::RewardTarget::CHOICES))]
    pub reward_target: Option<ridematch::rl::env::RewardTarget>,
    /// Observation: the paper's six features, or `extended` (adds time of day, recent arrivals,
    /// idle-driver trend, time since the last dispatch and the quality of the batch a match now
    /// would make).
    #[arg(long, value_parser = choice(ridematch::policy::features::Features::CHOICES), default_value = "paper")]
    pub features: ridematch::policy::features::Features,
    /// Run directory (config, CSV logs, checkpoints; an existing run resumes).
    #[arg(long)]
    pub out: PathBuf,
    /// Also save a checkpoint every this many episodes (besides the paper's 50, 500, 1000, 2000,
    /// 4800 and the final one): more candidates for choosing on validation, and a finer
    /// learning-speed table.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub checkpoint_every: Option<u64>,
    /// Stop after this many updates; the same command later resumes the run.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub stop_after_updates: Option<u64>,
}

pub fn train(args: TrainArgs) -> Result<()> {
    use ridematch::rl::env::{RewardConfig, RewardTarget};
    use ridematch::rl::ppo::{self, TrainOptions, PAPER_CHECKPOINTS};
    let setup = std::sync::Arc::new(args.world.setup()?);
    let opts = TrainOptions {
        out: args.out.clone(),
        reward: RewardConfig {
            phi: args.phi,
            tau: args.tau,
            pbrs: args.pbrs == "on",
            terminal_cost: args.terminal_cost == "on",
            target: args
                .reward_target
                .unwrap_or(RewardTarget::for_drain(setup.spec.drain)),
        },
        checkpoint_episodes: {
            // Episodes last at least the scored window, which bounds how many a run can finish.
            let max_episodes = args.ppo.0.total_timesteps / u64::from(setup.spec.duration_s.max(1));
            let mut v = PAPER_CHECKPOINTS.to_vec();
            if let Some(every) = args.checkpoint_every {
                v.extend((1..=max_episodes / every).map(|k| k * every));
            }
            v.sort_unstable();
            v.dedup();
            v
        },
        stop_after_updates: args.stop_after_updates,
        hide_time: args.observe_time == "off",
        features: args.features,
    };
    let bar = ProgressBar::new(args.ppo.0.num_iterations());
    bar.set_style(
        ProgressStyle::with_template("training [{bar:40}] {pos}/{len} updates · {msg} · eta {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let mut warned = false;
    let checkpoints = ppo::train(setup, &args.ppo.0, &opts, |u| {
        bar.set_position(u.update);
        if let Some(r) = u.recent_return.filter(|r| {
            !warned && !args.ppo.0.norm_reward && (r * args.ppo.0.reward_scale).abs() > 100.0
        }) {
            warned = true;
            // `suspend`, not `println`: the warning must also reach a non-terminal stderr.
            bar.suspend(|| eprintln!(
                "warning: scaled episode returns are ≈ {:.0}; a tanh critic cannot fit targets that large (explained variance stays ≈ 0 and the policy learns from noise). Try --reward-scale {:.0e}.",
                r * args.ppo.0.reward_scale,
                1.0 / r.abs()
            ));
        }
        let ret = u
            .recent_return
            .map_or("-".to_string(), |r| format!("{r:.0}"));
        bar.set_message(format!(
            "{} steps · {:.0} SPS · return (last 20 episodes) {ret}",
            u.global_step, u.sps
        ));
    })?;
    bar.finish();
    for c in checkpoints {
        println!("checkpoint {}", c.display());
    }
    Ok(())
}

/// The PPO flags, one per row of [`HYPERPARAMETERS`]: the library's table gives each flag its
/// name, default and help, so this type holds no fact of its own.
pub struct PpoFlags(pub PpoConfig);

impl clap::FromArgMatches for PpoFlags {
    fn from_arg_matches(matches: &clap::ArgMatches) -> Result<Self, clap::Error> {
        let mut flags = PpoFlags(PpoConfig::default());
        flags.update_from_arg_matches(matches)?;
        Ok(flags)
    }
    fn update_from_arg_matches(&mut self, matches: &clap::ArgMatches) -> Result<(), clap::Error> {
        for h in HYPERPARAMETERS {
            if let Some(value) = matches.get_one::<String>(h.name) {
                h.set(&mut self.0, value)
                    .map_err(|e| clap::Error::raw(clap::error::ErrorKind::InvalidValue, e))?;
            }
        }
        Ok(())
    }
}

impl clap::Args for PpoFlags {
    fn augment_args(cmd: clap::Command) -> clap::Command {
        HYPERPARAMETERS.iter().fold(cmd, |cmd, h| {
            // Parse once at the command line, so a bad value is a usage error naming its flag.
            let check = move |s: &str| h.set(&mut PpoConfig::default(), s).map(|()| s.to_string());
            let arg = clap::Arg::new(h.name)
                .long(h.flag())
                .help(h.help)
                .value_name(h.name.to_uppercase())
                .value_parser(check);
            cmd.arg(match h.default {
                Some(d) => arg.default_value(d),
                None => arg,
            })
        })
    }
    fn augment_args_for_update(cmd: clap::Command) -> clap::Command {
        Self::augment_args(cmd)
    }
}
