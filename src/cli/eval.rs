//! `reflectrig eval` and `reflectrig inspect`: reconstruction error per method and pixel
//! class, and pictures of single pixels' reconstructed functions.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::ValueEnum;

use crate::capture::read::Captured;
use crate::eval::e_avg::{self, Row};
use crate::eval::{chart, inspect};
use crate::recon;
use crate::rig::DirectionSet;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    Table,
    Json,
    Csv,
}

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// The dataset (a capture's folder, or one made by `import`).
    pub dataset: PathBuf,
    /// Methods, comma-separated, or `all`: zoh, linear, idw (32 nearest), idw<K>, idw-all,
    /// ptm, sh<BANDS> (1–25), wavelet53, wavelet97, mba.
    #[arg(long, default_value = "all")]
    pub methods: String,
    /// The samples to reconstruct from: `320` (the rig's regular subset: every other
    /// azimuth and elevation), `all`, or `every:K` (every K-th sample, for irregular sets).
    #[arg(long, default_value = "320")]
    pub subset: String,
    #[arg(long, value_enum, default_value_t = Format::Table)]
    pub format: Format,
    /// Where to write the bar chart (default: `<DATASET>-e_avg.png` beside the dataset).
    #[arg(long)]
    pub chart: Option<PathBuf>,
}

/// The sample indices `--subset` names.
pub fn subset(spec: &str, captured: &Captured) -> anyhow::Result<Vec<usize>> {
    let n = captured.manifest.sample.len();
    if spec == "all" {
        return Ok((0..n).collect());
    }
    if let Some(k) = spec.strip_prefix("every:") {
        let k: usize = k.parse().ok().filter(|&k| k > 0).with_context(|| format!("--subset every:K needs a whole K ≥ 1, got `{k}`"))?;
        return Ok((0..n).step_by(k).collect());
    }
    let want: usize = spec.parse().with_context(|| format!("--subset is `320`, `all` or `every:K`, got `{spec}`"))?;
    let steps = captured.manifest.sample.iter().map(|s| s.step).max().unwrap_or(0) + 1;
    let lights = captured.manifest.sample.iter().map(|s| s.light).max().unwrap_or(0) + 1;
    let regular = !captured.manifest.data.contains_key(crate::capture::import::IMPORTED_FROM)
        && steps as usize * lights as usize == n
        && captured.manifest.sample.iter().enumerate().all(|(i, s)| (s.step * lights + s.light) as usize == i)
        && lights % 2 == 0;
    if !regular {
        bail!("--subset {want} needs the rig's plan of turntable steps × lights, which this dataset does not have; use --subset every:4 or --subset all");
    }
    let sub = DirectionSet::nominal(steps, lights).regular_subset();
    if sub.len() != want {
        bail!("this dataset's regular subset has {} samples, not {want}; use --subset {}", sub.len(), sub.len());
    }
    Ok(sub)
}

/// Runs `eval`; returns the report text (in the chosen format) and the chart's path.
pub fn eval(args: &EvalArgs) -> anyhow::Result<(String, PathBuf)> {
    let methods = recon::parse_list(&args.methods)?;
    let captured = Captured::open(&args.dataset)?;
    let sub = subset(&args.subset, &captured)?;
    let pixels = captured.object_pixels();
    if pixels.is_empty() {
        bail!("{}: the class mask marks no pixel as object", args.dataset.display());
    }
    tracing::info!("reading {} samples of {} pixels", captured.manifest.sample.len(), pixels.len());
    let stack = captured.stack(&pixels)?;
    let classes: Option<Vec<u8>> = captured.classes.as_ref().map(|c| pixels.iter().map(|&p| c[p]).collect());
    let progress = super::progress_bar(methods.len() as u64, "methods");
    let mut rows: Vec<Row> = Vec::new();
    for method in &methods {
        progress.set_message(method.name());
        let (errors, fallbacks, seconds) = match e_avg::pixel_errors(method.as_ref(), &stack, &sub) {
            // `all` on a calibrated or imported direction set: the lattice methods cannot
            // run, the others can; say so and go on. Asked for by name, it is an error.
            Err(e @ recon::ReconError::Irregular { .. }) if args.methods.trim() == "all" => {
                tracing::warn!("skipping {}: {e}", method.name());
                progress.inc(1);
                continue;
            }
            other => other?,
        };
        if fallbacks > 0 {
            tracing::debug!("{}: {fallbacks} pixels with invalid samples reconstructed on their own", method.name());
        }
        rows.extend(e_avg::rows(&method.name(), &errors, classes.as_deref(), seconds));
        progress.inc(1);
    }
    progress.finish_and_clear();
    let chart_path = args.chart.clone().unwrap_or_else(|| beside(&args.dataset, "-e_avg.png"));
    write_chart(&chart_path, &rows, sub.len(), captured.manifest.sample.len())?;
    let text = match args.format {
        Format::Table => table(&rows),
        Format::Json => serde_json::to_string_pretty(&rows)? + "\n",
        Format::Csv => {
            let mut s = String::from("method,class,e_avg,pixels,seconds\n");
            for r in &rows {
                s += &format!("{},{},{},{},{}\n", r.method, r.class, r.e_avg, r.pixels, r.seconds);
            }
            s
        }
    };
    Ok((text, chart_path))
}

/// `<dir><suffix>` beside `dir`.
pub fn beside(dir: &Path, suffix: &str) -> PathBuf {
    let name = dir.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_else(|| "dataset".into());
    dir.with_file_name(format!("{name}{suffix}"))
}

/// The report as a table: a row per method, a column per class, E_avg in percent.
pub fn table(rows: &[Row]) -> String {
    let (methods, classes) = methods_and_classes(rows);
    let mut s = format!("{:<10}", "method");
    for c in &classes {
        s += &format!(" {c:>10}");
    }
    s += &format!(" {:>9}\n", "seconds");
    for m in &methods {
        s += &format!("{m:<10}");
        for c in &classes {
            match rows.iter().find(|r| &r.method == m && &r.class == c) {
                Some(r) => s += &format!(" {:>9.3}%", r.e_avg * 100.0),
                None => s += &format!(" {:>10}", "-"),
            }
        }
        let secs = rows.iter().find(|r| &r.method == m).map(|r| r.seconds).unwrap_or(0.0);
        s += &format!(" {secs:>9.2}\n");
    }
    let pixels: Vec<String> =
        classes.iter().filter_map(|c| rows.iter().find(|r| &r.class == c).map(|r| format!("{c} {}", r.pixels))).collect();
    s += &format!("E_avg per pixel set (pixels: {})\n", pixels.join(", "));
    s
}

/// The methods and the classes of the report, each in order of first appearance.
fn methods_and_classes(rows: &[Row]) -> (Vec<String>, Vec<String>) {
    let mut methods: Vec<String> = Vec::new();
    let mut classes: Vec<String> = Vec::new();
    for r in rows {
        if !methods.contains(&r.method) {
            methods.push(r.method.clone());
        }
        if !classes.contains(&r.class) {
            classes.push(r.class.clone());
        }
    }
    (methods, classes)
}

fn write_chart(path: &Path, rows: &[Row], from: usize, of: usize) -> anyhow::Result<()> {
    let (methods, classes) = methods_and_classes(rows);
    let values: Vec<Vec<f64>> = methods
        .iter()
        .map(|m| classes.iter().map(|c| rows.iter().find(|r| &r.method == m && &r.class == c).map_or(f64::NAN, |r| r.e_avg)).collect())
        .collect();
    chart::grouped_bars(path, &format!("E_avg, {from} of {of} samples"), &methods, &classes, &values).map_err(anyhow::Error::msg)
}

#[derive(Debug, clap::Args)]
pub struct InspectArgs {
    pub dataset: PathBuf,
    /// A pixel to draw, as X,Y (repeat for more).
    #[arg(long = "pixel", required = true, value_parser = parse_pixel)]
    pub pixels: Vec<(usize, usize)>,
    /// Methods, comma-separated, or `all`.
    #[arg(long, default_value = "all")]
    pub methods: String,
    /// The samples to reconstruct from (as for eval).
    #[arg(long, default_value = "all")]
    pub subset: String,
    /// Draw luminance in false colour instead of the pixel's own colour.
    #[arg(long)]
    pub false_colour: bool,
    #[arg(long)]
    pub out: PathBuf,
}

fn parse_pixel(s: &str) -> Result<(usize, usize), String> {
    let (x, y) = s.split_once(',').ok_or_else(|| format!("a pixel is X,Y, got `{s}`"))?;
    let p = |v: &str| v.trim().parse::<usize>().map_err(|_| format!("a pixel is X,Y with whole numbers, got `{s}`"));
    Ok((p(x)?, p(y)?))
}

/// Runs `inspect`; returns the contact sheet's path.
pub fn inspect(args: &InspectArgs) -> anyhow::Result<PathBuf> {
    let methods = recon::parse_list(&args.methods)?;
    let captured = Captured::open(&args.dataset)?;
    for &(x, y) in &args.pixels {
        if x >= captured.width || y >= captured.height {
            bail!("--pixel {x},{y} is outside the {}×{} image", captured.width, captured.height);
        }
    }
    let sub = subset(&args.subset, &captured)?;
    let pixels: Vec<usize> = args.pixels.iter().map(|&(x, y)| y * captured.width + x).collect();
    let stack = captured.stack(&pixels)?.select(&sub);
    let palette = if args.false_colour { inspect::Palette::FalseColour } else { inspect::Palette::Colour };
    let disks = inspect::disks(&methods, &stack, palette)?;
    let names: Vec<String> = methods.iter().map(|m| m.name()).collect();
    inspect::write(&args.out, &args.pixels, &names, &disks).map_err(anyhow::Error::msg)
}
