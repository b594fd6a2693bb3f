//! Evaluation: policies compared on the same episodes, yardsticks of what timing can gain, the
//! paper's tables, bags replayed into the evaluator, `docs/RESULTS.md`, and the matching benchmark.

pub mod bench;
pub mod experiment;
pub mod headroom;
pub mod replay;
pub mod report;
pub mod results;
