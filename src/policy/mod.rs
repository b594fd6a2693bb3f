//! Timing policies: given the observation s_t, match now or wait.
//!
//! | spec | rule |
//! |---|---|
//! | `first-dispatch` | match every tick |
//! | `fixed:<k>` | match when ΔT_t ≥ k, i.e. every k seconds (t = k−1, 2k−1, …) |
//! | `rule:<n>,<k>` | match when min(N_p, N_d) ≥ n (n matchable pairs have accumulated), or ΔT_t ≥ k |
//! | `rule` | `rule:` with the thresholds tuned by `ridematch tune-rule` on `paper`, read from `data/policies/rule-<mode>.json` |
//! | `rule@<scenario>` | the thresholds tuned on another scenario, `data/policies/rule-<mode>-<scenario>.json` |
//!
//! The rule is a fixed interval that fires early when the pools are rich: `rule:∞,k` = `fixed:k`.
//! A rule on the oldest wait (W_max) was tried first and dropped: with supply below demand the
//! pool keeps a backlog of requests no driver can serve yet, W_max stays near its cap, and the rule
//! degenerates to first-dispatch (best tuned W_max rule on the training seeds: 133 s average total
//! waiting against 117 s for `fixed:30`).
//!
//! | `ppo:<checkpoint>` | a learned actor ([`crate::policy::learned`]), greedy; `simulate --sample` samples instead |
//! | `ppo` | the shipped learned policy of the mode, `data/policies/ppo-<mode>.safetensors` |
//!
//! Every policy sees only the [`Observation`]; the preview in it is filled for policies that ask
//! ([`TimingPolicy::wants_preview`]).

pub mod baseline;
pub mod features;
pub mod learned;
mod observation;
mod spec;

pub use baseline::{Baseline, RuleThresholds};
pub use observation::{MatchPreview, Observation, RECENT_S};
pub use spec::{shipped_ppo_path, tuned_rule_path, PolicySpec, TunedRule};

/// Decides, every tick, whether to run the matcher.
pub trait TimingPolicy: Send {
    /// Short name for tables (the spec it was built from).
    fn name(&self) -> String;
    /// `true` = match now (action 1), `false` = wait (action 0).
    fn decide(&mut self, obs: &Observation) -> bool;
    /// Called before each episode with its seed (stochastic policies seed their RNG from it).
    fn reset(&mut self, _episode_seed: u64) {}
    /// Whether `decide` needs [`Observation::preview`] (the batch a match now would make): the
    /// caller then runs one matching per tick to fill it.
    fn wants_preview(&self) -> bool {
        false
    }
}
