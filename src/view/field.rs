//! The field viewer's pages: the page and its script, the field's textures
//! ([`super::gpu`]), and per lighting the cut coefficients the shader multiplies with and
//! the specular lobes' values it adds (`lighting`) or, for a browser without WebGL2, the
//! frame relit here (`frame.png`).
//!
//! A lighting is asked for in `relight --light`'s words (`dir:THETA:PHI`,
//! `sliver:AZIMUTH:WIDTH`), except that an environment map is named by its file name
//! in the folder given at start (`env:NAME.exr:ROTATION`): the page cannot name a path.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::{Query, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use reflectrig_core::image_io::{display_bytes, preview_white};
use reflectrig_core::lighting::{EnvMap, EnvMapError, Lighting};
use reflectrig_core::sphere::LatLong;
use serde::Deserialize;

use super::gpu::{slot_values, GpuError, GpuField, LAYER_WIDTH, LOBE_WIDTH};
use super::{embedded, png, refusal};
use crate::field::file::{FieldError, Reader};
use crate::field::mapped::MappedField;
use crate::jobs::relight::DEFAULT_CUT;
use crate::relight::cut::Kept;
use crate::relight::mapped::relight_mapped;
use crate::relight::{project_field, LightSpec};
use crate::wavelet::Kernel;

/// Texels per row of the lighting's texture.
pub const LIGHTING_WIDTH: usize = 256;

#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    /// The field file cannot be read or is not whole.
    #[error(transparent)]
    Field(#[from] FieldError),
    /// The field's tiles do not fit the viewer's textures.
    #[error("{path}: {source}")]
    Gpu { path: PathBuf, source: GpuError },
    /// The header names a basis this build does not know.
    #[error("{path}: {why}")]
    Basis { path: PathBuf, why: String },
    /// The environment maps' folder cannot be listed.
    #[error("cannot list the environment maps in {path}: {source}")]
    EnvFolder { path: PathBuf, source: std::io::Error },
    /// The folder holds no `.exr` file.
    #[error("{0} holds no .exr environment map")]
    NoEnvMaps(PathBuf),
    /// A map in the folder cannot be used.
    #[error(transparent)]
    Env(#[from] EnvMapError),
}

/// Everything the field viewer serves, made once at start.
#[derive(Clone)]
pub struct FieldPages(Arc<Inner>);

struct Inner {
    field: MappedField,
    kernel: Kernel,
    grid: LatLong,
    pixels: Bytes,
    coefficients: Bytes,
    /// Per slot of the lobes' texture, the positions of its pixel's lobes in the field's.
    lobe_slots: Vec<std::ops::Range<usize>>,
    meta: serde_json::Value,
    env: Vec<(String, Arc<EnvMap>)>,
}

impl FieldPages {
    /// Maps the field, lays its textures out and reads every `.exr` map in `env_folder`.
    pub fn open(path: &Path, env_folder: Option<&Path>) -> Result<FieldPages, ViewError> {
        let field = MappedField::open(Reader::open(path)?)?;
        let h = field.header.clone();
        let kernel = h.basis.parse::<Kernel>().map_err(|e| ViewError::Basis { path: path.to_path_buf(), why: e.to_string() })?;
        let gpu = GpuField::of(&field).map_err(|source| ViewError::Gpu { path: path.to_path_buf(), source })?;
        let env = match env_folder {
            Some(dir) => env_maps(dir)?,
            None => Vec::new(),
        };
        let indices = h.indices();
        let meta = serde_json::json!({
            "width": h.width,
            "height": h.height,
            "basis": h.basis,
            "method": h.method,
            "rule": h.rule,
            "value": h.value,
            "precision": h.precision,
            "coefficients": gpu.count,
            "texture": { "width": LAYER_WIDTH, "rows": gpu.rows, "layers": gpu.layers },
            "lighting": { "indices": indices, "width": LIGHTING_WIDTH, "rows": indices.div_ceil(LIGHTING_WIDTH) },
            "env_maps": env.iter().map(|(name, _)| name).collect::<Vec<_>>(),
            "cut": DEFAULT_CUT,
            "lobes": { "count": field.lobes.len(), "pixels": gpu.lobe_slots.len(), "width": LOBE_WIDTH, "rows": gpu.lobe_rows() },
        });
        let grid = LatLong { cols: h.grid_cols, rows: h.grid_rows };
        let (pixels, coefficients) = (gpu.pixels.into(), gpu.coefficients.into());
        Ok(FieldPages(Arc::new(Inner { field, kernel, grid, pixels, coefficients, lobe_slots: gpu.lobe_slots, meta, env })))
    }

    pub fn router(self) -> Router {
        Router::new()
            .route("/", get(|| async { embedded("text/html; charset=utf-8", include_str!("static/viewer.html")) }))
            .route("/viewer.js", get(|| async { embedded("text/javascript; charset=utf-8", include_str!("static/viewer.js")) }))
            .route("/field.json", get(|State(p): State<FieldPages>| async move { Json(p.0.meta.clone()) }))
            .route("/pixels.bin", get(|State(p): State<FieldPages>| async move { binary(p.0.pixels.clone()) }))
            .route("/coefficients.bin", get(|State(p): State<FieldPages>| async move { binary(p.0.coefficients.clone()) }))
            .route("/lighting", get(lighting))
            .route("/frame.png", get(frame))
            .with_state(self)
    }

    /// The lighting `spec` names.
    fn lighting(&self, spec: &str) -> Result<Lighting, String> {
        match spec.parse::<LightSpec>().map_err(|e| e.to_string())? {
            // The page names a map, never a path: only the maps `view` was started with.
            LightSpec::Env { path, rotation_deg } => {
                let name = path.to_string_lossy();
                let map = self.0.env.iter().find(|(n, _)| *n == name).map(|(_, m)| m.clone());
                let map = map.ok_or_else(|| format!("`{name}` is none of the environment maps `view` was started with ({})", self.names()))?;
                Ok(Lighting::Env { map, rotation_deg })
            }
            s @ (LightSpec::Directional { .. } | LightSpec::Sliver { .. }) => Ok(s.lightings().map_err(|e| e.to_string())?.remove(0)),
            _ => Err(format!("`{spec}`: the viewer takes dir:THETA:PHI, sliver:AZIMUTH:WIDTH or env:NAME:ROTATION")),
        }
    }

    fn names(&self) -> String {
        if self.0.env.is_empty() {
            "none: start it with --env-maps FOLDER".into()
        } else {
            self.0.env.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>().join(", ")
        }
    }

    /// The lighting `spec` names, and it projected and cut against the field.
    fn kept(&self, spec: &str, error: f64) -> Result<(Lighting, Kept), String> {
        let lighting = self.lighting(spec)?;
        let i = &self.0;
        let light = project_field(i.kernel, i.field.header.lattice.as_ref(), &i.grid, &lighting.on_grid(&i.grid));
        // The page relights with these coefficients in f32: one f32 cannot hold would
        // relight to NaN.
        if light.iter().flatten().any(|v| !v.is_finite()) {
            return Err(format!("`{spec}`: the lighting is too bright for f32 (3.4e38) once integrated over the grid; scale it down"));
        }
        let kept = i.field.cut(&light, error);
        Ok((lighting, kept))
    }

    /// The `lighting` answer's body (see [`lighting`]) and the cut it holds.
    fn lighting_body(&self, spec: &str, error: f64) -> Result<(Kept, Vec<u8>), String> {
        let (lighting, kept) = self.kept(spec, error)?;
        let i = &self.0;
        let slots = slot_values(&i.lobe_slots, &crate::relight::lobe_values(&i.field.lobes, &lighting, &i.grid));
        let mut body = Vec::with_capacity(8 + 16 * kept.coefficients.len() + 12 * slots.len());
        body.extend_from_slice(&(kept.coefficients.len() as u32).to_le_bytes());
        for (index, rgb) in &kept.coefficients {
            body.extend_from_slice(&u32::from(*index).to_le_bytes());
            for v in rgb {
                body.extend_from_slice(&v.to_le_bytes());
            }
        }
        body.extend_from_slice(&(slots.len() as u32).to_le_bytes());
        for v in slots.iter().flatten() {
            body.extend_from_slice(&v.to_le_bytes());
        }
        Ok((kept, body))
    }
}

/// Every `.exr` file in `dir`, by file name, sorted.
fn env_maps(dir: &Path) -> Result<Vec<(String, Arc<EnvMap>)>, ViewError> {
    let listing = std::fs::read_dir(dir).map_err(|source| ViewError::EnvFolder { path: dir.to_path_buf(), source })?;
    let mut paths: Vec<PathBuf> =
        listing.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("exr"))).collect();
    paths.sort();
    if paths.is_empty() {
        return Err(ViewError::NoEnvMaps(dir.to_path_buf()));
    }
    paths
        .iter()
        .map(|p| {
            let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            Ok((name, Arc::new(EnvMap::read(p)?)))
        })
        .collect()
}

fn binary(bytes: Bytes) -> Response {
    ([(header::CONTENT_TYPE, "application/octet-stream"), (header::CACHE_CONTROL, "no-store")], bytes).into_response()
}

/// What `lighting` and `frame.png` take.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct LightQuery {
    light: String,
    /// The cut's estimated relative L2 error (`relight --cut`).
    cut: Option<f64>,
    /// `frame.png` only: a number that multiplies the linear values, or `auto` (the 99th
    /// percentile of the lit pixels white, as `relight`'s PNG frames).
    exposure: Option<String>,
    /// `frame.png` only: `srgb` (the default) or `linear`.
    display: Option<String>,
}

impl LightQuery {
    fn cut(&self) -> Result<f64, String> {
        match self.cut {
            None => Ok(DEFAULT_CUT),
            Some(e) if (0.0..1.0).contains(&e) => Ok(e),
            Some(e) => Err(format!("cut={e}: a fraction from 0 to below 1")),
        }
    }
}

/// The cut lighting, little-endian: a u32 count, then per kept coefficient its index (u32)
/// and RGB (f32); then a u32 count of the pixels with lobes, and each one's RGB (f32), by
/// slot: what its lobes add under the lighting. The estimate and counts in headers.
async fn lighting(State(pages): State<FieldPages>, Query(q): Query<LightQuery>) -> Response {
    let work = tokio::task::spawn_blocking(move || pages.lighting_body(&q.light, q.cut()?));
    match work.await {
        Ok(Ok((kept, body))) => (
            [
                (header::CONTENT_TYPE, "application/octet-stream".to_string()),
                (header::CACHE_CONTROL, "no-store".to_string()),
                (header::HeaderName::from_static("x-estimate"), kept.estimate.to_string()),
                (header::HeaderName::from_static("x-candidates"), kept.candidates.to_string()),
            ],
            body,
        )
            .into_response(),
        Ok(Err(why)) => refusal(StatusCode::BAD_REQUEST, why),
        Err(e) => refusal(StatusCode::INTERNAL_SERVER_ERROR, format!("the lighting failed: {e}")),
    }
}

/// A frame relit here, for a browser without WebGL2: the same cut, then the display
/// mapping the page's shader applies.
async fn frame(State(pages): State<FieldPages>, Query(q): Query<LightQuery>) -> Response {
    let work = tokio::task::spawn_blocking(move || {
        let srgb = match q.display.as_deref() {
            None | Some("srgb") => true,
            Some("linear") => false,
            Some(other) => return Err((StatusCode::BAD_REQUEST, format!("display={other}: `srgb` or `linear`"))),
        };
        let exposure = match q.exposure.as_deref() {
            None | Some("auto") => None,
            Some(e) => Some(
                e.parse::<f32>()
                    .ok()
                    .filter(|e| e.is_finite() && *e > 0.0)
                    .ok_or((StatusCode::BAD_REQUEST, format!("exposure={e}: `auto` or a positive number within f32's range (below 3.4e38)")))?,
            ),
        };
        let (lighting, kept) = pages.kept(&q.light, q.cut().map_err(|e| (StatusCode::BAD_REQUEST, e))?).map_err(|e| (StatusCode::BAD_REQUEST, e))?;
        let field = &pages.0.field;
        let mut image =
            relight_mapped(field, &kept.coefficients).map_err(|d| (StatusCode::INTERNAL_SERVER_ERROR, format!("tile {} of the field is damaged", d.tile)))?;
        crate::relight::add_lobes(&mut image, &field.lobes, &lighting, &pages.0.grid);
        crate::relight::check_relit(&image, field.header.width).map_err(|e| (StatusCode::BAD_REQUEST, e))?;
        let white = exposure.map_or_else(|| preview_white(&image), f32::recip);
        png(field.header.width, field.header.height, display_bytes(&image, white, srgb)).map_err(|e| (StatusCode::INTERNAL_SERVER_ERROR, e))
    });
    match work.await {
        Ok(Ok(response)) => response,
        Ok(Err((status, why))) => refusal(status, why),
        Err(e) => refusal(StatusCode::INTERNAL_SERVER_ERROR, format!("the frame failed: {e}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::file::{Header, Precision, Writer};
    use crate::field::Sparse;

    /// A 5 × 3 field of a few coefficients per pixel, and a folder with one map.
    fn pages(dir: &Path) -> FieldPages {
        let path = dir.join("f.field");
        let header = crate::view::gpu::tests::header(5, 3, Precision::F16);
        let pixels: Vec<Sparse> =
            (0..15).map(|p| Sparse { indices: vec![0, 1 + p as u16, 300], values: vec![1.0, 0.5, 0.25, 0.1 * p as f32, 0.0, 1.0, -0.2, 0.3, 0.4] }).collect();
        let mut w = Writer::create(&path, header).unwrap();
        w.tile(&pixels).unwrap();
        w.finish().unwrap();
        let maps = dir.join("maps");
        std::fs::create_dir_all(&maps).unwrap();
        reflectrig_core::image_io::write_exr(&maps.join("sky.exr"), 8, 4, &[[1.0, 2.0, 3.0]; 32]).unwrap();
        reflectrig_core::image_io::write_exr(&maps.join("blinding.exr"), 8, 4, &[[3e38; 3]; 32]).unwrap();
        std::fs::write(maps.join("notes.txt"), "not a map").unwrap();
        FieldPages::open(&path, Some(&maps)).unwrap()
    }

    #[test]
    fn lightings_are_relights_forms_and_maps_by_name_only() {
        let dir = tempfile::tempdir().unwrap();
        let pages = pages(dir.path());
        assert_eq!(pages.0.meta["env_maps"], serde_json::json!(["blinding.exr", "sky.exr"]));
        assert!(matches!(pages.lighting("dir:30:45"), Ok(Lighting::Directional { .. })));
        assert!(matches!(pages.lighting("sliver:10:20"), Ok(Lighting::Sliver { .. })));
        assert!(matches!(pages.lighting("env:sky.exr:90"), Ok(Lighting::Env { rotation_deg, .. }) if rotation_deg == 90.0));
        for (bad, says) in [
            ("env:../maps/sky.exr:0", "none of the environment maps"),
            ("env:/etc/passwd:0", "none of the environment maps"),
            ("env:notes.txt", "none of the environment maps"),
            ("env:sky.exr:nan", "rotation"),
            ("dir:100:0", "zenith angle"),
            ("sliver-anim:3:10", "the viewer takes"),
            ("", "the forms are"),
        ] {
            let e = pages.lighting(bad).err().unwrap_or_else(|| panic!("{bad} accepted"));
            assert!(e.contains(says), "{bad}: {e}");
        }
        // Every kept coefficient is one the field holds.
        let (_, kept) = pages.kept("env:sky.exr:0", 0.0).unwrap();
        assert!(!kept.coefficients.is_empty() && kept.coefficients.iter().all(|(i, _)| [0, 300].contains(i) || (1..=15).contains(i)));
    }

    /// A map near f32's largest value gave the page infinite coefficients, which it relit
    /// to NaN.
    #[test]
    fn a_lighting_too_bright_for_f32_is_refused_not_sent() {
        let dir = tempfile::tempdir().unwrap();
        let pages = pages(dir.path());
        let e = pages.kept("env:blinding.exr:0", 0.0).err().unwrap_or_else(|| panic!("a map of 3e38 was projected"));
        assert!(e.contains("too bright for f32"), "{e}");
        assert!(pages.kept("env:sky.exr:0", 0.0).is_ok());
    }

    /// The page once showed a field with lobes only by the server's frames; now the
    /// `lighting` answer carries what each pixel's lobes add, and the textures say which
    /// pixel takes which. Relit from them as the shader does, every pixel is the server's
    /// frame's, lobes included.
    #[test]
    fn the_lighting_carries_the_lobes_and_relights_as_the_servers_frame() {
        use crate::recon::lobe::{Lobe, Model, Rule};
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("lobed.field");
        let model = Model { view: [0.0, 0.0, 1.0], rule: Rule::DEFAULT };
        // Toward dir:30:45, where the test lights it.
        let centre = reflectrig_core::sphere::direction_from_theta_phi(30f64.to_radians(), 45f64.to_radians());
        let lobe = |alpha: f64, rgb: [f64; 3]| Lobe { centre, view: model.view, alpha, rgb };
        let header = Header { lobes: Some(model), ..crate::view::gpu::tests::header(5, 3, Precision::F16) };
        let pixels: Vec<Sparse> = (0..15).map(|p| Sparse { indices: vec![0, 1 + p as u16], values: vec![1.0, 0.5, 0.25, 0.1 * p as f32, 0.0, 1.0] }).collect();
        // Pixel 1 has two lobes, pixel 14 one; the others none.
        let lobes: Vec<Vec<Lobe>> = (0..15)
            .map(|p| match p {
                1 => vec![lobe(0.02, [2.0, 1.0, 0.5]), lobe(0.08, [0.5, 0.5, 3.0])],
                14 => vec![lobe(0.1, [4.0, 0.0, 1.0])],
                _ => vec![],
            })
            .collect();
        let mut w = Writer::create(&path, header).unwrap();
        let bytes = w.encoder().encode_with_lobes(&pixels, &lobes).unwrap();
        w.append(bytes).unwrap();
        w.finish().unwrap();
        let pages = FieldPages::open(&path, None).unwrap();
        assert_eq!(pages.0.meta["lobes"], serde_json::json!({ "count": 3, "pixels": 2, "width": LOBE_WIDTH, "rows": 1 }));
        let gpu = GpuField::of(&pages.0.field).unwrap();
        let slot = |p: usize| u32::from_le_bytes(gpu.pixels[16 * p + 12..16 * p + 16].try_into().unwrap());
        assert_eq!((0..15).map(slot).collect::<Vec<_>>(), [0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 2]);

        let (lighting, kept) = pages.kept("dir:30:45", 0.0).unwrap();
        let (_, body) = pages.lighting_body("dir:30:45", 0.0).unwrap();
        let word = |at: usize| u32::from_le_bytes(body[at..at + 4].try_into().unwrap());
        let float = |at: usize| f32::from_le_bytes(body[at..at + 4].try_into().unwrap());
        let n = word(0) as usize;
        let mut light = vec![[0f32; 3]; 16384];
        for k in 0..n {
            light[word(4 + 16 * k) as usize] = std::array::from_fn(|c| float(8 + 16 * k + 4 * c));
        }
        let after = 4 + 16 * n;
        assert_eq!((word(after), body.len()), (2, after + 4 + 2 * 12));
        let slots: Vec<[f32; 3]> = (0..2).map(|k| std::array::from_fn(|c| float(after + 4 + 12 * k + 4 * c))).collect();

        let mut frame = relight_mapped(&pages.0.field, &kept.coefficients).unwrap();
        let without = frame.clone();
        crate::relight::add_lobes(&mut frame, &pages.0.field.lobes, &lighting, &pages.0.grid);
        for (p, want) in frame.iter().enumerate() {
            let got = gpu.relight_pixel(p, &light, &slots);
            for c in 0..3 {
                // f16 coefficients against the pixel's scale, as the shader reads them.
                assert!((got[c] - want[c]).abs() <= 1e-3 * want[c].abs().max(1.0), "pixel {p} channel {c}: {} vs {}", got[c], want[c]);
            }
        }
        // The lobes matter here: lit at their centre, they add at least their peak.
        assert!(frame[1][2] - without[1][2] >= 3.0 && frame[14][0] - without[14][0] >= 4.0, "{:?} {:?}", frame[1], frame[14]);
    }

    #[test]
    fn a_folder_without_maps_or_a_missing_one_is_refused_at_start() {
        let dir = tempfile::tempdir().unwrap();
        let _ = pages(dir.path());
        let field = dir.path().join("f.field");
        let empty = dir.path().join("empty");
        std::fs::create_dir_all(&empty).unwrap();
        assert!(matches!(FieldPages::open(&field, Some(&empty)), Err(ViewError::NoEnvMaps(_))));
        let e = FieldPages::open(&field, Some(&dir.path().join("nowhere"))).err().unwrap().to_string();
        assert!(e.contains("cannot list the environment maps") && e.contains("nowhere"), "{e}");
        let e = FieldPages::open(&dir.path().join("nothing.field"), None).err().unwrap().to_string();
        assert!(e.contains("nothing.field"), "{e}");
    }
}
