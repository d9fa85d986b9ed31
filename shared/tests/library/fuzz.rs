//! Fuzzing of every decoder that reads outside input (config TOML, roll
//! library CSV, policy files, manifests, step and checkpoint blobs), on
//! stable Rust with proptest: arbitrary bytes, and mutations of valid
//! encodings (bit flips, truncation, splices, varint length fields up to
//! 2^64-1, checksums recomputed so the mutation reaches the decoder, and
//! random values for config fields). Property: no panic, no hang, no
//! absurd allocation; the answer is `Ok` or an error that says something.
//!
//! `PROPTEST_CASES=200000 cargo test -p tandem --test library fuzz::` runs
//! longer (the default 256 cases a decoder keep CI cheap); the dev profile
//! is optimised and keeps the overflow checks `--release` drops.

use proptest::prelude::*;
use serde::Serialize;
use sha2::{Digest, Sha256};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::LazyLock;
use std::time::{Duration, Instant};
use tandem::regress::partition::{Partition, PartitionSpec};
use tandem::rmc::policy::{
    DeployedPolicy, PolicyData, Provenance, QEvaluator, StepBlob, StepFitSummary, StepQ,
};
use tandem::rmc::training::{FitBatch, FitRecord, TaskKey, TrainingContext};
use tandem::store::{JobKind, Manifest, PolicyStore, StepProgress};
use tandem::uncoordinated::{
    AltitudePolicy, ChunkBatch, ChunkResult, StepTables, UncoordinatedContext, UncoordinatedPolicy,
    UncoordinatedTask, ValueTable,
};
use tandem::{Config, RollLibrary};

// --- Allocation guard: the largest single request of each case.

/// A decoder of inputs this small has no business asking for more.
const ALLOC_LIMIT: usize = 256 << 20;

struct Guard;

thread_local! {
    static PEAK: Cell<usize> = const { Cell::new(0) };
}

fn note(size: usize) {
    let _ = PEAK.try_with(|p| p.set(p.get().max(size)));
}

// SAFETY: forwards to the system allocator; only records sizes.
unsafe impl GlobalAlloc for Guard {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        note(l.size());
        // Refused rather than overcommitted: the case then aborts with
        // the size instead of swapping.
        if l.size() > 16 * ALLOC_LIMIT {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        note(l.size());
        if l.size() > 16 * ALLOC_LIMIT {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        note(new);
        if new > 16 * ALLOC_LIMIT {
            return std::ptr::null_mut();
        }
        unsafe { System.realloc(p, l, new) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static GUARD: Guard = Guard;

/// Runs one decode: no panic (proptest reports it), bounded time and
/// allocation, and an error that says what is wrong.
fn check<T, E: std::fmt::Display>(what: &str, f: impl FnOnce() -> Result<T, E>) {
    PEAK.with(|p| p.set(0));
    let t0 = Instant::now();
    let r = f();
    let dt = t0.elapsed();
    let peak = PEAK.with(|p| p.get());
    assert!(peak <= ALLOC_LIMIT, "{what}: allocated {peak} bytes at once");
    assert!(dt < Duration::from_secs(5), "{what}: took {dt:?}");
    if let Err(e) = r {
        let m = e.to_string();
        assert!(m.len() > 5, "{what}: error without words: `{m}`");
        // postcard's stand-in for a custom error's lost message.
        assert!(!m.contains("Serde Deserialization Error"), "{what}: `{m}`");
    }
}

// --- Mutations.

#[derive(Debug, Clone)]
enum Op {
    Flip(usize, u8),
    Truncate(usize),
    Delete(usize, usize),
    Insert(usize, Vec<u8>),
    /// A postcard (LEB128) varint replacing `n` bytes: length fields.
    Varint(usize, u64, usize),
    /// A copy of another range of the input (structure-preserving splice).
    Splice(usize, usize, usize),
    Byte(usize, u8),
}

fn op() -> impl Strategy<Value = Op> {
    let pos = any::<usize>();
    let big = prop_oneof![
        0..300u64,
        Just(1u64 << 60),
        Just(u64::MAX),
        Just(u32::MAX as u64),
        Just((u32::MAX as u64) + 1),
        Just(1 << 31),
        any::<u64>(),
    ];
    prop_oneof![
        3 => (pos, 0..8u8).prop_map(|(p, b)| Op::Flip(p, b)),
        1 => pos.prop_map(Op::Truncate),
        1 => (pos, 1..16usize).prop_map(|(p, n)| Op::Delete(p, n)),
        1 => (pos, prop::collection::vec(any::<u8>(), 1..12)).prop_map(|(p, v)| Op::Insert(p, v)),
        2 => (pos, big, 0..4usize).prop_map(|(p, v, n)| Op::Varint(p, v, n)),
        1 => (pos, pos, 1..64usize).prop_map(|(a, b, n)| Op::Splice(a, b, n)),
        2 => (pos, any::<u8>()).prop_map(|(p, b)| Op::Byte(p, b)),
    ]
}

fn varint(mut v: u64) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let b = (v & 0x7f) as u8;
        v >>= 7;
        if v == 0 {
            out.push(b);
            return out;
        }
        out.push(b | 0x80);
    }
}

fn apply(mut b: Vec<u8>, ops: &[Op]) -> Vec<u8> {
    for o in ops {
        let n = b.len().max(1);
        match o {
            Op::Flip(p, bit) => {
                if let Some(x) = b.get_mut(p % n) {
                    *x ^= 1 << bit;
                }
            }
            Op::Truncate(p) => b.truncate(p % n),
            Op::Delete(p, k) => {
                let a = (p % n).min(b.len());
                let e = (a + k).min(b.len());
                b.drain(a..e);
            }
            Op::Insert(p, v) => {
                let a = (p % n).min(b.len());
                b.splice(a..a, v.iter().copied());
            }
            Op::Varint(p, v, k) => {
                let a = (p % n).min(b.len());
                let e = (a + k).min(b.len());
                b.splice(a..e, varint(*v));
            }
            Op::Splice(from, to, k) => {
                let a = (from % n).min(b.len());
                let e = (a + k).min(b.len());
                let piece = b[a..e].to_vec();
                let t = (to % n).min(b.len());
                b.splice(t..t, piece);
            }
            Op::Byte(p, x) => {
                if let Some(y) = b.get_mut(p % n) {
                    *y = *x;
                }
            }
        }
    }
    b
}

/// Replaces a schema-3 file's SHA-256 trailer with the right one, so the
/// mutation is seen by the decoder instead of the checksum.
fn reseal(mut b: Vec<u8>) -> Vec<u8> {
    if b.len() >= 12 + 32 {
        let n = b.len() - 32;
        let sum = Sha256::digest(&b[..n]);
        b[n..].copy_from_slice(&sum);
    }
    b
}

/// Mutations of `seed`; `sealed`: a schema-3 file whose checksum is
/// mostly recomputed after mutating.
fn mutated(seed: &'static [u8], sealed: bool) -> impl Strategy<Value = Vec<u8>> {
    (prop::collection::vec(op(), 1..6), 0..5u8).prop_map(move |(ops, r)| {
        let b = apply(seed.to_vec(), &ops);
        if sealed && r > 0 {
            reseal(b)
        } else {
            b
        }
    })
}

/// Arbitrary bytes, half of them behind `header` (magic and schema) so
/// they get past the first check.
fn noise(header: &'static [u8], sealed: bool) -> impl Strategy<Value = Vec<u8>> {
    (prop::collection::vec(any::<u8>(), 0..600), any::<bool>()).prop_map(move |(v, h)| {
        if h {
            let mut b = header.to_vec();
            b.extend(v);
            if sealed {
                b.extend([0; 32]);
                reseal(b)
            } else {
                b
            }
        } else {
            v
        }
    })
}

// --- Text mutations: random values for config fields and CSV cells.

fn value() -> impl Strategy<Value = String> {
    prop_oneof![
        any::<i64>().prop_map(|v| v.to_string()),
        any::<f64>().prop_map(|v| format!("{v:?}")),
        prop::sample::select(vec![
            "0",
            "-1",
            "1e308",
            "-1e308",
            "1e-320",
            "nan",
            "inf",
            "-inf",
            "18446744073709551615",
            "9223372036854775807",
            "4294967296",
            "\"x\"",
            "[]",
            "[1e308, 0]",
            "[0, 0, 0, 0, 0, 0, 0]",
            "[1000000, 1000000, 1000000, 1000000, 1000000, 1000000, 1000000]",
            "true",
            "{}",
            "",
            "[2, 2, 2, 2, 2, 2, 1000000000]",
            "[-1e308, 1e308]",
            "1e9",
            "100000000",
        ])
        .prop_map(String::from),
        (0..2000u64).prop_map(|v| v.to_string()),
    ]
}

#[derive(Debug, Clone)]
enum TextOp {
    /// Replace the value of line `i` (after `=` in TOML, or field `f` of
    /// a CSV line).
    Value(usize, usize, String),
    DeleteLine(usize),
    DuplicateLine(usize, usize),
    Bytes(Vec<Op>),
}

fn text_op() -> impl Strategy<Value = TextOp> {
    prop_oneof![
        5 => (any::<usize>(), 0..5usize, value()).prop_map(|(i, f, v)| TextOp::Value(i, f, v)),
        1 => any::<usize>().prop_map(TextOp::DeleteLine),
        1 => (any::<usize>(), any::<usize>()).prop_map(|(a, b)| TextOp::DuplicateLine(a, b)),
        1 => prop::collection::vec(op(), 1..3).prop_map(TextOp::Bytes),
    ]
}

fn apply_text(text: &str, ops: &[TextOp]) -> String {
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    for o in ops {
        let n = lines.len().max(1);
        match o {
            TextOp::Value(i, f, v) => {
                if let Some(l) = lines.get_mut(i % n) {
                    if let Some((k, _)) = l.split_once('=') {
                        *l = format!("{k}= {v}");
                    } else if l.contains(',') {
                        let mut cells: Vec<String> = l.split(',').map(String::from).collect();
                        let c = f % cells.len();
                        cells[c] = v.clone();
                        *l = cells.join(",");
                    }
                }
            }
            TextOp::DeleteLine(i) => {
                if !lines.is_empty() {
                    lines.remove(i % n);
                }
            }
            TextOp::DuplicateLine(a, b) => {
                if let Some(l) = lines.get(a % n).cloned() {
                    lines.insert(b % n, l);
                }
            }
            TextOp::Bytes(ops) => {
                let joined = lines.join("\n");
                let b = apply(joined.into_bytes(), ops);
                lines = String::from_utf8_lossy(&b).lines().map(String::from).collect();
            }
        }
    }
    lines.join("\n")
}

fn mutated_text(seed: &'static str) -> impl Strategy<Value = String> {
    prop::collection::vec(text_op(), 1..4).prop_map(move |ops| apply_text(seed, &ops))
}

// --- Valid seeds.

/// The `tiny` preset at 100 points per cell and 4 trajectories, with a
/// 5 x 5 uncoordinated grid of 4 headings and 3 speeds.
fn tiny_toml() -> String {
    let mut c = Config::preset("tiny").expect("tiny preset");
    c.partition.points_per_cell = 100;
    c.roll_library.trajectories = 4;
    c.uncoordinated.position_max = 20.0;
    c.uncoordinated.position_step = 10.0;
    c.uncoordinated.heading_step_deg = 90.0;
    c.uncoordinated.speed_step = 4.0;
    c.to_toml()
}

struct Seeds {
    toml: &'static str,
    csv: &'static str,
    cfg: Config,
    policy: &'static [u8],
    deployed: &'static [u8],
    step: &'static [u8],
    n_roll_pairs: usize,
    n_cells: usize,
    fits: &'static [u8],
    chunks: &'static [u8],
    step_tables: &'static [u8],
    table: &'static [u8],
    uncoordinated: &'static [u8],
    ctx: UncoordinatedContext,
    train: TrainingContext,
    manifest: &'static [u8],
}

fn leak(v: Vec<u8>) -> &'static [u8] {
    Box::leak(v.into_boxed_slice())
}

fn valid_table(ctx: &UncoordinatedContext, altitude: usize, k: usize) -> ValueTable {
    let g = &ctx.grid;
    let n = g.n_states();
    ValueTable {
        altitude,
        k,
        values: vec![1.0; n],
        // Holding the current roll is allowed from every roll.
        actions: (0..n).map(|i| g.block_coords(i / g.plane()).2 as u8).collect(),
    }
}

static SEEDS: LazyLock<Seeds> = LazyLock::new(|| {
    let toml = tiny_toml();
    let cfg = Config::from_toml_str(&toml, "tiny").expect("tiny config");
    let lib = RollLibrary::synthesize(&cfg).expect("roll library");
    let (_, part) = Partition::build(&cfg).expect("partition");
    let spec: PartitionSpec = part.spec();
    let ev = QEvaluator::new(&cfg, &spec).expect("evaluator");
    let (n_roll_pairs, n_cells) = (ev.sym.roll_pairs().len(), ev.partition.n_cells());
    let steps: Vec<StepQ> = (0..cfg.timing.horizon)
        .map(|k| StepQ::zeros(k, n_roll_pairs, n_cells))
        .collect();
    let provenance = Provenance {
        config_hash: tandem::rmc::policy::config_hash(&cfg),
        roll_library_hash: lib.content_hash(),
        seed: cfg.seed,
        crate_version: "fuzz".into(),
    };
    let summary = |k| StepFitSummary {
        k,
        fits: 1,
        mean_r2: 0.5,
        min_r2: 0.1,
        mean_nnz: 3.0,
        mean_resid_sd: 1.0,
    };
    let policy = PolicyData {
        provenance: provenance.clone(),
        config: cfg.clone(),
        partition: spec,
        steps: steps.clone(),
        fit_summary: (0..cfg.timing.horizon).map(summary).collect(),
        decoupled: None,
    };
    let deployed = policy.export().to_bytes().expect("encode");
    let step = StepBlob {
        q: steps[0].clone(),
        summary: summary(0),
    }
    .to_bytes()
    .expect("encode");
    let fits = FitBatch {
        k: 1,
        fits: (0..3)
            .map(|i| FitRecord {
                key: TaskKey {
                    k: 1,
                    roll_pair: i,
                    slot: 2,
                    cell: 3,
                },
                coef: vec![0.25; 36],
                r2: 0.5,
                nnz: 4,
                resid_sd: 1.5,
                iterations: 9,
            })
            .collect(),
    }
    .to_bytes()
    .expect("encode");
    let ctx = UncoordinatedContext::new(&cfg, &lib).expect("uncoordinated context");
    let chunks = ChunkBatch {
        k: 1,
        results: (0..2)
            .map(|c| ChunkResult {
                task: UncoordinatedTask {
                    altitude: c,
                    k: 1,
                    chunk: 0,
                },
                values: vec![2.5; 7],
                actions: vec![1; 7],
            })
            .collect(),
    }
    .to_bytes()
    .expect("encode");
    let hex = |b: &[u8]| hex::encode(Sha256::digest(b));
    let step_tables = StepTables {
        k: 1,
        tables: [hex(b"a"), hex(b"b")],
    }
    .to_bytes()
    .expect("encode");
    let table = valid_table(&ctx, 0, 1).to_bytes().expect("encode");
    let alt = |a: usize| {
        let t = valid_table(&ctx, a, 0);
        AltitudePolicy {
            altitude_m: cfg.uav.altitudes[a],
            actions: t.actions,
            values: t.values,
        }
    };
    let uncoordinated = UncoordinatedPolicy::new(&ctx, [alt(0), alt(1)]);
    let uncoordinated = uncoordinated.to_bytes().expect("encode");
    let manifest = Manifest {
        schema: 3,
        job: "j".into(),
        version: 1,
        kind: JobKind::Coordinated,
        config_blob: hex(b"c"),
        roll_library_blob: hex(b"r"),
        roll_library_hash: lib.content_hash(),
        steps: [(2, hex(b"s2")), (1, hex(b"s1"))].into_iter().collect(),
        policy_blob: Some(hex(b"p")),
        policy_digest: Some(hex(b"d")),
        in_progress: Some(StepProgress {
            k: 0,
            checkpoints: vec![hex(b"x")],
        }),
        sizes: [(hex(b"p"), 1)].into_iter().collect(),
    };
    Seeds {
        toml: Box::leak(toml.into_boxed_str()),
        csv: Box::leak(lib.to_csv().into_boxed_str()),
        policy: leak(policy.to_bytes().expect("encode")),
        deployed: leak(deployed),
        step: leak(step),
        n_roll_pairs,
        n_cells,
        fits: leak(fits),
        chunks: leak(chunks),
        step_tables: leak(step_tables),
        table: leak(table),
        uncoordinated: leak(uncoordinated),
        manifest: leak(serde_json::to_vec_pretty(&manifest).expect("json")),
        ctx,
        train: TrainingContext::new(&cfg, &lib).expect("training context"),
        cfg,
    }
});

fn seeds() -> &'static Seeds {
    &SEEDS
}

#[test]
fn seeds_decode() {
    let s = seeds();
    PolicyData::from_bytes(s.policy).unwrap();
    DeployedPolicy::from_bytes(s.deployed).unwrap();
    StepBlob::from_bytes(s.step, 0, s.n_roll_pairs, s.n_cells).unwrap();
    FitBatch::from_bytes(s.fits).unwrap();
    ChunkBatch::from_bytes(s.chunks).unwrap();
    StepTables::from_bytes(s.step_tables, 1).unwrap();
    s.ctx.decode_table(s.table, 0, 1).unwrap();
    UncoordinatedPolicy::from_bytes(s.uncoordinated).unwrap();
    RollLibrary::from_csv(s.csv, "seed", &s.cfg).unwrap();
    Config::from_toml_str(s.toml, "seed").unwrap();
    decode_manifest(s.manifest).unwrap();
}

// --- Decoders.

fn policy_data(b: &[u8]) {
    check("PolicyData", || PolicyData::from_bytes(b));
    check("DeployedPolicy", || DeployedPolicy::from_bytes(b));
}

/// A `PolicyData` with its config TOML and partition spec fields set by
/// hand (the serde layout of `PolicyData`, config as text), sealed.
#[derive(Serialize)]
struct RawPolicy<'a> {
    provenance: &'a Provenance,
    config: String,
    partition: PartitionSpec,
    steps: Vec<StepQ>,
    fit_summary: Vec<StepFitSummary>,
}

#[derive(Debug, Clone)]
enum Field {
    Cells([usize; 7]),
    PointsPerCell(usize),
    Threshold(usize, usize, f64),
    BoxEdge(usize, usize, f64),
    Kept(Vec<(u8, u8)>),
    Coefs(usize, usize),
    StepK(usize, usize),
}

fn field() -> impl Strategy<Value = Field> {
    let small = prop_oneof![0..5usize, Just(usize::MAX), Just(1 << 40), 0..100_000usize];
    let f = prop_oneof![any::<f64>(), Just(f64::NAN), Just(f64::INFINITY), -1e3..1e3f64];
    prop_oneof![
        prop::array::uniform7(prop_oneof![0..4usize, Just(1 << 20), Just(usize::MAX)]).prop_map(Field::Cells),
        small.clone().prop_map(Field::PointsPerCell),
        (0..3usize, any::<usize>(), f.clone()).prop_map(|(l, i, v)| Field::Threshold(l, i, v)),
        (any::<usize>(), 0..14usize, f).prop_map(|(c, j, v)| Field::BoxEdge(c, j, v)),
        prop::collection::vec((0..6u8, 0..6u8), 0..20).prop_map(Field::Kept),
        (0..4usize, small.clone()).prop_map(|(k, n)| Field::Coefs(k, n)),
        (0..4usize, small).prop_map(|(k, v)| Field::StepK(k, v)),
    ]
}

fn raw_policy(toml: &str, fields: &[Field]) -> Vec<u8> {
    let s = seeds();
    let p = PolicyData::from_bytes(s.policy).expect("seed");
    let mut spec = p.partition.clone();
    let mut steps = p.steps.clone();
    for f in fields {
        match f {
            Field::Cells(c) => spec.cells = *c,
            Field::PointsPerCell(n) => spec.points_per_cell = *n,
            Field::Threshold(l, i, v) => {
                let t = &mut spec.thresholds[*l];
                if !t.is_empty() {
                    let n = t.len();
                    t[i % n] = *v;
                }
            }
            Field::BoxEdge(c, j, v) => {
                let n = spec.boxes.len();
                if n > 0 {
                    let b = &mut spec.boxes[c % n];
                    if *j < 7 {
                        b.lo[*j] = *v;
                    } else {
                        b.hi[j - 7] = *v;
                    }
                }
            }
            Field::Kept(k) => spec.kept = k.clone(),
            Field::Coefs(k, n) => {
                if let Some(s) = steps.get_mut(*k) {
                    s.coef.resize((*n).min(1 << 16), 0.5);
                }
            }
            Field::StepK(k, v) => {
                if let Some(s) = steps.get_mut(*k) {
                    s.k = *v;
                }
            }
        }
    }
    let raw = RawPolicy {
        provenance: &p.provenance,
        config: toml.to_string(),
        partition: spec,
        steps,
        fit_summary: p.fit_summary.clone(),
    };
    let mut out = s.policy[..12].to_vec();
    out.extend(postcard::to_allocvec(&raw).expect("encode"));
    out.extend([0; 32]);
    reseal(out)
}

fn decode_manifest(b: &[u8]) -> Result<Manifest, tandem::store::StoreError> {
    static RT: LazyLock<tokio::runtime::Runtime> = LazyLock::new(|| {
        tokio::runtime::Builder::new_current_thread()
            .build()
            .expect("runtime")
    });
    RT.block_on(async {
        let store = PolicyStore::open("memory://")?;
        store
            .overwrite_raw("jobs/j/manifest/00000000000000000001.json", b.to_vec())
            .await?;
        let m = store.manifest("j", 1).await;
        // `latest` lists, then reads the same object.
        let l = store.latest("j").await;
        assert_eq!(m.is_ok(), l.is_ok());
        m
    })
}

// --- Cases the fuzzer found, kept as regression tests.

/// Found by `policy_file_fields`: an embedded config with a bad field was
/// refused as "Serde Deserialization Error" (postcard drops the message of
/// an error raised inside `deserialize_with`); now the field is named.
#[test]
fn found_embedded_config_error_names_the_field() {
    let bad = seeds().toml.replace("horizon = 3\n", "horizon = 0\n");
    assert_ne!(bad, seeds().toml);
    let e = PolicyData::from_bytes(&raw_policy(&bad, &[]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("timing.horizon"), "{e}");

    #[derive(Serialize)]
    struct RawUncoordinated<'a> {
        provenance: &'a Provenance,
        config: String,
        grid: &'a tandem::uncoordinated::GridSpec,
        horizon: usize,
        altitudes: &'a [AltitudePolicy; 2],
    }
    let u = UncoordinatedPolicy::from_bytes(seeds().uncoordinated).expect("seed");
    let raw = RawUncoordinated {
        provenance: &u.provenance,
        config: bad,
        grid: &u.grid,
        horizon: u.horizon,
        altitudes: &u.altitudes,
    };
    let mut b = seeds().uncoordinated[..12].to_vec();
    b.extend(postcard::to_allocvec(&raw).expect("encode"));
    let e = UncoordinatedPolicy::from_bytes(&b).unwrap_err().to_string();
    assert!(e.contains("timing.horizon"), "{e}");
}

/// Found by `config_toml`: `target.v_max = 147573952589676400` made the
/// uncoordinated grid's state count overflow u64 (a panic in debug builds)
/// instead of failing its size check. The plausible ranges now refuse the
/// field itself first (the grid's count saturates as well).
#[test]
fn found_huge_speed_range_is_an_error_not_an_overflow() {
    let t = seeds()
        .toml
        .replace("v_max = 12.5\n", "v_max = 147573952589676400\n");
    assert_ne!(t, seeds().toml);
    let e = Config::from_toml_str(&t, "fuzz").unwrap_err().to_string();
    assert!(e.contains("target.v_max") && e.contains("plausible range"), "{e}");
}

/// Found by `config_toml` (30000 cases): `uncoordinated.speed_step =
/// 2.39e-67` saturated the speed count to `usize::MAX`, and its `+ 1`
/// overflowed (a panic in debug builds) before the grid size check.
#[test]
fn found_tiny_speed_step_is_an_error_not_an_overflow() {
    let t = seeds()
        .toml
        .replace("speed_step = 4.0\n", "speed_step = 2.390882621892536e-67\n");
    assert_ne!(t, seeds().toml);
    let e = Config::from_toml_str(&t, "fuzz").unwrap_err().to_string();
    assert!(e.contains("uncoordinated"), "{e}");
}

/// Found by `policy_file_bytes` (30000 cases): a symmetry mode outside the
/// enum was still refused as "Serde Deserialization Error".
#[test]
fn found_unknown_symmetry_mode_is_named() {
    #[derive(Serialize)]
    struct RawDeployed<'a> {
        provenance: &'a Provenance,
        policy_digest: &'a str,
        roll_set_deg: &'a [f64],
        symmetry: u32,
        partition: &'a PartitionSpec,
        q0: &'a StepQ,
    }
    let d = DeployedPolicy::from_bytes(seeds().deployed).expect("seed");
    let raw = RawDeployed {
        provenance: &d.provenance,
        policy_digest: &d.policy_digest,
        roll_set_deg: &d.roll_set_deg,
        symmetry: 7,
        partition: &d.partition,
        q0: &d.q0,
    };
    let mut b = seeds().deployed[..12].to_vec();
    b.extend(postcard::to_allocvec(&raw).expect("encode"));
    b.extend([0; 32]);
    let e = DeployedPolicy::from_bytes(&reseal(b)).unwrap_err().to_string();
    assert!(e.contains("unknown enum variant"), "{e}");
}

proptest! {
    #[test]
    fn config_toml(t in prop_oneof![mutated_text(seeds().toml), any::<String>()]) {
        check("Config::from_toml_str", || Config::from_toml_str(&t, "fuzz"));
    }

    #[test]
    fn roll_library_csv(t in prop_oneof![mutated_text(seeds().csv), any::<String>()]) {
        check("RollLibrary::from_csv", || RollLibrary::from_csv(&t, "fuzz", &seeds().cfg));
    }

    #[test]
    fn policy_file_bytes(b in prop_oneof![
        mutated(seeds().policy, true),
        mutated(seeds().deployed, true),
        noise(&seeds().policy[..12], true),
        noise(&seeds().deployed[..12], true),
    ]) {
        policy_data(&b);
    }

    #[test]
    fn policy_file_fields(
        t in prop_oneof![mutated_text(seeds().toml), Just(seeds().toml.to_string())],
        fields in prop::collection::vec(field(), 0..4),
    ) {
        policy_data(&raw_policy(&t, &fields));
    }

    #[test]
    fn step_blob(b in prop_oneof![mutated(seeds().step, true), noise(&seeds().step[..12], true)]) {
        let s = seeds();
        check("StepBlob", || StepBlob::from_bytes(&b, 0, s.n_roll_pairs, s.n_cells));
    }

    #[test]
    fn fit_batch(b in prop_oneof![mutated(seeds().fits, true), noise(&seeds().fits[..12], true)]) {
        check("FitBatch", || FitBatch::from_bytes(&b));
        // What the coordinator does with a checkpoint's records on resume.
        if let Ok(f) = FitBatch::from_bytes(&b) {
            for r in &f.fits {
                check("FitRecord::to_fit", || r.to_fit(&seeds().train, f.k));
            }
        }
    }

    #[test]
    fn chunk_batch(b in prop_oneof![mutated(seeds().chunks, false), noise(&seeds().chunks[..12], false)]) {
        check("ChunkBatch", || ChunkBatch::from_bytes(&b));
        if let Ok(c) = ChunkBatch::from_bytes(&b) {
            for r in &c.results {
                check("check_result", || seeds().ctx.check_result(r, c.k));
            }
        }
    }

    #[test]
    fn step_tables(b in prop_oneof![
        mutated(seeds().step_tables, false),
        noise(&seeds().step_tables[..12], false),
    ]) {
        check("StepTables", || StepTables::from_bytes(&b, 1));
    }

    #[test]
    fn value_table(b in prop_oneof![mutated(seeds().table, false), noise(&seeds().table[..12], false)]) {
        check("decode_table", || seeds().ctx.decode_table(&b, 0, 1));
    }

    #[test]
    fn uncoordinated_policy(b in prop_oneof![
        mutated(seeds().uncoordinated, false),
        noise(&seeds().uncoordinated[..12], false),
    ]) {
        check("UncoordinatedPolicy", || UncoordinatedPolicy::from_bytes(&b));
    }

    #[test]
    fn manifest_json(b in prop_oneof![
        mutated_text(std::str::from_utf8(seeds().manifest).unwrap_or("")).prop_map(String::into_bytes),
        mutated(seeds().manifest, false),
        prop::collection::vec(any::<u8>(), 0..300),
    ]) {
        check("manifest", || decode_manifest(&b));
    }
}
