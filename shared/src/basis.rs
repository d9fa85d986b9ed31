//! The per-cell regression basis of SPEC.md section 6: intercept, the 7
//! coordinates of `chi = (x1, y1, psir1, x2, y2, psir2, v)` and their 28
//! products `chi_a chi_b` (a <= b), 36 functions in all.
//!
//! Index layout (shared by [`quadratic_basis`], [`eval_quadratic`] and the
//! coefficients the lasso stores): 0 = intercept; `1 + a` = `chi[a]`; then the
//! products in lexicographic order of `(a, b)`, `a <= b`, i.e. `(0,0), (0,1),
//! ..., (0,6), (1,1), ..., (6,6)`, starting at index 8.

/// Dimension of `chi`.
pub const N_CHI: usize = 7;
/// Number of basis functions (1 + 7 + 28).
pub const N_BASIS: usize = 36;

/// Index of the product `chi[a] * chi[b]` (requires `a <= b < N_CHI`).
#[inline(always)]
pub const fn product_index(a: usize, b: usize) -> usize {
    // Rows before `a` hold 7 + 6 + ... + (7 - a + 1) products.
    1 + N_CHI + a * N_CHI - a * (a.saturating_sub(1)) / 2 - a + b
}

/// The pair `(a, b)` of basis index `k` in `1 + N_CHI..N_BASIS`, or `None`
/// for the intercept and the linear terms.
pub fn product_pair(k: usize) -> Option<(usize, usize)> {
    let mut idx = 1 + N_CHI;
    for a in 0..N_CHI {
        for b in a..N_CHI {
            if idx == k {
                return Some((a, b));
            }
            idx += 1;
        }
    }
    None
}

/// The 36 basis values at `chi`.
#[inline]
pub fn quadratic_basis(chi: &[f64; N_CHI]) -> [f64; N_BASIS] {
    let mut out = [0.0; N_BASIS];
    out[0] = 1.0;
    out[1..=N_CHI].copy_from_slice(chi);
    let mut k = 1 + N_CHI;
    for a in 0..N_CHI {
        for b in a..N_CHI {
            out[k] = chi[a] * chi[b];
            k += 1;
        }
    }
    out
}

/// `dot(coef, quadratic_basis(chi))`, evaluated in nested (Horner-like) form
/// `c0 + sum_a chi_a (c_a + sum_{b >= a} c_ab chi_b)`: 35 multiply-adds, no
/// allocation, fully unrolled by the compiler (the loop bounds are constants).
/// This is the policy hot loop's quadratic evaluation.
#[inline]
pub fn eval_quadratic(coef: &[f64; N_BASIS], chi: &[f64; N_CHI]) -> f64 {
    let mut acc = coef[0];
    let mut k = 1 + N_CHI;
    for a in 0..N_CHI {
        let mut inner = coef[1 + a];
        for &cb in &chi[a..] {
            inner += coef[k] * cb;
            k += 1;
        }
        acc += chi[a] * inner;
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{Purpose, Stream};

    #[test]
    fn layout_matches_spec_order() {
        let chi = [2.0, 3.0, 5.0, 7.0, 11.0, 13.0, 17.0];
        let phi = quadratic_basis(&chi);
        assert_eq!(phi[0], 1.0);
        assert_eq!(&phi[1..8], &chi);
        // First products: x1*x1, x1*y1, ..., x1*v, then y1*y1.
        assert_eq!(phi[8], 4.0);
        assert_eq!(phi[9], 6.0);
        assert_eq!(phi[14], 2.0 * 17.0);
        assert_eq!(phi[15], 9.0);
        assert_eq!(phi[35], 17.0 * 17.0);
        let mut k = 8;
        for a in 0..N_CHI {
            for b in a..N_CHI {
                assert_eq!(product_index(a, b), k);
                assert_eq!(product_pair(k), Some((a, b)));
                assert_eq!(phi[k], chi[a] * chi[b]);
                k += 1;
            }
        }
        assert_eq!(k, N_BASIS);
        assert_eq!(product_pair(7), None);
        assert_eq!(product_pair(36), None);
    }

    #[test]
    fn eval_equals_dot_product() {
        let mut rng = Stream::new(11, Purpose::Test, &[1]);
        for _ in 0..2000 {
            let mut coef = [0.0; N_BASIS];
            for c in coef.iter_mut() {
                *c = rng.normal() * 10f64.powf(rng.uniform_in(-4.0, 2.0));
            }
            let chi = [
                rng.uniform_in(-175.0, 175.0),
                rng.uniform_in(-175.0, 175.0),
                rng.uniform_in(-3.2, 3.2),
                rng.uniform_in(-175.0, 175.0),
                rng.uniform_in(-175.0, 175.0),
                rng.uniform_in(-3.2, 3.2),
                rng.uniform_in(4.5, 12.5),
            ];
            let phi = quadratic_basis(&chi);
            let dot: f64 = coef.iter().zip(&phi).map(|(c, p)| c * p).sum();
            // Scale of the terms, so cancellation does not make the check vacuous
            // or impossible.
            let scale: f64 = coef.iter().zip(&phi).map(|(c, p)| (c * p).abs()).sum();
            let fast = eval_quadratic(&coef, &chi);
            assert!(
                (fast - dot).abs() <= 1e-12 * scale,
                "fast {fast} dot {dot} scale {scale}"
            );
        }
    }
}
