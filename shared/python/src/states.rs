//! Rows of `x1,y1,psi1,r1,x2,y2,psi2,r2,v` (the CLI's `--state`, angles in
//! degrees) as validated states, and the domain report of a batch.

use crate::error::{Error, Result};
use rayon::prelude::*;
use tandem::rmc::policy::OutOfDomain;
use tandem::{RollSet, State, UavRel};

/// Column names, in order (the CLI's `--state` fields).
pub const FIELDS: [&str; 9] = ["x1", "y1", "psi1", "r1", "x2", "y2", "psi2", "r2", "v"];

/// Below this many rows a batch runs on the calling thread: a rayon
/// hand-off costs more than a few hundred decisions.
pub const PARALLEL_MIN_ROWS: usize = 2048;

/// One row as a state, refused like `tandem policy query --state`:
/// non-finite values, a roll not in the roll set, a non-positive speed.
pub fn state_from_row(z: &[f64], row: usize, rolls: &RollSet) -> Result<State> {
    debug_assert_eq!(z.len(), FIELDS.len());
    for (x, name) in z.iter().zip(FIELDS) {
        if !x.is_finite() {
            return Err(Error::value(format!("states[{row}, {name}] = {x} is not finite")));
        }
    }
    let roll = |deg: f64, name: &str| {
        rolls.index_of_deg(deg).ok_or_else(|| {
            Error::value(format!(
                "states[{row}, {name}] = {deg} deg is not in the roll set {:?}",
                rolls.degrees()
            ))
        })
    };
    if z[8] <= 0.0 {
        return Err(Error::value(format!(
            "states[{row}, v] = {} must be a positive target speed (m/s)",
            z[8]
        )));
    }
    let uav = |o: usize, name: &str| -> Result<UavRel> {
        Ok(UavRel {
            x: z[o],
            y: z[o + 1],
            psi: tandem::wrap_angle(z[o + 2].to_radians()),
            roll: roll(z[o + 3], name)?,
        })
    };
    Ok(State {
        uav: [uav(0, "r1")?, uav(4, "r2")?],
        v: z[8],
    })
}

/// Every row of a row-major `(n, 9)` buffer; the first bad row's error.
pub fn states_from_rows(data: &[f64], rolls: &RollSet) -> Result<Vec<State>> {
    data.chunks_exact(FIELDS.len())
        .enumerate()
        .map(|(i, z)| state_from_row(z, i, rolls))
        .collect()
}

/// Runs `f` over `0..n` in index order on rayon when `parallel` and the
/// batch is large enough, else on this thread.
pub fn for_rows<T: Send>(n: usize, parallel: bool, f: impl Fn(usize) -> T + Sync + Send) -> Vec<T> {
    if parallel && n >= PARALLEL_MIN_ROWS {
        (0..n).into_par_iter().with_min_len(256).map(f).collect()
    } else {
        (0..n).map(f).collect()
    }
}

/// The rows outside the policy's domain, with what is outside, in row order.
pub fn out_of_domain(
    domain: impl Fn(&State) -> Vec<OutOfDomain> + Sync + Send,
    states: &[State],
    parallel: bool,
) -> Vec<(usize, OutOfDomain)> {
    for_rows(states.len(), parallel, |i| domain(&states[i]))
        .into_iter()
        .enumerate()
        .flat_map(|(i, d)| d.into_iter().map(move |o| (i, o)))
        .collect()
}

/// What `tandem policy query` prints for a clamped coordinate, the row named.
pub fn domain_message(row: usize, d: &OutOfDomain) -> String {
    let unit = if d.field == "v" { "m/s" } else { "m" };
    format!(
        "states[{row}, {}] = {} {unit} is outside the policy's domain = [{}, {}] (clamped to {} {unit})",
        d.field,
        d.value,
        round(d.lo),
        round(d.hi),
        round(d.clamped)
    )
}

/// Domain edges to the millimetre, as the CLI prints them.
fn round(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rolls() -> RollSet {
        RollSet::new(&[-15.0, 0.0, 15.0])
    }

    #[test]
    fn a_good_row_is_the_cli_state() {
        let s = state_from_row(
            &[60.0, 10.0, -90.0, 0.0, -20.0, 70.0, 45.0, 15.0, 8.5],
            0,
            &rolls(),
        )
        .expect("valid row");
        assert_eq!(s.uav[0].roll, 1);
        assert_eq!(s.uav[1].roll, 2);
        assert_eq!(s.v, 8.5);
        assert!((s.uav[0].psi + std::f64::consts::FRAC_PI_2).abs() < 1e-15);
    }

    #[test]
    fn bad_rows_name_row_and_field() {
        let good = [60.0, 10.0, -90.0, 0.0, -20.0, 70.0, 45.0, 15.0, 8.5];
        let cases: [(usize, f64, &str); 4] = [
            (3, 7.0, "states[2, r1] = 7 deg is not in the roll set"),
            (8, 0.0, "states[2, v] = 0 must be a positive target speed"),
            (1, f64::NAN, "states[2, y1] = NaN is not finite"),
            (6, f64::INFINITY, "states[2, psi2] = inf is not finite"),
        ];
        for (col, x, want) in cases {
            let mut data = [good, good, good].concat();
            data[2 * 9 + col] = x;
            let e = states_from_rows(&data, &rolls()).expect_err("bad row");
            assert!(e.message().starts_with(want), "{e}");
        }
    }
}
