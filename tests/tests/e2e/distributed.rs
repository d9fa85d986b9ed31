//! The distributed job with real processes: the policy digest is the
//! single-process library's for 1, 2 or 3 workers and after every fault
//! (worker killed, retryable error, hang, late join, all workers dead,
//! coordinator killed and resumed), and bad peers are refused.

use std::time::Duration;
use tandem_e2e::*;
use tandem_proto::pb;

fn setup(seed: u64) -> Setup {
    Setup::new(&tiny_config(seed), reference_digest)
}

fn train_args<'a>(s: &'a Setup, job: &'a str) -> Vec<&'a str> {
    vec!["--config", &s.config, "--store", &s.store, "--job", job]
}

/// Tasks done so far over the whole job (committed steps count fully).
fn progressed(st: &pb::StatusReply, tasks: u64) -> bool {
    st.steps_done > 0 || st.tasks_done >= tasks
}

#[test]
fn digest_is_the_same_on_1_2_and_3_workers() {
    let _g = serial();
    let s = setup(11);
    for n in 1..=3 {
        let job = format!("w{n}");
        let c = Coordinator::start(&train_args(&s, &job), "127.0.0.1:0", &[]);
        let workers: Vec<_> = (0..n).map(|_| WorkerProc::start(&c.url, &[], &[])).collect();
        let (st, digest, log) = c.finish(LONG);
        assert!(st.success(), "{n} workers: {log}");
        assert_eq!(
            digest.as_deref(),
            Some(s.reference.as_str()),
            "{n} workers: {log}"
        );
        for w in workers {
            let (ws, err) = w.wait(Duration::from_secs(30));
            assert!(ws.success(), "worker: {err}");
        }
    }
}

#[test]
fn worker_killed_mid_step() {
    let _g = serial();
    let s = setup(12);
    let c = Coordinator::start(&train_args(&s, "kill"), "127.0.0.1:0", &[]);
    let mut a = WorkerProc::start(&c.url, &[], &[]);
    let _b = WorkerProc::start(&c.url, &[], &[]);
    c.wait_for("progress", LONG, |st| progressed(st, 40) && st.workers.len() == 2);
    a.child.kill().unwrap();
    let (st, digest, log) = c.finish(LONG);
    assert!(st.success(), "{log}");
    assert_eq!(digest.as_deref(), Some(s.reference.as_str()), "{log}");
}

#[test]
fn sigterm_stops_the_coordinator_cleanly_and_resume_finishes() {
    // Orchestrators stop a pod with SIGTERM: the coordinator must exit as
    // on SIGINT (an error naming the interruption, progress checkpointed),
    // not die by the signal, and the job must resume to the same digest.
    let _g = serial();
    let s = setup(19);
    let c = Coordinator::start(&train_args(&s, "term"), "127.0.0.1:0", &[]);
    let port = c.port;
    let _a = WorkerProc::start(&c.url, &[], &[]);
    c.wait_for("progress", LONG, |st| {
        st.steps_done > 0 && st.policy_digest.is_empty()
    });
    c.signal("TERM");
    let (st, _, log) = c.finish(LONG);
    assert_eq!(
        st.code(),
        Some(1),
        "exit by signal instead of a clean shutdown: {st:?}\n{log}"
    );
    assert!(log.contains("interrupted"), "{log}");
    // Logs to a pipe carry no colour escapes.
    assert!(
        !log.contains('\u{1b}'),
        "ANSI escapes in a non-terminal log:\n{log}"
    );
    let mut resume = train_args(&s, "term");
    resume.push("--resume");
    let digest = match Coordinator::start_or_complete(&resume, &format!("127.0.0.1:{port}"), &[]) {
        Started::Listening(c2) => {
            let _b = WorkerProc::start(&c2.url, &[], &[]);
            let (st, digest, log) = c2.finish(LONG);
            assert!(st.success(), "{log}");
            digest
        }
        Started::Complete { digest } => Some(digest),
    };
    assert_eq!(digest.as_deref(), Some(s.reference.as_str()));
}

#[test]
fn retryable_error_once_is_retried() {
    let _g = serial();
    let s = setup(13);
    let c = Coordinator::start(&train_args(&s, "retry"), "127.0.0.1:0", &[]);
    let _a = WorkerProc::start(&c.url, &[("TANDEM_CHAOS", "fail-once")], &[]);
    c.wait_for("the retry", LONG, |st| st.retries >= 1);
    let (st, digest, log) = c.finish(LONG);
    assert!(st.success(), "{log}");
    assert_eq!(digest.as_deref(), Some(s.reference.as_str()), "{log}");
}

#[test]
fn hung_workers_lose_their_leases() {
    let _g = serial();
    let s = setup(14);
    let c = Coordinator::start(&train_args(&s, "hang"), "127.0.0.1:0", &[]);
    // One worker hangs with its first lease (no heartbeats, no result) ...
    let _hung = WorkerProc::start(&c.url, &[("TANDEM_CHAOS", "hang")], &[]);
    c.wait_for("the hung lease", LONG, |st| st.tasks_leased > 0);
    // ... another is frozen mid-step (SIGSTOP) and thawed after its leases
    // were re-leased, so its late results must be ignored.
    let frozen = WorkerProc::start(&c.url, &[], &[]);
    let _ok = WorkerProc::start(&c.url, &[], &[]);
    c.wait_for("progress", LONG, |st| progressed(st, 40));
    frozen.signal("STOP");
    c.wait_for("the frozen worker to be lost", LONG, |st| st.workers.len() == 1);
    frozen.signal("CONT");
    let (st, digest, log) = c.finish(LONG);
    assert!(st.success(), "{log}");
    assert_eq!(digest.as_deref(), Some(s.reference.as_str()), "{log}");
    assert!(log.contains("leases expired"), "{log}");
}

#[test]
fn late_worker_and_all_workers_dying() {
    let _g = serial();
    let s = setup(15);
    let c = Coordinator::start(&train_args(&s, "late"), "127.0.0.1:0", &[]);
    let mut a = WorkerProc::start(&c.url, &[], &[]);
    // Not a lingering finished job: the kill must land while tasks remain.
    c.wait_for("progress", LONG, |st| {
        st.policy_digest.is_empty() && progressed(st, 40)
    });
    // The only worker dies: the job waits and keeps its progress. (Killing
    // it before any second worker joins keeps the scenario from racing the
    // job's end on a slow machine.)
    a.child.kill().unwrap();
    c.wait_for("no workers", LONG, |st| st.workers.is_empty());
    let before = c.status().unwrap();
    std::thread::sleep(Duration::from_secs(2));
    let after = c.status().unwrap();
    assert_eq!(after.state, "waiting for workers");
    assert_eq!(
        (after.steps_done, after.tasks_done),
        (before.steps_done, before.tasks_done)
    );
    // Two workers join late and the job finishes.
    let _b = WorkerProc::start(&c.url, &[], &[]);
    let _c = WorkerProc::start(&c.url, &[], &[]);
    let (st, digest, log) = c.finish(LONG);
    assert!(st.success(), "{log}");
    assert_eq!(digest.as_deref(), Some(s.reference.as_str()), "{log}");
}

#[test]
fn coordinator_killed_mid_step_then_resumed() {
    let _g = serial();
    let s = setup(16);
    coordinator_crash_resumes(
        &s,
        |job| train_args(&s, job).into_iter().map(String::from).collect(),
        |st| st.steps_done >= 1 && st.tasks_done >= 40,
    );
}

#[test]
fn bad_peers_are_refused() {
    let _g = serial();
    let s = setup(17);
    let c = Coordinator::start(&train_args(&s, "bad"), "127.0.0.1:0", &[]);
    // A worker with the wrong token is refused and exits non-zero.
    let w = WorkerProc::start(&c.url, &[("TANDEM_TOKEN", "not-the-token")], &[]);
    let (st, err) = w.wait(Duration::from_secs(30));
    assert!(!st.success());
    assert!(err.contains("refused") && err.contains("token"), "{err}");

    runtime().block_on(async {
        let mut wrong = client(&c.url, "nope").await;
        let e = wrong.status(pb::StatusRequest {}).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);

        let mut cl = client(&c.url, TOKEN).await;
        let reg = |name: &str| pb::RegisterRequest {
            protocol_version: tandem_proto::PROTOCOL_VERSION,
            name: name.into(),
            threads: 1,
        };
        let bad_version = cl
            .register(pb::RegisterRequest {
                protocol_version: 999,
                ..reg("old")
            })
            .await
            .unwrap_err();
        assert_eq!(bad_version.code(), tonic::Code::FailedPrecondition);
        let a = cl.register(reg("a")).await.unwrap().into_inner().worker_id;
        let b = cl.register(reg("b")).await.unwrap().into_inner().worker_id;
        let lease = lease_granted(&mut cl, a, 2).await;
        let task = lease.tasks[0];
        let Some(pb::task::Id::Key(task_key)) = task.id else {
            panic!("a coordinated job leases cell tasks: {task:?}");
        };
        let fit = |n: usize, x: f64| pb::CellFit {
            key: Some(task_key),
            attempt: task.attempt,
            coefficients: vec![x; n],
            r2: 0.5,
            nnz: 3,
            resid_sd: 1.0,
            iterations: 1,
        };
        let submit = |worker_id, lease_id, fits| pb::SubmitRequest {
            worker_id,
            lease_id,
            fits,
            failures: vec![],
            release: false,
            chunks: vec![],
        };
        // Another worker's lease.
        let e = cl
            .submit(submit(b, lease.lease_id, vec![fit(36, 0.0)]))
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::PermissionDenied, "{e:?}");
        // A lease nobody holds: stale, ignored.
        let r = cl
            .submit(submit(b, 987_654, vec![fit(36, 0.0)]))
            .await
            .unwrap()
            .into_inner();
        assert_eq!((r.accepted, r.ignored), (0, 1));
        // Malformed: wrong dimension, then a non-finite coefficient.
        let e = cl
            .submit(submit(a, lease.lease_id, vec![fit(35, 0.0)]))
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("35 coefficients"), "{}", e.message());
        let e = cl
            .submit(submit(a, lease.lease_id, vec![fit(36, f64::NAN)]))
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("non-finite"), "{}", e.message());
        // An unknown worker.
        let e = cl
            .lease(pb::LeaseRequest {
                worker_id: 424_242,
                max_tasks: 1,
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::NotFound);
    });
    // The job still finishes right with an honest worker, and one that
    // sends a malformed result once.
    let _w1 = WorkerProc::start(&c.url, &[("TANDEM_CHAOS", "malformed")], &[]);
    let _w2 = WorkerProc::start(&c.url, &[], &[]);
    let (st, digest, log) = c.finish(LONG);
    assert!(st.success(), "{log}");
    assert!(log.contains("malformed result rejected"), "{log}");
    assert_eq!(digest.as_deref(), Some(s.reference.as_str()), "{log}");
}

/// TLS on the coordinator: a worker that trusts the CA trains the job; a
/// plain-http client gets nothing. The certificates are made here with the
/// system `openssl` (a CA and a server certificate for 127.0.0.1).
#[test]
fn tls_coordinator_with_a_trusted_certificate() {
    let _g = serial();
    let s = setup(18);
    let dir = tempfile::tempdir().unwrap();
    let (cert, key, ca) = tls_files(dir.path());
    let mut args = train_args(&s, "tls");
    args.extend(["--tls-cert", cert.as_str(), "--tls-key", key.as_str()]);
    let c = Coordinator::start(&args, "127.0.0.1:0", &[]);
    assert!(c.url.starts_with("https://"), "{}", c.url);
    // A plain-http client gets nothing.
    assert!(status(&c.url.replace("https://", "http://")).is_none());
    let _w = WorkerProc::start(&c.url, &[], &["--ca-cert", ca.as_str()]);
    let (st, digest, log) = c.finish(LONG);
    assert!(st.success(), "{log}");
    assert_eq!(digest.as_deref(), Some(s.reference.as_str()), "{log}");
}
