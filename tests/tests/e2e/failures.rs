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
    // Refused before the job is opened: nothing in the store (issue 29).
    let written = walk(std::path::Path::new(&s.store));
    assert!(written.is_empty(), "a refused start wrote {written:?}");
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

/// The blob path of `hex` in the file store at `store`.
fn blob_path(store: &str, hex: &str) -> std::path::PathBuf {
    std::path::Path::new(store).join("blobs/sha256").join(hex)
}

fn sha256_file(path: &std::path::Path) -> String {
    tandem::store::sha256_hex(&std::fs::read(path).expect("read blob"))
}

/// Every blob the newest manifest of `job` names, and for an uncoordinated
/// job the value tables its steps name: (what, hex).
fn job_blobs(store: &str, job: &str) -> Vec<(String, String)> {
    let m = latest_manifest(store, job).expect("manifest");
    let s = |v: &serde_json::Value| v.as_str().expect("blob name").to_string();
    let mut out = vec![
        ("config".to_string(), s(&m["config_blob"])),
        ("roll library".to_string(), s(&m["roll_library_blob"])),
        ("policy".to_string(), s(&m["policy_blob"])),
    ];
    for (k, h) in m["steps"].as_object().expect("steps") {
        out.push((format!("step {k}"), s(h)));
        if m["kind"] == "uncoordinated" {
            let bytes = std::fs::read(blob_path(store, &s(h))).expect("step index");
            let k: usize = k.parse().expect("step number");
            let t = tandem::uncoordinated::StepTables::from_bytes(&bytes, k).expect("step index");
            for (a, h) in t.tables.iter().enumerate() {
                out.push((format!("step {k} altitude {a} table"), h.clone()));
            }
        }
    }
    out
}

/// One way to damage an object's bytes.
type Damage = Box<dyn Fn(&mut Vec<u8>)>;

/// The ways one object is damaged: a flipped byte at the start, middle and
/// end, and cuts to nothing, one byte and half.
fn damages(len: usize) -> Vec<(String, Damage)> {
    let mut out: Vec<(String, Damage)> = Vec::new();
    for at in [0, len / 2, len - 1] {
        out.push((format!("byte {at} flipped"), Box::new(move |b| b[at] ^= 0x20)));
    }
    for cut in [0, 1, len / 2] {
        out.push((format!("cut to {cut} bytes"), Box::new(move |b| b.truncate(cut))));
    }
    out
}

/// Damages each object of a complete job in turn, the ways of [`damages`]
/// `ways` picks for it (by what it is): `store verify`
/// must name it and advise `--resume`, and `train --resume` must repair
/// it bit for bit (the same blob under the same name, the same digest),
/// after which verify passes.
fn damage_and_repair(s: &Setup, job: &str, train: &[&str], digest: &str, ways: &dyn Fn(&str) -> Vec<usize>) {
    let verify = ["store", "verify", "--store", &s.store, "--job", job];
    for (what, hex) in job_blobs(&s.store, job) {
        let path = blob_path(&s.store, &hex);
        let good = std::fs::read(&path).expect("blob");
        let picked = ways(&what);
        let chosen: Vec<_> = damages(good.len())
            .into_iter()
            .enumerate()
            .filter(|(i, _)| picked.contains(i))
            .map(|(_, w)| w)
            .collect();
        for (how, damage) in chosen {
            let mut bad = good.clone();
            damage(&mut bad);
            std::fs::write(&path, &bad).expect("damage blob");
            let case = format!("{what} ({hex}), {how}");
            let v = tandem(&verify, Duration::from_secs(60));
            let report = text(&v.stdout);
            assert!(!v.status.success(), "{case}: {report}");
            assert!(
                report.contains(&format!("  {what}: object blobs/sha256/{hex}")),
                "{case}: {report}"
            );
            assert!(
                text(&v.stderr).contains("--resume"),
                "{case}: {}",
                text(&v.stderr)
            );
            let out = tandem(train, LONG);
            assert!(out.status.success(), "{case}: {}", text(&out.stderr));
            assert_eq!(digest_of(&out).as_deref(), Some(digest), "{case}");
            assert_eq!(sha256_file(&path), hex, "{case}: not repaired under its name");
            let v = tandem(&verify, Duration::from_secs(60));
            assert!(v.status.success(), "{case}: {}", text(&v.stdout));
            // Repaired, it stays so: the next resume finds nothing to do.
            let out = tandem(train, LONG);
            assert!(
                text(&out.stdout).contains("is complete"),
                "{case}: {}",
                text(&out.stdout)
            );
        }
    }
}

#[test]
fn every_damaged_object_of_a_complete_job_is_repaired_by_resume() {
    // Issue 29: with the policy intact, a damaged step of a complete job
    // was reported by `store verify` with "--resume repairs it", and
    // `--resume` said "complete" and repaired nothing, however often run.
    let _g = serial();
    let s = setup(35);
    let train = [
        "train",
        "--config",
        &s.config,
        "--store",
        &s.store,
        "--job",
        "dmg2",
        "--workers",
        "1",
        "--quiet",
    ];
    let out = tandem(&train, LONG);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(digest_of(&out).as_deref(), Some(s.reference.as_str()));
    let mut resume = train.to_vec();
    resume.push("--resume");
    // Every way for a step, a flipped byte and a cut for the others.
    let ways = |what: &str| {
        if what == "step 0" {
            (0..6).collect()
        } else {
            vec![1, 5]
        }
    };
    damage_and_repair(&s, "dmg2", &resume, &s.reference, &ways);
}

#[test]
fn damaged_step_tables_of_a_complete_uncoordinated_job_are_repaired() {
    // Only the lowest step's tables used to be read back on resume: a
    // later step's damaged table was reported by verify and never repaired.
    let _g = serial();
    let s = Setup::new(&tiny_uncoordinated_config(36), |_| String::new());
    let train = [
        "train",
        "--config",
        &s.config,
        "--store",
        &s.store,
        "--job",
        "unc",
        "--baseline",
        "uncoordinated",
        "--workers",
        "1",
        "--quiet",
    ];
    let out = tandem(&train, LONG);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let digest = digest_of(&out).expect("digest");
    // The steps and their tables, one flipped byte each (the other
    // objects are a coordinated job's, tested above).
    let ways = |what: &str| {
        if what.starts_with("step ") {
            vec![1]
        } else {
            vec![]
        }
    };
    damage_and_repair(&s, "unc", &train, &digest, &ways);
}

/// The newest manifest file of `job` and its bytes.
fn newest_manifest_file(store: &str, job: &str) -> (std::path::PathBuf, Vec<u8>) {
    let dir = std::path::Path::new(store)
        .join("jobs")
        .join(job)
        .join("manifest");
    let mut names: Vec<_> = std::fs::read_dir(dir)
        .expect("manifest directory")
        .map(|e| e.expect("entry").path())
        .collect();
    names.sort();
    let p = names.pop().expect("a manifest");
    let b = std::fs::read(&p).expect("manifest");
    (p, b)
}

#[test]
fn a_truncated_or_relabelled_newest_manifest_is_set_aside_by_resume() {
    // Issue 29: verify advised --resume for a truncated newest manifest,
    // and resume and train failed until the file was deleted by hand; and
    // another job's manifest relabelled as this job's passed verify.
    let _g = serial();
    let s = setup(37);
    let train = |job: &str, extra: &[&str]| {
        let mut a = vec!["--workers", "1", "--quiet"];
        a.extend_from_slice(extra);
        train_job(&s, job, &a, LONG)
    };
    let out = train("mf", &[]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(digest_of(&out).as_deref(), Some(s.reference.as_str()));
    // Another job with other inputs, whose manifest is relabelled below.
    let other = Setup::new(&tiny_config(38), |_| String::new());
    let out = train_job(&other, "other", &["--workers", "1", "--quiet"], LONG);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let verify = ["store", "verify", "--store", &s.store, "--job", "mf"];
    let (_, full) = newest_manifest_file(&s.store, "mf");
    let (_, foreign) = newest_manifest_file(&other.store, "other");
    let mut cases: Vec<(String, Vec<u8>)> = [0, 1, full.len() / 2, full.len() - 2]
        .into_iter()
        .map(|cut| (format!("cut to {cut} bytes"), full[..cut].to_vec()))
        .collect();
    cases.push(("another job's, copied".into(), foreign.clone()));
    for resume in [true, false] {
        for (how, bytes) in &cases {
            let (path, _) = newest_manifest_file(&s.store, "mf");
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            let version: u64 = name.trim_end_matches(".json").parse().unwrap();
            // Relabelled to this job and version: only its history tells.
            let bytes = if how.starts_with("another") && !resume {
                let mut m: serde_json::Value = serde_json::from_slice(&foreign).unwrap();
                m["job"] = "mf".into();
                m["version"] = version.into();
                serde_json::to_vec_pretty(&m).unwrap()
            } else {
                bytes.clone()
            };
            std::fs::write(&path, &bytes).unwrap();
            let case = format!("{how} (manifest {name}, resume {resume})");
            let v = tandem(&verify, Duration::from_secs(60));
            let report = text(&v.stdout);
            assert!(!v.status.success(), "{case}: {report}");
            assert!(
                report.contains(&format!("manifest: object jobs/mf/manifest/{name}")),
                "{case}: {report}"
            );
            assert!(text(&v.stderr).contains("--resume"), "{case}");
            // A read-only command names the damaged object.
            let show = tandem(
                &["policy", "show", "mf", "--store", &s.store],
                Duration::from_secs(60),
            );
            assert!(
                !show.status.success() && text(&show.stderr).contains(&name),
                "{case}: {}",
                text(&show.stderr)
            );
            let out = if resume {
                train("mf", &["--resume"])
            } else {
                train("mf", &[])
            };
            assert!(out.status.success(), "{case}: {}", text(&out.stderr));
            assert_eq!(digest_of(&out).as_deref(), Some(s.reference.as_str()), "{case}");
            // Kept beside the log, not deleted.
            let aside = walk(&std::path::Path::new(&s.store).join("jobs/mf/damaged"));
            assert!(
                aside
                    .iter()
                    .any(|p| std::fs::read(p).ok().as_deref() == Some(&bytes[..])),
                "{case}: not kept in {aside:?}"
            );
            let v = tandem(&verify, Duration::from_secs(60));
            assert!(v.status.success(), "{case}: {}", text(&v.stdout));
            let show = tandem(
                &["policy", "show", "mf", "--store", &s.store],
                Duration::from_secs(60),
            );
            assert!(show.status.success(), "{case}: {}", text(&show.stderr));
        }
    }
}

#[test]
fn refused_starts_write_nothing_and_verify_tells_never_started() {
    // Issue 29: a start refused for its listen address (or TLS files) used
    // to open the job first, leaving blobs and a live lease, and verify
    // then reported a job without a manifest as damaged.
    let _g = serial();
    let s = setup(39);
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let out = train_job(
        &s,
        "busy",
        &["--workers", "1", "--listen", &addr],
        Duration::from_secs(60),
    );
    let err = text(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("--listen") && err.contains("cannot bind"), "{err}");
    let store = std::path::Path::new(&s.store);
    let written: Vec<_> = walk(store);
    assert!(written.is_empty(), "a refused start wrote {written:?}");
    // The same job then starts at once: no lease left to wait out.
    let out = train_job(&s, "busy", &["--workers", "1", "--quiet"], LONG);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(digest_of(&out).as_deref(), Some(s.reference.as_str()));
    // A job that has a lease but no manifest (a start stopped before its
    // first commit) is "never started", not damage.
    let lease = store.join("jobs/stopped/lease");
    std::fs::create_dir_all(&lease).unwrap();
    std::fs::write(lease.join("00000000000000000001.json"), b"{}").unwrap();
    let v = tandem(&["store", "verify", "--store", &s.store], Duration::from_secs(60));
    let report = text(&v.stdout);
    assert!(v.status.success(), "{report}");
    assert!(report.contains("job stopped: never started"), "{report}");
    assert!(report.contains("job busy: ok"), "{report}");
    // A job named that has nothing at all is not found.
    let v = tandem(
        &["store", "verify", "--store", &s.store, "--job", "absent"],
        Duration::from_secs(60),
    );
    assert!(!v.status.success() && text(&v.stdout).contains("job absent: not found"));
}

/// Every file under `dir` (none if it does not exist).
fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for e in rd.flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}
