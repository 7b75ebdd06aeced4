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

pub mod brdf;
pub mod camera;
pub mod capture;
pub mod cubemap;
pub mod envmap;
pub mod error;
pub mod eval;
pub mod integral;
pub mod io;
mod json;
pub mod mesh;
pub mod ndf;
pub mod nnls;
pub mod points;
pub mod raster;
pub mod recon;
pub mod relight;
pub mod render;
pub mod result;
pub mod synth;

pub use error::{Error, Result};
