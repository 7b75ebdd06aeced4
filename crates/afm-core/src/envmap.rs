//! Environments: procedural ones generated in code (so `afm demo` and the tests need no
//! files) and equirect files converted to the internal cube map.
//!
//! Procedural maps are box-filtered into each texel ([`CubeMap::from_fn_supersampled`]),
//! so their sharp edges are exact area averages rather than aliased samples.

use crate::cubemap::CubeMap;
use glam::Vec3;
use std::f32::consts::PI;

/// A procedural environment.
#[derive(Clone, Debug, PartialEq)]
pub enum Procedural {
    /// The paper's §6.1 test: a single step edge along a great circle whose pole is
    /// `normal`; radiance `contrast` on the side `normal` points to and 1 on the other.
    StepEdge { contrast: f32, normal: Vec3 },
    /// A blue sky gradient over a dim ground with a small bright sun disc.
    SkySun {
        sun_dir: Vec3,
        sun_radiance: f32,
        sun_radius_rad: f32,
    },
    /// A dark studio with rectangular soft boxes (sharp edges, like `studio.exr`).
    Studio,
    /// A room with a few bright windows in dim walls.
    RoomWindows,
    /// Constant radiance.
    Constant(Vec3),
}

impl Procedural {
    /// Parses the names used on the command line: `step[:contrast]`, `sky`, `studio`,
    /// `room`, `constant[:value]`.
    pub fn parse(spec: &str) -> Option<Procedural> {
        let (name, arg) = match spec.split_once(':') {
            Some((a, b)) => (a, Some(b)),
            None => (spec, None),
        };
        let num = |d: f32| arg.map(|a| a.parse::<f32>().ok()).unwrap_or(Some(d));
        Some(match name {
            "step" => Procedural::StepEdge {
                contrast: num(4.0)?,
                normal: Vec3::new(0.2, 1.0, 0.1).normalize(),
            },
            "sky" => Procedural::SkySun {
                sun_dir: Vec3::new(0.5, 0.6, 0.4).normalize(),
                sun_radiance: 400.0,
                sun_radius_rad: 0.05,
            },
            "studio" => Procedural::Studio,
            "room" => Procedural::RoomWindows,
            "constant" => Procedural::Constant(Vec3::splat(num(1.0)?)),
            _ => return None,
        })
    }

    /// The name it parses from.
    pub fn name(&self) -> String {
        match self {
            Procedural::StepEdge { contrast, .. } => format!("step:{contrast}"),
            Procedural::SkySun { .. } => "sky".into(),
            Procedural::Studio => "studio".into(),
            Procedural::RoomWindows => "room".into(),
            Procedural::Constant(c) => format!("constant:{}", c.x),
        }
    }

    /// Radiance towards direction `d` (a point evaluation; the edges are discontinuous).
    pub fn radiance(&self, d: Vec3) -> Vec3 {
        match *self {
            Procedural::StepEdge { contrast, normal } => {
                if d.dot(normal) > 0.0 {
                    Vec3::splat(contrast)
                } else {
                    Vec3::ONE
                }
            }
            Procedural::SkySun {
                sun_dir,
                sun_radiance,
                sun_radius_rad,
            } => {
                let sky = if d.y >= 0.0 {
                    Vec3::new(0.35, 0.55, 1.0).lerp(Vec3::new(0.9, 0.9, 0.95), (1.0 - d.y).powi(3))
                } else {
                    Vec3::new(0.25, 0.2, 0.15)
                };
                let sun = if d.dot(sun_dir) > sun_radius_rad.cos() {
                    Vec3::new(1.0, 0.95, 0.85) * sun_radiance
                } else {
                    Vec3::ZERO
                };
                sky + sun
            }
            Procedural::Studio => {
                let mut e = Vec3::splat(0.03) + Vec3::splat(0.05) * d.y.max(0.0);
                // Soft boxes: (centre direction, half-width, half-height, radiance).
                let boxes = [
                    (
                        Vec3::new(0.8, 0.45, 0.4),
                        0.35,
                        0.22,
                        Vec3::new(12.0, 12.0, 11.0),
                    ),
                    (
                        Vec3::new(-0.7, 0.3, 0.6),
                        0.18,
                        0.4,
                        Vec3::new(7.0, 7.5, 8.0),
                    ),
                    (
                        Vec3::new(0.0, 1.0, -0.2),
                        0.3,
                        0.3,
                        Vec3::new(5.0, 5.0, 5.0),
                    ),
                    (
                        Vec3::new(-0.3, 0.2, -0.95),
                        0.5,
                        0.12,
                        Vec3::new(3.0, 2.6, 2.2),
                    ),
                ];
                for (c, hw, hh, rad) in boxes {
                    if in_rect(d, c.normalize(), hw, hh) {
                        e += rad;
                    }
                }
                e
            }
            Procedural::RoomWindows => {
                let wall = Vec3::new(0.25, 0.22, 0.2) * (0.6 + 0.4 * d.y.abs());
                let floor = if d.y < -0.3 {
                    Vec3::new(0.12, 0.09, 0.07)
                } else {
                    Vec3::ZERO
                };
                let windows = [
                    (
                        Vec3::new(0.0, 0.25, 1.0),
                        0.45,
                        0.3,
                        Vec3::new(9.0, 10.0, 12.0),
                    ),
                    (
                        Vec3::new(1.0, 0.25, -0.2),
                        0.25,
                        0.3,
                        Vec3::new(6.0, 6.5, 8.0),
                    ),
                    (
                        Vec3::new(0.0, -1.0, 0.0),
                        0.15,
                        0.15,
                        Vec3::new(0.0, 0.0, 0.0),
                    ),
                ];
                let mut e = wall + floor;
                for (c, hw, hh, rad) in windows {
                    if in_rect(d, c.normalize(), hw, hh) {
                        e = rad;
                    }
                }
                // A ceiling lamp panel.
                if in_rect(d, Vec3::Y, 0.12, 0.5) {
                    e = Vec3::new(14.0, 13.0, 11.0);
                }
                e
            }
            Procedural::Constant(c) => c,
        }
    }

    /// The environment as a cube map of `n` texels per edge, box-filtered per texel.
    pub fn to_cubemap(&self, n: usize) -> CubeMap {
        if let Procedural::Constant(c) = self {
            return CubeMap::constant(n, *c);
        }
        // Enough sub-samples per texel that edges are smooth area averages.
        let k = (512 / n).clamp(2, 8);
        CubeMap::from_fn_supersampled(n, k, |d| self.radiance(d))
    }
}

/// Whether `d` falls in a rectangle on the sphere centred at `c` with gnomonic half
/// extents `hw` (horizontal) and `hh` (vertical) on the tangent plane at `c`.
fn in_rect(d: Vec3, c: Vec3, hw: f32, hh: f32) -> bool {
    let cd = d.dot(c);
    if cd <= 0.0 {
        return false;
    }
    let up = if c.y.abs() > 0.99 { Vec3::Z } else { Vec3::Y };
    let right = up.cross(c).normalize();
    let upv = c.cross(right);
    let p = d / cd;
    p.dot(right).abs() < hw && p.dot(upv).abs() < hh
}

/// Radiance-weighted sanity summary of an environment: `(max luminance, solid-angle
/// mean luminance)`.
pub fn luminance_stats(map: &CubeMap) -> (f32, f32) {
    let geo = crate::cubemap::CubeGeometry::new(map.n);
    let mut max = 0.0f32;
    let mut acc = 0.0f64;
    for (e, w) in map.data.iter().zip(&geo.solid_angle_sr) {
        let l = crate::cubemap::luminance(*e);
        max = max.max(l);
        acc += (l * w) as f64;
    }
    (max, (acc / (4.0 * PI as f64)) as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cubemap::CubeGeometry;

    #[test]
    fn step_edge_integral_is_analytic() {
        // Half the sphere at contrast c, half at 1: integral 2 pi (c + 1).
        let env = Procedural::StepEdge {
            contrast: 4.0,
            normal: Vec3::new(0.3, 1.0, -0.2).normalize(),
        };
        let map = env.to_cubemap(32);
        let i = map.integral(&CubeGeometry::new(32));
        let expected = 2.0 * PI * 5.0;
        assert!(
            (i.x - expected).abs() < 5e-3 * expected,
            "{} vs {expected}",
            i.x
        );
    }

    #[test]
    fn sun_disc_integral_is_analytic() {
        let r = 0.08f32;
        let env = Procedural::SkySun {
            sun_dir: Vec3::new(0.3, 0.8, 0.2).normalize(),
            sun_radiance: 1000.0,
            sun_radius_rad: r,
        };
        let with = env.to_cubemap(64).integral(&CubeGeometry::new(64));
        let without = Procedural::SkySun {
            sun_dir: Vec3::new(0.3, 0.8, 0.2).normalize(),
            sun_radiance: 0.0,
            sun_radius_rad: r,
        }
        .to_cubemap(64)
        .integral(&CubeGeometry::new(64));
        let sun = (with - without).x;
        let expected = 1000.0 * 2.0 * PI * (1.0 - r.cos());
        assert!(
            (sun - expected).abs() < 0.03 * expected,
            "{sun} vs {expected}"
        );
    }

    #[test]
    fn names_round_trip() {
        for name in ["step:4", "sky", "studio", "room", "constant:2"] {
            let p = Procedural::parse(name).unwrap();
            assert_eq!(Procedural::parse(&p.name()), Some(p));
        }
        assert!(Procedural::parse("nonsense").is_none());
    }
}
