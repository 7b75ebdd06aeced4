//! The fixed camera of a capture: pinhole or orthographic, OpenCV camera axes
//! (+X right, +Y down, +Z forward), pixel centres at `x + 0.5` (see `shared/spec/formats.md`).

use glam::{Mat4, Vec2, Vec3};

/// How camera space maps to pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Projection {
    /// Focal lengths and principal point in pixels.
    Pinhole {
        fl_x: f32,
        fl_y: f32,
        cx: f32,
        cy: f32,
    },
    /// `width_world` world units across the image width (the spec's `ortho_width`).
    Orthographic { width_world: f32 },
}

/// A camera with its image size and pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub projection: Projection,
    /// Rigid transform mapping camera-space points to world space.
    pub camera_to_world: Mat4,
}

impl Camera {
    /// Camera centre (pinhole) or the centre of the image plane (orthographic), in world space.
    pub fn origin_world(&self) -> Vec3 {
        self.camera_to_world.w_axis.truncate()
    }

    /// The camera's +Z (viewing direction) in world space.
    pub fn forward_world(&self) -> Vec3 {
        self.camera_to_world.z_axis.truncate().normalize()
    }

    /// The ray through continuous pixel coordinates `(px, py)`; pixel `(x, y)` has its
    /// centre at `(x + 0.5, y + 0.5)`. Returns `(origin_world, unit direction_world)`.
    pub fn ray(&self, px: f32, py: f32) -> (Vec3, Vec3) {
        match self.projection {
            Projection::Pinhole { fl_x, fl_y, cx, cy } => {
                let d_cam = Vec3::new((px - cx) / fl_x, (py - cy) / fl_y, 1.0).normalize();
                (
                    self.origin_world(),
                    self.camera_to_world.transform_vector3(d_cam).normalize(),
                )
            }
            Projection::Orthographic { width_world } => {
                let w = self.width as f32;
                let h = self.height as f32;
                let o_cam = Vec3::new(
                    (px / w - 0.5) * width_world,
                    (py / h - 0.5) * width_world * h / w,
                    0.0,
                );
                (
                    self.camera_to_world.transform_point3(o_cam),
                    self.forward_world(),
                )
            }
        }
    }

    /// Projects a world point to continuous pixel coordinates and its depth along the
    /// camera's +Z. `None` if the point is behind a pinhole camera.
    pub fn project(&self, p_world: Vec3) -> Option<(Vec2, f32)> {
        let p_cam = self.camera_to_world.inverse().transform_point3(p_world);
        match self.projection {
            Projection::Pinhole { fl_x, fl_y, cx, cy } => {
                if p_cam.z <= 1e-9 {
                    return None;
                }
                Some((
                    Vec2::new(fl_x * p_cam.x / p_cam.z + cx, fl_y * p_cam.y / p_cam.z + cy),
                    p_cam.z,
                ))
            }
            Projection::Orthographic { width_world } => {
                let w = self.width as f32;
                let h = self.height as f32;
                Some((
                    Vec2::new(
                        (p_cam.x / width_world + 0.5) * w,
                        (p_cam.y / (width_world * h / w) + 0.5) * h,
                    ),
                    p_cam.z,
                ))
            }
        }
    }

    /// Unit direction from a world point towards the camera (the outgoing direction
    /// `omega_o` of the point's reflected radiance).
    pub fn direction_to_camera(&self, p_world: Vec3) -> Vec3 {
        match self.projection {
            Projection::Pinhole { .. } => (self.origin_world() - p_world).normalize(),
            Projection::Orthographic { .. } => -self.forward_world(),
        }
    }

    /// A pinhole camera at `eye` looking at `target` with world +Y up in the image
    /// (OpenCV axes: image +Y is down), with a horizontal field of view in radians.
    pub fn look_at_pinhole(
        eye: Vec3,
        target: Vec3,
        width: u32,
        height: u32,
        fov_x_rad: f32,
    ) -> Camera {
        let fl = 0.5 * width as f32 / (0.5 * fov_x_rad).tan();
        Camera {
            width,
            height,
            projection: Projection::Pinhole {
                fl_x: fl,
                fl_y: fl,
                cx: 0.5 * width as f32,
                cy: 0.5 * height as f32,
            },
            camera_to_world: look_at(eye, target),
        }
    }

    /// An orthographic camera at `eye` looking at `target`.
    pub fn look_at_orthographic(
        eye: Vec3,
        target: Vec3,
        width: u32,
        height: u32,
        width_world: f32,
    ) -> Camera {
        Camera {
            width,
            height,
            projection: Projection::Orthographic { width_world },
            camera_to_world: look_at(eye, target),
        }
    }
}

/// OpenCV-style camera-to-world: +Z towards the target, +Y roughly world -Y (down).
fn look_at(eye: Vec3, target: Vec3) -> Mat4 {
    let z = (target - eye).normalize();
    let up = if z.y.abs() > 0.999 { Vec3::Z } else { Vec3::Y };
    let x = z.cross(up).normalize();
    let y = z.cross(x);
    Mat4::from_cols(x.extend(0.0), y.extend(0.0), z.extend(0.0), eye.extend(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pinhole_ray_and_projection_are_inverse() {
        let cam = Camera::look_at_pinhole(Vec3::new(0.3, 0.2, 4.0), Vec3::ZERO, 64, 48, 0.6);
        for &(px, py) in &[(0.5, 0.5), (32.0, 24.0), (63.5, 10.25)] {
            let (o, d) = cam.ray(px, py);
            let p = o + d * 3.7;
            let (uv, depth) = cam.project(p).unwrap();
            assert!(
                (uv - Vec2::new(px, py)).length() < 1e-3,
                "{uv:?} vs {px},{py}"
            );
            assert!(depth > 0.0);
        }
    }

    #[test]
    fn orthographic_ray_and_projection_are_inverse() {
        let cam = Camera::look_at_orthographic(Vec3::new(0.0, 0.0, 5.0), Vec3::ZERO, 80, 40, 2.5);
        let (o, d) = cam.ray(10.0, 30.0);
        let (uv, _) = cam.project(o + d * 2.0).unwrap();
        assert!((uv - Vec2::new(10.0, 30.0)).length() < 1e-3);
        assert!((d - Vec3::new(0.0, 0.0, -1.0)).length() < 1e-6);
    }

    #[test]
    fn look_at_keeps_world_up_at_the_top_of_the_image() {
        let cam = Camera::look_at_pinhole(Vec3::new(0.0, 0.0, 4.0), Vec3::ZERO, 64, 64, 0.6);
        let (top, _) = cam.project(Vec3::new(0.0, 0.5, 0.0)).unwrap();
        let (right, _) = cam.project(Vec3::new(0.5, 0.0, 0.0)).unwrap();
        assert!(
            top.y < 32.0,
            "world +Y must be up (smaller image y): {top:?}"
        );
        assert!(
            right.x > 32.0,
            "world +X must be right for a camera on +Z: {right:?}"
        );
        let r = Mat4::from_cols(
            cam.camera_to_world.x_axis,
            cam.camera_to_world.y_axis,
            cam.camera_to_world.z_axis,
            glam::Vec4::W,
        );
        assert!(
            (r.determinant() - 1.0).abs() < 1e-5,
            "right-handed rotation"
        );
    }
}
