//! Opening an adapter and a device: the only place in afm that creates wgpu devices, so
//! that backend and limit choices are made once.

use crate::error::GpuError;

/// An open device and its queue, shared (behind an `Arc`) by every kernel.
#[derive(Debug)]
pub struct GpuContext {
    /// The logical device.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    /// What was opened (name, device type, backend), for logs and backend selection.
    pub adapter_info: wgpu::AdapterInfo,
}

/// Preference among adapter types: real GPUs first, software rasterisers last, so a
/// machine with both never ends up on the CPU one by enumeration order.
fn device_type_rank(t: wgpu::DeviceType) -> u32 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

/// Vulkan before GL for the same device: its compute path is the better-tested one.
fn backend_rank(b: wgpu::Backend) -> u32 {
    match b {
        wgpu::Backend::Vulkan => 0,
        _ => 1,
    }
}

impl GpuContext {
    /// Opens the best adapter with compute shaders on the Vulkan or GL backends
    /// (overridable with `WGPU_BACKEND`). Returns `Ok(None)` when there is none at all,
    /// so callers can fall back to the CPU; an adapter that exists but fails to create a
    /// device is an error.
    pub fn new() -> Result<Option<GpuContext>, GpuError> {
        pollster::block_on(Self::new_async())
    }

    async fn new_async() -> Result<Option<GpuContext>, GpuError> {
        let backends = (wgpu::Backends::VULKAN | wgpu::Backends::GL).with_env();
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle().with_env();
        desc.backends = backends;
        let instance = wgpu::Instance::new(desc);
        let mut adapters: Vec<wgpu::Adapter> = instance
            .enumerate_adapters(backends)
            .await
            .into_iter()
            // WebGL-class GL adapters have no compute stage; the kernels need it.
            .filter(|a| {
                a.get_downlevel_capabilities()
                    .flags
                    .contains(wgpu::DownlevelFlags::COMPUTE_SHADERS)
            })
            .collect();
        adapters.sort_by_key(|a| {
            let info = a.get_info();
            (
                device_type_rank(info.device_type),
                backend_rank(info.backend),
            )
        });
        let Some(adapter) = adapters.into_iter().next() else {
            return Ok(None);
        };
        let adapter_info = adapter.get_info();
        // The adapter's own limits, not wgpu's defaults: lavapipe and GL drivers differ
        // from the WebGPU defaults (both ways), and the kernels size their dispatches and
        // bindings from `device.limits()`.
        let required_limits = adapter.limits();
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("afm-gpu"),
                required_features: wgpu::Features::empty(),
                required_limits,
                ..Default::default()
            })
            .await
            .map_err(|source| GpuError::RequestDevice {
                adapter: adapter_info.name.clone(),
                source,
            })?;
        Ok(Some(GpuContext {
            device,
            queue,
            adapter_info,
        }))
    }

    /// Whether the device is a software implementation (lavapipe, llvmpipe, SwiftShader):
    /// then the CPU backends are as fast or faster and need no upload.
    pub fn is_software(&self) -> bool {
        self.adapter_info.device_type == wgpu::DeviceType::Cpu
    }

    /// `"<adapter name> (<backend>, <device type>)"`, for logs.
    pub fn describe(&self) -> String {
        format!(
            "{} ({:?}, {:?})",
            self.adapter_info.name, self.adapter_info.backend, self.adapter_info.device_type
        )
    }
}
