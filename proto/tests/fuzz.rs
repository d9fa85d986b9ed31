//! Fuzzing of the RPC messages a peer sends: prost decoding of arbitrary
//! bytes and of mutated valid encodings, then the conversions to shared
//! types (`to_record`, `to_result`, `TaskId::cell`, `TaskId::chunk`,
//! `job_kind`). Property: no panic; `Ok` or an error naming the field.
//!
//! `PROPTEST_CASES=200000 cargo test -p tandem-proto --test fuzz` runs
//! longer.

use proptest::prelude::*;
use prost::Message;
use std::sync::LazyLock;
use tandem_proto::pb;
use tandem_proto::TaskId;

fn key() -> pb::TaskKey {
    pb::TaskKey {
        k: 2,
        roll_pair: 3,
        slot: 4,
        cell: 5,
    }
}

fn chunk() -> pb::ChunkKey {
    pb::ChunkKey {
        altitude: 1,
        k: 2,
        chunk: 3,
    }
}

static SUBMIT: LazyLock<Vec<u8>> = LazyLock::new(|| {
    pb::SubmitRequest {
        worker_id: 7,
        lease_id: 9,
        fits: vec![pb::CellFit {
            key: Some(key()),
            attempt: 1,
            coefficients: vec![0.5; 36],
            r2: 0.9,
            nnz: 4,
            resid_sd: 1.0,
            iterations: 3,
        }],
        failures: vec![
            pb::TaskFailure {
                id: Some(pb::task_failure::Id::Key(key())),
                attempt: 1,
                kind: 1,
                message: "boom".into(),
            },
            pb::TaskFailure {
                id: Some(pb::task_failure::Id::Chunk(chunk())),
                attempt: 1,
                kind: 1,
                message: "boom".into(),
            },
        ],
        release: false,
        chunks: vec![pb::ChunkResult {
            key: Some(chunk()),
            attempt: 2,
            values: [1.5f32, 2.5, -0.0].iter().flat_map(|v| v.to_le_bytes()).collect(),
            actions: vec![0, 1, 2],
        }],
    }
    .encode_to_vec()
});

static LEASE: LazyLock<Vec<u8>> = LazyLock::new(|| {
    pb::LeaseReply {
        outcome: Some(pb::lease_reply::Outcome::Lease(pb::Lease {
            lease_id: 1,
            ttl_ms: 500,
            k: 1,
            later: vec![pb::LaterStep {
                k: 2,
                blob: "ab".repeat(32),
            }],
            tasks: vec![
                pb::Task {
                    id: Some(pb::task::Id::Key(key())),
                    attempt: 1,
                },
                pb::Task {
                    id: Some(pb::task::Id::Chunk(chunk())),
                    attempt: 1,
                },
            ],
            next_tables: vec![pb::ValueTableRef {
                altitude: 0,
                k: 2,
                blob: "cd".repeat(32),
            }],
        })),
    }
    .encode_to_vec()
});

static REGISTER: LazyLock<Vec<u8>> = LazyLock::new(|| {
    pb::RegisterReply {
        worker_id: 3,
        inputs: Some(pb::JobInputs {
            job: "j".into(),
            store_url: "s3://b/p".into(),
            config_blob: "ab".repeat(32),
            roll_library_blob: "cd".repeat(32),
            roll_library_hash: "ef".repeat(32),
            kind: 1,
        }),
        heartbeat_interval_ms: 1000,
    }
    .encode_to_vec()
});

/// Bytes mutated in place: flips, overwrites, truncation, inserted
/// varints (length fields up to 2^64 - 1).
fn mutated(seed: &'static [u8]) -> impl Strategy<Value = Vec<u8>> {
    let big = prop_oneof![0..300u64, Just(1u64 << 60), Just(u64::MAX), any::<u64>()];
    let op = prop_oneof![
        (any::<usize>(), any::<u8>()).prop_map(|(p, b)| (0u8, p, b as u64)),
        (any::<usize>(), 0..8u64).prop_map(|(p, b)| (1, p, b)),
        any::<usize>().prop_map(|p| (2, p, 0)),
        (any::<usize>(), big).prop_map(|(p, v)| (3, p, v)),
    ];
    prop::collection::vec(op, 1..6).prop_map(move |ops| {
        let mut b = seed.to_vec();
        for (kind, p, v) in ops {
            let n = b.len().max(1);
            let p = (p % n).min(b.len());
            match kind {
                0 if p < b.len() => b[p] = v as u8,
                1 if p < b.len() => b[p] ^= 1 << v,
                2 => b.truncate(p),
                3 => {
                    let mut x = v;
                    let mut enc = Vec::new();
                    loop {
                        let byte = (x & 0x7f) as u8;
                        x >>= 7;
                        if x == 0 {
                            enc.push(byte);
                            break;
                        }
                        enc.push(byte | 0x80);
                    }
                    b.splice(p..p, enc);
                }
                _ => {}
            }
        }
        b
    })
}

fn bytes(seed: &'static LazyLock<Vec<u8>>) -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![
        mutated(seed.as_slice()),
        prop::collection::vec(any::<u8>(), 0..400)
    ]
}

fn named<T, E: std::fmt::Display>(r: Result<T, E>) {
    if let Err(e) = r {
        assert!(e.to_string().contains(':'), "error without a field: `{e}`");
    }
}

proptest! {
    #[test]
    fn submit_request(b in bytes(&SUBMIT)) {
        if let Ok(m) = pb::SubmitRequest::decode(b.as_slice()) {
            for f in &m.fits {
                named(f.to_record());
            }
            for c in &m.chunks {
                named(c.to_result());
                let _ = c.payload_bytes();
            }
            for f in &m.failures {
                named(TaskId::cell(f.task_id(), "failures.id"));
                named(TaskId::chunk(f.task_id(), "failures.id"));
                let _ = pb::FailureKind::try_from(f.kind);
            }
        }
    }

    #[test]
    fn lease_reply(b in bytes(&LEASE)) {
        if let Ok(pb::LeaseReply { outcome: Some(pb::lease_reply::Outcome::Lease(l)) }) =
            pb::LeaseReply::decode(b.as_slice())
        {
            for t in &l.tasks {
                named(TaskId::cell(t.task_id(), "tasks.id"));
                named(TaskId::chunk(t.task_id(), "tasks.id"));
            }
        }
    }

    #[test]
    fn register_reply(b in bytes(&REGISTER)) {
        if let Ok(r) = pb::RegisterReply::decode(b.as_slice()) {
            if let Some(i) = &r.inputs {
                named(i.job_kind());
            }
        }
    }
}
