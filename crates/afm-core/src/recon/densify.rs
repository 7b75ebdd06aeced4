//! Coarse-to-fine over the surface points (not in the paper, which solves every point in
//! every iteration and took hours).
//!
//! The environment lighting is one global unknown that a few thousand points determine as
//! well as all of them: the lighting solve already uses at most
//! [`Params::lighting_points`](super::Params::lighting_points). So above
//! [`Params::solve_points`](super::Params::solve_points) points, the alternation of §4.1-4.3
//! runs on an even subset of the surface (one point per cell of a uniform grid in object
//! space), and every point of the full set then gets its own material in one pass under
//! the final lighting ([`Solver::densify`](super::Solver::densify)):
//!
//! 1. it starts from the material of its nearest solved point (object space, normals less
//!    than 60 degrees apart), with its own albedos fitted by §4.2 under that NDF;
//! 2. where that lobe explains its trace clearly worse than it explains the solved
//!    point's own (relative residual above
//!    [`Params::densify_refine_ratio`](super::Params::densify_refine_ratio) times the
//!    solved point's), the intensity-domain refinement ([`super::refine`]) fits its own
//!    NDF, starting from that lobe's footprint and core, and §4.2 refits its albedos;
//! 3. such a point keeps whichever of the two materials fits its own trace better (the
//!    monotone guard), so the pass never raises a point's share of eq. 5.
//!
//! The eq. 10 stage is not repeated for the fine points: the refinement replaces its NDF
//! in every iteration anyway, and the footprint it needs comes from the neighbour. Inside a
//! region of one material the neighbour's lobe is the point's own; the refinement is paid
//! for where materials meet.

use crate::points::SurfacePoints;
use glam::Vec3;
use std::collections::HashMap;

/// An even subset of at most `max_points` of `points` (indices, increasing): the point
/// nearest the centre of each occupied cell of a uniform grid in object space, the cell
/// grown until no more than `max_points` cells are occupied. All points when there are
/// no more than `max_points`.
pub fn solve_subset(points: &SurfacePoints, max_points: usize) -> Vec<usize> {
    let n = points.len();
    if max_points == 0 || n <= max_points {
        return (0..n).collect();
    }
    let pos = &points.position_object;
    let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    for p in pos {
        lo = lo.min(*p);
        hi = hi.max(*p);
    }
    let extent = (hi - lo).max_element().max(1e-6);
    // Points on a surface: about extent^2 / cell^2 occupied cells.
    let mut cell = extent / (max_points as f32).sqrt();
    for _ in 0..64 {
        let picked = pick_per_cell(pos, lo, cell);
        if picked.len() <= max_points {
            return picked;
        }
        cell *= (picked.len() as f32 / max_points as f32).sqrt().max(1.01);
    }
    // Unreachable for finite positions (one cell holds them all eventually); stay safe.
    let stride = n.div_ceil(max_points);
    (0..n).step_by(stride).collect()
}

fn pick_per_cell(pos: &[Vec3], lo: Vec3, cell: f32) -> Vec<usize> {
    let mut best: HashMap<(i32, i32, i32), (f32, usize)> = HashMap::new();
    for (i, p) in pos.iter().enumerate() {
        let c = (*p - lo) / cell;
        let key = (c.x.floor() as i32, c.y.floor() as i32, c.z.floor() as i32);
        let centre = lo + (Vec3::new(key.0 as f32, key.1 as f32, key.2 as f32) + 0.5) * cell;
        let d = p.distance_squared(centre);
        let e = best.entry(key).or_insert((f32::INFINITY, usize::MAX));
        if d < e.0 || (d == e.0 && i < e.1) {
            *e = (d, i);
        }
    }
    let mut picked: Vec<usize> = best.into_values().map(|(_, i)| i).collect();
    picked.sort_unstable();
    picked
}

/// For each point of `fine`, the nearest point of `coarse` (object space) whose normal is
/// less than 60 degrees from its own, or the nearest of all where none is (a thin part
/// whose far side the subset missed).
pub fn nearest_coarse(coarse: &SurfacePoints, fine: &SurfacePoints) -> Vec<usize> {
    use rayon::prelude::*;
    let cpos = &coarse.position_object;
    if cpos.is_empty() {
        return vec![0; fine.len()];
    }
    let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
    for p in cpos {
        lo = lo.min(*p);
        hi = hi.max(*p);
    }
    let extent = (hi - lo).max_element().max(1e-6);
    let cell = (extent / (cpos.len() as f32).sqrt()).max(extent * 1e-4);
    let key = |p: Vec3| -> (i32, i32, i32) {
        let c = (p - lo) / cell;
        (c.x.floor() as i32, c.y.floor() as i32, c.z.floor() as i32)
    };
    let mut grid: HashMap<(i32, i32, i32), Vec<u32>> = HashMap::new();
    for (i, p) in cpos.iter().enumerate() {
        grid.entry(key(*p)).or_default().push(i as u32);
    }
    let span = ((hi - lo) / cell).max_element().ceil() as i32 + 1;
    fine.position_object
        .par_iter()
        .zip(&fine.normal_object)
        .map(|(p, nrm)| {
            let (cx, cy, cz) = key(*p);
            // Grow the searched shell of cells ring by ring until a match is found and no
            // closer one can lie beyond (ring `r + 1` is at least `r` cells away).
            let mut best: Option<(f32, usize)> = None;
            let mut any: Option<(f32, usize)> = None;
            for reach in 0..=span {
                for dz in -reach..=reach {
                    for dy in -reach..=reach {
                        for dx in -reach..=reach {
                            if dx.abs().max(dy.abs()).max(dz.abs()) != reach {
                                continue;
                            }
                            let Some(v) = grid.get(&(cx + dx, cy + dy, cz + dz)) else {
                                continue;
                            };
                            for &j in v {
                                let j = j as usize;
                                let d = cpos[j].distance_squared(*p);
                                let better = |b: Option<(f32, usize)>| match b {
                                    None => true,
                                    Some((bd, bj)) => d < bd || (d == bd && j < bj),
                                };
                                if better(any) {
                                    any = Some((d, j));
                                }
                                if coarse.normal_object[j].dot(*nrm) > 0.5 && better(best) {
                                    best = Some((d, j));
                                }
                            }
                        }
                    }
                }
                if best.is_some_and(|(d, _)| (reach as f32 * cell).powi(2) >= d) {
                    break;
                }
            }
            best.or(any).map(|(_, j)| j).unwrap_or(0)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::points::PointLayout;
    use glam::Vec2;

    /// Points on a unit sphere (a Fibonacci lattice), normals outwards.
    fn sphere_points(n: usize) -> SurfacePoints {
        let golden = std::f32::consts::PI * (3.0 - 5f32.sqrt());
        let position_object: Vec<Vec3> = (0..n)
            .map(|i| {
                let y = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
                let r = (1.0 - y * y).sqrt();
                let phi = golden * i as f32;
                Vec3::new(r * phi.cos(), y, r * phi.sin())
            })
            .collect();
        SurfacePoints {
            layout: PointLayout::Vertices { count: n as u32 },
            normal_object: position_object.clone(),
            position_object,
            uv: vec![Vec2::ZERO; n],
            map_index: (0..n as u32).collect(),
        }
    }

    #[test]
    fn subset_is_bounded_even_and_deterministic() {
        let pts = sphere_points(20_000);
        let sub = solve_subset(&pts, 1_000);
        assert!(
            sub.len() <= 1_000 && sub.len() > 500,
            "{} picked",
            sub.len()
        );
        assert!(sub.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(sub, solve_subset(&pts, 1_000));
        // Even: every point of the full set has a picked point within a few mean spacings
        // (the mean spacing of 1,000 points on the unit sphere is about sqrt(4 pi / 1000)).
        let spacing = (4.0 * std::f32::consts::PI / sub.len() as f32).sqrt();
        let worst = pts
            .position_object
            .iter()
            .map(|p| {
                sub.iter()
                    .map(|&j| pts.position_object[j].distance(*p))
                    .fold(f32::INFINITY, f32::min)
            })
            .fold(0.0f32, f32::max);
        assert!(
            worst < 1.5 * spacing,
            "worst gap {worst} vs spacing {spacing}"
        );
        // No subset below the limit.
        assert_eq!(solve_subset(&pts, 30_000).len(), 20_000);
    }

    #[test]
    fn nearest_coarse_matches_brute_force_and_respects_normals() {
        let fine = sphere_points(3_000);
        let idx = solve_subset(&fine, 200);
        let mut coarse = sphere_points(0);
        for &i in &idx {
            coarse.position_object.push(fine.position_object[i]);
            coarse.normal_object.push(fine.normal_object[i]);
        }
        let near = nearest_coarse(&coarse, &fine);
        for (i, p) in fine.position_object.iter().enumerate() {
            let brute = (0..coarse.position_object.len())
                .filter(|&j| coarse.normal_object[j].dot(fine.normal_object[i]) > 0.5)
                .min_by(|&a, &b| {
                    let da = coarse.position_object[a].distance_squared(*p);
                    let db = coarse.position_object[b].distance_squared(*p);
                    da.total_cmp(&db).then(a.cmp(&b))
                })
                .unwrap();
            assert_eq!(near[i], brute, "point {i}");
        }
        // A point whose normal faces away from every nearby coarse point (the far side of
        // a thin shell) takes the nearest one with a similar normal, however far.
        let mut odd = sphere_points(1);
        odd.position_object[0] = coarse.position_object[0] * 0.99;
        odd.normal_object[0] = -coarse.normal_object[0];
        let j = nearest_coarse(&coarse, &odd)[0];
        assert!(coarse.normal_object[j].dot(odd.normal_object[0]) > 0.5);
    }
}
