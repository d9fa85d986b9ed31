//! End-to-end tests of the `tandem` binary: each runs the built executable
//! and checks its output against the library or a closed form.

use std::path::Path;
use std::process::{Command, Output};
use tandem::{Config, RollLibrary};

fn tandem(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tandem"))
        .args(args)
        .output()
        .expect("the tandem binary runs")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Runs and requires success, returning stdout.
fn ok(args: &[&str]) -> String {
    let o = tandem(args);
    assert!(o.status.success(), "tandem {args:?} failed: {}", stderr(&o));
    stdout(&o)
}

/// Runs and requires failure, returning stderr.
fn fails(args: &[&str]) -> String {
    let o = tandem(args);
    assert!(
        !o.status.success(),
        "tandem {args:?} unexpectedly succeeded: {}",
        stdout(&o)
    );
    stderr(&o)
}

fn p(path: &Path) -> &str {
    path.to_str().expect("temp paths are UTF-8")
}

/// `name value` lines of `cost` output as a map.
fn cost_values(out: &str) -> Vec<(String, f64)> {
    out.lines()
        .map(|l| {
            let (k, v) = l.split_once(' ').expect("`name value` line");
            (k.to_string(), v.parse().expect("a number"))
        })
        .collect()
}

fn rel_close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * a.abs().max(b.abs())
}

/// Data rows of a CSV (header checked and removed).
fn rows(csv: &str, header: &str) -> Vec<Vec<f64>> {
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some(header));
    lines
        .map(|l| l.split(',').map(|f| f.parse().expect("a number")).collect())
        .collect()
}

#[test]
fn cost_directly_overhead_is_isotropic() {
    // Overhead at h: P = sigma^2 h^2 I, trace 2 sigma^2 h^2; two identical
    // isotropic ellipses fuse to half of that.
    let out = ok(&["cost", "--uav1", "0,0,40", "--uav2", "0,0,40"]);
    let v = cost_values(&out);
    let names: Vec<&str> = v.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(names, ["fused", "uav1", "uav2"]);
    let sigma2 = 9.0 * (std::f64::consts::PI / 180.0).powi(2);
    let want = 2.0 * sigma2 * 40.0 * 40.0;
    assert!(rel_close(v[1].1, want, 1e-12), "{out}");
    assert!(rel_close(v[2].1, want, 1e-12), "{out}");
    assert!(rel_close(v[0].1, want / 2.0, 1e-12), "{out}");
}

#[test]
fn cost_altitudes_override_config_and_offsets_follow_spec() {
    // UAV 1 at 70 m east, h = 30: trace = sigma^2 d^2 (1 + d^2/h^2).
    let out = ok(&[
        "cost",
        "--uav1",
        "70,0,30",
        "--uav2=-10,5,45",
        "--preset",
        "paper",
    ]);
    let v = cost_values(&out);
    let sigma2 = 9.0 * (std::f64::consts::PI / 180.0).powi(2);
    let d2 = 70.0f64 * 70.0 + 30.0 * 30.0;
    assert!(
        rel_close(v[1].1, sigma2 * d2 * (1.0 + d2 / 900.0), 1e-12),
        "{out}"
    );
    assert!(v[0].1 < v[1].1 && v[0].1 < v[2].1, "fusion must help: {out}");
    // Negative coordinates work without `=` too.
    ok(&["cost", "--uav1", "-70,0,30", "--uav2", "-10,-5,45"]);
}

#[test]
fn cost_rejects_malformed_positions_naming_the_flag() {
    let e = fails(&["cost", "--uav1", "1,2", "--uav2", "0,0,40"]);
    assert!(e.contains("--uav1"), "{e}");
    let e = fails(&["cost", "--uav1", "0,0,40", "--uav2", "0,0,0"]);
    assert!(e.contains("--uav2") && e.contains("positive"), "{e}");
    let e = fails(&["cost", "--uav1", "0,x,40", "--uav2", "0,0,40"]);
    assert!(e.contains("--uav1"), "{e}");
    let e = fails(&["cost", "--uav1", "0,inf,40", "--uav2", "0,0,40"]);
    assert!(e.contains("--uav1") && e.contains("finite"), "{e}");
}

#[test]
fn config_show_round_trips_the_paper_preset() {
    let out = ok(&["config", "show", "--preset", "paper"]);
    let parsed = Config::from_toml_str(&out, "stdout").expect("output parses");
    assert_eq!(parsed, Config::preset("paper").unwrap());
    // The fields derived from the aircraft are printed commented out, so a
    // config edited from this output follows its aircraft.
    assert!(out.contains("\n# rho_mean = 70.0  # derived"), "{out}");
    let faster = out.replace("airspeed_mean = 18.0", "airspeed_mean = 22.0");
    let f = Config::from_toml_str(&faster, "edited").unwrap();
    assert_eq!((f.mesh.rho_mean, f.uncoordinated.position_max), (92.7, 300.0));
    // Default is `standard`.
    let out = ok(&["config", "show"]);
    assert_eq!(
        Config::from_toml_str(&out, "stdout").unwrap(),
        Config::preset("standard").unwrap()
    );
}

#[test]
fn config_show_reports_the_invalid_field() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = Config::preset("quick").unwrap();
    cfg.timing.ts = -1.0;
    let bad = dir.path().join("bad.toml");
    // `to_toml` does not validate, so it can write an invalid config.
    std::fs::write(&bad, cfg.to_toml()).unwrap();
    let e = fails(&["config", "show", "--config", p(&bad)]);
    assert!(e.contains("timing.ts"), "{e}");

    let e = fails(&["config", "show", "--preset", "nope"]);
    assert!(e.contains("nope"), "{e}");
    let e = fails(&["config", "show", "--preset", "paper", "--config", p(&bad)]);
    assert!(e.contains("--config") && e.contains("--preset"), "{e}");
    let missing = dir.path().join("missing.toml");
    let e = fails(&["config", "show", "--config", p(&missing)]);
    assert!(e.contains("missing.toml"), "{e}");
}

#[test]
fn roll_library_csv_reimports_to_the_printed_hash() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("rolls.csv");
    let printed = ok(&["roll-library", "--out", p(&out)]);
    let hash = printed
        .trim()
        .strip_prefix("sha256 ")
        .unwrap_or_else(|| panic!("`sha256 <hex>`, got {printed:?}"));
    assert_eq!(hash.len(), 64);
    let cfg = Config::preset("quick").unwrap();
    let text = std::fs::read_to_string(&out).unwrap();
    let lib = RollLibrary::from_csv(&text, "rolls.csv", &cfg).unwrap();
    assert_eq!(lib.content_hash(), hash);
    // The only file in the directory: no temporary left behind.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

#[test]
fn roll_library_into_missing_directory_fails() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("nope").join("rolls.csv");
    let e = fails(&["roll-library", "--out", p(&out)]);
    assert!(e.contains("nope"), "{e}");
    assert!(!out.exists());
}

const UAV: &[&str] = &["sample", "uav", "--roll", "0", "--setpoint", "15", "--n", "200"];

fn with(base: &[&str], extra: &[&str]) -> Vec<String> {
    base.iter().chain(extra).map(|s| s.to_string()).collect()
}

fn run_owned(args: &[String]) -> String {
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    ok(&a)
}

fn fails_owned(args: &[String]) -> String {
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    fails(&a)
}

#[test]
fn sample_uav_is_reproducible_and_seeded() {
    let a = run_owned(&with(UAV, &["--seed", "5", "--steps", "3"]));
    let r = rows(&a, "x,y,psi");
    assert_eq!(r.len(), 200);
    assert!(r
        .iter()
        .all(|row| row.len() == 3 && row.iter().all(|v| v.is_finite())));
    assert!(
        r.iter().all(|row| (-180.0..180.0).contains(&row[2])),
        "psi in degrees, wrapped"
    );
    let b = run_owned(&with(UAV, &["--seed", "5", "--steps", "3"]));
    assert_eq!(a, b, "same seed, same bytes");
    let c = run_owned(&with(UAV, &["--seed", "6", "--steps", "3"]));
    assert_ne!(a, c, "different seed, different samples");
}

#[test]
fn sample_uav_does_not_depend_on_thread_count() {
    let args = with(UAV, &["--seed", "9"]);
    let run = |threads: &str| {
        let o = Command::new(env!("CARGO_BIN_EXE_tandem"))
            .args(&args)
            .env("RAYON_NUM_THREADS", threads)
            .output()
            .unwrap();
        assert!(o.status.success());
        o.stdout
    };
    assert_eq!(run("1"), run("3"));
}

#[test]
fn sample_uav_one_step_turns_right_under_positive_setpoint() {
    // Positive roll turns clockwise: heading and y go negative; x is about
    // mu_s * Ts = 36 m.
    let r = rows(&run_owned(&with(UAV, &["--seed", "1"])), "x,y,psi");
    let mean = |k: usize| r.iter().map(|row| row[k]).sum::<f64>() / r.len() as f64;
    assert!(mean(1) < 0.0 && mean(2) < 0.0, "y {} psi {}", mean(1), mean(2));
    assert!((mean(0) - 36.0).abs() < 2.0, "x {}", mean(0));
}

#[test]
fn sample_uav_writes_out_file_instead_of_stdout() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("u.csv");
    let printed = run_owned(&with(UAV, &["--seed", "5", "--out", p(&out)]));
    assert!(printed.is_empty());
    let file = std::fs::read_to_string(&out).unwrap();
    assert_eq!(file, run_owned(&with(UAV, &["--seed", "5"])));
}

#[test]
fn sample_uav_validates_its_inputs() {
    let base = ["sample", "uav", "--n", "3", "--seed", "1"];
    let e = fails_owned(&with(&base, &["--roll", "10", "--setpoint", "15"]));
    assert!(e.contains("--roll") && e.contains("roll set"), "{e}");
    let e = fails_owned(&with(&base, &["--roll", "-30", "--setpoint", "0"]));
    assert!(e.contains("--setpoint") && e.contains("not allowed"), "{e}");
    let e = fails(&[
        "sample",
        "uav",
        "--roll",
        "0",
        "--setpoint",
        "0",
        "--n",
        "0",
        "--seed",
        "1",
    ]);
    assert!(e.contains("--n"), "{e}");
    let e = fails(&[
        "sample",
        "uav",
        "--roll",
        "0",
        "--setpoint",
        "0",
        "--n",
        "1",
        "--seed",
        "1",
        "--steps",
        "0",
    ]);
    assert!(e.contains("--steps"), "{e}");
}

#[test]
fn sample_target_speeds_stay_in_bounds() {
    let cfg = Config::preset("quick").unwrap();
    for v0 in ["4.5", "8.5", "12.5"] {
        let out = ok(&[
            "sample", "target", "--speed", v0, "--steps", "20", "--n", "300", "--seed", "3",
        ]);
        let r = rows(&out, "x,y,psi,v");
        assert_eq!(r.len(), 300);
        for row in &r {
            assert!(
                row[3] >= cfg.target.v_min && row[3] <= cfg.target.v_max,
                "v {} from v0 {v0}",
                row[3]
            );
        }
        // The speed changes at most accel_max * Ts per step.
        if v0 == "8.5" {
            let one = rows(
                &ok(&["sample", "target", "--speed", "8.5", "--n", "300", "--seed", "3"]),
                "x,y,psi,v",
            );
            let dv = cfg.target.accel_max * cfg.timing.ts;
            assert!(one.iter().all(|row| (row[3] - 8.5).abs() <= dv + 1e-12));
        }
    }
    let e = fails(&["sample", "target", "--speed", "13", "--n", "3", "--seed", "1"]);
    assert!(e.contains("--speed"), "{e}");
}

#[test]
fn plots_are_png_or_svg() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("cloud.png");
    run_owned(&with(UAV, &["--seed", "1", "--plot", p(&png)]));
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");

    let svg = dir.path().join("cloud.svg");
    ok(&[
        "sample",
        "target",
        "--speed",
        "8",
        "--n",
        "100",
        "--seed",
        "1",
        "--plot",
        p(&svg),
    ]);
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(
        text.starts_with("<svg") || text.starts_with("<?xml"),
        "{}",
        &text[..text.len().min(80)]
    );

    let jpg = dir.path().join("cloud.jpg");
    let e = fails_owned(&with(UAV, &["--seed", "1", "--plot", p(&jpg)]));
    assert!(e.contains("--plot") && e.contains(".png or .svg"), "{e}");
    assert!(!jpg.exists());
    // A missing directory fails before any output is produced.
    let lost = dir.path().join("missing").join("cloud.png");
    let o = tandem(&[
        "sample",
        "target",
        "--speed",
        "8",
        "--n",
        "5",
        "--seed",
        "1",
        "--plot",
        p(&lost),
    ]);
    assert!(!o.status.success());
    assert!(
        o.stdout.is_empty(),
        "no CSV on stdout when the plot cannot be written"
    );
    assert!(stderr(&o).contains("--plot"), "{}", stderr(&o));
    // Only the two plots: no temporaries left behind.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
}

/// `tandem policy list --store s3://…` with only `vars` in the environment
/// and the endpoint at a closed loopback port: no request leaves the host.
fn s3_list(vars: &[(&str, &str)]) -> Output {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free loopback port")
        .port();
    Command::new(env!("CARGO_BIN_EXE_tandem"))
        .args(["policy", "list", "--store", "s3://bucket/prefix"])
        .env_clear()
        .env("AWS_ENDPOINT_URL", format!("http://127.0.0.1:{port}"))
        .env("AWS_ALLOW_HTTP", "true")
        .envs(vars.iter().copied())
        .output()
        .expect("the tandem binary runs")
}

#[test]
fn s3_without_credentials_names_the_missing_variables() {
    let o = s3_list(&[]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("store s3://bucket/prefix: no S3 credentials: AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY are not set; set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY"),
        "{e}"
    );
    assert!(
        !e.contains("api/token") && !e.contains("Generic S3 error"),
        "no metadata request: {e}"
    );

    let o = s3_list(&[("AWS_ACCESS_KEY_ID", "k")]);
    let e = stderr(&o);
    assert!(!o.status.success());
    assert!(
        e.contains("AWS_ACCESS_KEY_ID is set but AWS_SECRET_ACCESS_KEY is not"),
        "{e}"
    );
    let o = s3_list(&[("AWS_WEB_IDENTITY_TOKEN_FILE", "/tmp/token")]);
    let e = stderr(&o);
    assert!(
        e.contains("AWS_WEB_IDENTITY_TOKEN_FILE is set but AWS_ROLE_ARN is not"),
        "{e}"
    );

    // With credentials the store opens and the request itself fails.
    let o = s3_list(&[("AWS_ACCESS_KEY_ID", "k"), ("AWS_SECRET_ACCESS_KEY", "s")]);
    let e = stderr(&o);
    assert!(!o.status.success());
    assert!(!e.contains("no S3 credentials") && e.contains("127.0.0.1"), "{e}");
}
