//! The uncoordinated baseline (SPEC 7) as a distributed job with real
//! processes: `tandem train --baseline uncoordinated --workers 0` with
//! `tandem-worker`s gives the policy digest of the library's in-process
//! `solve`, also after the coordinator is SIGKILLed and resumed, and a
//! malformed chunk result is refused.

use std::time::Duration;
use tandem_e2e::*;
use tandem_proto::pb;

fn setup(seed: u64) -> Setup {
    Setup::new(&tiny_uncoordinated_config(seed), reference_uncoordinated_digest)
}

fn train_args<'a>(s: &'a Setup, job: &'a str) -> Vec<&'a str> {
    vec![
        "--baseline",
        "uncoordinated",
        "--config",
        &s.config,
        "--store",
        &s.store,
        "--job",
        job,
    ]
}

#[test]
fn uncoordinated_digest_on_2_workers_is_the_in_process_solve() {
    let _g = serial();
    let s = setup(21);
    let c = Coordinator::start(&train_args(&s, "u2"), "127.0.0.1:0", &[]);
    let workers: Vec<_> = (0..2).map(|_| WorkerProc::start(&c.url, &[], &[])).collect();
    let (st, digest, log) = c.finish(LONG);
    assert!(st.success(), "{log}");
    assert_eq!(digest.as_deref(), Some(s.reference.as_str()), "{log}");
    for w in workers {
        let (ws, err) = w.wait(Duration::from_secs(30));
        assert!(ws.success(), "worker: {err}");
    }
    // The store holds it as an uncoordinated job; the coordinated commands
    // that cannot use it say so, and a coordinated train of the same name
    // is refused naming the kind.
    let out = std::process::Command::new(tandem_bin())
        .args(["policy", "list", "--store", &s.store])
        .output()
        .unwrap();
    let list = String::from_utf8_lossy(&out.stdout);
    assert!(list.contains("u2 ") && list.contains("uncoordinated"), "{list}");
    let out = std::process::Command::new(tandem_bin())
        .args(["policy", "show", "u2", "--store", &s.store])
        .output()
        .unwrap();
    let show = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && show.contains(&s.reference), "{show}");
    let out = std::process::Command::new(tandem_bin())
        .args([
            "train", "--config", &s.config, "--store", &s.store, "--job", "u2", "--quiet",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("uncoordinated job"),
        "{err}"
    );
}

#[test]
fn uncoordinated_coordinator_killed_mid_step_then_resumed() {
    let _g = serial();
    let s = setup(22);
    coordinator_crash_resumes(
        &s,
        |job| train_args(&s, job).into_iter().map(String::from).collect(),
        |st| st.kind == "uncoordinated" && st.steps_done >= 1 && st.tasks_done >= 8,
    );
}

#[test]
fn malformed_chunk_results_are_rejected() {
    let _g = serial();
    let s = setup(23);
    let c = Coordinator::start(&train_args(&s, "ubad"), "127.0.0.1:0", &[]);
    runtime().block_on(async {
        let mut cl = client(&c.url, TOKEN).await;
        let reg = cl
            .register(pb::RegisterRequest {
                protocol_version: tandem_proto::PROTOCOL_VERSION,
                name: "raw".into(),
                threads: 1,
            })
            .await
            .unwrap()
            .into_inner();
        let inputs = reg.inputs.unwrap();
        assert_eq!(inputs.kind, pb::JobKind::Uncoordinated as i32);
        let w = reg.worker_id;
        let lease = lease_granted(&mut cl, w, 2).await;
        let task = lease.tasks[0];
        let Some(pb::task::Id::Chunk(task_chunk)) = task.id else {
            panic!("an uncoordinated job leases grid chunks: {task:?}");
        };
        // The first step is k = K-1: V_K is computed, no table is named.
        assert!(lease.next_tables.is_empty());
        let chunk = |values: usize, actions: usize, v: f32| pb::ChunkResult {
            key: Some(task_chunk),
            attempt: task.attempt,
            values: (0..values).flat_map(|_| v.to_le_bytes()).collect(),
            actions: vec![1; actions],
        };
        let submit = |chunks| pb::SubmitRequest {
            worker_id: w,
            lease_id: lease.lease_id,
            chunks,
            ..Default::default()
        };
        // Wrong length.
        let e = cl.submit(submit(vec![chunk(3, 3, 1.0)])).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("values and"), "{}", e.message());
        // The lease was voided (its tasks are leased again); a cell fit in
        // an uncoordinated job is malformed too.
        let lease2 = lease_granted(&mut cl, w, 1).await;
        let e = cl
            .submit(pb::SubmitRequest {
                worker_id: w,
                lease_id: lease2.lease_id,
                fits: vec![pb::CellFit::default()],
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("uncoordinated job"), "{}", e.message());
    });
    // A worker that sends one malformed chunk and an honest one finish
    // the job with the reference digest.
    let _w1 = WorkerProc::start(&c.url, &[("TANDEM_CHAOS", "malformed")], &[]);
    let _w2 = WorkerProc::start(&c.url, &[], &[]);
    let (st, digest, log) = c.finish(LONG);
    assert!(st.success(), "{log}");
    assert!(log.contains("malformed result rejected"), "{log}");
    assert_eq!(digest.as_deref(), Some(s.reference.as_str()), "{log}");
}
