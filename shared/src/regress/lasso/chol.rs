//! Dense linear algebra on the compact `P x P` row-major buffers of the
//! solver: Cholesky appends, Givens deletions and solves, and the Gram
//! product. Separate from the active-set logic that drives them.

use super::columns::P;
use super::dot::dot;

/// Appends a column to the `m x m` factor `L` of `G_AA` (row-major, stride
/// `P`): `v = G_{A,j}`, `gjj = G_jj`. Refuses (false, `L` unchanged in its
/// leading block) when the new pivot, the part of `G_jj` not explained by
/// `A`, is below `tol * gjj`.
pub(super) fn chol_append(l: &mut [f64; P * P], m: usize, v: &[f64], gjj: f64, tol: f64) -> bool {
    let (head, tail) = l.split_at_mut(m * P);
    let row = &mut tail[..P];
    for k in 0..m {
        let lk = &head[k * P..k * P + k + 1];
        row[k] = (v[k] - dot(&row[..k], &lk[..k])) / lk[k];
    }
    let d = gjj - dot(&row[..m], &row[..m]);
    if d.is_nan() || d <= tol * gjj {
        return false;
    }
    row[m] = d.sqrt();
    true
}

/// Removes row and column `r` of the `m x m` factor: drop row `r` of `L`, then
/// Givens rotations on column pairs `(k, k+1)` restore the triangle (right
/// multiplication by an orthogonal matrix keeps `L L^T`).
pub(super) fn chol_delete(l: &mut [f64; P * P], m: usize, r: usize) {
    for i in r..m - 1 {
        let (dst, src) = l.split_at_mut((i + 1) * P);
        dst[i * P..i * P + i + 2].copy_from_slice(&src[..i + 2]);
    }
    for k in r..m - 1 {
        let a = l[k * P + k];
        let b = l[k * P + k + 1];
        let h = (a * a + b * b).sqrt();
        let (c, s) = (a / h, b / h);
        l[k * P + k] = h;
        l[k * P + k + 1] = 0.0;
        for i in k + 1..m - 1 {
            let x = l[i * P + k];
            let y = l[i * P + k + 1];
            l[i * P + k] = c * x + s * y;
            l[i * P + k + 1] = c * y - s * x;
        }
    }
}

/// Solves `L L^T x = x` in place for the leading `m x m` factor (both
/// sweeps walk rows of the row-major factor, so they vectorise).
pub(super) fn chol_solve(l: &[f64; P * P], m: usize, x: &mut [f64]) {
    for i in 0..m {
        let row = &l[i * P..i * P + i + 1];
        x[i] = (x[i] - dot(&row[..i], &x[..i])) / row[i];
    }
    for i in (0..m).rev() {
        let row = &l[i * P..i * P + i + 1];
        let xi = x[i] / row[i];
        x[i] = xi;
        for (xk, &lik) in x[..i].iter_mut().zip(&row[..i]) {
            *xk -= lik * xi;
        }
    }
}

/// `out = G v` for the compact `p x p` Gram matrix.
pub(super) fn symv(g: &[f64; P * P], p: usize, v: &[f64], out: &mut [f64]) {
    for i in 0..p {
        out[i] = dot(&g[i * P..i * P + p], &v[..p]);
    }
}
