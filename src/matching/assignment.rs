//! Passenger–driver assignment: a rectangular linear sum assignment, solved exactly.
//!
//! Every row of the smaller side is assigned, i.e. the maximum number of pairs, at minimum total
//! cost ([`super::lap`]). NaN and ±∞ costs are rejected up front: the solver needs a total order.

use super::lap;
use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum AssignmentError {
    #[error("cost matrix has {len} entries, expected {rows} × {cols}")]
    Shape {
        rows: usize,
        cols: usize,
        len: usize,
    },
    #[error("cost[{row}][{col}] = {value} is not a finite number")]
    NotFinite { row: usize, col: usize, value: f64 },
}

/// Minimum-cost assignment of `min(rows, cols)` pairs. `cost` is row-major `rows × cols`.
/// Returns `(row, col)` pairs sorted by row.
pub fn min_cost_assignment(
    rows: usize,
    cols: usize,
    cost: &[f64],
) -> Result<Vec<(usize, usize)>, AssignmentError> {
    if cost.len() != rows * cols {
        return Err(AssignmentError::Shape {
            rows,
            cols,
            len: cost.len(),
        });
    }
    if let Some(i) = cost.iter().position(|c| !c.is_finite()) {
        return Err(AssignmentError::NotFinite {
            row: i / cols,
            col: i % cols,
            value: cost[i],
        });
    }
    if rows == 0 || cols == 0 {
        return Ok(Vec::new());
    }
    let mut pairs: Vec<(usize, usize)> = if rows <= cols {
        lap::solve_wide(rows, cols, cost)
            .into_iter()
            .enumerate()
            .collect()
    } else {
        let mut transposed = vec![0.0; cost.len()];
        for (i, row) in cost.chunks_exact(cols).enumerate() {
            for (j, &c) in row.iter().enumerate() {
                transposed[j * rows + i] = c;
            }
        }
        lap::solve_wide(cols, rows, &transposed)
            .into_iter()
            .enumerate()
            .map(|(j, i)| (i, j))
            .collect()
    };
    pairs.sort_unstable();
    Ok(pairs)
}
