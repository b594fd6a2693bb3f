//! ridematch: learning *when* to run batched matching for ride-hailing and ride-pooling.
//!
//! The offline core (`--no-default-features`) has no ROS, torch, clap, progress-bar or plotting
//! dependency; features `cli` (the command line), `ros` (the nodes) and `rl` (the trainer) add them:
//!
//! | module | concept |
//! |---|---|
//! | [`data`] | calibrated Manhattan data under `data/` and the `calibrate` command that writes it |
//! | [`city`] | road graph, all-pairs shortest distances, snapping, haversine |
//! | [`demand`] | Poisson requests and idle drivers of one episode, drawn from one seed |
//! | [`matching`] | exact passenger–driver assignment and passenger–passenger pairing |
//! | [`world`] | the 1-second time-stepped ride-hailing / ride-pooling world |
//! | [`baseline`] | the baselines (first-dispatch, fixed interval, rule) as plain data and their decision |
//! | [`policy`] | timing policy specs and the trait: the baselines, tuned rules, learned policies |
//! | [`metrics`] | per-passenger metrics and mean ± 95 % CI over episodes |
//! | [`scenario`] | scenario files (distributions of episodes), the setup, seeds of episodes |
//! | [`experiment`] | running several policies on the same episodes; grid-search tuning |
//! | [`headroom`] | yardsticks of what timing can gain: best and hindsight fixed interval, clairvoyant lookahead |
//! | [`msgs`] | ROS 2 message types generated from the interface package `msg/` |
//! | [`parts`] | samples below one datagram: batches and assignments split and joined |
//! | [`machine`] | the nodes as plain state machines (world, match-maker), driven by the `ros` shells and by tests |
//! | [`keystore`] | DDS Security governance and per-node permissions from the topic table |
//! | [`batch`] | the JSON batch format of `ridematch match` |
//! | [`mapview`] | a map-ready view of each tick (GeoJSON for Foxglove's Map panel) |
//! | [`results`] | `docs/RESULTS.md` and training plots regenerated from runs |
//! | [`rl`] | the match-timing MDP with PBRS, vectorised environments |

//!
//! The matchers are plain generic functions over any location type and distance:
//!
//! ```
//! use ridematch::matching::{solve_batch, MatchParams, Mode};
//! // Points on a line, metres; two requests (origin, destination) and two idle drivers.
//! let requests = [(0.0, 500.0), (1000.0, 1200.0)];
//! let drivers = [900.0, 100.0];
//! let out = solve_batch(&MatchParams::new(Mode::Hailing), &requests, &drivers, |a: &f64, b: &f64| (a - b).abs()).unwrap();
//! assert_eq!(out.dispatches.len(), 2);
//! // Optimal: driver at 100 m → request at 0 m, driver at 900 m → request at 1000 m: 200 m in all.
//! assert!((out.f_pick_s - 200.0 / (40.0 / 3.6)).abs() < 1e-9);
//! ```

pub mod bag;
pub mod baseline;
pub mod batch;
#[cfg(feature = "cli")]
pub mod bench;
pub mod city;
pub mod data;
pub mod demand;
pub mod experiment;
pub mod headroom;
pub mod keystore;
pub mod machine;
pub mod mapview;
pub mod matching;
pub mod metrics;
pub mod msgs;
pub mod parts;
pub mod policy;
pub mod replay;
pub mod report;
pub mod results;
pub mod rl;
#[cfg(feature = "ros")]
pub mod ros;
pub mod scenario;
pub mod topics;
pub mod wire;
pub mod world;
