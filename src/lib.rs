//! ridematch: learning *when* to run batched matching for ride-hailing and ride-pooling.
//!
//! The offline core (this crate without features) has no ROS or torch dependency:
//!
//! | module | concept |
//! |---|---|
//! | [`data`] | calibrated Manhattan data under `data/` and the `calibrate` command that writes it |
//! | [`city`] | road graph, all-pairs shortest distances, snapping, haversine |
//! | [`demand`] | Poisson requests and idle drivers of one episode, drawn from one seed |
//! | [`matching`] | exact passenger–driver assignment and passenger–passenger pairing |
//! | [`world`] | the 1-second time-stepped ride-hailing / ride-pooling world |
//! | [`policy`] | timing policies: first-dispatch, fixed interval, rule-based |
//! | [`metrics`] | per-passenger metrics and mean ± 95 % CI over episodes |
//! | [`experiment`] | running several policies on the same episodes; grid-search tuning |
//! | [`batch`] | the JSON batch format of `ridematch match` |
//! | [`results`] | `docs/RESULTS.md` and training plots regenerated from runs |
//! | [`rl`] | the match-timing MDP with PBRS, vectorised environments |

pub mod batch;
pub mod bench;
pub mod city;
pub mod data;
pub mod demand;
pub mod experiment;
pub mod matching;
pub mod metrics;
pub mod policy;
pub mod report;
pub mod results;
pub mod rl;
pub mod world;
