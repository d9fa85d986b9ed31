//! Failures that used to hang the job or be accepted silently (issue 11):
//! TLS with local workers, a server that cannot start, a job with no live
//! workers, a second coordinator on a running job, and damaged objects in
//! the store (repaired bit for bit by a resume, reported by `store verify`).

use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};
use tandem_e2e::*;

fn setup(seed: u64) -> Setup {
    Setup::new(&tiny_config(seed), reference_digest)
}

/// Runs `tandem ARGS` to the end, killed after `limit` (a hang is a
/// failure with the output so far, not a stuck test run).
fn tandem(args: &[&str], limit: Duration) -> Output {
    let mut child = Command::new(tandem_bin())
        .args(args)
        .env("TANDEM_TOKEN", TOKEN)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start tandem");
    let t0 = Instant::now();
    while child.try_wait().expect("poll tandem").is_none() {
        if t0.elapsed() > limit {
            let _ = child.kill();
            let out = child.wait_with_output().expect("tandem output");
            panic!(
                "`tandem {}` still running after {limit:?}:\n{}",
                args.join(" "),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    child.wait_with_output().expect("tandem output")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn digest_of(out: &Output) -> Option<String> {
    text(&out.stdout)
        .lines()
        .find_map(|l| {
            l.strip_prefix("digest ")
                .or_else(|| l.split("policy digest ").nth(1))
        })
        .map(|d| d.trim().to_string())
}

/// `tandem train` of job `job` on the scenario's config and store, then
/// `extra` flags.
fn train_job(s: &Setup, job: &str, extra: &[&str], limit: Duration) -> Output {
    let mut args = vec!["train", "--config", &s.config, "--store", &s.store, "--job", job];
    args.extend_from_slice(extra);
    tandem(&args, limit)
}

#[test]
fn tls_coordinator_with_local_workers_trains() {
    // Local workers used to dial http:// at a TLS listener and the job
    // waited forever.
    let _g = serial();
    let s = setup(31);
    let dir = tempfile::tempdir().unwrap();
    let (cert, key, _ca) = tls_files(dir.path());
    let out = train_job(
        &s,
        "tls-local",
        &["--workers", "1", "--tls-cert", &cert, "--tls-key", &key],
        LONG,
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(
        text(&out.stderr).contains("listening on https://"),
        "{}",
        text(&out.stderr)
    );
    assert_eq!(digest_of(&out).as_deref(), Some(s.reference.as_str()));
}

#[test]
fn unusable_tls_material_fails_before_listening() {
    // Used to print "listening on https://..." while the server task had
    // died, and wait for workers that could never connect.
    let _g = serial();
    let s = setup(32);
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.pem");
    std::fs::write(
        &junk,
        "-----BEGIN CERTIFICATE-----\nnot base64\n-----END CERTIFICATE-----\n",
    )
    .unwrap();
    let junk = junk.to_string_lossy().into_owned();
    let out = train_job(
        &s,
        "tls-junk",
        &[
            "--workers",
            "0",
            "--listen",
            "127.0.0.1:0",
            "--tls-cert",
            &junk,
            "--tls-key",
            &junk,
        ],
        Duration::from_secs(60),
    );
    let err = text(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("--tls-cert") && err.contains("PEM"), "{err}");
    assert!(!err.contains("listening"), "{err}");
}

#[test]
fn a_job_without_workers_says_so_and_a_second_coordinator_is_refused_at_open() {
    let _g = serial();
    let s = setup(33);
    let c = Coordinator::start(
        &["--config", &s.config, "--store", &s.store, "--job", "lonely"],
        "127.0.0.1:0",
        &[],
    );
    c.wait_for("no live workers reported", LONG, |st| {
        st.state == "waiting for workers" && st.no_workers_s >= 2
    });
    let out = tandem(&["status", "--coordinator", &c.url], Duration::from_secs(60));
    assert!(
        text(&out.stdout).contains("no live workers for"),
        "{}",
        text(&out.stdout)
    );
    // Before the job lease, a second coordinator (here on the same new job,
    // which has no manifest yet) found out only when its first commit lost
    // the manifest race, after computing a step.
    let second = train_job(
        &s,
        "lonely",
        &["--workers", "1", "--quiet"],
        Duration::from_secs(60),
    );
    let err = text(&second.stderr);
    assert!(!second.status.success(), "{err}");
    assert!(err.contains("being run by another coordinator"), "{err}");
    // The first one still finishes the job once a worker comes.
    let _w = WorkerProc::start(&c.url, &[], &[]);
    let (st, digest, log) = c.finish(LONG);
    assert!(st.success(), "{log}");
    assert_eq!(digest.as_deref(), Some(s.reference.as_str()), "{log}");
}

/// Overwrites the blob the newest manifest of `job` names under `field`
/// (a top-level string, or `steps.K`) with its first half.
fn truncate_blob(store: &str, job: &str, field: &str) {
    let m = latest_manifest(store, job).expect("manifest");
    let hex = match field.split_once('.') {
        Some((obj, key)) => m[obj][key].as_str(),
        None => m[field].as_str(),
    }
    .unwrap_or_else(|| panic!("manifest has no blob at {field}: {m}"))
    .to_string();
    let path = std::path::Path::new(store).join("blobs/sha256").join(hex);
    let bytes = std::fs::read(&path).expect("blob");
    std::fs::write(&path, &bytes[..bytes.len() / 2]).expect("truncate blob");
}

#[test]
fn damaged_blobs_are_found_by_verify_and_rebuilt_bit_for_bit() {
    let _g = serial();
    let s = setup(34);
    let train = [
        "train",
        "--config",
        &s.config,
        "--store",
        &s.store,
        "--job",
        "dmg",
        "--workers",
        "1",
        "--quiet",
    ];
    let out = tandem(&train, LONG);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(digest_of(&out).as_deref(), Some(s.reference.as_str()));
    let verify = ["store", "verify", "--store", &s.store];
    assert!(tandem(&verify, Duration::from_secs(60)).status.success());

    // A truncated policy, roll library and step: the old behaviour said
    // "job is complete" while every command that reads the policy failed
    // (and a truncated input blob made the local workers die and the
    // coordinator wait forever).
    for field in ["policy_blob", "roll_library_blob", "steps.1"] {
        truncate_blob(&s.store, "dmg", field);
    }
    let v = tandem(&verify, Duration::from_secs(60));
    let report = text(&v.stdout);
    assert!(!v.status.success(), "{report}");
    for what in ["policy", "roll library", "step 1"] {
        assert!(
            report.contains(&format!("  {what}: object blobs/sha256/")),
            "{what}: {report}"
        );
    }
    assert!(text(&v.stderr).contains("--resume"), "{}", text(&v.stderr));

    let out = tandem(&train, LONG);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(digest_of(&out).as_deref(), Some(s.reference.as_str()));
    let v = tandem(&verify, Duration::from_secs(60));
    assert!(v.status.success(), "{}", text(&v.stdout));
    let show = tandem(
        &["policy", "show", "dmg", "--store", &s.store],
        Duration::from_secs(60),
    );
    assert!(show.status.success(), "{}", text(&show.stderr));
}
