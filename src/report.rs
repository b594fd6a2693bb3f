//! Text tables in the layout of the paper's Tables II (hailing) and III (pooling).

use crate::experiment::PolicyResult;
use crate::matching::Mode;
use std::fmt::Write;

/// Strategy rows × (avg pickup, avg matching, avg detour, avg total waiting) ± 95 % CI, plus the
/// counts the paper leaves out (served, cancelled, still waiting, decisions per episode), and each
/// policy's paired difference to the best one (same episodes, so far tighter than the two CIs).
pub fn paper_table(mode: Mode, results: &[PolicyResult]) -> String {
    let mut s = String::new();
    let w = results.iter().map(|r| r.policy.chars().count()).max().unwrap_or(0).max(18);
    let _ = writeln!(
        s,
        "{:<w$} {:>20} {:>20} {:>20} {:>24} {:>9} {:>10} {:>8} {:>10} {:>18}",
        "Strategy",
        "Avg Pickup (s)",
        "Avg Matching (s)",
        "Avg Detour (s)",
        "Avg Total Waiting (s)",
        "Served",
        "Cancelled",
        "Waiting",
        "Decisions",
        "Δ vs * (paired)"
    );
    let best = results
        .iter()
        .map(|r| r.summary.avg_total_waiting_s.mean)
        .fold(f64::INFINITY, f64::min);
    let waiting = |r: &PolicyResult| r.per_episode(|e| e.avg_total_waiting_s());
    let best_episodes = results.iter().find(|r| r.summary.avg_total_waiting_s.mean == best).map(waiting);
    for r in results {
        let m = &r.summary;
        let detour = match mode {
            Mode::Hailing => "-".to_string(),
            Mode::Pooling => m.avg_detour_s.display(),
        };
        let is_best = m.avg_total_waiting_s.mean == best;
        let mark = if is_best { " *" } else { "" };
        let delta = match &best_episodes {
            Some(b) if !is_best && b.len() == r.episodes.len() => crate::metrics::MeanCi::paired_difference(&waiting(r), b).display(),
            _ => "-".to_string(),
        };
        let _ = writeln!(
            s,
            "{:<w$} {:>20} {:>20} {:>20} {:>24} {:>9.1} {:>10.1} {:>8.1} {:>10.1} {:>18}",
            r.policy,
            m.avg_pickup_s.display(),
            m.avg_matching_s.display(),
            detour,
            format!("{}{}", m.avg_total_waiting_s.display(), mark),
            m.served.mean,
            m.cancelled.mean,
            m.still_waiting.mean,
            m.decisions.mean,
            delta
        );
    }
    let _ = writeln!(
        s,
        "(mean ± 95% CI over episodes; * = lowest average total waiting time; counts are per episode;\n Δ = per-episode difference in average total waiting to the * policy on the same episodes, mean ± 95% CI)"
    );
    s
}
