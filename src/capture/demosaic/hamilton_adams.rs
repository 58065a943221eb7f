//! Hamilton–Adams demosaicing (adaptive colour plane interpolation, US patent 5,629,734,
//! 1997): edge-directed. Green is interpolated along the direction, horizontal or
//! vertical, in which it and the photosite's own colour change least, corrected by that
//! colour's second difference along it; red and blue then follow green through colour
//! differences (R − G, B − G), which are smooth across a shading edge, along the
//! flatter diagonal where four neighbours compete. Interpolation never runs across an
//! edge when it can run along one, so a sharp shadow edge does not smear or ring.

use super::Grid;

/// The whole green plane: measured at green photosites, interpolated elsewhere.
pub(super) fn green_row(grid: &Grid, row: usize, out: &mut [f32]) {
    for (col, g) in out.iter_mut().enumerate() {
        let own = grid.at(row, col, 0, 0);
        if grid.colour(row, col) == 1 {
            *g = own;
            continue;
        }
        let v = |dy, dx| grid.at(row, col, dy, dx);
        let horizontal = (v(0, -1) - v(0, 1)).abs() + (2.0 * own - v(0, -2) - v(0, 2)).abs();
        let vertical = (v(-1, 0) - v(1, 0)).abs() + (2.0 * own - v(-2, 0) - v(2, 0)).abs();
        let along_row = (v(0, -1) + v(0, 1)) / 2.0 + (2.0 * own - v(0, -2) - v(0, 2)) / 4.0;
        let along_column = (v(-1, 0) + v(1, 0)) / 2.0 + (2.0 * own - v(-2, 0) - v(2, 0)) / 4.0;
        *g = if horizontal < vertical {
            along_row
        } else if vertical < horizontal {
            along_column
        } else {
            (along_row + along_column) / 2.0
        };
    }
}

/// Red and blue from the green plane `green` (same size as the mosaic).
pub(super) fn row(grid: &Grid, green: &Grid, row: usize, out: &mut [f32]) {
    for col in 0..grid.width {
        let own = grid.colour(row, col);
        let g = green.at(row, col, 0, 0);
        // The colour difference (value − green) of a neighbour.
        let diff = |dy, dx| grid.at(row, col, dy, dx) - green.at(row, col, dy, dx);
        let px = &mut out[3 * col..3 * col + 3];
        px[1] = g;
        if own == 1 {
            let in_row = grid.colour(row, col + 1);
            let in_column = grid.colour(row + 1, col);
            px[in_row] = g + (diff(0, -1) + diff(0, 1)) / 2.0;
            px[in_column] = g + (diff(-1, 0) + diff(1, 0)) / 2.0;
        } else {
            px[own] = grid.at(row, col, 0, 0);
            // The other colour sits on the diagonals: follow the flatter one.
            let v = |dy, dx| grid.at(row, col, dy, dx);
            let w = |dy, dx| green.at(row, col, dy, dx);
            let falling = (v(-1, -1) - v(1, 1)).abs() + (2.0 * g - w(-1, -1) - w(1, 1)).abs();
            let rising = (v(-1, 1) - v(1, -1)).abs() + (2.0 * g - w(-1, 1) - w(1, -1)).abs();
            let along_falling = (diff(-1, -1) + diff(1, 1)) / 2.0;
            let along_rising = (diff(-1, 1) + diff(1, -1)) / 2.0;
            px[2 - own] = g + if falling < rising {
                along_falling
            } else if rising < falling {
                along_rising
            } else {
                (along_falling + along_rising) / 2.0
            };
        }
    }
}
