//! Malvar–He–Cutler demosaicing ("High-quality linear interpolation for demosaicing of
//! Bayer-patterned color images", ICASSP 2004): bilinear interpolation corrected by the
//! Laplacian of the photosite's own colour, with the paper's 5 × 5 kernels (gains 1/2,
//! 5/8, 3/4), which follow an edge's luminance instead of smearing colour across it.

use super::Grid;

/// A kernel as (dy, dx, weight) taps, weights in eighths.
type Taps = &'static [(isize, isize, f32)];

/// Green at a red or blue photosite.
const GREEN_AT_RED_OR_BLUE: Taps =
    &[(0, 0, 4.0), (-1, 0, 2.0), (1, 0, 2.0), (0, -1, 2.0), (0, 1, 2.0), (-2, 0, -1.0), (2, 0, -1.0), (0, -2, -1.0), (0, 2, -1.0)];

/// Red (or blue) at a green photosite whose row holds that colour.
const ALONG_ROW: Taps = &[
    (0, 0, 5.0),
    (0, -1, 4.0),
    (0, 1, 4.0),
    (0, -2, -1.0),
    (0, 2, -1.0),
    (-1, -1, -1.0),
    (-1, 1, -1.0),
    (1, -1, -1.0),
    (1, 1, -1.0),
    (-2, 0, 0.5),
    (2, 0, 0.5),
];

/// Red (or blue) at a green photosite whose column holds that colour.
const ALONG_COLUMN: Taps = &[
    (0, 0, 5.0),
    (-1, 0, 4.0),
    (1, 0, 4.0),
    (-2, 0, -1.0),
    (2, 0, -1.0),
    (-1, -1, -1.0),
    (-1, 1, -1.0),
    (1, -1, -1.0),
    (1, 1, -1.0),
    (0, -2, 0.5),
    (0, 2, 0.5),
];

/// Red at a blue photosite, or blue at a red one.
const DIAGONAL: Taps = &[(0, 0, 6.0), (-1, -1, 2.0), (-1, 1, 2.0), (1, -1, 2.0), (1, 1, 2.0), (-2, 0, -1.5), (2, 0, -1.5), (0, -2, -1.5), (0, 2, -1.5)];

fn apply(grid: &Grid, row: usize, col: usize, taps: Taps) -> f32 {
    taps.iter().map(|&(dy, dx, w)| w * grid.at(row, col, dy, dx)).sum::<f32>() / 8.0
}

pub(super) fn row(grid: &Grid, row: usize, out: &mut [f32]) {
    for col in 0..grid.width {
        let own = grid.colour(row, col);
        let px = &mut out[3 * col..3 * col + 3];
        px[own] = grid.at(row, col, 0, 0);
        if own == 1 {
            // The colour beside this green photosite in its row, and the one above it.
            let in_row = grid.colour(row, col + 1);
            let in_column = grid.colour(row + 1, col);
            px[in_row] = apply(grid, row, col, ALONG_ROW);
            px[in_column] = apply(grid, row, col, ALONG_COLUMN);
        } else {
            px[1] = apply(grid, row, col, GREEN_AT_RED_OR_BLUE);
            px[2 - own] = apply(grid, row, col, DIAGONAL);
        }
    }
}
