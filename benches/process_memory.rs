//! Peak memory of `reflectrig process` for two image sizes, 16 × the pixels apart: the
//! field is written tile by tile from samples rearranged on disk, so memory should grow
//! far less than the image. The datasets are synthetic (Lambertian pixels with a glossy
//! lobe, 16-bit PNGs at the rig's 1280 directions, made with `reflectrig import`).
//!
//! `cargo bench --bench process_memory` (about a minute).

use std::path::Path;
use std::process::Command;

use reflectrig::rig::DirectionSet;

fn dataset(dir: &Path, width: u32, height: u32) -> std::path::PathBuf {
    let images = dir.join(format!("images-{width}x{height}"));
    std::fs::create_dir_all(&images).expect("folder");
    let set = DirectionSet::nominal(32, 40);
    let mut lp = format!("{}\n", set.len());
    for (i, d) in set.directions().iter().enumerate() {
        let img = image::ImageBuffer::from_fn(width, height, |x, y| {
            let nx = (x as f64 / width as f64 - 0.5) * 0.8;
            let ny = (y as f64 / height as f64 - 0.5) * 0.8;
            let nz = (1.0 - nx * nx - ny * ny).sqrt();
            let cos = (nx * d[0] + ny * d[1] + nz * d[2]).max(0.0);
            let v = 0.4 * cos + 0.3 * cos.powi(40);
            image::Rgb([(v * 60000.0) as u16, (v * 50000.0) as u16, (v * 40000.0) as u16])
        });
        let name = format!("{i:04}.png");
        img.save(images.join(&name)).expect("png");
        lp += &format!("{name} {} {} {}\n", d[0], d[1], d[2]);
    }
    std::fs::write(images.join("lights.lp"), lp).expect("lp");
    let out = dir.join(format!("dataset-{width}x{height}"));
    let status = Command::new(env!("CARGO_BIN_EXE_reflectrig"))
        .args(["import", "--lp", images.join("lights.lp").to_str().unwrap_or_default(), "--out", out.to_str().unwrap_or_default()])
        .output()
        .expect("import");
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    std::fs::remove_dir_all(&images).ok();
    out
}

fn main() {
    let dir = tempfile::tempdir().expect("temp dir");
    println!("{:>10} {:>8} {:>14} {:>10} {:>10}", "image", "pixels", "peak memory", "seconds", "coeffs/px");
    let mut peaks = Vec::new();
    for (w, h) in [(64, 48), (256, 192)] {
        let data = dataset(dir.path(), w, h);
        let field = dir.path().join(format!("{w}x{h}.field"));
        let out = Command::new(env!("CARGO_BIN_EXE_reflectrig"))
            .args(["--log-format", "json", "process", data.to_str().unwrap_or_default(), "--threshold", "0.002", "--out", field.to_str().unwrap_or_default()])
            .output()
            .expect("process");
        let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        assert!(out.status.success(), "{stderr}");
        let peak: f64 = stderr.split("peak memory ").nth(1).and_then(|s| s.split(' ').next()).and_then(|v| v.parse().ok()).expect("a peak memory line");
        // "FILE: N pixels, C coefficients per pixel on average, … , S s"
        let seconds: f64 = stdout.trim().rsplit(", ").next().and_then(|s| s.trim_end_matches(" s").parse().ok()).unwrap_or(f64::NAN);
        let coeffs: f64 = stdout.split("pixels, ").nth(1).and_then(|s| s.split(' ').next()).and_then(|v| v.parse().ok()).unwrap_or(f64::NAN);
        println!("{:>10} {:>8} {:>11.0} MB {:>10.1} {:>10.1}", format!("{w}×{h}"), w * h, peak, seconds, coeffs);
        peaks.push(peak);
        std::fs::remove_dir_all(&data).ok();
    }
    println!("16 × the pixels: {:.2} × the peak memory", peaks[1] / peaks[0]);
}
