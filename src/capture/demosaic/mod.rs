//! Demosaicing: a Bayer mosaic of merged values (one colour per photosite) into all three
//! camera colours per pixel. One method per file; each takes the 2 × 2 pattern from the
//! RAW file, so any of RGGB, BGGR, GRBG and GBRG works.
//!
//! Borders are mirrored without repeating the edge (…, 2, 1 | 0, 1, 2, …), which keeps
//! the pattern's parity, so every neighbour has the colour the kernels expect.

mod bilinear;
mod hamilton_adams;
mod malvar;

use rayon::prelude::*;

/// How far (in photosites) a clipped photosite taints its neighbours' colours: each
/// pixel's colours come from its 3 × 3 window (Malvar's outer ring only corrects them by
/// a Laplacian).
pub const REACH: usize = 1;

/// A demosaicing method, as `[camera] demosaic` names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Demosaic {
    /// The mean of the same colour's photosites in the 3 × 3 window: the floor, it
    /// blurs and puts colour fringes on sharp edges.
    Bilinear,
    /// Malvar, He and Cutler's gradient-corrected linear interpolation (ICASSP 2004):
    /// bilinear plus a share of the photosite's own colour's Laplacian, 5 × 5. Sharper
    /// than bilinear, but it rings at hard edges.
    Malvar,
    /// Hamilton and Adams's edge-directed interpolation: green along the flatter of the
    /// row and column, red and blue through colour differences. Interpolates along
    /// shadow edges rather than across them.
    HamiltonAdams,
}

impl Demosaic {
    pub const ALL: [Demosaic; 3] = [Demosaic::Bilinear, Demosaic::Malvar, Demosaic::HamiltonAdams];

    pub fn name(self) -> &'static str {
        match self {
            Demosaic::Bilinear => "bilinear",
            Demosaic::Malvar => "malvar",
            Demosaic::HamiltonAdams => "hamilton-adams",
        }
    }

    pub fn from_name(name: &str) -> Option<Demosaic> {
        Demosaic::ALL.into_iter().find(|d| d.name() == name)
    }

    /// The 5 × 5 windows need at least 5 photosites each way; smaller images get
    /// bilinear.
    fn effective(self, width: usize, height: usize) -> Demosaic {
        if self != Demosaic::Bilinear && (width < 5 || height < 5) {
            Demosaic::Bilinear
        } else {
            self
        }
    }

    /// Camera RGB per pixel, interleaved, from `mosaic` (`width` × `height`, at least
    /// 2 × 2) with colours `cfa[2 * (row % 2) + col % 2]`.
    pub fn run(self, mosaic: &[f32], width: usize, height: usize, cfa: [u8; 4]) -> Vec<f32> {
        let mut rgb = vec![0f32; width * height * 3];
        let method = self.effective(width, height);
        let grid = Grid { values: mosaic, width, height, cfa };
        match method {
            Demosaic::Bilinear => rgb.par_chunks_mut(width * 3).enumerate().for_each(|(row, out)| bilinear::row(&grid, row, out)),
            Demosaic::Malvar => rgb.par_chunks_mut(width * 3).enumerate().for_each(|(row, out)| malvar::row(&grid, row, out)),
            Demosaic::HamiltonAdams => {
                let mut green = vec![0f32; width * height];
                green.par_chunks_mut(width).enumerate().for_each(|(row, out)| hamilton_adams::green_row(&grid, row, out));
                let green = Grid { values: &green, width, height, cfa };
                rgb.par_chunks_mut(width * 3).enumerate().for_each(|(row, out)| hamilton_adams::row(&grid, &green, row, out));
            }
        }
        rgb
    }
}

/// A mosaic and its pattern, with mirrored lookups past its edges.
struct Grid<'a> {
    values: &'a [f32],
    width: usize,
    height: usize,
    cfa: [u8; 4],
}

impl Grid<'_> {
    fn colour(&self, row: usize, col: usize) -> usize {
        usize::from(self.cfa[2 * (row % 2) + col % 2])
    }

    /// The value at `(row + dy, col + dx)`, mirrored at the edges.
    fn at(&self, row: usize, col: usize, dy: isize, dx: isize) -> f32 {
        let r = mirror(row as isize + dy, self.height);
        let c = mirror(col as isize + dx, self.width);
        self.values[r * self.width + c]
    }
}

/// `i` mirrored into `0..n` without repeating the edge; parity is kept for `n >= 2` and
/// offsets up to 2 past `n >= 3`.
fn mirror(i: isize, n: usize) -> usize {
    let last = n as isize - 1;
    let i = if i < 0 { -i } else { i };
    let i = if i > last { 2 * last - i } else { i };
    i.clamp(0, last) as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A mosaic of `rgb(x, y)` sampled through `cfa`.
    fn mosaic_of(width: usize, height: usize, cfa: [u8; 4], rgb: impl Fn(usize, usize) -> [f32; 3]) -> Vec<f32> {
        (0..width * height).map(|p| rgb(p % width, p / width)[usize::from(cfa[2 * (p / width % 2) + p % width % 2])]).collect()
    }

    #[test]
    fn a_flat_colour_comes_back_exactly_at_every_pixel_for_every_pattern_and_odd_size() {
        for cfa in [[0, 1, 1, 2], [2, 1, 1, 0], [1, 0, 2, 1], [1, 2, 0, 1]] {
            for (w, h) in [(2, 2), (3, 5), (7, 4), (13, 9)] {
                let m = mosaic_of(w, h, cfa, |_, _| [0.2, 0.5, 0.9]);
                for d in Demosaic::ALL {
                    let rgb = d.run(&m, w, h, cfa);
                    for (i, v) in rgb.iter().enumerate() {
                        let want = [0.2, 0.5, 0.9][i % 3];
                        assert!((v - want).abs() < 1e-6, "{} {cfa:?} {w}×{h} value {i}: {v} for {want}", d.name());
                    }
                }
            }
        }
    }

    #[test]
    fn a_linear_ramp_is_reproduced_inside_the_border() {
        // Every method is exact on linear functions away from the mirrored edge (which
        // Hamilton–Adams's two passes carry three photosites in).
        let ramp = |x: usize, y: usize| {
            let (x, y) = (x as f32, y as f32);
            [1.0 + 0.1 * x + 0.05 * y, 2.0 - 0.03 * x + 0.07 * y, 0.5 + 0.02 * x - 0.01 * y]
        };
        let (w, h) = (16, 12);
        let m = mosaic_of(w, h, [0, 1, 1, 2], ramp);
        for d in Demosaic::ALL {
            let rgb = d.run(&m, w, h, [0, 1, 1, 2]);
            for y in 3..h - 3 {
                for x in 3..w - 3 {
                    for c in 0..3 {
                        let got = rgb[3 * (y * w + x) + c];
                        assert!((got - ramp(x, y)[c]).abs() < 1e-4, "{} at ({x}, {y}) channel {c}: {got}", d.name());
                    }
                }
            }
        }
    }

    #[test]
    fn on_smooth_shading_every_method_stays_under_half_a_percent() {
        let (w, h) = (64, 48);
        let shade = |x: usize, y: usize| {
            let (u, v) = (x as f32 / 12.0, y as f32 / 9.0);
            let s = 1.0 + 0.5 * u.sin() * v.cos();
            [0.8 * s, 0.5 * s + 0.1 * u.cos(), 0.3 * s]
        };
        let m = mosaic_of(w, h, [0, 1, 1, 2], shade);
        let error = |d: Demosaic| {
            let rgb = d.run(&m, w, h, [0, 1, 1, 2]);
            let (mut diff, mut norm) = (0.0f64, 0.0f64);
            for y in 3..h - 3 {
                for x in 3..w - 3 {
                    for c in 0..3 {
                        diff += f64::from(rgb[3 * (y * w + x) + c] - shade(x, y)[c]).powi(2);
                        norm += f64::from(shade(x, y)[c]).powi(2);
                    }
                }
            }
            (diff / norm).sqrt()
        };
        let (bilinear, malvar, ha) = (error(Demosaic::Bilinear), error(Demosaic::Malvar), error(Demosaic::HamiltonAdams));
        assert!(bilinear < 0.005 && malvar < 0.005 && ha < 0.005, "bilinear {bilinear}, malvar {malvar}, hamilton-adams {ha}");
    }

    #[test]
    fn malvar_fringes_less_than_bilinear_at_a_sharp_grey_shadow_edge() {
        // A grey scene, lit left of a vertical edge that falls between photosites: any
        // colour in the result is a fringe.
        let (w, h) = (24, 16);
        let m = mosaic_of(w, h, [0, 1, 1, 2], |x, _| if x < 11 { [1.0; 3] } else { [0.1; 3] });
        let fringe = |d: Demosaic| {
            let rgb = d.run(&m, w, h, [0, 1, 1, 2]);
            rgb.chunks(3).map(|p| (p[0] - p[1]).abs().max((p[2] - p[1]).abs())).fold(0.0f32, f32::max)
        };
        assert!(fringe(Demosaic::Malvar) < fringe(Demosaic::Bilinear), "{} vs {}", fringe(Demosaic::Malvar), fringe(Demosaic::Bilinear));
    }

    #[test]
    fn mirroring_keeps_the_pattern_parity() {
        for n in 3..8 {
            for i in -2..n as isize + 2 {
                assert_eq!(mirror(i, n).rem_euclid(2), (i.rem_euclid(2)) as usize, "{i} in {n}");
            }
        }
    }
}
