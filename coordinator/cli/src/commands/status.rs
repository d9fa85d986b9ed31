//! `tandem status --coordinator URL`: one look at a running job.

use crate::cli::StatusArgs;
use anyhow::{anyhow, Context, Result};
use tandem_proto::pb;

pub fn run(args: &StatusArgs) -> Result<()> {
    tandem_proto::install_crypto();
    let token = std::env::var(tandem_proto::TOKEN_ENV)
        .context("TANDEM_TOKEN is not set: status needs the job's token")?;
    let rt = super::runtime()?;
    let s = rt.block_on(async {
        let ca = match &args.ca_cert {
            Some(p) => Some(
                tandem::num::bounded::read(p, tandem_proto::MAX_PEM_BYTES)
                    .with_context(|| format!("--ca-cert {}", p.display()))?,
            ),
            None => None,
        };
        let mut c = tandem_proto::connect(&args.coordinator, ca.as_deref(), &token).await?;
        let r = c.status(pb::StatusRequest {}).await.map_err(|s| {
            // The message may be just "transport error": the cause is in
            // the source chain.
            let mut text = s.message().to_string();
            let mut src = std::error::Error::source(&s);
            while let Some(e) = src {
                text.push_str(&format!(": {e}"));
                src = e.source();
            }
            if tandem_proto::not_grpc(&text) {
                anyhow!("{}", tandem_proto::not_grpc_message(&args.coordinator, &text))
            } else {
                anyhow!("status: {text}")
            }
        })?;
        Ok::<_, anyhow::Error>(r.into_inner())
    })?;
    if args.json {
        outln!("{}", status_json(&s));
        return Ok(());
    }
    out!("{}", render(&s));
    Ok(())
}

/// The human-readable report.
pub fn render(s: &pb::StatusReply) -> String {
    let mut o = String::new();
    o.push_str(&format!("job {}: {}\n", s.job, s.state));
    if !s.kind.is_empty() {
        o.push_str(&format!("kind {}\n", s.kind));
    }
    if !s.policy_digest.is_empty() {
        o.push_str(&format!("digest {}\n", s.policy_digest));
    }
    if !s.error.is_empty() {
        o.push_str(&format!("error {}\n", s.error));
    }
    o.push_str(&format!(
        "steps {}/{} committed; step {}: tasks {} done, {} leased, {} pending of {}; retries {}\n",
        s.steps_done,
        s.horizon,
        s.step,
        s.tasks_done,
        s.tasks_leased,
        s.tasks_pending,
        s.step_tasks,
        s.retries
    ));
    let eta = if s.eta_s >= 0.0 {
        format!("{:.0} s", s.eta_s)
    } else {
        "unknown".into()
    };
    let unit = if s.kind == "uncoordinated" {
        "lookups"
    } else {
        "transitions"
    };
    o.push_str(&format!(
        "throughput {:.3e} {unit}/s, ETA {eta}\n",
        s.transitions_per_s
    ));
    o.push_str(&format!("workers {}\n", s.workers.len()));
    if s.no_workers_s > 0 {
        o.push_str(&format!("no live workers for {} s\n", s.no_workers_s));
    }
    for w in &s.workers {
        o.push_str(&format!(
            "  #{} {} threads {} leases {} tasks done {} seen {} ms ago\n",
            w.worker_id, w.name, w.threads, w.leases, w.tasks_done, w.last_seen_ms_ago
        ));
    }
    o
}

fn status_json(s: &pb::StatusReply) -> String {
    let workers: Vec<serde_json::Value> = s
        .workers
        .iter()
        .map(|w| {
            serde_json::json!({
                "worker_id": w.worker_id, "name": w.name, "threads": w.threads,
                "leases": w.leases, "tasks_done": w.tasks_done, "last_seen_ms_ago": w.last_seen_ms_ago,
            })
        })
        .collect();
    serde_json::json!({
        "job": s.job, "kind": s.kind, "state": s.state, "horizon": s.horizon, "step": s.step,
        "steps_done": s.steps_done, "step_tasks": s.step_tasks, "tasks_done": s.tasks_done,
        "tasks_leased": s.tasks_leased, "tasks_pending": s.tasks_pending,
        "transitions_per_s": s.transitions_per_s, "eta_s": s.eta_s,
        "policy_digest": s.policy_digest, "error": s.error, "retries": s.retries,
        "no_workers_s": s.no_workers_s,
        "workers": workers,
    })
    .to_string()
}
