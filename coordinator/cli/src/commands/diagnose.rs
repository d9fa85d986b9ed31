//! `tandem diagnose`: the policy-iteration screen (SPEC 7.2). A trained
//! policy flies its own closed loop; at the states it visits, rollout on a
//! base policy (threshold 0: one exact policy-iteration step) scores every
//! action, and the report says how often the policy picks rollout's action
//! and what it loses where it does not.

use crate::cli::DiagnoseArgs;
use crate::output;
use anyhow::{Context, Result};
use std::fmt::Write as _;
use tandem::eval::{agreement, AgreementPlan, AgreementReport, Verdicts};
use tandem::rmc::policy::Controller;
use tandem::strategy::Strategy;
use tandem::TransitionKernel;

pub fn run(args: &DiagnoseArgs) -> Result<()> {
    if let Some(p) = &args.json {
        output::check_output(p, "--json")?;
    }
    let (m, policy, lib) = super::policy::load_job(&args.store.store, &args.job)?;
    let cfg = &policy.config;
    let kernel = TransitionKernel::new(cfg, &lib);
    let controller = Controller::from_policy(&policy)?;
    let loaded;
    let base: &dyn Strategy = if args.base == "coordinated" {
        &controller
    } else {
        loaded = super::eval::uncoordinated_strategy(
            &args.store.store,
            "--base",
            &args.base,
            cfg,
            args.base.clone(),
        )?;
        loaded.as_ref()
    };
    let mut plan = AgreementPlan::from_config(cfg);
    plan.runs = args.runs as usize;
    plan.per_run = args.per_run as usize;
    plan.every = args.every as usize;
    if let Some(w) = args.warmup {
        plan.warmup = w as usize;
    }
    if let Some(s) = args.seed {
        plan.seed = s;
    }
    plan.futures = args.futures as usize;
    plan.horizon = args.horizon as usize;
    let pool = super::thread_pool(args.threads)?;
    let started = std::time::Instant::now();
    let cpu0 = super::cpu_seconds();
    let report = pool.install(|| agreement(cfg, &kernel, &controller, base, &plan, &|_| {}))?;
    let secs = started.elapsed().as_secs_f64();
    let cpu = super::cpu_seconds() - cpu0;
    if let Some(p) = &args.json {
        let mut s = serde_json::to_vec_pretty(&report).context("cannot serialise the report")?;
        s.push(b'\n');
        output::write_atomic(p, &s)?;
    }
    out!("{}", table(&m.job, &report));
    eprintln!(
        "{} states, {:.1e} transitions in {secs:.1} s ({:.0}% CPU)",
        report.states,
        report.transitions as f64,
        100.0 * cpu / secs.max(1e-9)
    );
    Ok(())
}

/// The report as a text table.
fn table(job: &str, r: &AgreementReport) -> String {
    let p = &r.plan;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{job}: {} states of its closed loop ({} runs, decisions {}, {}, ... every {}), seed {}",
        r.states,
        p.runs,
        p.warmup,
        p.warmup + p.every,
        p.every,
        p.seed
    );
    let _ = writeln!(
        s,
        "against rollout on {} (N {}, H {}, threshold 0); regret in m^2 per period of the future",
        r.base.name, p.futures, p.horizon
    );
    let _ = writeln!(
        s,
        "{:<34} {:>18} {:>18} {:>14}",
        "policy", "agrees", "regret", "regret if not"
    );
    let row = |s: &mut String, label: &str, v: &Verdicts| {
        let _ = writeln!(
            s,
            "{:<34} {:>9.1}% ± {:>4.1}  {:>9.3} ± {:>5.3} {:>14.3}",
            label,
            100.0 * v.agreement.mean,
            100.0 * v.agreement.se,
            v.regret.mean,
            v.regret.se,
            v.regret_when_wrong
        );
    };
    row(&mut s, &format!("{} (screened)", r.candidate.name), &r.candidate);
    row(&mut s, &format!("{} (base)", r.base.name), &r.base);
    row(&mut s, "rollout replica (noise floor)", &r.replica);
    let _ = writeln!(
        s,
        "share of rollout's gain over the base kept: {:.1}% (1 - regret / base regret)",
        100.0 * r.gain_kept
    );
    s
}
