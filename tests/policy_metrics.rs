//! Timing policies decide from the observation alone; metrics aggregate with Student-t CIs.

mod common;

use ridematch::matching::Mode;
use ridematch::policy::Observation;
use ridematch::policy::{PolicySpec, RuleThresholds};
use ridematch::sim::metrics::{student_t_975, EpisodeMetrics, MeanCi, Summary};
use std::path::Path;

fn obs(since: u32, unmatched: u32, idle: u32) -> Observation {
    Observation {
        t: 100,
        since_last_match_s: since,
        unmatched,
        mean_wait_s: 3.0,
        max_wait_s: 9.0,
        idle_drivers: idle,
        ..Default::default()
    }
}

#[test]
fn policies_follow_their_rules() {
    let data = common::data_dir();
    let parse = |s: &str| PolicySpec::parse(s, Mode::Hailing, &data).unwrap().build();
    let mut fd = parse("first-dispatch");
    assert!(fd.decide(&obs(1, 0, 0)));
    let mut fixed = parse("fixed:15");
    assert!(!fixed.decide(&obs(14, 50, 50)));
    assert!(fixed.decide(&obs(15, 0, 0)));
    let mut rule = parse("rule:10,30");
    assert!(!rule.decide(&obs(5, 20, 9)), "9 matchable pairs < 10");
    assert!(rule.decide(&obs(5, 10, 12)));
    assert!(rule.decide(&obs(30, 0, 0)), "interval cap");
    assert_eq!(rule.name(), "rule:10,30");
}

#[test]
fn rule_without_thresholds_reads_the_tuned_file() {
    let data = common::data_dir();
    for mode in [Mode::Hailing, Mode::Pooling] {
        let spec = PolicySpec::parse("rule", mode, &data).unwrap();
        assert!(matches!(
            spec,
            PolicySpec::Rule(RuleThresholds {
                min_pairs: 1..,
                max_interval_s: 1..
            })
        ));
    }
    let err = PolicySpec::parse("rule", Mode::Hailing, Path::new("/nonexistent")).unwrap_err();
    assert!(format!("{err:#}").contains("tune-rule"));
}

#[test]
fn student_t_quantiles_and_confidence_intervals() {
    assert!((student_t_975(1) - 12.706).abs() < 1e-3);
    assert!((student_t_975(9) - 2.262).abs() < 1e-3);
    assert!((student_t_975(99) - 1.984).abs() < 1e-3);
    // Values 1..=10: mean 5.5, sd 3.0277, CI = 2.262 · 3.0277 / √10 = 2.166.
    let ci = MeanCi::of((1..=10).map(f64::from));
    assert_eq!(ci.mean, 5.5);
    assert!((ci.ci95 - 2.1659).abs() < 1e-3);
    assert_eq!(ci.display(), "5.500±2.166");
    let with_nan = MeanCi::of([1.0, f64::NAN, 3.0]);
    assert_eq!((with_nan.mean, with_nan.n), (2.0, 2));
}

#[test]
fn paired_differences_cancel_the_shared_episode_variation() {
    // Two policies on four episodes: b is always a bit worse than a, by 1, 2, 1, 2 s, while the
    // episodes themselves differ by ±50 s. Separate CIs overlap; the paired CI does not cross 0.
    let a = [100.0, 150.0, 200.0, 120.0];
    let b = [101.0, 152.0, 201.0, 122.0];
    let (ca, cb) = (MeanCi::of(a), MeanCi::of(b));
    assert!(
        ca.mean + ca.ci95 > cb.mean - cb.ci95,
        "separate CIs overlap"
    );
    let d = MeanCi::paired_difference(&a, &b);
    // Differences −1, −2, −1, −2: mean −1.5, sd 0.57735, CI = 3.182 · 0.57735 / 2 = 0.9187.
    assert!((d.mean + 1.5).abs() < 1e-12);
    assert!((d.ci95 - 0.9187).abs() < 1e-3);
    assert!(d.mean + d.ci95 < 0.0);
    // A NaN in either sample drops that pair only.
    let d = MeanCi::paired_difference(&[1.0, f64::NAN, 5.0], &[0.0, 1.0, 2.0]);
    assert_eq!((d.mean, d.n), (2.0, 2));
}

#[test]
fn episode_averages_are_per_served_passenger() {
    let mut m = EpisodeMetrics::new(Mode::Pooling);
    m.requests = 3;
    m.record_served(10.0, 100.0, 20.0);
    m.record_served(20.0, 200.0, 0.0);
    m.cancelled = 1;
    m.unserved_wait_s = 300.0;
    assert_eq!(
        (
            m.avg_matching_s(),
            m.avg_pickup_s(),
            m.avg_detour_s(),
            m.avg_total_waiting_s()
        ),
        (15.0, 150.0, 10.0, 175.0)
    );
    assert_eq!(m.avg_wait_all_requests_s(), (350.0 + 300.0) / 3.0);
    m.record_decision(4);
    m.record_decision(9);
    assert_eq!(m.intervals, vec![5, 5]);
    let s = Summary::of(&[m.clone(), m]);
    assert_eq!(s.avg_total_waiting_s.mean, 175.0);
    assert_eq!(s.interval_histogram, vec![(5, 4)]);
}

#[test]
fn shipped_learned_policies_load_for_their_mode_only() {
    let data = common::data_dir();
    for mode in [Mode::Hailing, Mode::Pooling] {
        let spec = PolicySpec::parse("ppo", mode, &data).unwrap();
        assert_eq!(spec.name(), format!("ppo:ppo-{}", mode.as_str()));
        let other = if mode == Mode::Hailing {
            Mode::Pooling
        } else {
            Mode::Hailing
        };
        let path = ridematch::policy::shipped_ppo_path(&data, mode);
        let err = PolicySpec::parse(&format!("ppo:{}", path.display()), other, &data).unwrap_err();
        assert!(format!("{err:#}").contains("trained for"), "{err:#}");
        // Greedy decisions are a pure function of the observation.
        let mut a = spec.build();
        let mut b = spec.build();
        for since in [1, 10, 30, 60, 120] {
            let o = obs(since, 40, 30);
            assert_eq!(a.decide(&o), b.decide(&o));
        }
    }
    let err = PolicySpec::parse("ppo:/nonexistent.safetensors", Mode::Hailing, &data).unwrap_err();
    assert!(format!("{err:#}").contains("cannot read"), "{err:#}");
    // A corrupt weights file next to a valid description fails with a clear message.
    let dir = tempfile::tempdir().unwrap();
    let shipped = ridematch::policy::shipped_ppo_path(&data, Mode::Hailing);
    std::fs::copy(shipped.with_extension("json"), dir.path().join("bad.json")).unwrap();
    std::fs::write(dir.path().join("bad.safetensors"), b"not really weights").unwrap();
    let err = PolicySpec::parse(
        &format!("ppo:{}", dir.path().join("bad.safetensors").display()),
        Mode::Hailing,
        &data,
    )
    .unwrap_err();
    assert!(
        format!("{err:#}").contains("not a safetensors file"),
        "{err:#}"
    );
}
