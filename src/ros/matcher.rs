//! `matcher`: the `MatchBatch` service — one exact batched matching ([`crate::matching::solve_batch`])
//! over the pool it is given, on the road network's shortest distances.

use super::driver::{drive, input, inputs, Ended, Flow};
use super::{samples, spin, subscription, RosOptions};

use crate::machine::matcher::{Input, Matcher, Output};
use crate::machine::Machine;
use crate::matching::Mode;
use crate::protocol::msgs::ridematch_msgs as rm;
use crate::protocol::topics;
use crate::protocol::wire::{self, Counters, Reject};
use crate::sim::city::RoadNetwork;
use anyhow::Result;
use futures::StreamExt;
use ros2_client::ParameterValue;
use std::time::Instant;

pub const NODE: &str = "matcher";

pub use crate::machine::matcher::{solve, Once, MAX_CANDIDATE_EPISODES, MAX_ERROR_LEN, MAX_POOL};

/// Serves `MatchBatch` forever, or with `once` until the final tick of the episode that a
/// match_maker joined first (an error when none is joined within `once.startup`, or when that
/// episode's world then sends nothing for `once.idle`). Ticks count only from the participant
/// that published that episode: a stray `done` or a second world on the domain ends nothing.
/// A matcher whose participant died serves on with a new one ([`super::healing`]); a client's
/// call in flight is sent again by the client.
pub fn run(ros: &RosOptions, net: &RoadNetwork, once: Option<Once>) -> Result<Counters> {
    let mut counters = Counters::default();
    let mut lifecycle = None;
    let started = Instant::now();
    super::healing(NODE, |restarts| {
        if restarts > 0 {
            counters.handled("participant_restarts");
        }
        serve(ros, net, once, started, &mut counters, &mut lifecycle)
    })?;
    Ok(counters)
}

fn serve(
    ros: &RosOptions,
    net: &RoadNetwork,
    once: Option<Once>,
    started: Instant,
    counters: &mut Counters,
    keep: &mut Option<super::lifecycle::LifecycleHandle>,
) -> Result<()> {
    let (ctx, watch) = ros.context(NODE)?;
    let exit_after_episode = ParameterValue::Boolean(once.is_some());
    let mut node = ros.node(&ctx, NODE, &[("exit_after_episode", exit_after_episode)])?;
    let server = super::match_batch_server(&mut node, ros)?;
    let sub_episode = subscription::<rm::Episode>(&mut node, &topics::EPISODE)?;
    let sub_tick = subscription::<rm::WorldTick>(&mut node, &topics::TICK)?;
    let sub_progress = subscription::<rm::Progress>(&mut node, &topics::PROGRESS)?;
    let roles = (
        rm::Progress::ROLE_MATCHER,
        &[rm::Progress::ROLE_WORLD, rm::Progress::ROLE_MATCH_MAKER][..],
    );
    let on_shutdown = super::lifecycle::OnShutdown::Terminate;
    let up = super::start_node(&mut node, ros, NODE, roles, on_shutdown, (watch, keep))?;
    let (lifecycle, log) = (&up.lifecycle, &up.log);
    if !lifecycle.wait_until_active(log) {
        log.info("shut down (lifecycle) before serving");
        return Ok(());
    }
    let mut matcher = Matcher::new(net, once, started, ros.sample_budget());
    matcher.journal().counters = std::mem::take(counters);
    let calls = server
        .receive_request_stream()
        .map(|r| r.map_err(|e| Reject::Undecodable(e.to_string())));
    let mut inputs = inputs(vec![
        input(calls, Input::Call),
        input(samples(&sub_episode), |m| Input::Episode(Box::new(m))),
        input(samples(&sub_progress), Input::Progress),
        input(samples(&sub_tick), Input::Tick),
    ]);
    let mut stops = up.stops().fuse();
    let served = smol::block_on(drive(
        &mut matcher,
        &mut inputs,
        &mut stops,
        &|l| log.lines(l),
        async |m: &mut Matcher<'_, _>, o| {
            match o {
                Output::Reply(id, resp) => {
                    if let Err(e) = server.async_send_response(id, resp).await {
                        m.journal().warn(format!("cannot send a response: {e:?}"));
                    }
                }
                Output::EpisodeEnded { tick } => {
                    super::return_free_memory();
                    log.info(&format!(
                        "the episode ended at tick {tick}; serving on (RSS {:.0} MB, heap {:.1} MB)",
                        super::rss_mb().unwrap_or(f64::NAN),
                        super::heap_in_use_mb().unwrap_or(f64::NAN)
                    ));
                    if !lifecycle.wait_until_active(log) {
                        log.info("shut down (lifecycle)");
                        return Ok(Flow::Done);
                    }
                }
            }
            Ok(Flow::Go)
        },
    ));
    *counters = std::mem::take(&mut matcher.journal().counters);
    if let Ended::Stopped(sig) = served? {
        log.info(&format!("stopping on {sig}"));
    }
    Ok(())
}

/// Round-trip latency of `MatchBatch` against a running matcher, for the pools a policy really
/// builds: snapshots of the default hailing/pooling episode's pool at every decision of
/// `first-dispatch`, `fixed:30` and `fixed:60` (small, typical and large pools).
pub fn bench_latency(
    ros: &RosOptions,
    setup_hailing: &crate::sim::scenario::Setup,
    setup_pooling: &crate::sim::scenario::Setup,
    calls: usize,
) -> Result<()> {
    use crate::policy::{Baseline, TimingPolicy};
    let (ctx, _) = ros.context("matcher_bench")?;
    let mut node = ros.node(&ctx, "matcher_bench", &[])?;
    let client = super::match_batch_client(&mut node, ros)?;
    spin(&mut node)?;
    super::wait_for_matcher(&client, &node, std::time::Duration::from_secs(30))?;
    std::thread::sleep(std::time::Duration::from_millis(300));
    println!(
        "{:<8} {:<15} {:>9} {:>9} {:>12} {:>12} {:>12} {:>14}",
        "mode",
        "pools of",
        "requests",
        "drivers",
        "rtt p50 ms",
        "rtt p99 ms",
        "solve p50 ms",
        "overhead p50 ms"
    );
    for (setup, mode) in [
        (setup_hailing, Mode::Hailing),
        (setup_pooling, Mode::Pooling),
    ] {
        let policies: Vec<Box<dyn TimingPolicy>> = vec![
            Box::new(Baseline::FirstDispatch),
            Box::new(Baseline::Fixed(30)),
            Box::new(Baseline::Fixed(60)),
        ];
        for mut p in policies {
            let name = p.name();
            let seed = crate::sim::scenario::episode_seed(
                crate::sim::scenario::SeedPurpose::Evaluation,
                1,
                0,
            );
            let mut world = setup.world(setup.scenario(seed));
            let mut pools = Vec::new();
            while !world.is_done() {
                let obs = world.begin_tick();
                let m = p.decide(&obs);
                if m {
                    let (reqs, drvs) = world.pool_snapshot();
                    if !reqs.is_empty() && !drvs.is_empty() {
                        pools.push(rm::MatchBatchRequest {
                            mode: mode.as_str().into(),
                            speed_mps: setup.world.params.speed_mps,
                            min_ddr: setup.world.params.min_ddr,
                            pickup_cost: setup.world.params.pickup_cost.as_str().into(),
                            requests: reqs
                                .iter()
                                .map(|r| wire::request_msg(&setup.net, r))
                                .collect(),
                            drivers: drvs
                                .iter()
                                .map(|&(id, n)| {
                                    wire::driver_msg(
                                        &setup.net,
                                        world.tick(),
                                        id,
                                        rm::DriverState::IDLE,
                                        n,
                                    )
                                })
                                .collect(),
                            ..Default::default()
                        });
                    }
                }
                world.act(m)?;
                world.end_tick();
            }
            if pools.is_empty() {
                continue;
            }
            let mut rtt = Vec::new();
            let mut solve = Vec::new();
            for i in 0..calls {
                let req = pools[i % pools.len()].clone();
                let t0 = Instant::now();
                let resp = smol::block_on(client.async_call_service(req))
                    .map_err(|e| anyhow::anyhow!("call failed: {e:?}"))?;
                rtt.push(t0.elapsed().as_secs_f64() * 1e3);
                anyhow::ensure!(resp.ok, "matcher refused a benchmark pool: {}", resp.error);
                solve.push(resp.solve_time_s * 1e3);
            }
            let q = |v: &mut Vec<f64>, p: f64| {
                v.sort_by(f64::total_cmp);
                v[((v.len() - 1) as f64 * p).round() as usize]
            };
            let nr =
                pools.iter().map(|p| p.requests.len()).sum::<usize>() as f64 / pools.len() as f64;
            let nd =
                pools.iter().map(|p| p.drivers.len()).sum::<usize>() as f64 / pools.len() as f64;
            let (r50, r99, s50) = (q(&mut rtt, 0.5), q(&mut rtt, 0.99), q(&mut solve, 0.5));
            // Overhead: what DDS, CDR and validation add to the matcher's own solve time.
            println!(
                "{:<8} {:<15} {:>9.1} {:>9.1} {:>12.3} {:>12.3} {:>12.3} {:>14.3}",
                mode.as_str(),
                name,
                nr,
                nd,
                r50,
                r99,
                s50,
                r50 - s50
            );
        }
    }
    Ok(())
}
