//! The observation vector a learned policy sees: which fields ([`Features`]) and the scales that
//! bring them to O(1) ([`ObsScales`], [`normalise`]). Training and inference share this one
//! definition, so a checkpoint always sees what it was trained on.

use crate::policy::Observation;
use serde::{Deserialize, Serialize};

choices! {
    /// Which observation the policy sees.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "lowercase")]
    pub enum Features {
        /// The paper's six: [T_t, ΔT_t, N_p, W̄_p, W_max, N_d].
        Paper = "paper",
        /// The six, then time of day, arrivals of the last minute, idle-driver trend over the last
        /// minute, time since the last dispatch, and the batch a match now would make: the fraction of
        /// waiting requests it dispatches, its f_pick and its f_detour per dispatched rider.
        Extended = "extended",
    }
    default = Paper;
}

impl Features {
    /// Length of the observation vector.
    pub fn dim(self) -> usize {
        match self {
            Features::Paper => 6,
            Features::Extended => 13,
        }
    }
    pub fn as_str(self) -> &'static str {
        match self {
            Features::Paper => "paper",
            Features::Extended => "extended",
        }
    }
    /// Whether the observation needs [`Observation::preview`] (one matching per tick).
    pub fn needs_preview(self) -> bool {
        self == Features::Extended
    }
}

/// Scales that bring the observation to O(1) for the network:
/// T_t / duration, ΔT_t / 60 s, N_p and N_d / (expected requests per 60 s of the scenario),
/// W̄_p and W_max / cancellation time (300 s); extended: (hour of day − 12) / 12, arrivals and the
/// idle trend of the last minute / the same count, time since the last dispatch / 60 s, the
/// preview's dispatched fraction as is and its per-rider f_pick and f_detour / 300 s.
/// They depend on the scenario only, never on the episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ObsScales {
    /// Show the policy 0 instead of T_t (`train --observe-time off`, not in the paper): it then
    /// cannot tell that the horizon is near. Absent in older checkpoints = false.
    #[serde(default)]
    pub hide_time: bool,
    /// Absent in older checkpoints = the paper's six.
    #[serde(default)]
    pub features: Features,
    pub duration_s: f64,
    pub interval_s: f64,
    pub count: f64,
    pub wait_s: f64,
}

impl ObsScales {
    pub fn dim(&self) -> usize {
        self.features.dim()
    }
}

/// The normalised observation the policy network sees (length [`ObsScales::dim`]).
pub fn normalise(obs: &Observation, s: &ObsScales) -> Vec<f32> {
    let mut x = Vec::with_capacity(s.dim());
    normalise_into(obs, s, &mut x);
    x
}

/// [`normalise`], appending to `out`.
pub fn normalise_into(obs: &Observation, s: &ObsScales, out: &mut Vec<f32>) {
    let t = if s.hide_time {
        0.0
    } else {
        obs.t as f64 / s.duration_s
    };
    let paper = [
        t,
        obs.since_last_match_s as f64 / s.interval_s,
        obs.unmatched as f64 / s.count,
        obs.mean_wait_s / s.wait_s,
        obs.max_wait_s / s.wait_s,
        obs.idle_drivers as f64 / s.count,
    ];
    out.extend(paper.iter().map(|&v| v as f32));
    if s.features == Features::Extended {
        let p = obs.preview.unwrap_or_default();
        let per_rider = |v: f64| {
            if p.riders == 0 {
                0.0
            } else {
                v / p.riders as f64 / s.wait_s
            }
        };
        let extended = [
            (obs.clock_s as f64 / 3600.0 - 12.0) / 12.0,
            obs.arrivals_recent as f64 / s.count,
            obs.idle_trend as f64 / s.count,
            obs.since_dispatch_s as f64 / s.interval_s,
            p.riders as f64 / obs.unmatched.max(1) as f64,
            per_rider(p.f_pick_s),
            per_rider(p.f_detour_s),
        ];
        out.extend(extended.iter().map(|&v| v as f32));
    }
}
