//! `recorder`: subscribes to every topic of [`topics::RECORDED`] and writes them to a
//! rosbag2-compatible bag ([`crate::bag`]) as they arrive, like `ros2 bag record`. It knows the
//! episode protocol, so it also reports its progress (the world never runs far ahead of it) and
//! stops by itself once it holds the whole episode.

use super::now_ns;
use super::{after, publisher, reject, samples, subscription, RosArgs};
use crate::bag::BagWriter;
use crate::msgs::{cdr_encode, foxglove_msgs, ridematch_msgs as rm, rosgraph_msgs, stamp};
use crate::topics;
use crate::wire::{Counters, Participant};
use anyhow::{bail, Context as _, Result};
use futures::{FutureExt, StreamExt};
use ros2_client::ParameterValue;
use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::Duration;

pub const NODE: &str = "recorder";

#[derive(Debug, serde::Serialize)]
pub struct Outcome {
    pub bag: PathBuf,
    pub messages: Vec<(String, u64)>,
    pub counters: Counters,
    pub complete: bool,
}

/// A sample of a recorded topic, decoded.
enum Sample {
    Requests(rm::RideRequest),
    Drivers(rm::DriverState),
    Events(rm::RideEvent),
    Tick(rm::WorldTick),
    Clock(rosgraph_msgs::Clock),
    Decisions(rm::MatchDecision),
    Assignments(rm::Assignments),
}

impl Sample {
    /// The tick the sample belongs to (its stamp's whole seconds), if it has a stamp.
    fn tick(&self) -> Option<u32> {
        use crate::msgs::RosMessage;
        let stamp = match self {
            Sample::Requests(m) => m.sim_stamp(),
            Sample::Drivers(m) => m.sim_stamp(),
            Sample::Events(m) => m.sim_stamp(),
            Sample::Tick(m) => m.sim_stamp(),
            Sample::Clock(m) => m.sim_stamp(),
            Sample::Decisions(m) => m.sim_stamp(),
            Sample::Assignments(m) => m.sim_stamp(),
        };
        stamp.map(|t| t.sec.max(0) as u32)
    }

    /// Whether the match_maker (not the world) is the topic's writer.
    fn is_match_makers(&self) -> bool {
        matches!(self, Sample::Decisions(_) | Sample::Assignments(_))
    }
}

/// Samples whose writer's role nobody holds yet (DDS does not order across writers: a decision
/// may overtake its match_maker's JOINED), kept until it is known. At most this many; more are
/// refused.
pub const MAX_PENDING: usize = 10_000;

/// JOINED messages kept while the recorder waits for the episode they name.
const MAX_EARLY_JOINS: usize = 64;

/// How long a recorder that continues a bag waits for the world to take it (its snapshot).
pub const REJOIN_WAIT: Duration = Duration::from_secs(10);

/// Whether `dir` holds a bag already, and of which episode: `None` for a new (or empty)
/// directory; `Some(last)` when it holds a bag of the episode `nonce`, with the last tick its
/// files hold (a recorder restarted mid-episode continues it); an error for another episode's.
fn earlier_bag(dir: &Path, nonce: u64) -> Result<Option<Option<u32>>> {
    let empty = std::fs::read_dir(dir).map_or(true, |mut d| d.next().is_none());
    if empty {
        return Ok(None);
    }
    let rec = crate::replay::Recording::from_bag(dir).with_context(|| {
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

/// Nanoseconds of a stamp (negative stamps, refused elsewhere, count as 0).
fn stamp_ns(t: &crate::msgs::builtin_interfaces::Time) -> u64 {
    (t.sec.max(0) as u64) * 1_000_000_000 + t.nanosec as u64
}

/// Where and how the recorder writes.
#[derive(Debug, Clone)]
pub struct Options {
    /// One bag directory per run id in here.
    pub bags_dir: PathBuf,
    /// Exactly this bag directory (one episode).
    pub out: Option<PathBuf>,
    /// During an episode, give up after this long without a sample.
    pub idle_timeout: Duration,
    /// Episodes to record (`None`: until SIGINT/SIGTERM).
    pub episodes: Option<u64>,
    /// A new file every this many simulated seconds (0: one file per bag).
    pub max_bag_duration_s: u32,
}

/// Records episode after episode, each into `<bags_dir>/<run_id>/` (or exactly `out` when
/// given, for one episode), until `episodes` are recorded (`None`: until SIGINT/SIGTERM, which
/// also finishes the bag being written); `report` gets each bag's outcome.
pub fn run(ros: &RosArgs, opts: &Options, mut report: impl FnMut(&Outcome)) -> Result<()> {
    let (bags_dir, out, idle_timeout, episodes) = (
        opts.bags_dir.as_path(),
        opts.out.as_deref(),
        opts.idle_timeout,
        opts.episodes,
    );
    anyhow::ensure!(
        out.is_none() || episodes == Some(1),
        "--out names one bag: record one episode (--episodes 1), or use --bags-dir"
    );
    let ctx = ros.context(NODE)?;
    let mut node = ros.node(
        &ctx,
        NODE,
        &[(
            "bags_dir",
            ParameterValue::String(bags_dir.display().to_string()),
        )],
    )?;
    let sub_episode = subscription::<rm::Episode>(&mut node, &topics::EPISODE)?;
    let sub_requests = subscription::<rm::RideRequest>(&mut node, &topics::REQUESTS)?;
    let sub_drivers = subscription::<rm::DriverState>(&mut node, &topics::DRIVER_STATES)?;
    let sub_events = subscription::<rm::RideEvent>(&mut node, &topics::EVENTS)?;
    let sub_tick = subscription::<rm::WorldTick>(&mut node, &topics::TICK)?;
    let sub_clock = subscription::<rosgraph_msgs::Clock>(&mut node, &topics::CLOCK)?;
    let sub_decisions = subscription::<rm::MatchDecision>(&mut node, &topics::DECISIONS)?;
    let sub_assignments = subscription::<rm::Assignments>(&mut node, &topics::ASSIGNMENTS)?;
    let pub_progress = publisher::<rm::Progress>(&mut node, &topics::RECORDER_PROGRESS)?;
    let sub_progress = subscription::<rm::Progress>(&mut node, &topics::PROGRESS)?;
    let sub_snapshot = subscription::<rm::WorldSnapshot>(&mut node, &topics::SNAPSHOT)?;
    let (lifecycle, log) = super::start_node(
        &mut node,
        ros,
        NODE,
        (
            rm::Progress::ROLE_RECORDER,
            &[rm::Progress::ROLE_WORLD, rm::Progress::ROLE_MATCH_MAKER],
        ),
        super::lifecycle::OnShutdown::Terminate,
    )?;
    let me = node.fully_qualified_name();
    let my_participant = super::own_participant(&ctx);

    /// A new bag in `dir`, or (`resume`) the next file of the one there.
    fn open(dir: &Path, resume: bool) -> Result<BagWriter> {
        let mut writer = if resume {
            BagWriter::resume(dir)?
        } else {
            BagWriter::create(dir)?
        };
        for t in topics::RECORDED {
            writer.add_topic(t)?;
        }
        writer.add_topic(&topics::MAP)?;
        Ok(writer)
    }
    let ch =
        |t: &topics::Topic| topics::recorded_channel(t).expect("the recorder records this topic");

    let mut s_episode = samples(&sub_episode).fuse();
    let mut s_requests = samples(&sub_requests).fuse();
    let mut s_drivers = samples(&sub_drivers).fuse();
    let mut s_events = samples(&sub_events).fuse();
    let mut s_tick = samples(&sub_tick).fuse();
    let mut s_clock = samples(&sub_clock).fuse();
    let mut s_decisions = samples(&sub_decisions).fuse();
    let mut s_assignments = samples(&sub_assignments).fuse();
    let mut s_progress = samples(&sub_progress).fuse();
    let mut s_snapshot = samples(&sub_snapshot).fuse();

    let mut signals =
        async_signal::Signals::new([async_signal::Signal::Term, async_signal::Signal::Int])
            .context("cannot listen for SIGINT/SIGTERM")?
            .fuse();
    let mut recorded = 0u64;
    // One bag per episode; the subscriptions stay.
    loop {
        if !lifecycle.wait_until_active(&log) {
            log.info("shut down (lifecycle)");
            return Ok(());
        }
        let mut counters = Counters::default();
        let mut owners = crate::wire::Owners::default();
        let mut sink: Option<BagWriter> = None;
        let mut pending: Vec<(Sample, Participant, u64)> = Vec::new();
        // Per-tick completeness: (requests, driver states, events) received, world ticks, decisions, batches.
        let mut received = (0u64, 0u64, 0u64);
        let mut world_ticks: BTreeMap<u32, rm::WorldTick> = BTreeMap::new();
        let mut decided: BTreeMap<u32, bool> = BTreeMap::new();
        let mut batches: HashSet<u32> = HashSet::new();
        let mut confirmed: Option<u32> = None;
        let mut complete = false;

        // Ticks before this are the world's warm-up: no decision is expected for them.
        let mut warmup_s = 0u32;
        // A world paced by the wall clock does not wait for decisions: a tick is whole with its
        // world data, and a decision that comes (late or never) is recorded as it arrives.
        let mut paced = false;
        let mut sim_now_ns = 0u64;
        let mut episode_nonce = 0u64;
        let mut owners_changed = false;
        let mut early_joins: Vec<(rm::Progress, Participant)> = Vec::new();
        // Participants that said JOINED as match_maker after the owner did.
        let mut candidates: HashSet<Participant> = HashSet::new();
        let mut map = crate::mapview::MapView::new();
        // A recorder that continues a bag (restarted mid-episode): since when it waits for the
        // world's snapshot (it holds every sample until then), and the last tick the earlier
        // files hold.
        let mut resync: Option<std::time::Instant> = None;
        let mut earlier_last_tick: Option<u32> = None;
        let mut last_join = std::time::Instant::now();
        // Samples at or before this tick belong to the gap (the world's snapshot tick).
        let mut resumed_after: Option<u32> = None;
        // The map needs the whole history of the vehicles: it is drawn only from tick 0 on.
        let mut draw_map = true;
        let mut interrupted = false;
        let map_channel = topics::RECORDED.len();
        let result: Result<()> = smol::block_on(async {
            loop {
                let got: Option<(Sample, Participant)> = futures::select! {
                    // Never a path from the network: the run id names a directory under --bags.
                    m = s_episode.next() => {
                        let m = m.map(|m| m.and_then(|(e, from)| {
                            crate::wire::check_run_id(&e.run_id)?;
                            owners.episode(from, e.nonce).map(|first| (e, first))
                        }));
                        match m {
                            Some(Ok((e, true))) => {
                                warmup_s = e.warmup_s;
                                paced = e.clock_factor > 0.0;
                                let dir = out.map(Path::to_path_buf).unwrap_or_else(|| bags_dir.join(&e.run_id));
                                let earlier = earlier_bag(&dir, e.nonce)?;
                                if let Some(last) = earlier {
                                    log.info(&format!("continuing the bag of episode {} in {} (its files hold ticks up to {last:?}): waiting for the world to take this recorder", e.run_id, dir.display()));
                                    resync = Some(std::time::Instant::now());
                                    earlier_last_tick = last;
                                    draw_map = false;
                                } else {
                                    log.info(&format!("recording episode {} to {}", e.run_id, dir.display()));
                                }
                                let mut s = open(&dir, earlier.is_some())?;
                                s.split_every(opts.max_bag_duration_s);
                                s.write(ch(&topics::EPISODE), sim_now_ns, now_ns(), &cdr_encode(&e)?)?;
                                sink = Some(s);
                                counters.handled("messages");
                                super::await_writers(&log, &e.run_id, || {
                                    vec![
                                        sub_requests.get_publisher_count(&node),
                                        sub_drivers.get_publisher_count(&node),
                                        sub_events.get_publisher_count(&node),
                                        sub_tick.get_publisher_count(&node),
                                        sub_clock.get_publisher_count(&node),
                                        sub_decisions.get_publisher_count(&node),
                                        sub_assignments.get_publisher_count(&node),
                                    ]
                                });
                                pub_progress
                                    .publish(progress(&me, rm::Progress::JOINED, e.nonce, 0))
                                    .map_err(|e| anyhow::anyhow!("publish progress: {e:?}"))?;
                                last_join = std::time::Instant::now();
                                episode_nonce = e.nonce;
                                owners_changed = true;
                                for (p, from) in early_joins.drain(..).filter(|(p, _)| p.episode == e.nonce) {
                                    if let Err(r) = owners.progress(from, &p) {
                                        reject(&mut counters, &log, "progress", r);
                                    }
                                }
                            }
                            // The same episode again (a transient-local copy).
                            Some(Ok((_, false))) => {}
                            Some(Err(r)) => reject(&mut counters, &log, "episode", r),
                            None => bail!("episode stream closed"),
                        }
                        None
                    },
                    m = s_requests.next() => sample(m, Sample::Requests, &mut counters, &log)?,
                    m = s_drivers.next() => sample(m, Sample::Drivers, &mut counters, &log)?,
                    m = s_events.next() => sample(m, Sample::Events, &mut counters, &log)?,
                    m = s_tick.next() => sample(m, Sample::Tick, &mut counters, &log)?,
                    m = s_clock.next() => sample(m, Sample::Clock, &mut counters, &log)?,
                    m = s_decisions.next() => sample(m, Sample::Decisions, &mut counters, &log)?,
                    m = s_assignments.next() => sample(m, Sample::Assignments, &mut counters, &log)?,
                    // Who the episode's match_maker is: the participant that joined it.
                    m = s_progress.next() => {
                        match m {
                            Some(Ok((p, from))) if owners.nonce() == Some(p.episode) && p.role == rm::Progress::ROLE_MATCH_MAKER => {
                                match owners.progress(from, &p) {
                                    Ok(joined) => owners_changed |= joined,
                                    Err(r) => {
                                        // Maybe a match_maker about to take over (the world's
                                        // snapshot will say): its samples wait, not refused yet.
                                        if p.kind == rm::Progress::JOINED && candidates.len() < MAX_EARLY_JOINS {
                                            candidates.insert(from);
                                        }
                                        reject(&mut counters, &log, "progress", r)
                                    }
                                }
                            }
                            // A JOINED may overtake the episode it joins (DDS orders per writer only):
                            // keep it (a few) until the episode is here.
                            Some(Ok((p, from))) if owners.nonce().is_none() && p.role == rm::Progress::ROLE_MATCH_MAKER && p.kind == rm::Progress::JOINED => {
                                if early_joins.len() < MAX_EARLY_JOINS {
                                    early_joins.push((p, from));
                                }
                            }
                            // Our own reports, and other episodes' (not ours to judge).
                            Some(Ok(_)) => {}
                            Some(Err(r)) => reject(&mut counters, &log, "progress", r),
                            None => bail!("progress stream closed"),
                        }
                        None
                    },
                    // A new match_maker took over the episode: the world's snapshot names it.
                m = s_snapshot.next() => {
                    match m {
                        Some(Ok((s, from))) if owners.world(from) == crate::wire::Ownership::Owner && owners.nonce() == Some(s.episode) => {
                            let new = crate::wire::Participant(s.match_maker);
                            if owners.match_maker(new) != crate::wire::Ownership::Owner {
                                log.info(&format!("a new match_maker (participant {new}) took over at tick {}", s.tick));
                                owners.take_over_match_maker(new);
                                owners_changed = true;
                                counters.handled("match_maker_rejoined");
                            }
                            // The world took this recorder (it continues a bag): it records
                            // from the snapshot's tick on; what came before is a gap.
                            if resync.is_some() && s.recorder == my_participant.0 {
                                resync = None;
                                resumed_after = Some(s.tick);
                                received = (s.requests_total, s.driver_states_total, s.events_total);
                                confirmed = Some(s.tick);
                                world_ticks.clear();
                                let first = earlier_last_tick.map_or(0, |t| t + 1);
                                log.info(&format!("the world took this recorder at tick {}", s.tick));
                                if first <= s.tick {
                                    if let Some(w) = sink.as_mut() {
                                        w.record_gap(first, s.tick)?;
                                    }
                                    log.info(&format!("ticks {first}–{} are a gap in the bag", s.tick));
                                }
                                counters.handled("rejoined");
                                owners_changed = true;
                            }
                        }
                        // Other episodes' snapshots are not ours to judge.
                        Some(Ok(_)) => {}
                        Some(Err(r)) => reject(&mut counters, &log, "snapshot", r),
                        None => bail!("snapshot stream closed"),
                    }
                    None
                },
                // Wait for an episode as long as it takes (like `ros2 bag record`); during one, silence means the world died.
                    _ = after(match resync {
                        // Waiting to be taken: JOINED again every second (the world takes a new
                        // recorder only once the old one has been silent for a while).
                        Some(_) => Duration::from_secs(1),
                        None if sink.is_some() => idle_timeout,
                        None => super::FOREVER,
                    }).fuse() => {
                        if resync.is_none() {
                            bail!("nothing arrived for {idle_timeout:?}")
                        }
                        None
                    },
                    // SIGINT / SIGTERM: stop recording and finish the bag (footer, summary, metadata).
                    sig = signals.next() => {
                        log.info(&format!("stopping on {sig:?}: finishing the bag"));
                        interrupted = true;
                        return Ok(());
                    },
                };
                // Take a sample from its topic's owner, keep one whose owner is not known yet, refuse the rest.
                let wall_ns = now_ns();
                if let Some((sample, from)) = got {
                    pending.push((sample, from, wall_ns));
                }
                if let Some(since) = resync {
                    // Everything waits for the snapshot, which says what belongs to the gap.
                    anyhow::ensure!(
                        pending.len() <= MAX_PENDING && since.elapsed() < REJOIN_WAIT,
                        "the world did not take this recorder within {REJOIN_WAIT:?} ({} samples wait): is the episode over, or another recorder recording it?",
                        pending.len()
                    );
                    if last_join.elapsed() >= Duration::from_secs(1) {
                        pub_progress
                            .publish(progress(&me, rm::Progress::JOINED, episode_nonce, 0))
                            .map_err(|e| anyhow::anyhow!("publish progress: {e:?}"))?;
                        last_join = std::time::Instant::now();
                    }
                    continue;
                }
                // Only a change of owners can settle the older kept samples.
                let mut i = if std::mem::take(&mut owners_changed) {
                    0
                } else {
                    pending.len().saturating_sub(1)
                };
                while i < pending.len() {
                    let (sample, from, _) = &pending[i];
                    let ownership = if sample.is_match_makers() {
                        owners.match_maker(*from)
                    } else {
                        owners.world(*from)
                    };
                    match ownership {
                        crate::wire::Ownership::Unknown if pending.len() <= MAX_PENDING => i += 1,
                        crate::wire::Ownership::Foreign
                            if sample.is_match_makers()
                                && candidates.contains(from)
                                && pending.len() <= MAX_PENDING =>
                        {
                            i += 1
                        }
                        crate::wire::Ownership::Unknown | crate::wire::Ownership::Foreign => {
                            let (sample, _, _) = pending.remove(i);
                            let what = if sample.is_match_makers() {
                                ("sample", "the match_maker")
                            } else {
                                ("sample", "the world")
                            };
                            reject(
                                &mut counters,
                                &log,
                                "sample",
                                crate::wire::Reject::ForeignParticipant {
                                    what: what.0,
                                    owner: what.1,
                                },
                            );
                        }
                        crate::wire::Ownership::Owner
                            if resumed_after
                                .is_some_and(|r| sample.tick().is_some_and(|t| t <= r)) =>
                        {
                            // A sample of a tick in the gap (the bag resumes after it).
                            pending.remove(i);
                            counters.handled("gap_samples_dropped");
                        }
                        crate::wire::Ownership::Owner => {
                            // In arrival order among the kept ones.
                            let (sample, _, wall_ns) = pending.remove(i);
                            let (channel, data) = match &sample {
                                Sample::Requests(r) => {
                                    received.0 += 1;
                                    map.request(r);
                                    (ch(&topics::REQUESTS), encoded(r)?)
                                }
                                Sample::Drivers(d) => {
                                    received.1 += 1;
                                    map.driver(d);
                                    (ch(&topics::DRIVER_STATES), encoded(d)?)
                                }
                                Sample::Events(e) => {
                                    received.2 += 1;
                                    map.event(e);
                                    (ch(&topics::EVENTS), encoded(e)?)
                                }
                                Sample::Tick(t) => {
                                    world_ticks.insert(t.tick, t.clone());
                                    (ch(&topics::TICK), encoded(t)?)
                                }
                                Sample::Clock(c) => (ch(&topics::CLOCK), encoded(c)?),
                                Sample::Decisions(d) => {
                                    decided.insert(d.tick, d.r#match);
                                    (ch(&topics::DECISIONS), encoded(d)?)
                                }
                                Sample::Assignments(a) => {
                                    batches.insert(a.tick);
                                    (ch(&topics::ASSIGNMENTS), encoded(a)?)
                                }
                            };
                            // The bag's timeline is simulated time: the message's own stamp, else the
                            // latest simulated time seen. Wall receive time is kept too.
                            let (bytes, sim_ns) = data;
                            let sim_ns = sim_ns.unwrap_or(sim_now_ns);
                            sim_now_ns = sim_now_ns.max(sim_ns);
                            sink.as_mut()
                                .expect("owners are known only once the bag is open")
                                .write(channel, sim_ns, wall_ns, &bytes)?;
                            counters.handled("messages");
                        }
                    }
                }
                // Advance the confirmed tick: world data of t complete, and t decided (with its batch).
                loop {
                    let next = confirmed.map_or(0, |c| c + 1);
                    let Some(wt) = world_ticks.get(&next) else {
                        break;
                    };
                    let data_complete = received.0 >= wt.requests_total
                        && received.1 >= wt.driver_states_total
                        && received.2 >= wt.events_total;
                    let decision_complete = wt.done
                        || next < warmup_s
                        || paced
                        || decided
                            .get(&next)
                            .is_some_and(|&m| !m || batches.contains(&next));
                    if !(data_complete && decision_complete && sink.is_some()) {
                        break;
                    }
                    confirmed = Some(next);
                    // A tick's matches reach the world after its WorldTick, so the map of tick t is
                    // complete once tick t + 1 is (or at the end).
                    let drawable = if wt.done {
                        Some(next)
                    } else {
                        next.checked_sub(1)
                    };
                    let from = map.next_tick();
                    for t in drawable
                        .into_iter()
                        .filter(|_| draw_map)
                        .flat_map(|d| from..=d)
                    {
                        if let (Some(snap), Some(s)) = (map.render(t), sink.as_mut()) {
                            let msg = foxglove_msgs::GeoJSON {
                                geojson: snap.geojson(),
                            };
                            s.write(
                                map_channel,
                                t as u64 * 1_000_000_000,
                                now_ns(),
                                &cdr_encode(&msg)?,
                            )?;
                        }
                    }
                    if wt.done {
                        complete = true;
                        break;
                    }
                    if next.is_multiple_of(topics::RECORDER_MAX_LAG_TICKS) {
                        // Progress promises what is on disk: close the chunk first.
                        if let Some(s) = sink.as_mut() {
                            s.flush()?;
                        }
                        pub_progress
                            .publish(progress(&me, rm::Progress::HOLDS, episode_nonce, next))
                            .map_err(|e| anyhow::anyhow!("publish progress: {e:?}"))?;
                    }
                }
                if complete {
                    return Ok(());
                }
            }
        });
        let Some(writer) = sink else {
            result?;
            if interrupted {
                return Ok(());
            }
            bail!("no episode was seen: nothing recorded");
        };
        // What still waits for an owner is nobody's: refused now.
        for _ in pending.drain(..) {
            reject(
                &mut counters,
                &log,
                "sample",
                crate::wire::Reject::ForeignParticipant {
                    what: "sample",
                    owner: "the match_maker",
                },
            );
        }
        let messages = writer.counts();
        let bag = writer.finish()?;
        super::return_free_memory();
        if interrupted {
            log.info(&format!(
                "stopped before the episode's end; {} is finished and holds what arrived",
                bag.display()
            ));
            report(&Outcome {
                bag,
                messages,
                counters,
                complete: false,
            });
            return Ok(());
        }
        result.with_context(|| {
            format!(
                "recording stopped early; {} holds what arrived",
                bag.display()
            )
        })?;
        let last = confirmed.expect("complete");
        pub_progress
            .publish(progress(&me, rm::Progress::HOLDS, episode_nonce, last))
            .map_err(|e| anyhow::anyhow!("publish progress: {e:?}"))?;
        report(&Outcome {
            bag,
            messages,
            counters,
            complete,
        });
        recorded += 1;
        if episodes.is_some_and(|n| recorded >= n) {
            // Let the last HOLDS be acknowledged before the writer goes away.
            std::thread::sleep(Duration::from_millis(300));
            return Ok(());
        }
    }
}

/// A recorder's `Progress`.
fn progress(me: &str, kind: u8, episode: u64, tick: u32) -> rm::Progress {
    rm::Progress {
        stamp: stamp(tick),
        node: me.into(),
        role: rm::Progress::ROLE_RECORDER,
        kind,
        episode,
        tick,
    }
}

/// A received sample as a [`Sample`] with its sender; a refused one is counted and gives `None`.
fn sample<T>(
    m: Option<Result<(T, Participant), crate::wire::Reject>>,
    wrap: fn(T) -> Sample,
    counters: &mut Counters,
    log: &super::NodeLog,
) -> Result<Option<(Sample, Participant)>> {
    match m {
        Some(Ok((msg, from))) => Ok(Some((wrap(msg), from))),
        Some(Err(r)) => {
            reject(counters, log, "sample", r);
            Ok(None)
        }
        None => bail!("a subscription stream closed"),
    }
}

/// CDR bytes of a message and its simulated time, if it carries one.
fn encoded<T: crate::msgs::RosMessage>(msg: &T) -> Result<(Vec<u8>, Option<u64>)> {
    Ok((cdr_encode(msg)?, msg.sim_stamp().map(stamp_ns)))
}
