//! A map-ready view of each tick: where idle drivers wait, where busy vehicles last stopped, where
//! unmatched passengers wait, and the tick's matches as lines, as GeoJSON (Foxglove's Map panel
//! shows `foxglove_msgs/msg/GeoJSON`; any GeoJSON tool reads the text).
//!
//! [`MapView`] is fed the world's messages (requests, driver states, ride events) in any order
//! across topics and renders tick `t` once everything stamped up to `t` has been fed: within a
//! tick it applies requests, then driver states, then events, the order the world produces them.
//! The recorder feeds it live and writes `/ride/map` into the bag, and beside it `/ride/stats`
//! ([`Snapshot::stats`]: the same tick in numbers, with the passengers' [`Tally`]); `ridematch map`
//! feeds it a recording after the fact.

use crate::protocol::msgs::{ridematch_msgs as rm, tick_of};
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashMap};

/// Layers of the map, in drawing order: name, colour, marker radius (px).
pub const LAYERS: [(&str, &str, u32); 4] = [
    ("en route to a pickup", "#1f77b4", 2),
    ("on a trip", "#9467bd", 2),
    ("idle driver", "#2ca02c", 3),
    ("waiting passenger", "#d62728", 3),
];
/// Colour of the lines from a matched driver to its passenger's origin.
pub const MATCH_COLOUR: &str = "#ff7f0e";

/// One input of a tick.
#[derive(Debug, Clone)]
enum Input {
    Request(rm::RideRequest),
    Driver(rm::DriverState),
    Event(rm::RideEvent),
}

impl Input {
    /// Requests, then driver states, then events within one tick.
    fn rank(&self) -> u8 {
        match self {
            Input::Request(_) => 0,
            Input::Driver(_) => 1,
            Input::Event(_) => 2,
        }
    }
}

/// A WGS84 point, (lon, lat).
pub type LonLat = (f64, f64);

/// What the map shows at one tick.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Snapshot {
    pub tick: u32,
    /// Points per layer of [`LAYERS`].
    pub layers: [Vec<LonLat>; 4],
    /// (driver, passenger origin) of the tick's matches.
    pub matches: Vec<(LonLat, LonLat)>,
    /// Passengers' counts since the episode's start.
    pub tally: Tally,
}

/// What happened to passengers since the episode's start (the numbers of `/ride/stats`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Tally {
    pub requests: u64,
    pub matched: u64,
    pub served: u64,
    pub cancelled: u64,
    /// Summed wait from request to pickup of the served whose request was seen, seconds, and how
    /// many they are (a recorder that joined late saw not every request).
    pub wait_sum_s: f64,
    pub waits: u64,
}

/// The state the map is drawn from, advanced tick by tick.
#[derive(Debug, Default)]
pub struct MapView {
    pending: BTreeMap<u32, Vec<Input>>,
    /// Unmatched passengers: id → origin (lon, lat).
    waiting: BTreeMap<u64, (f64, f64)>,
    /// Every driver seen and not gone offline: id → (status, lon, lat).
    drivers: BTreeMap<u64, (u8, f64, f64)>,
    origins: HashMap<u64, (f64, f64)>,
    /// Requests not picked up or cancelled yet: id → when made (s).
    made_at: HashMap<u64, f64>,
    tally: Tally,
    next_tick: u32,
}

impl MapView {
    pub fn new() -> Self {
        Self::default()
    }

    /// Inputs stamped before the last rendered tick are applied at the next one (never lost).
    fn push(&mut self, stamp: &crate::protocol::msgs::builtin_interfaces::Time, input: Input) {
        let t = tick_of(stamp).unwrap_or(0).max(self.next_tick);
        self.pending.entry(t).or_default().push(input);
    }

    pub fn request(&mut self, r: &rm::RideRequest) {
        self.push(&r.stamp, Input::Request(r.clone()));
    }

    pub fn driver(&mut self, d: &rm::DriverState) {
        self.push(&d.stamp, Input::Driver(d.clone()));
    }

    pub fn event(&mut self, e: &rm::RideEvent) {
        self.push(&e.stamp, Input::Event(e.clone()));
    }

    /// The first tick not rendered yet.
    pub fn next_tick(&self) -> u32 {
        self.next_tick
    }

    /// Applies everything stamped up to `tick` and returns the map of `tick` (ticks already
    /// rendered are not rendered again: `None`).
    pub fn render(&mut self, tick: u32) -> Option<Snapshot> {
        if tick < self.next_tick {
            return None;
        }
        let mut matches = Vec::new();
        let due: Vec<u32> = self.pending.range(..=tick).map(|(&t, _)| t).collect();
        for t in due {
            let mut inputs = self.pending.remove(&t).unwrap_or_default();
            inputs.sort_by_key(Input::rank); // stable: arrival order within a topic is kept
            for input in inputs {
                self.apply(input, (t == tick).then_some(&mut matches));
            }
        }
        self.next_tick = tick + 1;
        let mut layers: [Vec<LonLat>; 4] = Default::default();
        for &(status, lon, lat) in self.drivers.values() {
            let layer = match status {
                rm::DriverState::EN_ROUTE => 0,
                rm::DriverState::ON_TRIP => 1,
                rm::DriverState::IDLE => 2,
                _ => continue,
            };
            layers[layer].push((lon, lat));
        }
        layers[3].extend(self.waiting.values().copied());
        Some(Snapshot {
            tick,
            layers,
            matches,
            tally: self.tally,
        })
    }

    fn apply(&mut self, input: Input, matches: Option<&mut Vec<(LonLat, LonLat)>>) {
        match input {
            Input::Request(r) => {
                self.tally.requests += 1;
                self.made_at.insert(r.id, seconds(&r.stamp));
                let at = (r.origin_lon, r.origin_lat);
                if at.0.is_finite() && at.1.is_finite() {
                    self.origins.insert(r.id, at);
                    self.waiting.insert(r.id, at);
                }
            }
            // A driver that went offline is not drawn; it is forgotten, so a day of drivers
            // coming and going does not pile up (rendering walks every driver held).
            Input::Driver(d) if d.status == rm::DriverState::OFFLINE => {
                self.drivers.remove(&d.id);
            }
            Input::Driver(d) => {
                if d.lon.is_finite() && d.lat.is_finite() {
                    self.drivers.insert(d.id, (d.status, d.lon, d.lat));
                }
            }
            Input::Event(e) => {
                self.count(&e);
                if matches!(e.kind, rm::RideEvent::MATCHED | rm::RideEvent::CANCELLED) {
                    self.waiting.remove(&e.request);
                }
                if e.kind == rm::RideEvent::MATCHED {
                    // The driver's position is still where it was matched (the last stop reached).
                    if let (Some(m), Some(&(_, lon, lat)), Some(&origin)) = (
                        matches,
                        self.drivers.get(&e.driver),
                        self.origins.get(&e.request),
                    ) {
                        m.push(((lon, lat), origin));
                    }
                }
                if matches!(
                    e.kind,
                    rm::RideEvent::DROPPED_OFF | rm::RideEvent::CANCELLED
                ) {
                    self.origins.remove(&e.request);
                }
            }
        }
    }
}

impl MapView {
    /// Counts a passenger's event in the tally.
    fn count(&mut self, e: &rm::RideEvent) {
        let t = &mut self.tally;
        match e.kind {
            rm::RideEvent::MATCHED => t.matched += 1,
            rm::RideEvent::PICKED_UP => {
                t.served += 1;
                if let Some(made) = self.made_at.remove(&e.request) {
                    t.wait_sum_s += (seconds(&e.stamp) - made).max(0.0);
                    t.waits += 1;
                }
            }
            rm::RideEvent::CANCELLED => {
                t.cancelled += 1;
                self.made_at.remove(&e.request);
            }
            _ => {}
        }
    }
}

/// A stamp in seconds.
fn seconds(t: &crate::protocol::msgs::builtin_interfaces::Time) -> f64 {
    t.sec as f64 + t.nanosec as f64 * 1e-9
}

/// Rounds to 1e-5 degrees (≈ 1 m): GeoJSON stays small and the map loses nothing visible.
fn round(v: f64) -> f64 {
    (v * 1e5).round() / 1e5
}

impl Snapshot {
    /// The snapshot in numbers, as `/ride/stats` carries them.
    pub fn stats(&self) -> rm::RideStats {
        let t = &self.tally;
        rm::RideStats {
            stamp: crate::protocol::msgs::stamp(self.tick),
            tick: self.tick,
            waiting_riders: self.layers[3].len() as u32,
            idle_drivers: self.layers[2].len() as u32,
            en_route_drivers: self.layers[0].len() as u32,
            on_trip_drivers: self.layers[1].len() as u32,
            requests: t.requests,
            matched: t.matched,
            served: t.served,
            cancelled: t.cancelled,
            mean_wait_s: if t.waits > 0 {
                t.wait_sum_s / t.waits as f64
            } else {
                0.0
            },
        }
    }

    /// The snapshot as a GeoJSON FeatureCollection: one MultiPoint per layer and one
    /// MultiLineString of matches, each with a `name` and a Leaflet `style` (what Foxglove's Map
    /// panel reads from feature properties).
    pub fn geojson(&self) -> String {
        let mut features: Vec<Value> = Vec::new();
        for ((name, colour, radius), points) in LAYERS.iter().zip(&self.layers) {
            let coords: Vec<[f64; 2]> = points.iter().map(|&(x, y)| [round(x), round(y)]).collect();
            features.push(json!({
                "type": "Feature",
                "properties": {
                    "name": format!("{name} ({})", points.len()),
                    "style": {"color": colour, "fillColor": colour, "radius": radius, "weight": 1, "opacity": 0.9, "fillOpacity": 0.8},
                },
                "geometry": {"type": "MultiPoint", "coordinates": coords},
            }));
        }
        let lines: Vec<[[f64; 2]; 2]> = self
            .matches
            .iter()
            .map(|&((a, b), (c, d))| [[round(a), round(b)], [round(c), round(d)]])
            .collect();
        features.push(json!({
            "type": "Feature",
            "properties": {
                "name": format!("matched at t = {} s ({})", self.tick, self.matches.len()),
                "style": {"color": MATCH_COLOUR, "weight": 2, "opacity": 0.9},
            },
            "geometry": {"type": "MultiLineString", "coordinates": lines},
        }));
        json!({"type": "FeatureCollection", "features": features}).to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn driver(t: u32, id: u64, status: u8) -> rm::DriverState {
        rm::DriverState {
            stamp: crate::protocol::msgs::stamp(t),
            id,
            status,
            lon: -73.98,
            lat: 40.75,
            ..Default::default()
        }
    }

    #[test]
    fn a_driver_that_goes_offline_is_no_longer_drawn_or_held() {
        let mut view = MapView::new();
        view.driver(&driver(0, 1, rm::DriverState::IDLE));
        view.driver(&driver(0, 2, rm::DriverState::IDLE));
        assert_eq!(view.render(0).unwrap().layers[2].len(), 2);
        view.driver(&driver(1, 1, rm::DriverState::OFFLINE));
        assert_eq!(view.render(1).unwrap().layers[2].len(), 1);
        assert_eq!(view.drivers.len(), 1, "drivers that left must not pile up");
        // Back again: drawn again.
        view.driver(&driver(2, 1, rm::DriverState::IDLE));
        assert_eq!(view.render(2).unwrap().layers[2].len(), 2);
    }

    fn event(t: u32, kind: u8, request: u64) -> rm::RideEvent {
        rm::RideEvent {
            stamp: crate::protocol::msgs::stamp(t),
            kind,
            request,
            driver: 1,
            ..Default::default()
        }
    }

    #[test]
    fn the_stats_count_passengers_and_their_wait_to_pickup() {
        let mut view = MapView::new();
        for id in [1, 2] {
            view.request(&rm::RideRequest {
                stamp: crate::protocol::msgs::stamp(0),
                id,
                origin_lon: -73.98,
                origin_lat: 40.75,
                ..Default::default()
            });
        }
        view.driver(&driver(0, 1, rm::DriverState::IDLE));
        let s = view.render(0).unwrap().stats();
        assert_eq!((s.requests, s.waiting_riders, s.idle_drivers), (2, 2, 1));
        assert_eq!(s.mean_wait_s, 0.0, "nobody served yet");
        view.event(&event(2, rm::RideEvent::MATCHED, 1));
        view.driver(&driver(2, 1, rm::DriverState::EN_ROUTE));
        view.event(&event(5, rm::RideEvent::PICKED_UP, 1));
        view.event(&event(7, rm::RideEvent::CANCELLED, 2));
        let s = view.render(7).unwrap().stats();
        assert_eq!(s.tick, 7);
        assert_eq!((s.matched, s.served, s.cancelled), (1, 1, 1));
        assert_eq!((s.waiting_riders, s.en_route_drivers), (0, 1));
        assert_eq!(s.mean_wait_s, 5.0);
    }
}
