//! Passenger–driver assignment: a rectangular linear sum assignment, solved exactly.
//!
//! `lsap` is a port of SciPy's `linear_sum_assignment` (shortest augmenting paths, Crouse 2016):
//! it assigns every row of the smaller side, i.e. the maximum number of pairs, at minimum total cost.

use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum AssignmentError {
    #[error("cost matrix has {len} entries, expected {rows} × {cols}")]
    Shape { rows: usize, cols: usize, len: usize },
    #[error("cost[{row}][{col}] = {value} is not a finite number")]
    NotFinite { row: usize, col: usize, value: f64 },
    #[error("assignment solver failed: {0}")]
    Solver(String),
}

/// Minimum-cost assignment of `min(rows, cols)` pairs. `cost` is row-major `rows × cols`.
/// Returns `(row, col)` pairs sorted by row.
pub fn min_cost_assignment(rows: usize, cols: usize, cost: &[f64]) -> Result<Vec<(usize, usize)>, AssignmentError> {
    if cost.len() != rows * cols {
        return Err(AssignmentError::Shape { rows, cols, len: cost.len() });
    }
    if let Some(i) = cost.iter().position(|c| !c.is_finite()) {
        return Err(AssignmentError::NotFinite { row: i / cols, col: i % cols, value: cost[i] });
    }
    if rows == 0 || cols == 0 {
        return Ok(Vec::new());
    }
    let cost_vec = cost.to_vec();
    let (r, c) = lsap::solve(rows, cols, &cost_vec, false).map_err(|e| AssignmentError::Solver(format!("{e:?}")))?;
    let mut pairs: Vec<(usize, usize)> = r.into_iter().zip(c).collect();
    pairs.sort_unstable();
    Ok(pairs)
}
