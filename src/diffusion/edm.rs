//! EDM preconditioning, the truncated log-logistic training-sigma distribution and the denoising
//! loss.
//!
//! The denoiser is `D(x; s) = c_skip(s) x + c_out(s) F(c_in(s) x, c_noise(s))` with
//! `c_skip = sd^2 / (s^2 + sd^2)`, `c_out = s sd / sqrt(s^2 + sd^2)`, `c_in = 1 / sqrt(s^2 + sd^2)`,
//! `c_noise = ln(s) / 4` (sd = sigma_data). Training sigmas have `ln s ~ Logistic(loc, scale)`
//! truncated to `[sigma_min, sigma_max]` (BESO's `rand_log_logistic`).

use super::randn;
use crate::ops::elementwise::{add, mul, mul_scalar, sub};
use crate::ops::reduce::sum_all;
use crate::{Error, Result, Tensor};
use rand::Rng;

/// The EDM hyper-parameters; `Default` is docs/DESIGN.md §4 (sigma_data 0.5, sigmas in [0.001, 80],
/// log-logistic loc ln 0.5, scale 0.5).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Edm {
    /// Standard deviation of the (normalised) data.
    pub sigma_data: f32,
    /// Smallest noise level (training truncation and the schedule's last non-zero sigma).
    pub sigma_min: f32,
    /// Largest noise level (training truncation and the sampler's starting noise).
    pub sigma_max: f32,
    /// Location of ln(sigma) for training sigmas.
    pub log_loc: f32,
    /// Scale of the logistic distribution of ln(sigma).
    pub log_scale: f32,
}

impl Default for Edm {
    fn default() -> Self {
        Edm { sigma_data: 0.5, sigma_min: 0.001, sigma_max: 80.0, log_loc: 0.5f32.ln(), log_scale: 0.5 }
    }
}

/// The four preconditioning coefficients at one sigma.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Precond {
    /// Weight of the noisy input in the denoiser's output.
    pub c_skip: f32,
    /// Weight of the network's output.
    pub c_out: f32,
    /// Scale of the network's input (unit variance at every sigma).
    pub c_in: f32,
    /// The network's noise-level input, ln(sigma) / 4.
    pub c_noise: f32,
}

/// How the per-sample squared error of `D` against the clean chunk is weighted.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum LossWeighting {
    /// EDM's lambda(s) = 1 / c_out(s)^2, which makes the loss the plain MSE of `F` against its
    /// effective target `(x0 - c_skip x) / c_out` (how BESO computes it; unit-scale at all sigmas).
    #[default]
    Edm,
    /// Unweighted MSE of `D(x)` against `x0` (small sigmas then contribute almost nothing).
    Unit,
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

impl Edm {
    /// Checks that the parameters describe a usable distribution and schedule.
    pub fn validate(&self) -> Result<()> {
        let ok = self.sigma_data > 0.0
            && self.sigma_min > 0.0
            && self.sigma_max > self.sigma_min
            && self.log_scale > 0.0
            && [self.sigma_data, self.sigma_min, self.sigma_max, self.log_loc, self.log_scale]
                .iter()
                .all(|v| v.is_finite());
        if ok {
            Ok(())
        } else {
            Err(Error::invalid(
                "edm",
                format!("expected sigma_data > 0, 0 < sigma_min < sigma_max, log_scale > 0, all finite; found {self:?}"),
            ))
        }
    }

    /// The coefficients at `sigma` (> 0; computed in f64, then rounded).
    pub fn precond(&self, sigma: f32) -> Precond {
        let (s, sd) = (sigma as f64, self.sigma_data as f64);
        let r = (s * s + sd * sd).sqrt();
        Precond {
            c_skip: (sd * sd / (r * r)) as f32,
            c_out: (s * sd / r) as f32,
            c_in: (1.0 / r) as f32,
            c_noise: (s.ln() / 4.0) as f32,
        }
    }

    /// CDF of the untruncated log-logistic distribution at `sigma`.
    fn log_logistic_cdf(&self, sigma: f64) -> f64 {
        sigmoid((sigma.ln() - self.log_loc as f64) / self.log_scale as f64)
    }

    /// CDF of the truncated training-sigma distribution (0 below sigma_min, 1 above sigma_max).
    pub fn sigma_cdf(&self, sigma: f32) -> f64 {
        let lo = self.log_logistic_cdf(self.sigma_min as f64);
        let hi = self.log_logistic_cdf(self.sigma_max as f64);
        ((self.log_logistic_cdf(sigma as f64) - lo) / (hi - lo)).clamp(0.0, 1.0)
    }

    /// The sigma at truncated-distribution quantile `q` in [0, 1] (inverse CDF).
    pub fn sigma_quantile(&self, q: f64) -> f32 {
        let lo = self.log_logistic_cdf(self.sigma_min as f64);
        let hi = self.log_logistic_cdf(self.sigma_max as f64);
        let u = (lo + q.clamp(0.0, 1.0) * (hi - lo)).clamp(f64::MIN_POSITIVE, 1.0 - f64::EPSILON);
        let s = (self.log_loc as f64 + self.log_scale as f64 * (u / (1.0 - u)).ln()).exp();
        (s as f32).clamp(self.sigma_min, self.sigma_max)
    }

    /// `n` training sigmas drawn by inverse CDF inside the truncated range, so every draw lies in
    /// `[sigma_min, sigma_max]` without rejection.
    pub fn sample_sigmas<R: Rng + ?Sized>(&self, rng: &mut R, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.sigma_quantile(rng.random::<f64>())).collect()
    }

    /// `D(x; sigma) = c_skip x + c_out F(c_in x, c_noise)`.
    ///
    /// `x` is `[B, ...]`; `sigmas` has one entry per batch item or a single one for all. `f`
    /// receives the scaled input (same shape as `x`) and `c_noise` as a `[B]` tensor on x's device,
    /// and must return a tensor of x's shape.
    pub fn denoise<F>(&self, x: &Tensor, sigmas: &[f32], mut f: F) -> Result<Tensor>
    where
        F: FnMut(&Tensor, &Tensor) -> Result<Tensor>,
    {
        batch_of("edm denoise", x, sigmas)?;
        let pre: Vec<Precond> = sigmas.iter().map(|&s| self.precond(s)).collect();
        let out = call_net("edm denoise", x, &pre, &mut f)?;
        add(&scale(x, &pre, |p| p.c_skip)?, &scale(&out, &pre, |p| p.c_out)?)
    }

    /// The training loss for clean chunks `x0 [B, ...]` at the given per-sample `sigmas` and
    /// standard-normal `noise` (x0's shape): mean over all elements of the weighted squared error
    /// of `D(x0 + sigma noise; sigma)` against `x0`. Returns a `[1]` tensor; differentiable through
    /// `f` once the ops record their backward.
    pub fn loss_with<F>(
        &self,
        x0: &Tensor,
        sigmas: &[f32],
        noise: &Tensor,
        weighting: LossWeighting,
        mut f: F,
    ) -> Result<Tensor>
    where
        F: FnMut(&Tensor, &Tensor) -> Result<Tensor>,
    {
        batch_of("edm loss", x0, sigmas)?;
        if noise.shape() != x0.shape() {
            return Err(Error::shape(
                "edm loss",
                format!("noise must have x0's shape {:?}; found {:?}", x0.shape(), noise.shape()),
            ));
        }
        let pre: Vec<Precond> = sigmas.iter().map(|&s| self.precond(s)).collect();
        let x = add(x0, &scale_by(noise, sigmas)?)?;
        let diff = match weighting {
            LossWeighting::Unit => sub(&self.denoise(&x, sigmas, f)?, x0)?,
            LossWeighting::Edm => {
                let out = call_net("edm loss", &x, &pre, &mut f)?;
                // (D - x0) / c_out = F - (x0 - c_skip x) / c_out.
                let target = scale(&sub(x0, &scale(&x, &pre, |p| p.c_skip)?)?, &pre, |p| 1.0 / p.c_out)?;
                sub(&out, &target)?
            }
        };
        let n = diff.numel().max(1) as f32;
        mul_scalar(&sum_all(&mul(&diff, &diff)?)?, 1.0 / n)
    }

    /// [`Edm::loss_with`] with sigmas from [`Edm::sample_sigmas`] and noise from `rng`.
    pub fn loss<R, F>(&self, x0: &Tensor, rng: &mut R, weighting: LossWeighting, f: F) -> Result<Tensor>
    where
        R: Rng + ?Sized,
        F: FnMut(&Tensor, &Tensor) -> Result<Tensor>,
    {
        if x0.rank() == 0 {
            return Err(Error::shape("edm loss", "x0 needs a batch axis; found a scalar".to_string()));
        }
        let sigmas = self.sample_sigmas(rng, x0.shape()[0]);
        let noise = randn(rng, x0.shape(), x0.device())?;
        self.loss_with(x0, &sigmas, &noise, weighting, f)
    }
}

/// `F(c_in x, c_noise)` for `x [B, ...]`, with c_noise as a `[B]` tensor, shape-checked.
fn call_net<F>(op: &'static str, x: &Tensor, pre: &[Precond], f: &mut F) -> Result<Tensor>
where
    F: FnMut(&Tensor, &Tensor) -> Result<Tensor>,
{
    let b = x.shape()[0];
    let c_noise: Vec<f32> = (0..b).map(|i| pre[if pre.len() == 1 { 0 } else { i }].c_noise).collect();
    let c_noise = Tensor::from_vec(c_noise, &[b], x.device())?;
    let out = f(&scale(x, pre, |p| p.c_in)?, &c_noise)?;
    if out.shape() != x.shape() {
        return Err(Error::shape(
            op,
            format!("the network must return the input's shape {:?}; found {:?}", x.shape(), out.shape()),
        ));
    }
    Ok(out)
}

/// The batch size of `x`, checked against the number of sigmas (one per item, or one for all)
/// and their validity.
fn batch_of(op: &'static str, x: &Tensor, sigmas: &[f32]) -> Result<usize> {
    if x.rank() == 0 {
        return Err(Error::shape(op, "x needs a batch axis; found a scalar".to_string()));
    }
    let b = x.shape()[0];
    if sigmas.len() != b && sigmas.len() != 1 {
        return Err(Error::shape(
            op,
            format!("expected 1 or {b} sigmas for x {:?}; found {}", x.shape(), sigmas.len()),
        ));
    }
    if let Some(s) = sigmas.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
        return Err(Error::invalid(op, format!("sigmas must be finite and > 0; found {s}")));
    }
    Ok(b)
}

/// `x` times one preconditioning coefficient per batch item.
fn scale(x: &Tensor, pre: &[Precond], pick: impl Fn(&Precond) -> f32) -> Result<Tensor> {
    scale_by(x, &pre.iter().map(pick).collect::<Vec<_>>())
}

/// `x [B, ...]` times `c[b]` per batch item (one scalar multiply when `c` has one entry).
fn scale_by(x: &Tensor, c: &[f32]) -> Result<Tensor> {
    if c.len() == 1 {
        return mul_scalar(x, c[0]);
    }
    let mut shape = vec![1; x.rank()];
    shape[0] = c.len();
    mul(x, &Tensor::from_vec(c.to_vec(), &shape, x.device())?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Device;
    use rand::rngs::StdRng;
    use rand::SeedableRng;

    fn close(a: f32, b: f64, tol: f64, what: &str) {
        assert!(((a as f64) - b).abs() <= tol * b.abs().max(1e-30), "{what}: got {a}, want {b}");
    }

    #[test]
    fn precond_coefficients_at_known_sigmas() {
        let e = Edm::default();
        // sigma = sigma_data: r = 0.5 sqrt2, so c_skip = 1/2, c_out = 0.5/sqrt2, c_in = sqrt2.
        let p = e.precond(0.5);
        close(p.c_skip, 0.5, 1e-6, "c_skip(0.5)");
        close(p.c_out, 0.353_553_390_593_273_8, 1e-6, "c_out(0.5) = 0.5/sqrt(2)");
        close(p.c_in, 1.414_213_562_373_095_1, 1e-6, "c_in(0.5) = sqrt(2)");
        close(p.c_noise, -0.173_286_795_139_986_3, 1e-6, "c_noise(0.5) = ln(0.5)/4");
        // sigma = 1: r = sqrt(1.25).
        let p = e.precond(1.0);
        close(p.c_skip, 0.2, 1e-6, "c_skip(1)");
        close(p.c_out, 0.447_213_595_499_958, 1e-6, "c_out(1) = 0.5/sqrt(1.25)");
        close(p.c_in, 0.894_427_190_999_916, 1e-6, "c_in(1) = 1/sqrt(1.25)");
        assert_eq!(p.c_noise, 0.0);
        // sigma_max = 80: nearly all network, c_out -> sigma_data.
        let p = e.precond(80.0);
        close(p.c_skip, 0.25 / 6400.25, 1e-6, "c_skip(80)");
        close(p.c_out, 40.0 / 6400.25f64.sqrt(), 1e-6, "c_out(80)");
        close(p.c_in, 1.0 / 6400.25f64.sqrt(), 1e-6, "c_in(80)");
        close(p.c_noise, 80f64.ln() / 4.0, 1e-6, "c_noise(80)");
        // sigma_min = 0.001: nearly the identity.
        let p = e.precond(0.001);
        close(p.c_skip, 0.25 / 0.250_001, 1e-6, "c_skip(0.001)");
        close(p.c_out, 0.0005 / 0.250_001f64.sqrt(), 1e-6, "c_out(0.001)");
        close(p.c_noise, 0.001f64.ln() / 4.0, 1e-6, "c_noise(0.001)");
    }

    #[test]
    fn sigma_sampler_median_and_range() {
        let e = Edm::default();
        let mut rng = StdRng::seed_from_u64(7);
        let mut s = e.sample_sigmas(&mut rng, 100_000);
        assert!(s.iter().all(|&v| (e.sigma_min..=e.sigma_max).contains(&v)), "a sigma left [sigma_min, sigma_max]");
        s.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let median = s[s.len() / 2];
        // The truncation is nearly symmetric in probability (4e-6 below, 4e-5 above), so the
        // median stays at exp(loc) = 0.5; sampling error of the median here is ~0.2%.
        assert!((median - 0.5).abs() < 0.01, "median {median}");
        // Quartiles of ln s ~ Logistic(ln 0.5, 0.5): ln 0.5 -+ 0.5 ln 3.
        let q1 = s[s.len() / 4] as f64;
        let q3 = s[3 * s.len() / 4] as f64;
        assert!((q1 - 0.5 * (-0.5 * 3f64.ln()).exp()).abs() < 0.01, "q1 {q1}");
        assert!((q3 - 0.5 * (0.5 * 3f64.ln()).exp()).abs() < 0.01, "q3 {q3}");
        // Tails reach the truncation bounds and the CDF inverts the quantile function.
        assert_eq!(e.sigma_quantile(0.0), e.sigma_min);
        assert_eq!(e.sigma_quantile(1.0), e.sigma_max);
        for q in [0.01, 0.3, 0.5, 0.9, 0.999] {
            assert!((e.sigma_cdf(e.sigma_quantile(q)) - q).abs() < 1e-5, "cdf(quantile({q}))");
        }
    }

    #[test]
    fn denoise_composes_the_preconditioning() {
        let e = Edm::default();
        let x = Tensor::from_vec(vec![1.0, -2.0, 3.0, 0.5], &[2, 2], Device::Cpu).unwrap();
        let sigmas = [0.5, 2.0];
        // F returns its input plus c_noise per row, so D is computable by hand.
        let d = e
            .denoise(&x, &sigmas, |xin, cn| add(xin, &cn.reshape_view(&[2, 1])?))
            .unwrap()
            .to_vec_f32()
            .unwrap();
        let xs = [1.0f32, -2.0, 3.0, 0.5];
        for i in 0..4 {
            let p = e.precond(sigmas[i / 2]);
            let want = p.c_skip * xs[i] + p.c_out * (p.c_in * xs[i] + p.c_noise);
            assert!((d[i] - want).abs() < 1e-6, "D[{i}] = {}, want {want}", d[i]);
        }
        assert!(e.denoise(&x, &[1.0, 1.0, 1.0], |a, _| Ok(a.clone())).is_err());
        assert!(e.denoise(&x, &[0.0], |a, _| Ok(a.clone())).is_err());
        assert!(e.denoise(&x, &[1.0], |_, c| Ok(c.clone())).is_err(), "wrong output shape must be an error");
    }

    #[test]
    fn loss_weightings_agree_with_hand_computation_and_vanish_for_the_ideal_denoiser() {
        let e = Edm::default();
        let x0 = Tensor::from_vec(vec![0.3, -0.7, 1.1, 0.0, 0.2, -0.4], &[3, 2], Device::Cpu).unwrap();
        let noise = Tensor::from_vec(vec![1.0, -0.5, 0.25, 2.0, -1.5, 0.1], &[3, 2], Device::Cpu).unwrap();
        let sigmas = [0.01f32, 0.5, 10.0];
        let zero_net = |a: &Tensor, _: &Tensor| mul_scalar(a, 0.0);
        let (x0v, nv) = (x0.to_vec_f32().unwrap(), noise.to_vec_f32().unwrap());
        let (mut want_unit, mut want_edm) = (0.0f64, 0.0f64);
        for i in 0..6 {
            let s = sigmas[i / 2];
            let p = e.precond(s);
            let x = x0v[i] + s * nv[i];
            let err = (p.c_skip * x - x0v[i]) as f64; // D = c_skip x when F = 0.
            want_unit += err * err / 6.0;
            want_edm += err * err / (p.c_out as f64).powi(2) / 6.0;
        }
        let unit = e.loss_with(&x0, &sigmas, &noise, LossWeighting::Unit, zero_net).unwrap().item().unwrap();
        let edm = e.loss_with(&x0, &sigmas, &noise, LossWeighting::Edm, zero_net).unwrap().item().unwrap();
        close(unit, want_unit, 1e-5, "unit-weighted loss");
        close(edm, want_edm, 1e-4, "EDM-weighted loss");
        // The network that outputs exactly its target (x0 - c_skip x) / c_out has zero loss.
        let x0c = x0.clone();
        let ideal = |xin: &Tensor, _: &Tensor| -> Result<Tensor> {
            let pre: Vec<Precond> = sigmas.iter().map(|&s| e.precond(s)).collect();
            let x = scale(xin, &pre, |p| 1.0 / p.c_in)?;
            scale(&sub(&x0c, &scale(&x, &pre, |p| p.c_skip)?)?, &pre, |p| 1.0 / p.c_out)
        };
        let l = e.loss_with(&x0, &sigmas, &noise, LossWeighting::Edm, ideal).unwrap().item().unwrap();
        assert!(l < 1e-8, "ideal network loss {l}");
        let mut rng = StdRng::seed_from_u64(1);
        let l = e.loss(&x0, &mut rng, LossWeighting::Edm, zero_net).unwrap().item().unwrap();
        assert!(l.is_finite() && l > 0.0);
        assert!(e.loss_with(&x0, &sigmas[..2], &noise, LossWeighting::Edm, zero_net).is_err());
    }

    #[test]
    fn validate_rejects_bad_parameters() {
        assert!(Edm::default().validate().is_ok());
        assert!(Edm { sigma_min: 0.0, ..Edm::default() }.validate().is_err());
        assert!(Edm { sigma_max: 0.0001, ..Edm::default() }.validate().is_err());
        assert!(Edm { log_scale: f32::NAN, ..Edm::default() }.validate().is_err());
    }
}
