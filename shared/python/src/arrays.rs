//! numpy in and out: an argument as row-major rows of a fixed width
//! (copied, so the computation can run without the GIL while Python code
//! is free to change the caller's array), and results as arrays.

use crate::error::Error;
use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// Rows of an argument given as `(n, width)` or one row `(width,)`.
pub struct Rows {
    pub data: Vec<f64>,
    pub n: usize,
    /// A single row was given: results are returned for it alone.
    pub single: bool,
}

/// `obj` as float64 rows of `width` columns (named `columns` in errors).
/// Anything `numpy.asarray(obj, dtype=float64)` accepts is taken.
pub fn rows(obj: &Bound<'_, PyAny>, what: &str, width: usize, columns: &str) -> PyResult<Rows> {
    let py = obj.py();
    let np = py.import("numpy")?;
    let kwargs = PyDict::new(py);
    kwargs.set_item("dtype", "float64")?;
    let arr = np.call_method("asarray", (obj,), Some(&kwargs)).map_err(|e| {
        Error::Type(format!(
            "{what}: expected a numeric array of shape (n, {width}) ({columns}): {e}"
        ))
    })?;
    let arr = arr
        .cast_into::<PyArrayDyn<f64>>()
        .map_err(|_| Error::Type(format!("{what}: numpy.asarray did not give a float64 array")))?;
    let shape = arr.shape().to_vec();
    let (n, single) = match shape.as_slice() {
        [w] if *w == width => (1, true),
        [n, w] if *w == width => (*n, false),
        _ => {
            return Err(Error::value(format!(
                "{what}: expected shape (n, {width}) or ({width},) with columns {columns}, got {shape:?}"
            ))
            .into())
        }
    };
    let ro = arr.try_readonly()?;
    // Logical (C) order whatever the strides: a transposed or sliced view
    // reads as the caller sees it.
    let data: Vec<f64> = ro.as_array().iter().copied().collect();
    Ok(Rows { data, n, single })
}

/// A row-major `(n, m)` result as an array.
pub fn matrix<'py>(py: Python<'py>, data: Vec<f64>, n: usize, m: usize) -> PyResult<Bound<'py, PyAny>> {
    let a = Array2::from_shape_vec((n, m), data)
        .map_err(|e| Error::value(format!("internal: result shape ({n}, {m}): {e}")))?;
    Ok(a.into_pyarray(py).into_any())
}

/// A row-major `(n, m)` result, or its one row when the input was one row.
pub fn matrix_or_row<'py>(
    py: Python<'py>,
    data: Vec<f64>,
    n: usize,
    m: usize,
    single: bool,
) -> PyResult<Bound<'py, PyAny>> {
    if single {
        Ok(data.into_pyarray(py).into_any())
    } else {
        matrix(py, data, n, m)
    }
}
