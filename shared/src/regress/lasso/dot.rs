//! The fixed-order sums every fit's bits rest on: eight-lane dot products
//! and sums, and the blocked Gram kernel that reproduces them bit for bit.
//! Kept apart so the summation orders live in one place (no run-time
//! dispatch, no FMA contraction: the same bits on every x86-64 CPU).

use super::columns::NC;

/// Dot product; eight fixed lanes so long (length-n) products vectorise and
/// are not latency-bound, with a fixed (deterministic) summation order.
#[inline(always)]
pub(super) fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (u, v) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += u[l] * v[l];
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// Sum in eight lanes (see [`dot`]).
#[inline(always)]
pub(super) fn sum8(a: &[f64]) -> f64 {
    let mut acc = [0.0; 8];
    let c = a.chunks_exact(8);
    let tail: f64 = c.remainder().iter().sum();
    for u in c {
        for l in 0..8 {
            acc[l] += u[l];
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// The lower triangle of `X^T X` (`mbuf[j * NC + i]`, `i >= j`) of the
/// `NC` columns of length `n` stored one after another in `x`, bit for bit
/// `dot(x_i, x_j)` of every pair: each of the 8 lanes sums its points in
/// the same order, and lanes and tail combine the same way. It works in
/// blocks of points so that a block of all 36 columns (36 KB) stays in L1,
/// where pair-by-pair dots streamed 666 pairs of 32 KB columns through the
/// cache (measured: the Gram was a third of a quick training run).
#[inline(always)]
pub(super) fn gram_lower(x: &[f64], n: usize, ncols: usize, mbuf: &mut [f64; NC * NC]) {
    let ncols = ncols.min(NC);
    const BLOCK: usize = 128; // points, a multiple of 8
    const PAIRS_LOWER: usize = NC * (NC + 1) / 2;
    let n8 = n - n % 8;
    let mut acc = [[0.0f64; 8]; PAIRS_LOWER];
    let mut lo = 0;
    while lo < n8 {
        let hi = (lo + BLOCK).min(n8);
        // Pair (i, j) accumulates into acc[p], p counting i = j.. within j.
        let mut p = 0;
        for j in 0..ncols {
            let cj = &x[j * n + lo..j * n + hi];
            // Four pairs at a time: four independent chains of adds, so
            // the loop runs at the adder's throughput, not its latency.
            let mut i = j;
            while i + 4 <= ncols {
                let c0 = &x[i * n + lo..i * n + hi];
                let c1 = &x[(i + 1) * n + lo..(i + 1) * n + hi];
                let c2 = &x[(i + 2) * n + lo..(i + 2) * n + hi];
                let c3 = &x[(i + 3) * n + lo..(i + 3) * n + hi];
                let (mut a0, mut a1, mut a2, mut a3) = (acc[p], acc[p + 1], acc[p + 2], acc[p + 3]);
                let chunks = cj
                    .chunks_exact(8)
                    .zip(c0.chunks_exact(8))
                    .zip(c1.chunks_exact(8))
                    .zip(c2.chunks_exact(8))
                    .zip(c3.chunks_exact(8));
                for ((((v, u0), u1), u2), u3) in chunks {
                    for l in 0..8 {
                        a0[l] += u0[l] * v[l];
                        a1[l] += u1[l] * v[l];
                        a2[l] += u2[l] * v[l];
                        a3[l] += u3[l] * v[l];
                    }
                }
                (acc[p], acc[p + 1], acc[p + 2], acc[p + 3]) = (a0, a1, a2, a3);
                i += 4;
                p += 4;
            }
            while i < ncols {
                let ci = &x[i * n + lo..i * n + hi];
                let a = &mut acc[p];
                for (u, v) in ci.chunks_exact(8).zip(cj.chunks_exact(8)) {
                    for l in 0..8 {
                        a[l] += u[l] * v[l];
                    }
                }
                i += 1;
                p += 1;
            }
        }
        lo = hi;
    }
    let mut p = 0;
    for j in 0..ncols {
        for i in j..ncols {
            let tail: f64 = x[i * n + n8..(i + 1) * n]
                .iter()
                .zip(&x[j * n + n8..(j + 1) * n])
                .map(|(u, v)| u * v)
                .sum();
            mbuf[j * NC + i] = acc[p].iter().sum::<f64>() + tail;
            p += 1;
        }
    }
}
