//! The reconstruction of the paper's §4 (placeholder; the pipeline lands next).
pub mod albedo;
pub mod edges;
pub mod init;
pub mod lighting;
pub mod ndf_fit;
pub mod traces;
