//! `match_maker`: keeps the pool of unmatched requests and idle drivers from the topics, runs the
//! timing policy once per simulated second, calls the matcher's `MatchBatch` when it matches, and
//! publishes every decision (with its observation) and batch.

use super::{after, call_match_batch, publisher, reject, samples, spin, subscription, RosArgs};
use crate::data::RoadData;
use crate::demand::RequestSpec;
use crate::matching::Mode;
use crate::msgs::{ridematch_msgs as rm, stamp};
use crate::policy::{PolicySpec, TimingPolicy};
use crate::topics;
use crate::wire::{self, Counters, Reject};
use crate::world::{MatchPreview, Observation, RecentActivity};
use anyhow::{bail, Result};
use futures::{FutureExt, StreamExt};
use ros2_client::ParameterValue;
use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::time::Duration;

pub const NODE: &str = "match_maker";

#[derive(Debug, Clone)]
pub struct Options {
    /// Timing policy spec (see [`crate::policy`]); parsed once the episode's mode is known.
    pub policy: String,
    pub sample: bool,
    pub data_dir: PathBuf,
    /// Give up when nothing arrives for this long.
    pub idle_timeout: Duration,
    /// How long to wait for the matcher service at start.
    pub startup_timeout: Duration,
    /// How long one `MatchBatch` call may take before it is sent again (twice in all; then the
    /// matcher counts as gone).
    pub match_timeout: Duration,
}

/// The match-maker's view of the world, rebuilt from messages only.
#[derive(Default)]
struct Pool {
    /// Unmatched requests by id, with the message they came in.
    waiting: BTreeMap<u64, (RequestSpec, rm::RideRequest)>,
    /// Idle drivers by id.
    idle: BTreeMap<u64, rm::DriverState>,
    /// Every id seen, to refuse duplicates.
    seen_requests: std::collections::HashSet<u64>,
    /// Requests whose MATCHED or CANCELLED event came before the request itself: DDS does not
    /// order across topics, and during the warm-up the world matches without waiting for us.
    ended_early: std::collections::HashSet<u64>,
    received: (u64, u64, u64),
    /// The history behind the extended observation, fed as the world feeds its own.
    activity: RecentActivity,
}

impl Pool {
    /// The `MatchBatch` request of the current pool (by id: the world's canonical batch order).
    fn batch_request(&self, ep: &rm::Episode, mode: Mode) -> rm::MatchBatchRequest {
        rm::MatchBatchRequest {
            mode: mode.as_str().into(),
            speed_mps: ep.speed_mps,
            min_ddr: ep.min_ddr,
            pickup_cost: ep.pickup_cost.clone(),
            requests: self.waiting.values().map(|(_, m)| m.clone()).collect(),
            drivers: self.idle.values().cloned().collect(),
            ..Default::default()
        }
    }
}

#[derive(Debug, serde::Serialize)]
pub struct Outcome {
    pub counters: Counters,
    pub decisions: u64,
    pub matches: u64,
}

pub fn run(ros: &RosArgs, opts: &Options) -> Result<Outcome> {
    let data = RoadData::load(&opts.data_dir)?;
    let ctx = ros.context(NODE)?;
    let mut node = ros.node(
        &ctx,
        NODE,
        &[
            ("policy", ParameterValue::String(opts.policy.clone())),
            ("sample", ParameterValue::Boolean(opts.sample)),
        ],
    )?;
    let client = super::match_batch_client(&mut node, ros)?;
    let call = super::MatchCall {
        timeout: opts.match_timeout,
        sample_budget: ros.sample_budget(),
    };
    super::start_liveliness(
        &mut node,
        NODE,
        rm::Progress::ROLE_MATCH_MAKER,
        &[rm::Progress::ROLE_WORLD, rm::Progress::ROLE_MATCHER],
    )?;
    spin(&mut node)?;
    let log = super::NodeLog::new(NODE, &node);
    log.info(&format!("ready as {}", node.fully_qualified_name()));
    // Only join the episode's topics once the matcher is there: the world starts when it sees us.
    super::wait_for_matcher(&client, &node, opts.startup_timeout)?;
    let sub_episode = subscription::<rm::Episode>(&mut node, &topics::EPISODE)?;
    let sub_requests = subscription::<rm::RideRequest>(&mut node, &topics::REQUESTS)?;
    let sub_drivers = subscription::<rm::DriverState>(&mut node, &topics::DRIVER_STATES)?;
    let sub_events = subscription::<rm::RideEvent>(&mut node, &topics::EVENTS)?;
    let sub_tick = subscription::<rm::WorldTick>(&mut node, &topics::TICK)?;
    let pub_decisions = publisher::<rm::MatchDecision>(&mut node, &topics::DECISIONS)?;
    let pub_assignments = publisher::<rm::Assignments>(&mut node, &topics::ASSIGNMENTS)?;
    let pub_progress = publisher::<rm::Progress>(&mut node, &topics::PROGRESS)?;
    let pub_counters = publisher::<rm::NodeCounters>(&mut node, &topics::COUNTERS)?;
    let me = node.fully_qualified_name();

    let mut counters = Counters::default();
    let mut owners = wire::Owners::default();
    let mut pool = Pool::default();
    let mut episode: Option<(rm::Episode, Mode, Box<dyn TimingPolicy>)> = None;
    let mut ticks: VecDeque<rm::WorldTick> = VecDeque::new();
    let mut last_match: i64 = -1;
    let mut next_tick: u32 = 0;
    let (mut decisions, mut matches) = (0u64, 0u64);

    let mut s_episode = samples(&sub_episode).fuse();
    let mut s_requests = samples(&sub_requests).fuse();
    let mut s_drivers = samples(&sub_drivers).fuse();
    let mut s_events = samples(&sub_events).fuse();
    let mut s_tick = samples(&sub_tick).fuse();
    smol::block_on(async {
        loop {
            futures::select! {
                m = s_episode.next() => match m.map(|m| m.and_then(|(e, from)| owners.episode(from, e.nonce).map(|first| (e, first)))) {
                    // The same episode again (a transient-local copy): nothing to do.
                    Some(Ok((_, false))) => {}
                    Some(Ok((e, true))) => {
                        let mode = match e.mode.as_str() {
                            "hailing" => Mode::Hailing,
                            "pooling" => Mode::Pooling,
                            other => { reject(&mut counters, &log, "episode", Reject::BadField(format!("unknown mode `{other}`"))); continue; }
                        };
                        if e.road_nodes as usize != data.nodes.len() {
                            bail!("the world routes on {} road nodes, {} has {}", e.road_nodes, opts.data_dir.display(), data.nodes.len());
                        }
                        let spec = PolicySpec::parse(&opts.policy, mode, &opts.data_dir)?.sampling(opts.sample);
                        pool.activity.set_clock_at_tick0(RecentActivity::clock_at_tick0(e.start_s, e.warmup_s));
                        let mut policy = spec.build();
                        policy.reset(e.seed);
                        log.info(&format!("episode {} ({}, seed {}) with policy {}", e.run_id, e.mode, e.seed, policy.name()));
                        // Join it: the world starts once it sees this, and listens to us only.
                        super::await_writers(&log, &e.run_id, || {
                            vec![
                                sub_requests.get_publisher_count(&node),
                                sub_drivers.get_publisher_count(&node),
                                sub_events.get_publisher_count(&node),
                                sub_tick.get_publisher_count(&node),
                            ]
                        });
                        pub_progress
                            .publish(rm::Progress {
                                stamp: stamp(0),
                                node: me.clone(),
                                role: rm::Progress::ROLE_MATCH_MAKER,
                                kind: rm::Progress::JOINED,
                                episode: e.nonce,
                                tick: 0,
                            })
                            .map_err(|e| anyhow::anyhow!("publish progress: {e:?}"))?;
                        episode = Some((e, mode, policy));
                    }
                    Some(Err(r)) => reject(&mut counters, &log, "episode", r),
                    None => bail!("episode stream closed"),
                },
                m = s_requests.next() => {
                    match world_sample(m, &owners, &mut pool.received.0, "request").map(|m| m.and_then(|r| wire::parse_request(&data, &r).map(|s| (s, r)))) {
                        Some(Ok((spec, msg))) => {
                            if decisions > 0 && spec.t < next_tick {
                                reject(&mut counters, &log, "request", Reject::TimeBackwards { got: spec.t, now: next_tick });
                            } else if !pool.seen_requests.insert(spec.id) {
                                reject(&mut counters, &log, "request", Reject::DuplicateId { what: "request", id: spec.id });
                            } else {
                                pool.activity.request_arrived(spec.t);
                                if !pool.ended_early.remove(&spec.id) {
                                    pool.waiting.insert(spec.id, (spec, msg));
                                }
                                counters.handled("requests");
                            }
                        }
                        Some(Err(r)) => reject(&mut counters, &log, "request", r),
                        None => bail!("request stream closed"),
                    }
                },
                m = s_drivers.next() => {
                    match world_sample(m, &owners, &mut pool.received.1, "driver state").map(|m| m.and_then(|d| wire::parse_driver(&data, &d).map(|p| (p, d)))) {
                        Some(Ok(((_, id, status, _), msg))) => {
                            if status == rm::DriverState::IDLE {
                                if pool.idle.insert(id, msg).is_some() {
                                    reject(&mut counters, &log, "driver state", Reject::DuplicateId { what: "idle driver", id });
                                } else {
                                    counters.handled("driver_states");
                                }
                            } else {
                                pool.idle.remove(&id);
                                counters.handled("driver_states");
                            }
                        }
                        Some(Err(r)) => reject(&mut counters, &log, "driver state", r),
                        None => bail!("driver-state stream closed"),
                    }
                },
                m = s_events.next() => {
                    match world_sample(m, &owners, &mut pool.received.2, "event") {
                        Some(Ok(e)) => {
                            if (e.kind == rm::RideEvent::MATCHED || e.kind == rm::RideEvent::CANCELLED)
                                && pool.waiting.remove(&e.request).is_none()
                                && !pool.seen_requests.contains(&e.request)
                            {
                                pool.ended_early.insert(e.request);
                            }
                            counters.handled("events");
                        }
                        Some(Err(r)) => reject(&mut counters, &log, "event", r),
                        None => bail!("event stream closed"),
                    }
                },
                m = s_tick.next() => match world_sample(m, &owners, &mut 0, "tick") {
                    Some(Ok(t)) => {
                        // The world publishes every tick once, in order: the next one is the only
                        // one that can come.
                        let expected = ticks.back().map_or(next_tick, |b| b.tick + 1);
                        if t.tick < expected {
                            reject(&mut counters, &log, "tick", Reject::TimeBackwards { got: t.tick, now: expected });
                        } else if t.tick > expected {
                            reject(&mut counters, &log, "tick", Reject::FutureTick { got: t.tick, now: expected });
                        } else {
                            ticks.push_back(t);
                        }
                    }
                    Some(Err(r)) => reject(&mut counters, &log, "tick", r),
                    None => bail!("tick stream closed"),
                },
                // Before an episode starts the node waits as long as it takes; during one, silence means the world died.
                _ = after(if episode.is_some() { opts.idle_timeout } else { super::FOREVER }).fuse() => bail!("nothing arrived for {:?} (waiting for tick {next_tick})", opts.idle_timeout),
            }
            // Decide every tick whose messages are all here.
            while let Some(tick) = ticks.front() {
                let complete = pool.received.0 >= tick.requests_total
                    && pool.received.1 >= tick.driver_states_total
                    && pool.received.2 >= tick.events_total
                    && episode.is_some();
                if !complete {
                    break;
                }
                let tick = ticks.pop_front().expect("checked");
                if tick.done {
                    let _ = pub_counters.publish(counters.to_msg(&me, tick.tick));
                    pub_progress
                        .publish(rm::Progress {
                            stamp: stamp(tick.tick),
                            node: me.clone(),
                            role: rm::Progress::ROLE_MATCH_MAKER,
                            kind: rm::Progress::DONE,
                            episode: episode.as_ref().map_or(0, |e| e.0.nonce),
                            tick: tick.tick,
                        })
                        .map_err(|e| anyhow::anyhow!("publish progress: {e:?}"))?;
                    // Let the last samples be acknowledged before the writers go away.
                    smol::Timer::after(Duration::from_millis(300)).await;
                    return Ok(());
                }
                let t = tick.tick;
                let (ep, mode, policy) = episode.as_mut().expect("checked");
                if t <= ep.warmup_s {
                    // The world decided the warm-up itself; take over from its last match.
                    last_match = tick.last_match_tick;
                    pool.activity.set_last_dispatch(tick.last_dispatch_tick);
                }
                if t < ep.warmup_s {
                    next_tick = t + 1;
                    continue;
                }
                let mut obs = Observation::of_pool(
                    t,
                    last_match,
                    pool.waiting.values().map(|(s, _)| s.t),
                    pool.idle.len(),
                );
                pool.activity.decision_tick(t, obs.idle_drivers);
                pool.activity.fill(&mut obs, t);
                // T_t counts from the scored window's start, as in the world.
                obs.t = t - ep.warmup_s;
                // A policy that looks at the batch a match would make gets it before deciding;
                // a match then dispatches exactly that batch (as in the world).
                let mut batch = None;
                if policy.wants_preview() {
                    let request = pool.batch_request(ep, *mode);
                    let response = call_match_batch(
                        &client,
                        request,
                        &format!("tick {t}"),
                        &call,
                        &log,
                        &mut counters,
                    )
                    .await?
                    .unwrap_or_default();
                    obs.preview = Some(MatchPreview {
                        riders: response
                            .assignments
                            .iter()
                            .map(|a| a.requests.len() as u32)
                            .sum(),
                        f_pick_s: response.f_pick_s,
                        f_detour_s: response.f_detour_s,
                    });
                    batch = Some(response);
                }
                let do_match = policy.decide(&obs);
                decisions += 1;
                if do_match {
                    matches += 1;
                    let response = match batch {
                        Some(b) => b,
                        None => {
                            let request = pool.batch_request(ep, *mode);
                            call_match_batch(
                                &client,
                                request,
                                &format!("tick {t}"),
                                &call,
                                &log,
                                &mut counters,
                            )
                            .await?
                            .unwrap_or_default()
                        }
                    };
                    if !response.assignments.is_empty() {
                        pool.activity.dispatched(t);
                    }
                    for a in &response.assignments {
                        pool.idle.remove(&a.driver);
                        for r in &a.requests {
                            pool.waiting.remove(r);
                        }
                    }
                    let whole = rm::Assignments {
                        stamp: stamp(t),
                        tick: t,
                        assignments: response.assignments,
                        f_pick_s: response.f_pick_s,
                        f_detour_s: response.f_detour_s,
                        solve_time_s: response.solve_time_s,
                        ..Default::default()
                    };
                    // In parts when larger than one sample; the world joins them.
                    for part in crate::parts::assignments_parts(whole, call.sample_budget)
                        .map_err(|r| anyhow::anyhow!("assignments of tick {t}: {r}"))?
                    {
                        pub_assignments
                            .publish(part)
                            .map_err(|e| anyhow::anyhow!("publish assignments: {e:?}"))?;
                    }
                    last_match = t as i64;
                }
                pub_decisions
                    .publish(rm::MatchDecision {
                        stamp: stamp(t),
                        tick: t,
                        r#match: do_match,
                        policy: policy.name(),
                        since_last_match_s: obs.since_last_match_s,
                        unmatched: obs.unmatched,
                        idle_drivers: obs.idle_drivers,
                        mean_wait_s: obs.mean_wait_s,
                        max_wait_s: obs.max_wait_s,
                        clock_s: obs.clock_s,
                        arrivals_recent: obs.arrivals_recent,
                        idle_trend: obs.idle_trend,
                        since_dispatch_s: obs.since_dispatch_s,
                        preview_riders: obs.preview.map_or(0, |p| p.riders),
                        preview_f_pick_s: obs.preview.map_or(0.0, |p| p.f_pick_s),
                        preview_f_detour_s: obs.preview.map_or(0.0, |p| p.f_detour_s),
                    })
                    .map_err(|e| anyhow::anyhow!("publish decision: {e:?}"))?;
                next_tick = t + 1;
                if t.is_multiple_of(50) {
                    let _ = pub_counters.publish(counters.to_msg(&me, t));
                }
            }
        }
    })?;
    Ok(Outcome {
        counters,
        decisions,
        matches,
    })
}

/// World samples are taken only from the participant whose episode this is (none before it);
/// `received` counts those (what the world's totals count: its own samples, never anybody
/// else's nor undecodable ones, which have no known sender).
fn world_sample<T>(
    m: Option<Result<(T, wire::Participant), Reject>>,
    owners: &wire::Owners,
    received: &mut u64,
    what: &'static str,
) -> Option<Result<T, Reject>> {
    m.map(|m| {
        m.and_then(|(x, from)| {
            owners.require_world(from, what)?;
            *received += 1;
            Ok(x)
        })
    })
}
