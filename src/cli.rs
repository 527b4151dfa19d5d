//! Command-line interface: argument parsing, file access and exit codes.
//!
//! Exit codes: 0 success, 1 internal failure, 2 bad usage or bad input (a file that does
//! not parse, an unknown template or scheme).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, bail};
use clap::{Parser, Subcommand};
use facefit_core::error::ImportLimits;
use facefit_core::expressions::{self, ExpressionOptions, ShapeNames};
use facefit_core::gltf::{GlbOptions, LandmarkSet, MorphAnimation, write_glb};
use facefit_core::template::{self, Template, ict};
use facefit_core::{ase, deform, gltf, landmarks, obj};

/// Largest edit document accepted.
const EDIT_MAX_BYTES: u64 = 1 << 20;

use crate::dto;

#[derive(Parser)]
#[command(
    name = "facefit",
    version,
    about = "Photos of a person to a personalised, animatable 3D head (glTF)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the HTTP fitting service (on SQLite + local files in --data by default).
    Serve {
        /// Data directory: database, photos and results (created if missing).
        #[arg(long)]
        data: Option<PathBuf>,
        /// Address to listen on, e.g. 127.0.0.1:8080 (port 0 picks a free port).
        #[arg(long)]
        listen: Option<std::net::SocketAddr>,
        /// Configuration file (TOML); default DATA/facefit.toml when it exists.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Fits run at once (default: one per CPU core).
        #[arg(long)]
        workers: Option<usize>,
    },
    /// Exit 0 if the local service is ready (`GET /readyz`), 1 if not: a container
    /// health check. The address comes from the configuration, as for `serve`.
    Healthcheck {
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        listen: Option<std::net::SocketAddr>,
    },
    /// Manage the service's API keys.
    #[command(subcommand)]
    Keys(KeysCommand),
    /// Work with head templates.
    #[command(subcommand)]
    Template(TemplateCommand),
    /// Print a JSON summary of a mesh file (.ase, .obj, .gltf, .glb).
    Inspect { file: PathBuf },
    /// Print a landmark scheme (facefit48 or ibug68) as JSON.
    Landmarks { scheme: String },
    /// Elastic editing: move landmarks of a template and write the deformed head as GLB.
    Deform {
        /// `{"template": "default", "scheme": …, "method": …, "displacements": {name: [dx, dy, dz]}}`
        edit: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Fit a head to photos: `REQUEST.json` names the photos (paths relative to it) and
    /// their landmarks; writes DIR/head.glb, DIR/texture.png (or .jpg), DIR/report.json.
    Fit {
        request: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Print the report as JSON on stdout (without it: a progress bar on a terminal,
        /// nothing otherwise).
        #[arg(long)]
        json: bool,
    },
    /// Write a generated sample subject (five rendered photos, `request.json` for `fit`,
    /// and the ground truth) into DIR.
    SampleSubject {
        #[arg(long)]
        out: PathBuf,
        /// ICT identity shape (0–99).
        #[arg(long, default_value_t = 0)]
        identity: usize,
        /// Multiplier of the identity shape.
        #[arg(long, default_value_t = 1.0)]
        gain: f64,
        /// `ibug68` or `facefit48`.
        #[arg(long, default_value = "ibug68")]
        scheme: String,
        /// Landmark noise, pixels (standard deviation per axis).
        #[arg(long, default_value_t = 1.0)]
        noise_px: f64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Add the six muscle-driven expressions and the transferred ARKit-style blendshapes
    /// to a head as glTF morph targets.
    Expressions {
        /// `default` (the built-in template) or a GLB of a head on the default template's
        /// mesh, as `facefit deform` writes it.
        input: String,
        #[arg(short, long)]
        output: PathBuf,
        /// Blendshape names: `template` (ICT: `mouthSmile_L`) or `arkit` (`mouthSmileLeft`).
        #[arg(long, default_value = "template")]
        names: String,
        /// Leave out the six muscle expressions.
        #[arg(long)]
        no_muscles: bool,
        /// Leave out the transferred blendshapes.
        #[arg(long)]
        no_blendshapes: bool,
        /// Leave out the animation clip that cycles the six expressions.
        #[arg(long)]
        no_animation: bool,
    },
}

#[derive(Subcommand)]
enum KeysCommand {
    /// Create an API key for a tenant and print it on stdout (it is shown only once).
    Create {
        #[arg(long)]
        data: PathBuf,
        #[arg(long)]
        tenant: String,
    },
}

#[derive(Subcommand)]
enum TemplateCommand {
    /// Write a template as GLB (neutral head with `_REGION` and landmark extras).
    Export {
        /// Template name (`default`).
        name: String,
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Rebuild the packed default template from the ICT FaceKit sources.
    BuildIct {
        /// Folder with generic_neutral_mesh.obj, ICTFaceModelMaterial.mtl and vertex_indices.json.
        #[arg(long)]
        source: PathBuf,
        /// Folder with shapes.json, expressions.f32 and identities.f32 (default: --source).
        #[arg(long)]
        shapes: Option<PathBuf>,
        /// Where to write ict-head.fftemplate and ict-shapes.ffshapes.
        #[arg(long)]
        out: PathBuf,
    },
}

/// An error caused by the user's input rather than by facefit.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub(crate) struct BadInput(pub(crate) String);

pub fn run() -> ExitCode {
    let cli = Cli::parse();
    match execute(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("facefit: {e:#}");
            if e.downcast_ref::<BadInput>().is_some() {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

fn execute(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Serve {
            data,
            listen,
            config,
            workers,
        } => {
            let config = crate::config::Config::load(crate::config::Overrides {
                config,
                data,
                listen,
                workers,
            })
            .map_err(|e| BadInput(format!("{e:#}")))?;
            crate::serve::command(config)
        }
        Command::Healthcheck { config, listen } => {
            let config = crate::config::Config::load(crate::config::Overrides {
                config,
                listen,
                ..Default::default()
            })
            .map_err(|e| BadInput(format!("{e:#}")))?;
            crate::serve::healthcheck(config.listen)
        }
        Command::Keys(KeysCommand::Create { data, tenant }) => {
            crate::serve::create_key(&data, &tenant)
        }
        Command::Template(TemplateCommand::Export { name, output }) => {
            let template = load_template(&name)?;
            let glb = template_glb(&template)?;
            write(&output, &glb)
        }
        Command::Template(TemplateCommand::BuildIct {
            source,
            shapes,
            out,
        }) => build_ict(&source, shapes.as_deref().unwrap_or(&source), &out),
        Command::Inspect { file } => {
            let summary = inspect(&file)?;
            print_json(&summary)
        }
        Command::Deform { edit, output } => {
            let bytes = read_input(&edit, EDIT_MAX_BYTES)?;
            let edit_doc: dto::Edit = serde_json::from_slice(&bytes)
                .map_err(|e| BadInput(format!("{}: {e}", edit.display())))?;
            let glb = deform_glb(&edit_doc).map_err(|e| match e.downcast::<BadInput>() {
                Ok(bad) => BadInput(format!("{}: {}", edit.display(), bad.0)).into(),
                Err(e) => e,
            })?;
            write(&output, &glb)
        }
        Command::Fit { request, out, json } => crate::fit::command(&request, &out, json),
        Command::SampleSubject {
            out,
            identity,
            gain,
            scheme,
            noise_px,
            seed,
        } => {
            let spec = facefit_core::synth::SubjectSpec {
                identity,
                gain,
                scheme,
                noise_px,
                seed,
                ..facefit_core::synth::SubjectSpec::default()
            };
            crate::sample::write_sample(&out, &spec)
        }
        Command::Expressions {
            input,
            output,
            names,
            no_muscles,
            no_blendshapes,
            no_animation,
        } => {
            let names = ShapeNames::from_name(&names).ok_or_else(|| {
                BadInput(format!(
                    "--names: unknown naming {names:?}; known: template, arkit"
                ))
            })?;
            let options = ExpressionOptions {
                muscles: !no_muscles,
                blendshapes: !no_blendshapes,
                names,
            };
            let (template, weights) =
                deform::default_prepared().context("decoding the built-in template")?;
            let positions = if input == template::DEFAULT_TEMPLATE_NAME {
                template.mesh.positions.clone()
            } else {
                head_positions(template, Path::new(&input))?
            };
            let shapes = template::default_shapes(template).context("decoding the shapes")?;
            let targets = expressions::morph_targets(
                template,
                weights,
                shapes.set("expressions"),
                &positions,
                &options,
            )
            .map_err(|e| BadInput(format!("{input}: {e}")))?;
            let mut head = template.clone();
            head.mesh.positions = positions;
            if input != template::DEFAULT_TEMPLATE_NAME {
                head.mesh.recompute_normals();
            }
            head.mesh.morph_targets = targets;
            let clip = (!no_animation && options.muscles)
                .then(|| expressions::expression_cycle(&head.mesh));
            write(&output, &head_glb(&head, clip.as_ref())?)
        }
        Command::Landmarks { scheme } => {
            let s = landmarks::scheme(&scheme).ok_or_else(|| {
                BadInput(format!(
                    "unknown landmark scheme {scheme:?}; known: {}",
                    landmarks::SCHEMES.join(", ")
                ))
            })?;
            let template = load_template(template::DEFAULT_TEMPLATE_NAME)?;
            print_json(&dto::Scheme::new(&s, &template))
        }
    }
}

fn load_template(name: &str) -> anyhow::Result<Template> {
    check_template_name(name)?;
    template::default_template().context("decoding the built-in template")
}

fn check_template_name(name: &str) -> anyhow::Result<()> {
    if name != template::DEFAULT_TEMPLATE_NAME {
        bail!(BadInput(format!(
            "unknown template {name:?}; known: {}",
            template::DEFAULT_TEMPLATE_NAME
        )));
    }
    Ok(())
}

/// The positions of a head GLB on the default template's mesh: same render vertices and
/// triangles, in the same order (as `facefit deform` and `facefit expressions` write).
fn head_positions(template: &Template, path: &Path) -> anyhow::Result<Vec<nalgebra::Point3<f64>>> {
    let limits = ImportLimits::default();
    let bytes = read_input(path, limits.max_bytes)?;
    let imported = gltf::import_gltf(&bytes, &limits)
        .map_err(|e| BadInput(format!("{}: {e}", path.display())))?;
    let (mesh, expected) = (&imported.mesh, &template.mesh);
    if mesh.vertex_count() != expected.vertex_count() || mesh.triangles != expected.triangles {
        bail!(BadInput(format!(
            "{}: not a head on the default template's mesh ({} vertices and {} triangles; \
             the template has {} and {})",
            path.display(),
            mesh.vertex_count(),
            mesh.triangles.len(),
            expected.vertex_count(),
            expected.triangles.len()
        )));
    }
    let mut positions = expected.positions.clone();
    for (v, &p) in expected.vertex_position.iter().enumerate() {
        positions[p as usize] = mesh.vertex(v as u32);
    }
    Ok(positions)
}

/// The GLB of an elastic edit of the built-in template (`facefit deform`, `POST
/// /v1/deform`); input errors are [`BadInput`] naming the field.
pub(crate) fn deform_glb(edit: &dto::Edit) -> anyhow::Result<Vec<u8>> {
    check_template_name(&edit.template)?;
    let (template, weights) =
        deform::default_prepared().context("decoding the built-in template")?;
    let method = deform::Method::from_name(&edit.method).ok_or_else(|| {
        BadInput(format!(
            "method: unknown method {:?}; known: regionwise, multilevel, global",
            edit.method
        ))
    })?;
    let displacements: Vec<(&str, nalgebra::Vector3<f64>)> = edit
        .displacements
        .iter()
        .map(|(name, d)| (name.as_str(), nalgebra::Vector3::from(*d)))
        .collect();
    let config = deform::DeformConfig {
        method,
        ..deform::DeformConfig::default()
    };
    let result = deform::deform(template, weights, &edit.scheme, &displacements, &config)
        .map_err(|e| BadInput(format!("displacements: {e}")))?;
    let mut deformed = template.clone();
    deformed.mesh.positions = result.positions;
    deformed.mesh.recompute_normals();
    template_glb(&deformed)
}

/// The GLB of a neutral template: its mesh, `_REGION`, and the landmarks of every scheme.
pub fn template_glb(template: &Template) -> anyhow::Result<Vec<u8>> {
    head_glb(template, None)
}

/// The GLB of a head on a template's mesh, with an optional morph-weights clip.
fn head_glb(template: &Template, animation: Option<&MorphAnimation>) -> anyhow::Result<Vec<u8>> {
    let regions = template.region_ids();
    let sets: Vec<LandmarkSet> = template
        .schemes
        .iter()
        .map(|s| LandmarkSet {
            scheme: s.scheme.name,
            points: template
                .landmark_positions(s.scheme.name)
                .unwrap_or_default()
                .into_iter()
                .map(|(n, p)| (n, [p.x, p.y, p.z]))
                .collect(),
        })
        .collect();
    let options = GlbOptions {
        regions: Some(&regions),
        landmarks: &sets,
        node_name: &template.name,
        animation,
        ..GlbOptions::default()
    };
    write_glb(&template.mesh, &options).context("writing the GLB")
}

fn inspect(path: &Path) -> anyhow::Result<dto::Inspect> {
    let limits = ImportLimits::default();
    let bytes = read_input(path, limits.max_bytes)?;
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let bad = |e: facefit_core::ImportError| BadInput(format!("{}: {e}", path.display()));
    let (format, imported) = if bytes.starts_with(b"glTF") || ext == "glb" || ext == "gltf" {
        ("glTF", gltf::import_gltf(&bytes, &limits).map_err(bad)?)
    } else if ext == "obj" {
        ("OBJ", obj::import_obj(&bytes, &limits).map_err(bad)?)
    } else if ext == "ase" || looks_like_ase(&bytes) {
        ("ASE", ase::import_ase(&bytes, &limits).map_err(bad)?)
    } else {
        bail!(BadInput(format!(
            "{}: unknown mesh format (expected .ase, .obj, .gltf or .glb)",
            path.display()
        )));
    };
    Ok(dto::Inspect::new(format, &imported))
}

fn looks_like_ase(bytes: &[u8]) -> bool {
    let head: Vec<u8> = bytes
        .iter()
        .take(256)
        .copied()
        .filter(|b| *b != 0)
        .collect();
    head.windows(19).any(|w| w == b"*3DSMAX_ASCIIEXPORT")
}

fn build_ict(source: &Path, shapes: &Path, out: &Path) -> anyhow::Result<()> {
    let read = |dir: &Path, name: &str| {
        std::fs::read(dir.join(name))
            .map_err(|e| BadInput(format!("reading {}: {e}", dir.join(name).display())))
    };
    let obj = read(source, "generic_neutral_mesh.obj")?;
    let mtl = read(source, "ICTFaceModelMaterial.mtl")?;
    let vertex_indices_json = read(source, "vertex_indices.json")?;
    let template = ict::build_template(&ict::IctSource {
        obj: &obj,
        mtl: &mtl,
        vertex_indices_json: &vertex_indices_json,
    })
    .map_err(|e| BadInput(e.to_string()))?;
    let packed = template::pack::encode_template(&template);
    let shapes = ict::build_shapes(
        &read(shapes, "shapes.json")?,
        &read(shapes, "expressions.f32")?,
        &read(shapes, "identities.f32")?,
    )
    .map_err(|e| BadInput(e.to_string()))?;
    std::fs::create_dir_all(out)?;
    write(&out.join("ict-head.fftemplate"), &packed)?;
    write(&out.join("ict-shapes.ffshapes"), &shapes)?;
    eprintln!(
        "template: {} positions, {} vertices, {} triangles, {} bytes; shapes: {} bytes",
        template.mesh.positions.len(),
        template.mesh.vertex_count(),
        template.mesh.triangles.len(),
        packed.len(),
        shapes.len()
    );
    Ok(())
}

/// Reads a user-supplied input file, refusing anything that is not a regular file or is
/// larger than `max_bytes` before reading it.
pub(crate) fn read_input(path: &Path, max_bytes: u64) -> anyhow::Result<Vec<u8>> {
    use std::io::Read;
    let bad = |what: String| BadInput(format!("{}: {what}", path.display()));
    let file = std::fs::File::open(path).map_err(|e| bad(format!("cannot open: {e}")))?;
    let meta = file.metadata().map_err(|e| bad(e.to_string()))?;
    if !meta.is_file() {
        bail!(bad("not a regular file".into()));
    }
    if meta.len() > max_bytes {
        bail!(bad(format!(
            "{} bytes exceeds the limit of {max_bytes}",
            meta.len()
        )));
    }
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    file.take(max_bytes + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| bad(e.to_string()))?;
    if bytes.len() as u64 > max_bytes {
        bail!(bad(format!("more than {max_bytes} bytes")));
    }
    Ok(bytes)
}

/// Prints pretty JSON on stdout; a reader that closed the pipe early (`| head`) is not
/// an error.
fn print_json(value: &impl serde::Serialize) -> anyhow::Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let result = serde_json::to_writer_pretty(&mut out, value)
        .map_err(std::io::Error::from)
        .and_then(|()| writeln!(out))
        .and_then(|()| out.flush());
    match result {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
        _ => Ok(()),
    }
}

pub(crate) fn write(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}
