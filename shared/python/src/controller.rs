//! `tandem.Controller`: any deployment file's controller (a fitted `Q_0`,
//! the decoupled policy, rollout on either), as `tandem fly` flies it.

use crate::arrays::{matrix_or_row, rows};
use crate::error::Error;
use crate::policy::read_deployment;
use crate::states::{self, FIELDS};
use crate::DomainWarning;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::PathBuf;
use tandem::deploy::{Deployed, Loaded};
use tandem::State;

const STATE_COLUMNS: &str = "x1,y1,psi1,r1,x2,y2,psi2,r2,v";

/// The controller of a deployment file (`tandem policy export`): a
/// bundle of any kind, or a `.tdp`. States are rows as for
/// `tandem.Policy`. A rollout controller's decision `seq` draws its
/// futures from the stream `seq` keys, so `decide(states, first_seq=k)`
/// gives decision `k + i` to row `i`: a `tandem fly` log replays with the
/// logged `seq` and `futures`.
#[pyclass(module = "tandem._native", name = "Controller", frozen)]
pub struct Controller {
    inner: Deployed,
    source: String,
}

impl Controller {
    fn states(&self, obj: &Bound<'_, PyAny>) -> PyResult<(Vec<State>, bool)> {
        let r = rows(obj, "states", FIELDS.len(), STATE_COLUMNS)?;
        Ok((states::states_from_rows(&r.data, self.inner.rolls())?, r.single))
    }
}

#[pymethods]
impl Controller {
    /// Loads a deployment file, verified (a corrupt file, or one whose
    /// model hashes do not match its contents, raises ValueError). A
    /// schema-2 `.tdp` raises ValueError unless `accept_unchecked=True`.
    #[staticmethod]
    #[pyo3(signature = (path, *, accept_unchecked=false))]
    fn load(py: Python<'_>, path: PathBuf, accept_unchecked: bool) -> PyResult<Self> {
        py.detach(|| -> Result<Controller, Error> {
            let what = format!("policy file {}", path.display());
            let inner = match read_deployment(&path, accept_unchecked)? {
                Loaded::Bundle(b) => Deployed::from_bundle(&b),
                Loaded::Policy(d) => Deployed::from_policy(&d),
            }
            .map_err(|e| Error::value(format!("{what}: {e}")))?;
            Ok(Controller {
                inner,
                source: path.display().to_string(),
            })
        })
        .map_err(Into::into)
    }

    /// `fitted`, `decoupled`, `rollout(fitted)` or `rollout(decoupled)`.
    #[getter]
    fn kind(&self) -> String {
        self.inner.kind().to_string()
    }

    /// The roll levels `C` (deg).
    #[getter]
    fn roll_set_deg(&self) -> Vec<f64> {
        self.inner.rolls().degrees().to_vec()
    }

    /// Rollout's futures per action, horizon, threshold and seed (a dict),
    /// or None for the other kinds.
    #[getter]
    fn rollout<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let Some(p) = self.inner.rollout_params() else {
            return Ok(None);
        };
        let d = PyDict::new(py);
        d.set_item("futures", p.futures)?;
        d.set_item("horizon", p.horizon)?;
        d.set_item("threshold", p.threshold)?;
        d.set_item("seed", p.seed)?;
        Ok(Some(d))
    }

    /// The roll setpoints `(u1, u2)` (deg): an `(n, 2)` array, `(2,)` for
    /// one state. Row `i` is decision `first_seq + i`; a rollout scores
    /// `futures` futures per action (default all of the bundle's), so the
    /// result is deterministic (`tandem policy query --decision
    /// --futures`). A state outside the base policy's domain is clamped
    /// with a `tandem.DomainWarning`; `strict=True` raises ValueError.
    #[pyo3(signature = (states, *, first_seq=0, futures=None, strict=false, parallel=true))]
    fn decide<'py>(
        &self,
        py: Python<'py>,
        states: &Bound<'py, PyAny>,
        first_seq: u64,
        futures: Option<usize>,
        strict: bool,
        parallel: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (st, single) = self.states(states)?;
        let n = self.inner.rollout_params().map(|p| p.futures);
        let futures = match (futures, n) {
            (Some(f), Some(n)) if f > n => {
                return Err(
                    Error::value(format!("futures = {f}: the bundle's rollout scores at most {n}")).into(),
                )
            }
            (Some(_), None) => {
                return Err(Error::value(format!(
                    "futures: the {} controller scores no futures (a rollout bundle does)",
                    self.inner.kind()
                ))
                .into())
            }
            (f, n) => f.or(n).unwrap_or(0),
        };
        let inner = &self.inner;
        let out = py.detach(|| states::out_of_domain(|s| inner.out_of_domain(s), &st, parallel));
        if let Some((row, first)) = out.first() {
            let msg = format!(
                "{} ({} states outside the base policy's domain)",
                states::domain_message(*row, first),
                {
                    let mut r: Vec<usize> = out.iter().map(|(i, _)| *i).collect();
                    r.dedup();
                    r.len()
                }
            );
            if strict {
                return Err(Error::value(format!("{msg} (strict)")).into());
            }
            py.import("warnings")?
                .call_method1("warn", (msg, py.get_type::<DomainWarning>(), 1))?;
        }
        let rolls = inner.rolls();
        let data: Vec<f64> = py.detach(|| {
            states::for_rows(st.len(), parallel, |i| {
                let a = inner
                    .replay(&st[i], first_seq.wrapping_add(i as u64), futures)
                    .action;
                [rolls.deg(a.0[0]), rolls.deg(a.0[1])]
            })
            .into_iter()
            .flatten()
            .collect()
        });
        matrix_or_row(py, data, st.len(), 2, single)
    }

    fn __repr__(&self) -> String {
        format!("tandem.Controller({} from {})", self.inner.kind(), self.source)
    }
}
