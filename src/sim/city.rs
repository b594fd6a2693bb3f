//! City and routing: the road graph, all-pairs shortest road distances, snapping, haversine.
//!
//! Distances are shortest paths by length on the directed road graph, computed with
//! `pathfinding`'s Dijkstra from every node (in parallel with rayon) into one dense table of
//! whole millimetres (`u32`): exact integer sums, totally ordered, and a lookup is one array read.
//! For the 4,197-node Manhattan graph the table holds 17.6 M entries = 70 MB; it is built at start-up
//! (≈ 1 s on 2 cores in a release build; see `ridematch bench`), or read back in tens of
//! milliseconds from the cache [`RoadNetwork::cached`] keeps under a SHA-256 of the graph.
//! Travel time = distance / speed.

use crate::data::{RoadGraph, ZoneId};
use anyhow::{ensure, Context, Result};
use rayon::prelude::*;
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// Index of a road node in [`RoadNetwork`] (row of `data/road_nodes.csv`).
pub type NodeId = u32;

/// Mean Earth radius (IUGG), metres.
pub const EARTH_RADIUS_M: f64 = 6_371_008.8;

/// Great-circle distance between two WGS84 points, metres.
pub fn haversine_m(lon1: f64, lat1: f64, lon2: f64, lat2: f64) -> f64 {
    let (p1, p2) = (lat1.to_radians(), lat2.to_radians());
    let dp = p2 - p1;
    let dl = (lon2 - lon1).to_radians();
    let a = (dp / 2.0).sin().powi(2) + p1.cos() * p2.cos() * (dl / 2.0).sin().powi(2);
    2.0 * EARTH_RADIUS_M * a.sqrt().min(1.0).asin()
}

/// The road graph with its distance table and the nodes of each zone.
pub struct RoadNetwork {
    lon_lat: Vec<(f64, f64)>,
    node_zone: Vec<ZoneId>,
    /// Row-major `n × n` shortest distances in millimetres; `u32::MAX` = unreachable.
    dist_mm: Vec<u32>,
    n: usize,
    zone_nodes: HashMap<ZoneId, Vec<NodeId>>,
}

impl RoadNetwork {
    /// Builds the graph and the all-pairs table. Fails when some node cannot reach another:
    /// every request must be servable from every driver position.
    pub fn new(data: &impl RoadGraph) -> Result<Self> {
        let table = Self::shortest_distances(data)?;
        Ok(Self::with_table(data, table))
    }

    /// As [`RoadNetwork::new`], but the distance table comes from `cache/` when a table of this
    /// very graph is there (file named by a SHA-256 of nodes and edges, size checked), and is
    /// written there after a build. A cache that cannot be read or written only costs the build.
    pub fn cached(data: &impl RoadGraph, cache: &Path) -> Result<Self> {
        let path = cache.join(format!("roads-{}.dist", &graph_digest(data)[..16]));
        let n = data.nodes().len();
        if let Some(table) = read_table(&path, n) {
            return Ok(Self::with_table(data, table));
        }
        let table = Self::shortest_distances(data)?;
        // Best effort: a read-only cache is not an error, just slower next time.
        let _ = write_table(&path, n, &table);
        Ok(Self::with_table(data, table))
    }

    /// All-pairs shortest distances, mm, row-major; fails unless strongly connected.
    fn shortest_distances(data: &impl RoadGraph) -> Result<Vec<u32>> {
        let n = data.nodes().len();
        let mut adjacency: Vec<Vec<(NodeId, u32)>> = vec![Vec::new(); n];
        for e in data.edges() {
            adjacency[e.from as usize].push((e.to, (e.length_m * 1000.0).round() as u32));
        }
        let mut dist_mm = vec![u32::MAX; n * n];
        dist_mm
            .par_chunks_mut(n)
            .enumerate()
            .for_each(|(source, row)| {
                let reached =
                    pathfinding::directed::dijkstra::dijkstra_all(&(source as NodeId), |&u| {
                        adjacency[u as usize].iter().copied()
                    });
                row[source] = 0;
                for (node, (_, cost)) in reached {
                    row[node as usize] = cost;
                }
            });
        let unreachable = dist_mm.iter().filter(|&&d| d == u32::MAX).count();
        ensure!(
            unreachable == 0,
            "road graph is not strongly connected: {unreachable} node pairs unreachable"
        );
        Ok(dist_mm)
    }

    fn with_table(data: &impl RoadGraph, dist_mm: Vec<u32>) -> Self {
        let n = data.nodes().len();
        let mut zone_nodes: HashMap<ZoneId, Vec<NodeId>> = HashMap::new();
        for node in data.nodes() {
            if node.zone != 0 {
                zone_nodes.entry(node.zone).or_default().push(node.node);
            }
        }
        let lon_lat: Vec<(f64, f64)> = data.nodes().iter().map(|nd| (nd.lon, nd.lat)).collect();
        let mut net = RoadNetwork {
            node_zone: data.nodes().iter().map(|nd| nd.zone).collect(),
            lon_lat,
            dist_mm,
            n,
            zone_nodes,
        };
        // A zone whose polygon holds no road node uses the node nearest its centroid.
        for z in data.zones() {
            if !net.zone_nodes.contains_key(&z.zone) {
                let nearest = net.nearest_node(z.centroid_lon, z.centroid_lat);
                net.zone_nodes.insert(z.zone, vec![nearest]);
            }
        }
        net
    }

    pub fn node_count(&self) -> usize {
        self.n
    }

    /// Shortest road distance from `a` to `b`, metres.
    #[inline]
    pub fn distance_m(&self, a: NodeId, b: NodeId) -> f64 {
        self.dist_mm[a as usize * self.n + b as usize] as f64 / 1000.0
    }

    pub fn lon_lat(&self, node: NodeId) -> (f64, f64) {
        self.lon_lat[node as usize]
    }

    /// Demand zone containing `node` (0: none).
    pub fn zone_of(&self, node: NodeId) -> ZoneId {
        self.node_zone[node as usize]
    }

    /// The road nodes requests and drivers of `zone` are drawn from (never empty for a known zone).
    pub fn nodes_in_zone(&self, zone: ZoneId) -> Option<&[NodeId]> {
        self.zone_nodes.get(&zone).map(Vec::as_slice)
    }

    /// Node nearest to a WGS84 point (great-circle distance; ties → lowest index).
    pub fn nearest_node(&self, lon: f64, lat: f64) -> NodeId {
        let mut best = (f64::INFINITY, 0);
        for (i, &(x, y)) in self.lon_lat.iter().enumerate() {
            let d = haversine_m(lon, lat, x, y);
            if d < best.0 {
                best = (d, i as NodeId);
            }
        }
        best.1
    }

    /// Bytes held by the distance table.
    pub fn table_bytes(&self) -> usize {
        self.dist_mm.len() * std::mem::size_of::<u32>()
    }
}

/// Header of a cached distance table: format tag, then the node count (u64 LE).
const TABLE_MAGIC: &[u8; 8] = b"RMDIST01";

/// SHA-256 (hex) of what the distance table depends on: node count and every edge.
fn graph_digest(data: &impl RoadGraph) -> String {
    let mut h = Sha256::new();
    h.update(TABLE_MAGIC);
    h.update((data.nodes().len() as u64).to_le_bytes());
    for e in data.edges() {
        h.update(e.from.to_le_bytes());
        h.update(e.to.to_le_bytes());
        h.update(e.length_m.to_le_bytes());
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// The cached table at `path` if it is complete and for `n` nodes.
fn read_table(path: &Path, n: usize) -> Option<Vec<u32>> {
    let mut file = std::fs::File::open(path).ok()?;
    let expected = (TABLE_MAGIC.len() + 8 + n * n * 4) as u64;
    if file.metadata().ok()?.len() != expected {
        return None;
    }
    let mut header = [0u8; 16];
    file.read_exact(&mut header).ok()?;
    if &header[..8] != TABLE_MAGIC || u64::from_le_bytes(header[8..].try_into().ok()?) != n as u64 {
        return None;
    }
    let mut bytes = vec![0u8; n * n * 4];
    file.read_exact(&mut bytes).ok()?;
    Some(
        bytes
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
    )
}

/// Writes the table next to `path` and renames it into place (readers never see half a file).
fn write_table(path: &Path, n: usize, table: &[u32]) -> Result<()> {
    let dir = path.parent().context("cache path has a parent")?;
    std::fs::create_dir_all(dir)?;
    let tmp: PathBuf = dir.join(format!(
        ".{}.{}",
        path.file_name().and_then(|f| f.to_str()).unwrap_or("roads"),
        std::process::id()
    ));
    let mut out = std::io::BufWriter::new(std::fs::File::create(&tmp)?);
    out.write_all(TABLE_MAGIC)?;
    out.write_all(&(n as u64).to_le_bytes())?;
    for d in table {
        out.write_all(&d.to_le_bytes())?;
    }
    out.into_inner().map_err(|e| e.into_error())?.sync_all()?;
    std::fs::rename(&tmp, path).inspect_err(|_| {
        let _ = std::fs::remove_file(&tmp);
    })?;
    Ok(())
}
