//! The error type of afm-gpu.

/// Errors raised while opening a device or running a kernel.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// A GPU backend was asked for but the machine has no usable adapter.
    #[error("no GPU adapter with compute shaders is available (Vulkan or GL)")]
    NoAdapter,
    /// The adapter refused to create a device.
    #[error("could not create a device on {adapter}: {source}")]
    RequestDevice {
        adapter: String,
        #[source]
        source: wgpu::RequestDeviceError,
    },
    /// A validation, out-of-memory or internal error reported by wgpu (for example a
    /// shader that does not compile on this driver). wgpu's own error is not `Sync`, so
    /// its message is kept.
    #[error("{what}: {message}")]
    Wgpu { what: &'static str, message: String },
    /// Waiting for the device failed (device lost, timeout).
    #[error("waiting for the GPU failed: {0}")]
    Poll(#[from] wgpu::PollError),
    /// Mapping the read-back buffer failed.
    #[error("reading results back from the GPU failed: {0}")]
    Map(String),
    /// The input cannot be run on this device (too large for its limits, or malformed).
    #[error("{0}")]
    Invalid(String),
}

impl From<GpuError> for afm_core::Error {
    fn from(e: GpuError) -> Self {
        afm_core::Error::invalid(format!("gpu backend: {e}"))
    }
}
