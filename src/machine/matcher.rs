//! The matcher's work without DDS: one `MatchBatch` pool solved exactly
//! ([`crate::matching::solve_batch`]) on the road network's shortest distances, or refused with
//! the reason. The `matcher` node serves it; the in-memory tests call it directly.

use crate::matching::{solve_batch, MatchParams, Mode, PickupCost};
use crate::protocol::msgs::ridematch_msgs as rm;
use crate::protocol::wire::{self, Reject};
use crate::sim::city::RoadNetwork;
use std::collections::HashSet;
use std::time::Instant;

/// Largest pool side served: bounds the memory one request can make the matcher use (an
/// assignment of n × m costs n·m·8 bytes; a pooling batch checks n² pairs).
pub const MAX_POOL: usize = crate::sim::batch::MAX_BATCH_SIDE;

/// Solves one service request; a malformed pool is refused with the reason (never a panic).
pub fn solve(
    net: &RoadNetwork,
    req: &rm::MatchBatchRequest,
) -> Result<rm::MatchBatchResponse, Reject> {
    use crate::protocol::msgs::RosMessage;
    req.check_bounds().map_err(Reject::OverBound)?;
    let started = Instant::now();
    let mode = match req.mode.as_str() {
        "hailing" => Mode::Hailing,
        "pooling" => Mode::Pooling,
        m => {
            return Err(Reject::BadField(format!(
                "mode `{m}` is neither hailing nor pooling"
            )))
        }
    };
    if !(req.speed_mps.is_finite() && req.speed_mps > 0.0) {
        return Err(Reject::BadField(format!(
            "speed_mps {} must be finite and positive",
            req.speed_mps
        )));
    }
    if !(0.0..=1.0).contains(&req.min_ddr) {
        return Err(Reject::BadField(format!(
            "min_ddr {} must be within [0, 1]",
            req.min_ddr
        )));
    }
    if req.requests.len() > MAX_POOL || req.drivers.len() > MAX_POOL {
        return Err(Reject::BadField(format!(
            "pool of {} requests × {} drivers exceeds the matcher's limit of {MAX_POOL} per side",
            req.requests.len(),
            req.drivers.len()
        )));
    }
    if mode == Mode::Pooling && req.requests.len() > crate::sim::batch::MAX_POOLING_REQUESTS {
        return Err(Reject::BadField(format!(
            "a pooling pool of {} requests exceeds the matcher's limit of {} (pairing checks every pair)",
            req.requests.len(),
            crate::sim::batch::MAX_POOLING_REQUESTS
        )));
    }
    let mut requests = Vec::with_capacity(req.requests.len());
    let mut ids = HashSet::new();
    for r in &req.requests {
        let spec = wire::parse_request(net, r)?;
        if !ids.insert(spec.id) {
            return Err(Reject::DuplicateId {
                what: "request",
                id: spec.id,
            });
        }
        requests.push(spec);
    }
    let mut drivers = Vec::with_capacity(req.drivers.len());
    let mut dids = HashSet::new();
    for d in &req.drivers {
        let (_, id, status, node) = wire::parse_driver(net, d)?;
        if status != rm::DriverState::IDLE {
            return Err(Reject::DriverNotIdle(id));
        }
        if !dids.insert(id) {
            return Err(Reject::DuplicateId { what: "driver", id });
        }
        drivers.push((id, node));
    }
    // The canonical batch order (the world's `pool_snapshot`): by id.
    requests.sort_by_key(|r| r.id);
    drivers.sort_by_key(|d| d.0);
    let Some(pickup_cost) = PickupCost::parse(&req.pickup_cost) else {
        return Err(Reject::BadField(format!(
            "pickup_cost `{}` is neither per-rider nor per-vehicle",
            req.pickup_cost
        )));
    };
    let params = MatchParams {
        mode,
        speed_mps: req.speed_mps,
        min_ddr: req.min_ddr,
        pickup_cost,
    };
    let trips: Vec<_> = requests.iter().map(|r| (r.origin, r.destination)).collect();
    let positions: Vec<_> = drivers.iter().map(|d| d.1).collect();
    let out = solve_batch(&params, &trips, &positions, |&a, &b| net.distance_m(a, b))
        .map_err(|e| Reject::BadField(e.to_string()))?;
    let assignments = out
        .dispatches
        .iter()
        .map(|d| rm::Assignment {
            driver: drivers[d.driver].0,
            requests: d.riders.iter().map(|r| requests[r.request].id).collect(),
            sequence: wire::sequence_code(d.sequence),
            pickup_s: d
                .riders
                .first()
                .map_or(0.0, |r| r.to_pickup_m / params.speed_mps),
            detour_s: d.riders.iter().map(|r| r.detour_m / params.speed_mps).sum(),
        })
        .collect();
    Ok(rm::MatchBatchResponse {
        ok: true,
        error: String::new(),
        assignments,
        f_pick_s: out.f_pick_s,
        f_detour_s: out.f_detour_s,
        solve_time_s: started.elapsed().as_secs_f64(),
        ..Default::default()
    })
}

/// Longest `MatchBatch` error text (`string<=1024 error` in MatchBatch.srv).
pub const MAX_ERROR_LEN: usize = 1024;

/// An error text cut to [`MAX_ERROR_LEN`] bytes at a character boundary.
pub fn bounded_error(mut e: String) -> String {
    if e.len() > MAX_ERROR_LEN {
        let mut end = MAX_ERROR_LEN - 3;
        while !e.is_char_boundary(end) {
            end -= 1;
        }
        e.truncate(end);
        e.push_str("...");
    }
    e
}
