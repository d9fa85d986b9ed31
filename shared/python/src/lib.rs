//! `tandem._native`: the tandem library for Python (the `tandem` package
//! re-exports it). Every entry point validates its arguments with the
//! library's own rules and reports a bad one as a Python exception naming
//! it; no Rust panic is part of any input's path. Long computations run
//! with the GIL released.

mod arrays;
mod controller;
mod cost;
mod error;
mod model;
mod policy;
mod simulate;
mod states;

use pyo3::prelude::*;

pyo3::create_exception!(
    _native,
    DomainWarning,
    pyo3::exceptions::PyUserWarning,
    "A state outside the policy's domain was clamped into the nearest cell."
);

#[pymodule]
#[pyo3(name = "_native")]
fn native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<policy::Policy>()?;
    m.add_class::<controller::Controller>()?;
    m.add_function(wrap_pyfunction!(cost::cost, m)?)?;
    m.add_function(wrap_pyfunction!(simulate::simulate, m)?)?;
    m.add("DomainWarning", m.py().get_type::<DomainWarning>())?;
    m.add("STATE_FIELDS", states::FIELDS.to_vec())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
