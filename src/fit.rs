//! `facefit fit REQUEST.json --out DIR`: reads the request and its photos, runs the fit
//! (facefit_core::fit) and writes `head.glb`, `texture.png` (or `.jpg`), `report.json`
//! and `preview/*.jpg`.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use facefit_core::deform::Method;
use facefit_core::expressions::{ExpressionOptions, ShapeNames};
use facefit_core::fit::{self, Fit, FitOptions, FitView};
use facefit_core::landmarks::View;
use facefit_core::photo::{self, ManyError, Photo, PhotoLimits};
use facefit_core::texture::{TextureConfig, UvMode};
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Point2;

use crate::cli::{BadInput, read_input, write};
use crate::dto::{self, FitReport, FitRequest};

/// Largest request document accepted.
pub const REQUEST_MAX_BYTES: u64 = 4 << 20;

/// The request's options, checked and turned into the core's.
pub struct Options {
    pub fit: FitOptions,
    /// `png` or `jpeg`.
    pub texture_format: &'static str,
    pub previews: bool,
}

/// Checks a request's options; each error names the field.
pub fn options(request: &FitRequest) -> Result<Options, BadInput> {
    let o = &request.options;
    let method = Method::from_name(&o.method).ok_or_else(|| {
        BadInput(format!(
            "options.method: unknown method {:?}; known: regionwise, multilevel, global",
            o.method
        ))
    })?;
    let texture_format = match o.texture_format.as_str() {
        "png" => "png",
        "jpeg" | "jpg" => "jpeg",
        other => {
            return Err(BadInput(format!(
                "options.texture_format: {other:?}; known: png, jpeg"
            )));
        }
    };
    let uv = match o.uv_mode.as_str() {
        "template" => UvMode::Template,
        "cylindrical" => UvMode::Cylindrical,
        other => {
            return Err(BadInput(format!(
                "options.uv_mode: {other:?}; known: template, cylindrical"
            )));
        }
    };
    let texture = TextureConfig {
        uv,
        ..TextureConfig::with_size(o.texture_size)
    };
    texture
        .check()
        .map_err(|e| BadInput(format!("options.texture_size: {e}")))?;
    let names = ShapeNames::from_name(&o.blendshape_names).ok_or_else(|| {
        BadInput(format!(
            "options.blendshape_names: {:?}; known: template, arkit",
            o.blendshape_names
        ))
    })?;
    Ok(Options {
        fit: FitOptions {
            method,
            texture,
            expressions: ExpressionOptions {
                muscles: o.expressions,
                blendshapes: o.blendshapes,
                names,
            },
            animation: o.animation,
        },
        texture_format,
        previews: o.previews,
    })
}

/// One view of a request, checked, with its decoded photo.
pub struct InputView {
    pub view: View,
    pub photo: Photo,
    pub landmarks: Vec<(String, Point2<f64>)>,
    pub focal_px: Option<f64>,
    pub yaw_deg: Option<f64>,
}

/// A request's views with their decoded photos.
pub struct Input {
    pub views: Vec<InputView>,
}

/// Checks what can be checked of a request without its photos: the template, the scheme,
/// the views (known names, none twice, one to five) and their landmark names. Returns the
/// views; every error names the field (`views[i].name`).
pub fn check(request: &FitRequest) -> Result<Vec<View>, BadInput> {
    if request.template != facefit_core::template::DEFAULT_TEMPLATE_NAME {
        return Err(BadInput(format!(
            "template: unknown template {:?}; known: default",
            request.template
        )));
    }
    let Some(scheme) = facefit_core::landmarks::scheme(&request.scheme) else {
        return Err(BadInput(format!(
            "scheme: unknown landmark scheme {:?}; known: {}",
            request.scheme,
            facefit_core::landmarks::SCHEMES.join(", ")
        )));
    };
    if request.views.is_empty() || request.views.len() > View::ALL.len() {
        return Err(BadInput(format!(
            "views: {} views given; one to five are accepted",
            request.views.len()
        )));
    }
    let mut views: Vec<View> = Vec::with_capacity(request.views.len());
    for (i, v) in request.views.iter().enumerate() {
        let at = |field: &str| format!("views[{i}].{field}");
        let view = View::from_name(&v.name).ok_or_else(|| {
            BadInput(format!(
                "{}: unknown view {:?}; known: front, left_45, right_45, left_profile, right_profile",
                at("name"),
                v.name
            ))
        })?;
        if views.contains(&view) {
            return Err(BadInput(format!(
                "{}: view {:?} given twice",
                at("name"),
                v.name
            )));
        }
        if let Some(name) = v.landmarks.keys().find(|n| scheme.index_of(n).is_none()) {
            return Err(BadInput(format!(
                "{}: {name:?} is not a landmark of scheme {}",
                at("landmarks"),
                request.scheme
            )));
        }
        if let Some(f) = v.focal_px.filter(|f| !(f.is_finite() && *f > 0.0)) {
            return Err(BadInput(format!(
                "{}: {f} is not a positive focal length in pixels",
                at("focal_px")
            )));
        }
        views.push(view);
    }
    Ok(views)
}

/// Checks the request (as [`check`]) and decodes its photos ([`photo::decode_many`]:
/// read one after another, decoded in parallel within a memory bound); `photo(view index,
/// reference)` returns the photo's bytes. Every error names the view (`views[i]`) and
/// field, the first view at fault in the request's order.
pub fn input(
    request: &FitRequest,
    limits: &PhotoLimits,
    mut photo_bytes: impl FnMut(usize, &str) -> anyhow::Result<Vec<u8>>,
) -> anyhow::Result<Input> {
    let checked = check(request)?;
    let photos = photo::decode_many(request.views.len(), limits, |i| {
        photo_bytes(i, &request.views[i].photo)
    })
    .map_err(|e| match e {
        ManyError::Read { error, .. } => error,
        ManyError::Decode { at, error } => {
            let reference = &request.views[at].photo;
            BadInput(format!("views[{at}].photo ({reference}): {error}")).into()
        }
    })?;
    let views = request
        .views
        .iter()
        .zip(checked)
        .zip(photos)
        .map(|((v, view), decoded)| {
            let landmarks = v
                .landmarks
                .iter()
                .map(|(name, &[x, y])| (name.clone(), Point2::new(x, y)))
                .collect();
            let focal_px = v.focal_px.or_else(|| {
                decoded
                    .metadata
                    .focal_px(decoded.image.width(), decoded.image.height())
            });
            InputView {
                view,
                photo: decoded,
                landmarks,
                focal_px,
                yaw_deg: v.yaw_deg,
            }
        })
        .collect();
    Ok(Input { views })
}

/// What a fit wrote.
pub struct Written {
    pub report: FitReport,
}

/// Why [`run`] stopped without a result.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The client's input is at fault (the message names the field).
    #[error(transparent)]
    Input(#[from] BadInput),
    /// `progress` asked to stop.
    #[error("the fit was cancelled")]
    Cancelled,
    /// facefit or the machine is at fault.
    #[error(transparent)]
    Internal(#[from] anyhow::Error),
}

/// Runs the fit of `request` on `input` and writes its files into `out`. After each stage
/// `progress(stage, fraction)` is called; it returns `false` to cancel the fit.
pub fn run(
    request: &FitRequest,
    input: &Input,
    options: &Options,
    out: &Path,
    decode_s: f64,
    mut progress: impl FnMut(&str, f64) -> bool,
) -> Result<Written, RunError> {
    let started = Instant::now();
    let views: Vec<FitView> = input
        .views
        .iter()
        .map(|v| FitView {
            view: v.view,
            photo: &v.photo.image,
            landmarks: &v.landmarks,
            focal_px: v.focal_px,
            yaw_hint_deg: v.yaw_deg,
        })
        .collect();
    let result = fit::fit(&request.scheme, &views, &options.fit, |stage, fraction| {
        progress(stage.name(), fraction)
    });
    let fitted = match result {
        Ok(Some(f)) => f,
        Ok(None) => return Err(RunError::Cancelled),
        Err(e) if e.is_input_error() => return Err(BadInput(e.to_string()).into()),
        Err(e) => return Err(anyhow::Error::new(e).context("fitting").into()),
    };

    let glb_start = Instant::now();
    let jpeg = options.texture_format == "jpeg";
    let ext = if jpeg { "jpg" } else { "png" };
    // The texture is encoded while the GLB's geometry is laid out.
    let (glb, texture) = fitted
        .glb_encoding(
            || {
                let image = &fitted.texture.texture;
                if jpeg {
                    ("image/jpeg", photo::encode_jpeg(image, 90))
                } else {
                    ("image/png", photo::encode_png(image))
                }
            },
            options.fit.animation,
        )
        .context("writing the GLB")?;
    let glb_s = glb_start.elapsed().as_secs_f64();
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    write(&out.join("head.glb"), &glb)?;
    write(&out.join(format!("texture.{ext}")), &texture)?;

    let preview_start = Instant::now();
    if options.previews {
        if !progress("previews", 0.0) {
            return Err(RunError::Cancelled);
        }
        let preview_dir = out.join("preview");
        std::fs::create_dir_all(&preview_dir)
            .with_context(|| format!("creating {}", preview_dir.display()))?;
        let previews = fit::previews(&fitted, &views, |image| photo::encode_jpeg_srgb(&image, 85));
        for (name, jpeg) in previews {
            write(&preview_dir.join(format!("{name}.jpg")), &jpeg)?;
        }
    }
    let preview_s = preview_start.elapsed().as_secs_f64();

    let mut timings: BTreeMap<String, f64> = fitted
        .timings
        .iter()
        .map(|(s, t)| (s.name().to_string(), *t))
        .collect();
    timings.insert("decode".into(), decode_s);
    timings.insert("glb".into(), glb_s);
    timings.insert("previews".into(), preview_s);
    timings.insert("total".into(), decode_s + started.elapsed().as_secs_f64());
    let report = report(request, options, &fitted, timings);
    let json = serde_json::to_vec_pretty(&report).context("serialising the report")?;
    write(&out.join("report.json"), &json)?;
    Ok(Written { report })
}

/// The report of a finished fit.
fn report(
    request: &FitRequest,
    options: &Options,
    fitted: &Fit,
    timings_s: BTreeMap<String, f64>,
) -> FitReport {
    let binding = fitted
        .head
        .scheme(&fitted.scheme)
        .expect("the fit checked the scheme");
    let name = |i: usize| binding.scheme.landmarks[i].name.to_string();
    let r = &fitted.reconstruction;
    let cameras = r
        .views
        .iter()
        .map(|v| {
            let m = v.camera.rotation.matrix();
            dto::ReportCamera {
                view: v.view.name().to_string(),
                focal_px: v.camera.focal_px,
                rotation: std::array::from_fn(|k| m[(k / 3, k % 3)]),
                translation: v.camera.translation.into(),
                reprojection_rms_px: v.rms_px,
            }
        })
        .collect();
    let residuals_px = r
        .views
        .iter()
        .map(|v| {
            let per: BTreeMap<String, f64> =
                v.residuals.iter().map(|&(i, e)| (name(i), e)).collect();
            (v.view.name().to_string(), per)
        })
        .collect();
    let outliers = r
        .views
        .iter()
        .flat_map(|v| {
            v.outliers.iter().map(move |&(i, e)| dto::ReportOutlier {
                view: v.view.name().to_string(),
                landmark: binding.scheme.landmarks[i].name.to_string(),
                error_px: e,
            })
        })
        .collect();
    let mut warnings: Vec<String> = r.warnings.iter().map(ToString::to_string).collect();
    warnings.extend(fitted.texture.warnings.iter().map(ToString::to_string));
    let landmarks_3d = r
        .points
        .iter()
        .enumerate()
        .map(|(i, p)| (name(i), [p.x, p.y, p.z]))
        .collect();
    let levels = fitted.deformation.levels.as_ref().map(|l| {
        l.levels
            .iter()
            .map(|lv| lv.iter().map(|&i| name(i)).collect())
            .collect()
    });
    let provenance = &fitted.texture.provenance;
    FitReport {
        facefit_version: env!("CARGO_PKG_VERSION"),
        template: request.template.clone(),
        scheme: fitted.scheme.clone(),
        cameras,
        residuals_px,
        outliers,
        warnings,
        landmarks_3d,
        deformation: dto::ReportDeformation {
            method: options.fit.method.name(),
            levels,
            max_residual_m: fitted
                .deformation
                .residuals
                .iter()
                .copied()
                .fold(0.0, f64::max),
        },
        texture: dto::ReportTexture {
            size: options.fit.texture.size,
            format: options.texture_format.to_string(),
            uv_mode: request.options.uv_mode.clone(),
            view_share: provenance
                .views
                .iter()
                .map(|v| (v.name.clone(), v.share))
                .collect(),
            filled_share: provenance.filled_share,
            warnings: fitted
                .texture
                .warnings
                .iter()
                .map(ToString::to_string)
                .collect(),
        },
        morph_targets: fitted
            .head
            .mesh
            .morph_targets
            .iter()
            .map(|t| t.name.clone())
            .collect(),
        timings_s,
        peak_memory_bytes: peak_memory(),
        metadata: request.metadata.clone(),
    }
}

/// The process's peak resident set (VmHWM), bytes, where /proc says.
fn peak_memory() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// The steps the command's progress bar counts: the fit's stages, then the previews
/// (named as `run` reports them).
fn steps() -> impl Iterator<Item = &'static str> {
    fit::Stage::ALL.iter().map(|s| s.name()).chain(["previews"])
}

fn progress_bar() -> ProgressBar {
    let bar = ProgressBar::new(steps().count() as u64);
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{bar:25}] {pos}/{len} {msg} ({elapsed})")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    bar.set_message(steps().next().unwrap_or(""));
    bar.enable_steady_tick(std::time::Duration::from_millis(120));
    bar
}

/// `facefit fit REQUEST.json --out DIR`.
pub fn command(request_path: &Path, out: &Path, json: bool) -> anyhow::Result<()> {
    let bytes = read_input(request_path, REQUEST_MAX_BYTES)?;
    let request: FitRequest = serde_json::from_slice(&bytes)
        .map_err(|e| BadInput(format!("{}: {e}", request_path.display())))?;
    let options =
        options(&request).map_err(|e| BadInput(format!("{}: {}", request_path.display(), e.0)))?;
    let base = request_path.parent().unwrap_or(Path::new("."));
    let decode = Instant::now();
    let limits = PhotoLimits::default();
    let input = input(&request, &limits, |i, reference| {
        let path = base.join(reference);
        read_input(&path, limits.max_bytes as u64).with_context(|| format!("views[{i}].photo"))
    })?;
    let decode_s = decode.elapsed().as_secs_f64();
    // A progress bar on a terminal; quiet otherwise (`--json` prints only the report).
    let bar = (!json && std::io::stderr().is_terminal()).then(progress_bar);
    let written = run(
        &request,
        &input,
        &options,
        out,
        decode_s,
        |stage, fraction| {
            if let Some(bar) = &bar {
                if fraction < 1.0 {
                    bar.set_message(stage.to_string());
                } else {
                    bar.inc(1);
                    let next = steps().skip_while(|s| *s != stage).nth(1);
                    bar.set_message(next.unwrap_or(""));
                }
            }
            true
        },
    )
    .map_err(|e| match e {
        RunError::Input(bad) => anyhow::Error::new(bad),
        RunError::Cancelled => anyhow::anyhow!("the fit was cancelled"),
        RunError::Internal(e) => e,
    });
    if let Some(bar) = &bar {
        bar.finish_and_clear();
    }
    let written = written?;
    if json {
        println!(
            "{}",
            serde_json::to_string(&written.report).context("serialising the report")?
        );
    } else if bar.is_some() {
        eprintln!(
            "facefit: wrote {} (head.glb, texture.{}, report.json) in {:.2} s",
            out.display(),
            if options.texture_format == "jpeg" {
                "jpg"
            } else {
                "png"
            },
            written
                .report
                .timings_s
                .get("total")
                .copied()
                .unwrap_or(0.0)
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> (FitRequest, std::path::PathBuf) {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("api/examples/sample-subject");
        let request = serde_json::from_slice(&std::fs::read(dir.join("request.json")).unwrap());
        (request.unwrap(), dir)
    }

    #[test]
    fn the_first_view_at_fault_is_named() {
        let (request, dir) = sample();
        let limits = PhotoLimits::default();
        // View 1's photo is empty and view 2's cannot be read: view 1 is named, though
        // view 2 fails while view 1's photo is still to be decoded.
        let error = input(&request, &limits, |i, name| match i {
            1 => Ok(Vec::new()),
            2 => anyhow::bail!("views[2].photo: unreadable"),
            _ => Ok(std::fs::read(dir.join(name))?),
        })
        .err()
        .unwrap();
        let message = format!("{error:#}");
        assert!(message.starts_with("views[1].photo"), "{message}");
        assert!(error.downcast_ref::<BadInput>().is_some());
        // Only view 3 at fault: its read error, as it was given.
        let error = input(&request, &limits, |i, name| match i {
            3 => anyhow::bail!("views[3].photo: unreadable"),
            _ => Ok(std::fs::read(dir.join(name))?),
        })
        .err()
        .unwrap();
        assert_eq!(format!("{error:#}"), "views[3].photo: unreadable");
    }
}
