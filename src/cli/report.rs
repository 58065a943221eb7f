//! The jobs' reports as a terminal shows them: tables, one-line summaries, and the
//! bracketing study's text.

use reflectrig::eval::e_avg::Row;
use reflectrig::jobs::eval::{methods_and_classes, EvalReport};
use reflectrig::jobs::study::compression::CompressionReport;

use super::Format;

/// `x` as a percentage with `decimals` places, or `-` where it was not measured (NaN: no
/// ground truth, or no pixel of a class).
fn percent(x: f64, decimals: usize) -> String {
    if x.is_finite() {
        format!("{:.decimals$}%", x * 100.0)
    } else {
        "-".into()
    }
}

/// An `eval` report in the chosen format.
pub fn eval(report: &EvalReport, format: Format) -> anyhow::Result<String> {
    Ok(match format {
        Format::Table => eval_table(&report.rows),
        Format::Json => serde_json::to_string_pretty(&report.rows)? + "\n",
        Format::Csv => {
            let mut s = String::from("method,class,e_avg,pixels,seconds\n");
            for r in &report.rows {
                s += &format!("{},{},{},{},{}\n", r.method, r.class, r.e_avg, r.pixels, r.seconds);
            }
            s
        }
    })
}

/// A row per method, a column per class, E_avg in percent.
fn eval_table(rows: &[Row]) -> String {
    let (methods, classes) = methods_and_classes(rows);
    // As wide as the longest method's name (`wavelet97+lobes`).
    let wm = methods.iter().map(|m| m.chars().count()).fold(10, usize::max);
    let mut s = format!("{:<wm$}", "method");
    for c in &classes {
        s += &format!(" {c:>10}");
    }
    s += &format!(" {:>9}\n", "seconds");
    for m in &methods {
        s += &format!("{m:<wm$}");
        for c in &classes {
            match rows.iter().find(|r| &r.method == m && &r.class == c) {
                Some(r) => s += &format!(" {:>9.3}%", r.e_avg * 100.0),
                None => s += &format!(" {:>10}", "-"),
            }
        }
        let secs = rows.iter().find(|r| &r.method == m).map(|r| r.seconds).unwrap_or(0.0);
        s += &format!(" {secs:>9.2}\n");
    }
    let pixels: Vec<String> = classes.iter().filter_map(|c| rows.iter().find(|r| &r.class == c).map(|r| format!("{c} {}", r.pixels))).collect();
    s += &format!("E_avg per pixel set (pixels: {})\n", pixels.join(", "));
    s
}

/// The compression study's table, and the error by class against the ground truth.
pub fn compression(report: &CompressionReport) -> String {
    let mut s = format!(
        "{:<9} {:<9} {:>7} {:<4} {:>8} {:>8} {:>9} {:>9} {:>8} {:>7} {:>7} {:>9}\n",
        "basis", "rule", "value", "prec", "l2", "h1", "l2 truth", "h1 truth", "coeffs", "B/px", "ratio", "relight s"
    );
    for r in &report.rows {
        let mut value = if r.rule == "threshold" { format!("{}%", r.value * 100.0) } else { format!("{}", r.value) };
        if let Some(s) = r.denoise {
            value += &format!(" d{s}");
        }
        s += &format!(
            "{:<9} {:<9} {:>7} {:<4} {:>8} {:>8} {:>9} {:>9} {:>8.1} {:>7.0} {:>7.1} {:>9.5}\n",
            r.basis,
            r.rule,
            value,
            r.precision,
            percent(r.l2, 3),
            percent(r.h1, 3),
            percent(r.l2_truth, 3),
            percent(r.h1_truth, 3),
            r.avg_coeffs,
            r.bytes_per_pixel,
            r.ratio,
            r.relight_seconds
        );
    }
    if !report.by_class.is_empty() {
        s += &format!("\nagainst the ground truth by class, before compression ({}; L2 / H1 / J, %):\n", report.method);
        s += &format!("{:<9} {:>23} {:>23} {:>16}\n", "class", "reconstructed", "with lobes", "exact R on grid");
        for c in &report.by_class {
            s += &format!("{:<9} {:>23} {:>23} {:>15.2}%\n", c.class, percents(&c.reconstructed), percents(&c.with_lobes), c.exact_on_grid * 100.0);
        }
    }
    s
}

/// The bracketing study's figures.
#[cfg(feature = "simulated-rig")]
pub fn bracketing(r: &reflectrig::jobs::study::bracketing::BracketingReport) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let _ = writeln!(out, "adaptive bracketing on {} ({} of {} directions, every {}th)", r.rig, r.studied, r.planned, r.every);
    let taken: Vec<String> = (1..r.taken.len()).filter(|&k| r.taken[k] > 0).map(|k| format!("{k}: {}", r.taken[k])).collect();
    let _ = writeln!(out, "  exposures taken per direction: {}", taken.join(", "));
    let _ = writeln!(
        out,
        "  camera time per direction:  full {:.4} s, adaptive {:.4} s ({:.1} % less)",
        r.camera_full_s,
        r.camera_adaptive_s,
        100.0 * (1.0 - r.camera_adaptive_s / r.camera_full_s)
    );
    let _ = writeln!(
        out,
        "  whole capture (hardware):   full {}, adaptive {} (saves {})",
        reflectrig::rig::timing::human_duration(r.hardware_full),
        reflectrig::rig::timing::human_duration(r.hardware_adaptive),
        reflectrig::rig::timing::human_duration(r.hardware_full.saturating_sub(r.hardware_adaptive))
    );
    let _ = writeln!(out, "  HDR error against the world's exact reflectance (relative L2):");
    let _ = writeln!(out, "    full bracket      {:.4} %", 100.0 * r.hdr_full);
    let _ = writeln!(out, "    adaptive          {:.4} %", 100.0 * r.hdr_adaptive);
    let _ = writeln!(out, "    adaptive vs full  {:.4} %", 100.0 * r.adaptive_vs_full);
    out
}

/// What an export wrote, and how well its fit matches the samples it used.
pub fn export(spec: &reflectrig::jobs::export::ExportSpec, done: &reflectrig::jobs::export::Exported) -> String {
    use reflectrig::export::fit::Basis;
    use reflectrig::jobs::export::Format;
    let what = match (spec.format, done.basis) {
        (Format::Ptm, _) => "PTM_FORMAT_RGB".to_string(),
        (Format::Rti, basis) => format!("universal RTI, HSH with {} terms", basis.map_or(0, |b| b.terms())),
        (Format::Web, basis) => format!(
            "web folder ({}), info.json and JPEG planes{}",
            if basis == Some(Basis::Ptm) { "ptm" } else { "hsh" },
            if spec.tiles { " tiled as deep zoom" } else { "" }
        ),
        (Format::Lp, _) => format!("lights.lp and {} {} images", done.lights, spec.images.unwrap_or(reflectrig::export::lp::Images::Exr)),
    };
    let mut text = format!(
        "{}: {what}, {} × {} pixels, white at {:.4} radiance per unit irradiance, {} bytes\n",
        spec.out.display(),
        done.width,
        done.height,
        done.exposure,
        done.bytes
    );
    let verb = if done.fit.is_some() { "fitted to" } else { "exported" };
    text += &format!("  {verb} {} lights in front of the camera; {} behind the image plane left out\n", done.lights, done.behind);
    if let Some(fit) = done.fit {
        text += &format!("  fit error on those samples: RMS {:.4} of white ({:.2} %) over {} object pixels\n", fit.rms, 100.0 * fit.rms, fit.pixels);
        if let Some(first) = fit.first_underdetermined {
            text += &format!(
                "  note: {} (the first: {}, {}) {} fewer valid samples than the fit's terms, the rest clipped or dropped: each is the smallest fit through its samples (black with none)\n",
                if fit.underdetermined == 1 { "1 object pixel".to_string() } else { format!("{} object pixels", fit.underdetermined) },
                first % done.width,
                first / done.width,
                if fit.underdetermined == 1 { "has" } else { "have" }
            );
        }
    }
    if spec.format == Format::Lp && done.lights > reflectrig::export::lp::RELIGHT_MAX_LIGHTS {
        text += &format!("  note: relight's .lp reader refuses more than {} lights; give --subset 320 for it\n", reflectrig::export::lp::RELIGHT_MAX_LIGHTS);
    }
    text
}

/// What `calibrate` measured, as a person checks it.
pub fn calibration(r: &reflectrig::jobs::calibrate::CalibrateReport) -> String {
    let mut text = format!("mirror sphere at {} (x, y, radius in pixels, as refined by the fit)\n", r.fit.sphere);
    text += &format!("highlights found in {} of {} samples", r.found, r.of);
    if !r.not_found.is_empty() {
        let first: Vec<String> = r.not_found.iter().map(|n| n.to_string()).collect();
        text += &format!(" (none in samples {}{})", first.join(", "), if r.of - r.found > first.len() { ", …" } else { "" });
    }
    text += &format!("; {} used\n", r.fit.used);
    if !r.fit.outliers.is_empty() {
        let named: Vec<String> = r.fit.outliers.iter().take(10).map(|(s, a)| format!("{s} ({a:.2}°)")).collect();
        text += &format!("outliers left out ({}): {}{}\n", r.fit.outliers.len(), named.join(", "), if r.fit.outliers.len() > 10 { ", …" } else { "" });
    }
    text += &format!("turntable offset {:+.3}°\n", r.calibration.turntable_offset_deg);
    let residuals: Vec<f64> = r.fit.lights.iter().map(|l| l.residual_deg).collect();
    let worst = residuals.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map_or((0, 0.0), |(i, &v)| (i, v));
    text += &format!(
        "direction residuals (RMS per light): mean {:.3}°, worst {:.3}° (light {})\n",
        residuals.iter().sum::<f64>() / residuals.len().max(1) as f64,
        worst.1,
        worst.0
    );
    let moved = r.moved_deg.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map_or((0, 0.0), |(i, &v)| (i, v));
    text += &format!(
        "lights off their nominal places: mean {:.3}°, most {:.3}° (light {})\n",
        r.moved_deg.iter().sum::<f64>() / r.moved_deg.len().max(1) as f64,
        moved.1,
        moved.0
    );
    if let Some(m) = &r.irradiance {
        let (lo, hi) = m.iter().flatten().fold((f64::MAX, f64::MIN), |(a, b), l| (a.min(l.irradiance), b.max(l.irradiance)));
        let residual = m.iter().flatten().map(|l| l.residual).fold(0.0, f64::max);
        let unmeasured: Vec<String> = m.iter().enumerate().filter(|(_, l)| l.is_none()).map(|(i, _)| i.to_string()).collect();
        if !unmeasured.is_empty() {
            text += &format!("lights {} light the grey target too obliquely to measure: their irradiance stays the config's\n", unmeasured.join(", "));
        }
        text += &format!(
            "irradiance relative to the brace's mean: {:.2} % to {:+.2} %; the grey target's fit within {:.2} % RMS per light (worst)\n",
            100.0 * (lo - 1.0),
            100.0 * (hi - 1.0),
            100.0 * residual
        );
    }
    text
}

/// The trade-off study: the settings on any front, by error, then what was skipped.
pub fn tradeoff(report: &reflectrig::jobs::study::tradeoff::TradeoffReport) -> String {
    use reflectrig::eval::tradeoff::Row;
    let error = if report.truth { "H1 truth" } else { "E_avg" };
    let duration = |x: f64| reflectrig::rig::timing::human_duration(std::time::Duration::from_secs_f64(x));
    let mut front: Vec<&Row> = report.rows.iter().filter(|r| r.front_time || r.front_bytes || r.front_capture).collect();
    front.sort_by(|a, b| a.error().total_cmp(&b.error()));
    let mut s = format!(
        "{} settings on {} object pixels; the {} on a front (t: error vs processing time, b: vs bytes, c: vs capture time), by {error}:\n",
        report.rows.len(),
        report.pixels,
        front.len()
    );
    // The named columns are as wide as their longest entry (`every:2000`, `idw-all+lobes`).
    let rule = |r: &Row| if r.rule == "threshold" { format!("threshold {}%", r.value * 100.0) } else { format!("{} {}", r.rule, r.value) };
    let capture_time = |r: &Row| if r.capture_seconds.is_finite() { duration(r.capture_seconds) } else { "-".into() };
    let width = |head: &str, cell: &dyn Fn(&Row) -> String| front.iter().map(|r| cell(r).chars().count()).fold(head.len(), usize::max);
    let (wc, wm, wb, wr, wt) = (
        width("capture", &|r| r.capture.clone()),
        width("method", &|r| r.method.clone()),
        width("basis", &|r| r.basis.clone()),
        width("rule", &rule),
        width("capture", &capture_time),
    );
    s += &format!(
        "{:<wc$} {:>7} {:<wm$} {:<wb$} {:<wr$} {:>wt$} {:>7} {:>9} {:>8} {:>8} {:>8} {:>8} {:>8} {:>5}\n",
        "capture", "samples", "method", "basis", "rule", "capture", "px/s", "B/px", "E_avg", "L2 tr", "H1 tr", "L2 diff", "L2 spec", "front"
    );
    for r in front {
        let marks: String = [(r.front_time, 't'), (r.front_bytes, 'b'), (r.front_capture, 'c')].iter().map(|&(on, c)| if on { c } else { '.' }).collect();
        s += &format!(
            "{:<wc$} {:>7} {:<wm$} {:<wb$} {:<wr$} {:>wt$} {:>7.0} {:>9.0} {:>8} {:>8} {:>8} {:>8} {:>8} {:>5}\n",
            r.capture,
            r.samples,
            r.method,
            r.basis,
            rule(r),
            capture_time(r),
            r.pixels_per_second,
            r.bytes_per_pixel,
            percent(r.e_avg, 2),
            percent(r.l2_truth, 2),
            percent(r.h1_truth, 2),
            percent(r.l2_diffuse, 2),
            percent(r.l2_specular, 2),
            marks
        );
    }
    if let Some(b) = &report.bracketing {
        s += &format!(
            "bracketing ({} directions studied): full {} at {:.3}% HDR error, adaptive {} at {:.3}%\n",
            b.directions_studied,
            duration(b.full_seconds),
            b.hdr_full * 100.0,
            duration(b.adaptive_seconds),
            b.hdr_adaptive * 100.0
        );
    }
    for why in &report.skipped {
        s += &format!("skipped {why}\n");
    }
    s
}

/// `study auto`: mba and each auto side by side, then each auto's ratios to mba.
pub fn auto(report: &reflectrig::jobs::study::auto::AutoReport) -> String {
    let truth = report.mba.l2_truth.is_finite();
    let relit = if truth { "relit errors against the ground truth" } else { "no ground truth (not a simulated capture), so no relit errors" };
    let mut s = format!("{} object pixels; E_avg from {} of {} samples; {relit}\n", report.pixels, report.e_avg_from, report.e_avg_of);
    s += &format!("{:<10} {:>8} {:>7} {:>9} {:>8} {:>8} {:>8}  pixels per model\n", "method", "process", "px/s", "B/px", "E_avg", "L2 tr", "H1 tr");
    for side in std::iter::once(&report.mba).chain(&report.auto) {
        let models: Vec<String> = side.models.iter().map(|(m, n)| format!("{m} {:.1} %", 100.0 * *n as f64 / report.pixels.max(1) as f64)).collect();
        s += &format!(
            "{:<10} {:>7.1}s {:>7.0} {:>9.0} {:>8} {:>8} {:>8}  {}\n",
            side.method,
            side.seconds,
            side.pixels_per_second,
            side.bytes_per_pixel,
            percent(side.e_avg, 2),
            percent(side.l2_truth, 2),
            percent(side.h1_truth, 2),
            models.join(", ")
        );
    }
    let change = |a: f64, b: f64| format!("{:+.1} %", 100.0 * (a / b - 1.0));
    for side in &report.auto {
        s += &format!(
            "{} against mba: {:.2}× the speed, {}, E_avg {}",
            side.method,
            report.speedup(side),
            report.size_against_mba(side),
            change(side.e_avg, report.mba.e_avg)
        );
        if truth {
            s += &format!(", L2 against the truth {}, H1 {}", change(side.l2_truth, report.mba.l2_truth), change(side.h1_truth, report.mba.h1_truth));
        }
        s += "\n";
    }
    s
}

/// `study lobes`'s table: per class, each variant's L2, H1 and J against the ground truth.
/// L2 / H1 / J in percent, as the truth tables print them.
fn percents(e: &reflectrig::eval::compression::Errors) -> String {
    format!("{:.2} / {:.2} / {:.2}", 100.0 * e.l2, 100.0 * e.h1, 100.0 * e.jitter)
}

pub fn lobes(report: &reflectrig::jobs::study::lobes::LobesReport) -> String {
    let outcomes: Vec<String> = report.outcomes.iter().map(|(o, n)| format!("{o} {n}")).collect();
    let mut s = format!(
        "{} lobes kept; pixels by the fit's outcome: {}; fit {:.1} s against {:.1} s to reconstruct by {}\n",
        report.lobes,
        outcomes.join(", "),
        report.fit_seconds,
        report.reconstruct_seconds,
        report.method
    );
    s += "relit sliver against the ground truth (L2 / H1 / J, %)\n";
    let classes: Vec<&str> = report.rows.iter().map(|r| r.class.as_str()).fold(Vec::new(), |mut v, c| {
        if !v.contains(&c) {
            v.push(c);
        }
        v
    });
    s += &format!("{:<18}", "");
    for c in &classes {
        let n = report.rows.iter().find(|r| r.class == *c).map_or(0, |r| r.pixels);
        s += &format!(" {:>22}", format!("{c} ({n})"));
    }
    s += "\n";
    let mut variants: Vec<&str> = Vec::new();
    for r in &report.rows {
        if !variants.contains(&r.variant.as_str()) {
            variants.push(&r.variant);
        }
    }
    for v in variants {
        s += &format!("{v:<18}");
        for c in &classes {
            let e = report.rows.iter().find(|r| r.variant == v && r.class == *c).map(|r| r.errors);
            s += &match e {
                Some(e) => format!(" {:>22}", percents(&e)),
                None => format!(" {:>22}", "-"),
            };
        }
        s += "\n";
    }
    s += &format!(
        "default field (cdf97, 0.2 %, f16): {:.0} B/px without lobes, {:.0} with; worst pixel made worse by a lobe: {:.2} % of its truth norm ({} over {:.0} %)\n",
        report.bytes_per_pixel[0],
        report.bytes_per_pixel[1],
        100.0 * report.worst_growth,
        report.worse_than_limit,
        100.0 * reflectrig::jobs::study::lobes::WORSE_LIMIT
    );
    if !report.worst_pixels.is_empty() {
        let worst: Vec<String> = report.worst_pixels.iter().map(|(x, y, g)| format!("{x},{y} ({:.1} %)", 100.0 * g)).collect();
        s += &format!("made worse (inspect --lobes --pixel X,Y draws them): {}\n", worst.join(", "));
    }
    s
}
