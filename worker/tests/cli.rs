//! `tandem-worker` flags and refusals (this test also makes
//! `cargo test --workspace` build the binary for the end-to-end tests).

use std::process::Command;

fn worker(args: &[&str], token: Option<&str>) -> std::process::Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_tandem-worker"));
    c.args(args);
    match token {
        Some(t) => c.env("TANDEM_TOKEN", t),
        None => c.env_remove("TANDEM_TOKEN"),
    };
    c.output().expect("run tandem-worker")
}

#[test]
fn missing_token_is_an_error() {
    let o = worker(&["--coordinator", "http://127.0.0.1:9"], None);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("TANDEM_TOKEN"), "{e}");
}

#[test]
fn bad_flags_name_the_flag() {
    let o = worker(
        &["--coordinator", "http://127.0.0.1:9", "--threads", "0"],
        Some("t"),
    );
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--threads"));
    let o = worker(&["--coordinator", "not a url"], Some("t"));
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("--coordinator"), "{e}");
}

/// `cargo test` builds this binary with the `test-hooks` feature (the
/// crate's dev-dependency on itself): the end-to-end fault tests need
/// `--chaos` (TANDEM_CHAOS). A release build has no such flag.
#[test]
fn the_test_build_has_the_test_hooks() {
    let o = worker(
        &["--coordinator", "http://127.0.0.1:9", "--chaos", "bogus"],
        Some("t"),
    );
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("unknown chaos mode `bogus`"), "{e}");
    let o = Command::new(env!("CARGO_BIN_EXE_tandem-worker"))
        .args(["--chaos", "none", "--task-delay-ms", "1", "--version"])
        .output()
        .expect("run tandem-worker");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn unreachable_coordinator_gives_up_with_a_clear_error() {
    let o = worker(
        &["--coordinator", "http://127.0.0.1:9", "--give-up-after", "1"],
        Some("t"),
    );
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("unreachable"), "{e}");
}

/// A stand-in coordinator that registers every worker for a job whose
/// inputs live in `store_url`, and answers nothing else.
struct FakeCoordinator {
    store_url: String,
}

#[tonic::async_trait]
impl tandem_proto::pb::coordinator_server::Coordinator for FakeCoordinator {
    async fn register(
        &self,
        _: tonic::Request<tandem_proto::pb::RegisterRequest>,
    ) -> Result<tonic::Response<tandem_proto::pb::RegisterReply>, tonic::Status> {
        Ok(tonic::Response::new(tandem_proto::pb::RegisterReply {
            worker_id: 1,
            inputs: Some(tandem_proto::pb::JobInputs {
                job: "j".into(),
                store_url: self.store_url.clone(),
                config_blob: "ab".repeat(32),
                roll_library_blob: "cd".repeat(32),
                roll_library_hash: "ef".repeat(32),
                kind: 0,
            }),
            heartbeat_interval_ms: 1000,
        }))
    }
    async fn lease(
        &self,
        _: tonic::Request<tandem_proto::pb::LeaseRequest>,
    ) -> Result<tonic::Response<tandem_proto::pb::LeaseReply>, tonic::Status> {
        Err(tonic::Status::unimplemented("fake"))
    }
    async fn heartbeat(
        &self,
        _: tonic::Request<tandem_proto::pb::HeartbeatRequest>,
    ) -> Result<tonic::Response<tandem_proto::pb::HeartbeatReply>, tonic::Status> {
        Err(tonic::Status::unimplemented("fake"))
    }
    async fn submit(
        &self,
        _: tonic::Request<tandem_proto::pb::SubmitRequest>,
    ) -> Result<tonic::Response<tandem_proto::pb::SubmitReply>, tonic::Status> {
        Err(tonic::Status::unimplemented("fake"))
    }
    async fn status(
        &self,
        _: tonic::Request<tandem_proto::pb::StatusRequest>,
    ) -> Result<tonic::Response<tandem_proto::pb::StatusReply>, tonic::Status> {
        Err(tonic::Status::unimplemented("fake"))
    }
}

/// Runs a worker against a [`FakeCoordinator`] naming `store_url`.
fn worker_against_fake(store_url: &str, args: &[&str]) -> std::process::Output {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let svc = tandem_proto::pb::coordinator_server::CoordinatorServer::new(FakeCoordinator {
        store_url: store_url.into(),
    });
    rt.spawn(
        tonic::transport::Server::builder()
            .add_service(svc)
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
    );
    let mut a = vec!["--coordinator", url.as_str(), "--give-up-after", "5"];
    a.extend_from_slice(args);
    worker(&a, Some("t"))
}

#[test]
fn wrong_store_is_one_sentence_naming_the_workers_store() {
    let dir = tempfile::tempdir().unwrap();
    let coord = dir.path().join("coordinator-store");
    let coord = coord.to_str().unwrap();
    let other = dir.path().join("other");
    std::fs::create_dir(&other).unwrap();
    let other = other.to_str().unwrap();
    let missing = dir.path().join("missing");
    let missing = missing.to_str().unwrap();
    let blob = "ab".repeat(32);

    // --store names an existing directory without the job's blobs.
    let o = worker_against_fake(coord, &["--store", other]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr).into_owned();
    let want = format!(
        "error: the worker's --store {other} has no blob {blob} (the job's config): the worker's store is not the coordinator's ({coord})"
    );
    assert_eq!(e.trim_end().lines().last(), Some(want.as_str()), "{e}");

    // --store names no directory at all: refused, and not created.
    let o = worker_against_fake(coord, &["--store", missing]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr).into_owned();
    let last = e.trim_end().lines().last().unwrap_or("").to_string();
    assert!(
        last.starts_with(&format!("error: the worker's --store {missing}: "))
            && last.contains("does not exist"),
        "{e}"
    );
    assert!(
        !std::path::Path::new(missing).exists(),
        "the worker created {missing}"
    );

    // No --store: the coordinator's URL, as this worker opened it.
    let o = worker_against_fake(other, &[]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr).into_owned();
    let last = e.trim_end().lines().last().unwrap_or("").to_string();
    assert!(
        last.starts_with(&format!(
            "error: the coordinator's store {other} has no blob {blob}"
        )) && last.contains("--store"),
        "{e}"
    );
    // One cause, said once.
    assert_eq!(e.matches("No such file").count(), 0, "{e}");
}
