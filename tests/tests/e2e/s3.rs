//! The store on a real S3-compatible server (moto, on loopback): a
//! distributed job trains to the single-process digest, a resume works,
//! manifests race correctly, and a corrupted object is refused by name.

use std::sync::Once;
use std::time::Duration;
use tandem::store::{Manifest, PolicyStore, StoreError, MANIFEST_SCHEMA};
use tandem_e2e::*;

/// This test binary is its own process: setting the AWS variables here
/// (once, before any store opens) touches no other test.
fn s3() -> &'static S3Server {
    static ONCE: Once = Once::new();
    static mut SERVER: Option<S3Server> = None;
    ONCE.call_once(|| {
        let s = S3Server::start();
        for (k, v) in s.env() {
            std::env::set_var(k, v);
        }
        s.create_bucket("tandem-e2e");
        // SAFETY: written once inside call_once, before any reader; only
        // shared references are handed out afterwards.
        unsafe { SERVER = Some(s) };
    });
    // SAFETY: see above; call_once has completed, so the write happened-before.
    unsafe { (*std::ptr::addr_of!(SERVER)).as_ref().expect("server") }
}

fn manifest(job: &str, version: u64, blob: &str) -> Manifest {
    Manifest {
        schema: MANIFEST_SCHEMA,
        job: job.into(),
        version,
        kind: Default::default(),
        config_blob: blob.into(),
        roll_library_blob: blob.into(),
        roll_library_hash: "x".into(),
        steps: Default::default(),
        policy_blob: None,
        policy_digest: None,
        in_progress: None,
        sizes: Default::default(),
    }
}

#[test]
fn racing_writers_exactly_one_wins_on_every_store() {
    let _g = serial();
    let _ = s3();
    let dir = tempfile::tempdir().unwrap();
    let stores = [
        PolicyStore::open("s3://tandem-e2e/race").unwrap(),
        PolicyStore::open(dir.path().to_str().unwrap()).unwrap(),
        PolicyStore::open("memory://").unwrap(),
    ];
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(4)
        .enable_all()
        .build()
        .unwrap();
    for store in stores {
        rt.block_on(async {
            let blob = store.put_blob(b"inputs").await.unwrap();
            for version in 1..=3u64 {
                let tasks: Vec<_> = (0..8)
                    .map(|_| {
                        let (s, m) = (store.clone(), manifest("race", version, &blob));
                        tokio::spawn(async move { s.commit(&m).await })
                    })
                    .collect();
                let mut wins = 0;
                for t in tasks {
                    match t.await.unwrap() {
                        Ok(()) => wins += 1,
                        Err(StoreError::Conflict { .. }) => {}
                        Err(e) => panic!("{}: {e}", store.url()),
                    }
                }
                assert_eq!(wins, 1, "{} version {version}", store.url());
            }
            assert_eq!(store.versions("race").await.unwrap(), vec![1, 2, 3]);
        });
    }
}

#[test]
fn distributed_job_on_s3_matches_and_resumes() {
    let _g = serial();
    let server = s3();
    let env: Vec<(&str, String)> = server.env();
    let env: Vec<(&str, &str)> = env.iter().map(|(k, v)| (*k, v.as_str())).collect();
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(21);
    let config = write_config(dir.path(), &cfg).to_string_lossy().into_owned();
    let reference = reference_digest(&cfg);
    let store = "s3://tandem-e2e/policies";
    let args = ["--config", config.as_str(), "--store", store, "--job", "s3job"];
    let mut c = Coordinator::start(&args, "127.0.0.1:0", &env);
    let port = c.port;
    let _a = WorkerProc::start(&c.url, &env, &[]);
    let _b = WorkerProc::start(&c.url, &env, &[]);
    // A finished job lingers and still answers status; that is not
    // mid-step.
    c.wait_for("mid-step", Duration::from_secs(600), |st| {
        st.policy_digest.is_empty() && st.steps_done >= 1 && st.tasks_done >= 40
    });
    c.kill();
    let mut resume = args.to_vec();
    resume.push("--resume");
    // On a loaded machine the kill may still land after the policy's
    // commit; the resume then reports the job complete, with its digest.
    match Coordinator::start_or_complete(&resume, &format!("127.0.0.1:{port}"), &env) {
        Started::Listening(c2) => {
            let (st, digest, log) = c2.finish(Duration::from_secs(600));
            assert!(st.success(), "{log}");
            assert_eq!(digest.as_deref(), Some(reference.as_str()), "{log}");
        }
        Started::Complete { digest } => assert_eq!(digest, reference),
    }

    // A corrupted object is refused by name, never used.
    let s = PolicyStore::open(store).unwrap();
    let rt = runtime();
    let m = rt.block_on(s.latest("s3job")).unwrap().unwrap();
    let hex = m.policy_blob.clone().unwrap();
    rt.block_on(s.overwrite_raw(&format!("blobs/sha256/{hex}"), b"garbage".to_vec()))
        .unwrap();
    let out = std::process::Command::new(tandem_bin())
        .args(["policy", "show", "s3job", "--store", store])
        .envs(env.iter().copied())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    // Refused on its size (the manifest records it) before its hash.
    assert!(err.contains(&hex) && err.contains("bytes are expected"), "{err}");

    // A resume with a changed config is refused, naming the field.
    let mut changed = cfg.clone();
    changed.regression.lambda = 2.5;
    let changed_path = dir.path().join("changed.toml");
    std::fs::write(&changed_path, changed.to_toml()).unwrap();
    let out = std::process::Command::new(tandem_bin())
        .args([
            "train",
            "--workers",
            "1",
            "--resume",
            "--job",
            "s3job",
            "--store",
            store,
            "--config",
        ])
        .arg(&changed_path)
        .envs(env.iter().copied())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("regression.lambda"), "{err}");
}
