//! Bilinear demosaicing: each missing colour is the mean of that colour's photosites in
//! the pixel's 3 × 3 window (two, or four, of them on a Bayer pattern).

use super::Grid;

pub(super) fn row(grid: &Grid, row: usize, out: &mut [f32]) {
    for col in 0..grid.width {
        let own = grid.colour(row, col);
        let mut sum = [0f32; 3];
        let mut count = [0u32; 3];
        for dy in -1..=1isize {
            for dx in -1..=1isize {
                if dy == 0 && dx == 0 {
                    continue;
                }
                // Mirroring keeps parity, so the neighbour's colour is the pattern's.
                let c = grid.colour((row as isize + dy).rem_euclid(2) as usize, (col as isize + dx).rem_euclid(2) as usize);
                if c != own {
                    sum[c] += grid.at(row, col, dy, dx);
                    count[c] += 1;
                }
            }
        }
        let px = &mut out[3 * col..3 * col + 3];
        for c in 0..3 {
            px[c] = if c == own { grid.at(row, col, 0, 0) } else { sum[c] / count[c].max(1) as f32 };
        }
    }
}
