//! The job lease: one coordinator per job at a time, found out when the
//! job is opened, not when the second coordinator's first commit loses
//! the manifest race after computing a whole step.
//!
//! ```text
//! jobs/<job>/lease/<20-digit n>.json   {"owner", "host", "pid", "expires_unix_ms"}
//! ```
//!
//! Taking the lease creates generation `n + 1` with `PutMode::Create`
//! over the newest generation `n`, which must be expired, released or
//! provably dead (see [`JobLease::acquire`]); of two racers one create
//! wins. The holder renews by rewriting its own generation and checks
//! that no newer one exists, so a coordinator that was paused past its TTL
//! learns it lost the job instead of writing on. The manifest commit
//! (`PutMode::Create` on the version's name) stays the final guard: the
//! lease makes a conflict early and clear, it does not carry correctness.
//! Expiry compares wall clocks, so coordinators on different hosts need
//! clocks within a small fraction of the TTL of each other.

use crate::store::{PolicyStore, StoreError, MAX_SMALL_OBJECT_BYTES};
use serde::{Deserialize, Serialize};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// One generation's record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LeaseRecord {
    /// Unique per process: host, pid and a random nonce.
    pub owner: String,
    pub host: String,
    pub pid: u32,
    /// 0 once released.
    pub expires_unix_ms: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum JobLeaseError {
    #[error("job `{job}` is being run by another coordinator ({owner}); its lease expires in {expires_in_s:.0} s. Stop that coordinator, or if it is dead, retry after the lease expires")]
    Held {
        job: String,
        owner: String,
        expires_in_s: f64,
    },
    #[error("job `{job}`: this coordinator lost its job lease to {owner} (it was not renewed in time); stop and let one coordinator run the job")]
    Lost { job: String, owner: String },
    #[error("job lease object {path} is not a valid lease record: {msg}")]
    Bad { path: String, msg: String },
    #[error(transparent)]
    Store(#[from] StoreError),
}

impl JobLeaseError {
    fn held(job: &str, rec: &LeaseRecord) -> Self {
        JobLeaseError::Held {
            job: job.to_string(),
            owner: rec.owner.clone(),
            expires_in_s: rec.expires_unix_ms.saturating_sub(now_ms()) as f64 / 1e3,
        }
    }
}

/// A held job lease.
#[derive(Debug, Clone)]
pub struct JobLease {
    store: PolicyStore,
    job: String,
    generation: u64,
    record: LeaseRecord,
    ttl: Duration,
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "unknown-host".into())
}

/// Whether process `pid` on this host is gone (absent, or a zombie not
/// yet reaped). Only Linux can tell (`/proc`); elsewhere a holder is
/// presumed alive until its lease expires.
fn pid_is_dead(pid: u32) -> bool {
    if !cfg!(target_os = "linux") || !std::path::Path::new("/proc/self/stat").exists() {
        return false;
    }
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        // The state letter follows the parenthesised command name.
        Ok(stat) => matches!(
            stat.rsplit_once(')')
                .and_then(|(_, r)| r.trim_start().chars().next()),
            Some('Z' | 'X')
        ),
        Err(_) => true,
    }
}

fn prefix(job: &str) -> String {
    format!("jobs/{job}/lease")
}

fn path(job: &str, generation: u64) -> String {
    format!("jobs/{job}/lease/{generation:020}.json")
}

impl JobLease {
    /// Takes the lease of `job` for `ttl`. The newest generation may be
    /// taken over when it is released, expired, or held by a process of
    /// this host that no longer runs (a `kill -9` and an immediate
    /// `--resume`), or by this host's pid (a restarted container, where the
    /// new process has the dead one's pid).
    pub async fn acquire(store: &PolicyStore, job: &str, ttl: Duration) -> Result<JobLease, JobLeaseError> {
        let host = hostname();
        let pid = std::process::id();
        // Unique per process start: the pid alone repeats across hosts and
        // container restarts.
        let nonce = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        let owner = format!("{host}/pid {pid}/{nonce:016x}");
        // A lost create race means another coordinator took it just now:
        // look once more, then report that coordinator.
        for _ in 0..3 {
            let newest = Self::newest(store, job).await?;
            let next = match &newest {
                None => 1,
                Some((g, rec)) => {
                    let now = now_ms();
                    let stale = rec.expires_unix_ms <= now
                        || (rec.host == host && (rec.pid == pid || pid_is_dead(rec.pid)));
                    if !stale {
                        return Err(JobLeaseError::held(job, rec));
                    }
                    g + 1
                }
            };
            let record = LeaseRecord {
                owner: owner.clone(),
                host: host.clone(),
                pid,
                expires_unix_ms: now_ms() + ttl.as_millis() as u64,
            };
            if store.create(&path(job, next), encode(&record)).await? {
                // Older generations only matter to history: drop them.
                for old in Self::generations(store, job).await? {
                    if old < next {
                        store.remove(&path(job, old)).await?;
                    }
                }
                return Ok(JobLease {
                    store: store.clone(),
                    job: job.to_string(),
                    generation: next,
                    record,
                    ttl,
                });
            }
        }
        match Self::newest(store, job).await? {
            Some((_, rec)) => Err(JobLeaseError::held(job, &rec)),
            None => Err(JobLeaseError::Lost {
                job: job.to_string(),
                owner: "nobody (the lease objects vanished)".into(),
            }),
        }
    }

    /// Extends the lease by its TTL; [`JobLeaseError::Lost`] if another
    /// coordinator took the job meanwhile.
    pub async fn renew(&mut self) -> Result<(), JobLeaseError> {
        self.check_newest().await?;
        self.record.expires_unix_ms = now_ms() + self.ttl.as_millis() as u64;
        self.store
            .replace(&path(&self.job, self.generation), encode(&self.record))
            .await?;
        Ok(())
    }

    /// Gives the lease up (a later coordinator takes it at once).
    pub async fn release(mut self) -> Result<(), JobLeaseError> {
        self.check_newest().await?;
        self.record.expires_unix_ms = 0;
        self.store
            .replace(&path(&self.job, self.generation), encode(&self.record))
            .await?;
        Ok(())
    }

    pub fn ttl(&self) -> Duration {
        self.ttl
    }

    pub fn owner(&self) -> &str {
        &self.record.owner
    }

    async fn check_newest(&self) -> Result<(), JobLeaseError> {
        match Self::newest(&self.store, &self.job).await? {
            Some((g, rec)) if g != self.generation || rec.owner != self.record.owner => {
                Err(JobLeaseError::Lost {
                    job: self.job.clone(),
                    owner: rec.owner,
                })
            }
            Some(_) => Ok(()),
            None => Err(JobLeaseError::Lost {
                job: self.job.clone(),
                owner: "nobody (the lease objects vanished)".into(),
            }),
        }
    }

    async fn generations(store: &PolicyStore, job: &str) -> Result<Vec<u64>, JobLeaseError> {
        Ok(store.numbered(&prefix(job)).await?)
    }

    async fn newest(store: &PolicyStore, job: &str) -> Result<Option<(u64, LeaseRecord)>, JobLeaseError> {
        // A generation deleted between the listing and the read was
        // superseded: list again.
        for _ in 0..3 {
            let Some(&g) = Self::generations(store, job).await?.last() else {
                return Ok(None);
            };
            let p = path(job, g);
            if let Some(bytes) = store.get_optional(&p, MAX_SMALL_OBJECT_BYTES).await? {
                let rec: LeaseRecord = serde_json::from_slice(&bytes).map_err(|e| JobLeaseError::Bad {
                    path: p.clone(),
                    msg: e.to_string(),
                })?;
                return Ok(Some((g, rec)));
            }
        }
        Ok(None)
    }
}

fn encode(r: &LeaseRecord) -> Vec<u8> {
    // A struct of strings and integers always serialises.
    serde_json::to_vec(r).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::test_runtime as rt;

    async fn plant(s: &PolicyStore, job: &str, g: u64, rec: &LeaseRecord) {
        s.replace(&path(job, g), encode(rec)).await.unwrap();
    }

    #[test]
    fn one_holder_at_a_time_and_release_hands_over() {
        let s = PolicyStore::open("memory://").unwrap();
        rt().block_on(async {
            let a = JobLease::acquire(&s, "j", Duration::from_secs(60)).await.unwrap();
            // Same process: the pid rule would call it a restart, so plant a
            // live foreign holder to see the refusal.
            let foreign = LeaseRecord {
                owner: "other-host/pid 1/x".into(),
                host: "other-host".into(),
                pid: 1,
                expires_unix_ms: now_ms() + 60_000,
            };
            plant(&s, "j", a.generation + 1, &foreign).await;
            let e = JobLease::acquire(&s, "j", Duration::from_secs(60))
                .await
                .unwrap_err();
            assert!(matches!(e, JobLeaseError::Held { .. }), "{e}");
            assert!(e.to_string().contains("other-host/pid 1/x"), "{e}");
            // The first holder learns it lost the job.
            let mut a2 = a.clone();
            assert!(matches!(a2.renew().await, Err(JobLeaseError::Lost { .. })));
            // Released (expiry 0): taken at once.
            plant(
                &s,
                "j",
                a.generation + 1,
                &LeaseRecord {
                    expires_unix_ms: 0,
                    ..foreign.clone()
                },
            )
            .await;
            let b = JobLease::acquire(&s, "j", Duration::from_secs(60)).await.unwrap();
            assert_eq!(b.generation, a.generation + 2);
            // Old generations are cleaned up.
            assert_eq!(JobLease::generations(&s, "j").await.unwrap(), vec![b.generation]);
            let mut b2 = b.clone();
            b2.renew().await.unwrap();
            b.release().await.unwrap();
        });
    }

    #[test]
    fn expired_and_dead_holders_are_taken_over() {
        let s = PolicyStore::open("memory://").unwrap();
        rt().block_on(async {
            let expired = LeaseRecord {
                owner: "far/pid 7/y".into(),
                host: "far".into(),
                pid: 7,
                expires_unix_ms: now_ms().saturating_sub(1),
            };
            plant(&s, "e", 4, &expired).await;
            assert_eq!(
                JobLease::acquire(&s, "e", Duration::from_secs(5))
                    .await
                    .unwrap()
                    .generation,
                5
            );
            if cfg!(target_os = "linux") {
                // A process of this host that is gone (pids above the
                // kernel's pid_max never exist).
                let dead = LeaseRecord {
                    owner: "here/dead".into(),
                    host: hostname(),
                    pid: u32::MAX - 1,
                    expires_unix_ms: now_ms() + 60_000,
                };
                plant(&s, "d", 1, &dead).await;
                assert!(JobLease::acquire(&s, "d", Duration::from_secs(5)).await.is_ok());
            }
            s.replace(&path("bad", 1), b"{nope".to_vec()).await.unwrap();
            let e = JobLease::acquire(&s, "bad", Duration::from_secs(5))
                .await
                .unwrap_err();
            assert!(
                e.to_string().contains("jobs/bad/lease/00000000000000000001.json"),
                "{e}"
            );
        });
    }
}
