//! Unit tests of the config: presets, validation naming the field, the
//! plausible ranges, diffs, and bounded, path-resolving file reads.

use super::*;
use std::path::Path;

fn paper() -> Config {
    Config::preset("paper").expect("paper preset is valid")
}

fn expect_field(cfg: &Config, field: &str) {
    match cfg.validate() {
        Err(ConfigError::Invalid { field: f, .. }) => assert_eq!(f, field),
        other => panic!("expected error on {field}, got {other:?}"),
    }
}

#[test]
fn presets_are_valid_and_roundtrip() {
    for name in PRESETS {
        let c = Config::preset(name).unwrap();
        let back = Config::from_toml_str(&c.to_toml(), "roundtrip").unwrap();
        assert_eq!(c, back);
    }
}

#[test]
fn an_unknown_preset_lists_the_known_ones() {
    let e = Config::preset("nope").unwrap_err().to_string();
    assert_eq!(e, "unknown preset `nope` (known: paper, quick, standard, tiny)");
}

#[test]
fn paper_preset_matches_spec() {
    let c = paper();
    assert_eq!(c.timing.ts, 2.0);
    assert_eq!(c.timing.horizon, 15);
    assert_eq!(c.uav.roll_set_deg, vec![-30.0, -15.0, 0.0, 15.0, 30.0]);
    assert_eq!(c.uav.altitudes, [40.0, 45.0]);
    assert_eq!(c.partition.cells, [2, 2, 4, 2, 2, 4, 2]);
    assert_eq!(c.partition.points_per_cell, 10_000);
    assert_eq!(c.regression.lambda, 3.0);
    assert_eq!(c.regression.symmetry, Symmetry::Paper);
    assert_eq!(c.roll_library.trajectories, 100);
}

#[test]
fn rejects_impossible_values() {
    let mut c = paper();
    c.timing.ts = 0.0;
    expect_field(&c, "timing.ts");

    let mut c = paper();
    c.target.v_min = 13.0;
    expect_field(&c, "target.v_min");

    let mut c = paper();
    c.uav.roll_set_deg.clear();
    expect_field(&c, "uav.roll_set_deg");

    let mut c = paper();
    c.uav.roll_step_deg = 10.0; // -30 is a multiple of 10, -15 is not
    expect_field(&c, "uav.roll_set_deg[1]");

    let mut c = paper();
    c.uav.roll_set_deg = vec![-30.0, 0.0, 30.0];
    expect_field(&c, "uav.roll_set_deg");

    let mut c = paper();
    c.uav.roll_set_deg = vec![-15.0, 0.0, 15.0, 30.0];
    expect_field(&c, "uav.roll_set_deg");

    let mut c = paper();
    c.sensor.attitude_var_deg2 = -1.0;
    expect_field(&c, "sensor.attitude_var_deg2");

    let mut c = paper();
    c.uav.airspeed_std = -0.1;
    expect_field(&c, "uav.airspeed_std");

    let mut c = paper();
    c.uav.altitudes[1] = 0.0;
    expect_field(&c, "uav.altitudes[1]");

    let mut c = paper();
    c.roll_library.grid_dt = 0.3;
    expect_field(&c, "roll_library.grid_dt");

    let mut c = paper();
    c.partition.cells[0] = 3;
    expect_field(&c, "partition.cells[0]");

    let mut c = paper();
    c.evaluation.warmup = c.evaluation.steps;
    expect_field(&c, "evaluation.warmup");

    let mut c = paper();
    c.partition.cells[4] = 1;
    expect_field(&c, "regression.symmetry");
    c.regression.symmetry = Symmetry::None;
    assert!(c.validate().is_ok());

    let mut c = paper();
    c.mesh.rho_std = f64::NAN;
    expect_field(&c, "mesh.rho_std");

    let mut c = paper();
    c.evaluation.greedy_samples = 0;
    expect_field(&c, "evaluation.greedy_samples");

    let mut c = paper();
    c.standoff.radius = Some(-5.0);
    expect_field(&c, "standoff.radius");

    let mut c = paper();
    c.standoff.heading_gain = 0.0;
    expect_field(&c, "standoff.heading_gain");
}

#[test]
fn diff_names_dotted_fields() {
    let a = paper();
    let mut b = paper();
    b.seed = 1;
    b.uav.altitudes[1] = 50.0;
    let d = a.diff(&b);
    assert_eq!(d.len(), 2, "{d:?}");
    assert!(d[0].starts_with("seed: 20240601 -> 1"), "{d:?}");
    assert!(d[1].starts_with("uav.altitudes:"), "{d:?}");
    assert!(a.diff(&a).is_empty());
}

#[test]
fn configs_without_the_baseline_fields_get_their_defaults() {
    // Files written before `[standoff]` and `greedy_samples` existed.
    let full = paper().to_toml();
    let start = full.find("[standoff]").expect("the preset has [standoff]");
    let old = full[..start].replace("greedy_samples = 16\n", "");
    assert!(!old.contains("greedy_samples"), "{old}");
    let c = Config::from_toml_str(&old, "old.toml").unwrap();
    assert_eq!(c.standoff, StandoffConfig::default());
    assert_eq!(c.evaluation.greedy_samples, 16);
    assert_eq!(c, paper(), "the paper preset's values are the defaults");
}

#[test]
fn unknown_fields_are_rejected_with_their_name() {
    let text = paper().to_toml().replace("seed =", "sede = 1\nseed =");
    let err = Config::from_toml_str(&text, "x.toml").unwrap_err().to_string();
    assert!(err.contains("sede"), "{err}");
}

fn rule_of(cfg: &Config, field: &str) -> String {
    match cfg.validate() {
        Err(ConfigError::Invalid { field: f, rule }) if f == field => rule,
        other => panic!("expected error on {field}, got {other:?}"),
    }
}

#[test]
fn absurd_finite_values_are_refused_with_field_value_and_range() {
    // Each of these trained (or failed late, inside a task) before.
    type Edit = fn(&mut Config);
    let cases: Vec<(&str, Edit)> = vec![
        ("uav.altitudes[0]", |c| c.uav.altitudes[0] = 1e300),
        ("uav.airspeed_mean", |c| c.uav.airspeed_mean = 1e308),
        ("uav.gravity", |c| c.uav.gravity = 1e6),
        ("timing.ts", |c| c.timing.ts = 1e9),
        ("roll_library.wn[1]", |c| c.roll_library.wn[1] = 1e12),
        ("roll_library.gust_tau", |c| c.roll_library.gust_tau = 1e30),
        ("target.v_max", |c| c.target.v_max = 1e200),
        ("target.turn_radius_min", |c| c.target.turn_radius_min = 1e20),
        ("sensor.attitude_var_deg2", |c| c.sensor.attitude_var_deg2 = 1e100),
        ("mesh.rho_mean", |c| c.mesh.rho_mean = 1e250),
        ("evaluation.transient_z0[4]", |c| {
            c.evaluation.transient_z0[4] = -1e300
        }),
        ("uncoordinated.position_max", |c| {
            c.uncoordinated.position_max = 1e300;
            c.uncoordinated.position_step = 1e298;
        }),
        ("standoff.radius", |c| c.standoff.radius = Some(1e300)),
    ];
    for (field, edit) in cases {
        let mut c = paper();
        edit(&mut c);
        let rule = rule_of(&c, field);
        let range = PLAUSIBLE
            .iter()
            .find(|p| field.starts_with(p.field))
            .expect("a range for the field")
            .to_string();
        assert!(
            rule.contains("outside the plausible range") && rule.contains(&range),
            "{field}: {rule}"
        );
    }
    // Through TOML, as a user writes it: the message names the path and value.
    let text = paper()
        .to_toml()
        .replace("altitudes = [\n    40.0,", "altitudes = [\n    1e300,");
    assert!(text.contains("1e300"), "{text}");
    let e = Config::from_toml_str(&text, "x.toml").unwrap_err().to_string();
    assert!(
        e.contains("uav.altitudes[0]") && e.contains("1e300") && e.contains("(0, 5000] m"),
        "{e}"
    );
}

#[test]
fn every_float_field_has_a_plausible_range() {
    // Integer fields are sizes (counts of steps, cells, runs): bounded
    // by the work they ask for, not by physics.
    fn floats(prefix: &str, v: &toml::Value, out: &mut Vec<String>) {
        match v {
            toml::Value::Table(t) => {
                for (k, v) in t {
                    let key = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    floats(&key, v, out);
                }
            }
            toml::Value::Array(a) => a.iter().for_each(|v| floats(prefix, v, out)),
            toml::Value::Float(_) => out.push(prefix.to_string()),
            _ => {}
        }
    }
    let mut c = paper();
    c.standoff.radius = Some(100.0); // optional fields present too
    let mut fields = Vec::new();
    floats("", &toml::Value::try_from(&c).unwrap(), &mut fields);
    for f in fields {
        assert!(
            PLAUSIBLE
                .iter()
                .any(|p| p.field == f || p.field.starts_with(&format!("{f}["))),
            "no plausible range for {f}"
        );
    }
    // And every entry names a field the check visits.
    let visited: Vec<String> = c.float_fields().into_iter().map(|(f, _)| f).collect();
    for p in PLAUSIBLE {
        assert!(
            visited
                .iter()
                .any(|f| Plausible::of(f).is_some_and(|q| q.field == p.field)),
            "{} is never checked",
            p.field
        );
    }
    // And every preset lies inside them.
    for name in PRESETS {
        Config::preset(name).unwrap();
    }
}

#[test]
fn config_files_are_read_bounded() {
    // Used to read `/dev/zero` forever.
    let e = Config::from_file(Path::new("/dev/zero")).unwrap_err().to_string();
    assert!(e.contains("/dev/zero") && e.contains("larger than"), "{e}");
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bin.toml");
    std::fs::write(&p, [0xff, 0xfe, b'\n']).unwrap();
    let e = Config::from_file(&p).unwrap_err().to_string();
    assert!(e.contains("bin.toml") && e.contains("UTF-8"), "{e}");
}

#[test]
fn relative_roll_library_file_resolves_from_the_config_directory() {
    let dir = tempfile::tempdir().unwrap();
    let sub = dir.path().join("sub");
    std::fs::create_dir(&sub).unwrap();
    let write = |name: &str, file: &str| {
        let text = paper().to_toml().replace(
            "[roll_library]\n",
            &format!("[roll_library]\nfile = \"{file}\"\n"),
        );
        let path = sub.join(name);
        std::fs::write(&path, text).unwrap();
        Config::from_file(&path).unwrap().roll_library.file.unwrap()
    };
    let want = std::path::absolute(sub.join("../lib/r.csv")).unwrap();
    assert_eq!(write("a.toml", "../lib/r.csv"), want.to_str().unwrap());
    assert_eq!(write("b.toml", "/abs/r.csv"), "/abs/r.csv");
    let marker = format!("{LIBRARY_CONTENT_PREFIX}00ff");
    assert_eq!(write("c.toml", &marker), marker);
    // The stored form names the library by content, whatever the path.
    let mut c = paper();
    c.roll_library.file = Some("x/y.csv".into());
    let mut d = paper();
    d.roll_library.file = Some("/elsewhere/y.csv".into());
    assert_eq!(c.with_library_content("ab"), d.with_library_content("ab"));
    assert_eq!(paper().with_library_content("ab"), paper());
}

/// The names of the fields in which two configs differ.
fn diff_fields(a: &Config, b: &Config) -> Vec<String> {
    a.diff(b)
        .iter()
        .map(|d| d.split(':').next().unwrap_or_default().to_string())
        .collect()
}

/// `tiny` is quick on a small regression problem and nothing else, so the
/// tests that run it exercise quick's models, cost and protocol.
#[test]
fn tiny_is_quick_with_a_small_regression_problem() {
    let (quick, tiny) = (Config::preset("quick").unwrap(), Config::preset("tiny").unwrap());
    assert_eq!(
        diff_fields(&quick, &tiny),
        [
            "partition.cells",
            "partition.points_per_cell",
            "roll_library.trajectories",
            "timing.horizon"
        ],
        "{:?}",
        quick.diff(&tiny)
    );
}

/// `standard`, the default, is quick at a finer heading resolution and
/// nothing else: its models, cost, horizon and fit are quick's.
#[test]
fn standard_is_quick_with_finer_heading_cells() {
    let (quick, standard) = (
        Config::preset("quick").unwrap(),
        Config::preset("standard").unwrap(),
    );
    assert_eq!(
        diff_fields(&quick, &standard),
        ["partition.cells", "partition.points_per_cell"],
        "{:?}",
        quick.diff(&standard)
    );
    assert_eq!(standard.partition.cells, [2, 2, 8, 2, 2, 8, 1]);
    assert_eq!(Config::preset(DEFAULT_PRESET).unwrap(), standard);
}

/// `[iteration]` (SPEC 7.2): absent from every preset's TOML (their
/// digests stand), round-trips when present, and its rules name their
/// fields: a path length in range, one stationary step, a base named by
/// job or content.
#[test]
fn iteration_section_rules() {
    let q = Config::preset("quick").unwrap();
    assert!(q.iteration.is_none() && !q.to_toml().contains("[iteration]"));
    let mut pi = q.clone();
    pi.timing.horizon = 1;
    pi.iteration = Some(IterationConfig {
        horizon: 10,
        base: "u15".into(),
    });
    pi.validate().unwrap();
    assert_eq!(Config::from_toml_str(&pi.to_toml(), "pi.toml").unwrap(), pi);
    let mut bad = pi.clone();
    let with = |horizon: usize, base: &str| {
        Some(IterationConfig {
            horizon,
            base: base.into(),
        })
    };
    bad.iteration = with(0, "u15");
    expect_field(&bad, "iteration.horizon");
    bad.iteration = with(1001, "u15");
    expect_field(&bad, "iteration.horizon");
    bad.iteration = with(10, "u 15");
    expect_field(&bad, "iteration.base");
    bad.iteration = with(10, "sha256:00");
    expect_field(&bad, "iteration.base");
    let mut bad = pi.clone();
    bad.timing.horizon = 10;
    expect_field(&bad, "timing.horizon");
}

/// The TOML paths of every integer in a TOML value (arrays element-wise).
fn integers(prefix: &str, v: &toml::Value, out: &mut Vec<String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                integers(&key, v, out);
            }
        }
        toml::Value::Array(a) => {
            for (i, v) in a.iter().enumerate() {
                integers(&format!("{prefix}[{i}]"), v, out);
            }
        }
        toml::Value::Integer(_) => out.push(prefix.to_string()),
        _ => {}
    }
}

/// `path` (`a.b` or `a.b[i]`) of a TOML value set to the integer `n`.
fn set_integer(v: &mut toml::Value, path: &str, n: i64) {
    let (keys, index) = match path.split_once('[') {
        Some((k, i)) => (k, Some(i.trim_end_matches(']').parse::<usize>().unwrap())),
        None => (path, None),
    };
    let mut at = v;
    for k in keys.split('.') {
        at = at
            .as_table_mut()
            .unwrap()
            .entry(k)
            .or_insert(toml::Value::Integer(0));
    }
    match index {
        Some(i) => at.as_array_mut().unwrap()[i] = toml::Value::Integer(n),
        None => *at = toml::Value::Integer(n),
    }
}

/// Tiny with every optional integer field present (iteration's rules
/// need a one-step horizon), as TOML.
fn tiny_with_optional_sizes() -> toml::Value {
    let mut c = Config::preset("tiny").unwrap();
    c.uncoordinated.horizon = Some(3);
    c.timing.horizon = 1;
    c.iteration = Some(IterationConfig {
        horizon: 10,
        base: "u".into(),
    });
    c.validate().unwrap();
    toml::Value::try_from(&c).unwrap()
}

/// Every integer field but `seed` has a static bound, and every bound
/// names a field the check visits.
#[test]
fn every_integer_field_has_a_size_bound() {
    let v = tiny_with_optional_sizes();
    let mut fields = Vec::new();
    integers("", &v, &mut fields);
    fields.retain(|f| f != "seed");
    let c: Config = v.try_into().unwrap();
    let visited: Vec<String> = c.size_fields().into_iter().map(|(f, _)| f).collect();
    for f in &fields {
        assert!(SizeBound::of(f).is_some(), "no size bound for {f}");
        assert!(visited.contains(f), "{f} is never checked");
    }
    for b in SIZES {
        assert!(fields.iter().any(|f| f == b.field), "{} is not a field", b.field);
    }
}

/// Each integer field at its bound passes the size check and one above
/// fails at load, naming the field, the value and the bound (these used
/// to allocate until the process aborted: `timing.horizon = 1000000000`
/// asked for 16 GB, `uncoordinated.samples = 1000000000` for 3.2 GB).
#[test]
fn every_integer_field_is_refused_past_its_bound() {
    for b in SIZES {
        let mut v = tiny_with_optional_sizes();
        set_integer(&mut v, b.field, b.max as i64);
        let c: Config = v.clone().try_into().unwrap();
        c.check_sizes()
            .unwrap_or_else(|e| panic!("{} at its bound: {e}", b.field));
        set_integer(&mut v, b.field, b.max as i64 + 1);
        let text = toml::to_string(&v).unwrap();
        match Config::from_toml_str(&text, "x.toml") {
            Err(ConfigError::Invalid { field, rule }) => {
                assert_eq!(field, b.field, "{rule}");
                assert!(
                    rule.contains(&(b.max + 1).to_string()) && rule.contains(&b.max.to_string()),
                    "{field}: {rule}"
                );
            }
            other => panic!("{} = {}: {other:?}", b.field, b.max + 1),
        }
    }
    // The cases the issue found, as a user writes them.
    for (from, to, field) in [
        ("\nhorizon = 3\n", "\nhorizon = 1000000000\n", "timing.horizon"),
        (
            "\nsamples = 200\n",
            "\nsamples = 1000000000\n",
            "uncoordinated.samples",
        ),
    ] {
        let text = Config::preset("tiny").unwrap().to_toml();
        assert!(text.contains(from), "{text}");
        let e = Config::from_toml_str(&text.replacen(from, to, 1), "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains(field) && e.contains("1000000000"), "{e}");
    }
}

/// The products that size the mesh are bounded too, and every preset
/// passes every bound with room for ten times its sizes.
#[test]
fn mesh_products_are_bounded_and_presets_pass_with_room() {
    let mut c = Config::preset("tiny").unwrap();
    c.regression.symmetry = Symmetry::None;
    c.partition.cells = [2, 2, 128, 2, 2, 128, 1];
    expect_field(&c, "partition.cells");
    let mut c = paper();
    c.partition.points_per_cell = 1_000_000;
    expect_field(&c, "partition.points_per_cell");
    for name in PRESETS {
        let c = Config::preset(name).unwrap();
        for (field, x) in c.size_fields() {
            let b = SizeBound::of(&field).unwrap();
            assert!(
                x * 10 <= b.max || b.max == 2,
                "{name}: {field} = {x}, bound {}",
                b.max
            );
        }
        let cells: u64 = c.partition.cells.iter().map(|&n| n as u64).product();
        assert!(cells * 10 <= MAX_CELLS, "{name}");
        assert!(
            cells * c.partition.points_per_cell as u64 * 10 <= MAX_MESH_POINTS,
            "{name}"
        );
    }
}

/// Every fixed-length array is read exactly: one value more or less is
/// refused, naming the field and the length it needs (an 8-entry `cells`
/// used to load as its first 7, with the 7-entry config's digest). The
/// table covers every array of the config but the roll set, whose length
/// is the user's.
#[test]
fn every_fixed_array_refuses_a_wrong_length() {
    let v = toml::Value::try_from(Config::preset("tiny").unwrap()).unwrap();
    let mut arrays = Vec::new();
    for (section, t) in v.as_table().unwrap() {
        for (key, x) in t.as_table().into_iter().flatten() {
            if let toml::Value::Array(a) = x {
                arrays.push((format!("{section}.{key}"), a.len()));
            }
        }
    }
    arrays.retain(|(f, _)| f != "uav.roll_set_deg");
    let mut want: Vec<(String, usize)> = FIXED_ARRAYS.iter().map(|&(f, n)| (f.to_string(), n)).collect();
    arrays.sort();
    want.sort();
    assert_eq!(arrays, want);
    for &(field, n) in FIXED_ARRAYS {
        let (section, key) = field.split_once('.').unwrap();
        for len in [n - 1, n + 1, 0, 2 * n] {
            let mut w = v.clone();
            let a = w[section][key].as_array_mut().unwrap();
            let last = a[n - 1].clone();
            a.resize(len, last);
            let text = toml::to_string(&w).unwrap();
            let e = Config::from_toml_str(&text, "x.toml").unwrap_err().to_string();
            assert!(
                e.contains(&format!("`{field}` must have exactly {n} values, got {len}")),
                "{field} with {len}: {e}"
            );
        }
    }
}
