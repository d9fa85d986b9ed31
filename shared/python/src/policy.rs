//! `tandem.Policy`: a trained policy's `mu_0` (the receding-horizon
//! controller) over numpy batches of states.

use crate::arrays::{matrix, matrix_or_row, rows};
use crate::error::Error;
use crate::model::{self, Model};
use crate::states::{self, FIELDS};
use crate::DomainWarning;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::PathBuf;
use std::sync::Arc;
use tandem::deploy::{BundleBase, Loaded};
use tandem::num::bounded::BoundedError;
use tandem::rmc::policy::{Controller, PolicyError, Provenance};
use tandem::{RollSet, State};

const STATE_COLUMNS: &str = "x1,y1,psi1,r1,x2,y2,psi2,r2,v";

/// A trained coordination policy (its `Q_0`), ready to decide.
///
/// Load an exported file with `Policy.load(path)` or a job of a local
/// store with `Policy.from_store(store, job)`. States are rows
/// `x1, y1, psi1, r1, x2, y2, psi2, r2, v`: each UAV's position relative
/// to the target in the target's frame (m; x forward, y left), its heading
/// relative to the target's (deg), its roll state (deg, an element of
/// `roll_set_deg`), then the target speed (m/s): `tandem policy query
/// --state`'s order.
#[pyclass(module = "tandem._native", name = "Policy", frozen)]
pub struct Policy {
    ctrl: Controller,
    digest: String,
    provenance: Provenance,
    symmetry: String,
    source: String,
    /// Config, roll library and kernel, when known: a store job always
    /// carries them; an exported file does once `config=`/`preset=` named
    /// the config it was trained with.
    pub(crate) model: Option<Arc<Model>>,
}

impl Policy {
    pub(crate) fn controller(&self) -> &Controller {
        &self.ctrl
    }

    pub(crate) fn provenance(&self) -> &Provenance {
        &self.provenance
    }

    fn rolls(&self) -> &RollSet {
        self.ctrl.rolls()
    }

    /// The states of an argument, validated, and whether it was one row.
    fn states(&self, obj: &Bound<'_, PyAny>) -> PyResult<(Vec<State>, bool)> {
        let r = rows(obj, "states", FIELDS.len(), STATE_COLUMNS)?;
        Ok((states::states_from_rows(&r.data, self.rolls())?, r.single))
    }

    /// `states` read and checked against the domain (`strict` as in
    /// `decide`), each mapped to a row of `width` numbers without the GIL:
    /// an `(n, width)` array, or `(width,)` for one state.
    fn per_state<'py, R: IntoIterator<Item = f64> + Send>(
        &self,
        py: Python<'py>,
        states: &Bound<'py, PyAny>,
        strict: bool,
        parallel: bool,
        width: usize,
        row: impl Fn(&Controller, &State) -> R + Sync + Send,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (st, single) = self.states(states)?;
        self.check_domain(py, &st, strict, parallel)?;
        let ctrl = &self.ctrl;
        let out: Vec<f64> = py.detach(|| {
            states::for_rows(st.len(), parallel, |i| row(ctrl, &st[i]))
                .into_iter()
                .flatten()
                .collect()
        });
        matrix_or_row(py, out, st.len(), width, single)
    }

    /// `strict`: refuse any state outside the domain; else warn once for
    /// the batch (a `DomainWarning`), as the CLI warns per state.
    fn check_domain(&self, py: Python<'_>, states: &[State], strict: bool, parallel: bool) -> PyResult<()> {
        let ctrl = &self.ctrl;
        let out = py.detach(|| states::out_of_domain(|s| ctrl.out_of_domain(s), states, parallel));
        let Some((row, first)) = out.first() else {
            return Ok(());
        };
        let rows = {
            let mut r: Vec<usize> = out.iter().map(|(i, _)| *i).collect();
            r.dedup();
            r.len()
        };
        let msg = format!(
            "{} ({rows} of {} states outside the policy's domain; Policy.out_of_domain lists them)",
            states::domain_message(*row, first),
            states.len()
        );
        if strict {
            return Err(Error::value(format!("{msg} (strict)")).into());
        }
        let warnings = py.import("warnings")?;
        warnings.call_method1("warn", (msg, py.get_type::<DomainWarning>(), 1))?;
        Ok(())
    }
}

/// A deployment file read as the CLI reads one: an I/O problem as an
/// OSError (FileNotFoundError for a missing file), anything else as a
/// ValueError naming the file.
pub(crate) fn read_deployment(path: &std::path::Path, accept_unchecked: bool) -> Result<Loaded, Error> {
    let what = format!("policy file {}", path.display());
    tandem::deploy::read_file(path, accept_unchecked).map_err(|e| match e {
        PolicyError::Read {
            source: BoundedError::Io(io),
            ..
        } => Error::io(&what, &io),
        e => Error::value(format!("{what}: {e}")),
    })
}

#[pymethods]
impl Policy {
    /// Loads a policy file written by `tandem policy export` (verified: a
    /// corrupt file raises ValueError). `config=` (a TOML file) or
    /// `preset=` names the config it was trained with, checked against
    /// the file's provenance: then `horizon`, `config_toml` and
    /// `tandem.simulate` work without naming it again. A schema-2 file
    /// (written before files carried a checksum) raises ValueError unless
    /// `accept_unchecked=True`, as `--accept-unchecked-policy` in the CLI.
    #[staticmethod]
    #[pyo3(signature = (path, *, config=None, preset=None, accept_unchecked=false))]
    fn load(
        py: Python<'_>,
        path: PathBuf,
        config: Option<PathBuf>,
        preset: Option<String>,
        accept_unchecked: bool,
    ) -> PyResult<Self> {
        py.detach(|| -> Result<Policy, Error> {
            let what = format!("policy file {}", path.display());
            // A `.tdp`, or a bundle whose policy is fitted (what `tandem
            // policy export` writes for a coordinated job).
            let d = match read_deployment(&path, accept_unchecked)? {
                Loaded::Policy(d) => *d,
                Loaded::Bundle(b) => match b.base {
                    BundleBase::Fitted(d) if b.rollout.is_none() => *d,
                    _ => {
                        return Err(Error::value(format!(
                            "{what}: a {} bundle has no fitted Q_0 to query: load it with tandem.Controller",
                            b.kind()
                        )))
                    }
                },
            };
            let ctrl = Controller::from_deployed(&d).map_err(|e| Error::value(format!("{what}: {e}")))?;
            let model = if config.is_some() || preset.is_some() {
                let cfg = model::resolve_config(config.as_deref(), preset.as_deref())?;
                let m = Model::from_config(&cfg)?;
                m.check_trained_on(&d.provenance, if config.is_some() { "config" } else { "preset" })?;
                Some(Arc::new(m))
            } else {
                None
            };
            Ok(Policy {
                ctrl,
                digest: d.policy_digest.clone(),
                provenance: d.provenance.clone(),
                symmetry: format!("{:?}", d.symmetry).to_lowercase(),
                source: path.display().to_string(),
                model,
            })
        })
        .map_err(Into::into)
    }

    /// A complete coordinated job of a local store (a directory or
    /// `file:///dir`): `job` is `JOB` or `JOB@VERSION`, as `tandem policy
    /// query --job` takes it. Verified like every store read.
    #[staticmethod]
    fn from_store(py: Python<'_>, store: PathBuf, job: String) -> PyResult<Self> {
        py.detach(|| -> Result<Policy, Error> {
            let location = store.to_string_lossy().into_owned();
            let (m, p, model) = model::load_job(&location, &job)?;
            let ctrl =
                Controller::from_policy(&p).map_err(|e| Error::value(format!("job = `{job}`: {e}")))?;
            Ok(Policy {
                ctrl,
                digest: p.digest(),
                provenance: p.provenance.clone(),
                symmetry: format!("{:?}", p.config.regression.symmetry).to_lowercase(),
                source: format!("{location} job {} manifest {}", m.job, m.version),
                model: Some(Arc::new(model)),
            })
        })
        .map_err(Into::into)
    }

    /// The roll levels `C` (deg): the values `r1`, `r2` and the setpoints take.
    #[getter]
    fn roll_set_deg(&self) -> Vec<f64> {
        self.rolls().degrees().to_vec()
    }

    /// Every joint setpoint `(u1, u2)` (deg) as an `(m, 2)` array, `m` the
    /// roll set's size squared: the columns of `q_values`.
    #[getter]
    fn actions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let c = self.rolls().degrees();
        let data: Vec<f64> = c
            .iter()
            .flat_map(|&a| c.iter().flat_map(move |&b| [a, b]))
            .collect();
        matrix(py, data, c.len() * c.len(), 2)
    }

    /// The content digest of the full policy (what `tandem policy show` prints).
    #[getter]
    fn digest(&self) -> &str {
        &self.digest
    }

    /// Steps of the training horizon `K`; None for an exported file loaded
    /// without its config (the file holds `Q_0` alone).
    #[getter]
    fn horizon(&self) -> Option<usize> {
        self.model.as_ref().map(|m| m.config.timing.horizon)
    }

    /// The job's config as TOML (as stored: an imported roll library named
    /// by content hash); None for an exported file loaded without it.
    #[getter]
    fn config_toml(&self) -> Option<String> {
        self.model.as_ref().map(|m| m.config.to_toml())
    }

    /// SHA-256 of the config the policy was trained with.
    #[getter]
    fn config_hash(&self) -> &str {
        &self.provenance.config_hash
    }

    #[getter]
    fn roll_library_hash(&self) -> &str {
        &self.provenance.roll_library_hash
    }

    /// The job seed.
    #[getter]
    fn seed(&self) -> u64 {
        self.provenance.seed
    }

    /// The tandem version that trained it.
    #[getter]
    fn crate_version(&self) -> &str {
        &self.provenance.crate_version
    }

    /// The symmetry mode of the fit (paper, exact or none).
    #[getter]
    fn symmetry(&self) -> &str {
        &self.symmetry
    }

    /// Where it was loaded from.
    #[getter]
    fn source(&self) -> &str {
        &self.source
    }

    fn __repr__(&self) -> String {
        format!(
            "Policy(digest={:.12}..., rolls={:?}, horizon={}, source={:?})",
            self.digest,
            self.rolls().degrees(),
            self.horizon().map_or("?".to_string(), |k| k.to_string()),
            self.source
        )
    }

    /// The roll setpoints `(u1, u2)` (deg) for each state: an `(n, 2)`
    /// array for `(n, 9)` states, `(2,)` for one state. Runs without the
    /// GIL, over rows in parallel when `parallel` and the batch is large.
    /// A position or speed outside the policy's domain is clamped into
    /// the nearest cell with a `tandem.DomainWarning`; `strict=True`
    /// raises ValueError instead (`tandem policy query --strict`).
    #[pyo3(signature = (states, *, strict=false, parallel=true))]
    fn decide<'py>(
        &self,
        py: Python<'py>,
        states: &Bound<'py, PyAny>,
        strict: bool,
        parallel: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.per_state(py, states, strict, parallel, 2, |ctrl, s| {
            let a = ctrl.decide(s);
            [ctrl.rolls().deg(a.0[0]), ctrl.rolls().deg(a.0[1])]
        })
    }

    /// `Q_0(z, u)` (m^2, expected barrier-augmented cost to go) of every
    /// joint setpoint: an `(n, m)` array whose column `j` is the setpoint
    /// `actions[j]`; NaN where the setpoint is not allowed from the
    /// state's rolls (each roll moves at most one level a step). The
    /// minimum of a row is `decide`'s choice (`tandem policy query
    /// --values`). `strict` as in `decide`.
    #[pyo3(signature = (states, *, strict=false, parallel=true))]
    fn q_values<'py>(
        &self,
        py: Python<'py>,
        states: &Bound<'py, PyAny>,
        strict: bool,
        parallel: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let n_rolls = self.rolls().len();
        let m = n_rolls * n_rolls;
        self.per_state(py, states, strict, parallel, m, |ctrl, s| {
            let mut row = vec![f64::NAN; m];
            for (a, q) in ctrl.action_values(s) {
                row[a.0[0] as usize * n_rolls + a.0[1] as usize] = q;
            }
            row
        })
    }

    /// The coordinates of the states outside the policy's domain (the hull
    /// of its cells), one entry per coordinate: a dict of arrays `row`,
    /// `field` (x1, y1, x2, y2 or v), `value`, `lo`, `hi` and `clamped`
    /// (what the policy evaluates instead). Empty arrays when all are inside.
    #[pyo3(signature = (states, *, parallel=true))]
    fn out_of_domain<'py>(
        &self,
        py: Python<'py>,
        states: &Bound<'py, PyAny>,
        parallel: bool,
    ) -> PyResult<Bound<'py, PyDict>> {
        let (st, _) = self.states(states)?;
        let ctrl = &self.ctrl;
        let out = py.detach(|| states::out_of_domain(|s| ctrl.out_of_domain(s), &st, parallel));
        let d = PyDict::new(py);
        let col = |f: fn(&tandem::rmc::policy::OutOfDomain) -> f64| -> Vec<f64> {
            out.iter().map(|(_, o)| f(o)).collect()
        };
        let np = py.import("numpy")?;
        d.set_item(
            "row",
            np.call_method1(
                "asarray",
                (out.iter().map(|(i, _)| *i as i64).collect::<Vec<_>>(), "int64"),
            )?,
        )?;
        d.set_item(
            "field",
            np.call_method1(
                "asarray",
                (out.iter().map(|(_, o)| o.field).collect::<Vec<_>>(), "U2"),
            )?,
        )?;
        d.set_item(
            "value",
            np.call_method1("asarray", (col(|o| o.value), "float64"))?,
        )?;
        d.set_item("lo", np.call_method1("asarray", (col(|o| o.lo), "float64"))?)?;
        d.set_item("hi", np.call_method1("asarray", (col(|o| o.hi), "float64"))?)?;
        d.set_item(
            "clamped",
            np.call_method1("asarray", (col(|o| o.clamped), "float64"))?,
        )?;
        Ok(d)
    }
}
