//! # afm-core
//!
//! The pure-Rust heart of afm ("Appearance-from-Motion", Dong et al., ACM TOG 2014):
//! the reflectance model of the paper's §3, the cube-map lighting representation, the
//! forward model (trace integrals, image rendering), the on-disk formats, synthetic
//! captures, and the reconstruction of §4.
//!
//! Conventions used in every module: world space is right-handed with +Y up; directions
//! are unit `glam::Vec3`; names carry their frame (`normal_world`, `object_to_world`) and
//! units (`angle_rad`, `solid_angle_sr`).

pub mod error;

pub use error::{Error, Result};
pub mod camera;
pub mod mesh;
pub mod points;
pub mod raster;
