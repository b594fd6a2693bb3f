//! The JSON batch format of `ridematch match`: solve one batch outside any simulation.
//!
//! Input (unknown fields are rejected; `distance`, `speed_kmh`, `min_ddr`, `pickup_cost` are optional):
//! ```json
//! {"mode": "pooling", "distance": "road", "speed_kmh": 40, "min_ddr": 0.5,
//!  "requests": [{"id": 1, "origin": {"lon": -73.99, "lat": 40.75}, "destination": {"lon": -73.98, "lat": 40.76}}],
//!  "drivers":  [{"id": 7, "position": {"lon": -73.99, "lat": 40.74}}]}
//! ```
//! `road` snaps every point to its nearest road node and uses shortest road distances;
//! `haversine` uses great-circle distances (Earth radius 6,371,008.8 m).

use crate::data::finite_lon_lat;
use crate::matching::{
    solve_batch, MatchParams, Mode, PickupCost, Sequence, DEFAULT_MIN_DDR, DEFAULT_SPEED_KMH,
};
use crate::sim::city::{haversine_m, NodeId, RoadNetwork};
use anyhow::{bail, ensure, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashSet;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LonLat {
    pub lon: f64,
    pub lat: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum DistanceKind {
    #[default]
    Road,
    Haversine,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchRequest {
    pub id: u64,
    pub origin: LonLat,
    pub destination: LonLat,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchDriver {
    pub id: u64,
    pub position: LonLat,
}

fn default_speed() -> f64 {
    DEFAULT_SPEED_KMH
}
fn default_min_ddr() -> f64 {
    DEFAULT_MIN_DDR
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchInput {
    pub mode: Mode,
    #[serde(default)]
    pub distance: DistanceKind,
    #[serde(default = "default_speed")]
    pub speed_kmh: f64,
    #[serde(default = "default_min_ddr")]
    pub min_ddr: f64,
    /// Pooling: `per-rider` (the paper's f_pick, default) or `per-vehicle`.
    #[serde(default)]
    pub pickup_cost: PickupCost,
    pub requests: Vec<BatchRequest>,
    pub drivers: Vec<BatchDriver>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BatchAssignment {
    pub driver: u64,
    /// Request ids in pickup order.
    pub requests: Vec<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sequence: Option<Sequence>,
    /// Per request (same order): drive from the driver's position to its pickup, seconds.
    pub pickup_s: Vec<f64>,
    /// Per request: detour delay, seconds.
    pub detour_s: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BatchOutput {
    pub f_pick_s: f64,
    pub f_detour_s: f64,
    pub total_ddr: f64,
    /// Pairs chosen by the pooling step, as request ids (first picked up first).
    pub pairs: Vec<[u64; 2]>,
    pub assignments: Vec<BatchAssignment>,
    pub unassigned_requests: Vec<u64>,
    pub unassigned_drivers: Vec<u64>,
}

/// Largest pool per side a batch may have (the matcher node's limit too, and the `.msg` bound):
/// the assignment holds rows × columns costs (10,000 × 10,000: 0.8 GB) and is cubic at worst
/// (`ridematch match`, random points, on 2 cores: 5,000 × 5,000 in 8.3 s, 10,000 × 10,000 in 34 s and 0.9 GB).
pub const MAX_BATCH_SIDE: usize = 10_000;
/// Largest pooling pool, in requests: pairing checks every pair of requests (measured on 2 cores:
/// 2,000 requests × 100 drivers in 64 s), so a pooling batch is bounded far below a hailing one
/// (1,000 requests × 100 drivers: 6.5 s).
pub const MAX_POOLING_REQUESTS: usize = 1_000;
/// Speeds a batch may assume, km/h: anything else is a unit mistake, not a vehicle.
pub const SPEED_RANGE_KMH: std::ops::RangeInclusive<f64> = 1.0..=200.0;
/// How far a point may lie from the nearest road node for `road` distances, metres: farther is
/// outside the city, not a rounding of it.
pub const MAX_SNAP_M: f64 = 1_000.0;

/// Metres per degree of latitude (and of longitude at the equator) on the sphere of
/// [`haversine_m`].
const M_PER_DEGREE: f64 = 6_371_008.8 * std::f64::consts::PI / 180.0;

/// The city's bounding box (its road nodes') widened by [`MAX_SNAP_M`] on every side: a batch
/// point outside it is outside the city, in every distance mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CityBounds {
    pub lon: (f64, f64),
    pub lat: (f64, f64),
}

impl CityBounds {
    /// The bounds of a road graph's nodes; `None` for a graph without nodes.
    pub fn of(graph: &impl crate::data::RoadGraph) -> Option<CityBounds> {
        let nodes = graph.nodes();
        let first = nodes.first()?;
        let (mut lon, mut lat) = ((first.lon, first.lon), (first.lat, first.lat));
        for n in nodes {
            lon = (lon.0.min(n.lon), lon.1.max(n.lon));
            lat = (lat.0.min(n.lat), lat.1.max(n.lat));
        }
        let margin_lat = MAX_SNAP_M / M_PER_DEGREE;
        // A degree of longitude shrinks with the cosine of the latitude: widen by the widest.
        let widest = lat.0.abs().max(lat.1.abs()).min(89.0).to_radians().cos();
        let margin_lon = MAX_SNAP_M / (M_PER_DEGREE * widest);
        Some(CityBounds {
            lon: (lon.0 - margin_lon, lon.1 + margin_lon),
            lat: (lat.0 - margin_lat, lat.1 + margin_lat),
        })
    }

    pub fn contains(&self, p: LonLat) -> bool {
        (self.lon.0..=self.lon.1).contains(&p.lon) && (self.lat.0..=self.lat.1).contains(&p.lat)
    }
}

impl BatchInput {
    /// Parses and validates: bad JSON, wrong types, unknown fields, NaN or out-of-range
    /// coordinates and duplicate ids are errors that say where.
    pub fn from_json(text: &str) -> Result<Self> {
        let input: BatchInput =
            serde_json::from_str(text).map_err(|e| anyhow::anyhow!("invalid batch JSON: {e}"))?;
        input.validate()?;
        Ok(input)
    }

    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.speed_kmh.is_finite() && SPEED_RANGE_KMH.contains(&self.speed_kmh),
            "speed_kmh must be within {}..={} km/h, got {}",
            SPEED_RANGE_KMH.start(),
            SPEED_RANGE_KMH.end(),
            self.speed_kmh
        );
        ensure!(
            self.requests.len() <= MAX_BATCH_SIDE && self.drivers.len() <= MAX_BATCH_SIDE,
            "a batch holds at most {MAX_BATCH_SIDE} requests and {MAX_BATCH_SIDE} drivers, got {} and {}",
            self.requests.len(),
            self.drivers.len()
        );
        ensure!(
            self.mode != Mode::Pooling || self.requests.len() <= MAX_POOLING_REQUESTS,
            "a pooling batch holds at most {MAX_POOLING_REQUESTS} requests (pairing checks every pair), got {}",
            self.requests.len()
        );
        ensure!(
            (0.0..=1.0).contains(&self.min_ddr),
            "min_ddr must be within [0, 1]"
        );
        let mut ids = HashSet::new();
        for r in &self.requests {
            ensure!(ids.insert(r.id), "duplicate request id {}", r.id);
            for (what, p) in [("origin", r.origin), ("destination", r.destination)] {
                ensure!(
                    finite_lon_lat(p.lon, p.lat),
                    "request {}: {what} has invalid coordinates ({}, {})",
                    r.id,
                    p.lon,
                    p.lat
                );
            }
        }
        let mut ids = HashSet::new();
        for d in &self.drivers {
            ensure!(ids.insert(d.id), "duplicate driver id {}", d.id);
            ensure!(
                finite_lon_lat(d.position.lon, d.position.lat),
                "driver {}: invalid coordinates ({}, {})",
                d.id,
                d.position.lon,
                d.position.lat
            );
        }
        Ok(())
    }

    /// Refuses every point outside the city's `bounds`, naming the first one.
    pub fn check_within(&self, bounds: &CityBounds) -> Result<()> {
        let points = self
            .requests
            .iter()
            .flat_map(|r| {
                [
                    (format!("request {} origin", r.id), r.origin),
                    (format!("request {} destination", r.id), r.destination),
                ]
            })
            .chain(
                self.drivers
                    .iter()
                    .map(|d| (format!("driver {}", d.id), d.position)),
            );
        for (what, p) in points {
            ensure!(
                bounds.contains(p),
                "{what}: ({}, {}) lies outside the city (longitude {:.4}..{:.4}, latitude {:.4}..{:.4}: its road network and {MAX_SNAP_M} m around it)",
                p.lon,
                p.lat,
                bounds.lon.0,
                bounds.lon.1,
                bounds.lat.0,
                bounds.lat.1
            );
        }
        Ok(())
    }

    fn params(&self) -> MatchParams {
        MatchParams {
            mode: self.mode,
            speed_mps: self.speed_kmh / 3.6,
            min_ddr: self.min_ddr,
            pickup_cost: self.pickup_cost,
        }
    }

    /// Solves the batch; `road` needs the network.
    pub fn solve(&self, net: Option<&RoadNetwork>) -> Result<BatchOutput> {
        let params = self.params();
        let outcome = match self.distance {
            DistanceKind::Haversine => {
                let trips: Vec<(LonLat, LonLat)> = self
                    .requests
                    .iter()
                    .map(|r| (r.origin, r.destination))
                    .collect();
                let drivers: Vec<LonLat> = self.drivers.iter().map(|d| d.position).collect();
                solve_batch(&params, &trips, &drivers, |a, b| {
                    haversine_m(a.lon, a.lat, b.lon, b.lat)
                })?
            }
            DistanceKind::Road => {
                let Some(net) = net else {
                    bail!("road distances need the road network")
                };
                // Snap to the nearest node, refusing points outside the city.
                let snap = |p: LonLat, what: &dyn Fn() -> String| -> Result<NodeId> {
                    let n = net.nearest_node(p.lon, p.lat);
                    let (lon, lat) = net.lon_lat(n);
                    let off = haversine_m(p.lon, p.lat, lon, lat);
                    ensure!(
                        off <= MAX_SNAP_M,
                        "{}: ({}, {}) is {:.0} m from the nearest road node of the city (at most {MAX_SNAP_M} m)",
                        what(),
                        p.lon,
                        p.lat,
                        off
                    );
                    Ok(n)
                };
                let trips: Vec<(NodeId, NodeId)> = self
                    .requests
                    .iter()
                    .map(|r| {
                        Ok((
                            snap(r.origin, &|| format!("request {} origin", r.id))?,
                            snap(r.destination, &|| format!("request {} destination", r.id))?,
                        ))
                    })
                    .collect::<Result<_>>()?;
                let drivers: Vec<NodeId> = self
                    .drivers
                    .iter()
                    .map(|d| snap(d.position, &|| format!("driver {}", d.id)))
                    .collect::<Result<_>>()?;
                solve_batch(&params, &trips, &drivers, |&a, &b| net.distance_m(a, b))?
            }
        };
        let speed = params.speed_mps;
        let mut driver_used = vec![false; self.drivers.len()];
        let assignments = outcome
            .dispatches
            .iter()
            .map(|d| {
                driver_used[d.driver] = true;
                BatchAssignment {
                    driver: self.drivers[d.driver].id,
                    requests: d
                        .riders
                        .iter()
                        .map(|r| self.requests[r.request].id)
                        .collect(),
                    sequence: d.sequence,
                    pickup_s: d.riders.iter().map(|r| r.to_pickup_m / speed).collect(),
                    detour_s: d.riders.iter().map(|r| r.detour_m / speed).collect(),
                }
            })
            .collect();
        Ok(BatchOutput {
            f_pick_s: outcome.f_pick_s,
            f_detour_s: outcome.f_detour_s,
            total_ddr: outcome.total_ddr,
            pairs: outcome
                .pairs
                .iter()
                .map(|p| [self.requests[p.first].id, self.requests[p.second].id])
                .collect(),
            assignments,
            unassigned_requests: outcome
                .unassigned_requests
                .iter()
                .map(|&r| self.requests[r].id)
                .collect(),
            unassigned_drivers: (0..self.drivers.len())
                .filter(|&d| !driver_used[d])
                .map(|d| self.drivers[d].id)
                .collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{RoadData, RoadNode};

    /// The bounds are the nodes' box widened by MAX_SNAP_M: 900 m beyond the farthest node is
    /// inside, 1,100 m beyond it (north, or east at this latitude) is not.
    #[test]
    fn city_bounds_widen_the_nodes_box_by_the_snap_distance() {
        let node = |lon, lat| RoadNode {
            node: 0,
            osm_id: 0,
            lon,
            lat,
            zone: 0,
        };
        let roads = RoadData {
            zones: vec![],
            nodes: vec![node(-74.0, 40.70), node(-73.95, 40.80)],
            edges: vec![],
        };
        let b = CityBounds::of(&roads).unwrap();
        let north = |m: f64| LonLat {
            lon: -73.97,
            lat: 40.80 + m / M_PER_DEGREE,
        };
        let east = |m: f64| LonLat {
            lon: -73.95 + m / (M_PER_DEGREE * 40.80f64.to_radians().cos()),
            lat: 40.75,
        };
        assert!(b.contains(north(900.0)) && !b.contains(north(1_100.0)));
        assert!(b.contains(east(900.0)) && !b.contains(east(1_100.0)));
        assert!(!b.contains(LonLat { lon: 0.0, lat: 0.0 }));
        assert_eq!(
            CityBounds::of(&RoadData {
                zones: vec![],
                nodes: vec![],
                edges: vec![]
            }),
            None
        );
    }
}
