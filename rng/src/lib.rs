//! `magail-rng`: the one seedable random generator of the workspace, xoshiro256** (Blackman &
//! Vigna) seeded through SplitMix64.
//!
//! Written here rather than taken from a crate so that no dependency upgrade can change a
//! stream: the same seed gives the same numbers on every platform and every release (integer
//! arithmetic only; floats come from the top 53 bits). `magail-sim` and `magail-model` both
//! re-export [`Rng`]; they must not depend on each other, so the generator lives in this leaf
//! crate.
//!
//! The simulator and the model grew their own copies before they were merged here, and their
//! streams differ in three draws. Both behaviours are kept, under names that say which is
//! which, so every existing stream (demos, traffic, initialisations, checkpoints) is unchanged:
//!
//! | draw | model (plain name) | simulator |
//! |---|---|---|
//! | standard normal | [`Rng::normal`]: Box–Muller, the pair's second value cached | [`Rng::normal_uncached`]: one value per call, the twin discarded |
//! | integer below n | [`Rng::below`]: unbiased, by rejection | [`Rng::below_mul_shift`]: one draw, 32-bit multiply-shift |
//! | child generator | [`Rng::fork`]: seeded by the next draw | [`Rng::fork_stream`]: the next draw mixed with a stream id |

/// SplitMix64 step: expands a 64-bit seed into xoshiro state and derives sub-seeds.
pub fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// xoshiro256** generator.
#[derive(Clone, Debug)]
pub struct Rng {
    s: [u64; 4],
    /// Second value of the last Box–Muller pair drawn by [`Rng::normal`]; the simulator's
    /// [`Rng::normal_uncached`] neither reads nor writes it.
    spare_normal: Option<f64>,
}

impl Rng {
    /// Seed deterministically.
    pub fn new(seed: u64) -> Self {
        let mut sm = seed;
        let s = [
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
        ];
        Rng {
            s,
            spare_normal: None,
        }
    }

    /// The complete generator state: the four xoshiro words and the cached second normal (as
    /// its f64 bits), so a checkpoint can continue the stream exactly.
    pub fn state(&self) -> ([u64; 4], Option<u64>) {
        (self.s, self.spare_normal.map(f64::to_bits))
    }

    /// A generator continuing exactly where the one that returned `state` left off. An
    /// all-zero state (which xoshiro never leaves) is refused.
    pub fn from_state(s: [u64; 4], spare_normal_bits: Option<u64>) -> Option<Self> {
        if s == [0; 4] {
            return None;
        }
        Some(Rng {
            s,
            spare_normal: spare_normal_bits
                .map(f64::from_bits)
                .filter(|z| z.is_finite()),
        })
    }

    /// A child generator seeded by this one's next draw (the model's sub-module seeding).
    pub fn fork(&mut self) -> Rng {
        Rng::new(self.next_u64())
    }

    /// A child generator for stream `stream`: this one's next draw mixed with the stream id,
    /// so children forked at the same point for different streams differ (the simulator's
    /// per-subsystem seeding).
    pub fn fork_stream(&mut self, stream: u64) -> Rng {
        Rng::new(self.next_u64() ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03))
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let result = self.s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = self.s[1] << 17;
        self.s[2] ^= self.s[0];
        self.s[3] ^= self.s[1];
        self.s[1] ^= self.s[2];
        self.s[0] ^= self.s[3];
        self.s[2] ^= t;
        self.s[3] = self.s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform integer in [0, n) without modulo bias, by rejection (n = 0 is treated as 1).
    pub fn below(&mut self, n: usize) -> usize {
        let n = n.max(1) as u64;
        let zone = u64::MAX - (u64::MAX % n);
        loop {
            let x = self.next_u64();
            if x < zone {
                return (x % n) as usize;
            }
        }
    }

    /// Integer in [0, n) from exactly one draw: the top 32 bits scaled by n and shifted down
    /// (the simulator's choice: a fixed stream position per call). Its bias is below n / 2³²;
    /// n must be positive and below 2³² (checked in debug builds).
    pub fn below_mul_shift(&mut self, n: usize) -> usize {
        debug_assert!(n > 0 && (n as u64) < 1 << 32);
        (((self.next_u64() >> 32) * n as u64) >> 32) as usize
    }

    /// Standard normal by Box–Muller, caching the pair's second value for the next call.
    pub fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare_normal.take() {
            return z;
        }
        let (r, th) = self.box_muller_polar();
        self.spare_normal = Some(r * th.sin());
        r * th.cos()
    }

    /// Standard normal by Box–Muller, one value per call: the pair's twin is discarded, so
    /// the stream position never depends on hidden state (the simulator's choice).
    pub fn normal_uncached(&mut self) -> f64 {
        let (r, th) = self.box_muller_polar();
        r * th.cos()
    }

    /// Radius and angle of one Box–Muller pair.
    fn box_muller_polar(&mut self) -> (f64, f64) {
        let u1 = 1.0 - self.uniform(); // (0, 1], so ln is finite
        let u2 = self.uniform();
        ((-2.0 * u1.ln()).sqrt(), std::f64::consts::TAU * u2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // Golden values printed by the two generators this crate replaces (sim/src/rng.rs and
    // model/src/rng.rs at 81f3496), seed 12345: the merge must not move any stream.

    #[test]
    fn simulator_draws_match_the_former_sim_generator() {
        let mut r = Rng::new(12345);
        let u: Vec<u64> = (0..3).map(|_| r.next_u64()).collect();
        assert_eq!(
            u,
            [
                13720838825685603483,
                2398916695208396998,
                17770384849984869256
            ]
        );
        assert_eq!(r.uniform().to_bits(), 4587127365777042880);
        assert_eq!(r.range(-3.0, 7.0).to_bits(), 4612928625860815244);
        let b: Vec<usize> = (0..6).map(|_| r.below_mul_shift(7)).collect();
        assert_eq!(b, [0, 1, 2, 2, 6, 5]);
        let z: Vec<u64> = (0..3).map(|_| r.normal_uncached().to_bits()).collect();
        assert_eq!(
            z,
            [
                4604138983466485412,
                4609728854217598526,
                13834741373194443603
            ]
        );
        let mut child = r.fork_stream(1);
        assert_eq!(child.next_u64(), 7177114103541403056);
        assert_eq!(r.next_u64(), 9967230351090704479);
    }

    #[test]
    fn model_draws_match_the_former_model_generator() {
        let mut r = Rng::new(12345);
        let u: Vec<u64> = (0..3).map(|_| r.next_u64()).collect();
        assert_eq!(
            u,
            [
                13720838825685603483,
                2398916695208396998,
                17770384849984869256
            ]
        );
        assert_eq!(r.uniform().to_bits(), 4587127365777042880);
        let b: Vec<usize> = (0..6).map(|_| r.below(7)).collect();
        assert_eq!(b, [2, 2, 6, 1, 0, 4]);
        let z: Vec<u64> = (0..3).map(|_| r.normal().to_bits()).collect();
        assert_eq!(
            z,
            [
                13833696068206487828,
                13824323795234505503,
                4610720316715659643
            ]
        );
        assert_eq!(
            r.state(),
            (
                [
                    4572336109205824588,
                    13633732190443311493,
                    5000907874381448448,
                    8708551303601822355
                ],
                Some(13827729924872361060)
            )
        );
        let mut child = r.fork();
        assert_eq!(child.next_u64(), 14909603561485750591);
        assert_eq!(r.next_u64(), 15944840516247072377);
        let mut sm = 99;
        assert_eq!(splitmix64(&mut sm), 4824385676517010403);
        assert_eq!(sm, 11400714819323198584);
    }

    #[test]
    fn the_uncached_normal_ignores_the_cache() {
        // A cached twin from `normal` must not leak into the simulator's draws, nor be lost.
        let mut a = Rng::new(5);
        a.normal();
        let spare = a.state().1;
        assert!(spare.is_some());
        let mut b = Rng::from_state(a.state().0, None).expect("valid state");
        assert_eq!(a.normal_uncached().to_bits(), b.normal_uncached().to_bits());
        assert_eq!(a.state().1, spare);
    }

    #[test]
    fn same_seed_same_stream_and_different_seeds_differ() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        let mut c = Rng::new(8);
        let xa: Vec<u64> = (0..16).map(|_| a.next_u64()).collect();
        let xb: Vec<u64> = (0..16).map(|_| b.next_u64()).collect();
        let xc: Vec<u64> = (0..16).map(|_| c.next_u64()).collect();
        assert_eq!(xa, xb);
        assert_ne!(xa, xc);
    }

    #[test]
    fn uniform_and_both_normals_have_the_right_moments() {
        let mut r = Rng::new(1);
        let n = 200_000;
        let (mut su, mut s1, mut s1q, mut s2, mut s2q) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for _ in 0..n {
            let u = r.uniform();
            assert!((0.0..1.0).contains(&u));
            su += u;
            let z = r.normal();
            s1 += z;
            s1q += z * z;
            let z = r.normal_uncached();
            s2 += z;
            s2q += z * z;
        }
        let n = n as f64;
        assert!((su / n - 0.5).abs() < 0.005, "uniform mean {}", su / n);
        for (name, s, sq) in [("cached", s1, s1q), ("uncached", s2, s2q)] {
            assert!((s / n).abs() < 0.01, "{name} normal mean {}", s / n);
            assert!((sq / n - 1.0).abs() < 0.02, "{name} normal var {}", sq / n);
        }
    }

    #[test]
    fn both_integer_draws_are_uniform_over_their_range() {
        let mut r = Rng::new(3);
        let (mut rejection, mut mul_shift) = ([0usize; 5], [0usize; 5]);
        for _ in 0..50_000 {
            rejection[r.below(5)] += 1;
            mul_shift[r.below_mul_shift(5)] += 1;
        }
        for h in rejection.iter().chain(&mul_shift) {
            assert!(
                (*h as f64 - 10_000.0).abs() < 400.0,
                "{rejection:?} {mul_shift:?}"
            );
        }
        assert_eq!(r.below(0), 0);
    }

    #[test]
    fn saved_state_continues_the_stream_exactly() {
        let mut a = Rng::new(9);
        a.normal(); // leaves a cached second normal
        let (s, spare) = a.state();
        assert!(spare.is_some());
        let mut b = Rng::from_state(s, spare).expect("valid state");
        for _ in 0..50 {
            assert_eq!(a.normal().to_bits(), b.normal().to_bits());
            assert_eq!(a.next_u64(), b.next_u64());
        }
        assert!(Rng::from_state([0; 4], None).is_none());
    }

    #[test]
    fn forks_are_independent_of_the_parent_and_of_each_other() {
        let mut p = Rng::new(11);
        let mut q = p.clone();
        let mut a = p.fork_stream(1);
        let mut b = q.fork_stream(2);
        assert_ne!(a.next_u64(), b.next_u64());
        let mut c = p.fork();
        assert_ne!(c.next_u64(), p.next_u64());
    }
}
