//! The per-cell regression basis of docs/model.md section 6: intercept, the 7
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

/// The pairs `(a, b)` of the product terms, in basis order (index
/// `1 + N_CHI + i` is `chi[a] * chi[b]` for `PRODUCT_PAIRS[i] = (a, b)`).
pub const PRODUCT_PAIRS: [(usize, usize); N_BASIS - 1 - N_CHI] = {
    let mut p = [(0, 0); N_BASIS - 1 - N_CHI];
    let (mut a, mut k) = (0, 0);
    while a < N_CHI {
        let mut b = a;
        while b < N_CHI {
            p[k] = (a, b);
            k += 1;
            b += 1;
        }
        a += 1;
    }
    p
};

/// The pair `(a, b)` of basis index `k` in `1 + N_CHI..N_BASIS`, or `None`
/// for the intercept and the linear terms.
pub fn product_pair(k: usize) -> Option<(usize, usize)> {
    PRODUCT_PAIRS.get(k.checked_sub(1 + N_CHI)?).copied()
}

/// The 36 basis values at `chi`.
#[inline]
pub fn quadratic_basis(chi: &[f64; N_CHI]) -> [f64; N_BASIS] {
    let mut out = [[0.0; 1]; N_BASIS];
    quadratic_basis_lanes(&chi.map(|x| [x]), &mut out);
    out.map(|[b]| b)
}

/// [`quadratic_basis`] of `L` points at once, transposed: `xt[j][t]` is
/// coordinate `j` of point `t`, `out[term][t]` (an out-parameter: the
/// 1.2 KB array returned by value was copied with `memcpy`). Each lane forms the
/// products `quadratic_basis` forms, so the bits are the same; written over
/// lanes so that the compiler emits `L`-lane products (the decision loop
/// evaluates four states of one cell together).
#[inline(always)]
pub fn quadratic_basis_lanes<const L: usize>(xt: &[[f64; L]; N_CHI], out: &mut [[f64; L]; N_BASIS]) {
    out[0] = [1.0; L];
    out[1..=N_CHI].copy_from_slice(xt);
    for (o, &(a, b)) in out[1 + N_CHI..].iter_mut().zip(&PRODUCT_PAIRS) {
        for t in 0..L {
            o[t] = xt[a][t] * xt[b][t];
        }
    }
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
    use crate::num::rng::{Purpose, Stream};

    #[test]
    fn lanes_are_the_one_point_basis_bit_for_bit() {
        let mut rng = Stream::new(2, Purpose::Test, &[]);
        for _ in 0..1000 {
            let pts: [[f64; N_CHI]; 4] =
                std::array::from_fn(|_| std::array::from_fn(|_| rng.uniform_in(-300.0, 300.0)));
            let xt: [[f64; 4]; N_CHI] = std::array::from_fn(|j| std::array::from_fn(|t| pts[t][j]));
            let mut out = [[0.0; 4]; N_BASIS];
            quadratic_basis_lanes(&xt, &mut out);
            for (t, p) in pts.iter().enumerate() {
                let one = quadratic_basis(p);
                for k in 0..N_BASIS {
                    assert_eq!(out[k][t].to_bits(), one[k].to_bits(), "term {k} lane {t}");
                }
            }
        }
        // The table is the lexicographic (a <= b) order the layout documents.
        for (i, &(a, b)) in PRODUCT_PAIRS.iter().enumerate() {
            assert_eq!(product_index(a, b), 1 + N_CHI + i);
            assert_eq!(product_pair(1 + N_CHI + i), Some((a, b)));
        }
        assert_eq!(product_pair(N_CHI), None);
        assert_eq!(product_pair(N_BASIS), None);
    }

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
