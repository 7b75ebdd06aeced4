//! `afm validate`: diagnostics against ground truth.
//!
//! * `afm validate oracle CAPTURE --truth DIR`: each reconstruction stage alone, with every
//!   other unknown set to the truth of a synthetic capture (`afm synth` writes it to
//!   `CAPTURE/truth`); prints a table of the stage's own errors.

use std::path::PathBuf;

use afm_core::cubemap::CubeMap;
use afm_core::io::read_rgb_f32;
use afm_core::recon::{oracle, Params, Solver};
use afm_core::result::read_result;
use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use glam::Vec3;

use super::reconstruct::{load_params, load_traces, Bars};

/// Arguments of `afm validate`.
#[derive(Args, Debug)]
pub struct ValidateArgs {
    #[command(subcommand)]
    pub what: ValidateCommand,
}

/// The validations.
#[derive(Subcommand, Debug)]
pub enum ValidateCommand {
    /// Every stage alone, given the truth for the other unknowns.
    Oracle(OracleArgs),
    /// A result's material errors against the truth, per distinct truth material.
    Materials(MaterialsArgs),
}

/// Arguments of `afm validate materials`.
#[derive(Args, Debug)]
pub struct MaterialsArgs {
    /// The result folder.
    pub result: PathBuf,
    /// The truth result folder.
    #[arg(long)]
    pub truth: PathBuf,
    /// Also write every texel's truth and result values here (CSV), to find where the
    /// errors are.
    #[arg(long)]
    pub texels_csv: Option<PathBuf>,
}

/// Arguments of `afm validate oracle`.
#[derive(Args, Debug)]
pub struct OracleArgs {
    /// The synthetic capture folder.
    pub capture: PathBuf,
    /// Its truth result folder (default CAPTURE/truth).
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Surface points: `WxH` (must match the truth's) or `vertices`.
    #[arg(long, default_value = "32x32")]
    pub points: String,
    /// Only these experiments (comma separated: albedo, ndf, refine, lighting, alternate, init,
    /// init-true-diffuse); the forward model at the truth is always scored.
    #[arg(long, value_delimiter = ',')]
    pub only: Vec<String>,
    /// A JSON file of `Params` overrides.
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// Write the materials recovered given the true lighting (the `ndf` experiment) as a
    /// result folder here, for `afm eval`.
    #[arg(long)]
    pub write_given_lighting: Option<PathBuf>,
    /// Write the table as JSON here too.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Runs `afm validate`.
pub fn run(a: ValidateArgs) -> anyhow::Result<()> {
    match a.what {
        ValidateCommand::Oracle(o) => oracle_cmd(o),
        ValidateCommand::Materials(m) => {
            let (_, _, truth) = read_result(&m.truth)?;
            let (_, _, result) = read_result(&m.result)?;
            let mut rows = Vec::new();
            oracle::push_material_errors(&mut rows, "result", &truth, &result);
            for r in &rows {
                println!("{:<42} {:>12.5}", r.metric, r.value);
            }
            if let Some(path) = &m.texels_csv {
                let csv = oracle::texel_table_csv(&truth, &result)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", m.result.display()))?;
                afm_core::io::atomic_write(path, csv.as_bytes())
                    .with_context(|| format!("writing {}", path.display()))?;
                println!("wrote {}", path.display());
            }
            Ok(())
        }
    }
}

fn oracle_cmd(a: OracleArgs) -> anyhow::Result<()> {
    let t0 = std::time::Instant::now();
    if let Some(bad) = a
        .only
        .iter()
        .find(|e| !oracle::EXPERIMENTS.contains(&e.as_str()))
    {
        bail!(
            "--only {bad}: no such experiment (choose from {})",
            oracle::EXPERIMENTS.join(", ")
        );
    }
    let truth_dir = a.truth.clone().unwrap_or_else(|| a.capture.join("truth"));
    let (dir, file, truth) = read_result(&truth_dir)?;
    let cross_path = dir.join(&file.lighting_cube);
    let img = read_rgb_f32(&cross_path)?;
    let px: Vec<Vec3> = img.data.iter().map(|v| Vec3::from_array(*v)).collect();
    let lighting = CubeMap::from_horizontal_cross(img.width as usize, img.height as usize, &px)
        .with_context(|| format!("{}: not a horizontal cube cross", cross_path.display()))?;
    let params = load_params(a.params.as_deref(), Params::default())?;
    let (_capture, traces) = load_traces(&a.capture, &a.points, params.min_cos_view)?;
    if traces.points.layout != truth.layout {
        bail!(
            "--points {} gives the layout {:?}, but the truth in {} has {:?}",
            a.points,
            traces.points.layout,
            truth_dir.display(),
            truth.layout
        );
    }
    let bars = Bars::new();
    let solver = Solver::new(&traces, params, &bars);
    let (rows, given) = oracle::run(
        &solver,
        &truth,
        &lighting,
        &a.only.iter().map(String::as_str).collect::<Vec<_>>(),
        &bars,
    )?;
    println!("{:<42} {:<28} {:>12}", "experiment", "metric", "value");
    for r in &rows {
        println!("{:<42} {:<28} {:>12.5}", r.experiment, r.metric, r.value);
    }
    if let (Some(dir), Some(maps)) = (&a.write_given_lighting, &given) {
        let mut f = afm_core::result::ResultFile::new(
            std::fs::canonicalize(a.capture.join("capture.json"))
                .unwrap_or_else(|_| a.capture.join("capture.json"))
                .display()
                .to_string(),
            maps.layout,
            afm_core::brdf::FRESNEL_IOR,
        );
        f.stats = serde_json::json!({ "kind": "oracle: materials given the true lighting" });
        std::fs::create_dir_all(dir)?;
        let (w, h, eq) = lighting.to_equirect(256);
        let img = afm_core::io::RgbImage {
            width: w as u32,
            height: h as u32,
            data: eq.iter().map(|v| v.to_array()).collect(),
        };
        afm_core::io::write_exr_rgb(&dir.join(&f.lighting), &img)?;
        let (cw, ch, cross) = lighting.to_horizontal_cross();
        let img = afm_core::io::RgbImage {
            width: cw as u32,
            height: ch as u32,
            data: cross.iter().map(|v| v.to_array()).collect(),
        };
        afm_core::io::write_exr_rgb(&dir.join(&f.lighting_cube), &img)?;
        afm_core::io::write_exr_rgb(&dir.join(&f.edges), &afm_core::io::RgbImage::new(8, 4))?;
        afm_core::result::write_result(dir, &f, maps)?;
    }
    if let Some(out) = &a.out {
        afm_core::io::atomic_write(out, &serde_json::to_vec_pretty(&rows)?)?;
    }
    eprintln!(
        "validate oracle: {} rows in {:.1} s",
        rows.len(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
