//! Small deterministic random number generators: [`SplitMix64`] and [`Xorshift64Star`], with
//! seed hashing.
//!
//! No external crate: every stream is fixed by the code below, the same on every platform, and
//! pinned by the tests of this module. The simulated sites, the synthetic test scenes and the
//! initial network weights all come from these streams, so their arithmetic must never change.
//! Where former copies differed (seeding, how an integer below `n` or a normal draw is made),
//! each variant is a method of its own, named after what it does.

/// The golden-ratio increment of SplitMix64 (`2^64 / phi`, odd).
const GOLDEN_GAMMA: u64 = 0x9e37_79b9_7f4a_7c15;

/// Mixes a 64-bit value (the SplitMix64 finaliser); a bijection with good avalanche.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Hashes a sequence of integers into one seed (order matters).
#[inline]
pub fn hash_seed(parts: &[u64]) -> u64 {
    let mut h = 0x6a09_e667_f3bc_c908u64;
    for &p in parts {
        h = mix64(h ^ mix64(p.wrapping_add(GOLDEN_GAMMA)));
    }
    h
}

/// A uniform number in [0, 1) derived from a hash (one draw, no generator state).
#[inline]
pub fn hash_unit(parts: &[u64]) -> f64 {
    unit_f64(hash_seed(parts))
}

/// The top 53 bits of `bits` as a uniform f64 in [0, 1).
///
/// `(bits >> 11) * 2^-53`; the former copies divided by `2^53` instead, which is the same
/// value bit for bit (scaling by a power of two is exact here), see the tests.
#[inline]
pub fn unit_f64(bits: u64) -> f64 {
    (bits >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// The top 24 bits of `bits` as a uniform f32 in [0, 1): `(bits >> 40) * 2^-24`.
#[inline]
pub fn unit_f32(bits: u64) -> f32 {
    (bits >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
}

/// Box-Muller: one standard normal value from `u1` in (0, 1] and `u2` in [0, 1).
#[inline]
pub fn box_muller(u1: f64, u2: f64) -> f64 {
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Fisher-Yates shuffle of `items`, drawing the swap partner of `i` as `below(i + 1)`.
#[inline]
fn fisher_yates<T>(items: &mut [T], mut below: impl FnMut(usize) -> usize) {
    for i in (1..items.len()).rev() {
        let j = below(i + 1);
        items.swap(i, j);
    }
}

/// Box-Muller with `u1` clamped away from zero: `u1 = max(uniform, 1e-300)`, then `u2`.
#[inline]
fn normal_clamped(mut uniform: impl FnMut() -> f64) -> f64 {
    let u1 = uniform().max(1e-300);
    let u2 = uniform();
    box_muller(u1, u2)
}

/// SplitMix64: a tiny, fast generator with a 64-bit state; fine for simulation, not for secrets.
///
/// Two seedings exist: [`SplitMix64::new`] (the synthetic scenes and benchmarks) and
/// [`SplitMix64::new_mixed`] / [`SplitMix64::from_parts`] (the simulator).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// A generator whose state is `state`, as is.
    #[inline]
    pub const fn from_state(state: u64) -> Self {
        Self { state }
    }

    /// A generator seeded with `seed ^ 0x5DEE_CE66_D1CE_4E5B` (synthetic scenes, benchmarks).
    #[inline]
    pub const fn new(seed: u64) -> Self {
        Self::from_state(seed ^ 0x5dee_ce66_d1ce_4e5b)
    }

    /// A generator seeded with `mix64(seed ^ 0xD1B5_4A32_D192_ED03)` (the simulator).
    #[inline]
    pub fn new_mixed(seed: u64) -> Self {
        Self::from_state(mix64(seed ^ 0xd1b5_4a32_d192_ed03))
    }

    /// [`SplitMix64::new_mixed`] seeded from a hash of `parts` (see [`hash_seed`]).
    #[inline]
    pub fn from_parts(parts: &[u64]) -> Self {
        Self::new_mixed(hash_seed(parts))
    }

    /// The next 64 random bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN_GAMMA);
        mix64(self.state)
    }

    /// Uniform f64 in [0, 1) (53 bits).
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        unit_f64(self.next_u64())
    }

    /// Uniform f64 in [lo, hi).
    #[inline]
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform f32 in [0, 1) (24 bits).
    #[inline]
    pub fn f32(&mut self) -> f32 {
        unit_f32(self.next_u64())
    }

    /// Uniform f32 in [lo, hi), from [`SplitMix64::f32`].
    #[inline]
    pub fn range_f32(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.f32()
    }

    /// An f32 point uniform in [-s, s)^3 (x, then y, then z).
    #[inline]
    pub fn point_f32(&mut self, s: f32) -> [f32; 3] {
        [
            self.range_f32(-s, s),
            self.range_f32(-s, s),
            self.range_f32(-s, s),
        ]
    }

    /// Roughly normal f32 noise of standard deviation `sigma`: the sum of four
    /// [`SplitMix64::f32`] draws, centred, times `sigma * 1.732`.
    #[inline]
    pub fn noise_f32(&mut self, sigma: f32) -> f32 {
        let s: f32 = (0..4).map(|_| self.f32()).sum::<f32>() - 2.0;
        s * sigma * 1.732
    }

    /// Uniform integer in [0, n) by multiply-shift (`(bits * n) >> 64`); 0, drawing nothing,
    /// when `n` is 0.
    #[inline]
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            return 0;
        }
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }

    /// True with probability `p`.
    #[inline]
    pub fn chance(&mut self, p: f64) -> bool {
        self.uniform() < p
    }

    /// A standard normal draw (Box-Muller, `u1 = max(uniform, 1e-300)`, one value per call).
    #[inline]
    pub fn normal(&mut self) -> f64 {
        normal_clamped(|| self.uniform())
    }

    /// A standard normal draw (Box-Muller, `u1 = 1 - uniform` in (0, 1], one value per call):
    /// the simulator's variant of [`SplitMix64::normal`].
    #[inline]
    pub fn normal_flipped(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        box_muller(u1, u2)
    }

    /// A normal draw with mean `mean` and standard deviation `sigma`, from
    /// [`SplitMix64::normal_flipped`].
    #[inline]
    pub fn gauss_flipped(&mut self, mean: f64, sigma: f64) -> f64 {
        mean + sigma * self.normal_flipped()
    }

    /// Shuffles `items` in place (Fisher-Yates with [`SplitMix64::below`]).
    #[inline]
    pub fn shuffle<T>(&mut self, items: &mut [T]) {
        fisher_yates(items, |n| self.below(n));
    }
}

/// xorshift64*: a 64-bit state, xorshift steps (12, 25, 27), output times `0x2545F4914F6CDD1D`.
///
/// Two seedings exist: [`Xorshift64Star::new`] (the network's initialisation and sampling) and
/// [`Xorshift64Star::from_splitmix`] (the hostile-input tests).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Xorshift64Star {
    state: u64,
}

impl Xorshift64Star {
    /// A generator whose state is `state`, as is (a zero state only ever gives zeros).
    #[inline]
    pub const fn from_state(state: u64) -> Self {
        Self { state }
    }

    /// A generator seeded with `seed * 0x9E37_79B9_7F4A_7C15 ^ 0xD1B5_4A32_D192_ED03` (any seed,
    /// zero included; the network's parameters and sampling).
    #[inline]
    pub const fn new(seed: u64) -> Self {
        Self::from_state(seed.wrapping_mul(GOLDEN_GAMMA) ^ 0xd1b5_4a32_d192_ed03)
    }

    /// A generator seeded with the first [`SplitMix64`] output of state `seed`, with the low
    /// bit set: never zero, and well mixed even for consecutive seeds.
    #[inline]
    pub fn from_splitmix(seed: u64) -> Self {
        Self::from_state(SplitMix64::from_state(seed).next_u64() | 1)
    }

    /// The next 64 random bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.state ^= self.state >> 12;
        self.state ^= self.state << 25;
        self.state ^= self.state >> 27;
        self.state.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    /// Uniform f64 in [0, 1) (53 bits).
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        unit_f64(self.next_u64())
    }

    /// Uniform integer in [0, n) by scaling a uniform (`floor(uniform * n)`, at most `n - 1`);
    /// draws once even when `n` is 0 (and gives 0).
    #[inline]
    pub fn below(&mut self, n: usize) -> usize {
        ((self.uniform() * n as f64) as usize).min(n.saturating_sub(1))
    }

    /// Integer in [0, n) as `bits % n` (slightly biased); draws once even when `n` is 0 (and
    /// gives 0).
    #[inline]
    pub fn below_mod(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }

    /// A standard normal draw (Box-Muller, `u1 = max(uniform, 1e-300)`, one value per call).
    #[inline]
    pub fn normal(&mut self) -> f64 {
        normal_clamped(|| self.uniform())
    }

    /// Shuffles `items` in place (Fisher-Yates with [`Xorshift64Star::below`]).
    #[inline]
    pub fn shuffle<T>(&mut self, items: &mut [T]) {
        fisher_yates(items, |n| self.below(n));
    }
}

#[cfg(test)]
mod tests {
    //! The pinned values were printed by the former copies of these generators (lts-sim's
    //! `rng.rs`, lts-prep's `synth.rs`, lts-label's `bench.rs`, lts-model's `params.rs` and
    //! lts-formats' hostile-input test), compiled as they were before they moved here.

    use super::*;

    fn bits_f32(v: [f32; 3]) -> [u32; 3] {
        v.map(f32::to_bits)
    }

    #[test]
    fn seed_hashing_is_unchanged() {
        assert_eq!(mix64(12345), 0xf36c_f116_4265_dd51);
        assert_eq!(hash_seed(&[1, 2, 3]), 0x22c8_3dc3_0271_9dc9);
        assert_eq!(hash_unit(&[4, 5]).to_bits(), 0x3fef_f281_9caa_9f95);
        assert_eq!(
            SplitMix64::from_parts(&[1, 2]).next_u64(),
            0x00d1_c972_ae37_f48b
        );
        assert_ne!(hash_seed(&[1, 2]), hash_seed(&[2, 1]));
    }

    #[test]
    fn simulator_stream_is_unchanged() {
        let mut r = SplitMix64::new_mixed(42);
        assert_eq!(r.next_u64(), 0xc68c_225b_193b_126a);
        assert_eq!(r.next_u64(), 0x0062_4c50_617e_697e);
        assert_eq!(r.next_u64(), 0x00e5_7933_f8fa_5dec);
        assert_eq!(r.uniform().to_bits(), 0x3fb5_f9f6_e0e7_32e0);
        assert_eq!(r.range(-1.0, 3.0).to_bits(), 0x4005_4c13_84d7_6539);
        assert_eq!([r.below(10), r.below(10), r.below(10)], [0, 4, 4]);
        assert_eq!(r.below(0), 0);
        assert!(!r.chance(0.5));
        assert_eq!(r.normal_flipped().to_bits(), 0xbfcb_d8cf_e370_48fd);
        assert_eq!(r.gauss_flipped(1.0, 2.0).to_bits(), 0x4007_da9f_771f_2d3e);
        let mut v: Vec<u32> = (0..8).collect();
        r.shuffle(&mut v);
        assert_eq!(v, [2, 5, 4, 0, 1, 6, 3, 7]);
        assert_eq!(r.next_u64(), 0x71cd_2bb4_cba0_4984);
    }

    #[test]
    fn synthetic_scene_stream_is_unchanged() {
        let mut r = SplitMix64::new(7);
        assert_eq!(r.next_u64(), 0xd814_e58a_040f_45a8);
        assert_eq!(r.next_u64(), 0x0c9d_2ae6_cb41_9e52);
        assert_eq!(r.next_u64(), 0x7683_78ca_9282_f31c);
        assert_eq!(r.uniform().to_bits(), 0x3fc0_1e41_e38b_dad0);
        assert_eq!(r.range(-5.0, 5.0).to_bits(), 0xc010_e68c_cbd2_02c8);
        assert_eq!(r.normal().to_bits(), 0x3fe2_a9b5_1ed9_40f1);
        assert_eq!(r.normal().to_bits(), 0xbfff_0853_37cf_7fc3);
        assert_eq!(r.next_u64(), 0xc437_6083_c327_6af1);
    }

    #[test]
    fn benchmark_f32_stream_is_unchanged() {
        let mut r = SplitMix64::new(7);
        assert_eq!(r.next_u64(), 0xd814_e58a_040f_45a8);
        assert_eq!(r.f32().to_bits(), 0x3d49_d2a0);
        assert_eq!(r.f32().to_bits(), 0x3eed_06f0);
        assert_eq!(r.range_f32(-70.0, 70.0).to_bits(), 0xc251_7ba2);
        assert_eq!(
            bits_f32(r.point_f32(0.5)),
            [0xbed8_53d8, 0x3e90_108a, 0xbecf_d3e4]
        );
        assert_eq!(r.noise_f32(0.01).to_bits(), 0xbba5_8445);
        assert_eq!(r.next_u64(), 0x9266_a87f_4741_20fe);
    }

    #[test]
    fn network_stream_is_unchanged() {
        let mut r = Xorshift64Star::new(0);
        assert_eq!(r.next_u64(), 0x015f_6958_028f_9348);
        assert_eq!(r.next_u64(), 0xca16_c6bb_fa7f_a781);
        assert_eq!(r.next_u64(), 0x5a65_feae_5ef1_f5e3);
        let mut r = Xorshift64Star::new(5);
        assert_eq!(r.next_u64(), 0x80a9_488c_f0b7_e6da);
        assert_eq!(r.next_u64(), 0xe789_023b_a83f_d400);
        assert_eq!(r.next_u64(), 0x97c1_ce83_9cc5_ddf0);
        assert_eq!(r.uniform().to_bits(), 0x3feb_12e7_cdc6_7d28);
        assert_eq!([r.below(10), r.below(10), r.below(10)], [9, 4, 6]);
        assert_eq!(r.below(0), 0);
        assert_eq!(r.normal().to_bits(), 0xbfe0_d51f_2fbd_730b);
        assert_eq!(r.normal().to_bits(), 0x3ff1_42f5_0b23_f8a1);
        let mut v: Vec<u32> = (0..8).collect();
        r.shuffle(&mut v);
        assert_eq!(v, [4, 2, 7, 1, 5, 3, 6, 0]);
        assert_eq!(r.next_u64(), 0x2376_b058_ba36_bb5b);
    }

    #[test]
    fn hostile_input_stream_is_unchanged() {
        let mut r = Xorshift64Star::from_splitmix(7);
        assert_eq!(r.next_u64(), 0x14ea_a7d1_f828_843a);
        assert_eq!(r.next_u64(), 0x421d_9d8f_ff2d_1844);
        assert_eq!(r.next_u64(), 0x5aa5_48bb_d8c6_01d5);
        assert_eq!(
            [r.below_mod(300), r.below_mod(300), r.below_mod(300)],
            [216, 9, 236]
        );
        assert_eq!(r.below_mod(0), 0);
        assert_eq!(r.next_u64(), 0x9f32_1020_4d42_967c);
        assert_eq!(
            Xorshift64Star::from_splitmix(0).next_u64(),
            0x7bbc_b40d_5506_82d0
        );
    }

    #[test]
    fn dividing_by_2_pow_53_equals_multiplying_by_its_inverse() {
        // The former copies wrote `(bits >> 11) as f64 / 2^53`; `unit_f64` multiplies by 2^-53.
        let mut r = SplitMix64::new(1);
        let edge = [0, 1, 1 << 11, u64::MAX, u64::MAX - (1 << 11), 1 << 63];
        for bits in edge.into_iter().chain((0..100_000).map(|_| r.next_u64())) {
            let divided = (bits >> 11) as f64 / (1u64 << 53) as f64;
            assert_eq!(unit_f64(bits).to_bits(), divided.to_bits(), "{bits:#x}");
        }
    }

    #[test]
    fn moments_are_sane() {
        let mut r = SplitMix64::new_mixed(1);
        let n = 20_000;
        let (mut s, mut s2, mut u) = (0.0, 0.0, 0.0);
        for _ in 0..n {
            let x = r.normal_flipped();
            s += x;
            s2 += x * x;
            u += r.uniform();
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(mean.abs() < 0.03, "{mean}");
        assert!((var - 1.0).abs() < 0.05, "{var}");
        assert!((u / n as f64 - 0.5).abs() < 0.01);
        for _ in 0..1000 {
            assert!(r.below(3) < 3);
        }
        let mut x = Xorshift64Star::new(3);
        assert!((0..1000).all(|_| x.below(7) < 7 && x.uniform() < 1.0));
    }
}
