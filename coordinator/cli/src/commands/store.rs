//! `tandem store verify`: reads back every object the newest manifest of
//! each job names and checks its content hash, so damage is found before a
//! resume or a deployment trips over it.

use anyhow::{bail, Result};
use tandem::store::{JobKind, Manifest, PolicyStore};
use tandem::uncoordinated::StepTables;

/// One object a manifest names, and what it is for the job.
struct Named {
    what: String,
    hex: String,
}

fn named(m: &Manifest) -> Vec<Named> {
    let n = |what: String, hex: &str| Named {
        what,
        hex: hex.to_string(),
    };
    let mut out = vec![
        n("config".into(), &m.config_blob),
        n("roll library".into(), &m.roll_library_blob),
    ];
    out.extend(m.steps.iter().map(|(k, h)| n(format!("step {k}"), h)));
    if let Some(p) = &m.in_progress {
        out.extend(
            p.checkpoints
                .iter()
                .enumerate()
                .map(|(i, h)| n(format!("step {} checkpoint {i}", p.k), h)),
        );
    }
    if let Some(h) = &m.policy_blob {
        out.push(n("policy".into(), h));
    }
    out
}

pub fn verify(jobs: &[String], location: &str) -> Result<()> {
    let store = PolicyStore::open_existing(location)?;
    let rt = super::runtime()?;
    let jobs = if jobs.is_empty() {
        rt.block_on(store.jobs())?
    } else {
        jobs.to_vec()
    };
    let mut damaged = 0usize;
    for job in &jobs {
        let m = match rt.block_on(store.latest(job)) {
            Ok(Some(m)) => m,
            Ok(None) => {
                println!("job {job}: not found");
                damaged += 1;
                continue;
            }
            Err(e) => {
                println!("job {job}: DAMAGED {e}");
                damaged += 1;
                continue;
            }
        };
        let mut objects = named(&m);
        let mut bad = Vec::new();
        let mut i = 0;
        while i < objects.len() {
            let o = &objects[i];
            match rt.block_on(store.get_blob(&o.hex)) {
                Ok(bytes) => {
                    // An uncoordinated step is an index naming its tables.
                    if m.kind == JobKind::Uncoordinated {
                        if let Some(k) = o.what.strip_prefix("step ").and_then(|k| k.parse::<usize>().ok()) {
                            match StepTables::from_bytes(&bytes, k) {
                                Ok(t) => objects.extend(t.tables.iter().enumerate().map(|(a, h)| Named {
                                    what: format!("step {k} altitude {a} table"),
                                    hex: h.clone(),
                                })),
                                Err(e) => bad.push(format!("{} (blob {}): {e}", o.what, o.hex)),
                            }
                        }
                    }
                }
                Err(e) => bad.push(format!("{}: {e}", o.what)),
            }
            i += 1;
        }
        let state = if m.policy_digest.is_some() {
            "complete"
        } else {
            "in progress"
        };
        if bad.is_empty() {
            println!(
                "job {job}: ok ({} job, {state}, manifest {}, {} objects verified)",
                m.kind,
                m.version,
                objects.len()
            );
        } else {
            damaged += 1;
            println!(
                "job {job}: DAMAGED ({} job, {state}, manifest {}): {} of {} objects",
                m.kind,
                m.version,
                bad.len(),
                objects.len()
            );
            for b in &bad {
                println!("  {b}");
            }
        }
    }
    if damaged > 0 {
        bail!(
            "{damaged} of {} jobs damaged. `tandem train --resume --job JOB` with the job's own config repairs them: damaged steps and the policy are trained again bit for bit (same digest), and damaged config or roll-library blobs are rewritten from the inputs",
            jobs.len()
        );
    }
    Ok(())
}
