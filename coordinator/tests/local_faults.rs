//! A local worker that dies fails the job with the worker's error instead
//! of leaving the coordinator waiting forever (issue 11).

use std::sync::Arc;
use std::time::Duration;
use tandem::store::PolicyStore;
use tandem::training::TrainingContext;
use tandem::RollLibrary;
use tandem_coordinator::job::{open_job, Job, JobOptions, Model, StartMode};
use tandem_coordinator::local::{self, ServeOptions};

#[test]
fn a_local_worker_that_dies_fails_the_job() {
    let cfg = tandem_e2e::tiny_config(41);
    let lib = RollLibrary::for_config(&cfg).unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let store = PolicyStore::open("memory://").unwrap();
    let opened = rt
        .block_on(open_job(
            &store,
            "dies",
            &cfg,
            &lib,
            tandem::store::JobKind::Coordinated,
            StartMode::New,
        ))
        .unwrap();
    // Damage the roll library blob after the coordinator opened the job:
    // the worker refuses it (hash mismatch) and stops.
    let hex = opened.manifest.roll_library_blob.clone();
    rt.block_on(store.overwrite_raw(&format!("blobs/sha256/{hex}"), b"trajectory,t\n".to_vec()))
        .unwrap();
    let ctx = TrainingContext::new(&cfg, &lib).unwrap();
    let job = Job::new(
        store.clone(),
        &opened,
        Model::Coordinated(Arc::new(ctx)),
        JobOptions::default(),
    );
    let opts = ServeOptions {
        listen: "127.0.0.1:0".into(),
        token: "t".into(),
        tls: None,
        local_workers: 1,
        threads: 1,
    };
    let run = local::run(Arc::clone(&job), opened.manifest, opts, |_| {});
    let result = rt
        .block_on(async { tokio::time::timeout(Duration::from_secs(120), run).await })
        .expect("the job must end when its only worker dies, not wait");
    let e = format!("{:#}", result.unwrap_err());
    assert!(
        e.contains("local worker local-0 stopped") && e.contains("corrupt"),
        "{e}"
    );
    // Remote workers asking now are told the job is over.
    assert!(job.status().state == "failed", "{:?}", job.status());
}
