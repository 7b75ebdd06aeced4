//! PNG figures for people: side-by-side relit images (truth, recovered, error heat map),
//! tone-mapped lighting and NDF plots.

use std::path::Path;

use afm_core::cubemap::{luminance, CubeMap};
use afm_core::io::{srgb_encode, write_png_rgb8};
use afm_core::relight::point_ndf;
use afm_core::render::RenderedImage;
use afm_core::result::MaterialMaps;
use glam::Vec3;

fn percentile(mut v: Vec<f32>, q: f32) -> f32 {
    if v.is_empty() {
        return 1.0;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f32 * q) as usize]
}

fn to8(c: Vec3) -> [u8; 3] {
    let e = |x: f32| (srgb_encode(x.clamp(0.0, 1.0)) * 255.0 + 0.5) as u8;
    [e(c.x), e(c.y), e(c.z)]
}

/// Black - red - yellow - white for `t` in [0, 1].
fn heat(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0) * 3.0;
    let c = Vec3::new(
        t.min(1.0),
        (t - 1.0).clamp(0.0, 1.0),
        (t - 2.0).clamp(0.0, 1.0),
    );
    [
        (c.x * 255.0) as u8,
        (c.y * 255.0) as u8,
        (c.z * 255.0) as u8,
    ]
}

/// Writes `truth | recovered * scale | |error|` side by side; the exposure maps the 99th
/// percentile of the truth's object pixels to white, the heat map's white is 25% of it.
pub fn write_side_by_side(
    path: &Path,
    truth: &RenderedImage,
    result: &RenderedImage,
    scale: [f64; 3],
) -> anyhow::Result<()> {
    let (w, h) = (truth.width as usize, truth.height as usize);
    let s = Vec3::new(scale[0] as f32, scale[1] as f32, scale[2] as f32);
    let lums: Vec<f32> = (0..w * h)
        .filter(|&i| truth.mask[i])
        .map(|i| luminance(truth.radiance[i]))
        .collect();
    let white = percentile(lums, 0.99).max(1e-6);
    let mut px = vec![[0u8; 3]; 3 * w * h];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let t = truth.radiance[i];
            let r = result.radiance[i] * s;
            px[y * 3 * w + x] = to8(t / white);
            px[y * 3 * w + w + x] = to8(r / white);
            let e = if truth.mask[i] || result.mask[i] {
                (t - r).length() / (0.25 * white)
            } else {
                0.0
            };
            px[y * 3 * w + 2 * w + x] = heat(e);
        }
    }
    write_png_rgb8(path, (3 * w) as u32, h as u32, &px)?;
    Ok(())
}

/// Writes a lighting as a tone-mapped equirect PNG (99th percentile to white).
pub fn write_lighting_png(path: &Path, env: &CubeMap, width: usize) -> anyhow::Result<()> {
    let (w, h, eq) = env.to_equirect(width);
    let white = percentile(eq.iter().map(|c| luminance(*c)).collect(), 0.99).max(1e-12);
    let px: Vec<[u8; 3]> = eq.iter().map(|c| to8(*c / white)).collect();
    write_png_rgb8(path, w as u32, h as u32, &px)?;
    Ok(())
}

/// One panel per truth material: the truth NDF (white) and the mean recovered NDF over
/// the material's valid points (orange), `D(theta_h)` against `theta_h` up to the truth's
/// 99% energy angle (at least 0.2 rad). Materials without a specular lobe are skipped.
pub fn write_ndf_plots(
    path: &Path,
    truth: &MaterialMaps,
    result: &MaterialMaps,
) -> anyhow::Result<usize> {
    let (pw, ph) = (240usize, 160usize);
    let groups: Vec<Vec<usize>> = afm_core::recon::oracle::material_groups(truth, None)
        .into_iter()
        .filter(|g| truth.specular_albedo[g[0]] != [0.0; 3])
        .collect();
    if groups.is_empty() {
        return Ok(0);
    }
    let w = pw * groups.len();
    let mut px = vec![[16u8; 3]; w * ph];
    for (gi, g) in groups.iter().enumerate() {
        let Some(dt) = point_ndf(truth, g[0]) else {
            continue;
        };
        let xmax = dt.energy_angle_rad(0.99).max(0.2);
        let samples = pw - 20;
        let truth_curve: Vec<f32> = (0..samples)
            .map(|i| dt.eval(xmax * i as f32 / (samples - 1) as f32))
            .collect();
        let mut mean = vec![0.0f32; samples];
        let mut count = 0;
        for &t in g {
            if !result.valid[t] {
                continue;
            }
            if let Some(dr) = point_ndf(result, t) {
                for (i, m) in mean.iter_mut().enumerate() {
                    *m += dr.eval(xmax * i as f32 / (samples - 1) as f32);
                }
                count += 1;
            }
        }
        for m in &mut mean {
            *m /= count.max(1) as f32;
        }
        let ymax = truth_curve
            .iter()
            .chain(mean.iter())
            .cloned()
            .fold(0.0f32, f32::max)
            .max(1e-12);
        let x0 = gi * pw + 10;
        // Axes.
        for x in x0..x0 + samples {
            px[(ph - 10) * w + x] = [90, 90, 90];
        }
        for y in 10..ph - 10 {
            px[y * w + x0] = [90, 90, 90];
        }
        let plot = |px: &mut Vec<[u8; 3]>, curve: &[f32], colour: [u8; 3]| {
            let yof = |v: f32| -> usize {
                let f = (v / ymax).clamp(0.0, 1.0);
                ((ph - 10) as f32 - f * (ph - 20) as f32) as usize
            };
            for i in 1..curve.len() {
                let (a, b) = (yof(curve[i - 1]), yof(curve[i]));
                for y in a.min(b)..=a.max(b) {
                    px[y * w + x0 + i] = colour;
                }
            }
        };
        plot(&mut px, &truth_curve, [240, 240, 240]);
        if count > 0 {
            plot(&mut px, &mean, [255, 150, 30]);
        }
    }
    write_png_rgb8(path, w as u32, ph as u32, &px)?;
    Ok(groups.len())
}
