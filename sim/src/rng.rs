//! numpy's `default_rng(seed)` (SeedSequence + PCG64), as far as gym-pusht's
//! reset draws from it: `integers(low, high)` and `uniform(low, high)`.
//!
//! gymnasium seeds an environment with `np.random.Generator(np.random.PCG64(
//! np.random.SeedSequence(seed)))`, and gym-pusht's reset then draws four
//! bounded integers and one uniform angle. Reproducing those draws bit for bit
//! is what lets `arpc eval --seed 100000` start the very episodes that
//! gym-pusht starts for the same seeds. The conformance test checks it against
//! numpy itself.

const MULT: u128 = (0x2360_ED05_1FC6_5DA4_u128 << 64) | 0x4385_DF64_9FCC_F645_u128;

/// numpy's `SeedSequence(entropy)` with the default pool of four words and no
/// spawn key, reduced to what `PCG64` asks of it: `generate_state(4, uint64)`.
fn seed_sequence_state(entropy: u64) -> [u64; 4] {
    const INIT_A: u32 = 0x43b0_d7e5;
    const MULT_A: u32 = 0x931e_8875;
    const INIT_B: u32 = 0x8b51_f9dd;
    const MULT_B: u32 = 0x58f3_8ded;
    const MIX_MULT_L: u32 = 0xca01_f9dd;
    const MIX_MULT_R: u32 = 0x4973_f715;
    const XSHIFT: u32 = 16;
    const POOL: usize = 4;

    // The entropy as little-endian 32-bit words (numpy drops the high word of
    // a value below 2^32; zero is one word).
    let mut words = vec![entropy as u32];
    if entropy >> 32 != 0 {
        words.push((entropy >> 32) as u32);
    }
    let mut hash_a = INIT_A;
    let mut hashmix = |value: u32| -> u32 {
        let mut value = value ^ hash_a;
        hash_a = hash_a.wrapping_mul(MULT_A);
        value = value.wrapping_mul(hash_a);
        value ^ (value >> XSHIFT)
    };
    let mix = |x: u32, y: u32| -> u32 {
        let r = MIX_MULT_L
            .wrapping_mul(x)
            .wrapping_sub(MIX_MULT_R.wrapping_mul(y));
        r ^ (r >> XSHIFT)
    };
    let mut pool = [0u32; POOL];
    for (i, slot) in pool.iter_mut().enumerate() {
        *slot = hashmix(words.get(i).copied().unwrap_or(0));
    }
    for src in 0..POOL {
        for dst in 0..POOL {
            if src != dst {
                let h = hashmix(pool[src]);
                pool[dst] = mix(pool[dst], h);
            }
        }
    }
    for &word in words.iter().skip(POOL) {
        for slot in pool.iter_mut() {
            let h = hashmix(word);
            *slot = mix(*slot, h);
        }
    }
    // generate_state(4, uint64): eight 32-bit words, paired little-endian.
    let mut hash_b = INIT_B;
    let mut out = [0u32; 8];
    for (i, slot) in out.iter_mut().enumerate() {
        let mut value = pool[i % POOL] ^ hash_b;
        hash_b = hash_b.wrapping_mul(MULT_B);
        value = value.wrapping_mul(hash_b);
        *slot = value ^ (value >> XSHIFT);
    }
    std::array::from_fn(|i| u64::from(out[2 * i]) | (u64::from(out[2 * i + 1]) << 32))
}

/// numpy's PCG64 bit generator (XSL-RR 128/64) with its 32-bit buffer.
#[derive(Debug, Clone)]
pub struct NumpyRng {
    state: u128,
    inc: u128,
    /// numpy's `has_uint32` / `uinteger`: the high half of the last 64-bit
    /// draw, handed out by the next 32-bit draw.
    buffered: Option<u32>,
}

impl NumpyRng {
    /// `np.random.default_rng(seed)`, which is also what gymnasium's
    /// `reset(seed=seed)` builds.
    pub fn new(seed: u64) -> Self {
        let s = seed_sequence_state(seed);
        let initstate = (u128::from(s[0]) << 64) | u128::from(s[1]);
        let initseq = (u128::from(s[2]) << 64) | u128::from(s[3]);
        let mut rng = Self {
            state: 0,
            inc: (initseq << 1) | 1,
            buffered: None,
        };
        rng.step();
        rng.state = rng.state.wrapping_add(initstate);
        rng.step();
        rng
    }

    fn step(&mut self) {
        self.state = self.state.wrapping_mul(MULT).wrapping_add(self.inc);
    }

    /// One 64-bit output.
    pub fn next_u64(&mut self) -> u64 {
        self.step();
        let hi = (self.state >> 64) as u64;
        let lo = self.state as u64;
        (hi ^ lo).rotate_right((self.state >> 122) as u32)
    }

    /// One 32-bit output: the low half of a fresh 64-bit draw, then its high half.
    pub fn next_u32(&mut self) -> u32 {
        if let Some(v) = self.buffered.take() {
            return v;
        }
        let next = self.next_u64();
        self.buffered = Some((next >> 32) as u32);
        next as u32
    }

    /// A double in [0, 1) with 53 random bits.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / 9_007_199_254_740_992.0)
    }

    /// `Generator.integers(low, high)` (int64, high exclusive) for ranges that
    /// fit in 32 bits: Lemire's bounded method on 32-bit draws, as numpy does.
    /// Returns `low` when the range is empty or does not fit.
    pub fn integers(&mut self, low: i64, high: i64) -> i64 {
        let span = high.saturating_sub(low).saturating_sub(1);
        if span <= 0 || span >= i64::from(u32::MAX) {
            return low;
        }
        let rng = span as u32;
        let rng_excl = rng + 1;
        let mut m = u64::from(self.next_u32()) * u64::from(rng_excl);
        let mut leftover = m as u32;
        if leftover < rng_excl {
            let threshold = (u32::MAX - rng) % rng_excl;
            while leftover < threshold {
                m = u64::from(self.next_u32()) * u64::from(rng_excl);
                leftover = m as u32;
            }
        }
        low + (m >> 32) as i64
    }

    /// `Generator.uniform(low, high)`: `low + (high - low) * next_double`.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        let range = high - low;
        low + range * self.next_f64()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_deterministic_and_in_range() {
        let mut a = NumpyRng::new(100_000);
        let mut b = NumpyRng::new(100_000);
        for _ in 0..1000 {
            let x = a.integers(50, 450);
            assert_eq!(x, b.integers(50, 450));
            assert!((50..450).contains(&x));
            let u = a.uniform(-1.0, 1.0);
            assert_eq!(u.to_bits(), b.uniform(-1.0, 1.0).to_bits());
            assert!((-1.0..1.0).contains(&u));
        }
        assert_ne!(NumpyRng::new(1).next_u64(), NumpyRng::new(2).next_u64());
    }

    /// Values printed by numpy 2.4 (`PCG64(SeedSequence(seed)).random_raw(3)`
    /// and gym-pusht's reset draws); the conformance test checks many more.
    #[test]
    fn matches_numpy() {
        let cases: [(u64, [u64; 3], [i64; 4], f64); 4] = [
            (
                0,
                [0xa30febcfd9c2825f, 0x4510bdf882d9d721, 0x0a7d3da94ecde8b8],
                [390, 304, 253, 180],
                -2.8841484100105235,
            ),
            (
                1,
                [0x8306bdf37922e4ff, 0xf35196bbc152a866, 0x24e7a4f608ec18cd],
                [239, 254, 326, 385],
                -2.2358110930610913,
            ),
            (
                100_000,
                [0x203d426f28c01e11, 0x77f1f55a658f5194, 0xff5e178c04eb69aa],
                [113, 100, 219, 240],
                3.1260699166107457,
            ),
            (
                (1 << 40) + 7,
                [0xd46e9e2034de21aa, 0x415badc99c087675, 0x275ed40f045acb84],
                [132, 381, 282, 176],
                -2.1752970873616713,
            ),
        ];
        for (seed, raw, ints, angle) in cases {
            let mut r = NumpyRng::new(seed);
            let got: Vec<u64> = (0..3).map(|_| r.next_u64()).collect();
            assert_eq!(got, raw, "raw draws for seed {seed}");
            let mut g = NumpyRng::new(seed);
            let got = [
                g.integers(50, 450),
                g.integers(50, 450),
                g.integers(100, 400),
                g.integers(100, 400),
            ];
            assert_eq!(got, ints, "integers for seed {seed}");
            let a = g.uniform(-std::f64::consts::PI, std::f64::consts::PI);
            assert_eq!(a.to_bits(), angle.to_bits(), "angle for seed {seed}: {a}");
        }
    }
}
