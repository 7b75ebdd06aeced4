//! `afm relight`: renders a result's recovered materials under another environment at the
//! camera and poses of a views file (`shared/spec/formats.md`, Result section).

use std::path::{Path, PathBuf};

use afm_core::capture::Capture;
use afm_core::integral::Lighting;
use afm_core::io::{safe_join, write_exr_rgb, write_png_gray8, RgbImage};
use afm_core::mesh::Mesh;
use afm_core::relight::Relightable;
use afm_core::render::RenderedImage;
use afm_core::result::{read_result, MaterialMaps, ResultFile};
use anyhow::{bail, Context};

use super::{backend, load_env, progress, Stages};

/// Arguments of `afm relight`.
#[derive(clap::Args, Debug)]
pub struct RelightArgs {
    /// Result folder (or its result.json).
    pub result: PathBuf,
    /// Environment: an equirect EXR/HDR file or step[:contrast], sky, studio, room, constant[:v].
    #[arg(long)]
    pub env: String,
    /// Multiplies the environment's radiance.
    #[arg(long, default_value_t = 1.0)]
    pub env_scale: f32,
    /// An afm-capture/1 file: its camera and per-frame object_to_world say what to render,
    /// its frames' file_path name the EXR images written under --out.
    #[arg(long)]
    pub views: PathBuf,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Mesh to use instead of the one of the result's capture.
    #[arg(long)]
    pub mesh: Option<PathBuf>,
    /// Cube-map texels per edge (a power of two).
    #[arg(long, default_value_t = 128)]
    pub env_n: usize,
    /// Samples per pixel axis (odd).
    #[arg(long, default_value_t = 3)]
    pub spp: u32,
    /// Trace backend: auto, cpu or gpu.
    #[arg(long, default_value = "auto")]
    pub backend: String,
}

/// A result read from disk with the capture it came from (where that could be read).
pub struct OpenedResult {
    pub dir: PathBuf,
    pub file: ResultFile,
    pub maps: MaterialMaps,
    pub capture: Option<Capture>,
    /// Why the capture could not be read, if it could not.
    pub capture_error: Option<String>,
}

/// Reads a result and, best effort, its capture (`result.json`'s `capture`, relative to
/// the result folder).
pub fn open_result(path: &Path) -> anyhow::Result<OpenedResult> {
    let (dir, file, maps) =
        read_result(path).with_context(|| format!("cannot read the result {}", path.display()))?;
    let cap_path = dir.join(&file.capture);
    let (capture, capture_error) = match Capture::load(&cap_path) {
        Ok(c) => (Some(c), None),
        Err(e) => (None, Some(e.to_string())),
    };
    Ok(OpenedResult {
        dir,
        file,
        maps,
        capture,
        capture_error,
    })
}

impl OpenedResult {
    /// The result's lighting (its horizontal cube cross), if it can be read.
    pub fn lighting(&self) -> Option<afm_core::cubemap::CubeMap> {
        let img = afm_core::io::read_rgb_f32(&self.dir.join(&self.file.lighting_cube)).ok()?;
        let px: Vec<glam::Vec3> = img
            .data
            .iter()
            .map(|v| glam::Vec3::from_array(*v))
            .collect();
        afm_core::cubemap::CubeMap::from_horizontal_cross(
            img.width as usize,
            img.height as usize,
            &px,
        )
    }

    /// The mesh: `override_path` if given, else the capture's.
    pub fn mesh(&self, override_path: Option<&Path>) -> anyhow::Result<Mesh> {
        if let Some(p) = override_path {
            return Mesh::load(p).with_context(|| format!("cannot read --mesh {}", p.display()));
        }
        let Some(cap) = &self.capture else {
            bail!(
                "the result {} names the capture {:?}, which cannot be read ({}); pass --mesh PATH",
                self.dir.display(),
                self.file.capture,
                self.capture_error.as_deref().unwrap_or("unknown error")
            );
        };
        let p = cap.mesh_path();
        Mesh::load(&p).with_context(|| {
            format!(
                "cannot read the mesh of the capture of {} (or pass --mesh PATH)",
                self.dir.display()
            )
        })
    }

    /// The BRDFs on the mesh's points.
    pub fn relightable(&self, override_mesh: Option<&Path>) -> anyhow::Result<Relightable> {
        let mesh = self.mesh(override_mesh)?;
        Relightable::from_maps(mesh, &self.maps)
            .with_context(|| format!("the maps of {} do not fit the mesh", self.dir.display()))
    }
}

/// Writes a relit image at `path` (EXR) and its mask beside it (`<stem>_mask.png`).
pub fn write_view(path: &Path, img: &RenderedImage) -> anyhow::Result<PathBuf> {
    let rgb = RgbImage {
        width: img.width,
        height: img.height,
        data: img.radiance.iter().map(|r| r.to_array()).collect(),
    };
    write_exr_rgb(path, &rgb)?;
    let mask_path = mask_path_of(path);
    let mask: Vec<u8> = img.mask.iter().map(|&m| if m { 255 } else { 0 }).collect();
    write_png_gray8(&mask_path, img.width, img.height, &mask)?;
    Ok(mask_path)
}

/// `<dir>/<stem>_mask.png` for an image `<dir>/<stem>.exr`.
pub fn mask_path_of(image: &Path) -> PathBuf {
    let stem = image
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    image.with_file_name(format!("{stem}_mask.png"))
}

/// Runs `afm relight`.
pub fn run(a: RelightArgs) -> anyhow::Result<()> {
    let trace = backend(&a.backend)?;
    if a.spp == 0 || a.spp.is_multiple_of(2) {
        bail!(
            "--spp {} must be odd (one sample at the pixel centre)",
            a.spp
        );
    }
    let mut stages = Stages::default();
    stages.start("load");
    let views = Capture::load(&a.views)
        .with_context(|| format!("cannot read the views file {}", a.views.display()))?;
    // Check every output path before rendering anything.
    let targets = views
        .frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let p = safe_join(&a.out, &f.file_path).with_context(|| {
                format!("{}: frames[{i}].file_path", a.views.display())
            })?;
            let is_exr = p
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("exr"));
            if !is_exr {
                bail!(
                    "{}: frames[{i}].file_path {:?} must name an .exr image (relit images are linear EXR)",
                    a.views.display(),
                    f.file_path
                );
            }
            Ok(p)
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let opened = open_result(&a.result)?;
    let model = opened.relightable(a.mesh.as_deref())?;
    stages.start("environment");
    let (env_spec, cube) = load_env(&a.env, a.env_n, a.env_scale)?;
    let lighting = Lighting::new(cube);

    stages.start("render");
    let bar = progress(targets.len(), "relight");
    let mut pixels = 0usize;
    for (i, (frame, target)) in views.frames.iter().zip(&targets).enumerate() {
        let img = model
            .render(
                &lighting,
                trace.as_ref(),
                &views.camera,
                frame.object_to_world,
                a.spp,
            )
            .with_context(|| format!("rendering view {i} failed"))?;
        pixels += img.mask.iter().filter(|m| **m).count();
        write_view(target, &img)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    let valid = model
        .material_of_point
        .iter()
        .filter(|&&m| m != u32::MAX)
        .count();
    println!(
        "relit {} under {} x{} ({}-texel cube map): {} views of {}x{} into {}, {} object pixels, \
         {} of {} points with a material, backend {}",
        opened.dir.display(),
        env_spec.label(),
        a.env_scale,
        a.env_n,
        targets.len(),
        views.camera.width,
        views.camera.height,
        a.out.display(),
        pixels,
        valid,
        model.points.len(),
        trace.name()
    );
    println!("seconds: {}", stages.summary());
    Ok(())
}
