//! Cost of one per-cell regression (docs/model.md section 6 "Fit") at the paper
//! preset's cell size, m = 10,000 points x 36 basis functions.
//!
//! Run: `cargo bench -p tandem --bench tandem -- '^(fit|prepare|solve|eval_quadratic)'`. Groups:
//! - `fit`: whole fit (`fit_cell_with`, reused workspace), lambda = 3 and 0,
//!   and `fit_cell` (fresh workspace each call);
//! - `prepare`: the O(n) part alone (basis, centring, Gram, LS refinement);
//! - `fit_with_design`: a training task's fit, the cell's design (basis
//!   means and Gram block) computed once per cell beforehand, and that
//!   design's own cost;
//! - `solve`: the Gram-form part alone (`PreparedCell::fit`), for a
//!   whole-mesh design and for a narrow cell (strongly correlated columns);
//! - `eval_quadratic`: 1000 evaluations of a fitted quadratic.

use criterion::{criterion_group, Criterion, Throughput};
use std::f64::consts::PI;
use std::hint::black_box;
use tandem::regress::basis::{eval_quadratic, N_BASIS, N_CHI};
use tandem::regress::lasso::{
    fit_cell, fit_cell_with, fit_cell_with_design, prepare_cell, CellDesign, LassoWorkspace,
};
use tandem::{Purpose, Stream};

const N: usize = 10_000;

/// Mesh-like chi (positions +-175 m, angles +-pi, v in [4.5, 12.5]) or one
/// narrow cell; y = random quadratic + noise with the signal's sd.
fn data(narrow: bool) -> (Vec<[f64; N_CHI]>, Vec<f64>) {
    let ranges: [(f64, f64); N_CHI] = if narrow {
        [
            (0.0, 175.0),
            (0.0, 175.0),
            (-PI, -PI / 2.0),
            (-175.0, 0.0),
            (0.0, 175.0),
            (PI / 2.0, PI),
            (4.5, 8.5),
        ]
    } else {
        [
            (-175.0, 175.0),
            (-175.0, 175.0),
            (-PI, PI),
            (-175.0, 175.0),
            (-175.0, 175.0),
            (-PI, PI),
            (4.5, 12.5),
        ]
    };
    let mut rng = Stream::new(1, Purpose::Test, &[narrow as u64]);
    let mag: Vec<f64> = ranges.iter().map(|&(lo, hi)| lo.abs().max(hi.abs())).collect();
    let mut coef = [0.0; N_BASIS];
    coef[0] = 50.0;
    for (a, m) in mag.iter().enumerate() {
        coef[1 + a] = rng.normal() / m;
    }
    let mut k = 1 + N_CHI;
    for a in 0..N_CHI {
        for b in a..N_CHI {
            coef[k] = rng.normal() / (mag[a] * mag[b]);
            k += 1;
        }
    }
    let chi: Vec<[f64; N_CHI]> = (0..N)
        .map(|_| {
            let mut c = [0.0; N_CHI];
            for (v, &(lo, hi)) in c.iter_mut().zip(&ranges) {
                *v = rng.uniform_in(lo, hi);
            }
            c
        })
        .collect();
    let f: Vec<f64> = chi.iter().map(|c| eval_quadratic(&coef, c)).collect();
    let mu = f.iter().sum::<f64>() / N as f64;
    let sd = (f.iter().map(|v| (v - mu) * (v - mu)).sum::<f64>() / N as f64).sqrt();
    let y = f.iter().map(|v| v + sd * rng.normal()).collect();
    (chi, y)
}

fn bench(c: &mut Criterion) {
    let (chi, y) = data(false);
    let (chi_n, y_n) = data(true);
    let mut ws = LassoWorkspace::new();

    let mut g = c.benchmark_group("fit");
    for lambda in [3.0, 0.0] {
        g.bench_function(format!("lambda={lambda}"), |b| {
            b.iter(|| fit_cell_with(&mut ws, black_box(&chi), black_box(&y), lambda).unwrap())
        });
    }
    // `fit_cell` allocates (and zero-fills) a fresh ~3.5 MB workspace per call.
    g.bench_function("fresh_workspace/lambda=3", |b| {
        b.iter(|| fit_cell(black_box(&chi), black_box(&y), 3.0).unwrap())
    });
    g.finish();

    // Throughput in points: criterion's "elem/s" is points per second, its
    // time per iteration / 10,000 the ns per point.
    let mut g = c.benchmark_group("prepare");
    g.throughput(Throughput::Elements(N as u64));
    g.bench_function("n=10000", |b| {
        b.iter(|| prepare_cell(&mut ws, black_box(&chi), black_box(&y)).unwrap())
    });
    g.finish();

    // What a training task pays: the cell's design (basis means and Gram
    // block) is computed once per cell, each task fits its own response.
    let design = CellDesign::new(&mut ws, &chi).unwrap();
    let mut g = c.benchmark_group("fit_with_design");
    g.throughput(Throughput::Elements(N as u64));
    for lambda in [3.0, 0.0] {
        g.bench_function(format!("lambda={lambda}"), |b| {
            b.iter(|| fit_cell_with_design(&mut ws, &design, black_box(&chi), black_box(&y), lambda).unwrap())
        });
    }
    g.bench_function("design_once_per_cell", |b| {
        b.iter(|| CellDesign::new(&mut ws, black_box(&chi)).unwrap())
    });
    g.finish();

    let mut g = c.benchmark_group("solve");
    for (name, chi, y) in [("mesh", &chi, &y), ("cell", &chi_n, &y_n)] {
        let prepared = prepare_cell(&mut ws, chi, y).unwrap();
        for lambda in [3.0, 0.0] {
            let fit = prepared.fit(lambda).unwrap();
            eprintln!(
                "{name} lambda={lambda}: nnz {} iterations {} r2 {:.4}",
                fit.diag.nnz, fit.diag.iterations, fit.diag.r2
            );
            g.bench_function(format!("{name}/lambda={lambda}"), |b| {
                b.iter(|| black_box(&prepared).fit(lambda).unwrap())
            });
        }
    }
    g.finish();

    // The policy hot loop's quadratic evaluation, per call.
    let fit = fit_cell_with(&mut ws, &chi, &y, 3.0).unwrap();
    let mut g = c.benchmark_group("eval_quadratic");
    g.throughput(Throughput::Elements(1000));
    g.bench_function("1000 points", |b| {
        b.iter(|| {
            chi[..1000]
                .iter()
                .map(|p| eval_quadratic(black_box(&fit.coef), p))
                .sum::<f64>()
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
