//! `tandem simulate`: one closed-loop run, every vehicle's state per step.

use crate::cli::{RolloutBase, SimulateArgs};
use crate::output;
use anyhow::{anyhow, Result};
use std::fmt::Write as _;
use tandem::eval::{domain_warning, sample_run, SampleRun};
use tandem::rmc::policy::Controller;
use tandem::strategy::registry;
use tandem::TransitionKernel;

pub fn run(args: &SimulateArgs) -> Result<()> {
    output::check_output(&args.out, "--out")?;
    if let Some(p) = &args.plot {
        output::check_output(p, "--plot")?;
        crate::plot::PlotFormat::from_path(p)?;
    }
    let (_, policy, lib) = super::policy::load_job(&args.store.store, &args.job)?;
    let cfg = &policy.config;
    let kernel = TransitionKernel::new(cfg, &lib);
    let controller = Controller::from_policy(&policy)?;
    let uncoordinated = match &args.uncoordinated {
        Some(job) => Some(super::eval::uncoordinated_strategy(
            &args.store.store,
            "--uncoordinated",
            job,
            cfg,
            "uncoordinated".into(),
        )?),
        None => None,
    };
    let base = match args.rollout_base {
        RolloutBase::Coordinated => "coordinated",
        RolloutBase::Uncoordinated => "uncoordinated",
    };
    let inputs = registry::Inputs {
        config: cfg,
        kernel: &kernel,
        seed: args.seed,
        coordinated: Some(&controller),
        uncoordinated: uncoordinated.as_deref(),
        // The rollout flags are checked only where they are used.
        rollout: match args.strategy.as_str() {
            "rollout" => Some((args.rollout_params.params(args.seed)?, base)),
            _ => None,
        },
    };
    let strategy = registry::build(&args.strategy, &inputs).map_err(|e| match e {
        registry::RegistryError::Missing {
            needs: registry::Need::Uncoordinated,
            ..
        } => anyhow!("--strategy {} needs --uncoordinated JOB", args.strategy),
        e => e.into(),
    })?;
    let strategy = strategy.as_ref();
    let started = std::time::Instant::now();
    let rec = sample_run(cfg, &kernel, strategy, args.seed, 0, args.steps as usize);
    // The run is one thread; its time per step is the decision time plus
    // one transition (microseconds), i.e. the controller's latency.
    let per_step_ms = started.elapsed().as_secs_f64() * 1e3 / args.steps as f64;
    output::write_atomic(&args.out, csv(&rec).as_bytes())?;
    if let Some(p) = &args.plot {
        crate::figures::draw_simulation(p, &rec, cfg.timing.ts)?;
    }
    let n = rec.cost.len().saturating_sub(1).max(1) as f64;
    let out = &rec.outside;
    eprintln!(
        "{} steps of {}: mean cost {:.2} m^2 (steps 1..={}); {per_step_ms:.3} ms per step on one thread; {:.1}% of states outside the strategy's domain",
        args.steps,
        rec.strategy,
        rec.cost.iter().skip(1).sum::<f64>() / n,
        args.steps,
        100.0 * out.share()
    );
    if let Some(w) = domain_warning(&rec.strategy, out.share(), out.field_shares().into_iter()) {
        eprintln!("warning: {w}");
    }
    Ok(())
}

/// The CSV of a run: row `step` is the state after `step` transitions
/// (0: the start). World frame, metres, degrees (headings counter-clockwise
/// from east, rolls positive right wing down), m/s, m^2.
pub fn csv(r: &SampleRun) -> String {
    let mut s = String::from(
        "step,t_s,target_x,target_y,target_heading_deg,target_speed,\
         uav1_x,uav1_y,uav1_heading_deg,uav1_roll_deg,\
         uav2_x,uav2_y,uav2_heading_deg,uav2_roll_deg,rho1,rho2,gamma_deg,cost\n",
    );
    for k in 0..r.len() {
        let (t, a, b) = (r.target[k], r.uav[0][k], r.uav[1][k]);
        let _ = writeln!(
            s,
            "{k},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.time[k],
            t[0],
            t[1],
            t[2].to_degrees(),
            t[3],
            a[0],
            a[1],
            a[2].to_degrees(),
            a[3],
            b[0],
            b[1],
            b[2].to_degrees(),
            b[3],
            r.rho[k][0],
            r.rho[k][1],
            r.gamma[k].to_degrees(),
            r.cost[k]
        );
    }
    s
}
