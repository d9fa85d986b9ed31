//! Unit tests of the square-root lasso: bit-identity of the kernels and
//! builds, optimality (KKT, closed forms, QR), invariances and bad input.

use super::columns::{NC, P};
use super::dot::{dot, gram_lower};
use super::fit::prepare_cell_portable;
use super::*;
use crate::num::rng::{Purpose, Stream};
use crate::regress::basis::{eval_quadratic, quadratic_basis, N_BASIS, N_CHI, PRODUCT_PAIRS as PAIRS};
use faer::prelude::SolveLstsq;
use faer::Mat;
use std::f64::consts::PI;

/// Coordinate ranges of one mesh-like cell: UAV 1 in the first quadrant
/// with relative heading in a quarter turn, UAV 2 in the second, `v` in
/// the lower half. Narrow ranges make `chi_a` and `chi_a^2` strongly
/// correlated, as in the real partition.
const CELL: [(f64, f64); N_CHI] = [
    (0.0, 175.0),
    (0.0, 175.0),
    (-PI, -PI / 2.0),
    (-175.0, 0.0),
    (0.0, 175.0),
    (PI / 2.0, PI),
    (4.5, 8.5),
];
/// Whole-mesh ranges.
const WIDE: [(f64, f64); N_CHI] = [
    (-175.0, 175.0),
    (-175.0, 175.0),
    (-PI, PI),
    (-175.0, 175.0),
    (-175.0, 175.0),
    (-PI, PI),
    (4.5, 12.5),
];

/// The blocked Gram is the pair-by-pair dot products bit for bit, for
/// sizes below, at and around the block and lane widths.
#[test]
fn blocked_gram_is_pairwise_dots_bit_for_bit() {
    let mut rng = Stream::new(7, Purpose::Test, &[]);
    for n in [1usize, 7, 8, 9, 127, 128, 129, 1000, 4003] {
        let x: Vec<f64> = (0..n * NC).map(|_| rng.uniform_in(-50.0, 50.0)).collect();
        let mut m = [0.0; NC * NC];
        gram_lower(&x, n, NC, &mut m);
        for j in 0..NC {
            for i in j..NC {
                let d = dot(&x[i * n..(i + 1) * n], &x[j * n..(j + 1) * n]);
                assert_eq!(m[j * NC + i].to_bits(), d.to_bits(), "n {n} pair ({i}, {j})");
            }
        }
    }
}

/// Features that are smooth but not quadratic in the cell (what
/// `Q_unc` looks like), and the fitted value with them.
fn feature_rows(chi: &[[f64; N_CHI]]) -> Vec<[f64; N_FEATURES]> {
    chi.iter()
        .map(|c| [50.0 * (c[0] / 40.0).sin() + c[1], (c[3] / 60.0).powi(3) * 20.0])
        .collect()
}

fn fitted_with(fit: &CellFit, chi: &[[f64; N_CHI]], f: &[[f64; N_FEATURES]]) -> Vec<f64> {
    let g = fit.features.unwrap_or([0.0; N_FEATURES]);
    chi.iter()
        .zip(f)
        .map(|(c, r)| eval_quadratic(&fit.coef, c) + g[0] * r[0] + g[1] * r[1])
        .collect()
}

/// Least squares with unpenalised features (projected out in Gram form)
/// is least squares on the 38 columns: QR of the raw design agrees to
/// rounding (1e-9 relative, far below the 1e-2 noise), and the features'
/// true coefficients are recovered within a few standard errors.
#[test]
fn features_least_squares_is_least_squares_on_all_columns() {
    let mut rng = Stream::new(21, Purpose::Test, &[]);
    let chi = draw_chi(&mut rng, 1500, &CELL);
    let f = feature_rows(&chi);
    let truth = random_truth(&mut rng, &CELL);
    let y: Vec<f64> = responses(&mut rng, &chi, &truth, 0.01)
        .iter()
        .zip(&f)
        .map(|(v, r)| v + 1.5 * r[0] - 0.7 * r[1])
        .collect();
    let mut ws = LassoWorkspace::new();
    let design = CellDesign::new(&mut ws, &chi).unwrap();
    let fit = fit_cell_with_features(&mut ws, &design, &chi, &y, &f, 0.0).unwrap();
    // Reference: QR on [basis, F] (columns equilibrated).
    let n = chi.len();
    let mut a = Mat::<f64>::zeros(n, N_BASIS + N_FEATURES);
    for (i, c) in chi.iter().enumerate() {
        for (k, v) in quadratic_basis(c).into_iter().chain(f[i]).enumerate() {
            a[(i, k)] = v;
        }
    }
    for k in 0..N_BASIS + N_FEATURES {
        let m = (0..n).map(|i| a[(i, k)].abs()).fold(0.0, f64::max);
        for i in 0..n {
            a[(i, k)] /= m;
        }
    }
    let rhs = Mat::<f64>::from_fn(n, 1, |i, _| y[i]);
    let x = a.qr().solve_lstsq(&rhs);
    let reference: Vec<f64> = (0..n).map(|i| (&a * &x)[(i, 0)]).collect();
    let ours = fitted_with(&fit, &chi, &f);
    assert!(
        rel_diff(&ours, &reference) < 1e-9,
        "{}",
        rel_diff(&ours, &reference)
    );
    let g = fit.features.unwrap();
    // Noise sd is 1% of the quadratic signal (order 10): the features'
    // coefficient errors are well under 0.05 at n = 1500.
    assert!((g[0] - 1.5).abs() < 0.05 && (g[1] + 0.7).abs() < 0.05, "{g:?}");
}

/// With a penalty, the basis part satisfies the square-root lasso KKT
/// conditions for the response less the features' part, and the
/// residual is orthogonal to each feature (their coefficients are
/// unpenalised): the exact optimum, not an approximation.
#[test]
fn features_lasso_is_optimal_with_unpenalised_features() {
    let mut rng = Stream::new(22, Purpose::Test, &[]);
    let chi = draw_chi(&mut rng, 1200, &CELL);
    let f = feature_rows(&chi);
    let truth = random_truth(&mut rng, &CELL);
    let y: Vec<f64> = responses(&mut rng, &chi, &truth, 0.3)
        .iter()
        .zip(&f)
        .map(|(v, r)| v + 0.8 * r[0] + 0.4 * r[1])
        .collect();
    let mut ws = LassoWorkspace::new();
    let design = CellDesign::new(&mut ws, &chi).unwrap();
    for lambda in [1.0, 3.0, 10.0] {
        let fit = fit_cell_with_features(&mut ws, &design, &chi, &y, &f, lambda).unwrap();
        let g = fit.features.unwrap();
        let y_less: Vec<f64> = y
            .iter()
            .zip(&f)
            .map(|(v, r)| v - g[0] * r[0] - g[1] * r[1])
            .collect();
        let v = kkt_violation(&chi, &y_less, lambda, &fit);
        assert!(v < 1e-7, "lambda {lambda}: KKT violation {v}");
        let r: Vec<f64> = y
            .iter()
            .zip(fitted_with(&fit, &chi, &f))
            .map(|(a, b)| a - b)
            .collect();
        let rn = r.iter().map(|x| x * x).sum::<f64>().sqrt();
        for k in 0..N_FEATURES {
            let mu = f.iter().map(|x| x[k]).sum::<f64>() / f.len() as f64;
            let col: Vec<f64> = f.iter().map(|x| x[k] - mu).collect();
            let cn = col.iter().map(|x| x * x).sum::<f64>().sqrt();
            let rho = col.iter().zip(&r).map(|(a, b)| a * b).sum::<f64>() / (cn * rn);
            assert!(
                rho.abs() < 1e-8,
                "lambda {lambda} feature {k}: correlation with the residual {rho}"
            );
        }
    }
}

/// A constant feature (a cell the baseline's grid sees as one value)
/// gets coefficient 0 and leaves the fit the plain fit; a feature equal
/// to a basis column takes that column's place; non-finite features
/// and a wrong row count are refused by name.
#[test]
fn degenerate_features_are_dropped_or_refused() {
    let mut rng = Stream::new(23, Purpose::Test, &[]);
    let chi = draw_chi(&mut rng, 900, &CELL);
    let truth = random_truth(&mut rng, &CELL);
    let y = responses(&mut rng, &chi, &truth, 0.1);
    let mut ws = LassoWorkspace::new();
    let design = CellDesign::new(&mut ws, &chi).unwrap();
    let plain = fit_cell_with_design(&mut ws, &design, &chi, &y, 0.0).unwrap();
    let constant: Vec<[f64; N_FEATURES]> = chi.iter().map(|_| [7.0, 7.0]).collect();
    let fit = fit_cell_with_features(&mut ws, &design, &chi, &y, &constant, 0.0).unwrap();
    assert_eq!(fit.features, Some([0.0, 0.0]));
    assert!(rel_diff(&fitted(&fit, &chi), &fitted(&plain, &chi)) < 1e-12);
    let dup: Vec<[f64; N_FEATURES]> = chi.iter().map(|c| [c[0], c[0] * 2.0]).collect();
    let fit = fit_cell_with_features(&mut ws, &design, &chi, &y, &dup, 0.0).unwrap();
    let d = fitted_with(&fit, &chi, &dup);
    assert!(
        rel_diff(&d, &fitted(&plain, &chi)) < 1e-9,
        "{}",
        rel_diff(&d, &fitted(&plain, &chi))
    );
    let mut bad = constant.clone();
    bad[5][1] = f64::NAN;
    assert_eq!(
        fit_cell_with_features(&mut ws, &design, &chi, &y, &bad, 0.0).unwrap_err(),
        FitError::NonFiniteFeature { row: 5 }
    );
    assert!(matches!(
        fit_cell_with_features(&mut ws, &design, &chi, &y, &constant[..10], 0.0),
        Err(FitError::DimensionMismatch { .. })
    ));
}

/// A fit from a precomputed design is the plain fit, bit for bit, and
/// a design of other points is refused.
#[test]
fn fit_with_design_equals_plain_fit() {
    let mut rng = Stream::new(9, Purpose::Test, &[]);
    let chi = draw_chi(&mut rng, 777, &CELL);
    let mut ws = LassoWorkspace::new();
    let design = CellDesign::new(&mut ws, &chi).unwrap();
    for lambda in [0.0, 3.0] {
        for trial in 0..3 {
            let y: Vec<f64> = chi
                .iter()
                .map(|c| c[0] * c[4] * trial as f64 + c[2] + rng.uniform_in(-5.0, 5.0))
                .collect();
            let a = fit_cell(&chi, &y, lambda).unwrap();
            let b = fit_cell_with_design(&mut ws, &design, &chi, &y, lambda).unwrap();
            for (u, v) in a.coef.iter().zip(&b.coef) {
                assert_eq!(u.to_bits(), v.to_bits(), "lambda {lambda} trial {trial}");
            }
            assert_eq!(a.diag.r2.to_bits(), b.diag.r2.to_bits());
        }
    }
    let other = draw_chi(&mut rng, 500, &CELL);
    let y = vec![1.0; 500];
    assert!(matches!(
        fit_cell_with_design(&mut ws, &design, &other, &y, 0.0),
        Err(FitError::DimensionMismatch { .. })
    ));
}

/// A workspace shared by the fits of several cells, as a thread's is,
/// gives each fit the bits of a fresh workspace: the cached basis
/// columns are its design's, and any other use of the workspace drops
/// them.
#[test]
fn shared_workspace_fits_are_fresh_workspace_fits() {
    let mut rng = Stream::new(10, Purpose::Test, &[]);
    let mut ws = LassoWorkspace::new();
    let cells: Vec<Vec<[f64; N_CHI]>> = (0..3).map(|_| draw_chi(&mut rng, 400, &CELL)).collect();
    let designs: Vec<CellDesign> = cells
        .iter()
        .map(|c| CellDesign::new(&mut ws, c).unwrap())
        .collect();
    for order in [[0, 0, 1, 0, 2, 2, 1], [2, 1, 0, 1, 1, 2, 0]] {
        for (step, &c) in order.iter().enumerate() {
            let y: Vec<f64> = cells[c]
                .iter()
                .map(|p| p[1] * p[5] + step as f64 + rng.uniform_in(-3.0, 3.0))
                .collect();
            let fresh =
                fit_cell_with_design(&mut LassoWorkspace::new(), &designs[c], &cells[c], &y, 1.0).unwrap();
            let shared = fit_cell_with_design(&mut ws, &designs[c], &cells[c], &y, 1.0).unwrap();
            for (u, v) in fresh.coef.iter().zip(&shared.coef) {
                assert_eq!(u.to_bits(), v.to_bits(), "order {order:?} step {step}");
            }
            if step == 3 {
                // A plain fit and a new design in between rebuild the columns.
                fit_cell(&cells[(c + 1) % 3], &y, 0.0).unwrap();
                prepare_cell(&mut ws, &cells[(c + 1) % 3], &y).unwrap();
                CellDesign::new(&mut ws, &cells[(c + 2) % 3]).unwrap();
            }
        }
    }
}

/// The AVX2 build of a cell's preparation gives the portable bits.
#[test]
fn dispatched_and_portable_preparation_agree() {
    let mut rng = Stream::new(8, Purpose::Test, &[]);
    let chi = draw_chi(&mut rng, 1001, &CELL);
    let y: Vec<f64> = chi
        .iter()
        .map(|c| c[0] * c[1] + rng.uniform_in(-10.0, 10.0))
        .collect();
    let a = prepare_cell(&mut LassoWorkspace::new(), &chi, &y).unwrap();
    let b = prepare_cell_portable(&mut LassoWorkspace::new(), &chi, &y).unwrap();
    let fa = a.fit(0.5).unwrap();
    let fb = b.fit(0.5).unwrap();
    assert_eq!(a.rss_ls.to_bits(), b.rss_ls.to_bits());
    for (u, v) in fa.coef.iter().zip(&fb.coef) {
        assert_eq!(u.to_bits(), v.to_bits());
    }
}

fn draw_chi(rng: &mut Stream, n: usize, ranges: &[(f64, f64); N_CHI]) -> Vec<[f64; N_CHI]> {
    (0..n)
        .map(|_| {
            let mut c = [0.0; N_CHI];
            for (v, &(lo, hi)) in c.iter_mut().zip(ranges) {
                *v = rng.uniform_in(lo, hi);
            }
            c
        })
        .collect()
}

/// Random quadratic truth: each term has a typical contribution of order
/// one over the ranges (so no term is negligible by scale alone), about
/// half of them zero.
fn random_truth(rng: &mut Stream, ranges: &[(f64, f64); N_CHI]) -> [f64; N_BASIS] {
    let mag: Vec<f64> = ranges.iter().map(|&(lo, hi)| lo.abs().max(hi.abs())).collect();
    let mut coef = [0.0; N_BASIS];
    coef[0] = rng.normal() * 10.0;
    for a in 0..N_CHI {
        if rng.uniform() < 0.5 {
            coef[1 + a] = rng.normal() / mag[a];
        }
    }
    for (k, &(a, b)) in PAIRS.iter().enumerate() {
        if rng.uniform() < 0.5 {
            coef[8 + k] = rng.normal() / (mag[a] * mag[b]);
        }
    }
    coef
}

/// Responses: truth plus Gaussian noise of `noise` times the signal's sd.
fn responses(rng: &mut Stream, chi: &[[f64; N_CHI]], truth: &[f64; N_BASIS], noise: f64) -> Vec<f64> {
    let f: Vec<f64> = chi.iter().map(|c| eval_quadratic(truth, c)).collect();
    let n = f.len() as f64;
    let mu = f.iter().sum::<f64>() / n;
    let sd = (f.iter().map(|v| (v - mu) * (v - mu)).sum::<f64>() / n).sqrt();
    f.iter().map(|v| v + noise * sd * rng.normal()).collect()
}

fn fitted(fit: &CellFit, chi: &[[f64; N_CHI]]) -> Vec<f64> {
    chi.iter().map(|c| eval_quadratic(&fit.coef, c)).collect()
}

/// `||a - b|| / ||b||`.
fn rel_diff(a: &[f64], b: &[f64]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
    let den: f64 = b.iter().map(|y| y * y).sum();
    (num / den).sqrt()
}

/// Independent least squares: Householder QR (faer) on the raw basis with
/// columns equilibrated by their max-abs (which leaves the fitted values
/// unchanged and keeps QR's accuracy independent of the raw scales).
/// `cols` selects the basis columns used.
fn qr_fitted(chi: &[[f64; N_CHI]], y: &[f64], cols: &[usize]) -> Vec<f64> {
    let n = chi.len();
    let mut a = Mat::<f64>::zeros(n, cols.len());
    for (i, c) in chi.iter().enumerate() {
        let phi = quadratic_basis(c);
        for (k, &j) in cols.iter().enumerate() {
            a[(i, k)] = phi[j];
        }
    }
    for k in 0..cols.len() {
        let m = (0..n).map(|i| a[(i, k)].abs()).fold(0.0, f64::max);
        for i in 0..n {
            a[(i, k)] /= m;
        }
    }
    let mut rhs = Mat::<f64>::zeros(n, 1);
    for i in 0..n {
        rhs[(i, 0)] = y[i];
    }
    let x = a.qr().solve_lstsq(&rhs);
    let f = &a * &x;
    (0..n).map(|i| f[(i, 0)]).collect()
}

/// Closed form for `H^T H = n I` (derivation): the lasso with penalty
/// `t = lambda sigma` soft-thresholds the least-squares coefficients
/// `z_j = c_j / n` at `t / n`, and its RSS is
/// `RSS_ls + n sum_j min(|z_j|, t/n)^2`. The square-root lasso is the
/// fixed point `sigma^2 = RSS(lambda sigma)`. With the active set
/// `A = {j : |z_j| > lambda sigma / n}` of size `k`, this is linear in
/// `sigma^2`: `sigma^2 (1 - k lambda^2 / n) = RSS_ls + n sum_{j not in A}
/// z_j^2`. Try `A` = the `k` largest `|z_j|` for `k = 0, 1, ...` and keep
/// the one whose threshold `lambda sigma / n` separates them from the
/// rest.
fn orthogonal_closed_form(z: &[f64], rss_ls: f64, n: f64, lambda: f64) -> (Vec<f64>, f64) {
    let mut order: Vec<usize> = (0..z.len()).collect();
    order.sort_by(|&i, &j| z[j].abs().total_cmp(&z[i].abs()));
    for k in 0..=z.len() {
        let rest: f64 = order[k..].iter().map(|&j| z[j] * z[j]).sum();
        let denom = 1.0 - k as f64 * lambda * lambda / n;
        if denom <= 0.0 {
            break;
        }
        let sigma = ((rss_ls + n * rest) / denom).sqrt();
        let thr = lambda * sigma / n;
        let above = order[..k].iter().all(|&j| z[j].abs() > thr);
        let below = order[k..].iter().all(|&j| z[j].abs() <= thr);
        if above && below {
            let b = z.iter().map(|&v| v.signum() * (v.abs() - thr).max(0.0)).collect();
            return (b, sigma);
        }
    }
    panic!("no consistent active set");
}

#[test]
fn orthogonal_design_matches_closed_form() {
    let n = 1000.0;
    let p = 10;
    let mut g = vec![0.0; p * p];
    for j in 0..p {
        g[j * p + j] = n;
    }
    let cases: [(&[f64], f64, f64); 4] = [
        (
            &[2.0, -1.0, 0.5, -0.2, 0.09, 0.05, -0.01, 0.0, 0.3, -0.12],
            n,
            3.0,
        ),
        (
            &[2.0, -1.0, 0.5, -0.2, 0.09, 0.05, -0.01, 0.0, 0.3, -0.12],
            n,
            0.5,
        ),
        (
            &[2.0, -1.0, 0.5, -0.2, 0.09, 0.05, -0.01, 0.0, 0.3, -0.12],
            0.01 * n,
            30.0,
        ),
        (&[0.01, -0.02, 0.005, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.001], n, 3.0),
    ];
    for (z, rss_ls, lambda) in cases {
        let c: Vec<f64> = z.iter().map(|v| v * n).collect();
        let yy = rss_ls + n * z.iter().map(|v| v * v).sum::<f64>();
        let (b_ref, sigma_ref) = orthogonal_closed_form(z, rss_ls, n, lambda);
        let fit = sqrt_lasso_gram(&g, &c, yy, lambda).unwrap();
        assert_eq!(fit.b.len(), p);
        for (j, (&bj, &rj)) in fit.b.iter().zip(&b_ref).enumerate() {
            assert!(
                (bj - rj).abs() <= 1e-10 * (1.0 + rj.abs()),
                "lambda {lambda} j {j}: {bj} vs {rj}"
            );
            assert_eq!(bj == 0.0, rj == 0.0, "support differs at {j}");
        }
        assert!((fit.sigma - sigma_ref).abs() <= 1e-10 * sigma_ref);
    }
    // The last case is all-zero: every |z_j| is below the threshold.
    let (b, _) = orthogonal_closed_form(&[0.01, -0.02, 0.005], n, n, 3.0);
    assert!(b.iter().all(|&v| v == 0.0));
}

#[test]
fn lambda_zero_is_least_squares() {
    let all: Vec<usize> = (0..N_BASIS).collect();
    for seed in 0..3u64 {
        for &n in &[100usize, 1000, 10_000] {
            for ranges in [&CELL, &WIDE] {
                let mut rng = Stream::new(seed, Purpose::Test, &[2, n as u64]);
                let chi = draw_chi(&mut rng, n, ranges);
                let truth = random_truth(&mut rng, ranges);
                let y = responses(&mut rng, &chi, &truth, 0.5);
                let fit = fit_cell(&chi, &y, 0.0).unwrap();
                let f = fitted(&fit, &chi);
                let f_qr = qr_fitted(&chi, &y, &all);
                let d = rel_diff(&f, &f_qr);
                assert!(d < 1e-8, "seed {seed} n {n}: rel diff {d}");
                assert_eq!(fit.diag.nnz, 35);
                assert_eq!(fit.diag.iterations, 0);
            }
        }
    }
}

#[test]
fn kkt_holds_on_random_designs() {
    let mut partial = 0;
    for seed in 0..3u64 {
        for &n in &[100usize, 1000, 10_000] {
            for &lambda in &[0.5, 3.0, 30.0] {
                for (ri, ranges) in [&CELL, &WIDE].into_iter().enumerate() {
                    let mut rng = Stream::new(seed, Purpose::Test, &[3, n as u64, ri as u64]);
                    let chi = draw_chi(&mut rng, n, ranges);
                    let truth = random_truth(&mut rng, ranges);
                    let noise = [0.05, 0.5, 3.0][(seed as usize + ri) % 3];
                    let y = responses(&mut rng, &chi, &truth, noise);
                    let fit = fit_cell(&chi, &y, lambda).unwrap();
                    let v = kkt_violation(&chi, &y, lambda, &fit);
                    assert!(
                        v < 1e-8,
                        "seed {seed} n {n} lambda {lambda} ranges {ri}: KKT violation {v} ({:?})",
                        fit.diag
                    );
                    if fit.diag.nnz > 0 && fit.diag.nnz < 35 {
                        partial += 1;
                    }
                    // Diagnostics are consistent with the data.
                    let f = fitted(&fit, &chi);
                    let rss: f64 = f.iter().zip(&y).map(|(a, b)| (a - b) * (a - b)).sum();
                    let sd = (rss / n as f64).sqrt();
                    assert!((fit.diag.resid_sd - sd).abs() <= 1e-8 * sd);
                    let nnz = fit.coef[1..].iter().filter(|&&c| c != 0.0).count();
                    assert_eq!(nnz, fit.diag.nnz);
                }
            }
        }
    }
    // The designs must exercise the active-set logic, not just end at
    // least squares or at zero.
    assert!(partial >= 20, "only {partial} fits with a partial support");
}

#[test]
fn kkt_violation_detects_wrong_fits() {
    let mut rng = Stream::new(7, Purpose::Test, &[4]);
    let chi = draw_chi(&mut rng, 2000, &CELL);
    let truth = random_truth(&mut rng, &CELL);
    let y = responses(&mut rng, &chi, &truth, 0.5);
    let fit = fit_cell(&chi, &y, 3.0).unwrap();
    let ls = fit_cell(&chi, &y, 0.0).unwrap();
    assert!(kkt_violation(&chi, &y, 3.0, &fit) < 1e-8);
    // The least-squares fit is not the lasso solution and vice versa.
    assert!(kkt_violation(&chi, &y, 3.0, &ls) > 1e-3);
    assert!(kkt_violation(&chi, &y, 0.0, &fit) > 1e-3);
    let mut off = fit;
    off.coef[0] += 1e-3;
    assert!(kkt_violation(&chi, &y, 3.0, &off) > 1e-6);
}

#[test]
fn affine_invariances() {
    for (seed, &lambda) in [0.0, 0.5, 3.0, 30.0].iter().enumerate() {
        let mut rng = Stream::new(seed as u64, Purpose::Test, &[5]);
        let n = 2000;
        let chi = draw_chi(&mut rng, n, &CELL);
        let truth = random_truth(&mut rng, &CELL);
        let y = responses(&mut rng, &chi, &truth, 0.5);
        let fit = fit_cell(&chi, &y, lambda).unwrap();
        let f = fitted(&fit, &chi);

        // (a) Scaling chi_j by a != 0 scales each basis column by a
        // constant, which standardisation removes (a sign flip of a
        // standardised column just flips its coefficient): same fit for
        // every lambda.
        for (j, a) in [(0, -3.7), (2, 0.01), (6, 1e3)] {
            let chi2: Vec<_> = chi
                .iter()
                .map(|c| {
                    let mut c = *c;
                    c[j] *= a;
                    c
                })
                .collect();
            let fit2 = fit_cell(&chi2, &y, lambda).unwrap();
            let d = rel_diff(&fitted(&fit2, &chi2), &f);
            assert!(d < 1e-8, "lambda {lambda} scale chi[{j}] by {a}: {d}");
            assert_eq!(fit2.diag.nnz, fit.diag.nnz);
        }

        // (b) Shifting chi_j keeps the span of the basis (chi_j chi_k gains
        // b chi_k), so least squares is unchanged; the penalised fit is
        // not, since the standardised product columns change.
        let chi3: Vec<_> = chi
            .iter()
            .map(|c| {
                let mut c = *c;
                c[1] += 40.0;
                c
            })
            .collect();
        let fit3 = fit_cell(&chi3, &y, lambda).unwrap();
        let d = rel_diff(&fitted(&fit3, &chi3), &f);
        if lambda == 0.0 {
            assert!(d < 1e-8, "shift, least squares: {d}");
        } else if fit.diag.nnz > 0 {
            // (At lambda = 30 here both fits are the all-zero solution.)
            assert!(d > 1e-9, "shift changed nothing at lambda {lambda}: {d}");
        }

        // (c) The square-root lasso is equivariant in y: y -> a y + c maps
        // the fit to a f + c for every lambda (the penalty is relative to
        // the residual norm), and the support is unchanged.
        let (ay, cy) = (-250.0, 1e4);
        let y4: Vec<f64> = y.iter().map(|v| ay * v + cy).collect();
        let fit4 = fit_cell(&chi, &y4, lambda).unwrap();
        let f_expected: Vec<f64> = f.iter().map(|v| ay * v + cy).collect();
        let d = rel_diff(&fitted(&fit4, &chi), &f_expected);
        assert!(d < 1e-8, "y equivariance at lambda {lambda}: {d}");
        assert_eq!(fit4.diag.nnz, fit.diag.nnz);
    }
}

#[test]
fn sparse_truth_is_recovered() {
    // y = 3 + 2 chi0 - 1.5 chi1 chi2 + N(0, 0.01^2) over the whole-mesh
    // ranges, n = 10,000, lambda = 3.
    let n = 10_000;
    let sigma = 0.01;
    let mut rng = Stream::new(1, Purpose::Test, &[6]);
    let chi = draw_chi(&mut rng, n, &WIDE);
    let y: Vec<f64> = chi
        .iter()
        .map(|c| 3.0 + 2.0 * c[0] - 1.5 * c[1] * c[2] + sigma * rng.normal())
        .collect();
    let fit = fit_cell(&chi, &y, 3.0).unwrap();
    let i_lin = 1;
    let i_prod = crate::regress::basis::product_index(1, 2);

    // Standardised coefficient of column j is raw_j * sd_j. Least squares
    // would estimate each with standard error sigma sqrt(VIF_j) / sqrt(n)
    // (VIF_j = [Corr^-1]_jj of the standardised design); the square-root
    // lasso shrinks towards zero by about lambda sigma / sqrt(n) (a
    // 3-standard-error threshold in an orthogonal design), so a spurious
    // term's standardised coefficient exceeds 5 sigma sqrt(VIF_j) /
    // sqrt(n) only if its LS estimate is a >5-sigma outlier (probability
    // ~ 1e-5 over 33 terms). True terms are off by at most shrinkage plus
    // noise, the same bound.
    let (sd, vif) = standardised_stats(&chi);
    for j in 0..P {
        let bound = 5.0 * sigma * vif[j].sqrt() / (n as f64).sqrt();
        let b_std = fit.coef[1 + j] * sd[j];
        let truth = match 1 + j {
            k if k == i_lin => 2.0,
            k if k == i_prod => -1.5,
            _ => 0.0,
        } * sd[j];
        assert!(
            (b_std - truth).abs() <= bound,
            "basis {}: standardised {b_std} vs {truth} (bound {bound})",
            1 + j
        );
    }
    assert!(fit.coef[i_lin] != 0.0 && fit.coef[i_prod] != 0.0);
    assert!((fit.coef[0] - 3.0).abs() < 1e-2, "intercept {}", fit.coef[0]);
    assert!(fit.diag.r2 > 1.0 - 1e-9);
    assert!((fit.diag.resid_sd - sigma).abs() < 0.05 * sigma);
    // Sparse: most spurious terms are exactly zero.
    assert!(fit.diag.nnz <= 12, "nnz {}", fit.diag.nnz);
    assert!(kkt_violation(&chi, &y, 3.0, &fit) < 1e-8);
}

/// Population sd of each non-intercept basis column and its variance
/// inflation factor, computed independently (faer QR of the standardised
/// design: VIF_j = n [(H^T H)^-1]_jj = n ||row j of R^-1||^2).
fn standardised_stats(chi: &[[f64; N_CHI]]) -> (Vec<f64>, Vec<f64>) {
    let n = chi.len();
    let mut h = Mat::<f64>::zeros(n, P);
    for (i, c) in chi.iter().enumerate() {
        let phi = quadratic_basis(c);
        for j in 0..P {
            h[(i, j)] = phi[1 + j];
        }
    }
    let mut sd = vec![0.0; P];
    for j in 0..P {
        let mu = (0..n).map(|i| h[(i, j)]).sum::<f64>() / n as f64;
        let var = (0..n).map(|i| (h[(i, j)] - mu).powi(2)).sum::<f64>() / n as f64;
        sd[j] = var.sqrt();
        for i in 0..n {
            h[(i, j)] = (h[(i, j)] - mu) / sd[j];
        }
    }
    // (H^T H)^-1 diagonal via least squares against the identity rows:
    // solve H X = E_j is not what we want; use the normal matrix instead.
    let gram = h.transpose() * &h;
    let inv = gram.qr().solve_lstsq(&Mat::<f64>::identity(P, P));
    let vif = (0..P).map(|j| n as f64 * inv[(j, j)]).collect();
    (sd, vif)
}

#[test]
fn bad_input_is_rejected() {
    let mut rng = Stream::new(3, Purpose::Test, &[7]);
    let chi = draw_chi(&mut rng, 200, &CELL);
    let y: Vec<f64> = chi.iter().map(|c| c[0] + c[6]).collect();
    assert_eq!(
        fit_cell(&chi[..36], &y[..36], 3.0),
        Err(FitError::TooFewPoints { n: 36 })
    );
    assert!(fit_cell(&chi[..37], &y[..37], 3.0).is_ok());
    assert!(matches!(
        fit_cell(&chi, &y[..199], 3.0),
        Err(FitError::DimensionMismatch { .. })
    ));
    let mut y_nan = y.clone();
    y_nan[17] = f64::NAN;
    assert_eq!(
        fit_cell(&chi, &y_nan, 3.0),
        Err(FitError::NonFiniteResponse { row: 17 })
    );
    let mut chi_inf = chi.clone();
    chi_inf[42][4] = f64::INFINITY;
    assert_eq!(
        fit_cell(&chi_inf, &y, 3.0),
        Err(FitError::NonFinitePredictor { row: 42, column: 4 })
    );
    for lambda in [-1.0, f64::NAN, f64::INFINITY] {
        assert!(matches!(
            fit_cell(&chi, &y, lambda),
            Err(FitError::InvalidLambda(_))
        ));
    }
    let big: Vec<_> = chi.iter().map(|c| c.map(|v| v * 1e160)).collect();
    assert_eq!(fit_cell(&big, &y, 3.0), Err(FitError::Overflow));
}

#[test]
fn constant_predictor_is_handled() {
    // v constant: v and v^2 are constant, every v chi_k duplicates chi_k.
    // All of them get coefficient 0, and the fit equals the one on the
    // remaining 28 columns.
    let mut rng = Stream::new(4, Purpose::Test, &[8]);
    let n = 3000;
    let mut chi = draw_chi(&mut rng, n, &CELL);
    for c in chi.iter_mut() {
        c[6] = 7.3;
    }
    let truth = random_truth(&mut rng, &CELL);
    let y = responses(&mut rng, &chi, &truth, 0.5);
    let uses_v =
        |k: usize| k == 7 || crate::regress::basis::product_pair(k).is_some_and(|(a, b)| a == 6 || b == 6);
    let cols: Vec<usize> = (0..N_BASIS).filter(|&k| !uses_v(k)).collect();
    assert_eq!(cols.len(), 28);
    let prepared = prepare_cell(&mut LassoWorkspace::new(), &chi, &y).unwrap();
    assert_eq!(prepared.kept_columns(), 27);
    for lambda in [0.0, 3.0, 30.0] {
        let fit = prepared.fit(lambda).unwrap();
        for k in 1..N_BASIS {
            if uses_v(k) {
                assert_eq!(fit.coef[k], 0.0, "basis {k}");
            }
        }
        assert!(kkt_violation(&chi, &y, lambda, &fit) < 1e-8);
        if lambda == 0.0 {
            let d = rel_diff(&fitted(&fit, &chi), &qr_fitted(&chi, &y, &cols));
            assert!(d < 1e-8, "{d}");
        }
    }
    // Constant response: slopes 0, intercept the constant, r2 = 1.
    let yc = vec![0.1; n];
    let fit = fit_cell(&chi, &yc, 3.0).unwrap();
    assert_eq!(fit.diag.nnz, 0);
    assert_eq!(fit.coef[0], 0.1);
    assert_eq!(fit.diag.r2, 1.0);
    assert_eq!(fit.diag.resid_sd, 0.0);
}

/// Square-root lasso objective of a raw-basis fit:
/// `||y - fitted|| + lambda sum_j |raw_j| sd_j` (standardised l1 norm).
fn objective(chi: &[[f64; N_CHI]], y: &[f64], sd: &[f64], lambda: f64, coef: &[f64; N_BASIS]) -> f64 {
    let rss: f64 = chi
        .iter()
        .zip(y)
        .map(|(c, yi)| (yi - eval_quadratic(coef, c)).powi(2))
        .sum();
    rss.sqrt() + lambda * (0..P).map(|j| coef[1 + j].abs() * sd[j]).sum::<f64>()
}

#[test]
fn exact_quadratic_data() {
    // Noise-free data. On the whole-mesh design with n = 10,000 the
    // interpolant is the square-root lasso solution at lambda = 3
    // (q = lambda^2 s^T G^-1 s < 1 on its sign pattern). On a narrow cell
    // with n = 500, q > 1 and a sparser fit with a non-zero residual has a
    // lower objective: the fit must then beat the interpolant and satisfy
    // the KKT conditions.
    for (ranges, n, interpolates) in [(&WIDE, 10_000, true), (&CELL, 500, false)] {
        let mut rng = Stream::new(5, Purpose::Test, &[9, n as u64]);
        let chi = draw_chi(&mut rng, n, ranges);
        let truth = random_truth(&mut rng, ranges);
        let y: Vec<f64> = chi.iter().map(|c| eval_quadratic(&truth, c)).collect();
        let ls = fit_cell(&chi, &y, 0.0).unwrap();
        assert!(rel_diff(&fitted(&ls, &chi), &y) < 1e-9);
        let fit = fit_cell(&chi, &y, 3.0).unwrap();
        let d = rel_diff(&fitted(&fit, &chi), &y);
        if interpolates {
            assert!(d < 1e-9, "{d}");
        } else {
            assert!(d > 1e-6, "{d}");
            assert!(kkt_violation(&chi, &y, 3.0, &fit) < 1e-8);
            let (sd, _) = standardised_stats(&chi);
            let o_fit = objective(&chi, &y, &sd, 3.0, &fit.coef);
            let o_ls = objective(&chi, &y, &sd, 3.0, &ls.coef);
            assert!(o_fit < o_ls, "{o_fit} vs interpolant {o_ls}");
        }
    }
}

#[test]
fn no_perturbation_improves_the_objective() {
    // Direct optimality check, independent of the KKT algebra.
    let mut rng = Stream::new(8, Purpose::Test, &[11]);
    let n = 1000;
    let chi = draw_chi(&mut rng, n, &CELL);
    let truth = random_truth(&mut rng, &CELL);
    let y = responses(&mut rng, &chi, &truth, 1.0);
    let (sd, _) = standardised_stats(&chi);
    for lambda in [0.5, 3.0, 30.0] {
        let fit = fit_cell(&chi, &y, lambda).unwrap();
        let o = objective(&chi, &y, &sd, lambda, &fit.coef);
        for _ in 0..200 {
            let mut c = fit.coef;
            // A random step of 1e-5 in standardised units on a few
            // coordinates, intercept re-centred.
            for _ in 0..3 {
                let j = rng.below(P);
                c[1 + j] += 1e-5 * rng.normal() / sd[j];
            }
            c[0] += 1e-5 * rng.normal();
            let o2 = objective(&chi, &y, &sd, lambda, &c);
            assert!(o2 >= o - 1e-12 * o, "lambda {lambda}: {o2} < {o}");
        }
    }
}

#[test]
fn prepared_cell_reuse_and_determinism() {
    let mut rng = Stream::new(6, Purpose::Test, &[10]);
    let chi = draw_chi(&mut rng, 1500, &WIDE);
    let truth = random_truth(&mut rng, &WIDE);
    let y = responses(&mut rng, &chi, &truth, 1.0);
    let mut ws = LassoWorkspace::new();
    // A bigger cell first, so the workspace is reused with stale content.
    let chi_big = draw_chi(&mut rng, 4000, &CELL);
    let y_big = responses(&mut rng, &chi_big, &truth, 1.0);
    fit_cell_with(&mut ws, &chi_big, &y_big, 3.0).unwrap();
    let prepared = prepare_cell(&mut ws, &chi, &y).unwrap();
    assert_eq!(prepared.n(), 1500);
    for lambda in [0.0, 3.0] {
        let a = prepared.fit(lambda).unwrap();
        let b = fit_cell(&chi, &y, lambda).unwrap();
        assert_eq!(a, b, "lambda {lambda}: bitwise equal");
    }
}
