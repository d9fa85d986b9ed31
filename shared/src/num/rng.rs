//! Random streams (SPEC 9).
//!
//! Every draw comes from a [`Stream`]: a PCG-XSL-RR 128/64 generator
//! (`rand_pcg::Lcg128Xsl64`, whose output sequence rand_pcg guarantees to
//! keep) seeded from a SHA-256 of (job seed, purpose, ids). Results then never
//! depend on worker count, task order, retries or restarts.
//!
//! Conversions to floats and integers are written out here rather than taken
//! from `rand`'s distributions, whose algorithms may change between versions.

use rand_core::RngCore;
use rand_pcg::Lcg128Xsl64;
use sha2::{Digest, Sha256};

/// What a stream is for; part of its key so that purposes never share draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Purpose {
    /// Default roll-library synthesis (ids: r index, u index).
    RollLibrary,
    /// Stochastic mesh (ids: quadrant combination).
    Mesh,
    /// Pathwise simulation in the backward pass (ids: k, roll pair, action, cell).
    Training,
    /// Evaluation runs (ids: run index).
    Evaluation,
    /// Ad-hoc sampling from the CLI (ids: sample index).
    Sampling,
    /// Benchmarks and tests.
    Test,
    /// Uncoordinated baseline value iteration (ids: altitude, k, heading,
    /// roll, action, speed grid indices).
    Uncoordinated,
}

impl Purpose {
    fn tag(self) -> &'static [u8] {
        match self {
            Purpose::RollLibrary => b"roll-library",
            Purpose::Mesh => b"mesh",
            Purpose::Training => b"training",
            Purpose::Evaluation => b"evaluation",
            Purpose::Sampling => b"sampling",
            Purpose::Test => b"test",
            Purpose::Uncoordinated => b"uncoordinated",
        }
    }
}

/// The identity of a family of streams: hash of (seed, purpose, ids).
/// Cheap to copy; [`StreamKey::stream`] opens member `index` of the family
/// without hashing, so one key per task and one stream per mesh point is cheap.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamKey {
    state: u128,
    inc: u128,
}

impl StreamKey {
    pub fn new(seed: u64, purpose: Purpose, ids: &[u64]) -> Self {
        let mut h = Sha256::new();
        h.update(b"tandem-stream-v1\0");
        h.update(seed.to_le_bytes());
        h.update(purpose.tag());
        h.update([0u8]);
        h.update((ids.len() as u64).to_le_bytes());
        for id in ids {
            h.update(id.to_le_bytes());
        }
        let d = h.finalize();
        let mut a = [0u8; 16];
        let mut b = [0u8; 16];
        a.copy_from_slice(&d[..16]);
        b.copy_from_slice(&d[16..]);
        StreamKey {
            state: u128::from_le_bytes(a),
            inc: u128::from_le_bytes(b),
        }
    }

    /// Stream number `index` of this family. Members differ in their PCG
    /// stream constant, so they are distinct sequences, not offsets of one.
    pub fn stream(&self, index: u64) -> Stream {
        let mix = splitmix128(index);
        Stream(Lcg128Xsl64::new(self.state ^ mix, self.inc ^ mix.rotate_left(64)))
    }
}

/// Avalanche an index into 128 bits (two rounds of SplitMix64).
fn splitmix128(i: u64) -> u128 {
    fn sm(mut z: u64) -> u64 {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    let lo = sm(i);
    let hi = sm(lo ^ 0xD6E8_FEB8_6659_FD93);
    ((hi as u128) << 64) | lo as u128
}

/// One random stream with the few conversions the models need.
#[derive(Debug, Clone)]
pub struct Stream(Lcg128Xsl64);

const TWO_M53: f64 = 1.0 / (1u64 << 53) as f64;
const TWO_M32: f64 = 1.0 / (1u64 << 32) as f64;

impl Stream {
    /// A stream keyed directly by (seed, purpose, ids).
    pub fn new(seed: u64, purpose: Purpose, ids: &[u64]) -> Self {
        StreamKey::new(seed, purpose, ids).stream(0)
    }

    #[inline(always)]
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform on [0, 1) with 53 random bits.
    #[inline(always)]
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * TWO_M53
    }

    /// Uniform on [lo, hi).
    #[inline(always)]
    pub fn uniform_in(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform integer in [0, n) by multiply-high (Lemire); the bias is
    /// below n / 2^64, far under any Monte Carlo error here. `n` must be > 0.
    #[inline(always)]
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }

    /// Symmetric triangle on [lo, hi]: the mean of two uniforms, which has
    /// exactly this law. Both uniforms come from one 64-bit draw (32 bits
    /// each: resolution 2^-32 of the width).
    #[inline(always)]
    pub fn triangle(&mut self, lo: f64, hi: f64) -> f64 {
        let x = self.next_u64();
        let u1 = (x >> 32) as f64 * TWO_M32;
        let u2 = (x & 0xFFFF_FFFF) as f64 * TWO_M32;
        lo + (hi - lo) * 0.5 * (u1 + u2)
    }

    /// Standard normal by Box-Muller (one of the pair; simple and portable).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform(); // (0, 1]: log is finite
        let u2 = self.uniform();
        (-2.0 * crate::num::trig::ln(u1)).sqrt() * crate::num::trig::cos(std::f64::consts::TAU * u2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_key_same_bits_different_keys_differ() {
        let a: Vec<u64> = (0..4)
            .map(|_| 0)
            .scan(Stream::new(7, Purpose::Test, &[1, 2]), |s, _| Some(s.next_u64()))
            .collect();
        let b: Vec<u64> = (0..4)
            .map(|_| 0)
            .scan(Stream::new(7, Purpose::Test, &[1, 2]), |s, _| Some(s.next_u64()))
            .collect();
        assert_eq!(a, b);
        let mut c = Stream::new(7, Purpose::Test, &[2, 1]);
        let mut d = Stream::new(7, Purpose::Mesh, &[1, 2]);
        let mut e = Stream::new(8, Purpose::Test, &[1, 2]);
        assert_ne!(a[0], c.next_u64());
        assert_ne!(a[0], d.next_u64());
        assert_ne!(a[0], e.next_u64());
    }

    #[test]
    fn stream_values_are_pinned() {
        // Pins the generator and the key derivation: a change here changes
        // every policy digest, so it must be deliberate.
        let mut s = Stream::new(1, Purpose::Test, &[]);
        let first = s.next_u64();
        assert_eq!(first, 0xfaa8_b792_f31a_a528);
        let mut again = Stream::new(1, Purpose::Test, &[]);
        assert_eq!(first, again.next_u64());
        let key = StreamKey::new(1, Purpose::Test, &[]);
        assert_eq!(key.stream(0).next_u64(), first);
        assert_ne!(key.stream(1).next_u64(), first);
    }

    #[test]
    fn triangle_moments() {
        // Triangle on [-1, 1]: mean 0, variance 4/24 = 1/6. With n draws the
        // standard error of the mean is sqrt(1/6 / n); of the variance about
        // sqrt((mu4 - sigma^4)/n) with mu4 = (b-a)^4/240 = 1/15. Tolerances
        // are 5 standard errors.
        let n = 200_000;
        let mut s = Stream::new(3, Purpose::Test, &[]);
        let xs: Vec<f64> = (0..n).map(|_| s.triangle(-1.0, 1.0)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        let se_mean = (1.0 / 6.0 / n as f64).sqrt();
        let se_var = ((1.0 / 15.0 - 1.0 / 36.0) / n as f64).sqrt();
        assert!(mean.abs() < 5.0 * se_mean, "mean {mean}");
        assert!((var - 1.0 / 6.0).abs() < 5.0 * se_var, "var {var}");
        assert!(xs.iter().all(|x| (-1.0..=1.0).contains(x)));
    }

    #[test]
    fn below_covers_range_uniformly() {
        let mut s = Stream::new(4, Purpose::Test, &[]);
        let n = 100_000;
        let mut counts = [0usize; 7];
        for _ in 0..n {
            counts[s.below(7)] += 1;
        }
        // Binomial sd of each count: sqrt(n p (1-p)); 5 sd tolerance.
        let p = 1.0 / 7.0;
        let sd = (n as f64 * p * (1.0 - p)).sqrt();
        for c in counts {
            assert!((c as f64 - n as f64 * p).abs() < 5.0 * sd, "{counts:?}");
        }
    }

    #[test]
    fn normal_moments() {
        let n = 200_000;
        let mut s = Stream::new(5, Purpose::Test, &[]);
        let xs: Vec<f64> = (0..n).map(|_| s.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        // se(mean) = 1/sqrt(n); se(var) = sqrt(2/n); 5 standard errors.
        assert!(mean.abs() < 5.0 / (n as f64).sqrt());
        assert!((var - 1.0).abs() < 5.0 * (2.0 / n as f64).sqrt());
    }
}
