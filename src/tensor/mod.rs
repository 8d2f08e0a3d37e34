//! `Tensor`: an n-dimensional, contiguous, row-major array on the CPU or on a wgpu device.
//!
//! A tensor is a cheap handle (`Arc`) to immutable storage plus a shape. Ops never write into an
//! existing tensor; they return new ones, which is what lets autodiff keep inputs alive safely.

mod error;

pub use error::{Error, Result};

use crate::autograd::Node;
use crate::backend::gpu::{self, GpuStorage};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

/// Element type. Indices (FPS, KNN, gather) and masks are `U32`; everything else is `F32`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    /// 32-bit float.
    F32,
    /// 32-bit unsigned integer (indices, boolean masks as 0/1).
    U32,
}

/// Where a tensor lives.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Device {
    /// Host memory; kernels in `backend::cpu`.
    Cpu,
    /// The process-wide wgpu device; kernels in `backend::gpu` and `shaders/`.
    Gpu,
}

impl Device {
    /// Parses `cpu`, `gpu` or `auto` (see [`Device::from_env`]).
    pub fn from_name(name: &str) -> Result<Device> {
        match name.trim().to_ascii_lowercase().as_str() {
            "cpu" => Ok(Device::Cpu),
            "gpu" => {
                gpu::context_with(gpu::AdapterChoice::Any)?;
                Ok(Device::Gpu)
            }
            "auto" | "" => match gpu::context_with(gpu::AdapterChoice::HardwareOnly) {
                Ok(_) => Ok(Device::Gpu),
                Err(_) => Ok(Device::Cpu),
            },
            other => Err(Error::Device {
                op: "device",
                detail: format!("expected one of cpu, gpu, auto; found {other:?}"),
            }),
        }
    }

    /// Device from `FPV_DEVICE=cpu|gpu|auto` (default `auto`: a hardware GPU adapter if one exists,
    /// else the CPU; a software adapter such as lavapipe only when `gpu` is asked for).
    pub fn from_env() -> Result<Device> {
        Device::from_name(&std::env::var("FPV_DEVICE").unwrap_or_default())
    }

    /// A one-line description (adapter name and type for the GPU).
    pub fn describe(&self) -> String {
        match self {
            Device::Cpu => format!("cpu ({} threads)", rayon::current_num_threads()),
            Device::Gpu => match gpu::context() {
                Ok(ctx) => format!("gpu: {}", ctx.describe()),
                Err(e) => format!("gpu unavailable: {e}"),
            },
        }
    }
}

/// Host-side data.
#[derive(Clone, Debug)]
pub enum CpuStorage {
    /// f32 elements.
    F32(Vec<f32>),
    /// u32 elements.
    U32(Vec<u32>),
}

/// A tensor's data on one device.
#[derive(Debug)]
pub enum Storage {
    /// Host memory.
    Cpu(CpuStorage),
    /// A pooled wgpu buffer.
    Gpu(GpuStorage),
}

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

struct Inner {
    id: u64,
    storage: Arc<Storage>,
    shape: Vec<usize>,
    dtype: DType,
    requires_grad: AtomicBool,
    node: Option<Arc<Node>>,
}

/// An n-dimensional array; clone is cheap and shares the data.
#[derive(Clone)]
pub struct Tensor(Arc<Inner>);

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Tensor({:?}, {:?}, {:?})", self.shape(), self.dtype(), self.device())
    }
}

/// Number of elements of a shape.
pub fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}

/// The little-endian 32-bit words of read-back bytes (a `Vec<u8>` need not be 4-aligned, so no
/// in-place cast).
fn words(bytes: &[u8]) -> impl Iterator<Item = u32> + '_ {
    bytes.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
}

/// Row-major strides of a contiguous shape.
pub fn strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}

impl Tensor {
    /// Wraps storage the caller has checked against `shape`.
    pub fn from_storage(storage: Storage, shape: &[usize], dtype: DType) -> Tensor {
        Tensor(Arc::new(Inner {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            storage: Arc::new(storage),
            shape: shape.to_vec(),
            dtype,
            requires_grad: AtomicBool::new(false),
            node: None,
        }))
    }

    /// An f32 tensor from host data.
    pub fn from_vec(data: Vec<f32>, shape: &[usize], device: Device) -> Result<Tensor> {
        if data.len() != numel(shape) {
            return Err(Error::shape(
                "from_vec",
                format!("shape {shape:?} needs {} elements, found {}", numel(shape), data.len()),
            ));
        }
        Tensor::from_storage(Storage::Cpu(CpuStorage::F32(data)), shape, DType::F32).to_device(device)
    }

    /// A u32 tensor (indices, masks) from host data.
    pub fn from_u32(data: Vec<u32>, shape: &[usize], device: Device) -> Result<Tensor> {
        if data.len() != numel(shape) {
            return Err(Error::shape(
                "from_u32",
                format!("shape {shape:?} needs {} elements, found {}", numel(shape), data.len()),
            ));
        }
        Tensor::from_storage(Storage::Cpu(CpuStorage::U32(data)), shape, DType::U32).to_device(device)
    }

    /// An f32 tensor filled with `value`.
    pub fn full(shape: &[usize], value: f32, device: Device) -> Result<Tensor> {
        Tensor::from_vec(vec![value; numel(shape)], shape, device)
    }

    /// An f32 tensor of zeros.
    pub fn zeros(shape: &[usize], device: Device) -> Result<Tensor> {
        Tensor::full(shape, 0.0, device)
    }

    /// A process-unique id (autodiff keys gradients by it).
    pub fn id(&self) -> u64 {
        self.0.id
    }
    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.0.shape
    }
    /// Number of dimensions.
    pub fn rank(&self) -> usize {
        self.0.shape.len()
    }
    /// Number of elements.
    pub fn numel(&self) -> usize {
        numel(&self.0.shape)
    }
    /// Element type.
    pub fn dtype(&self) -> DType {
        self.0.dtype
    }
    /// The storage.
    pub fn storage(&self) -> &Storage {
        &self.0.storage
    }
    /// Where the data lives.
    pub fn device(&self) -> Device {
        match *self.0.storage {
            Storage::Cpu(_) => Device::Cpu,
            Storage::Gpu(_) => Device::Gpu,
        }
    }

    /// Host f32 data, borrowing; an error for GPU or u32 tensors.
    pub fn cpu_f32(&self) -> Result<&[f32]> {
        match &*self.0.storage {
            Storage::Cpu(CpuStorage::F32(v)) => Ok(v),
            Storage::Cpu(CpuStorage::U32(_)) => {
                Err(Error::DType { op: "cpu_f32", expected: DType::F32, found: DType::U32 })
            }
            Storage::Gpu(_) => Err(Error::Device { op: "cpu_f32", detail: "tensor is on the gpu".into() }),
        }
    }

    /// Host u32 data, borrowing; an error for GPU or f32 tensors.
    pub fn cpu_u32(&self) -> Result<&[u32]> {
        match &*self.0.storage {
            Storage::Cpu(CpuStorage::U32(v)) => Ok(v),
            Storage::Cpu(CpuStorage::F32(_)) => {
                Err(Error::DType { op: "cpu_u32", expected: DType::U32, found: DType::F32 })
            }
            Storage::Gpu(_) => Err(Error::Device { op: "cpu_u32", detail: "tensor is on the gpu".into() }),
        }
    }

    /// The wgpu buffer; an error for CPU tensors.
    pub fn gpu_storage(&self) -> Result<&GpuStorage> {
        match &*self.0.storage {
            Storage::Gpu(g) => Ok(g),
            Storage::Cpu(_) => Err(Error::Device { op: "gpu_storage", detail: "tensor is on the cpu".into() }),
        }
    }

    /// Copies the data to the host as f32 (reads back from the GPU, waiting for queued work).
    pub fn to_vec_f32(&self) -> Result<Vec<f32>> {
        self.expect_dtype("to_vec_f32", DType::F32)?;
        match &*self.0.storage {
            Storage::Cpu(CpuStorage::F32(v)) => Ok(v.clone()),
            Storage::Gpu(g) => Ok(words(&g.download()?).map(f32::from_bits).collect()),
            Storage::Cpu(CpuStorage::U32(_)) => unreachable!("dtype checked above"),
        }
    }

    /// Copies the data to the host as u32.
    pub fn to_vec_u32(&self) -> Result<Vec<u32>> {
        self.expect_dtype("to_vec_u32", DType::U32)?;
        match &*self.0.storage {
            Storage::Cpu(CpuStorage::U32(v)) => Ok(v.clone()),
            Storage::Gpu(g) => Ok(words(&g.download()?).collect()),
            Storage::Cpu(CpuStorage::F32(_)) => unreachable!("dtype checked above"),
        }
    }

    /// The single element of a one-element f32 tensor.
    pub fn item(&self) -> Result<f32> {
        if self.numel() != 1 {
            return Err(Error::shape("item", format!("expected one element, found shape {:?}", self.shape())));
        }
        Ok(self.to_vec_f32()?[0])
    }

    /// The same data on `device` (a no-op handle clone when it is already there).
    pub fn to_device(&self, device: Device) -> Result<Tensor> {
        if self.device() == device {
            return Ok(self.clone());
        }
        let storage = match (&*self.0.storage, device) {
            (Storage::Cpu(c), Device::Gpu) => {
                let ctx = gpu::context()?;
                let bytes: &[u8] = match c {
                    CpuStorage::F32(v) => bytemuck::cast_slice(v),
                    CpuStorage::U32(v) => bytemuck::cast_slice(v),
                };
                Storage::Gpu(ctx.upload(bytes))
            }
            (Storage::Gpu(g), Device::Cpu) => {
                let bytes = g.download()?;
                Storage::Cpu(match self.dtype() {
                    DType::F32 => CpuStorage::F32(words(&bytes).map(f32::from_bits).collect()),
                    DType::U32 => CpuStorage::U32(words(&bytes).collect()),
                })
            }
            _ => unreachable!("same-device case returned above"),
        };
        Ok(Tensor::from_storage(storage, self.shape(), self.dtype()))
    }

    /// Errors unless the dtype is `want`.
    pub fn expect_dtype(&self, op: &'static str, want: DType) -> Result<()> {
        if self.dtype() != want {
            return Err(Error::DType { op, expected: want, found: self.dtype() });
        }
        Ok(())
    }

    /// The same storage under a new shape with as many elements (no copy; no autodiff record —
    /// `ops::reshape` is the differentiable version).
    pub fn reshape_view(&self, shape: &[usize]) -> Result<Tensor> {
        if numel(shape) != self.numel() {
            return Err(Error::shape(
                "reshape",
                format!("cannot view shape {:?} ({} elements) as {shape:?}", self.shape(), self.numel()),
            ));
        }
        Ok(Tensor(Arc::new(Inner {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            storage: self.0.storage.clone(),
            shape: shape.to_vec(),
            dtype: self.dtype(),
            requires_grad: AtomicBool::new(false),
            node: None,
        })))
    }

    /// A handle to the same data that autodiff does not track.
    pub fn detach(&self) -> Tensor {
        Tensor(Arc::new(Inner {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            storage: self.0.storage.clone(),
            shape: self.0.shape.clone(),
            dtype: self.dtype(),
            requires_grad: AtomicBool::new(false),
            node: None,
        }))
    }

    /// Marks this tensor as a leaf whose gradient autodiff computes (parameters, inputs).
    pub fn set_requires_grad(&self, on: bool) {
        self.0.requires_grad.store(on, Ordering::Relaxed);
    }

    /// Whether gradients flow to or through this tensor.
    pub fn requires_grad(&self) -> bool {
        self.0.requires_grad.load(Ordering::Relaxed) || self.0.node.is_some()
    }

    /// Whether this tensor is a leaf marked with [`Tensor::set_requires_grad`].
    pub fn is_grad_leaf(&self) -> bool {
        self.0.requires_grad.load(Ordering::Relaxed) && self.0.node.is_none()
    }

    /// The op that produced this tensor, when autodiff recorded one.
    pub fn node(&self) -> Option<&Arc<Node>> {
        self.0.node.as_ref()
    }

    /// This tensor's data with `node` as its producer (used by `autograd::record`).
    pub(crate) fn with_node(self, node: Node) -> Tensor {
        match Arc::try_unwrap(self.0) {
            Ok(mut inner) => {
                inner.node = Some(Arc::new(node));
                Tensor(Arc::new(inner))
            }
            Err(shared) => Tensor(Arc::new(Inner {
                id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
                storage: shared.storage.clone(),
                shape: shared.shape.clone(),
                dtype: shared.dtype,
                requires_grad: AtomicBool::new(false),
                node: Some(Arc::new(node)),
            })),
        }
    }
}
