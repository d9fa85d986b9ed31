//! The inner loop of the grid solver: a sample's successor positions on
//! the plane of `V_{k+1}` it lands in, accumulated (portable and AVX2).

use super::context::*;

/// `1.5 * 2^23`: adding it to an `f32` of magnitude below `2^22` rounds to
/// an integer (ties to even), which the bits then hold.
pub(super) const MAGIC32: f32 = 12_582_912.0;

#[inline(always)]
pub(super) fn round_bits(f: f32) -> i32 {
    ((f + MAGIC32).to_bits() as i32).wrapping_sub(MAGIC32.to_bits() as i32)
}

/// `f` clamped to `[-h, h]` (compare-and-select: one max and one min).
#[inline(always)]
pub(super) fn clamp(f: f32, h: f32) -> f32 {
    let f = if f < -h { -h } else { f };
    if f > h {
        h
    } else {
        f
    }
}

/// Plane offset of the successor of grid-unit position `(x, y)`. Written so
/// the mirror is exact: mirroring negates `y`, `st` and `oy`, and IEEE
/// products and sums are sign-symmetric, so `fx` keeps its bits and `fy`
/// negates; rounding ties to even and the clamp are symmetric too.
/// Samples are finite (checked when drawn), so the clamp yields
/// `[-half, half]` and the offset is below `side^2`.
#[inline(always)]
pub(super) fn grid_offset(s: &GridSample, x: f32, y: f32, half: i32, side: i32) -> usize {
    let h = half as f32;
    let fx = (s.st * y + s.ox) + s.ct * x;
    let fy = (s.oy + s.ct * y) - s.st * x;
    let rx = round_bits(clamp(fx, h)).wrapping_add(half);
    let ry = round_bits(clamp(fy, h)).wrapping_add(half);
    ry.wrapping_mul(side).wrapping_add(rx) as u32 as usize
}

/// `acc[i] += plane[successor of (gx[i], gy[i])]` for one sample.
#[inline(always)]
pub(super) fn accumulate(
    plane: &[f32],
    s: &GridSample,
    gx: &[f32],
    gy: &[f32],
    acc: &mut [f64],
    half: usize,
) {
    let (hi, si) = (half as i32, (2 * half + 1) as i32);
    // `min(last)` changes nothing for a finite sample; it lets the compiler
    // drop the bounds check (and so vectorise the gather) without `unsafe`.
    let Some(last) = plane.len().checked_sub(1) else {
        return;
    };
    for ((a, &x), &y) in acc.iter_mut().zip(gx).zip(gy) {
        let o = grid_offset(s, x, y, hi, si);
        *a += f64::from(plane[o.min(last)]);
    }
}

/// Positions per tile of [`accumulate_all`]: a tile's accumulators and
/// coordinates (8 KB) stay in L1 while every sample passes over them, and
/// its successors fall in a few rows of each plane. Per position the
/// samples still add in order, so the tile size does not change any bit.
pub(super) const TILE: usize = 512;

/// `kernel` (one of the [`accumulate`] builds) for every sample of a
/// combination, tile by tile; sample `i` lands in the plane starting at
/// `v_next[planes[i]]`. Inlined into each build, so the AVX2 one runs
/// with its features.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn tiled(
    v_next: &[f32],
    planes: &[usize],
    samples: &[GridSample],
    gx: &[f32],
    gy: &[f32],
    acc: &mut [f64],
    half: usize,
    mut kernel: impl FnMut(&[f32], &GridSample, &[f32], &[f32], &mut [f64]),
) {
    let side = 2 * half + 1;
    let n = acc.len().min(gx.len()).min(gy.len());
    for t0 in (0..n).step_by(TILE) {
        let t1 = (t0 + TILE).min(n);
        for (s, &off) in samples.iter().zip(planes) {
            kernel(
                &v_next[off..off + side * side],
                s,
                &gx[t0..t1],
                &gy[t0..t1],
                &mut acc[t0..t1],
            );
        }
    }
}

/// [`accumulate`] for every sample of a combination (see [`tiled`]).
#[inline(always)]
pub(super) fn accumulate_all(
    v_next: &[f32],
    planes: &[usize],
    samples: &[GridSample],
    gx: &[f32],
    gy: &[f32],
    acc: &mut [f64],
    half: usize,
) {
    tiled(v_next, planes, samples, gx, gy, acc, half, |plane, s, x, y, a| {
        accumulate(plane, s, x, y, a, half)
    })
}

/// [`accumulate`] with explicit AVX2: eight positions at a time and one
/// `vgatherdps` (the compiler does not vectorise the gather on its own).
/// Each lane does the scalar path's operations in the same order, so the
/// bits are the same (tested).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(super) unsafe fn accumulate_avx2(
    plane: &[f32],
    s: &GridSample,
    gx: &[f32],
    gy: &[f32],
    acc: &mut [f64],
    half: usize,
) {
    use std::arch::x86_64::*;
    let side = 2 * half + 1;
    let n = acc.len().min(gx.len()).min(gy.len());
    assert!(plane.len() >= side * side, "plane shorter than side^2");
    let (ct, st) = (_mm256_set1_ps(s.ct), _mm256_set1_ps(s.st));
    let (ox, oy) = (_mm256_set1_ps(s.ox), _mm256_set1_ps(s.oy));
    let (h, nh) = (_mm256_set1_ps(half as f32), _mm256_set1_ps(-(half as f32)));
    let magic = _mm256_set1_ps(MAGIC32);
    // bits(f + MAGIC) - bits(MAGIC) + half, as in `grid_offset`.
    let unbias = _mm256_set1_epi32((MAGIC32.to_bits() as i32).wrapping_sub(half as i32));
    let sidev = _mm256_set1_epi32(side as i32);
    let mut i = 0;
    while i + 8 <= n {
        // SAFETY: `i + 8 <= n` bounds the unaligned loads and stores; the
        // gather indices are `ry * side + rx` with `rx, ry` in [0, side)
        // because max/min clamp every lane (NaN included: `maxps` returns
        // its second operand) into [-half, half] before rounding, so they
        // are below `side^2 <= plane.len()` (asserted above).
        unsafe {
            let x = _mm256_loadu_ps(gx.as_ptr().add(i));
            let y = _mm256_loadu_ps(gy.as_ptr().add(i));
            let fx = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(st, y), ox), _mm256_mul_ps(ct, x));
            let fy = _mm256_sub_ps(_mm256_add_ps(oy, _mm256_mul_ps(ct, y)), _mm256_mul_ps(st, x));
            let cx = _mm256_min_ps(_mm256_max_ps(fx, nh), h);
            let cy = _mm256_min_ps(_mm256_max_ps(fy, nh), h);
            let rx = _mm256_sub_epi32(_mm256_castps_si256(_mm256_add_ps(cx, magic)), unbias);
            let ry = _mm256_sub_epi32(_mm256_castps_si256(_mm256_add_ps(cy, magic)), unbias);
            let idx = _mm256_add_epi32(_mm256_mullo_epi32(ry, sidev), rx);
            let v = _mm256_i32gather_ps::<4>(plane.as_ptr(), idx);
            let lo = _mm256_cvtps_pd(_mm256_castps256_ps128(v));
            let hi = _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(v));
            let a = acc.as_mut_ptr().add(i);
            _mm256_storeu_pd(a, _mm256_add_pd(_mm256_loadu_pd(a), lo));
            _mm256_storeu_pd(a.add(4), _mm256_add_pd(_mm256_loadu_pd(a.add(4)), hi));
        }
        i += 8;
    }
    accumulate(plane, s, &gx[i..n], &gy[i..n], &mut acc[i..n], half);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(super) unsafe fn accumulate_all_avx2(
    v_next: &[f32],
    planes: &[usize],
    samples: &[GridSample],
    gx: &[f32],
    gy: &[f32],
    acc: &mut [f64],
    half: usize,
) {
    tiled(v_next, planes, samples, gx, gy, acc, half, |plane, s, x, y, a| {
        // SAFETY: only called from this fn, which has the callee's target
        // features (the CPU has AVX2: `accumulate_dispatch` checked).
        unsafe { accumulate_avx2(plane, s, x, y, a, half) }
    })
}

/// Runs the AVX2 kernel where the CPU has it. Rust never contracts `a*b+c`
/// into an FMA, the lanes repeat the scalar operations and the rest is
/// exact integer work, so both give the same bits (tested).
pub(super) fn accumulate_dispatch(
    v_next: &[f32],
    planes: &[usize],
    samples: &[GridSample],
    gx: &[f32],
    gy: &[f32],
    acc: &mut [f64],
    half: usize,
) {
    dispatch_avx2!(
        accumulate_all_avx2(v_next, planes, samples, gx, gy, acc, half),
        accumulate_all(v_next, planes, samples, gx, gy, acc, half)
    )
}
