//! What a manifest names, read back: every blob it names (inputs, steps,
//! an uncoordinated step's value tables, checkpoints, the policy), each by
//! its recorded size and content hash. `tandem store verify` reports the
//! findings; [`open_job`](super::open_job) repairs a complete job whose
//! objects are damaged instead of calling it done.

use anyhow::Result;
use tandem::store::{JobKind, Manifest, PolicyStore};
use tandem::uncoordinated::StepTables;

/// One object of a job that did not read back.
#[derive(Debug)]
pub struct Finding {
    /// What the object is for the job ("step 0", "policy", ...).
    pub what: String,
    pub hex: String,
    pub error: String,
    /// Damage a resume repairs (corrupt, wrong size, gone), not an
    /// unreachable store.
    pub damage: bool,
}

/// What [`check_objects`] read.
#[derive(Debug, Default)]
pub struct Checked {
    /// Objects read (or tried).
    pub objects: usize,
    pub bad: Vec<Finding>,
}

/// Reads back every blob `m` names, and for an uncoordinated job the value
/// tables its steps name.
pub async fn check_objects(store: &PolicyStore, m: &Manifest) -> Checked {
    let mut todo: Vec<(String, String)> = vec![
        ("config".into(), m.config_blob.clone()),
        ("roll library".into(), m.roll_library_blob.clone()),
    ];
    todo.extend(m.steps.iter().map(|(k, h)| (format!("step {k}"), h.clone())));
    if let Some(p) = &m.in_progress {
        todo.extend(
            p.checkpoints
                .iter()
                .enumerate()
                .map(|(i, h)| (format!("step {} checkpoint {i}", p.k), h.clone())),
        );
    }
    if let Some(h) = &m.policy_blob {
        todo.push(("policy".into(), h.clone()));
    }
    let mut out = Checked::default();
    let mut i = 0;
    while i < todo.len() {
        let (what, hex) = todo[i].clone();
        i += 1;
        out.objects += 1;
        let finding = |error: String, damage: bool| Finding {
            what: what.clone(),
            hex: hex.clone(),
            error,
            damage,
        };
        match store.get_blob_sized(&hex, m.size_of(&hex)).await {
            Ok(bytes) => {
                // An uncoordinated step is an index naming its tables.
                let step = what.strip_prefix("step ").and_then(|k| k.parse::<usize>().ok());
                if let (JobKind::Uncoordinated, Some(k)) = (m.kind, step) {
                    match StepTables::from_bytes(&bytes, k) {
                        Ok(t) => todo.extend(
                            t.tables
                                .iter()
                                .enumerate()
                                .map(|(a, h)| (format!("step {k} altitude {a} table"), h.clone())),
                        ),
                        Err(e) => out.bad.push(finding(format!("blob {hex}: {e}"), true)),
                    }
                }
            }
            Err(e) => {
                let damage = e.is_damage();
                out.bad.push(finding(e.to_string(), damage));
            }
        }
    }
    out
}

/// The first finding that is not damage, as the error it is (an
/// unreachable store must not be taken for damage to repair).
pub fn first_failure(c: &Checked) -> Result<()> {
    match c.bad.iter().find(|f| !f.damage) {
        Some(f) => Err(anyhow::anyhow!("{}: {}", f.what, f.error)),
        None => Ok(()),
    }
}
