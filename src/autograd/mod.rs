//! Reverse-mode autodiff: ops record a [`Node`] on their output when an input needs a gradient.
//!
//! Each op in `src/ops/` calls [`record`] with a closure that maps the output's gradient to its
//! inputs' gradients. [`backward`] walks these nodes in reverse topological order (iteratively,
//! so deep graphs do not overflow the stack) and returns a [`Gradients`] map keyed by tensor id.
//! [`gradcheck`] compares an op's backward with central finite differences.

use crate::{Result, Tensor};
use std::cell::Cell;

/// Maps the gradient of an op's output to one optional gradient per input.
pub type BackwardFn = Box<dyn Fn(&Tensor) -> Result<Vec<Option<Tensor>>> + Send + Sync>;

/// One recorded op: its inputs and how to push a gradient back to them.
pub struct Node {
    /// The op's name, for error messages and debugging.
    pub op: &'static str,
    /// The inputs, kept alive until the backward pass.
    pub inputs: Vec<Tensor>,
    /// Output gradient -> input gradients (same order as `inputs`).
    pub backward: BackwardFn,
}

thread_local! {
    static GRAD_ENABLED: Cell<bool> = const { Cell::new(true) };
}

/// Whether ops on this thread record themselves.
pub fn is_grad_enabled() -> bool {
    GRAD_ENABLED.with(|g| g.get())
}

/// Runs `f` with recording off (inference, optimiser updates).
pub fn no_grad<R>(f: impl FnOnce() -> R) -> R {
    let prev = GRAD_ENABLED.with(|g| g.replace(false));
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            GRAD_ENABLED.with(|g| g.set(self.0));
        }
    }
    let _restore = Restore(prev);
    f()
}

/// Whether an op over `inputs` must record itself.
pub fn needs_grad(inputs: &[&Tensor]) -> bool {
    is_grad_enabled() && inputs.iter().any(|t| t.requires_grad())
}

/// Attaches a backward node to `out` when any input needs a gradient; otherwise returns `out`.
pub fn record(
    out: Tensor,
    op: &'static str,
    inputs: &[&Tensor],
    backward: impl Fn(&Tensor) -> Result<Vec<Option<Tensor>>> + Send + Sync + 'static,
) -> Tensor {
    profile::forward_done(op, inputs);
    if !needs_grad(inputs) {
        return out;
    }
    out.with_node(Node {
        op,
        inputs: inputs.iter().map(|t| (*t).clone()).collect(),
        backward: Box::new(backward),
    })
}

mod engine;
mod gradcheck;
pub mod profile;

pub use crate::ops::elementwise::sum_to_shape;
pub use engine::{backward, backward_with, Gradients};
pub use gradcheck::{gradcheck, input_grads, weighted_sum_f64};
