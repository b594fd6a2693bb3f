//! Shared test fixtures: a small synthetic grid city and the real calibrated city (loaded once).
#![allow(dead_code)]

use ridematch::data::{
    CityData, DemandRate, DestinationCount, RoadEdge, RoadNode, SupplyRate, Zone,
};
use ridematch::sim::city::RoadNetwork;
use std::sync::{Arc, OnceLock};

/// Spacing of the synthetic grid, degrees (≈ 111 m north–south).
pub const STEP_DEG: f64 = 0.001;

/// A `side × side` grid of two-way streets, 100 m per block; the west half is zone 1, the east
/// half zone 2. Demand and supply are `rate_per_hour` per zone in every bin, destinations uniform.
pub fn grid_city(side: u32, rate_per_hour: f64) -> CityData {
    let mut nodes = Vec::new();
    for y in 0..side {
        for x in 0..side {
            let node = y * side + x;
            let zone = if x < side / 2 { 1 } else { 2 };
            nodes.push(RoadNode {
                node,
                osm_id: node as i64 + 1000,
                lon: -74.0 + x as f64 * STEP_DEG,
                lat: 40.7 + y as f64 * STEP_DEG,
                zone,
            });
        }
    }
    let mut edges = Vec::new();
    for y in 0..side {
        for x in 0..side {
            let a = y * side + x;
            if x + 1 < side {
                edges.push(RoadEdge {
                    from: a,
                    to: a + 1,
                    length_m: 100.0,
                });
                edges.push(RoadEdge {
                    from: a + 1,
                    to: a,
                    length_m: 100.0,
                });
            }
            if y + 1 < side {
                edges.push(RoadEdge {
                    from: a,
                    to: a + side,
                    length_m: 100.0,
                });
                edges.push(RoadEdge {
                    from: a + side,
                    to: a,
                    length_m: 100.0,
                });
            }
        }
    }
    let zones = vec![
        Zone {
            zone: 1,
            name: "West".into(),
            centroid_lon: -74.0,
            centroid_lat: 40.7,
            area_km2: 1.0,
            road_nodes: 0,
        },
        Zone {
            zone: 2,
            name: "East".into(),
            centroid_lon: -73.99,
            centroid_lat: 40.7,
            area_km2: 1.0,
            road_nodes: 0,
        },
    ];
    let mut demand = Vec::new();
    let mut supply = Vec::new();
    let mut destinations = Vec::new();
    for weekday in 0..5u8 {
        for bin in 0..96u8 {
            for zone in [1u16, 2] {
                demand.push(DemandRate {
                    weekday,
                    bin,
                    zone,
                    requests_per_hour: rate_per_hour,
                });
                supply.push(SupplyRate {
                    weekday,
                    bin,
                    zone,
                    idle_drivers_per_hour: rate_per_hour,
                });
                for dest in [1u16, 2] {
                    destinations.push(DestinationCount {
                        weekday,
                        bin,
                        origin: zone,
                        dest,
                        trips_2018: 1,
                    });
                }
            }
        }
    }
    let data = CityData {
        zones,
        nodes,
        edges,
        demand,
        destinations,
        supply,
    };
    data.validate().expect("synthetic city is valid");
    data
}

/// The checkout's `data/` directory (what the tests were built with).
pub fn data_dir() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data")
}

/// The committed calibrated data and its road network, built once per test binary.
pub fn manhattan() -> &'static (CityData, Arc<RoadNetwork>) {
    static CITY: OnceLock<(CityData, Arc<RoadNetwork>)> = OnceLock::new();
    CITY.get_or_init(|| {
        let data = CityData::load(&data_dir()).expect("data/ loads");
        let net = Arc::new(
            RoadNetwork::cached(&data, &ridematch::data::cache_dir()).expect("network builds"),
        );
        (data, net)
    })
}

/// Path of the release or debug `ridematch` binary cargo built for this test run.
pub fn ridematch_bin() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_BIN_EXE_ridematch"))
}

/// Writes a hand-made extended-observation actor (one hidden layer of 2) as a checkpoint: it
/// matches roughly every 15–40 s, sooner when the previewed batch's pickup per rider is short,
/// nudged by the time of day, the recent arrivals, the idle trend and the time since the last
/// dispatch, so its decisions depend on every extended feature. Returns the `.safetensors` path.
pub fn write_extended_actor(
    dir: &std::path::Path,
    mode: ridematch::matching::Mode,
) -> std::path::PathBuf {
    use safetensors::tensor::{Dtype, TensorView};
    let n = 13;
    let mut w1 = vec![0f32; 2 * n];
    w1[1] = 4.0; // ΔT / 60 s
    w1[6] = 0.2; // time of day
    w1[7] = 0.3; // arrivals of the last minute
    w1[8] = 0.5; // idle trend
    w1[9] = 0.5; // time since the last dispatch
    w1[10] = 0.3; // share of the waiting requests the batch would dispatch
    w1[11] = -1.5; // f_pick per dispatched rider / 300 s
    w1[12] = -0.5; // f_detour per dispatched rider / 300 s
    let b1 = [-1.0f32, 0.0];
    let w2 = [0.0f32, 0.0, 4.0, 0.0];
    let b2 = [0.0f32, 0.0];
    let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let data = [
        ("actor.0.weight", vec![2, n], bytes(&w1)),
        ("actor.0.bias", vec![2], bytes(&b1)),
        ("actor.2.weight", vec![2, 2], bytes(&w2)),
        ("actor.2.bias", vec![2], bytes(&b2)),
    ];
    let views: Vec<(&str, TensorView)> = data
        .iter()
        .map(|(name, shape, b)| {
            (
                *name,
                TensorView::new(Dtype::F32, shape.clone(), b).unwrap(),
            )
        })
        .collect();
    let path = dir.join("extended-actor.safetensors");
    std::fs::write(&path, safetensors::serialize(views, None).unwrap()).unwrap();
    let meta = serde_json::json!({
        "mode": mode.as_str(),
        "scales": {"hide_time": false, "features": "extended", "duration_s": 600.0,
                   "interval_s": 60.0, "count": 160.0, "wait_s": 300.0},
        "hidden": 2, "layers": 1, "pbrs": false, "seed": 0, "episodes": 0, "global_step": 0
    });
    std::fs::write(path.with_extension("json"), meta.to_string()).unwrap();
    path
}
