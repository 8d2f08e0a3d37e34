//! Named parameters and buffers, and the store a model registers them in.
//!
//! Tensors are immutable, so a parameter is a named, shared slot holding its current tensor: the
//! optimiser replaces the tensor ([`Param::set`]) and every module holding the `Param` sees the
//! new value on its next forward. Gradients are keyed by the tensor's id, so look a gradient up
//! with the tensor the forward used (`grads.get(&param.value())` before the update).

use crate::{DType, Device, Error, Result, Tensor};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, RwLock};

struct ParamInner {
    name: String,
    value: RwLock<Tensor>,
    trainable: AtomicBool,
    buffer: bool,
}

/// A named tensor slot: a trainable weight or a buffer (batch-norm running statistics). Clones
/// share the slot.
#[derive(Clone)]
pub struct Param(Arc<ParamInner>);

impl std::fmt::Debug for Param {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let v = self.value();
        write!(f, "Param({}, {:?}{}{})", self.name(), v.shape(), if self.is_buffer() { ", buffer" } else { "" }, if self.is_trainable() { "" } else { ", frozen" })
    }
}

impl Param {
    /// A trainable weight (its tensor requires grad).
    pub fn new(name: impl Into<String>, value: Tensor) -> Param {
        let value = value.detach();
        value.set_requires_grad(true);
        Param(Arc::new(ParamInner { name: name.into(), value: RwLock::new(value), trainable: AtomicBool::new(true), buffer: false }))
    }

    /// A buffer: saved in checkpoints, never trained (its tensor does not require grad).
    pub fn buffer(name: impl Into<String>, value: Tensor) -> Param {
        Param(Arc::new(ParamInner {
            name: name.into(),
            value: RwLock::new(value.detach()),
            trainable: AtomicBool::new(false),
            buffer: true,
        }))
    }

    /// The full dotted name (`blocks.3.attn.qkv.weight`).
    pub fn name(&self) -> &str {
        &self.0.name
    }

    /// The current tensor (a cheap handle).
    pub fn value(&self) -> Tensor {
        self.0.value.read().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Replaces the tensor; errors unless the shape and dtype match. The stored tensor is a fresh
    /// leaf (detached), requiring grad exactly when the parameter is trainable.
    pub fn set(&self, value: Tensor) -> Result<()> {
        let mut slot = self.0.value.write().unwrap_or_else(|e| e.into_inner());
        if value.shape() != slot.shape() || value.dtype() != slot.dtype() {
            return Err(Error::shape(
                "Param::set",
                format!("{}: expected {:?} {:?}, found {:?} {:?}", self.name(), slot.shape(), slot.dtype(), value.shape(), value.dtype()),
            ));
        }
        let value = value.detach();
        value.set_requires_grad(self.is_trainable());
        *slot = value;
        Ok(())
    }

    /// Whether the optimiser updates it (false for buffers and frozen weights).
    pub fn is_trainable(&self) -> bool {
        self.0.trainable.load(Ordering::Relaxed)
    }

    /// Freezes (`false`) or unfreezes a weight; buffers stay untrainable. A frozen weight's tensor
    /// stops requiring grad, so forwards stop recording through it.
    pub fn set_trainable(&self, on: bool) {
        let on = on && !self.0.buffer;
        self.0.trainable.store(on, Ordering::Relaxed);
        self.value().set_requires_grad(on);
    }

    /// Whether this is a buffer rather than a weight.
    pub fn is_buffer(&self) -> bool {
        self.0.buffer
    }

    /// The current tensor's shape.
    pub fn shape(&self) -> Vec<usize> {
        self.value().shape().to_vec()
    }

    /// The current tensor's device.
    pub fn device(&self) -> Device {
        self.value().device()
    }

    /// The current tensor's dtype.
    pub fn dtype(&self) -> DType {
        self.value().dtype()
    }
}

#[derive(Default)]
struct StoreInner {
    order: Vec<Param>,
    index: HashMap<String, usize>,
}

/// Every parameter and buffer of a model, in registration order, by unique name. Clones share it.
#[derive(Clone, Default)]
pub struct ParamStore(Arc<Mutex<StoreInner>>);

impl std::fmt::Debug for ParamStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ParamStore({} entries)", self.len())
    }
}

impl ParamStore {
    /// An empty store.
    pub fn new() -> ParamStore {
        ParamStore::default()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, StoreInner> {
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Registers `p`; errors on a duplicate name.
    pub fn add(&self, p: Param) -> Result<Param> {
        let mut s = self.lock();
        if s.index.contains_key(p.name()) {
            return Err(Error::invalid("ParamStore::add", format!("duplicate parameter name {:?}", p.name())));
        }
        let i = s.order.len();
        s.index.insert(p.name().to_string(), i);
        s.order.push(p.clone());
        Ok(p)
    }

    /// The entry named `name`.
    pub fn get(&self, name: &str) -> Option<Param> {
        let s = self.lock();
        s.index.get(name).map(|&i| s.order[i].clone())
    }

    /// All entries (weights and buffers) in registration order.
    pub fn all(&self) -> Vec<Param> {
        self.lock().order.clone()
    }

    /// Weights (trainable or frozen), no buffers.
    pub fn weights(&self) -> Vec<Param> {
        self.all().into_iter().filter(|p| !p.is_buffer()).collect()
    }

    /// Trainable weights: what the optimiser gets.
    pub fn trainable(&self) -> Vec<Param> {
        self.all().into_iter().filter(|p| p.is_trainable()).collect()
    }

    /// Buffers only.
    pub fn buffers(&self) -> Vec<Param> {
        self.all().into_iter().filter(|p| p.is_buffer()).collect()
    }

    /// Number of entries.
    pub fn len(&self) -> usize {
        self.lock().order.len()
    }

    /// Whether the store is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Total elements of the weights (buffers excluded).
    pub fn num_weight_elements(&self) -> usize {
        self.weights().iter().map(|p| p.value().numel()).sum()
    }

    /// Freezes every weight whose name is `prefix` or starts with `prefix.`; returns how many.
    pub fn freeze(&self, prefix: &str) -> usize {
        self.set_trainable_under(prefix, false)
    }

    /// Unfreezes every weight under `prefix` (see [`ParamStore::freeze`]); returns how many.
    pub fn unfreeze(&self, prefix: &str) -> usize {
        self.set_trainable_under(prefix, true)
    }

    fn set_trainable_under(&self, prefix: &str, on: bool) -> usize {
        let mut n = 0;
        for p in self.weights() {
            let name = p.name();
            if prefix.is_empty() || name == prefix || (name.starts_with(prefix) && name[prefix.len()..].starts_with('.')) {
                p.set_trainable(on);
                n += 1;
            }
        }
        n
    }
}
