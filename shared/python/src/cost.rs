//! `tandem.cost`: the stage cost of SPEC 4 at given UAV positions, as
//! `tandem cost` prints it, for one pair of positions or arrays of them.

use crate::arrays::rows;
use crate::error::{Error, Result};
use crate::model::resolve_config;
use numpy::IntoPyArray;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::PathBuf;
use tandem::Gec;

/// `(fused, uav1, uav2)` traces in m^2; target at the origin, `[x, y, h]`
/// per UAV (the CLI's `cost::traces`).
pub fn traces(gec: &Gec, a: [f64; 3], b: [f64; 3]) -> (f64, f64, f64) {
    let g = gec.with_altitudes([a[2], b[2]]);
    (
        g.fused_trace(a[0], a[1], b[0], b[1]),
        g.individual_trace(0, a[0], a[1]),
        g.individual_trace(1, b[0], b[1]),
    )
}

/// One `X,Y,H` row checked as `tandem cost --uav1` checks it.
fn xyh(z: &[f64], what: &str, row: usize, single: bool) -> Result<[f64; 3]> {
    let at = |name: &str| {
        if single {
            format!("{what}[{name}]")
        } else {
            format!("{what}[{row}, {name}]")
        }
    };
    for (x, name) in z.iter().zip(["X", "Y", "H"]) {
        if !x.is_finite() {
            return Err(Error::value(format!("{} = {x} is not finite", at(name))));
        }
    }
    if z[2] <= 0.0 {
        return Err(Error::value(format!(
            "{} = {} must be positive (altitude in m above the target)",
            at("H"),
            z[2]
        )));
    }
    Ok([z[0], z[1], z[2]])
}

/// Fused and individual geolocation error traces (m^2) of two UAVs at
/// `uav1`, `uav2` (each `(X, Y, H)`, or `(n, 3)` arrays: planar position
/// relative to the target in m, altitude above it in m, which overrides
/// the config's). One of them may be a single row, paired with every row
/// of the other. Returns a dict `fused`, `uav1`, `uav2` of floats for two
/// single rows, else of `(n,)` arrays. The sensor model comes from
/// `config=` (a TOML file) or `preset=` (quick by default), as for `tandem
/// cost`.
#[pyfunction]
#[pyo3(signature = (uav1, uav2, *, config=None, preset=None))]
pub fn cost<'py>(
    py: Python<'py>,
    uav1: &Bound<'py, PyAny>,
    uav2: &Bound<'py, PyAny>,
    config: Option<PathBuf>,
    preset: Option<String>,
) -> PyResult<Bound<'py, PyDict>> {
    let a = rows(uav1, "uav1", 3, "X,Y,H")?;
    let b = rows(uav2, "uav2", 3, "X,Y,H")?;
    let n = match (a.single, b.single) {
        (true, true) => 1,
        (true, false) => b.n,
        (false, true) => a.n,
        (false, false) if a.n == b.n => a.n,
        (false, false) => {
            return Err(Error::value(format!(
                "uav1, uav2: {} and {} rows; give the same number, or one position for either",
                a.n, b.n
            ))
            .into())
        }
    };
    let cfg = resolve_config(config.as_deref(), preset.as_deref())?;
    let gec = Gec::new(&cfg);
    let row = |r: &crate::arrays::Rows, what: &str, i: usize| {
        let i = if r.single { 0 } else { i };
        xyh(&r.data[3 * i..3 * i + 3], what, i, r.single)
    };
    let (mut f, mut c1, mut c2) = (
        Vec::with_capacity(n),
        Vec::with_capacity(n),
        Vec::with_capacity(n),
    );
    for i in 0..n {
        let (x, y, z) = traces(&gec, row(&a, "uav1", i)?, row(&b, "uav2", i)?);
        f.push(x);
        c1.push(y);
        c2.push(z);
    }
    let d = PyDict::new(py);
    if a.single && b.single {
        d.set_item("fused", f[0])?;
        d.set_item("uav1", c1[0])?;
        d.set_item("uav2", c2[0])?;
    } else {
        d.set_item("fused", f.into_pyarray(py))?;
        d.set_item("uav1", c1.into_pyarray(py))?;
        d.set_item("uav2", c2.into_pyarray(py))?;
    }
    Ok(d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_positions_name_the_field() {
        let e = xyh(&[1.0, 2.0, 0.0], "uav2", 0, true).expect_err("H = 0");
        assert!(e.message().starts_with("uav2[H] = 0 must be positive"), "{e}");
        let e = xyh(&[f64::NAN, 2.0, 3.0], "uav1", 4, false).expect_err("NaN");
        assert_eq!(e.message(), "uav1[4, X] = NaN is not finite");
    }

    #[test]
    fn traces_are_symmetric_in_the_offset_sign() {
        let gec = Gec::new(&tandem::Config::preset("quick").expect("quick"));
        let p = traces(&gec, [70.0, 0.0, 40.0], [0.0, 70.0, 45.0]);
        let q = traces(&gec, [-70.0, 0.0, 40.0], [0.0, -70.0, 45.0]);
        assert_eq!(p, q);
        assert!(p.0 < p.1.min(p.2), "fusing two views beats either: {p:?}");
    }
}
