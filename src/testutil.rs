//! What the tests and benches share: seeded random data ([`Rng`], [`rand_vec`], [`rand_tensor`]),
//! whether to run GPU checks ([`gpu_available`], [`gpu_wanted`]) and a median timer
//! ([`median_secs`]). Built for the library's own unit tests (`cfg(test)`) and with the
//! non-default `testutil` feature, which `kernels-tests` and this package's dev-dependency on
//! itself turn on for `tests/` and `benches/`; never part of a normal build.

use crate::{Device, Tensor};

/// xorshift64 (shifts 13, 7, 17): deterministic test data without a dependency. Not the
/// simulator's generator (`sim::rng`), which scenes depend on bit for bit.
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    /// A generator for `seed`; nearby seeds give unrelated streams (the seed is scrambled).
    pub fn new(seed: u64) -> Rng {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    /// A generator whose state is `state` itself (nonzero), for streams defined by a raw state.
    pub fn from_state(state: u64) -> Rng {
        assert_ne!(state, 0, "xorshift state must be nonzero");
        Rng(state)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }

    /// Uniform in [0, 1), 24 random bits.
    pub fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }
}

/// `n` values uniform in [lo, hi) from [`Rng::new`]`(seed)`.
pub fn rand_vec(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
    let mut r = Rng::new(seed);
    (0..n).map(|_| r.uniform(lo, hi)).collect()
}

/// A CPU f32 tensor of `shape` with values uniform in [lo, hi) (see [`rand_vec`]).
pub fn rand_tensor(shape: &[usize], seed: u64, lo: f32, hi: f32) -> Tensor {
    let n = shape.iter().product();
    Tensor::from_vec(rand_vec(n, seed, lo, hi), shape, Device::Cpu).expect("shape and data agree")
}

/// Whether to run GPU checks: true with an adapter; without one false (the check is skipped),
/// unless `REQUIRE_GPU_ADAPTER=1` (set by `make test`), where a missing adapter panics.
pub fn gpu_available() -> bool {
    match crate::backend::gpu::context() {
        Ok(_) => true,
        Err(e) => {
            if std::env::var("REQUIRE_GPU_ADAPTER").as_deref() == Ok("1") {
                panic!("REQUIRE_GPU_ADAPTER=1 but no wgpu adapter: {e}");
            }
            eprintln!("skipping GPU check: {e}");
            false
        }
    }
}

/// Whether a bench should time the GPU: a hardware adapter, or any adapter with `BENCH_GPU=1`
/// (lavapipe is 50-75x slower than the CPU path, so it is off by default).
pub fn gpu_wanted() -> bool {
    match crate::backend::gpu::context() {
        Ok(ctx) => !ctx.is_software() || std::env::var("BENCH_GPU").as_deref() == Ok("1"),
        Err(_) => false,
    }
}

/// The median of `v` (the upper one of an even count); panics on an empty `v`.
pub fn median(mut v: Vec<f64>) -> f64 {
    assert!(!v.is_empty(), "median of no values");
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Median seconds of `runs` calls of `f` after one warm-up call.
pub fn median_secs(runs: usize, mut f: impl FnMut()) -> f64 {
    assert!(runs > 0, "median_secs needs at least one run");
    f();
    median(
        (0..runs)
            .map(|_| {
                let t0 = std::time::Instant::now();
                f();
                t0.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_seeded_and_in_range() {
        assert_eq!(rand_vec(16, 3, -1.0, 1.0), rand_vec(16, 3, -1.0, 1.0));
        assert_ne!(rand_vec(16, 3, -1.0, 1.0), rand_vec(16, 4, -1.0, 1.0));
        assert!(rand_vec(1000, 5, -2.0, 3.0).iter().all(|&v| (-2.0..3.0).contains(&v)));
        // The first value of the seed-1 stream, as the generator copies used to compute it.
        let mut s = 1u64.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        assert_eq!(Rng::new(1).next_u64(), s);
    }

    #[test]
    fn median_is_the_middle_value() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 3.0, 2.0]), 3.0);
        assert_eq!(median(vec![5.0]), 5.0);
    }
}

