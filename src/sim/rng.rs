//! A tiny deterministic RNG so scenes and experts are reproducible from a seed without pulling a
//! `rand` dependency into the simulator: the SplitMix64 of `nn::init::Rng`, seeded its own way and
//! with the f64 draws the simulator uses.

/// Deterministic pseudo-random generator (SplitMix64).
#[derive(Clone, Debug)]
pub struct Rng {
    inner: crate::nn::Rng,
}

impl Rng {
    /// A generator seeded with `seed`.
    pub fn new(seed: u64) -> Self {
        Rng { inner: crate::nn::Rng::from_state(seed ^ 0x9E37_79B9_7F4A_7C15) }
    }

    /// A generator derived from `seed` and a stream tag, so sub-streams are independent.
    pub fn derive(seed: u64, tag: u64) -> Self {
        let mut r = Rng::new(seed.wrapping_mul(0xD1B5_4A32_D192_ED03) ^ tag.wrapping_mul(0xABC9_8388_FB8F_AC03));
        r.next_u64();
        r
    }

    /// Next raw 64-bit value.
    pub fn next_u64(&mut self) -> u64 {
        self.inner.next_u64()
    }

    /// Uniform in [0, 1).
    pub fn f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.f64()
    }

    /// Uniform integer in [0, n); returns 0 when n == 0.
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next_u64() % n as u64) as usize
        }
    }

    /// Standard normal sample (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.f64().max(1e-12);
        let u2 = self.f64();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    /// In-place Fisher-Yates shuffle.
    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.below(i + 1);
            v.swap(i, j);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Rng;

    /// The stream every scene and expert seed was drawn from so far (SplitMix64 from
    /// `seed ^ 0x9E3779B97F4A7C15`, values computed independently): sharing `nn::init::Rng`'s
    /// generator must not change a kitchen.
    #[test]
    fn stream_is_pinned() {
        let mut r = Rng::new(0);
        assert_eq!([r.next_u64(), r.next_u64(), r.next_u64()], [0x6e78_9e6a_a1b9_65f4, 0x06c4_5d18_8009_454f, 0xf88b_b8a8_724c_81ec]);
    }
}
