//! `tandem eval` and `tandem simulate` end to end on a tiny trained job.

use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;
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
        "tandem {args:?} failed: {}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn err(args: &[&str]) -> String {
    let o = tandem(args);
    assert!(
        !o.status.success(),
        "tandem {args:?} unexpectedly succeeded: {}",
        String::from_utf8_lossy(&o.stdout)
    );
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn p(path: &Path) -> &str {
    path.to_str().expect("temp paths are UTF-8")
}

/// The quick preset shrunk to seconds (as in train_cli.rs): 3 steps, 16
/// cells of 150 points.
fn tiny_config(dir: &Path) -> String {
    tandem_e2e::write_tiny_preset(dir, "tiny.toml", 20240601)
}

/// Trains the tiny job `t` into `dir/store`.
fn trained(dir: &Path) -> String {
    let cfg = tiny_config(dir);
    let store = dir.join("store");
    ok(&[
        "train",
        "--config",
        &cfg,
        "--job",
        "t",
        "--store",
        p(&store),
        "--quiet",
    ]);
    p(&store).to_string()
}

/// CSV rows as maps from column name to text.
fn csv(path: &Path) -> Vec<BTreeMap<String, String>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), header.len(), "{l}");
            header
                .iter()
                .cloned()
                .zip(f.iter().map(|s| s.to_string()))
                .collect()
        })
        .collect()
}

fn num(row: &BTreeMap<String, String>, k: &str) -> f64 {
    row[k].parse().unwrap_or_else(|_| panic!("{k} = {}", row[k]))
}

/// Equal up to the last bits serde_json's (not correctly rounded) float
/// parser may lose; the files themselves hold shortest round-trip decimals.
fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-14 * a.abs().max(b.abs())
}

/// Width and height of a PNG (signature, then the IHDR chunk).
fn png_size(bytes: &[u8]) -> (u32, u32) {
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
    assert_eq!(&bytes[12..16], b"IHDR");
    let be = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
    (be(&bytes[16..20]), be(&bytes[20..24]))
}

/// Width and height attributes of an SVG's root element.
fn svg_size(text: &str) -> (u32, u32) {
    let start = text.find("<svg").expect("an <svg> element");
    let tag = &text[start..start + text[start..].find('>').unwrap()];
    let attr = |name: &str| -> u32 {
        let k = tag
            .find(&format!(" {name}=\""))
            .unwrap_or_else(|| panic!("{name} in {tag}"))
            + name.len()
            + 3;
        tag[k..k + tag[k..].find('"').unwrap()].parse().unwrap()
    };
    assert!(text.trim_end().ends_with("</svg>"), "a complete SVG");
    (attr("width"), attr("height"))
}

const FIGURES: [(&str, (u32, u32)); 7] = [
    ("trajectories", (1400, 720)),
    ("sample_run", (1400, 1050)),
    ("mean_cost_hist", (1100, 650)),
    ("step_cost_hist", (1100, 650)),
    ("separation_hist", (1100, 650)),
    ("range_density", (1300, 1200)),
    ("transient", (1400, 650)),
];

#[test]
fn eval_writes_a_consistent_report_and_simulate_replays_its_runs() {
    let dir = tempfile::tempdir().unwrap();
    let store = trained(dir.path());
    let out = dir.path().join("eval");
    let (runs, transient_runs) = (6usize, 9usize);
    let stdout = ok(&[
        "eval",
        "--job",
        "t",
        "--store",
        &store,
        "--runs",
        &runs.to_string(),
        "--transient-runs",
        &transient_runs.to_string(),
        "--seed",
        "5",
        "--raw",
        "--quiet",
        "--out",
        p(&out),
    ]);
    assert!(stdout.contains("coordinated - standoff"), "{stdout}");

    // Every file, figures valid PNG and SVG of the intended size.
    for (stem, size) in FIGURES {
        let png = std::fs::read(out.join(format!("{stem}.png"))).unwrap();
        assert_eq!(png_size(&png), size, "{stem}.png");
        let svg = std::fs::read_to_string(out.join(format!("{stem}.svg"))).unwrap();
        assert_eq!(svg_size(&svg), size, "{stem}.svg");
    }
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let figs: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("figures.json")).unwrap()).unwrap();
    let names: Vec<&str> = summary["strategies"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["coordinated", "standoff", "greedy"]);
    assert_eq!(summary["labels"]["job"], "t");
    let plan = &summary["plan"];
    let (steps, warmup) = (
        plan["steps"].as_u64().unwrap() as usize,
        plan["warmup"].as_u64().unwrap() as usize,
    );
    let steady = steps - warmup;

    // Statistics recomputed from the raw dumps.
    let run_rows = csv(&out.join("runs.csv"));
    let step_rows = csv(&out.join("steps.csv"));
    let transient_rows = csv(&out.join("transient.csv"));
    for (i, name) in names.iter().enumerate() {
        let s = &summary["strategies"][i];
        assert_eq!(s["runs"].as_u64().unwrap() as usize, runs);
        let mine: Vec<_> = step_rows.iter().filter(|r| r["strategy"] == *name).collect();
        assert_eq!(mine.len(), runs * steady);
        // Per-run means from the steps, then their mean (= runs.csv, = summary).
        let mut per_run = vec![0.0; runs];
        for r in &mine {
            per_run[num(r, "run") as usize] += num(r, "cost") / steady as f64;
        }
        let from_runs: Vec<f64> = run_rows
            .iter()
            .filter(|r| r["strategy"] == *name)
            .map(|r| num(r, "mean_cost"))
            .collect();
        for (a, b) in per_run.iter().zip(&from_runs) {
            assert!((a - b).abs() < 1e-9 * b, "{name}: run mean {a} vs {b}");
        }
        let mean = per_run.iter().sum::<f64>() / runs as f64;
        let got = s["mean"].as_f64().unwrap();
        assert!(
            (mean - got).abs() < 1e-9 * got,
            "{name}: mean {mean} vs summary {got}"
        );
        let mut costs: Vec<f64> = mine.iter().map(|r| num(r, "cost")).collect();
        costs.sort_by(f64::total_cmp);
        let exact = costs[(0.98 * costs.len() as f64).ceil() as usize - 1];
        let p98 = s["p98_step"].as_f64().unwrap();
        assert!(
            (p98 / exact - 1.0).abs() < 1e-3,
            "{name}: p98 {p98} vs exact {exact}"
        );
        let thr = plan["cost_threshold"].as_f64().unwrap();
        let over = costs.iter().filter(|c| **c > thr).count() as f64 / costs.len() as f64;
        assert!((over - s["over_threshold_freq"].as_f64().unwrap()).abs() < 1e-12);

        // The figures' series are the summary's data.
        let hist_runs: u64 = figs["mean_cost"]["counts"][i]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c.as_u64().unwrap())
            .sum();
        assert_eq!(
            hist_runs as usize, runs,
            "{name}: time-averaged cost histogram counts every run once"
        );
        let sep: u64 = figs["separation"]["counts"][i]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c.as_u64().unwrap())
            .sum();
        assert_eq!(sep as usize, runs * steady);
        // Transient mean at the last step from the raw transient costs.
        let t = &figs["transient"][i];
        let last = t["mean"].as_array().unwrap().len() - 1;
        let col: Vec<f64> = transient_rows
            .iter()
            .filter(|r| r["strategy"] == *name && num(r, "step") as usize == last)
            .map(|r| num(r, "cost"))
            .collect();
        assert_eq!(col.len(), transient_runs);
        let m = col.iter().sum::<f64>() / col.len() as f64;
        assert!((t["mean"][last].as_f64().unwrap() - m).abs() < 1e-9 * m);
        // The sample run's costs after warm-up are run 0's raw steps.
        let sample = &figs["samples"][i];
        assert_eq!(sample["run"], 0);
        let sc = sample["cost"].as_array().unwrap();
        for r in mine.iter().filter(|r| r["run"] == "0") {
            let k = num(r, "step") as usize;
            if k < sc.len() {
                assert!(close(sc[k].as_f64().unwrap(), num(r, "cost")), "{name} step {k}");
            }
        }
    }
    // Common random numbers: every strategy's sample sees the same target.
    let target = &figs["samples"][0]["target"];
    assert!(target.as_array().unwrap().len() > 80, "3 minutes of samples");
    for i in 1..names.len() {
        assert_eq!(&figs["samples"][i]["target"], target);
    }

    // Reports: tables and figures; the HTML embeds every figure.
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    for (stem, _) in FIGURES {
        assert!(md.contains(&format!("({stem}.png)")), "report.md links {stem}");
        assert!(
            html.contains(&format!("<figure id=\"{stem}\">")),
            "report.html embeds {stem}"
        );
    }
    assert_eq!(html.matches("<svg").count(), FIGURES.len());
    assert!(!html.contains(" src="), "self-contained: no external images");
    assert!(
        md.contains("| coordinated |") && md.contains("coordinated - greedy"),
        "{md}"
    );

    // simulate replays steady-state run 0 of the same seed, for any strategy.
    let sim = |strategy: &str, file: &str| {
        let f = dir.path().join(file);
        let plot = dir.path().join(format!("{file}.png"));
        ok(&[
            "simulate",
            "--job",
            "t",
            "--store",
            &store,
            "--steps",
            "100",
            "--seed",
            "5",
            "--strategy",
            strategy,
            "--out",
            p(&f),
            "--plot",
            p(&plot),
        ]);
        assert_eq!(png_size(&std::fs::read(&plot).unwrap()), (1500, 900));
        csv(&f)
    };
    let a = sim("standoff", "standoff.csv");
    let b = sim("coordinated", "coordinated.csv");
    assert_eq!(a.len(), 101);
    let cols = ["target_x", "target_y", "target_heading_deg", "target_speed"];
    for (ra, rb) in a.iter().zip(&b) {
        for c in cols {
            assert_eq!(ra[c], rb[c], "common random numbers: {c} at step {}", ra["step"]);
        }
    }
    let standoff_sample = figs["samples"][1]["cost"].as_array().unwrap();
    for (k, c) in standoff_sample.iter().enumerate() {
        assert!(
            close(c.as_f64().unwrap(), num(&a[k], "cost")),
            "simulate = eval sample, step {k}"
        );
    }

    // Bad input: clear errors naming the flag, non-zero exit.
    let e = err(&[
        "eval",
        "--job",
        "t",
        "--store",
        &store,
        "--runs",
        "0",
        "--out",
        p(&out),
    ]);
    assert!(e.contains("--runs") && e.contains("at least 1"), "{e}");
    let e = err(&["eval", "--job", "nope", "--store", &store, "--out", p(&out)]);
    assert!(e.contains("`nope` not found"), "{e}");
    let file = dir.path().join("a_file");
    std::fs::write(&file, "x").unwrap();
    let e = err(&[
        "eval",
        "--job",
        "t",
        "--store",
        &store,
        "--runs",
        "1",
        "--out",
        p(&file),
    ]);
    assert!(e.contains("--out") && e.contains("not a directory"), "{e}");
    let e = err(&[
        "simulate", "--job", "t", "--store", &store, "--steps", "0", "--seed", "1", "--out", "x.csv",
    ]);
    assert!(e.contains("--steps") && e.contains("at least 1"), "{e}");
    let e = err(&[
        "simulate",
        "--job",
        "t",
        "--store",
        &store,
        "--steps",
        "3",
        "--seed",
        "1",
        "--out",
        p(&dir.path().join("s.csv")),
        "--plot",
        "s.jpg",
    ]);
    assert!(e.contains("--plot") && e.contains(".png or .svg"), "{e}");
    let e = err(&[
        "simulate",
        "--job",
        "t",
        "--store",
        &store,
        "--steps",
        "3",
        "--seed",
        "1",
        "--strategy",
        "bogus",
        "--out",
        "x.csv",
    ]);
    assert!(e.contains("--strategy"), "{e}");
}

/// `tiny_config` with a small uncoordinated grid (13 x 13 positions every
/// 10 m, 8 headings, 3 speeds) and `extra` replacements.
fn tiny_uncoordinated_config(dir: &Path, name: &str, extra: &[(&str, &str)]) -> String {
    let mut text = std::fs::read_to_string(tiny_config(dir)).unwrap();
    for (a, b) in [
        ("position_step = 15.0", "position_step = 10.0"),
        ("position_max = 225.0", "position_max = 60.0"),
        ("heading_step_deg = 15.0", "heading_step_deg = 45.0"),
        ("speed_step = 1.0", "speed_step = 4.0"),
        ("samples = 200", "samples = 16"),
        ("chunk_states = 16384", "chunk_states = 1000"),
    ]
    .iter()
    .chain(extra)
    {
        assert!(text.contains(a), "{a} in the quick preset");
        text = text.replacen(a, b, 1);
    }
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path.to_string_lossy().into_owned()
}

#[test]
fn eval_with_an_uncoordinated_job_from_the_store() {
    let dir = tempfile::tempdir().unwrap();
    let store = trained(dir.path());
    let ucfg = tiny_uncoordinated_config(dir.path(), "unc.toml", &[]);
    let train_u = |cfg: &str, job: &str| {
        ok(&[
            "train",
            "--baseline",
            "uncoordinated",
            "--config",
            cfg,
            "--job",
            job,
            "--store",
            &store,
            "--workers",
            "1",
            "--quiet",
        ])
    };
    let out_u = train_u(&ucfg, "u");
    assert!(out_u.contains("digest "), "{out_u}");
    // Training it again is a no-op; a coordinated train of it is refused.
    assert!(train_u(&ucfg, "u").contains("is complete"));
    let e = err(&[
        "train", "--config", &ucfg, "--job", "u", "--store", &store, "--quiet",
    ]);
    assert!(e.contains("job `u`") && e.contains("uncoordinated job"), "{e}");
    let list = ok(&["policy", "list", "--store", &store]);
    assert!(
        list.contains("u v") && list.contains("uncoordinated complete"),
        "{list}"
    );
    // The decoupled policy deploys as a bundle of its action tables.
    let bundle = dir.path().join("u.bundle");
    let ex = ok(&["policy", "export", "u", "--store", &store, "--out", p(&bundle)]);
    assert!(ex.contains("bundle decoupled ("), "{ex}");
    let q = ok(&[
        "policy",
        "query",
        "--policy",
        p(&bundle),
        "--state",
        "60,10,-90,0,-20,70,45,15,8.5",
    ]);
    assert!(q.starts_with("u1 ") && !q.contains("futures"), "{q}");
    let e = err(&[
        "policy",
        "export",
        "u",
        "--strategy",
        "coordinated",
        "--store",
        &store,
        "--out",
        p(&dir.path().join("x.bin")),
    ]);
    assert!(e.contains("is a uncoordinated job"), "{e}");
    assert!(!dir.path().join("x.bin").exists());

    let out = dir.path().join("eval_u");
    let stdout = ok(&[
        "eval",
        "--job",
        "t",
        "--store",
        &store,
        "--uncoordinated",
        "u",
        "--runs",
        "3",
        "--transient-runs",
        "2",
        "--quiet",
        "--out",
        p(&out),
    ]);
    assert!(stdout.contains("uncoordinated"), "{stdout}");
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let names: Vec<&str> = summary["strategies"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["coordinated", "uncoordinated", "standoff", "greedy"]);
    assert_eq!(summary["labels"]["uncoordinated_job"], "u");

    // Refusals name the job and the reason.
    let eval_u = |job: &str| {
        err(&[
            "eval",
            "--job",
            "t",
            "--store",
            &store,
            "--uncoordinated",
            job,
            "--runs",
            "1",
            "--out",
            p(&out),
        ])
    };
    let e = eval_u("t");
    assert!(
        e.contains("--uncoordinated t") && e.contains("coordinated job"),
        "{e}"
    );
    let e = eval_u("nope");
    assert!(
        e.contains("--uncoordinated nope") && e.contains("not found"),
        "{e}"
    );
    let other = tiny_uncoordinated_config(
        dir.path(),
        "other.toml",
        &[("attitude_var_deg2 = 9.0", "attitude_var_deg2 = 4.0")],
    );
    train_u(&other, "u_other");
    let e = eval_u("u_other");
    assert!(
        e.contains("--uncoordinated u_other") && e.contains("sensor.attitude_var_deg2"),
        "{e}"
    );

    // Several decoupled baselines (another horizon) and rollout on top of
    // one of them and of the job's policy: names, reference and pairs.
    let u2cfg = tiny_uncoordinated_config(
        dir.path(),
        "unc2.toml",
        &[("chunk_states = 1000", "chunk_states = 1000\nhorizon = 2")],
    );
    train_u(&u2cfg, "u2");
    let out_r = dir.path().join("eval_r");
    let stdout = ok(&[
        "eval",
        "--job",
        "t",
        "--store",
        &store,
        "--uncoordinated",
        "u",
        "--uncoordinated",
        "u2",
        "--rollout",
        "u2",
        "--rollout",
        "coordinated",
        "--rollout-futures",
        "4",
        "--rollout-horizon",
        "2",
        "--runs",
        "3",
        "--transient-runs",
        "2",
        "--quiet",
        "--out",
        p(&out_r),
    ]);
    assert!(stdout.contains("decoupled reference"), "{stdout}");
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(out_r.join("summary.json")).unwrap()).unwrap();
    let strategies = summary["strategies"].as_array().unwrap();
    let names: Vec<&str> = strategies.iter().map(|s| s["name"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        [
            "coordinated",
            "rollout(uncoordinated:u2)",
            "rollout(coordinated)",
            "uncoordinated:u",
            "uncoordinated:u2",
            "standoff",
            "greedy"
        ]
    );
    let mean = |n: &str| {
        strategies.iter().find(|s| s["name"] == n).unwrap()["mean"]
            .as_f64()
            .unwrap()
    };
    let best = if mean("uncoordinated:u") <= mean("uncoordinated:u2") {
        "uncoordinated:u"
    } else {
        "uncoordinated:u2"
    };
    assert_eq!(summary["reference"], best);
    let vs = summary["vs_reference"].as_array().unwrap();
    assert_eq!(vs.len(), names.len() - 1);
    assert!(vs.iter().all(|d| d["baseline"] == best));
    assert_eq!(summary["labels"]["uncoordinated_job"], "u,u2");
    assert!(summary["labels"]["rollout"].as_str().unwrap().contains("N = 4"));

    // Bad rollout requests name the flag.
    let eval_r = |extra: &[&str]| {
        let mut a = vec![
            "eval",
            "--job",
            "t",
            "--store",
            &store,
            "--uncoordinated",
            "u",
            "--runs",
            "1",
        ];
        a.extend_from_slice(extra);
        a.extend_from_slice(&["--out", p(&out_r)]);
        err(&a)
    };
    let e = eval_r(&["--rollout", "nope"]);
    assert!(e.contains("--rollout nope") && e.contains("coordinated"), "{e}");
    let e = eval_r(&["--rollout", "u", "--rollout-futures", "1"]);
    assert!(e.contains("--rollout-futures"), "{e}");
    let e = eval_r(&["--rollout", "u", "--rollout-threshold", "-1"]);
    assert!(e.contains("--rollout-threshold"), "{e}");
    let e = eval_r(&["--uncoordinated", "u"]);
    assert!(e.contains("--uncoordinated u") && e.contains("twice"), "{e}");
}

#[test]
fn diagnose_screens_a_policy_against_rollout_on_its_base() {
    let dir = tempfile::tempdir().unwrap();
    let store = trained(dir.path());
    let ucfg = tiny_uncoordinated_config(dir.path(), "unc.toml", &[]);
    ok(&[
        "train",
        "--baseline",
        "uncoordinated",
        "--config",
        &ucfg,
        "--job",
        "u",
        "--store",
        &store,
        "--workers",
        "1",
        "--quiet",
    ]);
    let json = dir.path().join("d.json");
    let small = [
        "--runs",
        "4",
        "--per-run",
        "2",
        "--every",
        "2",
        "--warmup",
        "1",
        "--futures",
        "2",
        "--horizon",
        "2",
    ];
    let mut args = vec!["diagnose", "--job", "t", "--store", &store, "--base", "u"];
    args.extend(small);
    args.extend(["--json", p(&json)]);
    let stdout = ok(&args);
    assert!(stdout.contains("8 states"), "{stdout}");
    assert!(
        stdout.contains("(screened)") && stdout.contains("u (base)"),
        "{stdout}"
    );
    assert!(stdout.contains("rollout replica"), "{stdout}");
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let verdicts = r["verdicts"].as_array().unwrap();
    assert_eq!(verdicts.len(), 8);
    let steps: Vec<u64> = verdicts.iter().map(|v| v["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, [1, 3, 1, 3, 1, 3, 1, 3]);
    for v in verdicts {
        assert!(v["regret_candidate"].as_f64().unwrap() >= 0.0, "{v}");
    }
    // The same command gives the same report.
    let again = dir.path().join("d2.json");
    let mut args2 = vec!["diagnose", "--job", "t", "--store", &store, "--base", "u"];
    args2.extend(small);
    args2.extend(["--json", p(&again)]);
    ok(&args2);
    assert_eq!(std::fs::read(&json).unwrap(), std::fs::read(&again).unwrap());
    // Rollout on the job's own policy.
    let mut own = vec![
        "diagnose",
        "--job",
        "t",
        "--store",
        &store,
        "--base",
        "coordinated",
    ];
    own.extend(small);
    assert!(ok(&own).contains("(base)"));
    // Bad bases and flags name themselves.
    let mut bad = vec!["diagnose", "--job", "t", "--store", &store, "--base", "nope"];
    bad.extend(small);
    let e = err(&bad);
    assert!(e.contains("--base") && e.contains("nope"), "{e}");
    let e = err(&[
        "diagnose", "--job", "t", "--store", &store, "--base", "u", "--runs", "1",
    ]);
    assert!(e.contains("--runs"), "{e}");
}
