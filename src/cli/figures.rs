//! `ridematch figures`: the trade-off curve of fixed intervals and the matching-interval histograms
//! of policies, per scenario, as SVG (the CLI owns plotting; the library only computes).

use anyhow::{Context, Result};
use plotters::prelude::*;
use ridematch::data;
use ridematch::eval::experiment::{compare, PolicyResult};
use ridematch::eval::headroom::{lookahead_episode, Lookahead};
use ridematch::matching::Mode;
use ridematch::policy::PolicySpec;
use ridematch::sim::metrics::Yardstick;
use ridematch::sim::metrics::{MeanCi, Summary};
use ridematch::sim::scenario::{episode_seed, ScenarioSpec, SeedPurpose, Setup};
use std::path::Path;
use std::path::PathBuf;

/// Fixed intervals on the trade-off curve, seconds (1 = first-dispatch).
pub const CURVE_INTERVALS: [u32; 11] = [1, 5, 10, 15, 20, 30, 40, 60, 80, 90, 120];

fn fixed(k: u32) -> PolicySpec {
    if k == 1 {
        PolicySpec::FirstDispatch
    } else {
        PolicySpec::Fixed(k)
    }
}

/// One mode's curve: (interval, per-served mean ± CI, headline mean ± CI).
struct Curve {
    mode: Mode,
    points: Vec<(u32, MeanCi, MeanCi)>,
}

/// A CI that plotters can draw: no error bar when it is undefined (one episode). NaN coordinates
/// must never reach the backend (its line drawing does not terminate on them).
fn drawable(m: MeanCi) -> MeanCi {
    MeanCi {
        ci95: if m.ci95.is_finite() { m.ci95 } else { 0.0 },
        ..m
    }
}

fn curve(setup: &Setup, episodes: u64, seed: u64, bar: &indicatif::ProgressBar) -> Result<Curve> {
    let specs: Vec<PolicySpec> = CURVE_INTERVALS.iter().map(|&k| fixed(k)).collect();
    let results = compare(
        setup,
        &specs,
        episodes,
        SeedPurpose::Evaluation,
        seed,
        Some(&|n| bar.inc(n)),
    )?;
    let yardstick = Yardstick::for_drain(setup.spec.drain);
    let points = CURVE_INTERVALS
        .iter()
        .zip(&results)
        .map(|(&k, r)| {
            (
                k,
                drawable(r.summary.avg_total_waiting_s),
                drawable(MeanCi::of(r.per_episode(|e| yardstick.of(e)))),
            )
        })
        .collect();
    Ok(Curve {
        mode: setup.world.params.mode,
        points,
    })
}

fn plot_curves(spec: &ScenarioSpec, curves: &[Curve], path: &Path) -> Result<()> {
    let root = SVGBackend::new(path, (1100, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, curves.len()));
    let headline = if spec.drain {
        "all scored requests (drained)"
    } else {
        "all scored requests (unresolved: wait so far)"
    };
    for (area, c) in panels.iter().zip(curves) {
        let ys = c
            .points
            .iter()
            .flat_map(|(_, a, b)| {
                [
                    a.mean - a.ci95,
                    a.mean + a.ci95,
                    b.mean - b.ci95,
                    b.mean + b.ci95,
                ]
            })
            .filter(|v| v.is_finite());
        let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
            (l.min(v), h.max(v))
        });
        anyhow::ensure!(
            lo.is_finite() && hi.is_finite(),
            "nothing to plot for {} ride-{}",
            spec.name,
            c.mode.as_str()
        );
        let pad = (hi - lo).max(1.0) * 0.08;
        let x_max = *CURVE_INTERVALS.last().expect("not empty") as f64 + 5.0;
        let mut chart = ChartBuilder::on(area)
            .caption(
                format!("{}: ride-{}", spec.name, c.mode.as_str()),
                ("sans-serif", 20),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..x_max, (lo - pad)..(hi + pad))?;
        chart
            .configure_mesh()
            .x_desc("fixed matching interval (s)")
            .y_desc("average total waiting (s)")
            .draw()?;
        for (label, colour, pick) in [
            ("per served passenger (paper)", BLUE, 0usize),
            (headline, RED, 1),
        ] {
            let pts: Vec<(f64, MeanCi)> = c
                .points
                .iter()
                .map(|(k, a, b)| (*k as f64, if pick == 0 { *a } else { *b }))
                .filter(|(_, m)| m.mean.is_finite())
                .collect();
            chart
                .draw_series(LineSeries::new(
                    pts.iter().map(|(x, m)| (*x, m.mean)),
                    colour.stroke_width(2),
                ))?
                .label(label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
            chart.draw_series(pts.iter().map(|(x, m)| {
                ErrorBar::new_vertical(
                    *x,
                    m.mean - m.ci95,
                    m.mean,
                    m.mean + m.ci95,
                    colour.filled(),
                    6,
                )
            }))?;
            chart.draw_series(
                pts.iter()
                    .map(|(x, m)| Circle::new((*x, m.mean), 3, colour.filled())),
            )?;
        }
        chart
            .configure_series_labels()
            .border_style(BLACK)
            .background_style(WHITE.mix(0.9))
            .draw()?;
    }
    root.present()
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

/// Matching-interval histograms (share of decisions per interval bucket), one series per policy.
fn plot_intervals(
    spec: &ScenarioSpec,
    mode: Mode,
    rows: &[(String, Summary)],
    path: &Path,
) -> Result<()> {
    const EDGES: [u32; 12] = [1, 2, 5, 10, 15, 20, 30, 40, 60, 90, 120, u32::MAX];
    let label = |i: usize| match (EDGES[i], EDGES[i + 1]) {
        (a, b) if b == a + 1 => format!("{a}"),
        (a, u32::MAX) => format!("≥{a}"),
        (a, b) => format!("{a}–{}", b - 1),
    };
    let buckets = EDGES.len() - 1;
    let shares: Vec<Vec<f64>> = rows
        .iter()
        .map(|(_, s)| {
            let mut v = vec![0.0; buckets];
            let total: u64 = s.interval_histogram.iter().map(|h| h.1).sum();
            for &(i, n) in &s.interval_histogram {
                if let Some(b) = (0..buckets).find(|&b| i >= EDGES[b] && i < EDGES[b + 1]) {
                    v[b] += n as f64 / total.max(1) as f64;
                }
            }
            v
        })
        .collect();
    let y_max = shares
        .iter()
        .flatten()
        .copied()
        .fold(0.0, f64::max)
        .max(0.05)
        * 1.1;
    let root = SVGBackend::new(path, (1000, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "{}: ride-{}, intervals between matches",
                spec.name,
                mode.as_str()
            ),
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d((0..buckets).into_segmented(), 0.0..y_max)?;
    chart
        .configure_mesh()
        .x_desc("seconds since the previous match")
        .y_desc("share of match decisions")
        .x_label_formatter(&|v| match v {
            SegmentValue::CenterOf(i) | SegmentValue::Exact(i) if *i < buckets => label(*i),
            _ => String::new(),
        })
        .draw()?;
    let palette = [BLUE, RED, GREEN, MAGENTA, CYAN, BLACK];
    let n = rows.len().max(1) as u32;
    for (k, ((name, _), v)) in rows.iter().zip(&shares).enumerate() {
        let colour = palette[k % palette.len()];
        let k = k as u32;
        chart
            .draw_series(v.iter().enumerate().map(move |(b, &y)| {
                // Side-by-side bars inside each bucket.
                let mut bar = Rectangle::new(
                    [
                        (SegmentValue::Exact(b), 0.0),
                        (SegmentValue::Exact(b + 1), y),
                    ],
                    colour.mix(0.75).filled(),
                );
                bar.set_margin(0, 0, 4 + 60 * k / n, 4 + 60 * (n - 1 - k) / n);
                bar
            }))?
            .label(name.clone())
            .legend(move |(x, y)| {
                Rectangle::new([(x, y - 5), (x + 15, y + 5)], colour.mix(0.75).filled())
            });
    }
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.9))
        .draw()?;
    root.present()
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

/// Writes `tradeoff-<scenario>.svg` and `intervals-<scenario>-<mode>.svg` into `out`.
#[allow(clippy::too_many_arguments)]
pub fn write(
    scenarios: &[String],
    policies: &[String],
    episodes: u64,
    lookahead_episodes: u64,
    seed: u64,
    data_dir: &Path,
    out: &Path,
    bar_for: impl Fn(u64, &str) -> indicatif::ProgressBar,
) -> Result<Vec<std::path::PathBuf>> {
    let city = ridematch::data::CityData::load(data_dir)?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut written = Vec::new();
    for name in scenarios {
        let spec = ScenarioSpec::load(name, data_dir)?;
        let mut curves = Vec::new();
        for mode in [Mode::Hailing, Mode::Pooling] {
            let setup = Setup::from_spec(&city, spec.clone(), spec.world(Some(mode)))?;
            let bar = bar_for(
                episodes,
                &format!("{}: ride-{} trade-off", spec.name, mode.as_str()),
            );
            let c = curve(&setup, episodes, seed, &bar)?;
            bar.finish_and_clear();
            // Intervals: the given policies, the best fixed interval, and the lookahead.
            let best_k = c
                .points
                .iter()
                .min_by(|a, b| a.2.mean.total_cmp(&b.2.mean))
                .map_or(30, |p| p.0);
            let specs: Vec<PolicySpec> = policies
                .iter()
                .map(|p| PolicySpec::parse(p, mode, data_dir))
                .collect::<Result<_>>()?;
            let results: Vec<PolicyResult> = compare(
                &setup,
                &specs,
                episodes,
                SeedPurpose::Evaluation,
                seed,
                None,
            )?;
            let mut rows: Vec<(String, Summary)> =
                results.into_iter().map(|r| (r.policy, r.summary)).collect();
            if lookahead_episodes > 0 {
                let la = Lookahead {
                    horizon_s: 60,
                    bases: vec![
                        PolicySpec::FirstDispatch,
                        fixed(best_k),
                        PolicySpec::Fixed(2 * best_k),
                    ],
                };
                let bar = bar_for(
                    lookahead_episodes,
                    &format!("{}: ride-{} lookahead", spec.name, mode.as_str()),
                );
                use rayon::prelude::*;
                let eps = (0..lookahead_episodes)
                    .into_par_iter()
                    .map(|i| {
                        bar.inc(1);
                        lookahead_episode(
                            &setup,
                            episode_seed(SeedPurpose::Evaluation, seed, i),
                            &la,
                        )
                    })
                    .collect::<Result<Vec<_>>>()?;
                bar.finish_and_clear();
                rows.push((
                    format!("lookahead ({lookahead_episodes} episodes)"),
                    Summary::of(&eps),
                ));
            }
            let path = out.join(format!("intervals-{}-{}.svg", spec.name, mode.as_str()));
            plot_intervals(&spec, mode, &rows, &path)?;
            written.push(path);
            curves.push(c);
        }
        let path = out.join(format!("tradeoff-{}.svg", spec.name));
        plot_curves(&spec, &curves, &path)?;
        written.push(path);
    }
    Ok(written)
}

#[derive(clap::Args)]
pub struct FiguresArgs {
    /// Scenarios (repeatable).
    #[arg(long = "scenario", default_values_t = ["paper".to_string(), "day".into()])]
    pub scenarios: Vec<String>,
    /// Policies whose interval histograms to draw (repeatable), beside the lookahead's.
    #[arg(long = "policy", default_values_t = ["rule".to_string(), "ppo".into()])]
    pub policies: Vec<String>,
    /// Evaluation episodes per point and policy.
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u64).range(1..))]
    pub episodes: u64,
    /// Episodes of the lookahead's histogram (0: leave it out).
    #[arg(long, default_value_t = 20)]
    pub lookahead_episodes: u64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long, default_value = "docs/figures")]
    pub out: PathBuf,
    #[arg(long, env = data::DATA_ENV, default_value = "embedded", value_parser = data::parse_data_arg, help = data::DATA_HELP)]
    pub data: PathBuf,
}

pub fn run(a: FiguresArgs) -> Result<()> {
    let paths = write(
        &a.scenarios,
        &a.policies,
        a.episodes,
        a.lookahead_episodes,
        a.seed,
        &a.data,
        &a.out,
        super::common::progress_bar,
    )?;
    for path in paths {
        println!("wrote {}", path.display());
    }
    Ok(())
}
