//! Metrics (docs/ARCHITECTURE.md, "Metrics"): per passenger within an episode, then mean ± 95 % CI
//! over episodes.
//!
//! Counting rules (only *scored* requests count: those arriving in the scenario's scored window,
//! see [`crate::sim::world`]; warm-up and post-window arrivals are served but never counted):
//! * **Headline — drained average total waiting** ([`EpisodeMetrics::avg_wait_drained_s`]): over
//!   *every* scored request, served ones count matching + pickup + detour, a cancelled one its
//!   `cancel_after_s` of waiting plus the scenario's `cancel_penalty_s`, one still unresolved at the
//!   end (only possible without drain) the time it waited so far (then the number is a lower
//!   bound). With drain nothing is unresolved, so a policy cannot look better by leaving work at
//!   the horizon.
//! * A passenger counts as **served** when matched within the episode. Its pickup time and detour
//!   are fixed at that moment (vehicles are never re-routed), so a passenger matched near the end
//!   counts even if the pickup falls after the episode.
//! * **Cancelled** passengers (unmatched 300 s after the request) and passengers **still waiting**
//!   unmatched when the episode ends are counted, but excluded from the per-passenger averages —
//!   their matching time is censored. Both counts are reported beside the averages.
//! * Pickup time = drive from the driver's position to the passenger's origin (for the second rider
//!   of a pair: via the first pickup) / speed. Detour delay = in-vehicle distance beyond riding
//!   alone / speed (0 when not pooled). Total waiting = matching + pickup + detour.
//! * The JSON output adds `avg_wait_all_requests_s`: served passengers count their total waiting,
//!   cancelled ones the 300 s they waited, those still waiting at the end the time waited so far.
//!   It is a lower bound (the still-waiting have no pickup time yet), so the tables keep the
//!   paper's per-served averages and show the served / cancelled / still-waiting counts beside them.
//! * Driver idle time: seconds from becoming idle to being matched or leaving; drivers idle at
//!   the end contribute their (censored) time so far.

use crate::matching::Mode;
use serde::{Deserialize, Serialize};

/// One episode's tallies.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    pub mode: Mode,
    pub ticks: u32,
    pub requests: u64,
    pub served: u64,
    /// Served passengers who shared their vehicle (pooling).
    #[serde(default)]
    pub pooled: u64,
    pub cancelled: u64,
    pub still_waiting: u64,
    pub dropped_off: u64,
    pub total_matching_s: f64,
    pub total_pickup_s: f64,
    pub total_detour_s: f64,
    /// Waiting of unserved requests: cancelled (their full wait) and still waiting (so far).
    pub unserved_wait_s: f64,
    pub drivers_arrived: u64,
    pub driver_matches: u64,
    pub drivers_left: u64,
    pub driver_idle_s: f64,
    /// Times a driver became idle (arrivals, plus returns in a persistent fleet).
    pub idle_spells: u64,
    /// Seconds added to each cancellation in the drained metric (the scenario's `cancel_penalty_s`).
    #[serde(default)]
    pub cancel_penalty_s: f64,
    /// Number of "match" decisions.
    pub decisions: u64,
    /// Seconds between consecutive "match" decisions (the first counted from t = −1).
    pub intervals: Vec<u32>,
    #[serde(skip)]
    last_decision: Option<u32>,
}

impl EpisodeMetrics {
    pub fn new(mode: Mode) -> Self {
        EpisodeMetrics {
            mode,
            ticks: 0,
            requests: 0,
            served: 0,
            pooled: 0,
            cancelled: 0,
            still_waiting: 0,
            dropped_off: 0,
            total_matching_s: 0.0,
            total_pickup_s: 0.0,
            total_detour_s: 0.0,
            unserved_wait_s: 0.0,
            drivers_arrived: 0,
            driver_matches: 0,
            drivers_left: 0,
            driver_idle_s: 0.0,
            idle_spells: 0,
            cancel_penalty_s: 0.0,
            decisions: 0,
            intervals: Vec::new(),
            last_decision: None,
        }
    }

    pub fn record_served(&mut self, matching_s: f64, pickup_s: f64, detour_s: f64) {
        self.served += 1;
        self.total_matching_s += matching_s;
        self.total_pickup_s += pickup_s;
        self.total_detour_s += detour_s;
    }

    /// A "match" decision at tick `t`, its interval counted from the previous recorded one (the
    /// first from t = −1).
    pub fn record_decision(&mut self, t: u32) {
        let since = self.last_decision.map_or(t as i64 + 1, |l| (t - l) as i64);
        self.record_decision_after(t, since as u32);
    }

    /// A "match" decision at tick `t`, `since_last_match_s` after the previous match (which may
    /// have been an unrecorded warm-up decision).
    pub fn record_decision_after(&mut self, t: u32, since_last_match_s: u32) {
        self.decisions += 1;
        self.intervals.push(since_last_match_s);
        self.last_decision = Some(t);
    }

    pub fn total_waiting_s(&self) -> f64 {
        self.total_matching_s + self.total_pickup_s + self.total_detour_s
    }

    fn per_served(&self, total: f64) -> f64 {
        if self.served == 0 {
            f64::NAN
        } else {
            total / self.served as f64
        }
    }

    pub fn avg_pickup_s(&self) -> f64 {
        self.per_served(self.total_pickup_s)
    }
    pub fn avg_matching_s(&self) -> f64 {
        self.per_served(self.total_matching_s)
    }
    pub fn avg_detour_s(&self) -> f64 {
        self.per_served(self.total_detour_s)
    }
    pub fn avg_total_waiting_s(&self) -> f64 {
        self.per_served(self.total_waiting_s())
    }
    /// Mean wait over every request of the episode, served or not (see the module docs).
    pub fn avg_wait_all_requests_s(&self) -> f64 {
        if self.requests == 0 {
            f64::NAN
        } else {
            (self.total_waiting_s() + self.unserved_wait_s) / self.requests as f64
        }
    }
    /// The headline: mean total waiting over every scored request, cancellations charged their
    /// wait plus the penalty (see the module docs).
    pub fn avg_wait_drained_s(&self) -> f64 {
        if self.requests == 0 {
            f64::NAN
        } else {
            (self.total_waiting_s()
                + self.unserved_wait_s
                + self.cancelled as f64 * self.cancel_penalty_s)
                / self.requests as f64
        }
    }

    /// Mean idle time per idle spell (arrival or return to idle, ended by a match, a departure,
    /// or censored at the episode end).
    pub fn avg_driver_idle_s(&self) -> f64 {
        if self.idle_spells == 0 {
            f64::NAN
        } else {
            self.driver_idle_s / self.idle_spells as f64
        }
    }
}

/// Mean and half-width of the 95 % confidence interval (Student t) of a sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MeanCi {
    pub mean: f64,
    pub ci95: f64,
    pub n: usize,
}

impl MeanCi {
    /// Ignores NaN entries (e.g. episodes that served nobody).
    pub fn of(values: impl IntoIterator<Item = f64>) -> Self {
        let v: Vec<f64> = values.into_iter().filter(|x| !x.is_nan()).collect();
        let n = v.len();
        if n == 0 {
            return MeanCi {
                mean: f64::NAN,
                ci95: f64::NAN,
                n,
            };
        }
        let mean = v.iter().sum::<f64>() / n as f64;
        if n == 1 {
            return MeanCi {
                mean,
                ci95: f64::NAN,
                n,
            };
        }
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        MeanCi {
            mean,
            ci95: student_t_975(n - 1) * (var / n as f64).sqrt(),
            n,
        }
    }

    /// Mean ± CI of the per-episode differences `a[i] − b[i]` of two policies run on the same
    /// episodes (common random numbers): far tighter than comparing two separate CIs, because the
    /// episode-to-episode variation both policies share cancels. Pairs with a NaN are skipped.
    pub fn paired_difference(a: &[f64], b: &[f64]) -> Self {
        assert_eq!(a.len(), b.len(), "paired samples must have the same length");
        MeanCi::of(a.iter().zip(b).map(|(x, y)| x - y))
    }

    /// `mean±ci` with three decimals, as in the paper's tables.
    pub fn display(&self) -> String {
        if self.ci95.is_nan() {
            format!("{:.3}", self.mean)
        } else {
            format!("{:.3}±{:.3}", self.mean, self.ci95)
        }
    }
}

/// 97.5 % quantile of Student's t with `dof` degrees of freedom.
pub fn student_t_975(dof: usize) -> f64 {
    use statrs::distribution::{ContinuousCDF, StudentsT};
    StudentsT::new(0.0, 1.0, dof as f64)
        .map(|t| t.inverse_cdf(0.975))
        .unwrap_or(f64::NAN)
}

/// Mean ± CI over episodes of every reported metric.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    pub episodes: usize,
    pub avg_pickup_s: MeanCi,
    pub avg_matching_s: MeanCi,
    pub avg_detour_s: MeanCi,
    pub avg_total_waiting_s: MeanCi,
    pub avg_wait_all_requests_s: MeanCi,
    /// The headline metric ([`EpisodeMetrics::avg_wait_drained_s`]).
    pub avg_wait_drained_s: MeanCi,
    pub total_pickup_s: MeanCi,
    pub total_matching_s: MeanCi,
    pub total_detour_s: MeanCi,
    pub total_waiting_s: MeanCi,
    pub requests: MeanCi,
    pub served: MeanCi,
    pub cancelled: MeanCi,
    pub still_waiting: MeanCi,
    pub drivers_arrived: MeanCi,
    pub avg_driver_idle_s: MeanCi,
    pub decisions: MeanCi,
    /// Histogram of decision intervals over all episodes: (interval s, count), ascending.
    pub interval_histogram: Vec<(u32, u64)>,
}

impl Summary {
    pub fn of(episodes: &[EpisodeMetrics]) -> Self {
        let m = |f: &dyn Fn(&EpisodeMetrics) -> f64| MeanCi::of(episodes.iter().map(f));
        let mut hist = std::collections::BTreeMap::new();
        for e in episodes {
            for &i in &e.intervals {
                *hist.entry(i).or_insert(0u64) += 1;
            }
        }
        Summary {
            episodes: episodes.len(),
            avg_pickup_s: m(&|e| e.avg_pickup_s()),
            avg_matching_s: m(&|e| e.avg_matching_s()),
            avg_detour_s: m(&|e| e.avg_detour_s()),
            avg_total_waiting_s: m(&|e| e.avg_total_waiting_s()),
            avg_wait_all_requests_s: m(&|e| e.avg_wait_all_requests_s()),
            avg_wait_drained_s: m(&|e| e.avg_wait_drained_s()),
            total_pickup_s: m(&|e| e.total_pickup_s),
            total_matching_s: m(&|e| e.total_matching_s),
            total_detour_s: m(&|e| e.total_detour_s),
            total_waiting_s: m(&|e| e.total_waiting_s()),
            requests: m(&|e| e.requests as f64),
            served: m(&|e| e.served as f64),
            cancelled: m(&|e| e.cancelled as f64),
            still_waiting: m(&|e| e.still_waiting as f64),
            drivers_arrived: m(&|e| e.drivers_arrived as f64),
            avg_driver_idle_s: m(&|e| e.avg_driver_idle_s()),
            decisions: m(&|e| e.decisions as f64),
            interval_histogram: hist.into_iter().collect(),
        }
    }
}

/// Which number ranks the policies (the `*` and the paired Δ column).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Yardstick {
    /// Average total waiting over every scored request, cancellations charged (drained scenarios).
    Drained,
    /// The paper's average total waiting per served passenger (scenarios without drain, e.g. `paper`).
    PerServed,
}

impl Yardstick {
    /// The headline of a scenario: drained when it drains, the paper's per-served metric otherwise.
    pub fn for_drain(drain: bool) -> Self {
        if drain {
            Yardstick::Drained
        } else {
            Yardstick::PerServed
        }
    }

    pub fn of(self, e: &EpisodeMetrics) -> f64 {
        match self {
            Yardstick::Drained => e.avg_wait_drained_s(),
            Yardstick::PerServed => e.avg_total_waiting_s(),
        }
    }

    /// The same metric over episodes (mean ± CI of the episodes' values).
    pub fn of_summary(self, s: &Summary) -> MeanCi {
        match self {
            Yardstick::Drained => s.avg_wait_drained_s,
            Yardstick::PerServed => s.avg_total_waiting_s,
        }
    }

    pub fn label(self) -> &'static str {
        match self {
            Yardstick::Drained => "average total waiting over all scored requests (drained)",
            Yardstick::PerServed => "average total waiting per served passenger (the paper's)",
        }
    }
}
