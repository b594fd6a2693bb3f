//! `demand_generator`: the world as a ROS 2 node. Runs one episode in lockstep (see [`super`]),
//! publishing what happens and applying the assignments it receives.

use super::{after, publisher, reject, samples, spin, subscription, RosArgs};
use crate::metrics::EpisodeMetrics;
use crate::msgs::{ridematch_msgs as rm, rosgraph_msgs, stamp};
use crate::parts::{Assembler, Order, Pushed};
use crate::scenario::Setup;
use crate::topics;
use crate::wire::{self, Counters, Reject};
use crate::world::{ApplyError, Assignment, Event, Fleet};
use anyhow::{bail, Context as _, Result};
use futures::{FutureExt, StreamExt};
use ros2_client::ParameterValue;
use std::collections::{BTreeMap, HashMap};
use std::time::{Duration, Instant};

pub const NODE: &str = "demand_generator";

/// How the episode is run.
#[derive(Debug, Clone)]
pub struct Options {
    pub run_id: String,
    /// The episode seed (the scenario is `setup.scenario(seed)`).
    pub seed: u64,
    /// Also wait for a recorder: at start, and never more than RECORDER_MAX_LAG_TICKS ahead of it.
    pub with_recorder: bool,
    /// Also wait for this many more readers of the stream topics (e.g. monitoring tools).
    pub extra_readers: usize,
    /// How long to wait for the other nodes to appear.
    pub startup_timeout: Duration,
    /// How long to wait for one tick's decision before giving up.
    pub decision_timeout: Duration,
}

/// What the run produced.
#[derive(Debug, serde::Serialize)]
pub struct Outcome {
    pub metrics: EpisodeMetrics,
    pub counters: Counters,
    pub wall_s: f64,
    /// The tick-by-tick assignments the world applied (for equality tests).
    pub applied: Vec<(u32, Vec<Assignment>)>,
}

pub fn run(ros: &RosArgs, setup: &Setup, opts: &Options) -> Result<Outcome> {
    let ctx = ros.context(NODE)?;
    let cfg = setup.world;
    let sc = setup.conditions(opts.seed);
    let mut node = ros.node(
        &ctx,
        NODE,
        &[
            ("run_id", ParameterValue::String(opts.run_id.clone())),
            (
                "mode",
                ParameterValue::String(cfg.params.mode.as_str().into()),
            ),
            // A string: ROS integers are i64 and the seed is a u64.
            ("seed", ParameterValue::String(opts.seed.to_string())),
            ("duration_s", ParameterValue::Integer(sc.duration_s as i64)),
        ],
    )?;
    let pub_episode = publisher::<rm::Episode>(&mut node, &topics::EPISODE)?;
    let pub_requests = publisher::<rm::RideRequest>(&mut node, &topics::REQUESTS)?;
    let pub_drivers = publisher::<rm::DriverState>(&mut node, &topics::DRIVER_STATES)?;
    let pub_events = publisher::<rm::RideEvent>(&mut node, &topics::EVENTS)?;
    let pub_tick = publisher::<rm::WorldTick>(&mut node, &topics::TICK)?;
    let pub_clock = publisher::<rosgraph_msgs::Clock>(&mut node, &topics::CLOCK)?;
    let pub_counters = publisher::<rm::NodeCounters>(&mut node, &topics::COUNTERS)?;
    let sub_decisions = subscription::<rm::MatchDecision>(&mut node, &topics::DECISIONS)?;
    let sub_assignments = subscription::<rm::Assignments>(&mut node, &topics::ASSIGNMENTS)?;
    let sub_progress = subscription::<rm::Progress>(&mut node, &topics::PROGRESS)?;
    super::start_liveliness(
        &mut node,
        NODE,
        rm::Progress::ROLE_WORLD,
        &[
            rm::Progress::ROLE_MATCH_MAKER,
            rm::Progress::ROLE_RECORDER,
            rm::Progress::ROLE_MATCHER,
        ],
    )?;
    spin(&mut node)?;
    let log = super::NodeLog::new(NODE, &node);
    log.info(&format!("ready as {}", node.fully_qualified_name()));

    // Wait until every reader of the world's streams and every writer it listens to is matched.
    let readers = 1 + opts.with_recorder as usize + opts.extra_readers;
    let deadline = Instant::now() + opts.startup_timeout;
    loop {
        let subs = [
            pub_requests.get_subscription_count(&node),
            pub_drivers.get_subscription_count(&node),
            pub_events.get_subscription_count(&node),
            pub_tick.get_subscription_count(&node),
        ];
        let ready = subs.iter().all(|&n| n >= readers)
            && sub_decisions.get_publisher_count(&node) >= 1
            && sub_assignments.get_publisher_count(&node) >= 1
            && (!opts.with_recorder || sub_progress.get_publisher_count(&node) >= 1);
        if ready {
            break;
        }
        if Instant::now() > deadline {
            bail!(
                "no match_maker{} appeared within {:?} (readers per stream topic: {subs:?}, decision writers: {})",
                if opts.with_recorder { " and recorder" } else { "" },
                opts.startup_timeout,
                sub_decisions.get_publisher_count(&node)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // A reader matched a moment ago may still miss a volatile sample: let the matches settle.
    std::thread::sleep(Duration::from_millis(300));
    let started = Instant::now();

    let scenario = setup.scenario_of(&sc, opts.seed);
    let requests_by_id: HashMap<u64, crate::demand::RequestSpec> =
        scenario.requests.iter().map(|r| (r.id, *r)).collect();
    let net = setup.net.clone();
    let nonce = wire::new_nonce();
    let mut owners = wire::Owners::of_world(nonce);
    let mut counters = Counters::default();
    pub_episode
        .publish(rm::Episode {
            run_id: opts.run_id.clone(),
            nonce,
            mode: cfg.params.mode.as_str().into(),
            seed: opts.seed,
            weekday: sc.weekday,
            start_s: sc.start_s,
            duration_s: sc.duration_s,
            demand_scale: sc.demand_scale,
            supply_scale: sc.supply_scale,
            fleet: match cfg.fleet {
                Fleet::Exogenous => "exogenous".into(),
                Fleet::Persistent => "persistent".into(),
            },
            cancel_after_s: cfg.cancel_after_s,
            driver_patience_s: cfg.driver_patience_s,
            speed_mps: cfg.params.speed_mps,
            min_ddr: cfg.params.min_ddr,
            pickup_cost: cfg.params.pickup_cost.as_str().into(),
            scenario: setup.spec.name.clone(),
            warmup_s: sc.warmup_s,
            warmup_policy: setup.spec.warmup_policy.name(),
            drain: sc.drain,
            rates: sc.rates.as_str().into(),
            cancel_penalty_s: sc.cancel_penalty_s,
            shocks: sc
                .shocks
                .iter()
                .map(|s| rm::DemandShock {
                    zones: s.zones.clone(),
                    start_s: s.start_s,
                    length_s: s.length_s,
                    multiplier: s.multiplier,
                })
                .collect(),
            road_nodes: net.node_count() as u32,
        })
        .map_err(|e| anyhow::anyhow!("publish /ride/episode: {e:?}"))?;

    let mut decisions = samples(&sub_decisions).fuse();
    let mut assignment_msgs = samples(&sub_assignments).fuse();
    let mut progress = samples(&sub_progress).fuse();
    let mut recorder_tick: Option<u32> = None;
    let mut match_maker_done = false;
    // Tick 0 waits until the match_maker (and the recorder) joined this episode: from then on
    // only they are listened to.
    smol::block_on(async {
        let mut others = 0u32;
        loop {
            let joined = owners.has_match_maker() && (!opts.with_recorder || owners.has_recorder());
            if joined {
                return Ok(());
            }
            let left = deadline.saturating_duration_since(Instant::now());
            futures::select! {
                p = progress.next() => {
                    if let Some(Ok((p, _))) = &p {
                        if p.kind == rm::Progress::JOINED && p.episode != nonce {
                            others += 1;
                        }
                    }
                    handle_progress(p, &mut owners, &mut recorder_tick, &mut match_maker_done, &mut counters, &log);
                }
                _ = after(left).fuse() => bail!(
                    "no match_maker{} joined episode {} within {:?}{}",
                    if opts.with_recorder { " and recorder" } else { "" },
                    opts.run_id,
                    opts.startup_timeout,
                    if others > 0 {
                        format!(" ({others} node(s) joined another episode: a second world is running on this domain and namespace)")
                    } else {
                        " (is a match_maker running, and not already serving another world on this domain and namespace?)".into()
                    }
                ),
            }
        }
    })?;
    log.info(&format!(
        "episode {} ({nonce:#018x}) joined by its match_maker{}",
        opts.run_id,
        if opts.with_recorder {
            " and recorder"
        } else {
            ""
        }
    ));

    let mut world = setup.world(scenario);
    world.record_events(true);
    let mut totals = (0u64, 0u64, 0u64);
    let mut driver_node: HashMap<u64, u32> = HashMap::new();
    let mut driver_status: HashMap<u64, u8> = HashMap::new();
    let mut applied = Vec::new();

    // Publishes everything the world did since the last call.
    let mut publish_events =
        |world: &mut crate::world::World, totals: &mut (u64, u64, u64)| -> Result<()> {
            for e in world.drain_events() {
                let mut state = |t: u32, id: u64, status: u8, node: u32| -> Result<()> {
                    if driver_status.insert(id, status) != Some(status) {
                        pub_drivers
                            .publish(wire::driver_msg(&net, t, id, status, node))
                            .map_err(|e| anyhow::anyhow!("publish driver state: {e:?}"))?;
                        totals.1 += 1;
                    }
                    Ok(())
                };
                match e {
                    Event::Requested { request, .. } => {
                        let spec = requests_by_id
                            .get(&request)
                            .context("world event for an unknown request")?;
                        pub_requests
                            .publish(wire::request_msg(&net, spec))
                            .map_err(|e| anyhow::anyhow!("publish request: {e:?}"))?;
                        totals.0 += 1;
                    }
                    Event::DriverIdle { t, driver, node } => {
                        driver_node.insert(driver, node);
                        state(t, driver, rm::DriverState::IDLE, node)?;
                    }
                    Event::DriverLeft { t, driver } => {
                        state(t, driver, rm::DriverState::OFFLINE, driver_node[&driver])?
                    }
                    Event::VehicleFree { t, driver, node } => {
                        driver_node.insert(driver, node);
                        if cfg.fleet == Fleet::Exogenous {
                            state(t, driver, rm::DriverState::OFFLINE, node)?;
                        }
                    }
                    Event::Matched { t, driver, .. } => {
                        state(t, driver, rm::DriverState::EN_ROUTE, driver_node[&driver])?
                    }
                    Event::PickedUp { t, request, driver } => {
                        let origin = requests_by_id[&request].origin;
                        driver_node.insert(driver, origin);
                        state(t, driver, rm::DriverState::ON_TRIP, origin)?;
                    }
                    Event::DroppedOff { .. } | Event::Cancelled { .. } => {}
                }
                if let Some(m) = wire::event_msg(&e) {
                    pub_events
                        .publish(m)
                        .map_err(|e| anyhow::anyhow!("publish event: {e:?}"))?;
                    totals.2 += 1;
                }
            }
            Ok(())
        };

    // The tick that says `done` (the window's length, or later with drain).
    let mut final_tick = sc.duration_s;
    smol::block_on(async {
        let mut pending_decisions: BTreeMap<u32, rm::MatchDecision> = BTreeMap::new();
        let mut pending_batches: BTreeMap<u32, rm::Assignments> = BTreeMap::new();
        // Only the current tick's parts are taken, so one tick is open at a time.
        let mut batch_parts = Assembler::new(1, crate::batch::MAX_BATCH_SIDE, Order::Any);
        // Tick by tick until the world is done: the window's end, or with drain the end of the
        // last scored request (the final /ride/tick says `done`).
        for t in 0.. {
            // Never run too far ahead of the recorder.
            while opts.with_recorder
                && t > topics::RECORDER_MAX_LAG_TICKS
                && recorder_tick.is_none_or(|r| r + topics::RECORDER_MAX_LAG_TICKS < t)
            {
                futures::select! {
                    p = progress.next() => handle_progress(p, &mut owners, &mut recorder_tick, &mut match_maker_done, &mut counters, &log),
                    _ = after(opts.decision_timeout).fuse() => bail!("the recorder stopped at tick {recorder_tick:?} (world at {t})"),
                }
            }
            let done = world.is_done();
            let (last_match_tick, last_dispatch_tick) =
                (world.last_match_tick(), world.last_dispatch_tick());
            let obs = if done { None } else { Some(world.begin_tick()) };
            publish_events(&mut world, &mut totals)?;
            pub_tick
                .publish(rm::WorldTick {
                    stamp: stamp(t),
                    tick: t,
                    requests_total: totals.0,
                    driver_states_total: totals.1,
                    events_total: totals.2,
                    done,
                    last_match_tick,
                    last_dispatch_tick,
                })
                .map_err(|e| anyhow::anyhow!("publish tick: {e:?}"))?;
            pub_clock
                .publish(rosgraph_msgs::Clock { clock: stamp(t) })
                .map_err(|e| anyhow::anyhow!("publish clock: {e:?}"))?;
            if done {
                final_tick = t;
                break;
            }
            // Warm-up: the world decides itself (no decision is expected from the match-maker).
            if world.in_warmup() {
                let warmup = setup.spec.warmup_policy;
                if warmup.decide(&obs.expect("not done")) {
                    world.act(true)?;
                }
                world.end_tick();
                continue;
            }
            // Wait for this tick's decision (and its batch when it matches).
            let decision = loop {
                if let Some(d) = pending_decisions.remove(&t) {
                    if !d.r#match || pending_batches.contains_key(&t) {
                        break d;
                    }
                    pending_decisions.insert(t, d);
                }
                futures::select! {
                    d = decisions.next() => match d.map(|d| d.and_then(|(d, from)| owners.require_match_maker(from, "decision").map(|()| d))) {
                        Some(Ok(d)) => buffer_for_tick(&mut pending_decisions, d.tick, t, d, "decision", &mut counters, &log),
                        Some(Err(r)) => reject(&mut counters, &log, "decision", r),
                        None => bail!("decision stream closed"),
                    },
                    a = assignment_msgs.next() => match a.map(|a| a.and_then(|(a, from)| owners.require_match_maker(from, "assignments").map(|()| a))) {
                        // Parts of this tick's batch are joined first; other ticks are refused.
                        Some(Ok(a)) if a.tick == t => match batch_parts.push(a) {
                            Ok(Pushed::Complete(a)) => buffer_for_tick(&mut pending_batches, a.tick, t, a, "assignments", &mut counters, &log),
                            Ok(Pushed::Stored { .. }) => counters.handled("assignment_parts"),
                            Ok(Pushed::Repeat { part }) => reject(&mut counters, &log, "assignments", Reject::BadParts(format!("part {part} of tick {t} arrived twice"))),
                            Err(r) => reject(&mut counters, &log, "assignments", r),
                        },
                        Some(Ok(a)) => buffer_for_tick(&mut pending_batches, a.tick, t, a, "assignments", &mut counters, &log),
                        Some(Err(r)) => reject(&mut counters, &log, "assignments", r),
                        None => bail!("assignment stream closed"),
                    },
                    p = progress.next() => handle_progress(p, &mut owners, &mut recorder_tick, &mut match_maker_done, &mut counters, &log),
                    _ = after(opts.decision_timeout).fuse() => bail!("no decision for tick {t} within {:?}: is match_maker running?", opts.decision_timeout),
                }
            };
            counters.handled("decisions");
            if decision.r#match {
                let batch = pending_batches.remove(&t).expect("waited for it");
                let mut list = Vec::with_capacity(batch.assignments.len());
                for a in &batch.assignments {
                    match wire::parse_assignment(cfg.params.mode, a) {
                        Ok(a) => list.push(a),
                        Err(r) => reject(&mut counters, &log, "assignment", r),
                    }
                }
                // Apply what is valid: drop each assignment the world refuses, with its reason.
                loop {
                    match world.apply_assignments(&list) {
                        Ok(_) => break,
                        Err(e) => {
                            let (bad, r) = match &e {
                                ApplyError::DriverNotIdle(d) => (
                                    list.iter().position(|a| a.driver == *d),
                                    Reject::DriverNotIdle(*d),
                                ),
                                ApplyError::RequestNotWaiting(q) => (
                                    list.iter().position(|a| a.requests.contains(q)),
                                    Reject::UnknownId {
                                        what: "waiting request",
                                        id: *q,
                                    },
                                ),
                                ApplyError::Duplicate(q) => (
                                    list.iter().rposition(|a| a.requests.contains(q)),
                                    Reject::DuplicateId {
                                        what: "request",
                                        id: *q,
                                    },
                                ),
                                ApplyError::BadSize(d, _) => (
                                    list.iter().position(|a| a.driver == *d),
                                    Reject::BadField(e.to_string()),
                                ),
                                ApplyError::Matching(_) => (None, Reject::BadField(e.to_string())),
                            };
                            reject(&mut counters, &log, "assignment", r);
                            match bad {
                                Some(i) => {
                                    list.remove(i);
                                }
                                None => bail!("cannot apply assignments: {e}"),
                            }
                        }
                    }
                }
                counters.handled("assignments");
                applied.push((t, list));
            }
            world.end_tick();
            if t % 50 == 0 || counters.rejected_total() > 0 && t % 10 == 0 {
                let _ = pub_counters.publish(counters.to_msg(&node.fully_qualified_name(), t));
            }
        }
        // Stay until the consumers confirm they hold everything (our writers must outlive the
        // retransmissions of the last samples).
        let deadline = Instant::now() + opts.decision_timeout;
        while !match_maker_done
            || (opts.with_recorder && recorder_tick.is_none_or(|r| r < final_tick))
        {
            futures::select! {
                p = progress.next() => handle_progress(p, &mut owners, &mut recorder_tick, &mut match_maker_done, &mut counters, &log),
                _ = after(Duration::from_millis(100)).fuse() => {
                    if Instant::now() > deadline {
                        log.warn(&format!("consumers did not confirm the end (match_maker: {match_maker_done}, recorder at {recorder_tick:?})"));
                        break;
                    }
                }
            }
        }
        Ok::<(), anyhow::Error>(())
    })?;
    let _ = pub_counters.publish(counters.to_msg(&node.fully_qualified_name(), final_tick));
    std::thread::sleep(Duration::from_millis(50));
    Ok(Outcome {
        metrics: world.metrics(),
        counters,
        wall_s: started.elapsed().as_secs_f64(),
        applied,
    })
}

/// Keeps a message for the tick being decided until both of the tick's messages are here;
/// refuses older ones (time going backwards), later ones (the match_maker decides tick t only
/// after the world published it, so a later tick is forged or broken: never stored) and a second
/// one for the same tick.
fn buffer_for_tick<T>(
    pending: &mut BTreeMap<u32, T>,
    tick: u32,
    now: u32,
    msg: T,
    what: &str,
    counters: &mut Counters,
    log: &super::NodeLog,
) {
    let refused = if tick < now {
        Some(Reject::TimeBackwards { got: tick, now })
    } else if tick > now {
        Some(Reject::FutureTick { got: tick, now })
    } else if let std::collections::btree_map::Entry::Vacant(e) = pending.entry(tick) {
        e.insert(msg);
        None
    } else {
        Some(Reject::DuplicateId {
            what: "message for tick",
            id: tick as u64,
        })
    };
    if let Some(r) = refused {
        reject(counters, log, what, r);
    }
}

/// A `Progress` sample: JOINED makes its sender the role's owner (see [`wire::Owners`]); HOLDS
/// of the recorder advances its tick, DONE of the match_maker ends its part. Anything from
/// another participant or episode is refused.
fn handle_progress(
    p: Option<Result<(rm::Progress, wire::Participant), Reject>>,
    owners: &mut wire::Owners,
    recorder: &mut Option<u32>,
    match_maker_done: &mut bool,
    counters: &mut Counters,
    log: &super::NodeLog,
) {
    let Some(p) = p else { return };
    match p.and_then(|(p, from)| owners.progress(from, &p).map(|_| p)) {
        Ok(p) => match (p.role, p.kind) {
            (rm::Progress::ROLE_RECORDER, rm::Progress::HOLDS) => {
                *recorder = Some(recorder.map_or(p.tick, |r| r.max(p.tick)))
            }
            (rm::Progress::ROLE_MATCH_MAKER, rm::Progress::DONE) => *match_maker_done = true,
            _ => {}
        },
        Err(r) => reject(counters, log, "progress", r),
    }
}
