//! Rectangular linear sum assignment by shortest augmenting paths (Crouse 2016, the algorithm of
//! SciPy's `linear_sum_assignment`), with a row-reduction start.
//!
//! Why not a crate: `lsap` (a port of SciPy's code) and `pathfinding::kuhn_munkres` were both
//! measured slower than SciPy on the project's cost matrices (`ridematch bench`). Two changes make
//! this one faster: duals start from the row minima with every row greedily given its cheapest
//! free column (a tight, dual-feasible partial assignment, so far fewer augmentations remain), and
//! the scanned rows/columns are kept as lists, so the dual update costs what was scanned.
//!
//! Correctness: LP duality of min Σc·x s.t. each row once, each column at most once (rows ≤ cols):
//! u free, v ≤ 0, u_i + v_j ≤ c_ij. The start (u = row minima, v = 0) is feasible; every
//! augmentation keeps feasibility and tightness on assigned pairs, and only assigned columns ever
//! get v_j < 0, so the final assignment is optimal. Tests compare with brute force.

const NONE: usize = usize::MAX;

/// Solves `rows × cols` (row-major, finite costs, `rows ≤ cols`); returns the column of each row.
pub fn solve_wide(rows: usize, cols: usize, cost: &[f64]) -> Vec<usize> {
    debug_assert!(rows <= cols && cost.len() == rows * cols);
    let mut u = vec![0.0f64; rows];
    // Per column, kept together for cache locality in the scan: (shortest path cost, dual v).
    let mut col = vec![(f64::INFINITY, 0.0f64); cols];
    let mut col4row = vec![NONE; rows];
    let mut row4col = vec![NONE; cols];

    // Row reduction and greedy tight start.
    for (i, row) in cost.chunks_exact(cols).enumerate() {
        let (mut best, mut arg) = (f64::INFINITY, 0);
        for (j, &c) in row.iter().enumerate() {
            if c < best {
                best = c;
                arg = j;
            }
        }
        u[i] = best;
        if row4col[arg] == NONE {
            row4col[arg] = i;
            col4row[i] = arg;
        }
    }

    let mut path = vec![NONE; cols];
    let mut remaining: Vec<usize> = Vec::with_capacity(cols);
    let mut scanned_rows: Vec<usize> = Vec::new();
    let mut scanned_cols: Vec<usize> = Vec::new();

    for cur_row in 0..rows {
        if col4row[cur_row] != NONE {
            continue;
        }
        col.iter_mut().for_each(|c| c.0 = f64::INFINITY);
        remaining.clear();
        remaining.extend(0..cols);
        scanned_rows.clear();
        scanned_cols.clear();
        let mut min_val = 0.0;
        let mut i = cur_row;
        let sink = loop {
            scanned_rows.push(i);
            let row = &cost[i * cols..(i + 1) * cols];
            let base = min_val - u[i];
            let mut lowest = f64::INFINITY;
            let mut index = NONE;
            for (it, &j) in remaining.iter().enumerate() {
                let c = &mut col[j];
                let r = base + row[j] - c.1;
                if r < c.0 {
                    path[j] = i;
                    c.0 = r;
                }
                let s = c.0;
                if s < lowest || (s == lowest && row4col[j] == NONE) {
                    lowest = s;
                    index = it;
                }
            }
            min_val = lowest;
            // Order-preserving removal keeps the scan's memory access ascending (prefetch-friendly);
            // the memmove costs less than the scan it speeds up.
            let j = remaining.remove(index);
            scanned_cols.push(j);
            if row4col[j] == NONE {
                break j;
            }
            i = row4col[j];
        };
        // Dual update over what was scanned.
        u[cur_row] += min_val;
        for &r in &scanned_rows[1..] {
            u[r] += min_val - col[col4row[r]].0;
        }
        for &c in &scanned_cols {
            let cj = &mut col[c];
            cj.1 -= min_val - cj.0;
        }
        // Augment along the path.
        let mut j = sink;
        loop {
            let r = path[j];
            row4col[j] = r;
            std::mem::swap(&mut col4row[r], &mut j);
            if r == cur_row {
                break;
            }
        }
    }
    col4row
}
