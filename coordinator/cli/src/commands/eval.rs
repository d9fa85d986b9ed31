//! `tandem eval`: the SPEC 8 protocol for a trained job against the
//! baselines, written as summary.json, figures.json, runs.csv, figures
//! (PNG + SVG), report.md and a self-contained report.html.

use crate::cli::EvalArgs;
use crate::figures::{self, Figure};
use crate::output;
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;
use tandem::eval::{evaluate, EvalPlan, EvalResults, FigureData, Summary};
use tandem::rmc::policy::Controller;
use tandem::strategy::registry;
use tandem::strategy::uncoordinated::UncoordinatedStrategy;
use tandem::strategy::Strategy;
use tandem::{Config, TransitionKernel};

/// Config fields (prefixes of `Config::diff` keys) of the model both
/// policies are trained on and evaluated in: a baseline trained on other
/// dynamics, altitudes, rolls or sensors would be compared on a problem it
/// never solved.
/// The single place the uncoordinated baseline (SPEC 7) is constructed:
/// job `job` of `store_url` (trained with `tandem train --baseline
/// uncoordinated`), verified as every store read is, and refused if its
/// model differs from `cfg`'s (the coordinated job's). Errors name `flag`.
pub(crate) fn uncoordinated_strategy(
    store_url: &str,
    flag: &str,
    job: &str,
    cfg: &Config,
    name: String,
) -> Result<Box<dyn Strategy>> {
    let (m, p) =
        super::policy::load_uncoordinated(store_url, job).with_context(|| format!("{flag} {job}"))?;
    super::policy::same_model(&format!("{flag} {job}"), &p.config, cfg, "the evaluated job's")?;
    tracing::info!(job = m.job, manifest = m.version, digest = ?m.policy_digest, "uncoordinated baseline loaded");
    Ok(Box::new(UncoordinatedStrategy::new(&p).named(name)))
}

/// Checks `--out` before any work: an existing path must be a real
/// directory (not a symlink, a file or a special file). Nothing is
/// created yet, so a run refused later leaves no empty directory.
fn check_out_dir(dir: &Path) -> Result<()> {
    match output::special_kind(dir) {
        None if dir.exists() => bail!("--out {}: exists and is not a directory", dir.display()),
        None | Some("a directory") => Ok(()),
        Some(kind) => bail!(
            "--out {}: is {kind}, not a directory: give a directory's own path or a new one (outputs are never written through a link)",
            dir.display()
        ),
    }
}

/// Creates `dir` if needed, just before the results are written; true
/// when this run created it (so a failed write can remove it again).
fn create_out_dir(dir: &Path) -> Result<bool> {
    check_out_dir(dir)?;
    let existed = dir.exists();
    std::fs::create_dir_all(dir)
        .with_context(|| format!("--out {}: cannot create the directory", dir.display()))?;
    Ok(!existed)
}

pub fn run(args: &EvalArgs) -> Result<()> {
    check_out_dir(&args.out)?;
    let (m, policy, lib) = super::policy::load_job(&args.store.store, &args.job)?;
    let cfg = &policy.config;
    let kernel = TransitionKernel::new(cfg, &lib);
    let controller = Controller::from_policy(&policy)?;

    let mut plan = EvalPlan::from_config(cfg);
    if let Some(n) = args.runs {
        plan.runs = n as usize;
    }
    if let Some(n) = args.transient_runs {
        plan.transient_runs = n as usize;
    }
    if let Some(s) = args.seed {
        plan.seed = s;
    }
    plan.keep_steps = args.raw;

    // Built before the long run, so a bad --uncoordinated fails at once.
    // One baseline keeps the plain name; several are told apart by job.
    let mut seen = std::collections::BTreeSet::new();
    let uncoordinated: Vec<(String, Box<dyn Strategy>)> = args
        .uncoordinated
        .iter()
        .map(|job| {
            if !seen.insert(job.as_str()) {
                bail!("--uncoordinated {job}: given twice");
            }
            let name = if args.uncoordinated.len() == 1 {
                "uncoordinated".to_string()
            } else {
                format!("uncoordinated:{job}")
            };
            Ok((
                job.clone(),
                uncoordinated_strategy(&args.store.store, "--uncoordinated", job, cfg, name)?,
            ))
        })
        .collect::<Result<_>>()?;
    let params = args.rollout_params.params(plan.seed)?;
    // Every strategy comes from the library's registry; the loaded
    // policies are its inputs.
    let inputs = registry::Inputs {
        config: cfg,
        kernel: &kernel,
        seed: plan.seed,
        coordinated: Some(&controller),
        uncoordinated: None,
        rollout: Some((params, "coordinated")),
    };
    let mut rollouts = Vec::new();
    for base in &args.rollout {
        let i = if base == "coordinated" {
            inputs
        } else if let Some((_, u)) = uncoordinated.iter().find(|(job, _)| job == base) {
            registry::Inputs {
                uncoordinated: Some(u.as_ref()),
                rollout: Some((params, "uncoordinated")),
                ..inputs
            }
        } else {
            bail!("--rollout {base}: the base must be `coordinated` or one of the --uncoordinated jobs");
        };
        rollouts.push(registry::build("rollout", &i)?);
    }
    let standoff = registry::build("standoff", &inputs)?;
    let greedy = registry::build("greedy", &inputs)?;
    // The first is the reference of the paired differences.
    let mut strategies: Vec<&dyn Strategy> = vec![&controller];
    for r in &rollouts {
        strategies.push(r.as_ref());
    }
    for (_, u) in &uncoordinated {
        strategies.push(u.as_ref());
    }
    strategies.push(standoff.as_ref());
    strategies.push(greedy.as_ref());

    let pool = super::thread_pool(args.threads)?;
    let total = (strategies.len() * (plan.runs + plan.transient_runs)) as u64;
    let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
    if args.quiet {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template("eval [{elapsed_precise}] {wide_bar} {pos}/{len} runs, ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let started = Instant::now();
    let results = pool.install(|| evaluate(cfg, &kernel, &strategies, &plan, &|n| bar.inc(n)))?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();

    let mut summary = Summary::new(&results);
    let names: Vec<&str> = uncoordinated.iter().map(|(_, u)| u.name()).collect();
    summary.set_reference(&results, &names);
    summary.labels.insert("job".into(), m.job.clone());
    summary
        .labels
        .insert("manifest_version".into(), m.version.to_string());
    if let Some(d) = &m.policy_digest {
        summary.labels.insert("policy_digest".into(), d.clone());
    }
    if !args.uncoordinated.is_empty() {
        summary
            .labels
            .insert("uncoordinated_job".into(), args.uncoordinated.join(","));
    }
    if !rollouts.is_empty() {
        let p = params;
        summary.labels.insert(
            "rollout".into(),
            format!("N = {}, H = {}, c = {}", p.futures, p.horizon, p.threshold),
        );
    }
    let fd = FigureData::new(&results);
    let created = create_out_dir(&args.out)?;
    if let Err(e) = write_outputs(&args.out, &results, &summary, &fd) {
        if created {
            // Nothing half-written: the directory was this run's alone.
            let _ = std::fs::remove_dir_all(&args.out);
        }
        return Err(e);
    }
    out!("{}", table_text(&summary));
    for w in summary.strategies.iter().filter_map(|s| s.domain_warning()) {
        eprintln!("warning: {w}");
    }
    eprintln!(
        "evaluated {} strategies x ({} + {} transient) runs in {secs:.1} s; wrote {}",
        strategies.len(),
        plan.runs,
        plan.transient_runs,
        args.out.display()
    );
    Ok(())
}

fn json<T: serde::Serialize>(v: &T) -> Result<Vec<u8>> {
    let mut s = serde_json::to_vec_pretty(v).context("cannot serialise the results")?;
    s.push(b'\n');
    Ok(s)
}

/// Every file of the output directory.
pub fn write_outputs(dir: &Path, r: &EvalResults, summary: &Summary, fd: &FigureData) -> Result<()> {
    output::write_atomic(&dir.join("summary.json"), &json(summary)?)?;
    output::write_atomic(&dir.join("figures.json"), &json(fd)?)?;
    output::write_atomic(&dir.join("runs.csv"), runs_csv(r).as_bytes())?;
    if r.plan.keep_steps {
        output::write_atomic(&dir.join("steps.csv"), steps_csv(r).as_bytes())?;
        output::write_atomic(&dir.join("transient.csv"), transient_csv(r).as_bytes())?;
    }
    let figs = figures::write_all(dir, fd)?;
    output::write_atomic(&dir.join("report.md"), report_md(summary, &figs).as_bytes())?;
    output::write_atomic(&dir.join("report.html"), report_html(summary, &figs).as_bytes())?;
    Ok(())
}

fn runs_csv(r: &EvalResults) -> String {
    let mut s =
        String::from("strategy,run,mean_cost,mean_gamma_deg,mean_rho1,mean_rho2,over_threshold,max_cost\n");
    for st in &r.strategies {
        for x in &st.runs {
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{},{}",
                st.name,
                x.run,
                x.mean_cost,
                x.mean_gamma.to_degrees(),
                x.mean_rho[0],
                x.mean_rho[1],
                x.over_threshold,
                x.max_cost
            );
        }
    }
    s
}

/// `step` counts transitions: the cost after step `step` (warm-up steps omitted).
fn steps_csv(r: &EvalResults) -> String {
    let mut s = String::from("strategy,run,step,cost,rho1,rho2,gamma_deg\n");
    for st in &r.strategies {
        let Some(steps) = &st.steps else { continue };
        for (x, recs) in st.runs.iter().zip(steps) {
            for (k, p) in recs.iter().enumerate() {
                let _ = writeln!(
                    s,
                    "{},{},{},{},{},{},{}",
                    st.name,
                    x.run,
                    r.plan.warmup + 1 + k,
                    p.cost,
                    p.rho[0],
                    p.rho[1],
                    p.gamma.to_degrees()
                );
            }
        }
    }
    s
}

fn transient_csv(r: &EvalResults) -> String {
    let mut s = String::from("strategy,run,step,cost\n");
    for st in &r.strategies {
        let Some(rows) = &st.transient_costs else { continue };
        for (i, row) in rows.iter().enumerate() {
            for (k, c) in row.iter().enumerate() {
                let _ = writeln!(s, "{},{},{},{}", st.name, i, k + 1, c);
            }
        }
    }
    s
}

const HEADER: [&str; 11] = [
    "strategy",
    "runs",
    "mean g [m^2]",
    "std [m^2]",
    "SE [m^2]",
    "p50 step [m^2]",
    "p98 step [m^2]",
    "P(g > thr)",
    "mean gamma [deg]",
    "mean rho1 [m]",
    "mean rho2 [m]",
];

fn rows(s: &Summary) -> Vec<[String; 11]> {
    s.strategies
        .iter()
        .map(|x| {
            [
                x.name.clone(),
                x.runs.to_string(),
                format!("{:.2}", x.mean),
                format!("{:.2}", x.std),
                format!("{:.2}", x.se),
                format!("{:.1}", x.p50_step),
                format!("{:.1}", x.p98_step),
                format!("{:.4}", x.over_threshold_freq),
                format!("{:.1}", x.mean_gamma_deg),
                format!("{:.1}", x.mean_rho1),
                format!("{:.1}", x.mean_rho2),
            ]
        })
        .collect()
}

fn table_text(s: &Summary) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:<28} {:>6} {:>10} {:>8} {:>7} {:>9} {:>9} {:>9}",
        "strategy", "runs", "mean", "std", "se", "p50", "p98", "P(>thr)"
    );
    for x in &s.strategies {
        let _ = writeln!(
            out,
            "{:<28} {:>6} {:>10.2} {:>8.2} {:>7.2} {:>9.1} {:>9.1} {:>9.4}",
            x.name, x.runs, x.mean, x.std, x.se, x.p50_step, x.p98_step, x.over_threshold_freq
        );
    }
    for d in &s.paired {
        let _ = writeln!(
            out,
            "{} - {}: {:.2} +- {:.2} m^2 (paired SE)",
            d.reference, d.baseline, d.mean, d.se
        );
    }
    if let Some(r) = &s.reference {
        let _ = writeln!(out, "decoupled reference (best uncoordinated): {r}");
        let ref_mean = s
            .strategies
            .iter()
            .find(|x| &x.name == r)
            .map_or(f64::NAN, |x| x.mean);
        for d in &s.vs_reference {
            let _ = writeln!(
                out,
                "  {} - {}: {:.2} +- {:.2} m^2 ({:+.1}%)",
                d.reference,
                d.baseline,
                d.mean,
                d.se,
                100.0 * d.mean / ref_mean
            );
        }
    }
    out
}

fn settings_line(s: &Summary) -> String {
    let p = &s.plan;
    format!(
        "{} steady-state runs of {} steps (Ts = {} s; the first {} dropped), {} transient runs of {} steps, seed {}, threshold {} m^2; common random numbers across strategies.",
        p.runs, p.steps, p.ts, p.warmup, p.transient_runs, p.transient_steps, p.seed, p.cost_threshold
    )
}

fn report_md(s: &Summary, figs: &[Figure]) -> String {
    let mut o = String::from("# Evaluation report\n\n");
    for (k, v) in &s.labels {
        let _ = writeln!(o, "- {k}: `{v}`");
    }
    let _ = writeln!(o, "\n{}\n", settings_line(s));
    let _ = writeln!(o, "| {} |", HEADER.join(" | "));
    let _ = writeln!(o, "|{}", "---|".repeat(HEADER.len()));
    for r in rows(s) {
        let _ = writeln!(o, "| {} |", r.join(" | "));
    }
    let _ = writeln!(
        o,
        "\nThreshold: {} m^2. Per-step quantiles from a log histogram (0.1% bins).\n",
        s.plan.cost_threshold
    );
    if !s.paired.is_empty() {
        let _ = writeln!(
            o,
            "Paired differences of the time-averaged cost (same run index):\n"
        );
        let _ = writeln!(
            o,
            "| difference | mean [m^2] | SE [m^2] | runs |\n|---|---|---|---|"
        );
        // Against the first strategy, then against the decoupled reference.
        for d in s.paired.iter().chain(&s.vs_reference) {
            let _ = writeln!(
                o,
                "| {} - {} | {:.2} | {:.2} | {} |",
                d.reference, d.baseline, d.mean, d.se, d.runs
            );
        }
    }
    o.push_str("\n## Figures\n\n");
    for f in figs {
        let name = |p: &Path| {
            p.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        };
        let _ = writeln!(
            o,
            "![{}]({})\n\n{} ([SVG]({}))\n",
            f.stem,
            name(&f.png),
            f.caption,
            name(&f.svg)
        );
    }
    o
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn report_html(s: &Summary, figs: &[Figure]) -> String {
    let mut o = String::from(
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>Tandem evaluation</title>\n<style>body{font-family:sans-serif;max-width:1450px;margin:2em auto;padding:0 1em}table{border-collapse:collapse}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}td:first-child,th:first-child{text-align:left}figure{margin:2em 0}svg{max-width:100%;height:auto}</style></head><body>\n<h1>Evaluation report</h1>\n<ul>\n",
    );
    for (k, v) in &s.labels {
        let _ = writeln!(o, "<li>{}: <code>{}</code></li>", esc(k), esc(v));
    }
    let _ = writeln!(o, "</ul>\n<p>{}</p>\n<table><tr>", esc(&settings_line(s)));
    for h in HEADER {
        let _ = write!(o, "<th>{}</th>", esc(h));
    }
    o.push_str("</tr>\n");
    for r in rows(s) {
        o.push_str("<tr>");
        for c in r {
            let _ = write!(o, "<td>{}</td>", esc(&c));
        }
        o.push_str("</tr>\n");
    }
    o.push_str("</table>\n");
    if !s.paired.is_empty() {
        o.push_str("<h2>Paired differences (same run index)</h2>\n<table><tr><th>difference</th><th>mean [m^2]</th><th>SE [m^2]</th><th>runs</th></tr>\n");
        for d in s.paired.iter().chain(&s.vs_reference) {
            let _ = writeln!(
                o,
                "<tr><td>{} - {}</td><td>{:.2}</td><td>{:.2}</td><td>{}</td></tr>",
                esc(&d.reference),
                esc(&d.baseline),
                d.mean,
                d.se,
                d.runs
            );
        }
        o.push_str("</table>\n");
    }
    o.push_str("<h2>Figures</h2>\n");
    for f in figs {
        // Inline SVG: the report stays one self-contained file.
        let svg = match f.svg_text.find("<svg") {
            Some(i) => &f.svg_text[i..],
            None => f.svg_text.as_str(),
        };
        let _ = writeln!(
            o,
            "<figure id=\"{}\">\n{svg}\n<figcaption>{}</figcaption></figure>",
            f.stem,
            esc(&f.caption)
        );
    }
    o.push_str("</body></html>\n");
    o
}
