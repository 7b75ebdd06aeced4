//! [`GpuBruteForce`]: the brute-force trace integral as a WGSL compute kernel.

use crate::context::GpuContext;
use crate::error::GpuError;
use afm_core::brdf::{Microfacet, SHADOW_SAMPLES};
use afm_core::integral::{Lighting, TraceBackend, TraceQuery};
use afm_core::ndf::NDF_SAMPLES;
use bytemuck::{Pod, Zeroable};
use glam::Vec3;
use std::sync::{mpsc, Arc};
use wgpu::util::DeviceExt;

/// Invocations per workgroup; must match `@workgroup_size` in `trace_brute.wgsl`.
pub const WORKGROUP_SIZE: u32 = 64;

/// Largest storage binding the kernel uses, whatever the device allows: 128 MiB is
/// lavapipe's limit and the WebGPU default, so a size that works here works everywhere.
pub const MAX_BINDING_BYTES: u64 = 128 << 20;

/// One texel of the finest map (`struct Texel` in `trace_brute.wgsl`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct GpuTexel {
    /// Unit direction in xyz, solid angle (sr) in w.
    pub direction_sa: [f32; 4],
    /// RGB radiance; w is padding.
    pub radiance: [f32; 4],
}

/// One query (`struct Query` in `trace_brute.wgsl`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct GpuQuery {
    /// World normal in xyz; w is padding.
    pub normal: [f32; 4],
    /// Unit direction towards the camera in xyz; w is padding.
    pub view: [f32; 4],
    /// Index into the material buffer.
    pub material: u32,
    /// Pads the struct to its 16-byte WGSL alignment.
    pub pad: [u32; 3],
}

/// One BRDF (`struct Material` in `brdf.wgsl`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
pub struct GpuMaterial {
    /// Diffuse albedo in rgb; w is padding.
    pub rho_d: [f32; 4],
    /// Specular albedo in rgb; w is padding.
    pub rho_s: [f32; 4],
    /// The 32 NDF samples.
    pub ndf: [f32; NDF_SAMPLES],
    /// NDF footprint (rad).
    pub lambda_rad: f32,
    /// Angle holding half the NDF's projected energy (rad), for the sub-texel core.
    pub half_energy_rad: f32,
    /// Puts `shadow` at offset 176, as WGSL does.
    pub pad: [f32; 2],
    /// The 64 samples of `G'`.
    pub shadow: [f32; SHADOW_SAMPLES],
}

// The WGSL sizes (checked against naga's layouter in tests/shader_validation.rs); a vec3
// anywhere would break these.
const _: () = assert!(size_of::<GpuTexel>() == 32);
const _: () = assert!(size_of::<GpuQuery>() == 48);
const _: () = assert!(size_of::<GpuMaterial>() == 432);

/// Byte sizes of the shader structs, for layout checks against the WGSL.
pub const STRUCT_SIZES: [(&str, usize); 3] = [
    ("Texel", size_of::<GpuTexel>()),
    ("Query", size_of::<GpuQuery>()),
    ("Material", size_of::<GpuMaterial>()),
];

fn vec4(v: Vec3) -> [f32; 4] {
    [v.x, v.y, v.z, 0.0]
}

impl From<&Microfacet> for GpuMaterial {
    fn from(m: &Microfacet) -> Self {
        GpuMaterial {
            rho_d: vec4(m.rho_d),
            rho_s: vec4(m.rho_s),
            ndf: m.ndf.samples,
            lambda_rad: m.ndf.lambda_rad,
            half_energy_rad: m.half_energy_rad,
            pad: [0.0; 2],
            shadow: m.shadow.samples,
        }
    }
}

impl From<&TraceQuery> for GpuQuery {
    fn from(q: &TraceQuery) -> Self {
        GpuQuery {
            normal: vec4(q.normal_world),
            view: vec4(q.view_world),
            material: q.material,
            pad: [0; 3],
        }
    }
}

/// The finest level of `env` as kernel texels.
pub fn gpu_texels(env: &Lighting) -> Vec<GpuTexel> {
    let map = env.finest();
    let geo = &env.geometry[0];
    map.data
        .iter()
        .zip(&geo.direction)
        .zip(&geo.solid_angle_sr)
        .map(|((e, d), sa)| GpuTexel {
            direction_sa: [d.x, d.y, d.z, *sa],
            radiance: vec4(*e),
        })
        .collect()
}

/// The brute-force trace integral on the GPU: one invocation per query, every texel of
/// the finest map (a sharp lobe's core on children of its texels, with bilinear lookups
/// across face seams), the same sum in the same order as
/// [`afm_core::integral::BruteForce`]; results agree to f32 rounding (see the parity
/// tests for the stated tolerance).
pub struct GpuBruteForce {
    ctx: Arc<GpuContext>,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    /// Most queries in one dispatch.
    chunk: usize,
}

impl std::fmt::Debug for GpuBruteForce {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuBruteForce")
            .field("adapter", &self.ctx.adapter_info.name)
            .field("chunk", &self.chunk)
            .finish()
    }
}

fn storage_entry(binding: u32, read_only: bool) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Storage { read_only },
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }
}

/// Runs `f` inside validation / out-of-memory / internal error scopes and turns the first
/// captured error into a [`GpuError`], so driver failures surface as `Err` rather than
/// as wgpu's default panicking handler.
fn scoped<T>(
    device: &wgpu::Device,
    what: &'static str,
    f: impl FnOnce() -> Result<T, GpuError>,
) -> Result<T, GpuError> {
    let internal = device.push_error_scope(wgpu::ErrorFilter::Internal);
    let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
    let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let out = f();
    // Scopes pop innermost first.
    let errors = [
        pollster::block_on(validation.pop()),
        pollster::block_on(oom.pop()),
        pollster::block_on(internal.pop()),
    ];
    if let Some(e) = errors.into_iter().flatten().next() {
        return Err(GpuError::Wgpu {
            what,
            message: e.to_string(),
        });
    }
    out
}

impl GpuBruteForce {
    /// Compiles the kernel on `ctx`'s device.
    pub fn new(ctx: Arc<GpuContext>) -> Result<GpuBruteForce, GpuError> {
        let device = &ctx.device;
        let (pipeline, layout) = scoped(device, "compiling trace_brute.wgsl", || {
            let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some("trace_brute.wgsl"),
                source: wgpu::ShaderSource::Wgsl(crate::shaders::TRACE_BRUTE_WGSL.into()),
            });
            let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("trace_brute"),
                entries: &[
                    storage_entry(0, true),
                    storage_entry(1, true),
                    storage_entry(2, true),
                    storage_entry(3, false),
                ],
            });
            let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some("trace_brute"),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            });
            let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some("trace_brute"),
                layout: Some(&pipeline_layout),
                module: &module,
                entry_point: Some("main"),
                compilation_options: Default::default(),
                cache: None,
            });
            Ok((pipeline, layout))
        })?;
        let chunk = Self::max_chunk(&ctx);
        Ok(GpuBruteForce {
            ctx,
            pipeline,
            layout,
            chunk,
        })
    }

    /// The most queries one dispatch may take on this device: bounded by the workgroup
    /// count per dimension and by the binding size of the query and output buffers.
    pub fn max_chunk(ctx: &GpuContext) -> usize {
        let limits = ctx.device.limits();
        let binding = limits
            .max_storage_buffer_binding_size
            .min(limits.max_buffer_size)
            .min(MAX_BINDING_BYTES);
        let by_groups =
            limits.max_compute_workgroups_per_dimension.min(65_535) as u64 * WORKGROUP_SIZE as u64;
        let by_binding = binding / size_of::<GpuQuery>() as u64;
        // Whole workgroups only, so every dispatch but the last is full.
        let n = by_groups.min(by_binding) / WORKGROUP_SIZE as u64 * WORKGROUP_SIZE as u64;
        n.max(WORKGROUP_SIZE as u64) as usize
    }

    /// Limits dispatches to `queries` queries each (at least 1, at most
    /// [`max_chunk`](Self::max_chunk)); results do not depend on it. Mainly for tests of
    /// the chunking.
    pub fn with_chunk_size(mut self, queries: usize) -> GpuBruteForce {
        self.chunk = queries.clamp(1, Self::max_chunk(&self.ctx));
        self
    }

    /// The current number of queries per dispatch.
    pub fn chunk_size(&self) -> usize {
        self.chunk
    }

    /// The device this backend runs on.
    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// [`TraceBackend::radiance`] with the GPU's own error type.
    pub fn radiance_gpu(
        &self,
        env: &Lighting,
        materials: &[Microfacet],
        queries: &[TraceQuery],
    ) -> Result<Vec<Vec3>, GpuError> {
        if let Some(q) = queries
            .iter()
            .find(|q| q.material as usize >= materials.len())
        {
            return Err(GpuError::Invalid(format!(
                "trace query names material {} but only {} materials were given",
                q.material,
                materials.len()
            )));
        }
        if queries.is_empty() {
            return Ok(Vec::new());
        }
        let texels = gpu_texels(env);
        let gpu_materials: Vec<GpuMaterial> = materials.iter().map(GpuMaterial::from).collect();
        let limits = self.ctx.device.limits();
        let max_binding = limits
            .max_storage_buffer_binding_size
            .min(limits.max_buffer_size)
            .min(MAX_BINDING_BYTES);
        for (what, bytes) in [
            ("environment", size_of_val(texels.as_slice())),
            ("material table", size_of_val(gpu_materials.as_slice())),
        ] {
            if bytes as u64 > max_binding {
                return Err(GpuError::Invalid(format!(
                    "the {what} needs {bytes} bytes, more than the {max_binding}-byte storage \
                     binding this device allows"
                )));
            }
        }
        let device = &self.ctx.device;
        let readbacks = scoped(device, "running trace_brute", || {
            // The environment and materials are uploaded once and shared by every chunk.
            let env_buf = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("trace env"),
                contents: bytemuck::cast_slice(&texels),
                usage: wgpu::BufferUsages::STORAGE,
            });
            let mat_buf = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("trace materials"),
                contents: bytemuck::cast_slice(&gpu_materials),
                usage: wgpu::BufferUsages::STORAGE,
            });
            let mut encoder = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("trace_brute"),
            });
            let mut readbacks = Vec::new();
            // Each chunk gets its own query and output buffers (rather than rewriting one
            // buffer per chunk, which `queue.write_buffer` would collapse into the last
            // write before the single submit).
            for chunk in queries.chunks(self.chunk) {
                let gpu_queries: Vec<GpuQuery> = chunk.iter().map(GpuQuery::from).collect();
                let query_buf = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some("trace queries"),
                    contents: bytemuck::cast_slice(&gpu_queries),
                    usage: wgpu::BufferUsages::STORAGE,
                });
                let out_bytes = (chunk.len() * size_of::<[f32; 4]>()) as u64;
                let out_buf = device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("trace radiance"),
                    size: out_bytes,
                    usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
                    mapped_at_creation: false,
                });
                let readback = device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("trace readback"),
                    size: out_bytes,
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                });
                let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("trace_brute"),
                    layout: &self.layout,
                    entries: &[
                        wgpu::BindGroupEntry {
                            binding: 0,
                            resource: env_buf.as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 1,
                            resource: mat_buf.as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 2,
                            resource: query_buf.as_entire_binding(),
                        },
                        wgpu::BindGroupEntry {
                            binding: 3,
                            resource: out_buf.as_entire_binding(),
                        },
                    ],
                });
                {
                    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some("trace_brute"),
                        timestamp_writes: None,
                    });
                    pass.set_pipeline(&self.pipeline);
                    pass.set_bind_group(0, &bind_group, &[]);
                    pass.dispatch_workgroups((chunk.len() as u32).div_ceil(WORKGROUP_SIZE), 1, 1);
                }
                encoder.copy_buffer_to_buffer(&out_buf, 0, &readback, 0, out_bytes);
                readbacks.push((readback, chunk.len()));
            }
            self.ctx.queue.submit([encoder.finish()]);
            Ok(readbacks)
        })?;
        self.read_back(readbacks, queries.len())
    }

    /// Maps every read-back buffer, waits once, and concatenates the chunks in order.
    fn read_back(
        &self,
        readbacks: Vec<(wgpu::Buffer, usize)>,
        total: usize,
    ) -> Result<Vec<Vec3>, GpuError> {
        let (tx, rx) = mpsc::channel();
        for (index, (buf, _)) in readbacks.iter().enumerate() {
            let tx = tx.clone();
            buf.map_async(wgpu::MapMode::Read, .., move |r| {
                // The receiver is only gone if read_back already returned an error.
                let _ = tx.send((index, r));
            });
        }
        drop(tx);
        self.ctx.device.poll(wgpu::PollType::wait_indefinitely())?;
        // After a full wait every mapping is done, but a callback may still be running on
        // another thread that polls the same device (its poll can pick ours up), so wait
        // for the stragglers a bounded time; one that never comes means the device was lost
        // mid-way, which must not turn into a hang or a panic.
        let mut mapped = 0;
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
        while mapped < readbacks.len() {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            match rx.recv_timeout(left) {
                Ok((index, r)) => {
                    r.map_err(|e| GpuError::Map(format!("chunk {index}: {e}")))?;
                    mapped += 1;
                }
                Err(_) => break,
            }
        }
        if mapped != readbacks.len() {
            return Err(GpuError::Map(format!(
                "only {mapped} of {} read-back buffers were mapped",
                readbacks.len()
            )));
        }
        let mut out = Vec::with_capacity(total);
        for (buf, len) in &readbacks {
            {
                let view = buf
                    .get_mapped_range(..)
                    .map_err(|e| GpuError::Map(e.to_string()))?;
                let values: &[[f32; 4]] = bytemuck::cast_slice(&view);
                out.extend(values[..*len].iter().map(|v| Vec3::new(v[0], v[1], v[2])));
            }
            buf.unmap();
        }
        if out.len() != total {
            return Err(GpuError::Map(format!(
                "read back {} results for {total} queries",
                out.len()
            )));
        }
        Ok(out)
    }
}

impl TraceBackend for GpuBruteForce {
    fn name(&self) -> String {
        format!("gpu:{}", self.ctx.adapter_info.name)
    }

    fn radiance(
        &self,
        env: &Lighting,
        materials: &[Microfacet],
        queries: &[TraceQuery],
    ) -> afm_core::Result<Vec<Vec3>> {
        Ok(self.radiance_gpu(env, materials, queries)?)
    }
}
