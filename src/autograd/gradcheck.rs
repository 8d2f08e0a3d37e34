//! Finite-difference gradient checks, for testing every op's backward.
//!
//! How to check an op's backward (CPU, in the op family's `#[cfg(test)]` module or a test file):
//!
//! ```ignore
//! use fpvnet::autograd::gradcheck;
//! let x = Tensor::from_vec(values, &[2, 3, 4], Device::Cpu)?;
//! let w = Tensor::from_vec(weights, &[4, 5], Device::Cpu)?;
//! // eps = 1e-2 (f32 central differences), atol = 1e-3, rtol = 1e-2.
//! gradcheck(|t| ops::matmul::matmul(&t[0], &t[1]), &[x, w], 1e-2, 1e-3, 1e-2)?;
//! ```
//!
//! The scalar loss is `L = sum(f(inputs) * W)` with `W` a fixed pseudo-random tensor in [-1, 1)
//! (seeded, the same on every run), so every output element and its position matter; `L` is
//! accumulated in f64 on the host. The analytic gradient is one backward pass seeded with `W`; the
//! numeric one is `(L(x + eps e_i) - L(x - eps e_i)) / (2 eps)` for every element `i` of every f32
//! input (u32 inputs such as indices pass through unperturbed and get no gradient). An element
//! passes when `|analytic - numeric| <= atol + rtol * |numeric|`; the error lists every failure
//! (the first 12 in full) with input index, element index, both values.
//!
//! Choosing tolerances in f32: the numeric gradient's rounding error is about
//! `1e-7 * |L| / eps`, its truncation error about `eps^2 * f'''`. With O(1) inputs and outputs of
//! up to a few hundred elements, `eps = 1e-2 .. 1e-3`, `atol = 1e-3 .. 5e-3`, `rtol = 1e-2` work.
//! Keep inputs away from kinks (relu at 0, max ties, clamp bounds) by more than `eps`, and keep
//! shapes small: the check runs `f` twice per input element.
//!
//! [`input_grads`] runs the same forward + seeded backward and returns the gradients, for
//! GPU-vs-CPU parity tests (`kernels_tests::parity(.., |t| input_grads(f, t, seed))`).

use super::{backward_with, no_grad};
use crate::{DType, Device, Error, Result, Tensor};

/// Seed of the loss weights `W` (any fixed value; fixed so failures reproduce).
const WEIGHT_SEED: u64 = 0x5EED_0F_F1;

/// Pseudo-random values in [-1, 1) (xorshift64*), deterministic for a seed.
fn weights(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            let r = s.wrapping_mul(0x2545_F491_4F6C_DD1D);
            (r >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

/// `sum(y * w)` in f64 on the host (reads `y` back if it is on the GPU).
pub fn weighted_sum_f64(y: &Tensor, w: &[f32]) -> Result<f64> {
    let v = y.to_vec_f32()?;
    if v.len() != w.len() {
        return Err(Error::shape("gradcheck", format!("output has {} elements, weights {}", v.len(), w.len())));
    }
    Ok(v.iter().zip(w).map(|(&a, &b)| a as f64 * b as f64).sum())
}

/// Fresh leaf copies of the inputs: f32 ones require grad, u32 ones (indices) do not.
fn leaves(inputs: &[Tensor]) -> Vec<Tensor> {
    inputs
        .iter()
        .map(|t| {
            let l = t.detach();
            l.set_requires_grad(t.dtype() == DType::F32);
            l
        })
        .collect()
}

/// Runs `f` on leaf copies of `inputs` and a backward pass seeded with fixed weights (seed
/// `seed`), returning `[f(inputs), grad_0, grad_1, ...]`: one gradient per f32 input, in order
/// (zeros where the output does not depend on it), on the inputs' device. u32 inputs get no entry.
pub fn input_grads(f: impl Fn(&[Tensor]) -> Result<Tensor>, inputs: &[Tensor], seed: u64) -> Result<Vec<Tensor>> {
    let xs = leaves(inputs);
    let y = f(&xs)?;
    y.expect_dtype("input_grads", DType::F32)?;
    let w = Tensor::from_vec(weights(y.numel(), seed), y.shape(), Device::Cpu)?.to_device(y.device())?;
    let grads = backward_with(&y, &w)?;
    let mut out = vec![y.detach()];
    for x in xs.iter().filter(|x| x.dtype() == DType::F32) {
        out.push(match grads.get(x) {
            Some(g) => g.clone(),
            None => Tensor::zeros(x.shape(), x.device())?,
        });
    }
    Ok(out)
}

/// Checks the backward of `f` against central finite differences on every element of every f32
/// input; `Ok(())` when all pass, else an `Error::Invalid` listing the failures. See the module
/// docs for the loss, the pass criterion and how to choose `eps`, `atol` and `rtol`. Works on
/// either device (the inputs' device), though the GPU pays a read-back per evaluation.
pub fn gradcheck(f: impl Fn(&[Tensor]) -> Result<Tensor>, inputs: &[Tensor], eps: f32, atol: f32, rtol: f32) -> Result<()> {
    if !(eps > 0.0) {
        return Err(Error::invalid("gradcheck", format!("eps must be positive, found {eps}")));
    }
    let analytic = input_grads(&f, inputs, WEIGHT_SEED)?;
    let w = weights(analytic[0].numel(), WEIGHT_SEED);
    let mut failures = Vec::new();
    let mut checked = 0usize;
    let mut worst = 0f64;
    let mut grad_slot = 1;
    for (k, x) in inputs.iter().enumerate() {
        if x.dtype() != DType::F32 {
            continue;
        }
        let ana = analytic[grad_slot].to_vec_f32()?;
        grad_slot += 1;
        let base = x.to_vec_f32()?;
        for i in 0..base.len() {
            let eval = |delta: f32| -> Result<f64> {
                let mut v = base.clone();
                v[i] += delta;
                let xi = Tensor::from_vec(v, x.shape(), Device::Cpu)?.to_device(x.device())?;
                let mut args: Vec<Tensor> = inputs.iter().map(|t| t.detach()).collect();
                args[k] = xi;
                let y = no_grad(|| f(&args))?;
                weighted_sum_f64(&y, &w)
            };
            // The actual step after f32 rounding of x +- eps.
            let h = ((base[i] + eps) as f64 - (base[i] - eps) as f64) / 2.0;
            let num = (eval(eps)? - eval(-eps)?) / (2.0 * h);
            let a = ana[i] as f64;
            let err = (a - num).abs();
            worst = worst.max(err);
            checked += 1;
            if !(err <= atol as f64 + rtol as f64 * num.abs()) {
                failures.push((k, i, a, num));
            }
        }
    }
    if failures.is_empty() {
        return Ok(());
    }
    let mut msg = format!(
        "{} of {checked} gradient elements differ from central differences (eps {eps}, atol {atol}, rtol {rtol}; max |diff| {worst:.3e}):",
        failures.len()
    );
    for (k, i, a, n) in failures.iter().take(12) {
        msg.push_str(&format!("\n  input {k} element {i}: analytic {a:.6e}, numeric {n:.6e}"));
    }
    if failures.len() > 12 {
        msg.push_str(&format!("\n  ... and {} more", failures.len() - 12));
    }
    Err(Error::invalid("gradcheck", msg))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::elementwise::{self as ew, Binary, Unary};

    fn t(v: Vec<f32>, shape: &[usize]) -> Tensor {
        Tensor::from_vec(v, shape, Device::Cpu).unwrap()
    }

    fn vals(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
        weights(n, seed).into_iter().map(|r| lo + (hi - lo) * (r + 1.0) / 2.0).collect()
    }

    /// Values in +-[lo, hi] with random signs: away from 0, where relu/abs have kinks.
    fn away_from_zero(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
        let s = weights(n, seed ^ 7);
        vals(n, seed, lo, hi).into_iter().zip(s).map(|(v, s)| if s < 0.0 { -v } else { v }).collect()
    }

    #[test]
    fn every_unary_op_passes_finite_differences() {
        use Unary::*;
        // f32 central differences, eps 1e-2: tolerance 2e-3 absolute + 1e-2 relative.
        let x = t(away_from_zero(24, 1, 0.1, 2.0), &[2, 3, 4]);
        let pos = t(vals(24, 2, 0.3, 3.0), &[2, 3, 4]);
        // Clamp bounds chosen so no input is within eps of a bound.
        let mut clampable = away_from_zero(24, 3, 0.1, 2.0);
        for v in clampable.iter_mut() {
            if (*v - 0.55).abs() < 0.05 || (*v + 0.55).abs() < 0.05 {
                *v += 0.2;
            }
        }
        let cx = t(clampable, &[24]);
        for op in [Neg, Relu, GeluErf, GeluTanh, Silu, Mish, Exp, Tanh, Sigmoid, Abs, Square, Sin, Cos, AddScalar(0.5), MulScalar(-3.0), Softplus] {
            gradcheck(|i| ew::unary(&i[0], op), &[x.clone()], 1e-2, 2e-3, 1e-2).unwrap_or_else(|e| panic!("{op:?}: {e}"));
        }
        for op in [Log, Sqrt, Rsqrt, Recip, PowScalar(1.7), PowScalar(-0.5)] {
            gradcheck(|i| ew::unary(&i[0], op), &[pos.clone()], 1e-2, 2e-3, 1e-2).unwrap_or_else(|e| panic!("{op:?}: {e}"));
        }
        gradcheck(|i| ew::unary(&i[0], Clamp(-0.55, 0.55)), &[cx], 1e-2, 2e-3, 1e-2).unwrap();
    }

    #[test]
    fn every_binary_op_passes_finite_differences_with_broadcasting() {
        // Same tolerance as the unary check; b kept in [0.5, 2] so division is well conditioned,
        // and a, b drawn from disjoint-enough sets that max/min have no near-ties.
        let shapes: [(&[usize], &[usize]); 5] = [(&[2, 3], &[2, 3]), (&[2, 3, 4], &[4]), (&[2, 3, 4], &[3, 1]), (&[1, 3, 1], &[2, 1, 4]), (&[3], &[])];
        for (n, (sa, sb)) in shapes.iter().enumerate() {
            let na: usize = sa.iter().product();
            let nb: usize = sb.iter().product();
            let a = t(vals(na, 10 + n as u64, -2.0, 2.0), sa);
            let b = t(vals(nb, 20 + n as u64, 0.5, 2.0), sb);
            for op in [Binary::Add, Binary::Sub, Binary::Mul, Binary::Div] {
                gradcheck(|i| ew::binary(&i[0], &i[1], op), &[a.clone(), b.clone()], 1e-2, 2e-3, 1e-2)
                    .unwrap_or_else(|e| panic!("{op:?} {sa:?} {sb:?}: {e}"));
            }
            // max/min: a - 3 lies in [-5, -1] and b in [0.5, 2], so there are no ties.
            for op in [Binary::Maximum, Binary::Minimum] {
                let a_far = ew::add_scalar(&a, -3.0).unwrap().detach();
                gradcheck(|i| ew::binary(&i[0], &i[1], op), &[a_far, b.clone()], 1e-2, 2e-3, 1e-2)
                    .unwrap_or_else(|e| panic!("{op:?} {sa:?} {sb:?}: {e}"));
            }
        }
        // Mixed winners, values separated by more than eps.
        let a = t(vec![0.1, 2.0, -1.0, 3.0, 0.7, -0.2], &[2, 3]);
        let b = t(vec![1.0, 0.3, 0.0], &[3]);
        for op in [Binary::Maximum, Binary::Minimum] {
            gradcheck(|i| ew::binary(&i[0], &i[1], op), &[a.clone(), b.clone()], 1e-2, 2e-3, 1e-2).unwrap();
        }
    }

    #[test]
    fn sum_to_shape_and_reuse_pass_finite_differences() {
        let x = t(vals(24, 5, -1.0, 1.0), &[2, 3, 4]);
        for target in [&[4][..], &[3, 1], &[2, 1, 4], &[], &[1, 1, 1]] {
            gradcheck(|i| ew::sum_to_shape(&i[0], target), &[x.clone()], 1e-2, 2e-3, 1e-2).unwrap();
        }
        // x used in several places: accumulation through add, mul and a unary op.
        gradcheck(|i| ew::mul(&ew::add(&i[0], &ew::tanh(&i[0])?)?, &i[0]), &[x.clone()], 1e-2, 2e-3, 1e-2).unwrap();
    }

    #[test]
    fn a_wrong_backward_is_reported() {
        // `record` with a deliberately wrong derivative (2x instead of 3x^2) must fail the check.
        let f = |i: &[Tensor]| -> Result<Tensor> {
            let x = &i[0];
            let y = crate::autograd::no_grad(|| ew::mul(&ew::mul(x, x)?, x))?;
            let xc = x.clone();
            Ok(crate::autograd::record(y, "cube_wrong", &[x], move |dy| Ok(vec![Some(ew::mul(dy, &ew::mul_scalar(&xc, 2.0)?)?)])))
        };
        let err = gradcheck(f, &[t(vec![1.0, 2.0, 3.0], &[3])], 1e-2, 1e-3, 1e-2).unwrap_err().to_string();
        assert!(err.contains("gradcheck") && err.contains("input 0 element"), "{err}");
    }
}
