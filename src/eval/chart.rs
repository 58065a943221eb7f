//! Charts as PNG: bars (the paper's figure 7: E_avg per method and pixel class), lines
//! (its figures 9 and 10) and the trade-off study's Pareto scatter plots.
//!
//! Drawn with `image` and a built-in 5 × 7 pixel font: plotters needs a system font
//! library for any text (font-kit and fontconfig), which a fresh machine here lacks.

use std::path::Path;

use image::{Rgb, RgbImage};

/// The 5 × 7 glyphs: 7 rows of 5 bits each, most significant bit on the left.
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        '0' => [14, 17, 19, 21, 25, 17, 14],
        '1' => [4, 12, 4, 4, 4, 4, 14],
        '2' => [14, 17, 1, 2, 4, 8, 31],
        '3' => [31, 2, 4, 2, 1, 17, 14],
        '4' => [2, 6, 10, 18, 31, 2, 2],
        '5' => [31, 16, 30, 1, 1, 17, 14],
        '6' => [6, 8, 16, 30, 17, 17, 14],
        '7' => [31, 1, 2, 4, 8, 8, 8],
        '8' => [14, 17, 17, 14, 17, 17, 14],
        '9' => [14, 17, 17, 15, 1, 2, 12],
        'A' => [14, 17, 17, 31, 17, 17, 17],
        'B' => [30, 17, 17, 30, 17, 17, 30],
        'C' => [14, 17, 16, 16, 16, 17, 14],
        'D' => [28, 18, 17, 17, 17, 18, 28],
        'E' => [31, 16, 16, 30, 16, 16, 31],
        'F' => [31, 16, 16, 30, 16, 16, 16],
        'G' => [14, 17, 16, 23, 17, 17, 15],
        'H' => [17, 17, 17, 31, 17, 17, 17],
        'I' => [14, 4, 4, 4, 4, 4, 14],
        'J' => [7, 2, 2, 2, 2, 18, 12],
        'K' => [17, 18, 20, 24, 20, 18, 17],
        'L' => [16, 16, 16, 16, 16, 16, 31],
        'M' => [17, 27, 21, 21, 17, 17, 17],
        'N' => [17, 17, 25, 21, 19, 17, 17],
        'O' => [14, 17, 17, 17, 17, 17, 14],
        'P' => [30, 17, 17, 30, 16, 16, 16],
        'Q' => [14, 17, 17, 17, 21, 18, 13],
        'R' => [30, 17, 17, 30, 20, 18, 17],
        'S' => [15, 16, 16, 14, 1, 1, 30],
        'T' => [31, 4, 4, 4, 4, 4, 4],
        'U' => [17, 17, 17, 17, 17, 17, 14],
        'V' => [17, 17, 17, 17, 17, 10, 4],
        'W' => [17, 17, 17, 21, 21, 21, 10],
        'X' => [17, 17, 10, 4, 10, 17, 17],
        'Y' => [17, 17, 17, 10, 4, 4, 4],
        'Z' => [31, 1, 2, 4, 8, 16, 31],
        '.' => [0, 0, 0, 0, 0, 12, 12],
        ',' => [0, 0, 0, 0, 12, 4, 8],
        '%' => [24, 25, 2, 4, 8, 19, 3],
        '-' => [0, 0, 0, 31, 0, 0, 0],
        '_' => [0, 0, 0, 0, 0, 0, 31],
        ':' => [0, 12, 12, 0, 12, 12, 0],
        '/' => [0, 1, 2, 4, 8, 16, 0],
        '(' => [2, 4, 8, 8, 8, 4, 2],
        ')' => [8, 4, 2, 2, 2, 4, 8],
        '=' => [0, 0, 31, 0, 31, 0, 0],
        '+' => [0, 4, 4, 31, 4, 4, 0],
        '×' => [0, 17, 10, 4, 10, 17, 0],
        _ => [0; 7],
    }
}

/// Draws `text` with its top-left corner at (x, y), each font pixel `scale` pixels wide.
pub fn text(img: &mut RgbImage, x: i64, y: i64, text: &str, scale: i64, colour: Rgb<u8>) {
    for (i, c) in text.chars().enumerate() {
        let rows = glyph(c);
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..5 {
                if bits & (16 >> col) != 0 {
                    let x0 = x + (i as i64 * 6 + col) * scale;
                    let y0 = y + r as i64 * scale;
                    fill(img, x0, y0, scale, scale, colour);
                }
            }
        }
    }
}

/// Width in pixels of `text` at `scale`.
pub fn text_width(text: &str, scale: i64) -> i64 {
    text.chars().count() as i64 * 6 * scale
}

pub fn fill(img: &mut RgbImage, x: i64, y: i64, w: i64, h: i64, colour: Rgb<u8>) {
    for yy in y.max(0)..(y + h).min(img.height() as i64) {
        for xx in x.max(0)..(x + w).min(img.width() as i64) {
            img.put_pixel(xx as u32, yy as u32, colour);
        }
    }
}

/// Colours for the series, distinct on white.
const PALETTE: [[u8; 3]; 4] = [[55, 90, 160], [90, 160, 90], [200, 140, 40], [180, 60, 60]];

/// A grouped bar chart: one group per label, one bar per series, values as percentages.
pub fn grouped_bars(path: &Path, title: &str, groups: &[String], series: &[String], values: &[Vec<f64>]) -> Result<(), String> {
    let (bar, gap, left, top, bottom) = (14i64, 18i64, 70i64, 50i64, 60i64);
    let group_w = bar * series.len().max(1) as i64 + gap;
    let width = (left + group_w * groups.len() as i64 + 20).max(320) + 150;
    let height = 360i64;
    let plot_h = height - top - bottom;
    let mut img = RgbImage::from_pixel(width as u32, height as u32, Rgb([255, 255, 255]));
    let black = Rgb([0, 0, 0]);
    let grey = Rgb([200, 200, 200]);
    let finite: Vec<f64> = values.iter().flatten().copied().filter(|v| v.is_finite()).collect();
    let max = finite.iter().copied().fold(0.0, f64::max);
    // A round top for the axis: 1, 2 or 5 × 10^k, in percent.
    let top_pct = nice_ceiling(max * 100.0);
    text(&mut img, left, 14, title, 2, black);
    for tick in 0..=4 {
        let v = top_pct * tick as f64 / 4.0;
        let y = top + plot_h - (plot_h as f64 * tick as f64 / 4.0) as i64;
        fill(&mut img, left, y, width - left - 150, 1, grey);
        let label = format!("{}%", trim(v));
        text(&mut img, left - 6 - text_width(&label, 1), y - 3, &label, 1, black);
    }
    for (g, name) in groups.iter().enumerate() {
        let x0 = left + 10 + g as i64 * group_w;
        for (s, v) in values[g].iter().enumerate() {
            if !v.is_finite() {
                continue;
            }
            let h = ((v * 100.0 / top_pct).min(1.0) * plot_h as f64).round() as i64;
            let c = PALETTE[s % PALETTE.len()];
            fill(&mut img, x0 + s as i64 * bar, top + plot_h - h, bar - 2, h, Rgb(c));
        }
        let lw = text_width(name, 1);
        text(&mut img, x0 + (group_w - gap - lw) / 2, top + plot_h + 8, name, 1, black);
    }
    fill(&mut img, left, top + plot_h, width - left - 150, 1, black);
    for (s, name) in series.iter().enumerate() {
        let y = top + 10 + s as i64 * 18;
        fill(&mut img, width - 140, y, 10, 10, Rgb(PALETTE[s % PALETTE.len()]));
        text(&mut img, width - 124, y + 1, name, 1, black);
    }
    reflectrig_core::image_io::save_png(path, &img).map_err(|e| e.to_string())
}

fn nice_ceiling(v: f64) -> f64 {
    if v <= 0.0 || !v.is_finite() {
        return 1.0;
    }
    let p = 10f64.powf(v.log10().floor());
    [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * p).find(|&c| c >= v).unwrap_or(10.0 * p)
}

fn trim(v: f64) -> String {
    let s = format!("{v:.3}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// Five gridlines and their percent labels, 0 to `top_pct`, on the plot area
/// `(left, top, width, height)`.
fn percent_axis(img: &mut RgbImage, (left, top, plot_w, plot_h): (i64, i64, i64, i64), top_pct: f64) {
    for tick in 0..=4 {
        let v = top_pct * tick as f64 / 4.0;
        let y = top + plot_h - (plot_h as f64 * tick as f64 / 4.0) as i64;
        fill(img, left, y, plot_w, 1, Rgb([200, 200, 200]));
        let label = format!("{}%", trim(v));
        text(img, left - 6 - text_width(&label, 1), y - 3, &label, 1, Rgb([0, 0, 0]));
    }
}

/// A line chart of percentages against x on a log₂ axis (the paper's figures 9 and 10):
/// one line per series, a dot at each point.
pub fn lines(path: &Path, title: &str, x_label: &str, xs: &[f64], series: &[(String, Vec<f64>)]) -> Result<(), String> {
    let (left, top, right, bottom, width, height) = (70i64, 50i64, 150i64, 50i64, 640i64, 360i64);
    let (plot_w, plot_h) = (width - left - right, height - top - bottom);
    let mut img = RgbImage::from_pixel(width as u32, height as u32, Rgb([255, 255, 255]));
    let black = Rgb([0, 0, 0]);
    let max = series.iter().flat_map(|s| s.1.iter()).copied().filter(|v| v.is_finite()).fold(0.0, f64::max);
    let top_pct = nice_ceiling(max * 100.0);
    let (lx0, lx1) = (xs.iter().copied().fold(f64::INFINITY, f64::min).log2(), xs.iter().copied().fold(0.0, f64::max).log2());
    let x_at = |x: f64| left + ((x.log2() - lx0) / (lx1 - lx0).max(1e-9) * plot_w as f64) as i64;
    let y_at = |v: f64| top + plot_h - ((v * 100.0 / top_pct).clamp(0.0, 1.0) * plot_h as f64) as i64;
    text(&mut img, left, 14, title, 2, black);
    percent_axis(&mut img, (left, top, plot_w, plot_h), top_pct);
    for &x in xs {
        let label = trim(x);
        text(&mut img, x_at(x) - text_width(&label, 1) / 2, top + plot_h + 8, &label, 1, black);
    }
    text(&mut img, left + plot_w / 2 - text_width(x_label, 1) / 2, top + plot_h + 24, x_label, 1, black);
    for (s, (name, ys)) in series.iter().enumerate() {
        let c = Rgb(PALETTE[s % PALETTE.len()]);
        let points: Vec<(i64, i64)> = xs.iter().zip(ys).filter(|(_, y)| y.is_finite()).map(|(&x, &y)| (x_at(x), y_at(y))).collect();
        for w in points.windows(2) {
            let steps = (w[1].0 - w[0].0).abs().max((w[1].1 - w[0].1).abs()).max(1);
            for k in 0..=steps {
                let x = w[0].0 + (w[1].0 - w[0].0) * k / steps;
                let y = w[0].1 + (w[1].1 - w[0].1) * k / steps;
                fill(&mut img, x - 1, y - 1, 2, 2, c);
            }
        }
        for &(x, y) in &points {
            fill(&mut img, x - 3, y - 3, 6, 6, c);
        }
        let ly = top + 10 + s as i64 * 18;
        fill(&mut img, width - right + 10, ly, 10, 10, c);
        text(&mut img, width - right + 26, ly + 1, name, 1, black);
    }
    fill(&mut img, left, top + plot_h, plot_w, 1, black);
    reflectrig_core::image_io::save_png(path, &img).map_err(|e| e.to_string())
}

/// A scatter plot of error (percent, linear) against a cost on a log₁₀ axis, each point a
/// small grey dot, the points on the front (`front[i]`) larger, red, and joined in order
/// of cost: the trade-off study's Pareto plots.
pub fn scatter(path: &Path, title: &str, x_label: &str, points: &[(f64, f64)], front: &[bool]) -> Result<(), String> {
    let (left, top, right, bottom, width, height) = (70i64, 50i64, 30i64, 50i64, 640i64, 400i64);
    let (plot_w, plot_h) = (width - left - right, height - top - bottom);
    let mut img = RgbImage::from_pixel(width as u32, height as u32, Rgb([255, 255, 255]));
    let (black, grey, red) = (Rgb([0, 0, 0]), Rgb([200, 200, 200]), Rgb([214, 39, 40]));
    let shown: Vec<(f64, f64, bool)> =
        points.iter().zip(front).filter(|((x, y), _)| x.is_finite() && *x > 0.0 && y.is_finite()).map(|(&(x, y), &f)| (x, y, f)).collect();
    text(&mut img, left, 14, title, 2, black);
    if shown.is_empty() {
        text(&mut img, left, top + plot_h / 2, "nothing measured on this axis", 1, black);
        return reflectrig_core::image_io::save_png(path, &img).map_err(|e| e.to_string());
    }
    let top_pct = nice_ceiling(shown.iter().map(|p| p.1).fold(0.0, f64::max) * 100.0);
    let lx0 = shown.iter().map(|p| p.0.log10()).fold(f64::INFINITY, f64::min).floor();
    let lx1 = shown.iter().map(|p| p.0.log10()).fold(f64::NEG_INFINITY, f64::max).ceil().max(lx0 + 1.0);
    let x_at = |x: f64| left + ((x.log10() - lx0) / (lx1 - lx0) * plot_w as f64) as i64;
    let y_at = |v: f64| top + plot_h - ((v * 100.0 / top_pct).clamp(0.0, 1.0) * plot_h as f64) as i64;
    percent_axis(&mut img, (left, top, plot_w, plot_h), top_pct);
    for decade in lx0 as i64..=lx1 as i64 {
        let x = x_at(10f64.powi(decade as i32));
        fill(&mut img, x, top, 1, plot_h, grey);
        let label = format!("1e{decade}");
        text(&mut img, x - text_width(&label, 1) / 2, top + plot_h + 8, &label, 1, black);
    }
    text(&mut img, left + plot_w / 2 - text_width(x_label, 1) / 2, top + plot_h + 24, x_label, 1, black);
    for &(x, y, _) in shown.iter().filter(|p| !p.2) {
        fill(&mut img, x_at(x) - 2, y_at(y) - 2, 4, 4, Rgb([120, 120, 120]));
    }
    let mut on_front: Vec<(i64, i64)> = shown.iter().filter(|p| p.2).map(|&(x, y, _)| (x_at(x), y_at(y))).collect();
    on_front.sort();
    for w in on_front.windows(2) {
        let steps = (w[1].0 - w[0].0).abs().max((w[1].1 - w[0].1).abs()).max(1);
        for k in 0..=steps {
            fill(&mut img, w[0].0 + (w[1].0 - w[0].0) * k / steps, w[0].1 + (w[1].1 - w[0].1) * k / steps, 2, 2, red);
        }
    }
    for &(x, y) in &on_front {
        fill(&mut img, x - 4, y - 4, 8, 8, red);
    }
    fill(&mut img, left, top + plot_h, plot_w, 1, black);
    reflectrig_core::image_io::save_png(path, &img).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scatter_plot_draws_what_it_can_and_skips_nan_and_non_positive_costs() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.png");
        let points = [(1e-3, 0.2), (f64::NAN, 0.1), (0.0, 0.1), (3e-2, f64::NAN), (1.0, 0.05)];
        scatter(&path, "t", "x", &points, &[true, true, false, false, true]).unwrap();
        assert!(image::open(&path).unwrap().width() > 0);
        // Nothing finite: an image that says so, not a panic.
        scatter(&path, "t", "x", &[(f64::NAN, 1.0)], &[false]).unwrap();
    }

    #[test]
    fn axis_tops_are_round() {
        assert_eq!(nice_ceiling(3.2), 5.0);
        assert_eq!(nice_ceiling(0.031), 0.05);
        assert_eq!(nice_ceiling(10.0), 10.0);
        assert_eq!(nice_ceiling(0.0), 1.0);
    }
}
