//! The wgpu backend: one process-wide device, a buffer pool, a pipeline cache, and batched
//! command recording (dispatches go into one encoder; a submit happens only when the host needs
//! data or the batch is large). Kernel families live in the files beside this one.

use crate::{Error, Result};
use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};
use wgpu::util::DeviceExt;

/// Which adapters the context may pick.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AdapterChoice {
    /// Hardware GPUs only (what `FPV_DEVICE=auto` uses).
    HardwareOnly,
    /// Any adapter, software ones (lavapipe) included (`FPV_DEVICE=gpu`, the kernel tests).
    Any,
}

/// A WGSL shader file of one kernel family: its source, the `shaders/common/` parts joined in
/// front of it, and the Rust structs of the uniforms its entry points bind.
#[derive(Debug)]
pub struct Shader {
    /// The shader file's stem (`matmul` for `shaders/matmul.wgsl`); the module cache's key.
    pub name: &'static str,
    /// The family's own WGSL (`include_str!` of the shader file).
    pub source: &'static str,
    /// Common parts joined in front of `source`, after the generated constants.
    pub common: &'static [prelude::Common],
    /// The layouts of the uniform structs its entry points bind (checked against the WGSL).
    pub uniforms: &'static [UniformLayout],
}

impl Shader {
    /// The source the device compiles: generated constants, then `common`, then `source`.
    pub fn joined(&self) -> String {
        prelude::join(self.common, self.source)
    }
}

/// A WGSL kernel: its family's shader and an entry point.
#[derive(Clone, Copy, Debug)]
pub struct Kernel {
    /// The shader file holding the entry point.
    pub shader: &'static Shader,
    /// The `@compute` entry point.
    pub entry: &'static str,
}

/// The field list of a `#[repr(C)]` uniform struct, for checking it against its WGSL twin.
#[derive(Clone, Copy, Debug)]
pub struct UniformLayout {
    /// The Rust struct's name.
    pub rust: &'static str,
    /// The WGSL struct's name in the shader.
    pub wgsl: &'static str,
    /// (field name, byte offset) in declaration order.
    pub fields: &'static [(&'static str, usize)],
    /// `size_of` the Rust struct in bytes.
    pub size: usize,
}

/// A kernel's uniform: a `#[repr(C)]` Pod struct whose fields mirror a WGSL struct's members.
/// Implemented by [`uniform!`](crate::uniform), which also records the layout.
pub trait Uniform: bytemuck::Pod {
    /// The struct's layout, checked against the WGSL by the naga test.
    const LAYOUT: UniformLayout;
}

/// Defines a `#[repr(C)]` Pod uniform struct and its [`UniformLayout`]:
/// `uniform! { /// doc \n pub(crate) struct MatmulParams = "Params" { m: u32, ... } }`, where the
/// string is the WGSL struct's name. Fields are u32 / f32 (or arrays of them) laid out as WGSL does.
#[macro_export]
#[doc(hidden)]
macro_rules! uniform {
    ($(#[$m:meta])* $vis:vis struct $name:ident = $wgsl:literal { $($f:ident : $t:ty),* $(,)? }) => {
        $(#[$m])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
        $vis struct $name { $(pub(crate) $f: $t),* }
        impl $crate::backend::gpu::Uniform for $name {
            const LAYOUT: $crate::backend::gpu::UniformLayout = $crate::backend::gpu::UniformLayout {
                rust: stringify!($name),
                wgsl: $wgsl,
                fields: &[$((stringify!($f), ::core::mem::offset_of!($name, $f))),*],
                size: ::core::mem::size_of::<$name>(),
            };
        }
    };
}

/// Every shader of every family (what the naga test validates, joined, and checks uniforms of).
pub fn shaders() -> Vec<&'static Shader> {
    vec![
        &elementwise::SHADER,
        &elementwise::BACKWARD_SHADER,
        &matmul::SHADER,
        &attention::SHADER,
        &attention::BACKWARD_SHADER,
        &reduce::SHADER,
        &reduce::BACKWARD_SHADER,
        &softmax::SHADER,
        &softmax::BACKWARD_SHADER,
        &layer_norm::SHADER,
        &layer_norm::BACKWARD_SHADER,
        &adaln::SHADER,
        &conv2d::SHADER,
        &conv2d::BACKWARD_SHADER,
        &batch_norm::SHADER,
        &group_norm::SHADER,
        &pool::SHADER,
        &pool::BACKWARD_SHADER,
        &fps::SHADER,
        &knn::SHADER,
        &layout::SHADER,
        &layout::BACKWARD_SHADER,
        &adamw::SHADER,
    ]
}

/// Invocations per workgroup of the one-invocation-per-element kernels (`WG_1D` in WGSL).
pub const WG_1D: u32 = 256;
/// Invocations per workgroup of the one-workgroup-per-row kernels: norms, softmax, reductions
/// (`WG_ROW` in WGSL).
pub const WG_ROW: u32 = 128;
/// Shape / stride slots of the broadcasting and strided-copy kernels (`MAX_RANK` in WGSL).
pub const MAX_RANK: usize = 8;

/// Largest workgroup count per dispatch dimension (the WebGPU default limit).
pub const MAX_GROUPS: usize = 65535;

/// Splits `total` workgroups along one dimension into dispatches of at most [`MAX_GROUPS`]:
/// calls `f(first, count)` for each, in order. Kernels add `first` (a params field) to their
/// workgroup id along that dimension.
pub fn for_each_chunk(total: usize, mut f: impl FnMut(usize, usize)) {
    let mut first = 0;
    while first < total {
        let count = (total - first).min(MAX_GROUPS);
        f(first, count);
        first += count;
    }
}

/// Dispatches recorded but not submitted before a submit is forced (bounds encoder memory).
const MAX_PENDING_DISPATCHES: usize = 512;

struct Pending {
    encoder: Option<wgpu::CommandEncoder>,
    dispatches: usize,
}

/// The process-wide wgpu device and its caches.
pub struct GpuContext {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    limits: wgpu::Limits,
    modules: Mutex<HashMap<&'static str, wgpu::ShaderModule>>,
    placeholder: OnceLock<GpuStorage>,
    pipelines: Mutex<HashMap<(&'static str, &'static str), wgpu::ComputePipeline>>,
    pool: Mutex<HashMap<u64, Vec<wgpu::Buffer>>>,
    pending: Mutex<Pending>,
}

static CONTEXT: OnceLock<std::result::Result<GpuContext, String>> = OnceLock::new();

/// The context, created on first use with the best adapter (hardware preferred, software allowed).
pub fn context() -> Result<&'static GpuContext> {
    context_with(AdapterChoice::Any)
}

/// The context, failing when `choice` is `HardwareOnly` and only a software adapter exists.
/// The adapter is picked once per process (hardware first), whatever `choice` is.
pub fn context_with(choice: AdapterChoice) -> Result<&'static GpuContext> {
    let ctx = CONTEXT.get_or_init(GpuContext::new).as_ref().map_err(|e| Error::Gpu(e.clone()))?;
    if choice == AdapterChoice::HardwareOnly && ctx.is_software() {
        return Err(Error::Gpu(format!(
            "only a software adapter is available ({}); set FPV_DEVICE=gpu to use it anyway",
            ctx.describe()
        )));
    }
    Ok(ctx)
}

/// Whether a GPU context can be created with `choice` (creates it on first call).
pub fn is_available(choice: AdapterChoice) -> bool {
    context_with(choice).is_ok()
}

impl GpuContext {
    fn new() -> std::result::Result<GpuContext, String> {
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        if std::env::var("WGPU_BACKEND").is_err() {
            desc.backends = wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12;
        }
        let instance = wgpu::Instance::new(desc);
        let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        let adapter = adapters
                .iter()
                .max_by_key(|a| match a.get_info().device_type {
                    wgpu::DeviceType::DiscreteGpu => 4,
                    wgpu::DeviceType::IntegratedGpu => 3,
                    wgpu::DeviceType::VirtualGpu => 2,
                    wgpu::DeviceType::Other => 1,
                    wgpu::DeviceType::Cpu => 0,
                })
                .cloned()
        .ok_or_else(|| {
            let found: Vec<String> =
                adapters.iter().map(|a| format!("{} ({:?})", a.get_info().name, a.get_info().device_type)).collect();
            format!(
                "no wgpu adapter found (adapters seen: {}); on Linux install a Vulkan driver (mesa-vulkan-drivers for lavapipe)",
                if found.is_empty() { "none".to_string() } else { found.join(", ") }
            )
        })?;
        let info = adapter.get_info();
        let alimits = adapter.limits();
        let mut limits = wgpu::Limits::default();
        limits.max_storage_buffer_binding_size = alimits.max_storage_buffer_binding_size;
        limits.max_buffer_size = alimits.max_buffer_size;
        limits.max_compute_workgroup_storage_size = alimits.max_compute_workgroup_storage_size;
        limits.max_compute_invocations_per_workgroup = alimits.max_compute_invocations_per_workgroup;
        limits.max_compute_workgroup_size_x = alimits.max_compute_workgroup_size_x;
        limits.max_compute_workgroup_size_y = alimits.max_compute_workgroup_size_y;
        limits.max_storage_buffers_per_shader_stage = alimits.max_storage_buffers_per_shader_stage.min(16);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("fpvnet"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| format!("request_device on {}: {e}", info.name))?;
        Ok(GpuContext {
            device,
            queue,
            info,
            limits,
            modules: Mutex::new(HashMap::new()),
            placeholder: OnceLock::new(),
            pipelines: Mutex::new(HashMap::new()),
            pool: Mutex::new(HashMap::new()),
            pending: Mutex::new(Pending { encoder: None, dispatches: 0 }),
        })
    }

    /// Adapter name, type and backend.
    pub fn describe(&self) -> String {
        format!("{} ({:?}, {:?})", self.info.name, self.info.device_type, self.info.backend)
    }

    /// Whether the adapter is a CPU implementation (lavapipe, llvmpipe, WARP).
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// The device limits in force.
    pub fn limits(&self) -> &wgpu::Limits {
        &self.limits
    }

    /// A pooled storage buffer of at least `bytes` (contents undefined).
    pub fn alloc(&'static self, bytes: u64) -> GpuStorage {
        let class = size_class(bytes);
        let reused = self.pool.lock().unwrap().get_mut(&class).and_then(|v| v.pop());
        let buffer = reused.unwrap_or_else(|| {
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: None,
                size: class,
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        });
        GpuStorage { buffer: Some(buffer), bytes, ctx: self }
    }

    /// A buffer holding `data`.
    pub fn upload(&'static self, data: &[u8]) -> GpuStorage {
        // A pooled buffer may still be read by recorded-but-unsubmitted work, and queue writes run
        // before the next submit's commands. Holding the pending lock across submit, alloc and
        // write keeps any other thread from recording a reader of the reused buffer in between.
        let mut pending = self.pending.lock().unwrap();
        Self::submit_locked(&self.queue, &mut pending);
        let s = self.alloc(data.len() as u64);
        if !data.is_empty() {
            let padded = data.len().next_multiple_of(4);
            if padded == data.len() {
                self.queue.write_buffer(s.buffer(), 0, data);
            } else {
                let mut v = data.to_vec();
                v.resize(padded, 0);
                self.queue.write_buffer(s.buffer(), 0, &v);
            }
        }
        drop(pending);
        s
    }

    /// `buffer`, or when it is `None` a 16-byte buffer that stands in for it at its binding. The
    /// one way to bind an absent optional input: the kernel's params say it is absent, so the
    /// stand-in is never read (one shared buffer, never a tensor, so no buffer is viewed under two
    /// element types or bound as both input and output).
    pub fn or_placeholder<'a>(&'static self, buffer: Option<&'a GpuStorage>) -> &'a GpuStorage {
        buffer.unwrap_or_else(|| self.placeholder.get_or_init(|| self.alloc(16)))
    }

    fn pipeline(&self, k: &Kernel) -> wgpu::ComputePipeline {
        let key = (k.shader.name, k.entry);
        if let Some(p) = self.pipelines.lock().unwrap().get(&key) {
            return p.clone();
        }
        let module = {
            let mut modules = self.modules.lock().unwrap();
            modules
                .entry(k.shader.name)
                .or_insert_with(|| {
                    self.device.create_shader_module(wgpu::ShaderModuleDescriptor {
                        label: Some(k.shader.name),
                        source: wgpu::ShaderSource::Wgsl(k.shader.joined().into()),
                    })
                })
                .clone()
        };
        let p = self.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(k.entry),
            layout: None,
            module: &module,
            entry_point: Some(k.entry),
            compilation_options: Default::default(),
            cache: None,
        });
        self.pipelines.lock().unwrap().insert(key, p.clone());
        p
    }

    /// Records one dispatch of `kernel`. Binding `i` (group 0) is `buffers[i]`; `params` is bound
    /// after them as the uniform (padded to 16 bytes). Shaders must read sizes from the params,
    /// never from `arrayLength` (pooled buffers are larger than the tensor).
    pub fn dispatch<P: Uniform>(&self, kernel: &Kernel, buffers: &[&GpuStorage], params: &P, groups: [u32; 3]) {
        if groups.iter().any(|&g| g == 0) {
            return;
        }
        assert!(
            kernel.shader.uniforms.iter().any(|u| u.rust == P::LAYOUT.rust),
            "{} bound to {}.wgsl, which declares no uniform of that layout",
            P::LAYOUT.rust,
            kernel.shader.name
        );
        let pipeline = self.pipeline(kernel);
        let mut bytes = bytemuck::bytes_of(params).to_vec();
        bytes.resize(bytes.len().next_multiple_of(16), 0);
        let uniform = self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("params"),
            contents: &bytes,
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let mut entries: Vec<wgpu::BindGroupEntry> = buffers
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry { binding: i as u32, resource: b.buffer().as_entire_binding() })
            .collect();
        entries.push(wgpu::BindGroupEntry { binding: buffers.len() as u32, resource: uniform.as_entire_binding() });
        let bind_group = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &pipeline.get_bind_group_layout(0),
            entries: &entries,
        });
        let mut pending = self.pending.lock().unwrap();
        let encoder = pending.encoder.get_or_insert_with(|| {
            self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("fpvnet") })
        });
        {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor { label: None, timestamp_writes: None });
            pass.set_pipeline(&pipeline);
            pass.set_bind_group(0, &bind_group, &[]);
            pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
        }
        pending.dispatches += 1;
        if pending.dispatches >= MAX_PENDING_DISPATCHES {
            Self::submit_locked(&self.queue, &mut pending);
        }
    }

    /// Submits the pending encoder. Callers hold the pending lock through the submit: otherwise
    /// another thread could record and submit a newer encoder first, reordering the queue.
    fn submit_locked(queue: &wgpu::Queue, pending: &mut Pending) {
        pending.dispatches = 0;
        if let Some(enc) = pending.encoder.take() {
            queue.submit([enc.finish()]);
        }
    }

    /// Records a buffer-to-buffer copy of `bytes` bytes.
    pub fn copy(&self, src: &GpuStorage, src_offset: u64, dst: &GpuStorage, dst_offset: u64, bytes: u64) {
        if bytes == 0 {
            return;
        }
        let mut pending = self.pending.lock().unwrap();
        let encoder = pending.encoder.get_or_insert_with(|| {
            self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("fpvnet") })
        });
        encoder.copy_buffer_to_buffer(src.buffer(), src_offset, dst.buffer(), dst_offset, bytes);
        pending.dispatches += 1;
    }

    /// Submits recorded work without waiting.
    pub fn flush(&self) {
        let mut pending = self.pending.lock().unwrap();
        Self::submit_locked(&self.queue, &mut pending);
    }

    /// Submits recorded work and waits until the device is idle (for timing).
    pub fn sync(&self) -> Result<()> {
        self.flush();
        self.device
            .poll(wgpu::PollType::Wait { submission_index: None, timeout: None })
            .map_err(|e| Error::Gpu(format!("poll: {e}")))?;
        Ok(())
    }

    fn download(&self, s: &GpuStorage) -> Result<Vec<u8>> {
        let size = s.bytes.next_multiple_of(4);
        if size == 0 {
            return Ok(Vec::new());
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        {
            let mut pending = self.pending.lock().unwrap();
            let encoder = pending.encoder.get_or_insert_with(|| {
                self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("fpvnet") })
            });
            encoder.copy_buffer_to_buffer(s.buffer(), 0, &staging, 0, size);
        }
        self.flush();
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::Wait { submission_index: None, timeout: None })
            .map_err(|e| Error::Gpu(format!("poll: {e}")))?;
        rx.recv()
            .map_err(|_| Error::Gpu("map_async callback never ran".into()))?
            .map_err(|e| Error::Gpu(format!("map_async: {e}")))?;
        let data = slice.get_mapped_range().map_err(|e| Error::Gpu(format!("get_mapped_range: {e:?}")))?;
        let mut out = data.to_vec();
        drop(data);
        staging.unmap();
        out.truncate(s.bytes as usize);
        Ok(out)
    }
}

/// Pool size classes: powers of two from 256 bytes, so reuse is likely and waste is under 2x.
fn size_class(bytes: u64) -> u64 {
    bytes.max(256).next_power_of_two()
}

/// A pooled wgpu buffer holding a tensor's elements; returns to the pool when dropped.
pub struct GpuStorage {
    buffer: Option<wgpu::Buffer>,
    bytes: u64,
    ctx: &'static GpuContext,
}

impl std::fmt::Debug for GpuStorage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "GpuStorage({} bytes)", self.bytes)
    }
}

impl GpuStorage {
    /// The underlying buffer (may be larger than the tensor).
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buffer.as_ref().expect("buffer is present until drop")
    }
    /// Logical size in bytes.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }
    /// The context that owns the buffer.
    pub fn ctx(&self) -> &'static GpuContext {
        self.ctx
    }
    /// Reads the logical bytes back to the host (submits pending work and waits for it).
    pub fn download(&self) -> Result<Vec<u8>> {
        self.ctx.download(self)
    }
}

impl Drop for GpuStorage {
    fn drop(&mut self) {
        if let Some(b) = self.buffer.take() {
            let class = b.size();
            if let Ok(mut pool) = self.ctx.pool.lock() {
                pool.entry(class).or_default().push(b);
            }
        }
    }
}

/// Workgroup counts for `threads` invocations in workgroups of `wg` along x, spilling into y when
/// x would pass the 65535 limit. Shaders compute the linear index as
/// `gid.x + gid.y * num_workgroups.x * WG` and bounds-check it.
pub fn groups_1d(threads: usize, wg: u32) -> [u32; 3] {
    let groups = threads.div_ceil(wg as usize).max(1) as u64;
    if groups <= MAX_GROUPS as u64 {
        [groups as u32, 1, 1]
    } else {
        let y = groups.div_ceil(MAX_GROUPS as u64);
        [groups.div_ceil(y) as u32, y as u32, 1]
    }
}

pub mod prelude;
pub mod elementwise;
pub mod matmul;
pub mod attention;
pub mod reduce;
pub mod softmax;
pub mod layer_norm;
pub mod adaln;
pub mod conv2d;
pub mod batch_norm;
pub mod group_norm;
pub mod pool;
pub mod fps;
pub mod knn;
pub mod layout;
pub mod adamw;
