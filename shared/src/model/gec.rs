//! Geolocation error covariance (SPEC 4): each camera's error ellipse and
//! the fused trace that is the stage cost.
//!
//! With `rel` the target's planar offset from the UAV (any sign), `d^2 =
//! rho^2 + h^2` and unit vectors `e_a = rel/rho`, `e_c ⟂ e_a`:
//!
//! `P = sigma^2 d^2 (e_c e_c^T + (d^2/h^2) e_a e_a^T)` and therefore
//! `P^-1 = (1 / (sigma^2 d^2)) (I - rel rel^T / d^2)`,
//!
//! which needs no division by `rho` (well defined directly overhead). The
//! fused information is the sum of the two inverses; its inverse's trace is
//! `(I11 + I22) / det I`.

use crate::model::config::Config;

/// The camera error model of both UAVs.
#[derive(Debug, Clone, Copy)]
pub struct Gec {
    /// `sigma_theta^2`, rad^2.
    sigma2: f64,
    /// Squared altitudes above the target, m^2.
    h2: [f64; 2],
    /// Barrier radius `mu_rho + 2 sigma_rho`, m.
    barrier_radius: f64,
    /// `1 / sigma2`, so the hot path multiplies.
    inv_sigma2: f64,
}

/// Which stage cost a simulation accumulates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CostKind {
    /// `g(z) = trace(Pf)`: reported costs.
    Plain,
    /// `g_b(z) = g(z) + sum_j max(0, rho_j - barrier_radius)`: training.
    Barrier,
}

impl Gec {
    pub fn new(cfg: &Config) -> Self {
        Gec {
            sigma2: cfg.attitude_var_rad2(),
            h2: cfg.uav.altitudes.map(|h| h * h),
            barrier_radius: cfg.barrier_radius(),
            inv_sigma2: 1.0 / cfg.attitude_var_rad2(),
        }
    }

    /// A camera model from its parts (altitudes in m, variance in rad^2).
    pub fn from_parts(sigma2: f64, altitudes: [f64; 2], barrier_radius: f64) -> Self {
        Gec {
            sigma2,
            h2: altitudes.map(|h| h * h),
            barrier_radius,
            inv_sigma2: 1.0 / sigma2,
        }
    }

    /// The same cameras at other altitudes above the target (m).
    pub fn with_altitudes(self, altitudes: [f64; 2]) -> Self {
        Gec::from_parts(self.sigma2, altitudes, self.barrier_radius)
    }

    /// `sigma_theta^2`, rad^2.
    pub fn sigma2(&self) -> f64 {
        self.sigma2
    }

    /// Squared altitudes, m^2.
    pub fn h2(&self) -> [f64; 2] {
        self.h2
    }

    pub fn barrier_radius(&self) -> f64 {
        self.barrier_radius
    }

    /// The 2x2 covariance `P_j` of UAV `j` at planar offset (x, y), as
    /// `[p11, p12, p22]`.
    pub fn covariance(&self, j: usize, x: f64, y: f64) -> [f64; 3] {
        let rho2 = x * x + y * y;
        let d2 = rho2 + self.h2[j];
        let s = self.sigma2 * d2;
        if rho2 == 0.0 {
            return [s, 0.0, s];
        }
        // e_c e_c^T + k e_a e_a^T = I + (k - 1) e_a e_a^T, k = d^2 / h^2.
        let km1 = d2 / self.h2[j] - 1.0;
        [
            s * (1.0 + km1 * x * x / rho2),
            s * km1 * x * y / rho2,
            s * (1.0 + km1 * y * y / rho2),
        ]
    }

    /// `trace(P_j)`: cross-range `sigma^2 d^2` plus along-range `sigma^2 d^4 / h^2`.
    #[inline(always)]
    pub fn individual_trace(&self, j: usize, x: f64, y: f64) -> f64 {
        let d2 = x * x + y * y + self.h2[j];
        self.sigma2 * d2 * (1.0 + d2 / self.h2[j])
    }

    /// Information `P_j^-1` as `[i11, i12, i22]`.
    #[inline(always)]
    pub fn information(&self, j: usize, x: f64, y: f64) -> [f64; 3] {
        let d2 = x * x + y * y + self.h2[j];
        let inv_d2 = 1.0 / d2;
        let c = inv_d2 * self.inv_sigma2;
        let k = c * inv_d2;
        [c - k * x * x, -k * x * y, c - k * y * y]
    }

    /// `trace(Pf)` with `Pf^-1 = P_1^-1 + P_2^-1`, offsets in the same frame.
    #[inline(always)]
    pub fn fused_trace(&self, x1: f64, y1: f64, x2: f64, y2: f64) -> f64 {
        let a = self.information(0, x1, y1);
        let b = self.information(1, x2, y2);
        let (i11, i12, i22) = (a[0] + b[0], a[1] + b[1], a[2] + b[2]);
        (i11 + i22) / (i11 * i22 - i12 * i12)
    }

    /// `sum_j max(0, rho_j - barrier_radius)`.
    #[inline(always)]
    pub fn barrier(&self, x1: f64, y1: f64, x2: f64, y2: f64) -> f64 {
        let b = |x: f64, y: f64| ((x * x + y * y).sqrt() - self.barrier_radius).max(0.0);
        b(x1, y1) + b(x2, y2)
    }

    /// The stage cost of the given kind.
    #[inline(always)]
    pub fn stage_cost(&self, kind: CostKind, x1: f64, y1: f64, x2: f64, y2: f64) -> f64 {
        let g = self.fused_trace(x1, y1, x2, y2);
        match kind {
            CostKind::Plain => g,
            CostKind::Barrier => g + self.barrier(x1, y1, x2, y2),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn gec() -> Gec {
        Gec::new(&Config::preset("paper").unwrap())
    }

    fn rel_close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * a.abs().max(b.abs())
    }

    #[test]
    fn overhead_is_isotropic() {
        let g = gec();
        for j in 0..2 {
            let p = g.covariance(j, 0.0, 0.0);
            let want = g.sigma2 * g.h2[j];
            assert!(rel_close(p[0], want, 1e-15) && p[1] == 0.0 && rel_close(p[2], want, 1e-15));
            assert!(rel_close(g.individual_trace(j, 0.0, 0.0), 2.0 * want, 1e-15));
            // Nearly overhead the limit is continuous.
            let q = g.covariance(j, 1e-6, 1e-6);
            assert!(rel_close(q[0], want, 1e-9) && rel_close(q[2], want, 1e-9));
        }
    }

    #[test]
    fn along_range_and_cross_range_variances() {
        // UAV at (70, 0): e_a along x. Cross-range sigma^2 d^2 on y,
        // along-range sigma^2 d^4 / h^2 on x.
        let g = gec();
        let d2 = 70.0f64 * 70.0 + g.h2[0];
        let p = g.covariance(0, 70.0, 0.0);
        assert!(rel_close(p[0], g.sigma2 * d2 * d2 / g.h2[0], 1e-14));
        assert!(rel_close(p[2], g.sigma2 * d2, 1e-14));
        assert!(p[1].abs() < 1e-12);
    }

    #[test]
    fn equal_distance_ninety_degrees_closed_form() {
        // UAV 1 on the x-axis, UAV 2 on the y-axis at the same planar
        // distance: the information is diagonal with
        // I11 = h1^2/(s d1^4) + 1/(s d2^2), I22 = 1/(s d1^2) + h2^2/(s d2^4).
        let g = gec();
        for rho in [10.0, 70.0, 150.0] {
            let (d1, d2) = (rho * rho + g.h2[0], rho * rho + g.h2[1]);
            let s = g.sigma2;
            let i11 = g.h2[0] / (s * d1 * d1) + 1.0 / (s * d2);
            let i22 = 1.0 / (s * d1) + g.h2[1] / (s * d2 * d2);
            let want = 1.0 / i11 + 1.0 / i22;
            assert!(rel_close(g.fused_trace(rho, 0.0, 0.0, rho), want, 1e-13));
            // Equal altitudes: 2 sigma^2 d^4 / (d^2 + h^2).
            let eq = Gec::from_parts(g.sigma2, [40.0; 2], g.barrier_radius);
            let want_eq = 2.0 * s * d1 * d1 / (d1 + g.h2[0]);
            assert!(rel_close(eq.fused_trace(rho, 0.0, 0.0, -rho), want_eq, 1e-13));
        }
    }

    #[test]
    fn fused_trace_matches_explicit_inverse_of_covariances() {
        let g = gec();
        let inv = |p: [f64; 3]| {
            let det = p[0] * p[2] - p[1] * p[1];
            [p[2] / det, -p[1] / det, p[0] / det]
        };
        for &(x1, y1, x2, y2) in &[
            (30.0, -40.0, -20.0, 65.0),
            (100.0, 5.0, 99.0, 6.0),
            (-3.0, 1.0, 0.5, 80.0),
        ] {
            let a = inv(g.covariance(0, x1, y1));
            let b = inv(g.covariance(1, x2, y2));
            let f = inv([a[0] + b[0], a[1] + b[1], a[2] + b[2]]);
            assert!(rel_close(g.fused_trace(x1, y1, x2, y2), f[0] + f[2], 1e-12));
            let ia = g.information(0, x1, y1);
            assert!(rel_close(ia[0], a[0], 1e-12) && rel_close(ia[2], a[2], 1e-12));
        }
    }

    #[test]
    fn barrier_applies_beyond_radius_only() {
        let g = gec();
        assert_eq!(g.barrier(100.0, 0.0, 0.0, 139.0), 0.0);
        assert!((g.barrier(150.0, 0.0, 0.0, -160.0) - (10.0 + 20.0)).abs() < 1e-12);
        let plain = g.stage_cost(CostKind::Plain, 150.0, 0.0, 0.0, 0.0);
        let bar = g.stage_cost(CostKind::Barrier, 150.0, 0.0, 0.0, 0.0);
        assert!((bar - plain - 10.0).abs() < 1e-9);
    }

    fn coord() -> impl Strategy<Value = f64> {
        -300.0f64..300.0
    }

    proptest! {
        #[test]
        fn invariant_under_rotation_about_target(
            x1 in coord(), y1 in coord(), x2 in coord(), y2 in coord(), th in -3.2f64..3.2
        ) {
            let g = gec();
            let (s, c) = th.sin_cos();
            let rot = |x: f64, y: f64| (c * x - s * y, s * x + c * y);
            let (a1, b1) = rot(x1, y1);
            let (a2, b2) = rot(x2, y2);
            prop_assert!(rel_close(g.fused_trace(x1, y1, x2, y2), g.fused_trace(a1, b1, a2, b2), 1e-10));
            prop_assert!(rel_close(g.individual_trace(0, x1, y1), g.individual_trace(0, a1, b1), 1e-12));
        }

        #[test]
        fn fused_below_each_individual(x1 in coord(), y1 in coord(), x2 in coord(), y2 in coord()) {
            let g = gec();
            let f = g.fused_trace(x1, y1, x2, y2);
            prop_assert!(f > 0.0);
            prop_assert!(f < g.individual_trace(0, x1, y1));
            prop_assert!(f < g.individual_trace(1, x2, y2));
        }

        #[test]
        fn symmetric_under_swap_with_equal_altitudes(
            x1 in coord(), y1 in coord(), x2 in coord(), y2 in coord(), h in 5.0f64..200.0
        ) {
            let g = Gec::from_parts(gec().sigma2, [h; 2], 140.0);
            prop_assert!(rel_close(g.fused_trace(x1, y1, x2, y2), g.fused_trace(x2, y2, x1, y1), 1e-12));
        }

        #[test]
        fn invariant_under_reflection(x1 in coord(), y1 in coord(), x2 in coord(), y2 in coord()) {
            let g = gec();
            prop_assert_eq!(g.fused_trace(x1, y1, x2, y2), g.fused_trace(x1, -y1, x2, -y2));
        }

        #[test]
        fn individual_trace_grows_with_distance(x in 0.0f64..300.0, dx in 0.01f64..50.0) {
            let g = gec();
            prop_assert!(g.individual_trace(0, x + dx, 0.0) > g.individual_trace(0, x, 0.0));
        }
    }
}
