//! The baseline timing policies — first-dispatch, fixed intervals and the rule — as plain data
//! with their decision. They read no file and need neither torch nor a checkpoint, so scenarios
//! drive their warm-up with them (a scenario's `warmup_policy`) and [`crate::policy`] builds its
//! baselines from them.

use crate::policy::{Observation, TimingPolicy};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

/// Thresholds of the rule-based dynamic policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RuleThresholds {
    /// Match once both pools hold at least this many (requests and idle drivers) …
    pub min_pairs: u32,
    /// … or once this many seconds have passed since the last match.
    pub max_interval_s: u32,
}

/// A baseline with explicit values. (Serialised as `"FirstDispatch"`, `{"Fixed": 30}`, … in run
/// configs and reports.)
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Baseline {
    /// Match every tick.
    FirstDispatch,
    /// Match when ΔT_t ≥ k, i.e. every k seconds.
    Fixed(u32),
    /// Match when min(N_p, N_d) ≥ n or ΔT_t ≥ k.
    Rule(RuleThresholds),
}

impl Baseline {
    /// `first-dispatch`, `fixed:<k>` or `rule:<n>,<k>`; `None` when `spec` is none of these
    /// forms (e.g. `rule` or `ppo`, which [`crate::policy::PolicySpec`] resolves from files).
    pub fn parse(spec: &str) -> Option<Result<Self>> {
        let spec = spec.trim();
        if spec == "first-dispatch" {
            return Some(Ok(Baseline::FirstDispatch));
        }
        if let Some(k) = spec.strip_prefix("fixed:") {
            return Some(parse_fixed(spec, k));
        }
        spec.strip_prefix("rule:")
            .map(|args| parse_rule(spec, args))
    }

    /// [`Baseline::parse`] for places that take nothing else (a scenario's warm-up policy).
    pub fn parse_explicit(spec: &str) -> Result<Self> {
        Baseline::parse(spec).with_context(|| {
            format!("warm-up policy `{spec}`: expected first-dispatch, fixed:<k> or rule:<n>,<k> (a baseline with explicit thresholds)")
        })?
        .with_context(|| format!("warm-up policy `{spec}`"))
    }

    pub fn name(&self) -> String {
        match self {
            Baseline::FirstDispatch => "first-dispatch".into(),
            Baseline::Fixed(k) => format!("fixed:{k}"),
            Baseline::Rule(t) => format!("rule:{},{}", t.min_pairs, t.max_interval_s),
        }
    }

    /// `true` = match now.
    pub fn decide(&self, obs: &Observation) -> bool {
        match self {
            Baseline::FirstDispatch => true,
            Baseline::Fixed(k) => obs.since_last_match_s >= *k,
            Baseline::Rule(t) => {
                obs.unmatched.min(obs.idle_drivers) >= t.min_pairs
                    || obs.since_last_match_s >= t.max_interval_s
            }
        }
    }
}

fn parse_fixed(spec: &str, k: &str) -> Result<Baseline> {
    let k: u32 = k
        .parse()
        .with_context(|| format!("`{spec}`: interval must be a whole number of seconds"))?;
    if k == 0 {
        bail!("`{spec}`: interval must be at least 1 s (fixed:1 = first-dispatch)");
    }
    Ok(Baseline::Fixed(k))
}

fn parse_rule(spec: &str, args: &str) -> Result<Baseline> {
    let (n, k) = args
        .split_once(',')
        .with_context(|| format!("`{spec}`: expected rule:<min_pairs>,<max_interval_s>"))?;
    let min_pairs = n
        .trim()
        .parse()
        .with_context(|| format!("`{spec}`: min_pairs must be a whole number"))?;
    let max_interval_s: u32 = k
        .trim()
        .parse()
        .with_context(|| format!("`{spec}`: max_interval_s must be whole seconds"))?;
    if min_pairs == 0 || max_interval_s == 0 {
        bail!("`{spec}`: thresholds must be at least 1");
    }
    Ok(Baseline::Rule(RuleThresholds {
        min_pairs,
        max_interval_s,
    }))
}

impl TimingPolicy for Baseline {
    fn name(&self) -> String {
        Baseline::name(self)
    }
    fn decide(&mut self, obs: &Observation) -> bool {
        Baseline::decide(self, obs)
    }
}
