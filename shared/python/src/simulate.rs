//! `tandem.simulate`: one closed-loop run, as `tandem simulate` writes it
//! (steady-state run 0 of `tandem eval --seed S`), as columns.

use crate::error::{Error, Result};
use crate::model::{self, Model};
use crate::policy::Policy;
use numpy::IntoPyArray;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::PathBuf;
use std::sync::Arc;
use tandem::eval::{sample_run, SampleRun};
use tandem::strategy::registry::{self, Need, RegistryError};
use tandem::strategy::rollout::{RolloutError, RolloutParams};
use tandem::strategy::uncoordinated::UncoordinatedStrategy;
use tandem::strategy::Strategy;

/// The library's bound on a run's steps (`tandem simulate --steps` and
/// `evaluation.steps` take the same): a typo fails at once, not after
/// allocating gigabytes.
const MAX_STEPS: i64 = tandem::model::config::MAX_STEPS as i64;

/// A strategy of the library's registry, refused by its argument's name.
fn name(s: &str) -> Result<&'static str> {
    registry::lookup(s).map(|e| e.name).map_err(|_| {
        Error::value(format!(
            "strategy = `{s}`: expected {}",
            registry::names().join(", ")
        ))
    })
}

/// The rollout parameters, a bad one named by its argument.
fn rollout_params(futures: usize, horizon: usize, threshold: f64, seed: u64) -> Result<RolloutParams> {
    let p = RolloutParams {
        futures,
        horizon,
        threshold,
        seed,
    };
    p.validate().map_err(|e| {
        let arg = match e {
            RolloutError::Futures(_) => "rollout_futures",
            RolloutError::Horizon(_) => "rollout_horizon",
            RolloutError::Threshold(_) => "rollout_threshold",
        };
        Error::value(format!("{arg}: {e}"))
    })?;
    Ok(p)
}

/// Everything a run needs, checked before it starts.
struct Plan {
    strategy: &'static str,
    steps: usize,
    seed: u64,
    rollout_base: &'static str,
    rollout: Option<RolloutParams>,
}

/// Flies the run (no Python objects touched: runs without the GIL).
fn fly(
    model: &Model,
    controller: Option<&tandem::rmc::policy::Controller>,
    uncoordinated: Option<&UncoordinatedStrategy>,
    plan: &Plan,
) -> Result<SampleRun> {
    let cfg = &model.config;
    let kernel = &model.kernel;
    let inputs = registry::Inputs {
        config: cfg,
        kernel,
        seed: plan.seed,
        coordinated: controller.map(|c| c as &dyn Strategy),
        uncoordinated: uncoordinated.map(|u| u as &dyn Strategy),
        rollout: plan.rollout.map(|p| (p, plan.rollout_base)),
    };
    let strategy = registry::build(plan.strategy, &inputs).map_err(|e| match e {
        RegistryError::Missing {
            needs: Need::Policy, ..
        } => Error::value("policy: this strategy needs a policy"),
        RegistryError::Missing {
            needs: Need::Uncoordinated,
            ..
        } => Error::value(
            "uncoordinated: this strategy needs uncoordinated=JOB (a baseline job of the policy's store)",
        ),
        e => Error::value(e.to_string()),
    })?;
    let strategy = strategy.as_ref();
    Ok(sample_run(cfg, kernel, strategy, plan.seed, 0, plan.steps))
}

/// One closed-loop run of `steps` steps of `Ts` s from the steady-state
/// start of `tandem eval --seed seed` (run 0): the same numbers as
/// `tandem simulate --job J --steps T --seed S --strategy X`.
///
/// `policy` flies as `coordinated` and is the default base of `rollout`;
/// its model (config, roll library) is the policy's own (`Policy.from_store`,
/// or `Policy.load(path, config=...)`), or `config=`/`preset=` here,
/// checked against the policy's provenance. `standoff` and `greedy` need
/// no policy, only a config. `uncoordinated` names a baseline job of the
/// policy's store (`strategy="uncoordinated"`, or
/// `rollout_base="uncoordinated"`).
///
/// Returns a dict of `(steps + 1,)` arrays, row `k` the state after `k`
/// transitions (world frame, m, deg, m/s, m^2): `step`, `t_s`, `target_x`,
/// `target_y`, `target_heading_deg`, `target_speed`, `uav1_x`, `uav1_y`,
/// `uav1_heading_deg`, `uav1_roll_deg`, the same for `uav2`, `rho1`,
/// `rho2`, `gamma_deg`, `cost`: the columns of `tandem simulate`'s CSV,
/// so `pandas.DataFrame(tandem.simulate(...))` is that table.
#[pyfunction]
#[pyo3(signature = (
    policy=None, *, steps, seed, strategy="coordinated", config=None, preset=None,
    uncoordinated=None, rollout_base="coordinated", rollout_futures=32, rollout_horizon=10,
    rollout_threshold=2.0
))]
#[allow(clippy::too_many_arguments)] // the keyword arguments of one Python function
pub fn simulate<'py>(
    py: Python<'py>,
    policy: Option<Bound<'py, Policy>>,
    steps: i64,
    seed: &Bound<'py, PyAny>,
    strategy: &str,
    config: Option<PathBuf>,
    preset: Option<String>,
    uncoordinated: Option<String>,
    rollout_base: &str,
    rollout_futures: i64,
    rollout_horizon: i64,
    rollout_threshold: f64,
) -> PyResult<Bound<'py, PyDict>> {
    if !(1..=MAX_STEPS).contains(&steps) {
        return Err(Error::value(format!("steps = {steps}: must be in [1, {MAX_STEPS}]")).into());
    }
    let seed: u64 = seed
        .extract()
        .map_err(|_| Error::value(format!("seed = {seed}: must be an integer in [0, 2**64)")))?;
    let count = |v: i64, arg: &str| -> Result<usize> {
        usize::try_from(v).map_err(|_| Error::value(format!("{arg} = {v}: must not be negative")))
    };
    let strategy = name(strategy)?;
    let rollout_base = match rollout_base {
        "coordinated" => "coordinated",
        "uncoordinated" => "uncoordinated",
        other => {
            return Err(Error::value(format!(
                "rollout_base = `{other}`: expected coordinated or uncoordinated"
            ))
            .into())
        }
    };
    let rollout = match strategy {
        "rollout" => Some(rollout_params(
            count(rollout_futures, "rollout_futures")?,
            count(rollout_horizon, "rollout_horizon")?,
            rollout_threshold,
            seed,
        )?),
        _ => None,
    };
    let plan = Plan {
        strategy,
        steps: steps as usize,
        seed,
        rollout_base,
        rollout,
    };
    let policy = policy.as_ref().map(|p| p.get());
    let given = config.is_some() || preset.is_some();
    let rec = py.detach(|| -> Result<SampleRun> {
        let model: Arc<Model> = match (policy.and_then(|p| p.model.clone()), given) {
            (Some(_), true) => {
                return Err(Error::value(
                    "config, preset: the policy already carries the config it was trained with",
                ))
            }
            (Some(m), false) => m,
            (None, _) => {
                if policy.is_none() && !given {
                    return Err(Error::value(
                        "policy, config, preset: give a policy, or config=/preset= for standoff or greedy",
                    ));
                }
                let cfg = model::resolve_config(config.as_deref(), preset.as_deref())?;
                let m = Model::from_config(&cfg)?;
                if let Some(p) = policy {
                    m.check_trained_on(p.provenance(), if config.is_some() { "config" } else { "preset" })?;
                }
                Arc::new(m)
            }
        };
        let unc = match &uncoordinated {
            Some(job) => Some(UncoordinatedStrategy::new(&model::load_uncoordinated(
                &model, job,
            )?)),
            None => None,
        };
        fly(&model, policy.map(|p| p.controller()), unc.as_ref(), &plan)
    })?;
    columns(py, &rec)
}

/// The run as the columns of `tandem simulate`'s CSV.
fn columns<'py>(py: Python<'py>, r: &SampleRun) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let n = r.len();
    d.set_item("step", (0..n as i64).collect::<Vec<i64>>().into_pyarray(py))?;
    let put = |name: &str, f: &dyn Fn(usize) -> f64| -> PyResult<()> {
        d.set_item(name, (0..n).map(f).collect::<Vec<f64>>().into_pyarray(py))
    };
    put("t_s", &|k| r.time[k])?;
    put("target_x", &|k| r.target[k][0])?;
    put("target_y", &|k| r.target[k][1])?;
    put("target_heading_deg", &|k| r.target[k][2].to_degrees())?;
    put("target_speed", &|k| r.target[k][3])?;
    for (j, u) in ["uav1", "uav2"].iter().enumerate() {
        put(&format!("{u}_x"), &|k| r.uav[j][k][0])?;
        put(&format!("{u}_y"), &|k| r.uav[j][k][1])?;
        put(&format!("{u}_heading_deg"), &|k| r.uav[j][k][2].to_degrees())?;
        put(&format!("{u}_roll_deg"), &|k| r.uav[j][k][3])?;
    }
    put("rho1", &|k| r.rho[k][0])?;
    put("rho2", &|k| r.rho[k][1])?;
    put("gamma_deg", &|k| r.gamma[k].to_degrees())?;
    put("cost", &|k| r.cost[k])?;
    Ok(d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_strategy_and_rollout_arguments_are_named() {
        assert!(name("greedy").is_ok());
        let e = name("best").expect_err("unknown");
        assert!(e.message().starts_with("strategy = `best`"), "{e}");
        let e = rollout_params(1, 10, 2.0, 0).expect_err("one future");
        assert!(e.message().starts_with("rollout_futures: "), "{e}");
        let e = rollout_params(32, 10, f64::NAN, 0).expect_err("NaN threshold");
        assert!(e.message().starts_with("rollout_threshold: "), "{e}");
    }

    #[test]
    fn a_standoff_run_needs_only_a_config() {
        let cfg = tandem::Config::preset("quick").expect("quick");
        let model = Model::from_config(&cfg).expect("model");
        let plan = Plan {
            strategy: "standoff",
            steps: 5,
            seed: 3,
            rollout_base: "coordinated",
            rollout: None,
        };
        let r = fly(&model, None, None, &plan).expect("run");
        assert_eq!(r.len(), 6);
        assert!(r.cost.iter().all(|c| c.is_finite() && *c > 0.0));
        let plan = Plan {
            strategy: "coordinated",
            ..plan
        };
        let Err(e) = fly(&model, None, None, &plan) else {
            panic!("coordinated without a policy")
        };
        assert!(e.message().starts_with("policy: "), "{e}");
    }
}
