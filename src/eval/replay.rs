//! The evaluator: the paper's metrics from a recorded bag alone, and replays of the recorded demand
//! and supply through other timing policies (`ridematch evaluate`).
//!
//! [`Recording::metrics`] recomputes [`EpisodeMetrics`] from the messages with the world's own
//! counting rules (see [`crate::sim::metrics`]): served passengers and their planned pickup/detour from
//! `MATCHED` events (summed in event order, so the floating-point totals are bit-identical to the
//! live world's), cancellations from `CANCELLED`, driver idle spells from `DriverState`
//! transitions, decisions from `/match/decisions`. Nothing is read from the world's internals.
//!
//! [`Recording::scenario`] rebuilds the exogenous streams — every recorded request and every
//! driver's first `IDLE` (its arrival) — so [`replay`] can run any policy on exactly the recorded
//! demand; the recorded policy itself reproduces the recorded metrics (a test checks it).

use crate::bag::{read_bag, BagContents};
use crate::eval::experiment::{run_episode, PolicyResult};
use crate::matching::{MatchParams, Mode, PickupCost};
use crate::policy::PolicySpec;
use crate::protocol::msgs::{cdr_decode, ridematch_msgs as rm, rosgraph_msgs, tick_of};
use crate::protocol::topics;
use crate::sim::demand::{DriverSpec, RateShape, RequestSpec, Scenario, ScenarioConfig, Shock};
use crate::sim::metrics::{EpisodeMetrics, Summary};
use crate::sim::scenario::Setup;
use crate::sim::world::{Fleet, WorldConfig};
use anyhow::{bail, Context, Result};
use std::collections::HashMap;
use std::path::Path;

/// The decoded messages of one recorded episode.
#[derive(Debug, Default)]
pub struct Recording {
    pub episode: Option<rm::Episode>,
    pub requests: Vec<rm::RideRequest>,
    pub driver_states: Vec<rm::DriverState>,
    pub events: Vec<rm::RideEvent>,
    pub ticks: Vec<rm::WorldTick>,
    pub clock: Vec<rosgraph_msgs::Clock>,
    pub decisions: Vec<rm::MatchDecision>,
    pub assignments: Vec<rm::Assignments>,
    /// Messages on topics this evaluator does not know (ignored).
    pub other_topics: u64,
    /// Messages that did not decode as their topic's type, with the first error.
    pub undecodable: u64,
    pub first_decode_error: Option<String>,
    /// Why reading stopped early, when it did.
    pub truncated: Option<String>,
}

fn push<T: serde::de::DeserializeOwned>(
    out: &mut Vec<T>,
    data: &[u8],
    rec: &mut (u64, Option<String>),
) {
    match cdr_decode::<T>(data) {
        Ok(m) => out.push(m),
        Err(e) => {
            rec.0 += 1;
            rec.1.get_or_insert_with(|| e.to_string());
        }
    }
}

impl Recording {
    pub fn from_bag(bag: &Path) -> Result<Self> {
        Ok(Self::from_contents(read_bag(bag)?))
    }

    pub fn from_contents(contents: BagContents) -> Self {
        let mut r = Recording {
            truncated: contents.truncated,
            ..Default::default()
        };
        let mut bad = (0u64, None);
        let mut episodes = Vec::new();
        for m in &contents.messages {
            let d = &m.data;
            match m.topic.as_str() {
                t if t == topics::EPISODE.name => push(&mut episodes, d, &mut bad),
                t if t == topics::REQUESTS.name => push(&mut r.requests, d, &mut bad),
                t if t == topics::DRIVER_STATES.name => push(&mut r.driver_states, d, &mut bad),
                t if t == topics::EVENTS.name => push(&mut r.events, d, &mut bad),
                t if t == topics::TICK.name => push(&mut r.ticks, d, &mut bad),
                t if t == topics::CLOCK.name => push(&mut r.clock, d, &mut bad),
                t if t == topics::DECISIONS.name => push(&mut r.decisions, d, &mut bad),
                t if t == topics::ASSIGNMENTS.name => push(&mut r.assignments, d, &mut bad),
                _ => r.other_topics += 1,
            }
        }
        r.episode = episodes.into_iter().next();
        (r.undecodable, r.first_decode_error) = bad;
        r
    }

    pub fn episode(&self) -> Result<&rm::Episode> {
        self.episode.as_ref().context("the bag has no /ride/episode message: not a ridematch recording (or it was cut before the start)")
    }

    pub fn mode(&self) -> Result<Mode> {
        match self.episode()?.mode.as_str() {
            "hailing" => Ok(Mode::Hailing),
            "pooling" => Ok(Mode::Pooling),
            m => bail!("unknown mode `{m}` in /ride/episode"),
        }
    }

    pub fn world_config(&self) -> Result<WorldConfig> {
        let e = self.episode()?;
        let fleet = match e.fleet.as_str() {
            "exogenous" => Fleet::Exogenous,
            "persistent" => Fleet::Persistent,
            f => bail!("unknown fleet `{f}` in /ride/episode"),
        };
        let pickup_cost = PickupCost::parse(&e.pickup_cost)
            .with_context(|| format!("unknown pickup_cost `{}` in /ride/episode", e.pickup_cost))?;
        Ok(WorldConfig {
            params: MatchParams {
                mode: self.mode()?,
                speed_mps: e.speed_mps,
                min_ddr: e.min_ddr,
                pickup_cost,
            },
            cancel_after_s: e.cancel_after_s,
            driver_patience_s: e.driver_patience_s,
            fleet,
        })
    }

    pub fn scenario_config(&self) -> Result<ScenarioConfig> {
        let e = self.episode()?;
        let c = ScenarioConfig {
            weekday: e.weekday,
            start_s: e.start_s,
            duration_s: e.duration_s,
            demand_scale: e.demand_scale,
            supply_scale: e.supply_scale,
            warmup_s: e.warmup_s,
            drain: e.drain,
            rates: RateShape::parse(&e.rates)
                .with_context(|| format!("unknown rates `{}` in /ride/episode", e.rates))?,
            shocks: e
                .shocks
                .iter()
                .map(|s| Shock {
                    zones: s.zones.clone(),
                    start_s: s.start_s,
                    length_s: s.length_s,
                    multiplier: s.multiplier,
                })
                .collect(),
            cancel_penalty_s: e.cancel_penalty_s,
        };
        c.validate()?;
        Ok(c)
    }

    /// The policy that made the recorded decisions (from the decisions themselves).
    pub fn policy(&self) -> Option<&str> {
        self.decisions.first().map(|d| d.policy.as_str())
    }

    /// Whether the world reached the end of the episode in this recording.
    pub fn complete(&self) -> bool {
        self.ticks.last().is_some_and(|t| t.done)
    }

    /// Ticks the recording lacks, as (first, last) ranges: a recorder that restarted mid-episode
    /// missed the ticks between its files (the WorldTick of every tick it holds is in the bag).
    pub fn gaps(&self) -> Vec<(u32, u32)> {
        let mut ticks: Vec<u32> = self.ticks.iter().map(|t| t.tick).collect();
        ticks.sort_unstable();
        ticks.dedup();
        let mut gaps = Vec::new();
        let mut expected = 0u32;
        for t in ticks {
            if t > expected {
                gaps.push((expected, t - 1));
            }
            expected = t.saturating_add(1);
        }
        gaps
    }

    /// The tick up to which the recording is evaluated: the episode's end, or for a cut-off bag the
    /// last tick the world announced.
    pub fn end_tick(&self) -> Result<u32> {
        match self.ticks.last() {
            Some(t) => Ok(t.tick),
            None => bail!("the bag has no /ride/tick message"),
        }
    }

    /// The recorded requests and driver arrivals as a scenario, sorted by tick then id.
    pub fn scenario(&self) -> Result<Scenario> {
        let mut requests = Vec::with_capacity(self.requests.len());
        for m in &self.requests {
            let t = tick_of(&m.stamp)
                .with_context(|| format!("request {} has a fractional stamp", m.id))?;
            requests.push(RequestSpec {
                id: m.id,
                t,
                origin: m.origin_node,
                destination: m.destination_node,
            });
        }
        let mut seen = std::collections::HashSet::new();
        let mut drivers = Vec::new();
        for m in &self.driver_states {
            if m.status == rm::DriverState::IDLE && seen.insert(m.id) {
                let t = tick_of(&m.stamp)
                    .with_context(|| format!("driver {} has a fractional stamp", m.id))?;
                drivers.push(DriverSpec {
                    id: m.id,
                    t,
                    node: m.node,
                });
            }
        }
        requests.sort_by_key(|r| (r.t, r.id));
        drivers.sort_by_key(|d| (d.t, d.id));
        let e = self.episode()?;
        Ok(Scenario {
            duration_s: e.duration_s,
            start_s: e.start_s,
            warmup_s: e.warmup_s,
            drain: e.drain,
            cancel_penalty_s: e.cancel_penalty_s,
            requests,
            drivers,
        })
    }

    /// The paper's metrics of the recorded episode, from the messages alone.
    pub fn metrics(&self) -> Result<EpisodeMetrics> {
        let cfg = self.world_config()?;
        let end = self.end_tick()?;
        let mut m = EpisodeMetrics::new(cfg.params.mode);
        // Behind a gap, a ride may end whose request the bag never got: it is not counted.
        let gapped = !self.gaps().is_empty();
        let mut request_tick: HashMap<u64, u32> = HashMap::new();
        for r in &self.requests {
            let t = tick_of(&r.stamp).context("fractional request stamp")?;
            // A cut-off bag may hold a few messages of the tick after the last one announced.
            if t <= end {
                request_tick.insert(r.id, t);
            }
        }
        // Scored: requested in the window (the world's rule; later arrivals of a drain are served
        // but never counted).
        let ep = self.episode()?;
        let window = ep.warmup_s..ep.warmup_s + ep.duration_s;
        let scored = |id: &u64| request_tick.get(id).is_some_and(|t| window.contains(t));
        let mut open: HashMap<u64, u32> = request_tick
            .iter()
            .filter(|(id, _)| scored(id))
            .map(|(&id, &t)| (id, t))
            .collect();
        m.requests = open.len() as u64;
        // Riders per (tick, driver) dispatch: two = pooled.
        let mut riders: HashMap<(u32, u64), u64> = HashMap::new();
        for e in self
            .events
            .iter()
            .filter(|e| e.kind == rm::RideEvent::MATCHED)
        {
            *riders
                .entry((tick_of(&e.stamp).unwrap_or(u32::MAX), e.driver))
                .or_default() += 1;
        }
        for e in &self.events {
            let t = tick_of(&e.stamp).context("fractional event stamp")?;
            match e.kind {
                rm::RideEvent::MATCHED if gapped && !request_tick.contains_key(&e.request) => {}
                rm::RideEvent::MATCHED => {
                    let rt = *request_tick
                        .get(&e.request)
                        .with_context(|| format!("MATCHED for unknown request {}", e.request))?;
                    let waited = t.checked_sub(rt).with_context(|| {
                        format!(
                            "request {} matched at {t}, before its request at {rt}",
                            e.request
                        )
                    })?;
                    if scored(&e.request) {
                        m.record_served(waited as f64, e.pickup_s, e.detour_s);
                        m.pooled += (riders.get(&(t, e.driver)).copied().unwrap_or(0) >= 2) as u64;
                    }
                    open.remove(&e.request);
                }
                rm::RideEvent::CANCELLED if scored(&e.request) => {
                    m.cancelled += 1;
                    m.unserved_wait_s += cfg.cancel_after_s as f64;
                    open.remove(&e.request);
                }
                rm::RideEvent::DROPPED_OFF if t <= end && scored(&e.request) => m.dropped_off += 1,
                _ => {}
            }
        }
        m.still_waiting = open.len() as u64;
        m.unserved_wait_s += open
            .values()
            .map(|&t| end.saturating_sub(t) as f64)
            .sum::<f64>();
        // Driver idle spells, from the window's start on (the world's rule: warm-up spells count
        // only their time after it).
        let from = ep.warmup_s;
        let mut idle_since: HashMap<u64, u32> = HashMap::new();
        let mut known = std::collections::HashSet::new();
        for d in &self.driver_states {
            let t = tick_of(&d.stamp).context("fractional driver-state stamp")?;
            match d.status {
                rm::DriverState::IDLE => {
                    if known.insert(d.id) && t >= from {
                        m.drivers_arrived += 1;
                    }
                    if t >= from {
                        m.idle_spells += 1;
                    }
                    idle_since.insert(d.id, t);
                }
                rm::DriverState::EN_ROUTE => {
                    if let Some(s) = idle_since.remove(&d.id).filter(|_| t >= from) {
                        m.driver_matches += 1;
                        m.driver_idle_s += t.saturating_sub(s.max(from)) as f64;
                    }
                }
                rm::DriverState::OFFLINE => {
                    if let Some(s) = idle_since.remove(&d.id).filter(|_| t >= from) {
                        m.drivers_left += 1;
                        m.driver_idle_s += t.saturating_sub(s.max(from)) as f64;
                    }
                }
                _ => {}
            }
        }
        m.driver_idle_s += idle_since
            .values()
            .map(|&s| end.saturating_sub(s.max(from)) as f64)
            .sum::<f64>();
        m.cancel_penalty_s = self.episode()?.cancel_penalty_s;
        for d in self
            .decisions
            .iter()
            .filter(|d| d.r#match && d.tick >= from)
        {
            // The interval the decision was made after (the first one counts from the warm-up's
            // last match), exactly as the world records it.
            m.record_decision_after(d.tick, d.since_last_match_s);
        }
        m.ticks = end.saturating_sub(from);
        Ok(m)
    }
}

/// Whether `dir` holds a bag already, and of which episode (what a recorder asks before it
/// writes there): `None` for a new (or empty) directory; `Some(last)` when it holds a bag of the
/// episode `nonce`, with the last tick its files hold (a recorder restarted mid-episode continues
/// it); an error for another episode's, or for one that is whole.
pub fn continuable_bag(dir: &Path, nonce: u64) -> Result<Option<Option<u32>>> {
    let empty = std::fs::read_dir(dir).map_or(true, |mut d| d.next().is_none());
    if empty {
        return Ok(None);
    }
    let rec = Recording::from_bag(dir).with_context(|| {
        format!(
            "{} exists and is not a bag this recorder can continue: choose another run id",
            dir.display()
        )
    })?;
    let e = rec
        .episode()
        .with_context(|| format!("{} holds no episode", dir.display()))?;
    anyhow::ensure!(
        e.nonce == nonce && !rec.complete(),
        "{} already holds {} episode {}: choose another run id",
        dir.display(),
        if e.nonce == nonce {
            "all of"
        } else {
            "another"
        },
        e.run_id
    );
    Ok(Some(rec.ticks.iter().map(|t| t.tick).max()))
}

/// Runs `policies` on the recorded scenario (in-process, with the recorded world rules).
pub fn replay(
    rec: &Recording,
    data_dir: &Path,
    policies: &[PolicySpec],
) -> Result<Vec<PolicyResult>> {
    let data = crate::data::CityData::cached(data_dir, &crate::data::cache_dir())?;
    let mut setup = Setup::new(&data, rec.scenario_config()?, rec.world_config()?)?;
    let recorded = &rec.episode()?.warmup_policy;
    if !recorded.is_empty() {
        setup.spec.warmup_policy = crate::policy::baseline::Baseline::parse_explicit(recorded)
            .context("the recorded warm-up policy")?;
    }
    let e = rec.episode()?;
    anyhow::ensure!(
        setup.net.node_count() == e.road_nodes as usize,
        "the bag was recorded on a road network of {} nodes, {} has {}",
        e.road_nodes,
        data_dir.display(),
        setup.net.node_count()
    );
    let scenario = rec.scenario()?;
    policies
        .iter()
        .map(|spec| {
            let m = run_episode(&setup, scenario.clone(), e.seed, spec.build().as_mut())?;
            Ok(PolicyResult {
                policy: format!("{} (replay)", spec.name()),
                summary: Summary::of(std::slice::from_ref(&m)),
                episodes: vec![m],
            })
        })
        .collect()
}

/// A bag's evaluation, as `ridematch evaluate` reports it (the table, or `--json`): the
/// recording, what is wrong with it, and the metrics of its recorded policy and of each replay.
pub struct BagEvaluation {
    pub bag: std::path::PathBuf,
    pub recording: Recording,
    /// What is wrong with the bag (empty: a complete, intact recording of a whole episode).
    pub problems: Vec<String>,
    /// The recorded policy (from the bag alone) first, then each replay policy on the recorded
    /// demand; empty until [`BagEvaluation::evaluate`].
    pub results: Vec<PolicyResult>,
}

impl BagEvaluation {
    /// Reads `bag` and lists its problems: metadata that disagrees, a cut-off file, messages
    /// that do not decode, an episode without its end, ticks missing.
    pub fn open(bag: &Path) -> Result<Self> {
        let contents = read_bag(bag)?;
        let mut problems = crate::bag::metadata_problems(bag, &contents);
        let rec = Recording::from_contents(contents);
        if let Some(why) = &rec.truncated {
            problems.push(format!("the bag is cut short ({why})"));
        }
        if rec.undecodable > 0 {
            problems.push(format!(
                "{} messages did not decode (first: {})",
                rec.undecodable,
                rec.first_decode_error.as_deref().unwrap_or("?")
            ));
        }
        if rec.episode.is_some() && !rec.complete() {
            problems.push("the recording ends before the episode's last tick".into());
        }
        for (first, last) in rec.gaps() {
            problems.push(format!(
                "ticks {first}–{last} are missing ({} ticks: the recorder was away and rejoined)",
                last - first + 1
            ));
        }
        Ok(BagEvaluation {
            bag: bag.to_path_buf(),
            recording: rec,
            problems,
            results: Vec::new(),
        })
    }

    /// Refuses a bag with problems, unless `allow_partial` (then what it holds is evaluated).
    pub fn check(&self, allow_partial: bool) -> Result<()> {
        if !self.problems.is_empty() && !allow_partial {
            bail!(
                "{} is not a complete, intact bag:\n  {}\n(--allow-partial evaluates what it holds)",
                self.bag.display(),
                self.problems.join("\n  ")
            );
        }
        Ok(())
    }

    /// The recorded policy's metrics, then those of each of `replay_policies` (specs such as
    /// `fixed:30`, learned ones sampling their actions when `sample`) on the recorded demand.
    pub fn evaluate(
        &mut self,
        replay_policies: &[String],
        sample: bool,
        data_dir: &Path,
    ) -> Result<()> {
        let rec = &self.recording;
        let mode = rec.mode()?;
        let recorded = rec.metrics()?;
        let mut results = vec![PolicyResult {
            policy: format!("{} (recorded)", rec.policy().unwrap_or("unknown policy")),
            summary: Summary::of(std::slice::from_ref(&recorded)),
            episodes: vec![recorded],
        }];
        let specs: Vec<PolicySpec> = replay_policies
            .iter()
            .map(|p| PolicySpec::parse(p, mode, data_dir).map(|s| s.sampling(sample)))
            .collect::<Result<_>>()?;
        if !specs.is_empty() {
            results.extend(replay(rec, data_dir, &specs)?);
        }
        self.results = results;
        Ok(())
    }

    /// What `ridematch evaluate --json` prints.
    pub fn to_json(&self) -> Result<serde_json::Value> {
        let rec = &self.recording;
        let e = rec.episode()?;
        let rows: Vec<_> = self
            .results
            .iter()
            .map(|r| serde_json::json!({ "policy": r.policy, "metrics": r.episodes[0] }))
            .collect();
        Ok(serde_json::json!({
            "bag": self.bag,
            "run_id": e.run_id,
            "mode": e.mode,
            "seed": e.seed,
            "complete": rec.complete(),
            "truncated": rec.truncated,
            "gaps": rec.gaps(),
            "undecodable": rec.undecodable,
            "results": rows,
        }))
    }
}

/// Opens, checks and evaluates `bag` (see [`BagEvaluation`]): `ridematch evaluate --bag BAG
/// --replay-policy P… [--allow-partial]`.
pub fn evaluate_bag(
    bag: &Path,
    replay_policies: &[String],
    data_dir: &Path,
    allow_partial: bool,
) -> Result<BagEvaluation> {
    let mut e = BagEvaluation::open(bag)?;
    e.check(allow_partial)?;
    e.evaluate(replay_policies, false, data_dir)?;
    Ok(e)
}

/// One passenger's story in a recording, as `evaluate --requests-csv` writes it. Times are
/// simulated seconds since the start of the recording (tick numbers); a missing time is `None`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RequestRow {
    pub request: u64,
    /// Inside the scored window (not warm-up, not drain): what the metrics count.
    pub scored: bool,
    pub origin_zone: u16,
    pub destination_zone: u16,
    pub requested_s: u32,
    pub matched_s: Option<u32>,
    pub driver: Option<u64>,
    /// The other request the same driver took in the same match (ride-pooling).
    pub pooled_with: Option<u64>,
    /// Planned drive to the pickup and detour delay at the match, seconds.
    pub planned_pickup_s: Option<f64>,
    pub detour_s: Option<f64>,
    pub picked_up_s: Option<u32>,
    pub dropped_off_s: Option<u32>,
    pub cancelled_s: Option<u32>,
    /// `dropped_off`, `picked_up`, `matched`, `cancelled` or `waiting` at the end of the recording.
    pub outcome: &'static str,
}

/// Every request of the recording with its events (in request order). Events of unknown requests
/// are ignored; a request's repeated event keeps the first time.
pub fn request_rows(rec: &Recording) -> Result<Vec<RequestRow>> {
    let episode = rec.episode()?;
    let window = episode.warmup_s..episode.warmup_s.saturating_add(episode.duration_s);
    let mut rows: Vec<RequestRow> = Vec::with_capacity(rec.requests.len());
    let mut index: HashMap<u64, usize> = HashMap::with_capacity(rec.requests.len());
    for r in &rec.requests {
        let t = tick_of(&r.stamp).unwrap_or(0);
        if index.insert(r.id, rows.len()).is_some() {
            continue;
        }
        rows.push(RequestRow {
            request: r.id,
            scored: window.contains(&t),
            origin_zone: r.origin_zone,
            destination_zone: r.destination_zone,
            requested_s: t,
            matched_s: None,
            driver: None,
            pooled_with: None,
            planned_pickup_s: None,
            detour_s: None,
            picked_up_s: None,
            dropped_off_s: None,
            cancelled_s: None,
            outcome: "waiting",
        });
    }
    // Requests matched to one driver in one tick ride together.
    let mut matched_together: HashMap<(u32, u64), Vec<u64>> = HashMap::new();
    for e in &rec.events {
        let Some(&i) = index.get(&e.request) else {
            continue;
        };
        let t = tick_of(&e.stamp).unwrap_or(0);
        let row = &mut rows[i];
        match e.kind {
            rm::RideEvent::MATCHED if row.matched_s.is_none() => {
                row.matched_s = Some(t);
                row.driver = Some(e.driver);
                row.planned_pickup_s = Some(e.pickup_s);
                row.detour_s = Some(e.detour_s);
                matched_together
                    .entry((t, e.driver))
                    .or_default()
                    .push(e.request);
            }
            rm::RideEvent::PICKED_UP => {
                row.picked_up_s.get_or_insert(t);
            }
            rm::RideEvent::DROPPED_OFF => {
                row.dropped_off_s.get_or_insert(t);
            }
            rm::RideEvent::CANCELLED => {
                row.cancelled_s.get_or_insert(t);
            }
            _ => {}
        }
    }
    for group in matched_together.values() {
        if let [a, b] = group[..] {
            rows[index[&a]].pooled_with = Some(b);
            rows[index[&b]].pooled_with = Some(a);
        }
    }
    for row in &mut rows {
        row.outcome = if row.dropped_off_s.is_some() {
            "dropped_off"
        } else if row.cancelled_s.is_some() {
            "cancelled"
        } else if row.picked_up_s.is_some() {
            "picked_up"
        } else if row.matched_s.is_some() {
            "matched"
        } else {
            "waiting"
        };
    }
    Ok(rows)
}
