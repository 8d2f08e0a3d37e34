//! The backward pass: reverse topological order over recorded nodes, gradient accumulation.

use super::no_grad;
use crate::ops::elementwise as ew;
use crate::{DType, Error, Result, Tensor};
use std::collections::{HashMap, HashSet};

/// Gradients of a backward pass, keyed by tensor id: one per leaf (`set_requires_grad(true)`)
/// that the loss depends on. Each gradient has its tensor's shape and lives on its device.
#[derive(Default)]
pub struct Gradients {
    map: HashMap<u64, Tensor>,
}

impl std::fmt::Debug for Gradients {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Gradients({} tensors)", self.map.len())
    }
}

impl Gradients {
    /// An empty map.
    pub fn new() -> Gradients {
        Gradients::default()
    }
    /// The gradient of `t`, if the loss depends on it.
    pub fn get(&self, t: &Tensor) -> Option<&Tensor> {
        self.map.get(&t.id())
    }
    /// The gradient of the tensor with id `id`.
    pub fn get_id(&self, id: u64) -> Option<&Tensor> {
        self.map.get(&id)
    }
    /// Sets (replaces) the gradient of `t` (clipping, tests).
    pub fn insert(&mut self, t: &Tensor, grad: Tensor) {
        self.map.insert(t.id(), grad);
    }
    /// Removes and returns the gradient of `t`.
    pub fn remove(&mut self, t: &Tensor) -> Option<Tensor> {
        self.map.remove(&t.id())
    }
    /// Number of gradients held.
    pub fn len(&self) -> usize {
        self.map.len()
    }
    /// Whether no gradient is held.
    pub fn is_empty(&self) -> bool {
        self.map.is_empty()
    }
    /// Adds `other`'s gradients into these (gradient accumulation over micro-batches; both
    /// passes must have used the same parameter tensors).
    pub fn accumulate(&mut self, other: Gradients) -> Result<()> {
        no_grad(|| {
            for (id, g) in other.map {
                let merged = match self.map.remove(&id) {
                    Some(prev) => ew::add(&prev, &g)?,
                    None => g,
                };
                self.map.insert(id, merged);
            }
            Ok(())
        })
    }
    /// (tensor id, gradient) pairs in no particular order.
    pub fn iter(&self) -> impl Iterator<Item = (u64, &Tensor)> {
        self.map.iter().map(|(k, v)| (*k, v))
    }
}

/// Gradients of a one-element `loss` (seeded with 1) with respect to every leaf it depends on.
/// Equivalent to PyTorch's `loss.backward()` followed by reading `.grad` of each leaf.
pub fn backward(loss: &Tensor) -> Result<Gradients> {
    if loss.numel() != 1 {
        return Err(Error::shape(
            "backward",
            format!("expected a one-element loss, found shape {:?}; use backward_with for a seed gradient", loss.shape()),
        ));
    }
    loss.expect_dtype("backward", DType::F32)?;
    let seed = Tensor::full(loss.shape(), 1.0, loss.device())?;
    backward_with(loss, &seed)
}

/// Vector-Jacobian product: gradients of sum(root * grad) with respect to every leaf `root`
/// depends on. `grad` has `root`'s shape and device. Backward closures run under
/// [`no_grad`](super::no_grad), so no graph is recorded for the gradients themselves.
pub fn backward_with(root: &Tensor, grad: &Tensor) -> Result<Gradients> {
    if root.shape() != grad.shape() {
        return Err(Error::shape("backward", format!("seed gradient {:?} does not match root {:?}", grad.shape(), root.shape())));
    }
    if root.device() != grad.device() {
        return Err(Error::Device {
            op: "backward",
            detail: format!("seed gradient on {:?}, root on {:?}", grad.device(), root.device()),
        });
    }
    let (order, leaves) = topo_order(root);
    no_grad(|| {
        let mut pending: HashMap<u64, Tensor> = HashMap::new();
        pending.insert(root.id(), grad.clone());
        // `order` lists inputs before their consumers; walk it from the root down.
        for t in order.iter().rev() {
            let Some(g) = pending.remove(&t.id()) else { continue };
            let node = t.node().expect("topo_order only lists tensors with nodes");
            let grads = super::profile::backward(node.op, &node.inputs, || (node.backward)(&g))?;
            drop(g);
            if grads.len() != node.inputs.len() {
                return Err(Error::invalid(
                    node.op,
                    format!("backward returned {} gradients for {} inputs", grads.len(), node.inputs.len()),
                ));
            }
            for (input, gi) in node.inputs.iter().zip(grads) {
                let Some(gi) = gi else { continue };
                if !input.requires_grad() {
                    continue;
                }
                check_grad(node.op, input, &gi)?;
                super::profile::backward("(gradient accumulation)", std::slice::from_ref(input), || accumulate(&mut pending, input, gi))?;
            }
        }
        pending.retain(|id, _| leaves.contains(id));
        Ok(Gradients { map: pending })
    })
}

fn check_grad(op: &'static str, input: &Tensor, g: &Tensor) -> Result<()> {
    if g.shape() != input.shape() {
        return Err(Error::shape(op, format!("backward gave a gradient of shape {:?} for an input of shape {:?}", g.shape(), input.shape())));
    }
    if g.device() != input.device() {
        return Err(Error::Device {
            op,
            detail: format!("backward gave a gradient on {:?} for an input on {:?}", g.device(), input.device()),
        });
    }
    Ok(())
}

fn accumulate(pending: &mut HashMap<u64, Tensor>, t: &Tensor, g: Tensor) -> Result<()> {
    match pending.remove(&t.id()) {
        Some(prev) => {
            pending.insert(t.id(), ew::add(&prev, &g)?);
        }
        None => {
            pending.insert(t.id(), g);
        }
    }
    Ok(())
}

/// Tensors with nodes reachable from `root` through inputs that need gradients, each after all of
/// its inputs (post-order, iterative DFS), and the ids of the leaves reached.
fn topo_order(root: &Tensor) -> (Vec<Tensor>, HashSet<u64>) {
    let mut order = Vec::new();
    let mut leaves = HashSet::new();
    let mut visited: HashSet<u64> = HashSet::new();
    // (tensor, index of the next input to visit)
    let mut stack: Vec<(Tensor, usize)> = Vec::new();
    if root.is_grad_leaf() {
        leaves.insert(root.id());
    }
    if root.node().is_some() {
        visited.insert(root.id());
        stack.push((root.clone(), 0));
    }
    while let Some((t, i)) = stack.last_mut() {
        let node = t.node().expect("only tensors with nodes are pushed").clone();
        if *i < node.inputs.len() {
            let input = &node.inputs[*i];
            *i += 1;
            if !input.requires_grad() {
                continue;
            }
            if input.is_grad_leaf() {
                leaves.insert(input.id());
            } else if input.node().is_some() && visited.insert(input.id()) {
                stack.push((input.clone(), 0));
            }
        } else {
            let (t, _) = stack.pop().expect("stack is not empty");
            order.push(t);
        }
    }
    (order, leaves)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autograd::no_grad;
    use crate::Device;

    fn leaf(v: Vec<f32>, shape: &[usize]) -> Tensor {
        let t = Tensor::from_vec(v, shape, Device::Cpu).unwrap();
        t.set_requires_grad(true);
        t
    }

    #[test]
    fn product_rule_and_accumulation() {
        // y = x * x + x  ->  dy/dx = 2x + 1 (x used three times).
        let x = leaf(vec![1.0, -2.0, 3.0], &[3]);
        let y = ew::add(&ew::mul(&x, &x).unwrap(), &x).unwrap();
        let g = backward_with(&y, &Tensor::full(&[3], 1.0, Device::Cpu).unwrap()).unwrap();
        assert_eq!(g.get(&x).unwrap().to_vec_f32().unwrap(), vec![3.0, -3.0, 7.0]);
        assert_eq!(g.len(), 1);
        let mut acc = g;
        let y2 = ew::mul_scalar(&x, 2.0).unwrap();
        acc.accumulate(backward_with(&y2, &Tensor::full(&[3], 1.0, Device::Cpu).unwrap()).unwrap()).unwrap();
        assert_eq!(acc.get(&x).unwrap().to_vec_f32().unwrap(), vec![5.0, -1.0, 9.0]);
    }

    #[test]
    fn broadcast_gradient_is_summed() {
        let a = leaf(vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &[2, 3]);
        let b = leaf(vec![10.0, 20.0, 30.0], &[3]);
        let y = ew::mul(&a, &b).unwrap();
        let loss = ew::sum_to_shape(&y, &[]).unwrap();
        let g = backward(&loss).unwrap();
        assert_eq!(g.get(&b).unwrap().to_vec_f32().unwrap(), vec![5.0, 7.0, 9.0]);
        assert_eq!(g.get(&a).unwrap().to_vec_f32().unwrap(), vec![10.0, 20.0, 30.0, 10.0, 20.0, 30.0]);
    }

    #[test]
    fn no_grad_and_non_leaves() {
        let x = leaf(vec![1.0, 2.0], &[2]);
        let c = Tensor::from_vec(vec![5.0, 5.0], &[2], Device::Cpu).unwrap();
        let y = no_grad(|| ew::mul(&x, &c).unwrap());
        assert!(y.node().is_none() && !y.requires_grad());
        let z = ew::mul(&x, &c).unwrap();
        let g = backward(&ew::sum_to_shape(&z, &[1]).unwrap()).unwrap();
        assert!(g.get(&c).is_none(), "constants get no gradient");
        assert_eq!(g.get(&x).unwrap().to_vec_f32().unwrap(), vec![5.0, 5.0]);
        assert!(backward(&z).is_err(), "two-element loss needs a seed");
    }

    #[test]
    fn deep_chain_does_not_overflow() {
        // 20k nodes deep: a recursive walk would overflow the test thread's stack.
        let x = leaf(vec![0.5], &[1]);
        let mut y = x.clone();
        for _ in 0..20_000 {
            y = ew::add_scalar(&y, 1e-4).unwrap();
        }
        let g = backward(&y).unwrap();
        assert_eq!(g.get(&x).unwrap().to_vec_f32().unwrap(), vec![1.0]);
        // Drop iteratively-built chains from the tail: each drop frees one node.
        drop(g);
        std::mem::forget(y);
    }
}
