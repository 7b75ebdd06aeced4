//! `afm info`: what a capture or result folder holds, and what is wrong with it.

use std::path::{Path, PathBuf};

use afm_core::camera::Projection;
use afm_core::capture::Capture;
use afm_core::mesh::Mesh;
use afm_core::points::PointLayout;
use afm_core::result::read_result;
use anyhow::{bail, Context};

/// Arguments of `afm info`.
#[derive(clap::Args, Debug)]
pub struct InfoArgs {
    /// A capture or result folder, or its capture.json / result.json.
    pub path: PathBuf,
}

/// What kind of folder a path is.
enum Kind {
    Capture(PathBuf),
    Result(PathBuf),
}

fn classify(path: &Path) -> anyhow::Result<Kind> {
    if path.is_dir() {
        let c = path.join("capture.json");
        let r = path.join("result.json");
        return match (c.exists(), r.exists()) {
            (true, _) => Ok(Kind::Capture(c)),
            (false, true) => Ok(Kind::Result(r)),
            _ => bail!(
                "{}: holds neither capture.json nor result.json",
                path.display()
            ),
        };
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    match v.get("format").and_then(|f| f.as_str()) {
        Some(afm_core::capture::CAPTURE_FORMAT) => Ok(Kind::Capture(path.to_path_buf())),
        Some(afm_core::result::RESULT_FORMAT) => Ok(Kind::Result(path.to_path_buf())),
        other => bail!(
            "{}: \"format\" is {other:?}, expected \"afm-capture/1\" or \"afm-result/1\"",
            path.display()
        ),
    }
}

/// Runs `afm info`; fails (non-zero exit) when problems were found.
pub fn run(a: InfoArgs) -> anyhow::Result<()> {
    let problems = match classify(&a.path)? {
        Kind::Capture(p) => capture_info(&p)?,
        Kind::Result(p) => result_info(&p)?,
    };
    if problems.is_empty() {
        println!("no problems found");
        Ok(())
    } else {
        println!("problems:");
        for p in &problems {
            println!("  - {p}");
        }
        bail!("{}: {} problem(s) found", a.path.display(), problems.len())
    }
}

fn capture_info(path: &Path) -> anyhow::Result<Vec<String>> {
    let cap = Capture::load(path)?;
    let mut problems = Vec::new();
    let cam = &cap.camera;
    println!("kind:      afm-capture/1 ({})", path.display());
    match cam.projection {
        Projection::Pinhole { fl_x, fl_y, cx, cy } => println!(
            "camera:    pinhole {}x{}, fl {fl_x:.2} x {fl_y:.2}, principal point ({cx:.1}, {cy:.1}), at {:?}",
            cam.width,
            cam.height,
            cam.origin_world().to_array()
        ),
        Projection::Orthographic { width_world } => println!(
            "camera:    orthographic {}x{}, {width_world:.3} world units across, at {:?}",
            cam.width,
            cam.height,
            cam.origin_world().to_array()
        ),
    }
    println!("color:     {:?}, exposure {}", cap.color, cap.exposure);
    println!("frames:    {}", cap.frames.len());
    match Mesh::load(&cap.mesh_path()) {
        Ok(m) => println!(
            "mesh:      {} ({} vertices, {} triangles, {})",
            cap.mesh,
            m.positions.len(),
            m.indices.len(),
            if m.uvs.is_some() {
                "with UVs"
            } else {
                "no UVs: vertex points"
            }
        ),
        Err(e) => problems.push(format!("mesh: {e}")),
    }
    let masks = cap.frames.iter().filter(|f| f.mask_path.is_some()).count();
    println!("masks:     {masks} of {} frames", cap.frames.len());
    for (i, f) in cap.frames.iter().enumerate() {
        let p = cap.dir.join(&f.file_path);
        if !p.is_file() {
            problems.push(format!("frame {i}: {} does not exist", p.display()));
        }
        if let Some(m) = &f.mask_path {
            let mp = cap.dir.join(m);
            if !mp.is_file() {
                problems.push(format!("frame {i}: mask {} does not exist", mp.display()));
            }
        }
    }
    // Decoding checks the size against the camera; the first and last frames stand for all.
    let last = cap.frames.len() - 1;
    let sample = if last == 0 { vec![0] } else { vec![0, last] };
    for i in sample {
        if cap.frame_path(i).is_file() {
            if let Err(e) = cap.load_frame(i) {
                problems.push(format!("frame {i}: {e}"));
            }
        }
    }
    match &cap.truth {
        Some(t) => {
            let result = t.get("result").and_then(|r| r.as_str());
            let env = t
                .get("environment")
                .map(|e| e.to_string())
                .unwrap_or_default();
            println!(
                "truth:     result {}, environment {env}",
                result.unwrap_or("(none)")
            );
            if let Some(r) = result {
                let rp = cap.dir.join(r);
                if let Err(e) = read_result(&rp) {
                    problems.push(format!("truth result: {e}"));
                }
            }
        }
        None => println!("truth:     none"),
    }
    if let Some(s) = &cap.stage {
        println!("stage:     {s}");
    }
    Ok(problems)
}

fn result_info(path: &Path) -> anyhow::Result<Vec<String>> {
    let (dir, file, maps) = read_result(path)?;
    let mut problems = Vec::new();
    println!("kind:      afm-result/1 ({})", path.display());
    let cap_path = dir.join(&file.capture);
    match Capture::load(&cap_path) {
        Ok(c) => println!("capture:   {} ({} frames)", file.capture, c.frames.len()),
        Err(e) => problems.push(format!("capture {:?}: {e}", file.capture)),
    }
    match file.layout {
        PointLayout::Uv { width, height } => println!("points:    UV atlas {width}x{height}"),
        PointLayout::Vertices { count } => println!("points:    {count} vertices"),
    }
    let valid: Vec<usize> = (0..maps.len()).filter(|&t| maps.valid[t]).collect();
    println!(
        "valid:     {} of {} ({:.1}%)",
        valid.len(),
        maps.len(),
        100.0 * valid.len() as f64 / maps.len().max(1) as f64
    );
    let mean = |f: &dyn Fn(usize) -> [f32; 3]| -> [f64; 3] {
        let mut acc = [0.0f64; 3];
        for &t in &valid {
            let v = f(t);
            for c in 0..3 {
                acc[c] += v[c] as f64 / valid.len().max(1) as f64;
            }
        }
        acc
    };
    let fmt3 = |v: [f64; 3]| format!("({:.4}, {:.4}, {:.4})", v[0], v[1], v[2]);
    println!(
        "rho_d:     mean {}",
        fmt3(mean(&|t| maps.diffuse_albedo[t]))
    );
    println!(
        "rho_s:     mean {}",
        fmt3(mean(&|t| maps.specular_albedo[t]))
    );
    let lambdas: Vec<f32> = valid.iter().map(|&t| maps.ndf_lambda_rad[t]).collect();
    if let (Some(lo), Some(hi)) = (
        lambdas.iter().copied().reduce(f32::min),
        lambdas.iter().copied().reduce(f32::max),
    ) {
        println!("lambda:    {lo:.4} .. {hi:.4} rad");
    }
    let rough = mean(&|t| [maps.roughness[t][0], maps.roughness[t][1], 0.0]);
    println!(
        "roughness: mean GGX alpha {:.4}, Beckmann m {:.4}",
        rough[0], rough[1]
    );
    println!("fresnel:   ior {}", file.fresnel_ior);
    if let Some(b) = file.stats.get("backend") {
        println!("backend:   {b}");
    }
    let bad = valid
        .iter()
        .filter(|&&t| {
            !maps.diffuse_albedo[t].iter().all(|v| v.is_finite())
                || !maps.specular_albedo[t].iter().all(|v| v.is_finite())
                || !maps.ndf_lambda_rad[t].is_finite()
        })
        .count();
    if bad > 0 {
        problems.push(format!("{bad} valid points have non-finite values"));
    }
    if valid.is_empty() {
        problems.push("no valid points".into());
    }
    for (key, name) in [
        ("lighting", &file.lighting),
        ("lighting_cube", &file.lighting_cube),
        ("edges", &file.edges),
    ] {
        let p = dir.join(name);
        match afm_core::io::read_exr_channels(&p) {
            Ok((w, h, _)) => {
                let label = format!("{key}:");
                println!("{label:<10} {name} ({w}x{h})");
                if key == "lighting" && w != 2 * h {
                    problems.push(format!("{}: {w}x{h} is not 2:1 equirect", p.display()));
                }
            }
            Err(e) => problems.push(format!("{key}: {e}")),
        }
    }
    Ok(problems)
}
