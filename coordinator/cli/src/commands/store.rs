//! `tandem store verify`: reads back the newest intact manifest of each job
//! and every object it names (by recorded size and content hash), and
//! reports the damaged manifests above it, so damage is found before a
//! resume or a deployment trips over it. A job with no manifest at all (a
//! start refused or stopped before its first commit) is reported as never
//! started, not as damage.

use anyhow::{bail, Result};
use tandem::store::PolicyStore;
use tandem_coordinator::job::check_objects;

pub fn verify(jobs: &[String], location: &str) -> Result<()> {
    let store = PolicyStore::open_existing(location)?;
    let rt = super::runtime()?;
    let listed = rt.block_on(store.jobs())?;
    let jobs = if jobs.is_empty() {
        listed.clone()
    } else {
        jobs.to_vec()
    };
    let mut damaged = 0usize;
    for job in &jobs {
        let found = match rt.block_on(store.latest_intact(job)) {
            Ok(l) => l,
            Err(e) => {
                outln!("job {job}: DAMAGED {e}");
                damaged += 1;
                continue;
            }
        };
        let mut bad: Vec<String> = found
            .damaged
            .iter()
            .map(|(_, e)| format!("manifest: {e}"))
            .collect();
        let Some(m) = found.manifest else {
            if bad.is_empty() {
                if listed.contains(job) {
                    outln!("job {job}: never started (no manifest: a start refused or stopped before its first commit; nothing to repair)");
                } else {
                    outln!("job {job}: not found");
                    damaged += 1;
                }
            } else {
                damaged += 1;
                outln!("job {job}: DAMAGED: no intact manifest");
                for b in &bad {
                    outln!("  {b}");
                }
            }
            continue;
        };
        let checked = rt.block_on(check_objects(&store, &m));
        bad.extend(checked.bad.iter().map(|f| format!("{}: {}", f.what, f.error)));
        let state = if m.policy_digest.is_some() {
            "complete"
        } else {
            "in progress"
        };
        if bad.is_empty() {
            outln!(
                "job {job}: ok ({} job, {state}, manifest {}, {} objects verified)",
                m.kind,
                m.version,
                checked.objects
            );
        } else {
            damaged += 1;
            outln!(
                "job {job}: DAMAGED ({} job, {state}, manifest {} intact): {} damaged of {} objects and {} manifests above it",
                m.kind,
                m.version,
                checked.bad.len(),
                checked.objects,
                found.damaged.len()
            );
            for b in &bad {
                outln!("  {b}");
            }
        }
    }
    if damaged > 0 {
        bail!(
            "{damaged} of {} jobs damaged. `tandem train --resume --job JOB` with the job's own config repairs them: damaged steps, step tables and the policy are trained again bit for bit (same digest), damaged config or roll-library blobs are rewritten from the inputs, and damaged manifests are skipped (the job continues from the newest intact one)",
            jobs.len()
        );
    }
    Ok(())
}
