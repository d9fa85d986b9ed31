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
