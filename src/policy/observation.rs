//! What a timing policy sees at each tick: the paper's state s_t and the extended fields.

use serde::{Deserialize, Serialize};

/// The match-maker's view at tick t: s_t = [T_t, ΔT_t, N_p, W̄_p, W_max, N_d] (raw units).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Observation {
    /// T_t: seconds since the episode start.
    pub t: u32,
    /// ΔT_t: seconds since the last "match" decision; the episode starts as if one was taken at
    /// t = −1, so `fixed:k` (match when ΔT ≥ k) matches at t = k−1, 2k−1, …
    pub since_last_match_s: u32,
    /// N_p: unmatched requests.
    pub unmatched: u32,
    /// W̄_p: mean wait of unmatched requests, seconds (0 when none).
    pub mean_wait_s: f64,
    /// W_max: longest wait among unmatched requests, seconds (0 when none).
    pub max_wait_s: f64,
    /// N_d: idle drivers.
    pub idle_drivers: u32,
    // --- What a dispatcher also sees (the extended observation; not in the paper's s_t) ---
    /// Time of day of this tick, seconds after midnight.
    #[serde(default)]
    pub clock_s: u32,
    /// Requests that arrived in the last [`RECENT_S`] seconds (this tick included).
    #[serde(default)]
    pub arrivals_recent: u32,
    /// Idle drivers now minus [`RECENT_S`] seconds ago (or at the window's start, if later).
    #[serde(default)]
    pub idle_trend: i32,
    /// Seconds since a match last dispatched at least one request (ΔT_t counts from the last
    /// "match" decision, which may have found nothing to match).
    #[serde(default)]
    pub since_dispatch_s: u32,
    /// The batch a match now would make; filled only for policies that ask for it
    /// ([`crate::policy::TimingPolicy::wants_preview`]), as it costs one matching per tick.
    #[serde(default)]
    pub preview: Option<MatchPreview>,
}

/// How far back the extended observation's rates and trends look, seconds.
pub const RECENT_S: u32 = 60;

/// The batch a match at this tick would produce (the potential of PBRS is computed from the same).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct MatchPreview {
    /// Requests it would dispatch.
    pub riders: u32,
    /// Its f_pick (per the world's pickup cost) and f_detour, seconds.
    pub f_pick_s: f64,
    pub f_detour_s: f64,
}

impl Observation {
    /// s_t of a pool at tick `t`: `last_match` = tick of the last match decision (−1 before the
    /// first), `request_ticks` = request tick of every unmatched request. The one definition the
    /// world and the `match_maker` node share, so both see bit-identical observations.
    pub fn of_pool(
        t: u32,
        last_match: i64,
        request_ticks: impl Iterator<Item = u32>,
        idle_drivers: usize,
    ) -> Self {
        let (mut n, mut sum, mut max) = (0u64, 0u64, 0u32);
        for rt in request_ticks {
            let wait = t.saturating_sub(rt);
            n += 1;
            sum += wait as u64;
            max = max.max(wait);
        }
        Observation {
            t,
            since_last_match_s: (t as i64 - last_match) as u32,
            unmatched: n as u32,
            mean_wait_s: if n == 0 { 0.0 } else { sum as f64 / n as f64 },
            max_wait_s: max as f64,
            idle_drivers: idle_drivers as u32,
            ..Default::default()
        }
    }

    pub fn to_array(&self) -> [f64; 6] {
        [
            self.t as f64,
            self.since_last_match_s as f64,
            self.unmatched as f64,
            self.mean_wait_s,
            self.max_wait_s,
            self.idle_drivers as f64,
        ]
    }
}
