//! Inputs a hostile or careless user gives (issue 29): oversized and
//! unchecked policy files, special files as outputs, configs past their
//! bounds or with arrays of the wrong length. Each is refused with an
//! error naming what is wrong, a non-zero exit, and nothing written.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn tandem(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tandem"))
        .args(args)
        .output()
        .expect("run tandem")
}

fn ok(args: &[&str]) -> String {
    let o = tandem(args);
    assert!(
        o.status.success(),
        "tandem {args:?} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Fails cleanly: exit 1 (not an abort's 134 or a signal), the message.
fn refused(args: &[&str]) -> String {
    let o = tandem(args);
    let e = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(1), "tandem {args:?}: {e}");
    e
}

fn p(path: &Path) -> &str {
    path.to_str().expect("temp paths are UTF-8")
}

/// A tiny job `t` in `dir/store`, exported to `dir/t.tdp` (the `.tdp`
/// format of earlier releases, which still loads and flies).
fn trained(dir: &Path) -> (String, PathBuf) {
    let cfg = tandem_e2e::write_tiny_preset(dir, "tiny.toml", 20240601);
    let store = p(&dir.join("store")).to_string();
    ok(&[
        "train", "--config", &cfg, "--job", "t", "--store", &store, "--quiet",
    ]);
    let tdp = dir.join("t.tdp");
    ok(&[
        "policy",
        "export",
        "t",
        "--tdp",
        "--store",
        &store,
        "--out",
        p(&tdp),
    ]);
    (store, tdp)
}

const STATE: &str = "60,10,-90,0,-20,70,45,15,8.5";

/// Each kind of special file, made in `dir`: (path, the kind's name).
/// A device node only where `mknod` is allowed (it needs privileges).
fn special_files(dir: &Path, stem: &str, ext: &str) -> Vec<(PathBuf, &'static str)> {
    let target = dir.join(format!("{stem}-target.{ext}"));
    std::fs::write(&target, b"keep").unwrap();
    let link = dir.join(format!("{stem}-link.{ext}"));
    std::os::unix::fs::symlink(&target, &link).unwrap();
    let fifo = dir.join(format!("{stem}-fifo.{ext}"));
    assert!(Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    let mut v = vec![(link, "a symbolic link"), (fifo, "a FIFO")];
    let dev = dir.join(format!("{stem}-dev.{ext}"));
    let made = Command::new("mknod")
        .args([p(&dev), "c", "1", "3"])
        .output()
        .is_ok_and(|o| o.status.success());
    if made {
        v.push((dev, "a character device"));
    }
    v
}

fn kind(path: &Path) -> std::fs::FileType {
    std::fs::symlink_metadata(path).unwrap().file_type()
}

/// Policy files are read with a limit and their header first; a schema-2
/// file (no checksum) is refused unless accepted. `/dev/zero` used to be
/// read forever, a 3 GB sparse file whole before its magic was checked.
#[test]
fn policy_files_are_bounded_checked_first_and_schema_2_needs_a_flag() {
    let dir = tempfile::tempdir().unwrap();
    let (_, tdp) = trained(dir.path());
    let query = |policy: &str, extra: &[&str]| {
        let mut a = vec!["policy", "query", "--policy", policy, "--state", STATE];
        a.extend_from_slice(extra);
        a.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let run = |a: &[String]| refused(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let e = run(&query("/dev/zero", &[]));
    assert!(e.contains("--policy /dev/zero") && e.contains("magic"), "{e}");
    // A valid header on a 3 GB sparse file: refused by its size, unread.
    let bytes = std::fs::read(&tdp).unwrap();
    let huge = dir.path().join("huge.tdp");
    std::fs::write(&huge, &bytes[..12]).unwrap();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&huge)
        .unwrap()
        .set_len(3 << 30)
        .unwrap();
    let e = run(&query(p(&huge), &[]));
    assert!(
        e.contains(&(3u64 << 30).to_string()) && e.contains("over the limit"),
        "{e}"
    );
    // Schema 2: the same body without the checksum trailer.
    let mut old = bytes[..8].to_vec();
    old.extend_from_slice(&2u32.to_le_bytes());
    old.extend_from_slice(&bytes[12..bytes.len() - 32]);
    let legacy = dir.path().join("legacy.tdp");
    std::fs::write(&legacy, &old).unwrap();
    let e = run(&query(p(&legacy), &[]));
    assert!(
        e.contains("schema 2") && e.contains("no checksum") && e.contains("--accept-unchecked-policy"),
        "{e}"
    );
    let a = query(p(&legacy), &["--accept-unchecked-policy"]);
    let accepted = ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(
        accepted,
        ok(&["policy", "query", "--policy", p(&tdp), "--state", STATE])
    );
    // fly reads it through the same function, before anything else.
    let log = dir.path().join("fly.jsonl");
    let e = refused(&[
        "fly",
        "--policy",
        p(&legacy),
        "--preset",
        "tiny",
        "--listen",
        "127.0.0.1:0",
        "--log",
        p(&log),
    ]);
    assert!(e.contains("--accept-unchecked-policy"), "{e}");
    assert!(!log.exists());
}

/// Every command that writes a file the user names refuses a symlink, a
/// FIFO or a device node there, before anything is written, and leaves
/// it as it was (the atomic rename used to replace it with a plain file,
/// exit 0). An eval refused after its checks leaves no `--out` directory.
#[test]
fn outputs_refuse_special_files_and_a_refused_eval_leaves_no_directory() {
    let dir = tempfile::tempdir().unwrap();
    let (store, tdp) = trained(dir.path());
    let csv = dir.path().join("sim.csv");
    let sim = |extra: &[&str]| {
        let mut a = v(&[
            "simulate", "--job", "t", "--store", &store, "--steps", "3", "--seed", "1",
        ]);
        a.extend(v(extra));
        a
    };
    let uav = |extra: &[&str]| {
        let mut a = v(&[
            "sample",
            "uav",
            "--roll",
            "0",
            "--setpoint",
            "15",
            "--n",
            "3",
            "--seed",
            "1",
        ]);
        a.extend(v(extra));
        a
    };
    // (flag, extension, the command line writing there)
    type Writer<'a> = (&'a str, &'a str, Box<dyn Fn(&str) -> Vec<String> + 'a>);
    let writers: Vec<Writer> = vec![
        (
            "--out",
            "tdp",
            Box::new(|o| v(&["policy", "export", "t", "--store", &store, "--out", o])),
        ),
        ("--out", "csv", Box::new(|o| sim(&["--out", o]))),
        (
            "--plot",
            "svg",
            Box::new(|o| sim(&["--out", p(&csv), "--plot", o])),
        ),
        (
            "--out",
            "csv",
            Box::new(|o| v(&["roll-library", "--preset", "tiny", "--out", o])),
        ),
        ("--out", "csv", Box::new(|o| uav(&["--out", o]))),
        ("--plot", "svg", Box::new(|o| uav(&["--plot", o]))),
        (
            "--json",
            "json",
            Box::new(|o| {
                v(&[
                    "diagnose",
                    "--job",
                    "t",
                    "--base",
                    "coordinated",
                    "--store",
                    &store,
                    "--runs",
                    "2",
                    "--json",
                    o,
                ])
            }),
        ),
        (
            "--log",
            "jsonl",
            Box::new(|o| {
                v(&[
                    "fly",
                    "--policy",
                    p(&tdp),
                    "--preset",
                    "tiny",
                    "--listen",
                    "127.0.0.1:0",
                    "--log",
                    o,
                ])
            }),
        ),
        (
            "--out",
            "d",
            Box::new(|o| v(&["eval", "--job", "t", "--store", &store, "--runs", "2", "--out", o])),
        ),
    ];
    for (i, (flag, ext, args)) in writers.iter().enumerate() {
        for (path, what) in special_files(dir.path(), &format!("w{i}"), ext) {
            let before = kind(&path);
            let a = args(p(&path));
            let e = refused(&a.iter().map(String::as_str).collect::<Vec<_>>());
            assert!(
                e.contains(&format!("{flag} {}", p(&path))) && e.contains(what),
                "{a:?}: {e}"
            );
            assert_eq!(kind(&path), before, "{a:?} changed {what}");
        }
        assert_eq!(
            std::fs::read(dir.path().join(format!("w{i}-target.{ext}"))).unwrap(),
            b"keep"
        );
    }
    assert!(!csv.exists());
    // Refused after its first checks (a rollout base that is not there).
    let out = dir.path().join("new-eval-dir");
    let e = refused(&[
        "eval",
        "--job",
        "t",
        "--store",
        &store,
        "--runs",
        "2",
        "--out",
        p(&out),
        "--rollout",
        "nope",
    ]);
    assert!(e.contains("--rollout nope"), "{e}");
    assert!(!out.exists(), "a refused eval created {}", out.display());
}

fn v(a: &[&str]) -> Vec<String> {
    a.iter().map(|s| s.to_string()).collect()
}

/// A config past a size bound or with an array of the wrong length fails
/// at load through every command that reads one, naming the field (they
/// used to abort allocating, or load the array cut to its length).
#[test]
fn configs_past_their_bounds_or_with_wrong_arrays_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(tandem_e2e::write_tiny_preset(dir.path(), "t.toml", 1)).unwrap();
    let cases = [
        (
            "\nhorizon = 3\n",
            "\nhorizon = 1000000000\n",
            "timing.horizon",
            "1000000000",
        ),
        (
            "\nsamples = 200\n",
            "\nsamples = 1000000000\n",
            "uncoordinated.samples",
            "over the bound",
        ),
        (
            "    1,\n]\npoints_per_cell",
            "    1,\n    1,\n]\npoints_per_cell",
            "partition.cells",
            "exactly 7 values, got 8",
        ),
        (
            "wn = [\n    3.5,\n",
            "wn = [\n    3.5,\n    4.0,\n",
            "roll_library.wn",
            "exactly 2 values, got 3",
        ),
    ];
    for (i, (from, to, field, what)) in cases.iter().enumerate() {
        assert!(text.contains(from), "{from:?} not in\n{text}");
        let path = dir.path().join(format!("c{i}.toml"));
        std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
        let store = dir.path().join(format!("s{i}"));
        for args in [
            vec!["config", "show", "--config", p(&path)],
            vec![
                "train",
                "--config",
                p(&path),
                "--job",
                "j",
                "--store",
                p(&store),
                "--quiet",
            ],
        ] {
            let e = refused(&args);
            assert!(e.contains(field) && e.contains(what), "{args:?}: {e}");
        }
    }
}

/// PEM files (TLS certificate and key, a CA bundle) are read with a
/// limit too: `/dev/zero` used to be read until memory ran out.
#[test]
fn pem_files_are_read_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("s");
    let e = refused(&[
        "train",
        "--preset",
        "tiny",
        "--job",
        "j",
        "--store",
        p(&store),
        "--quiet",
        "--tls-cert",
        "/dev/zero",
        "--tls-key",
        "/dev/zero",
    ]);
    assert!(
        e.contains("--tls-cert /dev/zero") && e.contains("over the limit"),
        "{e}"
    );
    let o = Command::new(env!("CARGO_BIN_EXE_tandem"))
        .args([
            "status",
            "--coordinator",
            "https://127.0.0.1:9",
            "--ca-cert",
            "/dev/zero",
        ])
        .env("TANDEM_TOKEN", "t")
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("--ca-cert /dev/zero") && e.contains("over the limit"),
        "{e}"
    );
}

/// `tandem sample uav` of `n` samples on the tiny preset with `seed`.
fn sample_uav<'a>(n: &'a str, seed: &'a str) -> Vec<&'a str> {
    vec![
        "sample",
        "uav",
        "--preset",
        "tiny",
        "--roll",
        "0",
        "--setpoint",
        "0",
        "--n",
        n,
        "--seed",
        seed,
    ]
}

/// A server on loopback that answers every connection with an HTTP/1.1
/// error, as a web server on the wrong port would: its address.
fn http1_server() -> String {
    use std::io::{Read, Write};
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    std::thread::spawn(move || {
        for mut s in l.incoming().flatten() {
            // Like a web server: answer the request line, then let the
            // client read the answer before the connection goes.
            std::thread::spawn(move || {
                let mut buf = [0u8; 1024];
                let _ = s.read(&mut buf);
                let _ = s
                    .write_all(b"HTTP/1.1 400 Bad Request\r\ncontent-length: 0\r\nconnection: close\r\n\r\n");
                std::thread::sleep(std::time::Duration::from_secs(2));
            });
        }
    });
    format!("http://{addr}")
}

/// The weak messages of issue 29, each now naming what is wrong.
#[test]
fn weak_inputs_get_messages_that_name_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    // An empty store location.
    let e = refused(&["policy", "list", "--store", ""]);
    assert!(e.contains("store \"\": empty: give a directory"), "{e}");
    // A job name over the limit: the limit named, the name not echoed.
    let long = "a".repeat(10_000);
    let store = dir.path().join("s");
    let e = refused(&[
        "train",
        "--preset",
        "tiny",
        "--job",
        &long,
        "--store",
        p(&store),
        "--quiet",
    ]);
    assert!(
        e.contains("(10000 bytes)") && e.contains("1 to 128") && e.len() < 500,
        "{e}"
    );
    // A FIFO nobody writes to, as the config: refused at once, not a hang.
    let fifo = dir.path().join("config.fifo");
    assert!(Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    let e = refused(&["config", "show", "--config", p(&fifo)]);
    assert!(e.contains("a FIFO with no writer"), "{e}");
    // A negative seed: named as a seed, not as an unexpected argument.
    let o = tandem(&sample_uav("1", "-1"));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("--seed") && e.contains("a seed is an integer from 0"),
        "{e}"
    );
    // `status` at a server that does not speak gRPC: a sentence, at once.
    let url = http1_server();
    let started = std::time::Instant::now();
    let o = Command::new(env!("CARGO_BIN_EXE_tandem"))
        .args(["status", "--coordinator", &url])
        .env("TANDEM_TOKEN", "t")
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("does not speak gRPC"), "{e}");
    assert!(started.elapsed() < std::time::Duration::from_secs(30));
}

/// `--quiet` is errors only; the per-step lines have their own flag.
#[test]
fn quiet_training_prints_nothing_but_its_result() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("s");
    let run = |job: &str, flag: &str| {
        let o = tandem(&[
            "train",
            "--preset",
            "tiny",
            "--job",
            job,
            "--store",
            p(&store),
            "--workers",
            "1",
            flag,
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        (
            String::from_utf8_lossy(&o.stdout).into_owned(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let (out, err) = run("q", "--quiet");
    assert!(err.is_empty(), "--quiet printed: {err}");
    assert!(out.contains("digest "), "{out}");
    let (_, err) = run("l", "--log-lines");
    assert!(err.contains("INFO") && err.contains("worker registered"), "{err}");
}

/// Output into a pipe its reader closed (`tandem ... | head -1`) ends
/// the process quietly (SIGPIPE), never with a panic's backtrace.
#[test]
fn a_closed_output_pipe_ends_quietly() {
    use std::io::Read;
    use std::process::Stdio;
    let mut child = Command::new(env!("CARGO_BIN_EXE_tandem"))
        .args(sample_uav("200000", "1"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = child.stdout.take().unwrap();
    let mut first = [0u8; 16];
    out.read_exact(&mut first).unwrap();
    drop(out);
    let o = child.wait_with_output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !e.contains("panicked") && o.status.code() != Some(101),
        "{:?}: {e}",
        o.status
    );
    // A command's result lines, their reader gone before they are written.
    let dir = tempfile::tempdir().unwrap();
    let (store, _) = trained(dir.path());
    let out = dir.path().join("t.bundle");
    let mut child = Command::new(env!("CARGO_BIN_EXE_tandem"))
        .args(["policy", "export", "t", "--store", &store, "--out", p(&out)])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success() && !e.contains("panicked"),
        "{:?}: {e}",
        o.status
    );
    assert!(out.exists());
}
