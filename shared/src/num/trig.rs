//! Elementary functions built from IEEE `+ - * / sqrt` only.
//!
//! Platform libms (glibc picks FMA or non-FMA variants at run time) may
//! differ in the last bit, and a one-ulp difference in a heading changes a
//! whole simulated path. Every transcendental that feeds a state, a table
//! or a random draw goes through this module (or the pure-Rust `libm`
//! crate), so a policy's bits do not depend on the machine that computed it.
//!
//! `sin_cos` is also the kernel's hot path: inlined, branch-light, ~1 ulp.

// The kernel constants below are copied verbatim from msun; each decimal
// denotes its nearest double, as there.
#![allow(clippy::excessive_precision)]

use std::f64::consts::FRAC_2_PI;
/// `pi/2` split (Cody-Waite): the first part has 33 significant bits so
/// `k * PIO2_1` is exact for `|k| < 2^20`.
const PIO2_1: f64 = 1.570_796_326_734_125_614_17;
const PIO2_1T: f64 = 6.077_100_506_506_192_249_32e-11;

// Minimax kernels on [-pi/4, pi/4] (FreeBSD msun k_sin.c / k_cos.c).
const S1: f64 = -1.666_666_666_666_663_243_48e-1;
const S2: f64 = 8.333_333_333_322_489_461_24e-3;
const S3: f64 = -1.984_126_982_985_794_931_34e-4;
const S4: f64 = 2.755_731_370_707_006_767_89e-6;
const S5: f64 = -2.505_076_025_340_686_341_95e-8;
const S6: f64 = 1.589_690_995_211_550_102_21e-10;
const C1: f64 = 4.166_666_666_666_660_190_37e-2;
const C2: f64 = -1.388_888_888_887_410_957_49e-3;
const C3: f64 = 2.480_158_728_947_672_941_78e-5;
const C4: f64 = -2.755_731_435_139_066_330_35e-7;
const C5: f64 = 2.087_572_321_298_174_827_90e-9;
const C6: f64 = -1.135_964_755_778_819_482_65e-11;

/// `(sin x, cos x)` for `|x| < 2^19 pi` (all angles here are wrapped or
/// small); errors about 1 ulp.
#[inline(always)]
pub fn sin_cos(x: f64) -> (f64, f64) {
    // Nearest quadrant by the 1.5*2^52 trick: branch-free and vectorisable
    // (no float-to-int conversion); the low mantissa bits hold k mod 4.
    let shifted = x * FRAC_2_PI + ROUND_MAGIC;
    let q = shifted.to_bits() & 3;
    let kd = shifted - ROUND_MAGIC;
    let r = (x - kd * PIO2_1) - kd * PIO2_1T;
    let z = r * r;
    let s = r + r * z * (S1 + z * (S2 + z * (S3 + z * (S4 + z * (S5 + z * S6)))));
    let hz = 0.5 * z;
    let w = 1.0 - hz;
    let c = w + (((1.0 - w) - hz) + z * z * (C1 + z * (C2 + z * (C3 + z * (C4 + z * (C5 + z * C6))))));
    // Quadrant q: (s, c), (c, -s), (-s, -c), (-c, s), as selects and sign flips.
    let swap = q & 1 != 0;
    let (a, b) = if swap { (c, s) } else { (s, c) };
    let sign_a = (q >> 1) << 63;
    let sign_b = ((q + 1) >> 1 & 1) << 63;
    (
        f64::from_bits(a.to_bits() ^ sign_a),
        f64::from_bits(b.to_bits() ^ sign_b),
    )
}

/// `1.5 * 2^52`: adding and subtracting it rounds to the nearest integer
/// (ties to even) for `|x| < 2^51`.
pub const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0;

/// Nearest integer, ties to even, for `|x| < 2^51`.
#[inline(always)]
pub fn round_even(x: f64) -> f64 {
    (x + ROUND_MAGIC) - ROUND_MAGIC
}

#[inline(always)]
pub fn sin(x: f64) -> f64 {
    sin_cos(x).0
}

#[inline(always)]
pub fn cos(x: f64) -> f64 {
    sin_cos(x).1
}

/// `floor` without a libm call (baseline x86-64 has no rounding instruction).
#[inline(always)]
pub fn floor(x: f64) -> f64 {
    if x.abs() >= 4_503_599_627_370_496.0 {
        return x; // already an integer (or NaN/inf)
    }
    let t = x as i64 as f64;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

pub use libm::{atan2, exp, log as ln, tan};

/// Wraps an angle into [-pi, pi).
#[inline(always)]
pub fn wrap_angle(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    // Branch-free (selects only) so the kernel's loops vectorise; angles in
    // [-pi, pi) come back unchanged, bit for bit.
    let r = a - TAU * round_even(a * (1.0 / TAU));
    let r = if r >= PI { r - TAU } else { r };
    if r < -PI {
        r + TAU
    } else {
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sin_cos_matches_std_to_a_few_ulp() {
        let mut worst = 0.0f64;
        let n = 200_000;
        for i in 0..=n {
            let x = -50.0 + 100.0 * i as f64 / n as f64;
            let (s, c) = sin_cos(x);
            worst = worst.max((s - x.sin()).abs()).max((c - x.cos()).abs());
        }
        // ~2 ulp of 1.0; std's own error is below 1 ulp.
        assert!(worst < 5e-16, "worst {worst}");
        for x in [
            0.0,
            -0.0,
            1e-300,
            std::f64::consts::PI,
            -std::f64::consts::PI,
            std::f64::consts::FRAC_PI_4,
        ] {
            let (s, c) = sin_cos(x);
            assert!((s - x.sin()).abs() < 3e-16 && (c - x.cos()).abs() < 3e-16, "{x}");
        }
    }

    #[test]
    fn floor_matches_std() {
        for x in [
            -2.5,
            -2.0,
            -0.1,
            -0.0,
            0.0,
            0.3,
            1.0,
            7.9,
            1e17,
            -1e17,
            4503599627370495.5,
        ] {
            assert_eq!(floor(x), x.floor(), "{x}");
        }
    }
}
