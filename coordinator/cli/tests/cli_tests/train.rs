//! `tandem train` and `tandem policy` end to end on a tiny problem.

use std::path::Path;
use std::process::{Command, Output};
use tandem_e2e::{digest, ok, tandem};

fn err(o: &Output) -> String {
    assert!(
        !o.status.success(),
        "unexpected success: {}",
        String::from_utf8_lossy(&o.stdout)
    );
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A job's manifest files, oldest first (their names are zero-padded numbers).
fn manifests(store: &Path, job: &str) -> Vec<std::path::PathBuf> {
    let dir = store.join("jobs").join(job).join("manifest");
    let mut names: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    names.sort();
    names
}

/// The quick preset shrunk to seconds: 3 steps, 16 cells of 150 points.
fn tiny_config(dir: &Path, seed: u64) -> String {
    tandem_e2e::write_tiny_preset(dir, &format!("tiny{seed}.toml"), seed)
}

#[test]
fn train_query_export_resume() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), 1);
    let store = dir.path().join("store");
    let store = store.to_str().unwrap();

    let a = digest(&ok(&tandem(&[
        "train",
        "--config",
        &cfg,
        "--job",
        "t1",
        "--store",
        store,
        "--threads",
        "1",
        "--quiet",
    ])));
    let b = digest(&ok(&tandem(&[
        "train",
        "--config",
        &cfg,
        "--job",
        "t2",
        "--store",
        store,
        "--threads",
        "2",
        "--quiet",
    ])));
    assert_eq!(a, b, "digest must not depend on the thread count or the job name");
    assert_eq!(a.len(), 64);

    // Re-running a complete job with the same inputs only reports it; with
    // other inputs it is refused, never overwritten.
    let again = ok(&tandem(&[
        "train", "--config", &cfg, "--job", "t1", "--store", store, "--quiet",
    ]));
    assert!(again.contains(&a), "{again}");
    let other = tiny_config(dir.path(), 2);
    let e = err(&tandem(&[
        "train", "--config", &other, "--job", "t1", "--store", store, "--quiet",
    ]));
    assert!(e.contains("already exists") && e.contains("--resume"), "{e}");

    let show = ok(&tandem(&["policy", "show", "t1", "--store", store]));
    assert!(show.contains(&format!("digest {a}")), "{show}");
    assert!(
        show.lines().any(|l| l.starts_with("0 ")),
        "fit summary of step 0: {show}"
    );
    let list = ok(&tandem(&["policy", "list", "--store", store]));
    assert!(
        list.contains("t1 ") && list.contains("t2 ") && list.contains(&a),
        "{list}"
    );

    let state = "60,10,-90,0,-20,70,45,15,8.5";
    let q = ok(&tandem(&[
        "policy", "query", "--job", "t1", "--store", store, "--state", state,
    ]));
    let lines: Vec<&str> = q.lines().collect();
    assert_eq!(lines.len(), 2, "{q}");
    let u1: f64 = lines[0].strip_prefix("u1 ").unwrap().parse().unwrap();
    let u2: f64 = lines[1].strip_prefix("u2 ").unwrap().parse().unwrap();
    assert!([-15.0, 0.0, 15.0].contains(&u1), "u1 {u1} must be in U(0)");
    assert!([0.0, 15.0, 30.0].contains(&u2), "u2 {u2} must be in U(15)");

    // --values: all 9 actions of U(0) x U(15), lowest first, and the
    // first is the decision.
    let qv = ok(&tandem(&[
        "policy", "query", "--job", "t1", "--store", store, "--state", state, "--values",
    ]));
    let vals: Vec<(f64, f64, f64)> = qv
        .lines()
        .filter_map(|l| l.strip_prefix("q "))
        .map(|l| {
            let f: Vec<f64> = l.split(' ').map(|x| x.parse().unwrap()).collect();
            (f[0], f[1], f[2])
        })
        .collect();
    assert_eq!(vals.len(), 9, "{qv}");
    assert!(vals.windows(2).all(|w| w[0].2 <= w[1].2), "{qv}");
    assert_eq!((vals[0].0, vals[0].1), (u1, u2), "{qv}");

    let exported = dir.path().join("q0.tdp");
    let ex = ok(&tandem(&[
        "policy",
        "export",
        "t1",
        "--store",
        store,
        "--out",
        exported.to_str().unwrap(),
    ]));
    assert_eq!(digest(&ex), a);
    let q2 = ok(&tandem(&[
        "policy",
        "query",
        "--policy",
        exported.to_str().unwrap(),
        "--state",
        state,
    ]));
    assert_eq!(q, q2, "the deployment file decides like the full policy");

    // Bad state input names the field.
    let e = err(&tandem(&[
        "policy",
        "query",
        "--job",
        "t1",
        "--store",
        store,
        "--state",
        "1,2,3,7,5,6,7,0,8",
    ]));
    assert!(e.contains("r1"), "{e}");

    // Resuming a complete job is a no-op that reports its digest.
    let r = ok(&tandem(&[
        "train", "--config", &cfg, "--job", "t1", "--store", store, "--resume", "--quiet",
    ]));
    assert!(r.contains(&a), "{r}");

    // A resume with other inputs is refused, naming what differs.
    let e = err(&tandem(&[
        "train", "--config", &other, "--job", "t1", "--store", store, "--resume", "--quiet",
    ]));
    assert!(e.contains("config differs") && e.contains("seed"), "{e}");
}

#[test]
fn interrupted_job_resumes_to_the_same_policy() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), 3);
    let store = dir.path().join("store");
    let s = store.to_str().unwrap();
    // Checkpoint as often as possible, so the rollback below crosses them.
    let full = digest(&ok(&tandem(&[
        "train",
        "--config",
        &cfg,
        "--job",
        "j",
        "--store",
        s,
        "--quiet",
        "--checkpoint-ms",
        "10",
    ])));
    // Roll the job back to "one step committed" by removing every newer
    // manifest, as a crash after the first commit would leave it. Task
    // checkpoints add manifests on a timer (more on a slow machine), so
    // find the commits by content, not by count.
    let names = manifests(&store, "j");
    let read = |p: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    let commits: Vec<usize> = (0..names.len())
        .filter(|&i| read(&names[i]).get("in_progress").is_none())
        .collect();
    assert_eq!(commits.len(), 4, "3 steps + the final policy: {names:?}");
    let first = commits[0];
    assert_eq!(read(&names[first])["steps"].as_object().unwrap().len(), 1);
    for p in &names[first + 1..] {
        std::fs::remove_file(p).unwrap();
    }
    let resumed = digest(&ok(&tandem(&[
        "train", "--config", &cfg, "--job", "j", "--store", s, "--resume", "--quiet",
    ])));
    assert_eq!(resumed, full);
}

#[test]
fn corrupted_policy_blob_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), 4);
    let store = dir.path().join("store");
    let s = store.to_str().unwrap();
    ok(&tandem(&[
        "train", "--config", &cfg, "--job", "c", "--store", s, "--quiet",
    ]));
    let names = manifests(&store, "c");
    let last = std::fs::read_to_string(names.last().unwrap()).unwrap();
    let m: serde_json::Value = serde_json::from_str(&last).unwrap();
    let blob = m["policy_blob"].as_str().unwrap().to_string();
    let path = store.join("blobs/sha256").join(&blob);
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 1;
    std::fs::write(&path, bytes).unwrap();
    let e = err(&tandem(&["policy", "show", "c", "--store", s]));
    assert!(e.contains(&blob) && e.contains("corrupt"), "{e}");
}

#[test]
fn read_only_commands_refuse_a_missing_store_and_create_nothing() {
    // A mistyped --store used to be created, empty, by `policy list`.
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-store");
    let m = missing.to_str().unwrap();
    for args in [
        vec!["policy", "list", "--store", m],
        vec!["policy", "show", "j", "--store", m],
        vec!["policy", "export", "j", "--store", m, "--out", "x.tdp"],
    ] {
        let e = err(&tandem(&args));
        assert!(e.contains("does not exist") && e.contains(m), "{args:?}: {e}");
        assert!(!missing.exists(), "{args:?} created the store directory");
    }
}

/// `tandem train` with its working directory set.
fn tandem_in(cwd: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tandem"))
        .current_dir(cwd)
        .args(args)
        .output()
        .expect("run tandem")
}

#[test]
fn roll_library_file_is_resolved_from_the_config_directory_and_hashed_by_content() {
    let dir = tempfile::tempdir().unwrap();
    let tiny = tiny_config(dir.path(), 7);
    let text = std::fs::read_to_string(&tiny)
        .unwrap()
        .replace("horizon = 3", "horizon = 1");
    std::fs::create_dir_all(dir.path().join("lib")).unwrap();
    let csv = dir.path().join("lib").join("rolls.csv");
    let printed = ok(&tandem(&[
        "roll-library",
        "--config",
        &tiny,
        "--out",
        csv.to_str().unwrap(),
    ]));
    let lib_hash = printed
        .trim()
        .strip_prefix("sha256 ")
        .expect("`sha256 <hex>`")
        .to_string();
    // One library, two configs in different directories naming it by
    // different relative paths; the working directory is neither.
    let write = |sub: &str, rel: &str| {
        let d = dir.path().join(sub);
        std::fs::create_dir_all(&d).unwrap();
        let path = d.join("job.toml");
        let t = text.replace("[roll_library]\n", &format!("[roll_library]\nfile = \"{rel}\"\n"));
        assert!(t.contains(rel), "{t}");
        std::fs::write(&path, t).unwrap();
        path.to_str().unwrap().to_string()
    };
    let a = write("a", "../lib/rolls.csv");
    let b = write("b/c", "../../lib/rolls.csv");
    let cwd = dir.path().join("x").join("y");
    std::fs::create_dir_all(&cwd).unwrap();
    let store = dir.path().join("store");
    let train = |cfg: &str, job: &str| {
        digest(&ok(&tandem_in(
            &cwd,
            &[
                "train",
                "--config",
                cfg,
                "--job",
                job,
                "--store",
                store.to_str().unwrap(),
                "--threads",
                "1",
                "--quiet",
            ],
        )))
    };
    let da = train(&a, "a");
    let db = train(&b, "b");
    assert_eq!(
        da, db,
        "the same library content must give the same policy digest"
    );
    // The stored config (and the policy's) names the library by content, not
    // by path: job `a` from config `b` is the same, complete job.
    let again = ok(&tandem_in(
        &cwd,
        &[
            "train",
            "--config",
            &b,
            "--job",
            "a",
            "--store",
            store.to_str().unwrap(),
            "--quiet",
        ],
    ));
    assert!(again.contains("is complete") && again.contains(&da), "{again}");
    let marker = format!("file = \"sha256:{lib_hash}\"");
    let (mut named, mut by_content) = (false, false);
    for e in std::fs::read_dir(store.join("blobs").join("sha256")).unwrap() {
        let bytes = std::fs::read(e.unwrap().path()).unwrap();
        let text = String::from_utf8_lossy(&bytes);
        named |= text.contains("rolls.csv");
        by_content |= text.contains(&marker);
    }
    assert!(!named && by_content, "blobs must name the library as {marker}");
    // A missing relative file is reported by its resolved path.
    let missing = write("m", "nope.csv");
    let e = err(&tandem_in(
        &cwd,
        &[
            "train",
            "--config",
            &missing,
            "--job",
            "m",
            "--store",
            store.to_str().unwrap(),
            "--quiet",
        ],
    ));
    assert!(
        e.contains(&dir.path().join("m").join("nope.csv").display().to_string()),
        "{e}"
    );
}

#[test]
fn query_warns_about_or_refuses_states_outside_the_policy_domain() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), 3);
    let store = dir.path().join("store");
    let store = store.to_str().unwrap();
    ok(&tandem(&[
        "train", "--config", &cfg, "--job", "d", "--store", store, "--quiet",
    ]));
    let query = |state: &str, strict: bool| {
        let mut a = vec![
            "policy", "query", "--job", "d", "--store", store, "--state", state,
        ];
        if strict {
            a.push("--strict");
        }
        tandem(&a)
    };

    // Inside the domain: no warning, and --strict answers the same.
    let inside = "60,10,-90,0,-20,70,45,15,8.5";
    let o = query(inside, false);
    let q = ok(&o);
    assert!(o.stderr.is_empty(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(ok(&query(inside, true)), q);

    // Far outside: a decision, with one warning per clamped field naming
    // it, its value and the domain; --strict refuses with the same words.
    let far = "1e300,10,-90,0,-20,70,45,15,100";
    let o = query(far, false);
    ok(&o);
    let warn = String::from_utf8_lossy(&o.stderr).into_owned();
    let lines: Vec<&str> = warn.lines().collect();
    assert_eq!(lines.len(), 2, "{warn}");
    assert!(
        lines[0].starts_with("warning: --state x1 = 1e300 m is outside the policy's domain = ["),
        "{warn}"
    );
    assert!(
        lines[1].starts_with("warning: --state v = 100 m/s is outside the policy's domain = ["),
        "{warn}"
    );
    let e = err(&query(far, true));
    assert!(
        e.contains("--state x1 = 1e300 m is outside") && e.contains("--state v = 100 m/s is outside"),
        "{e}"
    );

    // Non-finite values are refused with or without --strict.
    for bad in ["nan,10,-90,0,-20,70,45,15,8.5", "60,10,-90,0,-20,1e999,45,15,8.5"] {
        let e = err(&query(bad, false));
        assert!(e.contains("not finite"), "{e}");
    }
}

/// `bench workers` over rounds: a row per mode, every run's digest equal to
/// `tandem train`'s on the same config and horizon (the bench refuses to
/// print its table otherwise), medians inside each row's range.
#[test]
fn bench_workers_rounds_report_every_mode_with_trains_digest() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), 3);
    let store = dir.path().join("store");
    let trained = digest(&ok(&tandem(&[
        "train",
        "--config",
        &cfg,
        "--job",
        "b",
        "--store",
        store.to_str().unwrap(),
        "--quiet",
    ])));
    let out = ok(&tandem(&[
        "bench",
        "workers",
        "--config",
        &cfg,
        "--horizon",
        "3",
        "--workers",
        "1,2",
        "--rounds",
        "2",
    ]));
    assert!(out.contains("2 rounds"), "{out}");
    assert!(
        out.contains(&format!("all digests equal the single-process digest {trained}")),
        "{out}"
    );
    for label in [
        "single process x1",
        "1 worker(s) x1",
        "2 worker(s) x1",
        "single process x2",
    ] {
        let row = out
            .lines()
            .find(|l| l.starts_with(label))
            .unwrap_or_else(|| panic!("no row {label}: {out}"));
        let f: Vec<&str> = row[label.len()..].split_whitespace().collect();
        let wall: f64 = f[0].parse().unwrap();
        let (lo, hi) = f[1].split_once('-').unwrap();
        let (lo, hi): (f64, f64) = (lo.parse().unwrap(), hi.parse().unwrap());
        assert!(lo <= wall && wall <= hi && lo > 0.0, "{row}");
    }
    // Zero rounds is refused, naming the flag.
    let e = err(&tandem(&["bench", "workers", "--config", &cfg, "--rounds", "0"]));
    assert!(e.contains("--rounds"), "{e}");
}
