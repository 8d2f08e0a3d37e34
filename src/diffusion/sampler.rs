//! The exponential sigma schedule and the first-order DDIM sampler (k-diffusion / BESO `ddim`).
//!
//! A DDIM step from `s` to `s_next` is `x <- (s_next / s) x - expm1(-h) D(x; s)` with
//! `h = ln s - ln s_next`, i.e. `x <- r x + (1 - r) D(x; s)`, `r = s_next / s`. The schedule ends
//! at sigma = 0, where `h` is infinite and `r` is 0: that last step is taken as its limit,
//! `x <- D(x; s_last)`, the denoiser's clean estimate at the smallest non-zero sigma (no
//! `ln 0` is ever evaluated). With `n` steps the denoiser runs exactly `n` times.
//!
//! Accuracy note (tested below with the exact denoiser of Gaussian data N(mu, s0^2)): the sampler
//! lands on mu at any step count, but with the 4 steps of DESIGN.md first-order DDIM
//! over-contracts the spread (std 0.45 instead of 1 for s0 = 1, 0.16 instead of 0.5 for
//! s0 = 0.5); it reaches s0 within 1% only at a few hundred steps. For a policy that means
//! 4-step samples sit close to the modes of the learned action distribution.

use super::{randn, Edm};
use crate::ops::elementwise::{add, mul_scalar};
use crate::{Device, Error, Result, Tensor};
use rand::Rng;

/// `n_steps` sigmas spaced uniformly in ln(sigma) from `sigma_max` down to `sigma_min`, then a
/// final 0: `n_steps + 1` values (one step = one interval). One step gives `[sigma_max, 0]`.
pub fn exponential_schedule(n_steps: usize, sigma_min: f32, sigma_max: f32) -> Result<Vec<f32>> {
    if n_steps == 0 || !(sigma_min > 0.0 && sigma_max >= sigma_min && sigma_max.is_finite()) {
        return Err(Error::invalid(
            "exponential_schedule",
            format!("expected n_steps >= 1 and 0 < sigma_min <= sigma_max; found {n_steps}, [{sigma_min}, {sigma_max}]"),
        ));
    }
    let (lo, hi) = ((sigma_min as f64).ln(), (sigma_max as f64).ln());
    let mut s: Vec<f32> = if n_steps == 1 {
        vec![sigma_max]
    } else {
        (0..n_steps).map(|i| (hi + (lo - hi) * i as f64 / (n_steps - 1) as f64).exp() as f32).collect()
    };
    s.push(0.0);
    Ok(s)
}

/// One first-order DDIM step from `sigma` to `sigma_next` given `denoised = D(x; sigma)`;
/// `sigma_next = 0` returns `denoised` (the step's limit).
pub fn ddim_step(x: &Tensor, sigma: f32, sigma_next: f32, denoised: &Tensor) -> Result<Tensor> {
    if !(sigma > 0.0 && sigma_next >= 0.0 && sigma_next <= sigma) {
        return Err(Error::invalid(
            "ddim_step",
            format!("expected sigma > 0 and 0 <= sigma_next <= sigma; found {sigma} -> {sigma_next}"),
        ));
    }
    if x.shape() != denoised.shape() {
        return Err(Error::shape(
            "ddim_step",
            format!("x {:?} and the denoised estimate {:?} differ in shape", x.shape(), denoised.shape()),
        ));
    }
    if sigma_next == 0.0 {
        return Ok(denoised.clone());
    }
    let h = (sigma as f64).ln() - (sigma_next as f64).ln();
    let r = (-h).exp();
    let c = -(-h).exp_m1(); // 1 - r without cancellation for tiny steps.
    add(&mul_scalar(x, r as f32)?, &mul_scalar(denoised, c as f32)?)
}

/// Runs DDIM from `x` (noise at `sigmas[0]`) down the schedule `sigmas` (decreasing, ending at
/// 0 or not), calling `denoiser(x, sigma) = D(x; sigma)` once per step.
pub fn ddim_sample<F>(x: Tensor, sigmas: &[f32], mut denoiser: F) -> Result<Tensor>
where
    F: FnMut(&Tensor, f32) -> Result<Tensor>,
{
    if sigmas.len() < 2 {
        return Err(Error::invalid("ddim_sample", format!("a schedule needs at least 2 sigmas; found {sigmas:?}")));
    }
    let mut x = x;
    for w in sigmas.windows(2) {
        let d = denoiser(&x, w[0])?;
        x = ddim_step(&x, w[0], w[1], &d)?;
    }
    Ok(x)
}

/// Draws a sample of `shape` (`[B, ...]`): starts from N(0, sigma_max^2) noise from `rng`, then
/// `n_steps` DDIM steps on the exponential schedule of `edm`, with the denoiser built from the
/// network `net(c_in x, c_noise [B])` by [`Edm::denoise`]. DESIGN.md uses `n_steps = 4`.
pub fn sample<R, F>(edm: &Edm, shape: &[usize], n_steps: usize, device: Device, rng: &mut R, mut net: F) -> Result<Tensor>
where
    R: Rng + ?Sized,
    F: FnMut(&Tensor, &Tensor) -> Result<Tensor>,
{
    edm.validate()?;
    let sigmas = exponential_schedule(n_steps, edm.sigma_min, edm.sigma_max)?;
    let x = mul_scalar(&randn(rng, shape, device)?, edm.sigma_max)?;
    ddim_sample(x, &sigmas, |x, s| edm.denoise(x, &[s], &mut net))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::elementwise::{mul, sub};
    use rand::rngs::StdRng;
    use rand::SeedableRng;

    /// Per-dimension data distribution N(mu_j, s0_j^2) for the Gaussian tests.
    const MU: [f32; 2] = [0.7, -1.2];
    const S0: [f32; 2] = [1.0, 0.5];
    const N: usize = 20_000;

    /// The exact denoiser of N(mu, s0^2) data: E[x0 | x] = (s0^2 x + s^2 mu) / (s0^2 + s^2).
    fn exact_denoiser(x: &Tensor, s: f32) -> Result<Tensor> {
        let s2 = (s as f64).powi(2);
        let a: Vec<f32> = S0.iter().map(|&v| ((v as f64).powi(2) / ((v as f64).powi(2) + s2)) as f32).collect();
        let b: Vec<f32> = S0
            .iter()
            .zip(MU)
            .map(|(&v, m)| (s2 * m as f64 / ((v as f64).powi(2) + s2)) as f32)
            .collect();
        add(&mul(x, &Tensor::from_vec(a, &[2], x.device())?)?, &Tensor::from_vec(b, &[2], x.device())?)
    }

    /// Column means and standard deviations of an `[N, 2]` tensor.
    fn stats(t: &Tensor) -> [(f64, f64); 2] {
        let v = t.to_vec_f32().unwrap();
        let mut out = [(0.0, 0.0); 2];
        for (j, o) in out.iter_mut().enumerate() {
            let col: Vec<f64> = v.iter().skip(j).step_by(2).map(|&x| x as f64).collect();
            let m = col.iter().sum::<f64>() / col.len() as f64;
            let var = col.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (col.len() - 1) as f64;
            *o = (m, var.sqrt());
        }
        out
    }

    /// Std of DDIM's output for Gaussian data, in closed form: the sampler is linear in x, each
    /// step scales x - mu by r + (1 - r) s0^2 / (s0^2 + s^2), and x starts with std sigma_max.
    fn predicted_std(sigmas: &[f32], s0: f64, sigma_max: f64) -> f64 {
        let mut f = sigma_max;
        for w in sigmas.windows(2) {
            let (s, sn) = (w[0] as f64, w[1] as f64);
            let r = sn / s;
            f *= r + (1.0 - r) * s0 * s0 / (s0 * s0 + s * s);
        }
        f
    }

    fn noise(seed: u64) -> Tensor {
        let mut rng = StdRng::seed_from_u64(seed);
        mul_scalar(&randn(&mut rng, &[N, 2], Device::Cpu).unwrap(), 80.0).unwrap()
    }

    #[test]
    fn exponential_schedule_is_log_linear_and_ends_at_zero() {
        let s = exponential_schedule(4, 0.001, 80.0).unwrap();
        assert_eq!(s.len(), 5);
        assert_eq!(s[4], 0.0);
        let ratio = (0.001f64 / 80.0).powf(1.0 / 3.0);
        for i in 0..4 {
            let want = 80.0 * ratio.powi(i as i32);
            assert!(((s[i] as f64) - want).abs() < 1e-5 * want, "sigma[{i}] = {}, want {want}", s[i]);
        }
        assert_eq!(exponential_schedule(1, 0.001, 80.0).unwrap(), vec![80.0, 0.0]);
        assert!(exponential_schedule(0, 0.001, 80.0).is_err());
        assert!(exponential_schedule(4, 0.0, 80.0).is_err());
    }

    #[test]
    fn ddim_step_matches_the_formula_and_its_limit_at_zero() {
        let x = Tensor::from_vec(vec![2.0, -1.0], &[2], Device::Cpu).unwrap();
        let d = Tensor::from_vec(vec![0.5, 0.25], &[2], Device::Cpu).unwrap();
        let y = ddim_step(&x, 2.0, 0.5, &d).unwrap().to_vec_f32().unwrap();
        // r = 0.25: y = 0.25 x + 0.75 d.
        assert!((y[0] - 0.875).abs() < 1e-6 && (y[1] - (-0.0625)).abs() < 1e-6, "{y:?}");
        assert_eq!(ddim_step(&x, 0.001, 0.0, &d).unwrap().to_vec_f32().unwrap(), vec![0.5, 0.25]);
        assert!(ddim_step(&x, 1.0, 2.0, &d).is_err());
        assert!(ddim_step(&x, 0.0, 0.0, &d).is_err());
    }

    #[test]
    fn ddim_with_the_exact_gaussian_denoiser_lands_on_the_data_distribution() {
        // 500 steps: first-order DDIM has converged, so the samples follow N(mu, s0^2).
        // Tolerances: mean within 0.02 (5 standard errors at N = 20000), std within 2% (the
        // remaining discretisation bias is 0.6%, the standard error of a std 0.5%).
        let sigmas = exponential_schedule(500, 0.001, 80.0).unwrap();
        let out = ddim_sample(noise(11), &sigmas, exact_denoiser).unwrap();
        for (j, (m, sd)) in stats(&out).into_iter().enumerate() {
            assert!((m - MU[j] as f64).abs() < 0.02, "dim {j}: mean {m}, want {}", MU[j]);
            assert!((sd / S0[j] as f64 - 1.0).abs() < 0.02, "dim {j}: std {sd}, want {}", S0[j]);
        }
    }

    #[test]
    fn four_step_ddim_lands_on_the_mean_and_its_predicted_spread() {
        // With the 4 steps DESIGN.md samples with, the mean is still right (the start's offset
        // from mu shrinks by the product of the step factors, < 0.01), but first-order DDIM
        // over-contracts: the std is the closed-form prediction (0.45 for s0 = 1, 0.16 for
        // s0 = 0.5), not s0. Tolerances: mean 0.02; std 3% of the prediction.
        let sigmas = exponential_schedule(4, 0.001, 80.0).unwrap();
        let out = ddim_sample(noise(12), &sigmas, exact_denoiser).unwrap();
        for (j, (m, sd)) in stats(&out).into_iter().enumerate() {
            let want = predicted_std(&sigmas, S0[j] as f64, 80.0);
            assert!((m - MU[j] as f64).abs() < 0.02, "dim {j}: mean {m}, want {}", MU[j]);
            assert!((sd / want - 1.0).abs() < 0.03, "dim {j}: std {sd}, predicted {want}");
            assert!(sd < S0[j] as f64, "dim {j}: 4-step std {sd} should fall short of {}", S0[j]);
        }
    }

    #[test]
    fn sampler_and_loss_on_the_gpu_match_the_cpu() {
        // Skips without an adapter unless REQUIRE_GPU_ADAPTER=1 (as `make test` sets).
        if let Err(e) = crate::backend::gpu::context() {
            assert!(std::env::var("REQUIRE_GPU_ADAPTER").as_deref() != Ok("1"), "no wgpu adapter: {e}");
            eprintln!("skipping the GPU case: {e}");
            return;
        }
        let sigmas = exponential_schedule(4, 0.001, 80.0).unwrap();
        let mut rng = StdRng::seed_from_u64(13);
        let x = mul_scalar(&randn(&mut rng, &[512, 2], Device::Cpu).unwrap(), 80.0).unwrap();
        let cpu = ddim_sample(x.clone(), &sigmas, exact_denoiser).unwrap().to_vec_f32().unwrap();
        let gpu = ddim_sample(x.to_device(Device::Gpu).unwrap(), &sigmas, exact_denoiser).unwrap();
        assert_eq!(gpu.device(), Device::Gpu);
        let gpu = gpu.to_vec_f32().unwrap();
        let max_err = cpu.iter().zip(&gpu).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(max_err < 1e-4, "DDIM GPU vs CPU: max |diff| {max_err}");
        let edm = Edm::default();
        let x0 = mul_scalar(&x, 1.0 / 80.0).unwrap();
        let mut rng = StdRng::seed_from_u64(3);
        let net = |a: &Tensor, _: &Tensor| mul_scalar(a, 0.5);
        let lc = edm.loss(&x0, &mut rng, crate::diffusion::LossWeighting::Edm, net).unwrap().item().unwrap();
        let mut rng = StdRng::seed_from_u64(3);
        let lg = edm
            .loss(&x0.to_device(Device::Gpu).unwrap(), &mut rng, crate::diffusion::LossWeighting::Edm, net)
            .unwrap()
            .item()
            .unwrap();
        assert!((lc - lg).abs() <= 1e-4 * lc.abs(), "EDM loss CPU {lc} vs GPU {lg}");
    }

    #[test]
    fn sample_through_the_preconditioned_network_matches_the_exact_denoiser() {
        // A "network" whose preconditioned output is the exact Gaussian denoiser: F = (D - c_skip x) / c_out
        // with sigma recovered from c_noise = ln(sigma) / 4.
        let edm = Edm::default();
        let net = |xin: &Tensor, c_noise: &Tensor| -> Result<Tensor> {
            let s = (4.0 * c_noise.to_vec_f32()?[0]).exp();
            let p = edm.precond(s);
            let x = mul_scalar(xin, 1.0 / p.c_in)?;
            mul_scalar(&sub(&exact_denoiser(&x, s)?, &mul_scalar(&x, p.c_skip)?)?, 1.0 / p.c_out)
        };
        let mut rng = StdRng::seed_from_u64(12);
        let got = sample(&edm, &[N, 2], 4, Device::Cpu, &mut rng, net).unwrap();
        let sigmas = exponential_schedule(4, 0.001, 80.0).unwrap();
        let want = ddim_sample(noise(12), &sigmas, exact_denoiser).unwrap();
        let (g, w) = (got.to_vec_f32().unwrap(), want.to_vec_f32().unwrap());
        let max_err = g.iter().zip(&w).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(max_err < 1e-3, "sample() vs ddim_sample() with the exact denoiser: max |diff| {max_err}");
    }
}
