//! Text tables in the layout of the paper's Tables II (hailing) and III (pooling), with the drained
//! headline beside the paper's per-served columns.

use crate::eval::experiment::PolicyResult;
use crate::matching::Mode;
use crate::sim::metrics::Yardstick;
use std::fmt::Write;

/// Strategy rows × (avg pickup, avg matching, avg detour, avg total waiting per served, avg waiting
/// over all scored requests) ± 95 % CI, the counts the paper leaves out (served, cancelled,
/// unresolved at the end, decisions per episode), and each policy's paired difference to the best
/// one on `yardstick` (same episodes, so far tighter than the two CIs).
pub fn paper_table(mode: Mode, results: &[PolicyResult], yardstick: Yardstick) -> String {
    let mut s = String::new();
    let w = results
        .iter()
        .map(|r| r.policy.chars().count())
        .max()
        .unwrap_or(0)
        .max(18);
    let _ = writeln!(
        s,
        "{:<w$} {:>20} {:>20} {:>20} {:>24} {:>24} {:>9} {:>10} {:>10} {:>10} {:>18}",
        "Strategy",
        "Avg Pickup (s)",
        "Avg Matching (s)",
        "Avg Detour (s)",
        "Avg Total Waiting (s)",
        "All Requests (s)",
        "Served",
        "Cancelled",
        "Unresolved",
        "Decisions",
        "Δ vs * (paired)"
    );
    let headline = |r: &PolicyResult| yardstick.of_summary(&r.summary).mean;
    let best = results.iter().map(headline).fold(f64::INFINITY, f64::min);
    let per_episode = |r: &PolicyResult| r.per_episode(|e| yardstick.of(e));
    let best_episodes = results
        .iter()
        .find(|r| headline(r) == best)
        .map(per_episode);
    for r in results {
        let m = &r.summary;
        let detour = match mode {
            Mode::Hailing => "-".to_string(),
            Mode::Pooling => m.avg_detour_s.display(),
        };
        let is_best = headline(r) == best;
        let mark = |on: bool| if is_best && on { " *" } else { "" };
        let delta = match &best_episodes {
            Some(b) if !is_best && b.len() == r.episodes.len() => {
                crate::sim::metrics::MeanCi::paired_difference(&per_episode(r), b).display()
            }
            _ => "-".to_string(),
        };
        let _ = writeln!(
            s,
            "{:<w$} {:>20} {:>20} {:>20} {:>24} {:>24} {:>9.1} {:>10.1} {:>10.1} {:>10.1} {:>18}",
            r.policy,
            m.avg_pickup_s.display(),
            m.avg_matching_s.display(),
            detour,
            format!(
                "{}{}",
                m.avg_total_waiting_s.display(),
                mark(yardstick == Yardstick::PerServed)
            ),
            format!(
                "{}{}",
                m.avg_wait_drained_s.display(),
                mark(yardstick == Yardstick::Drained)
            ),
            m.served.mean,
            m.cancelled.mean,
            m.still_waiting.mean,
            m.decisions.mean,
            delta
        );
    }
    let _ = writeln!(
        s,
        "(mean ± 95% CI over episodes; * = best {}; Avg columns per served passenger; All Requests = over every scored\n request, a cancellation charged its wait plus the scenario's penalty, an unresolved one its wait so far; counts per episode;\n Δ = per-episode difference to the * policy on the same episodes, mean ± 95% CI)",
        yardstick.label()
    );
    s
}
