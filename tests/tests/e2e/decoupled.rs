//! Decoupled-value features (SPEC 6.1) end to end: an uncoordinated job
//! trained with the CLI becomes an input of a coordinated job by content;
//! the policy has the digest of the library's in-process backward pass on
//! the same tables, on 1 or 2 local workers; it exports and decides; and a
//! missing, mismatched or too-short baseline is refused by name.

use std::path::Path;
use tandem::decoupled::DecoupledValues;
use tandem::model::config::{Config, IterationConfig, LIBRARY_CONTENT_PREFIX};
use tandem::rmc::training::TrainingContext;
use tandem::store::sha256_hex;
use tandem::uncoordinated::{assemble, run_chunk, UncoordinatedContext, ValueTable};
use tandem::RollLibrary;
use tandem_e2e::*;

/// `tiny_preset` with a small uncoordinated grid (13 x 13 positions, 8
/// headings, 3 speeds), K_u = `ku`.
fn config(seed: u64, ku: usize) -> Config {
    let mut c = tiny_preset(seed);
    c.uncoordinated.position_max = 60.0;
    c.uncoordinated.position_step = 10.0;
    c.uncoordinated.heading_step_deg = 45.0;
    c.uncoordinated.speed_step = 4.0;
    c.uncoordinated.samples = 16;
    c.uncoordinated.horizon = Some(ku);
    c.uncoordinated.chunk_states = 4000;
    c.validate().expect("valid");
    c
}

fn write(dir: &Path, name: &str, c: &Config) -> String {
    let p = dir.join(name);
    std::fs::write(&p, c.to_toml()).expect("write config");
    p.to_string_lossy().into_owned()
}

/// The in-process reference: the baseline solved step by step, its
/// tables built and named by content, the coordinated backward pass.
fn reference(baseline: &Config, coordinated: &Config) -> String {
    let lib = RollLibrary::for_config(baseline).unwrap();
    let uctx = UncoordinatedContext::new(baseline, &lib).unwrap();
    let mut v: Vec<[ValueTable; 2]> = vec![[0, 1].map(|a| uctx.terminal(a).unwrap())];
    for k in (0..uctx.horizon).rev() {
        let next = v[0].clone();
        v.insert(
            0,
            [0usize, 1].map(|a| {
                let chunks = uctx
                    .tasks(a, k)
                    .into_iter()
                    .map(|t| run_chunk(&uctx, t, &next[a]).unwrap())
                    .collect();
                assemble(&uctx, a, k, chunks).unwrap()
            }),
        );
    }
    let policy = tandem::uncoordinated::solve(&uctx, &|_| {}).unwrap();
    let d =
        DecoupledValues::build_for(coordinated, &uctx, &policy.digest(), |t, a| Ok(v[t][a].clone())).unwrap();
    // The features and a policy-iteration base, each where the config
    // names it, are the same job's tables, named by content.
    let content = format!("{LIBRARY_CONTENT_PREFIX}{}", sha256_hex(&d.to_bytes().unwrap()));
    let d = std::sync::Arc::new(d);
    let mut stored = coordinated.clone();
    let features = stored.regression.decoupled_values.is_some().then(|| {
        stored.regression.decoupled_values = Some(content.clone());
        d.clone()
    });
    let base = stored.iteration.as_mut().map(|it| {
        it.base = content.clone();
        d.clone()
    });
    let ctx = TrainingContext::with_inputs(&stored, &lib, features, base).unwrap();
    ctx.backward_pass(&|_| {}, &mut |_, _| {}).unwrap().digest()
}

#[test]
fn decoupled_features_train_deterministically_and_are_refused_by_name() {
    let _g = serial();
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store").to_string_lossy().into_owned();
    // Baseline over a longer horizon than the coordinated job (K_u = 4 > K
    // = 3): steps are matched by steps to go.
    let base = config(5, 4);
    let base_path = write(dir.path(), "u.toml", &base);
    let train = |config: &str, job: &str, workers: &str, extra: &[&str]| {
        let mut a = vec![
            "train",
            "--config",
            config,
            "--store",
            &store,
            "--job",
            job,
            "--workers",
            workers,
            "--quiet",
        ];
        a.extend_from_slice(extra);
        tandem(&a)
    };
    ok(&train(&base_path, "u", "1", &["--baseline", "uncoordinated"]));
    let mut coord = config(5, 4);
    coord.regression.decoupled_values = Some("u".into());
    let coord_path = write(dir.path(), "c.toml", &coord);
    let one = digest(&ok(&train(&coord_path, "c1", "1", &[])));
    let two = digest(&ok(&train(&coord_path, "c2", "2", &[])));
    assert_eq!(one, two, "1 and 2 workers");
    assert_eq!(one, reference(&base, &coord), "the in-process backward pass");
    let plain = digest(&ok(&train(
        &write(dir.path(), "p.toml", &config(5, 4)),
        "p",
        "1",
        &[],
    )));
    assert_ne!(one, plain, "the features change the fit");

    // Policy iteration (SPEC 7.2) on the same baseline: one stationary
    // step fitted from paths that follow the decoupled policy after the
    // action. 1 and 2 workers and the in-process pass agree; the tables
    // it reads are pi_0's (offset 0), so K_u may exceed the paths' length.
    let mut pi = config(5, 4);
    pi.timing.horizon = 1;
    pi.iteration = Some(IterationConfig {
        horizon: 3,
        base: "u".into(),
    });
    pi.regression.decoupled_values = Some("u".into());
    let pi_path = write(dir.path(), "pi.toml", &pi);
    let pi_one = digest(&ok(&train(&pi_path, "pi1", "1", &[])));
    let pi_two = digest(&ok(&train(&pi_path, "pi2", "2", &[])));
    assert_eq!(pi_one, pi_two, "policy iteration on 1 and 2 workers");
    assert_eq!(pi_one, reference(&base, &pi), "policy iteration in process");
    // `bench workers` benches the same tasks: its base read from the
    // store, its horizon the job's one step, every mode's digest `tandem
    // train`'s.
    let bench = ok(&tandem(&[
        "bench",
        "workers",
        "--config",
        &pi_path,
        "--store",
        &store,
        "--workers",
        "1,2",
    ]));
    assert!(
        bench.contains(&format!("all digests equal the single-process digest {pi_one}")),
        "{bench}"
    );
    // `bench decide` times the fitted policy, the decoupled one and rollout
    // on it, idle and loaded; budgeted rows report the futures reached.
    let bench_decide = |extra: &[&str]| {
        let mut a = vec![
            "bench",
            "decide",
            "--job",
            "p",
            "--uncoordinated",
            "u",
            "--store",
            &store,
        ];
        a.extend_from_slice(extra);
        tandem(&a)
    };
    let decide = ok(&bench_decide(&[
        "--decisions",
        "40",
        "--budget-fractions",
        "0.5",
        "--rollout-futures",
        "8",
        "--rollout-horizon",
        "2",
    ]));
    for row in [
        "fitted (coordinated)",
        "decoupled",
        "rollout(decoupled) N 8 H 2",
        "budget 50% of p50",
    ] {
        let rows = decide.lines().filter(|l| l.trim_start().starts_with(row)).count();
        assert_eq!(rows, 2, "{row} idle and loaded: {decide}");
    }
    assert!(
        decide.contains("8/8/8"),
        "unlimited rollout scores all 8 futures: {decide}"
    );
    let refused = bench_decide(&["--budget-fractions", "1.5"]);
    let e = String::from_utf8_lossy(&refused.stderr);
    assert!(
        !refused.status.success() && e.contains("--budget-fractions"),
        "{e}"
    );
    let mut pi_longer = pi.clone();
    if let Some(it) = pi_longer.iteration.as_mut() {
        it.horizon = 4;
    }
    let longer_paths = digest(&ok(&train(
        &write(dir.path(), "pi4.toml", &pi_longer),
        "pi4",
        "1",
        &[],
    )));
    assert_ne!(pi_one, longer_paths, "the paths' length is part of the job");
    let mut pi_plain = pi.clone();
    pi_plain.regression.decoupled_values = None;
    let plain_path = write(dir.path(), "pi-plain.toml", &pi_plain);
    let pi_plain_two = digest(&ok(&train(&plain_path, "pi-plain", "2", &[])));
    assert_eq!(
        pi_plain_two,
        reference(&base, &pi_plain),
        "policy iteration without features"
    );
    assert_ne!(pi_plain_two, pi_one, "the features change the fit");

    // The exported policy carries Q_0's tables and decides on its own.
    let tdp = dir.path().join("c.tdp").to_string_lossy().into_owned();
    ok(&tandem(&[
        "policy", "export", "c1", "--store", &store, "--out", &tdp,
    ]));
    let q = ok(&tandem(&[
        "policy",
        "query",
        "--policy",
        &tdp,
        "--values",
        "--state",
        "40,-20,30,0,-50,60,-90,15,8",
    ]));
    assert!(q.starts_with("u1 ") && q.contains("\nq "), "{q}");

    // Refusals, each naming the field and what is wrong.
    let refused = |c: &Config, name: &str, want: &str| {
        let p = write(dir.path(), name, c);
        let o = train(&p, name, "1", &[]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{name} trained");
        assert!(
            err.contains("regression.decoupled_values") && err.contains(want),
            "{name}: {err}"
        );
    };
    let mut missing = coord.clone();
    missing.regression.decoupled_values = Some("nope".into());
    refused(&missing, "missing.toml", "nope");
    let mut other_model = coord.clone();
    other_model.sensor.attitude_var_deg2 = 4.0;
    refused(&other_model, "model.toml", "sensor.attitude_var_deg2");
    let mut longer = coord.clone();
    longer.timing.horizon = 5;
    refused(&longer, "long.toml", "fewer than the coordinated job's 5");
    let mut coordinated_as_source = coord.clone();
    coordinated_as_source.regression.decoupled_values = Some("p".into());
    refused(
        &coordinated_as_source,
        "coord.toml",
        "not an uncoordinated baseline",
    );
}
