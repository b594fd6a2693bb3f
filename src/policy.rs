//! Timing policies: given the observation s_t, match now or wait.
//!
//! | spec | rule |
//! |---|---|
//! | `first-dispatch` | match every tick |
//! | `fixed:<k>` | match when ΔT_t ≥ k, i.e. every k seconds (t = k−1, 2k−1, …) |
//! | `rule:<n>,<w>` | match when there is a driver and a request, and N_p ≥ n or W_max ≥ w |
//! | `rule` | `rule:` with the thresholds tuned by `ridematch tune-rule`, read from `data/policies/rule-<mode>.json` |
//!
//! Every policy sees only the [`Observation`]. The learned policy (`ppo:<checkpoint>`) implements
//! the same trait.

use crate::matching::Mode;
use crate::world::Observation;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Decides, every tick, whether to run the matcher.
pub trait TimingPolicy: Send {
    /// Short name for tables (the spec it was built from).
    fn name(&self) -> String;
    /// `true` = match now (action 1), `false` = wait (action 0).
    fn decide(&mut self, obs: &Observation) -> bool;
}

pub struct FirstDispatch;

impl TimingPolicy for FirstDispatch {
    fn name(&self) -> String {
        "first-dispatch".into()
    }
    fn decide(&mut self, _obs: &Observation) -> bool {
        true
    }
}

pub struct FixedInterval {
    pub seconds: u32,
}

impl TimingPolicy for FixedInterval {
    fn name(&self) -> String {
        format!("fixed:{}", self.seconds)
    }
    fn decide(&mut self, obs: &Observation) -> bool {
        obs.since_last_match_s >= self.seconds
    }
}

/// Thresholds of the rule-based dynamic policy.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RuleThresholds {
    /// Match once this many requests are unmatched …
    pub min_pool: u32,
    /// … or once the oldest unmatched request has waited this long (seconds).
    pub max_wait_s: u32,
}

pub struct RuleBased {
    pub thresholds: RuleThresholds,
}

impl TimingPolicy for RuleBased {
    fn name(&self) -> String {
        format!("rule:{},{}", self.thresholds.min_pool, self.thresholds.max_wait_s)
    }
    fn decide(&mut self, obs: &Observation) -> bool {
        obs.idle_drivers > 0
            && obs.unmatched > 0
            && (obs.unmatched >= self.thresholds.min_pool || obs.max_wait_s >= self.thresholds.max_wait_s as f64)
    }
}

/// The file `tune-rule` writes and `rule` reads.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TunedRule {
    pub mode: Mode,
    pub thresholds: RuleThresholds,
    /// Mean average total waiting time of the winner on the tuning episodes, seconds.
    pub avg_total_waiting_s: f64,
    /// How it was tuned (command line, seeds, grid), for provenance.
    pub tuned_with: String,
}

/// Path of the tuned thresholds for `mode` under a data directory.
pub fn tuned_rule_path(data_dir: &Path, mode: Mode) -> std::path::PathBuf {
    data_dir.join("policies").join(format!("rule-{}.json", mode.as_str()))
}

/// A parsed policy spec; builds fresh policy instances (one per episode and thread).
#[derive(Debug, Clone, PartialEq)]
pub enum PolicySpec {
    FirstDispatch,
    Fixed(u32),
    Rule(RuleThresholds),
}

impl PolicySpec {
    /// Parses a spec string; `rule` without thresholds reads the tuned file of `mode`.
    pub fn parse(spec: &str, mode: Mode, data_dir: &Path) -> Result<Self> {
        let spec = spec.trim();
        if spec == "first-dispatch" {
            return Ok(PolicySpec::FirstDispatch);
        }
        if let Some(k) = spec.strip_prefix("fixed:") {
            let k: u32 = k.parse().with_context(|| format!("`{spec}`: interval must be a whole number of seconds"))?;
            if k == 0 {
                bail!("`{spec}`: interval must be at least 1 s (fixed:1 = first-dispatch)");
            }
            return Ok(PolicySpec::Fixed(k));
        }
        if spec == "rule" {
            let path = tuned_rule_path(data_dir, mode);
            let text = std::fs::read_to_string(&path).with_context(|| {
                format!("`rule` needs tuned thresholds in {} (run `ridematch tune-rule --mode {}`)", path.display(), mode.as_str())
            })?;
            let tuned: TunedRule = serde_json::from_str(&text).with_context(|| format!("{} is malformed", path.display()))?;
            return Ok(PolicySpec::Rule(tuned.thresholds));
        }
        if let Some(args) = spec.strip_prefix("rule:") {
            let (n, w) = args.split_once(',').with_context(|| format!("`{spec}`: expected rule:<min_pool>,<max_wait_s>"))?;
            let min_pool = n.trim().parse().with_context(|| format!("`{spec}`: min_pool must be a whole number"))?;
            let max_wait_s = w.trim().parse().with_context(|| format!("`{spec}`: max_wait_s must be whole seconds"))?;
            return Ok(PolicySpec::Rule(RuleThresholds { min_pool, max_wait_s }));
        }
        if spec.starts_with("ppo:") {
            bail!("`{spec}`: learned policies are not available in this build");
        }
        bail!("unknown policy `{spec}` (expected first-dispatch, fixed:<k>, rule, rule:<n>,<w> or ppo:<checkpoint>)")
    }

    pub fn build(&self) -> Box<dyn TimingPolicy> {
        match *self {
            PolicySpec::FirstDispatch => Box::new(FirstDispatch),
            PolicySpec::Fixed(seconds) => Box::new(FixedInterval { seconds }),
            PolicySpec::Rule(thresholds) => Box::new(RuleBased { thresholds }),
        }
    }

    pub fn name(&self) -> String {
        self.build().name()
    }
}
