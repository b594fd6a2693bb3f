//! Policy specs (`first-dispatch`, `fixed:<k>`, `rule…`, `ppo…`; the table in [`crate::policy`])
//! and the factory that builds a [`TimingPolicy`] from one, reading tuned rules and learned
//! checkpoints from the data directory.

use crate::matching::Mode;
use crate::policy::{Baseline, RuleThresholds, TimingPolicy};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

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

/// Path of the shipped learned policy for `mode` (what `ppo` alone means).
pub fn shipped_ppo_path(data_dir: &Path, mode: Mode) -> std::path::PathBuf {
    data_dir
        .join("policies")
        .join(format!("ppo-{}.safetensors", mode.as_str()))
}

/// Path of the tuned thresholds for `mode` under a data directory: tuned on the `paper` scenario
/// (`scenario` = None, what `rule` reads), or on another scenario (what `rule@<scenario>` reads).
pub fn tuned_rule_path(data_dir: &Path, mode: Mode, scenario: Option<&str>) -> std::path::PathBuf {
    let file = match scenario {
        None => format!("rule-{}.json", mode.as_str()),
        Some(s) => format!("rule-{}-{s}.json", mode.as_str()),
    };
    data_dir.join("policies").join(file)
}

/// A parsed policy spec; builds fresh policy instances (one per episode and thread).
#[derive(Debug, Clone)]
pub enum PolicySpec {
    FirstDispatch,
    Fixed(u32),
    Rule(RuleThresholds),
    /// A learned actor (`ppo:<checkpoint>`), greedy unless `sample`.
    Learned {
        net: std::sync::Arc<crate::policy::learned::ActorNet>,
        spec: String,
        sample: bool,
    },
}

impl PartialEq for PolicySpec {
    fn eq(&self, other: &Self) -> bool {
        self.name() == other.name()
    }
}

impl PolicySpec {
    /// Parses a spec string; `rule` without thresholds reads the tuned file of `mode`.
    pub fn parse(spec: &str, mode: Mode, data_dir: &Path) -> Result<Self> {
        let spec = spec.trim();
        if let Some(baseline) = Baseline::parse(spec) {
            return Ok(match baseline? {
                Baseline::FirstDispatch => PolicySpec::FirstDispatch,
                Baseline::Fixed(k) => PolicySpec::Fixed(k),
                Baseline::Rule(t) => PolicySpec::Rule(t),
            });
        }
        let tuned_on = if spec == "rule" {
            Some(None)
        } else {
            spec.strip_prefix("rule@").map(Some)
        };
        if let Some(scenario) = tuned_on {
            let path = tuned_rule_path(data_dir, mode, scenario);
            let text = std::fs::read_to_string(&path).with_context(|| {
                format!(
                    "`{spec}` needs tuned thresholds in {} (run `ridematch tune-rule --scenario {} --mode {}`)",
                    path.display(),
                    scenario.unwrap_or("paper"),
                    mode.as_str()
                )
            })?;
            let tuned: TunedRule = serde_json::from_str(&text)
                .with_context(|| format!("{} is malformed", path.display()))?;
            return Ok(PolicySpec::Rule(tuned.thresholds));
        }
        let ppo_path = if spec == "ppo" {
            Some(shipped_ppo_path(data_dir, mode))
        } else {
            spec.strip_prefix("ppo:").map(std::path::PathBuf::from)
        };
        if let Some(path) = ppo_path {
            let net = crate::policy::learned::ActorNet::load(&path)
                .with_context(|| format!("`{spec}`"))?;
            crate::policy::learned::ensure_mode(&net, mode, &path)?;
            let stem = path.file_stem().map_or_else(
                || path.display().to_string(),
                |s| s.to_string_lossy().into_owned(),
            );
            let parent = path
                .parent()
                .and_then(|p| p.parent())
                .and_then(|p| p.file_name())
                .map(|p| p.to_string_lossy().into_owned());
            // Short table name: the checkpoint's stem, with its run directory when it has one.
            let name = match parent {
                Some(run) if path.parent().is_some_and(|p| p.ends_with("checkpoints")) => {
                    format!("ppo:{run}/{stem}")
                }
                _ => format!("ppo:{stem}"),
            };
            return Ok(PolicySpec::Learned {
                net: std::sync::Arc::new(net),
                spec: name,
                sample: false,
            });
        }
        bail!("unknown policy `{spec}` (expected first-dispatch, fixed:<k>, rule, rule@<scenario>, rule:<n>,<k>, ppo or ppo:<checkpoint>)")
    }

    /// Learned policies decide by sampling instead of argmax.
    pub fn sampling(self, on: bool) -> Self {
        match self {
            PolicySpec::Learned { net, spec, .. } => PolicySpec::Learned {
                net,
                spec,
                sample: on,
            },
            other => other,
        }
    }

    pub fn build(&self) -> Box<dyn TimingPolicy> {
        match self {
            PolicySpec::FirstDispatch => Box::new(Baseline::FirstDispatch),
            PolicySpec::Fixed(seconds) => Box::new(Baseline::Fixed(*seconds)),
            PolicySpec::Rule(thresholds) => Box::new(Baseline::Rule(*thresholds)),
            PolicySpec::Learned { net, spec, sample } => {
                let name = if *sample {
                    format!("{spec} (sampled)")
                } else {
                    spec.clone()
                };
                Box::new(crate::policy::learned::LearnedPolicy::new(
                    net.clone(),
                    name,
                    *sample,
                ))
            }
        }
    }

    pub fn name(&self) -> String {
        self.build().name()
    }
}
