//! `recorder`: subscribes to every topic of [`topics::RECORDED`] and writes them to a
//! rosbag2-compatible bag ([`crate::bag`]) as they arrive, like `ros2 bag record`. It knows the
//! episode protocol, so it also reports its progress (the world never runs far ahead of it) and
//! stops by itself once it holds the whole episode.

use super::{after, publisher, reject, samples, spin, subscription, RosArgs};
use crate::bag::BagWriter;
use crate::msgs::{cdr_encode, foxglove_msgs, ridematch_msgs as rm, rosgraph_msgs, stamp};
use crate::topics;
use crate::wire::Counters;
use anyhow::{bail, Context as _, Result};
use futures::{FutureExt, StreamExt};
use ros2_client::ParameterValue;
use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

pub const NODE: &str = "recorder";

#[derive(Debug, serde::Serialize)]
pub struct Outcome {
    pub bag: PathBuf,
    pub messages: Vec<(String, u64)>,
    pub counters: Counters,
    pub complete: bool,
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// Messages that arrive before the episode message names the bag.
struct Pending {
    channel: usize,
    sim_ns: u64,
    wall_ns: u64,
    data: Vec<u8>,
}

/// Nanoseconds of a stamp (negative stamps, refused elsewhere, count as 0).
fn stamp_ns(t: &crate::msgs::builtin_interfaces::Time) -> u64 {
    (t.sec.max(0) as u64) * 1_000_000_000 + t.nanosec as u64
}

/// Records one episode into `<bags_dir>/<run_id>/` (or exactly `out` when given).
pub fn run(
    ros: &RosArgs,
    bags_dir: &Path,
    out: Option<&Path>,
    idle_timeout: Duration,
) -> Result<Outcome> {
    let ctx = ros.context()?;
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
    let pub_progress = publisher::<rm::Progress>(&mut node, &topics::PROGRESS)?;
    spin(&mut node)?;
    let log = super::NodeLog::new(NODE, &node);
    log.info(&format!("ready as {}", node.fully_qualified_name()));
    let me = node.fully_qualified_name();

    let mut counters = Counters::default();
    let mut sink: Option<BagWriter> = None;
    let mut pending: Vec<Pending> = Vec::new();
    // Per-tick completeness: (requests, driver states, events) received, world ticks, decisions, batches.
    let mut received = (0u64, 0u64, 0u64);
    let mut world_ticks: BTreeMap<u32, rm::WorldTick> = BTreeMap::new();
    let mut decided: BTreeMap<u32, bool> = BTreeMap::new();
    let mut batches: HashSet<u32> = HashSet::new();
    let mut confirmed: Option<u32> = None;
    let mut complete = false;

    let mut s_episode = samples(&sub_episode).fuse();
    let mut s_requests = samples(&sub_requests).fuse();
    let mut s_drivers = samples(&sub_drivers).fuse();
    let mut s_events = samples(&sub_events).fuse();
    let mut s_tick = samples(&sub_tick).fuse();
    let mut s_clock = samples(&sub_clock).fuse();
    let mut s_decisions = samples(&sub_decisions).fuse();
    let mut s_assignments = samples(&sub_assignments).fuse();

    fn open(dir: &Path) -> Result<BagWriter> {
        let mut writer = BagWriter::create(dir)?;
        for t in topics::RECORDED {
            writer.add_topic(t)?;
        }
        writer.add_topic(&topics::MAP)?;
        Ok(writer)
    }
    let ch =
        |t: &topics::Topic| topics::recorded_channel(t).expect("the recorder records this topic");

    // Ticks before this are the world's warm-up: no decision is expected for them.
    let mut warmup_s = 0u32;
    let mut sim_now_ns = 0u64;
    let mut map = crate::mapview::MapView::new();
    let mut signals =
        async_signal::Signals::new([async_signal::Signal::Term, async_signal::Signal::Int])
            .context("cannot listen for SIGINT/SIGTERM")?
            .fuse();
    let mut interrupted = false;
    let map_channel = topics::RECORDED.len();
    let result: Result<()> = smol::block_on(async {
        loop {
            let got: Option<Received> = futures::select! {
                // Never a path from the network: the run id names a directory under --bags.
                m = s_episode.next() => match m.map(|m| m.and_then(|e| if out.is_none() { crate::wire::check_run_id(&e.run_id).map(|()| e) } else { Ok(e) })) {
                    Some(Ok(e)) => {
                        if sink.is_none() {
                            warmup_s = e.warmup_s;
                            let dir = out.map(Path::to_path_buf).unwrap_or_else(|| bags_dir.join(&e.run_id));
                            log.info(&format!("recording episode {} to {}", e.run_id, dir.display()));
                            let mut s = open(&dir)?;
                            for p in pending.drain(..) {
                                s.write(p.channel, p.sim_ns, p.wall_ns, &p.data)?;
                            }
                            sink = Some(s);
                        }
                        Some((ch(&topics::EPISODE), None, cdr_encode(&e)?))
                    }
                    Some(Err(r)) => { reject(&mut counters, &log, "episode", r); None }
                    None => bail!("episode stream closed"),
                },
                m = s_requests.next() => {
                    received.0 += 1;
                    if let Some(Ok(r)) = &m { map.request(r) }
                    encode(ch(&topics::REQUESTS), m, &mut counters, &log)?
                },
                m = s_drivers.next() => {
                    received.1 += 1;
                    if let Some(Ok(d)) = &m { map.driver(d) }
                    encode(ch(&topics::DRIVER_STATES), m, &mut counters, &log)?
                },
                m = s_events.next() => {
                    received.2 += 1;
                    if let Some(Ok(e)) = &m { map.event(e) }
                    encode(ch(&topics::EVENTS), m, &mut counters, &log)?
                },
                m = s_tick.next() => {
                    if let Some(Ok(t)) = &m {
                        world_ticks.insert(t.tick, t.clone());
                    }
                    encode(ch(&topics::TICK), m, &mut counters, &log)?
                },
                m = s_clock.next() => encode(ch(&topics::CLOCK), m, &mut counters, &log)?,
                m = s_decisions.next() => {
                    if let Some(Ok(d)) = &m {
                        decided.insert(d.tick, d.r#match);
                    }
                    encode(ch(&topics::DECISIONS), m, &mut counters, &log)?
                },
                m = s_assignments.next() => {
                    if let Some(Ok(a)) = &m {
                        batches.insert(a.tick);
                    }
                    encode(ch(&topics::ASSIGNMENTS), m, &mut counters, &log)?
                },
                // Wait for an episode as long as it takes (like `ros2 bag record`); during one, silence means the world died.
                _ = after(if sink.is_some() { idle_timeout } else { super::FOREVER }).fuse() => bail!("nothing arrived for {idle_timeout:?}"),
                // SIGINT / SIGTERM: stop recording and finish the bag (footer, summary, metadata).
                sig = signals.next() => {
                    log.info(&format!("stopping on {sig:?}: finishing the bag"));
                    interrupted = true;
                    return Ok(());
                },
            };
            if let Some((channel, sim_ns, data)) = got {
                // The bag's timeline is simulated time: the message's own stamp, else (the
                // episode message) the latest simulated time seen. Wall receive time is kept too.
                let sim_ns = sim_ns.unwrap_or(sim_now_ns);
                sim_now_ns = sim_now_ns.max(sim_ns);
                let wall_ns = now_ns();
                match sink.as_mut() {
                    Some(s) => s.write(channel, sim_ns, wall_ns, &data)?,
                    None => pending.push(Pending {
                        channel,
                        sim_ns,
                        wall_ns,
                        data,
                    }),
                }
                counters.handled("messages");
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
                for t in drawable.into_iter().flat_map(|d| from..=d) {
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
                        .publish(rm::Progress {
                            stamp: stamp(next),
                            node: me.clone(),
                            tick: next,
                        })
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
        bail!("no episode was seen: nothing recorded");
    };
    let messages = writer.counts();
    let bag = writer.finish()?;
    if interrupted {
        log.info(&format!(
            "stopped before the episode's end; {} is finished and holds what arrived",
            bag.display()
        ));
        return Ok(Outcome {
            bag,
            messages,
            counters,
            complete: false,
        });
    }
    result.with_context(|| {
        format!(
            "recording stopped early; {} holds what arrived",
            bag.display()
        )
    })?;
    let last = confirmed.expect("complete");
    pub_progress
        .publish(rm::Progress {
            stamp: stamp(last),
            node: me,
            tick: last,
        })
        .map_err(|e| anyhow::anyhow!("publish progress: {e:?}"))?;
    std::thread::sleep(Duration::from_millis(300));
    Ok(Outcome {
        bag,
        messages,
        counters,
        complete,
    })
}

/// (channel, the message's simulated time if it carries one, CDR bytes) of a received sample.
type Received = (usize, Option<u64>, Vec<u8>);

fn encode<T: crate::msgs::RosMessage>(
    channel: usize,
    m: Option<Result<T, crate::wire::Reject>>,
    counters: &mut Counters,
    log: &super::NodeLog,
) -> Result<Option<Received>> {
    match m {
        Some(Ok(msg)) => Ok(Some((
            channel,
            msg.sim_stamp().map(stamp_ns),
            cdr_encode(&msg)?,
        ))),
        Some(Err(r)) => {
            reject(counters, log, "sample", r);
            Ok(None)
        }
        None => bail!("a subscription stream closed"),
    }
}
