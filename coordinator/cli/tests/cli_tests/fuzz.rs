//! The fault budget of issue 29 for the CLI and config surface: generated
//! hostile configs and states, each run through the real binary, must end
//! as a clean success or a clean refusal (exit 0, 1 or clap's 2) with an
//! error that names where it is, never a panic, an abort or a hang. The
//! decoders have their own proptests in the library; this covers what a
//! user types. Deterministic: a fixed-seed generator picks the cases, so a
//! failure names a case that reproduces.

use std::process::{Command, Output};

/// SplitMix64: a fixed, documented sequence (the cases must not change
/// with a dependency's version).
struct Cases(u64);

impl Cases {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn pick<'a, T>(&mut self, from: &'a [T]) -> &'a T {
        &from[(self.next() % from.len() as u64) as usize]
    }
}

/// Values a careless or hostile user puts where a number, string or
/// array belongs.
const HOSTILE: &[&str] = &[
    "-1",
    "0",
    "-0.0",
    "1e308",
    "-1e308",
    "nan",
    "inf",
    "-inf",
    "18446744073709551616",
    "1000000000000",
    "4294967297",
    "0.0000001",
    "\"x\"",
    "\"\"",
    "true",
    "[]",
    "[1.0]",
    "[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]",
    "[\"a\", 1]",
    "{ a = 1 }",
    "\"../../etc/passwd\"",
    "\"sha256:zz\"",
];

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tandem"))
        .args(args)
        .output()
        .expect("run tandem")
}

/// A clean end: exit 0, 1 (refused with `error: ...`) or 2 (clap's usage
/// error), nothing on stderr that a panic or an abort prints.
fn assert_clean(case: &str, o: &Output) {
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        matches!(o.status.code(), Some(0..=2)) && !e.contains("panicked") && !e.contains("RUST_BACKTRACE"),
        "{case}: {:?}\n{e}",
        o.status
    );
    if o.status.code() == Some(1) {
        assert!(e.starts_with("error: "), "{case}: {e}");
    }
}

#[test]
fn hostile_configs_are_refused_by_name_never_crash() {
    let tiny = run(&["config", "show", "--preset", "tiny"]);
    let tiny = String::from_utf8(tiny.stdout).unwrap();
    let fields: Vec<(usize, String)> = tiny
        .lines()
        .enumerate()
        .filter_map(|(i, l)| {
            let l = l.trim_start_matches("# ");
            let (k, _) = l.split_once(" = ")?;
            (!k.contains(' ') && !k.starts_with('#')).then(|| (i, k.to_string()))
        })
        .collect();
    assert!(fields.len() > 40, "{} fields", fields.len());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("c.toml");
    let mut g = Cases(29);
    let (mut refused, mut accepted) = (0, 0);
    for case in 0..300 {
        let mut lines: Vec<String> = tiny.lines().map(String::from).collect();
        let (i, key) = g.pick(&fields).clone();
        // One to three edits: a hostile value, a deleted field, a
        // duplicate, an unknown key beside it.
        let what = match g.next() % 4 {
            0 | 1 => {
                let v = g.pick(HOSTILE);
                lines[i] = format!("{key} = {v}");
                format!("{key} = {v}")
            }
            2 => {
                lines[i] = String::new();
                format!("{key} deleted")
            }
            _ => {
                let v = g.pick(HOSTILE);
                lines.insert(i + 1, format!("{key}_x = {v}"));
                format!("unknown {key}_x = {v}")
            }
        };
        std::fs::write(&path, lines.join("\n")).unwrap();
        let o = run(&["config", "show", "--config", path.to_str().unwrap()]);
        let name = format!("case {case} ({what})");
        assert_clean(&name, &o);
        if o.status.success() {
            accepted += 1;
        } else {
            refused += 1;
            // The refusal says where: the field (or its section) or the line.
            let e = String::from_utf8_lossy(&o.stderr);
            let bare = key.trim_end_matches("_x");
            assert!(
                e.contains(bare) || e.contains("line") || e.contains("missing field"),
                "{name}: {e}"
            );
        }
    }
    // The generator reaches both ends (a deleted derived field or a
    // harmless value is accepted).
    assert!(
        refused > 150 && accepted > 0,
        "{refused} refused, {accepted} accepted"
    );
}

#[test]
fn hostile_states_and_counts_never_crash_a_query() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tandem_e2e::write_tiny_preset(dir.path(), "tiny.toml", 3);
    let store = dir.path().join("s");
    let store = store.to_str().unwrap();
    let o = run(&[
        "train", "--config", &cfg, "--job", "t", "--store", store, "--quiet",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let bundle = dir.path().join("t.bundle");
    let b = bundle.to_str().unwrap();
    let o = run(&[
        "policy",
        "export",
        "--strategy",
        "rollout",
        "--base",
        "t",
        "--rollout-futures",
        "4",
        "--store",
        store,
        "--out",
        b,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let numbers = [
        "0", "-0", "15", "-30", "7.5", "1e9", "-1e9", "nan", "inf", "-inf", "8.5", "4.5", "12.5", "1e-300",
        "x", "",
    ];
    let counts = [
        "0",
        "1",
        "3",
        "4",
        "5",
        "-1",
        "1e3",
        "99999999999999999999",
        "abc",
    ];
    let mut g = Cases(290);
    for case in 0..120 {
        let state: Vec<&str> = (0..9).map(|_| *g.pick(&numbers)).collect();
        // Mostly nine values; sometimes eight or ten.
        let n = match g.next() % 8 {
            0 => 8,
            1 => 10,
            _ => 9,
        };
        let mut st: Vec<&str> = state.iter().copied().cycle().take(n).collect();
        if g.next() % 3 == 0 {
            // A plausible state with one hostile coordinate.
            st = vec!["60", "10", "-90", "0", "-20", "70", "45", "15", "8.5"];
            let k = (g.next() % 9) as usize;
            st[k] = *g.pick(&numbers);
        }
        let state = st.join(",");
        let mut args = vec!["policy", "query", "--policy", b, "--state", &state];
        let decision = g.pick(&counts).to_string();
        let futures = g.pick(&counts).to_string();
        if g.next() % 2 == 0 {
            args.extend(["--decision", &decision, "--futures", &futures]);
        }
        if g.next() % 4 == 0 {
            args.push("--strict");
        }
        let o = run(&args);
        assert_clean(&format!("case {case} ({args:?})"), &o);
    }
}
