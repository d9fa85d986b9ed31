//! `tandem policy list | show | query | export | diff`. Every job kind is
//! listed, shown and exported (a deployment bundle); query takes a
//! coordinated job or any deployment file, diff coordinated jobs.

use crate::cli::{ExportArgs, QueryArgs};
use crate::output;
use anyhow::{bail, Context, Result};
use tandem::deploy::{Bundle, BundleRollout, Deployed, Loaded};
use tandem::rmc::policy::{PolicyData, Provenance};
use tandem::store::{JobKind, Manifest, PolicyStore};
use tandem::uncoordinated::UncoordinatedPolicy;
use tandem::{RollLibrary, RollSet, State, UavRel};
use tandem_coordinator::job::stored;

/// The manifest a job reference (`JOB[@VERSION]`) names.
fn manifest(store: &PolicyStore, rt: &tokio::runtime::Runtime, job_ref: &str) -> Result<Manifest> {
    rt.block_on(stored::manifest(store, job_ref))
}

/// The complete coordinated policy of a job reference, verified.
fn load_policy(
    store: &PolicyStore,
    rt: &tokio::runtime::Runtime,
    job_ref: &str,
) -> Result<(Manifest, PolicyData)> {
    rt.block_on(stored::load_stored(store, job_ref))
}

/// The complete uncoordinated baseline policy of a job reference, verified.
fn load_uncoordinated_policy(
    store: &PolicyStore,
    rt: &tokio::runtime::Runtime,
    job_ref: &str,
) -> Result<(Manifest, UncoordinatedPolicy)> {
    rt.block_on(stored::load_stored(store, job_ref))
}

/// Refuses a baseline whose model fields differ from `cfg`'s (the
/// coordinator's check, which a job's inputs go through too).
pub(crate) fn same_model(
    what: &str,
    baseline: &tandem::Config,
    cfg: &tandem::Config,
    whose: &str,
) -> Result<()> {
    tandem_coordinator::job::same_model(what, baseline, cfg, whose)
}

/// An uncoordinated baseline job's policy from the store, verified.
pub fn load_uncoordinated(store_url: &str, job_ref: &str) -> Result<(Manifest, UncoordinatedPolicy)> {
    let store = PolicyStore::open_existing(store_url)?;
    let rt = super::runtime()?;
    load_uncoordinated_policy(&store, &rt, job_ref)
}

/// A trained job's policy and the roll library it was trained with (the
/// closed-loop simulation of an evaluation needs the same UAV model).
pub fn load_job(store_url: &str, job_ref: &str) -> Result<(Manifest, PolicyData, RollLibrary)> {
    let store = PolicyStore::open_existing(store_url)?;
    let rt = super::runtime()?;
    let (m, p) = load_policy(&store, &rt, job_ref)?;
    let bytes = rt.block_on(store.get_blob(&m.roll_library_blob))?;
    let origin = format!("roll library blob {} of job `{}`", m.roll_library_blob, m.job);
    let lib = RollLibrary::from_csv_bytes(bytes, &origin, &p.config)?;
    if lib.content_hash() != p.provenance.roll_library_hash {
        bail!(
            "{origin}: content hash {} does not match the policy's provenance {}",
            lib.content_hash(),
            p.provenance.roll_library_hash
        );
    }
    Ok((m, p, lib))
}

pub fn list(store_url: &str) -> Result<()> {
    let store = PolicyStore::open_existing(store_url)?;
    let rt = super::runtime()?;
    let jobs = rt.block_on(store.jobs())?;
    let mut out = String::new();
    for job in jobs {
        match rt.block_on(store.latest(&job)) {
            Ok(Some(m)) => {
                let state = match &m.policy_digest {
                    Some(d) => format!("complete digest {d}"),
                    None => format!("in progress ({} steps committed)", m.steps.len()),
                };
                out.push_str(&format!("{job} v{} {} {state}\n", m.version, m.kind));
            }
            Ok(None) => {}
            Err(e) => out.push_str(&format!("{job} unreadable: {e}\n")),
        }
    }
    output::emit(None, &out)
}

/// The lines `policy show` prints for any kind of job.
fn header(m: &Manifest, kind: &str, digest: &str, prov: &Provenance) -> String {
    format!(
        "job {} (manifest {})\nkind {kind}\ndigest {digest}\nconfig_hash {}\nroll_library_hash {}\nseed {}\ncrate_version {}\n",
        m.job, m.version, prov.config_hash, prov.roll_library_hash, prov.seed, prov.crate_version
    )
}

pub fn show(job_ref: &str, store_url: &str) -> Result<()> {
    let store = PolicyStore::open_existing(store_url)?;
    let rt = super::runtime()?;
    if manifest(&store, &rt, job_ref)?.kind == JobKind::Uncoordinated {
        return show_uncoordinated(&store, &rt, job_ref);
    }
    let (m, p) = load_policy(&store, &rt, job_ref)?;
    let c = &p.config;
    let mut s = header(&m, "coordinated", &p.digest(), &p.provenance);
    s.push_str(&format!(
        "horizon {} steps of {} s; symmetry {:?}; lambda {}; cells {:?} x {} points\n",
        c.timing.horizon,
        c.timing.ts,
        c.regression.symmetry,
        c.regression.lambda,
        c.partition.cells,
        c.partition.points_per_cell
    ));
    s.push_str("k  fits    mean_R2  min_R2   mean_nnz  mean_resid_sd\n");
    for f in &p.fit_summary {
        s.push_str(&format!(
            "{:<2} {:<7} {:<8.4} {:<8.4} {:<9.2} {:.2}\n",
            f.k, f.fits, f.mean_r2, f.min_r2, f.mean_nnz, f.mean_resid_sd
        ));
    }
    output::emit(None, &s)
}

fn show_uncoordinated(store: &PolicyStore, rt: &tokio::runtime::Runtime, job_ref: &str) -> Result<()> {
    let (m, p) = load_uncoordinated_policy(store, rt, job_ref)?;
    let g = &p.grid;
    let mut s = header(&m, "uncoordinated", &p.digest(), &p.provenance);
    s.push_str(&format!(
        "horizon {} steps; grid {} x {} positions every {} m, {} headings, {} rolls, {} speeds ({} states per altitude); N_s {}\n",
        p.horizon,
        g.side,
        g.side,
        g.position_step,
        g.headings,
        g.rolls(),
        g.speeds,
        g.n_states(),
        p.config.uncoordinated.samples
    ));
    s.push_str("altitude_m  mean_V0      min_V0\n");
    for a in &p.altitudes {
        let n = a.values.len().max(1) as f64;
        let mean = a.values.iter().map(|&v| v as f64).sum::<f64>() / n;
        let min = a.values.iter().copied().fold(f32::INFINITY, f32::min);
        s.push_str(&format!("{:<11} {:<12.2} {:.2}\n", a.altitude_m, mean, min));
    }
    output::emit(None, &s)
}

pub fn export(args: &ExportArgs) -> Result<()> {
    output::check_output(&args.out, "--out")?;
    let rollout = args.strategy.as_deref() == Some("rollout");
    let (job_ref, flag) = match (&args.job, &args.base) {
        (_, Some(b)) if !rollout => {
            bail!("--base {b} is rollout's base: give --strategy rollout, or the job alone")
        }
        (Some(j), _) => (j.as_str(), "JOB"),
        (None, Some(b)) => (b.as_str(), "--base"),
        (None, None) => bail!("give the job to export (or --strategy rollout --base JOB)"),
    };
    let store = PolicyStore::open_existing(&args.store.store)?;
    let rt = super::runtime()?;
    let m = manifest(&store, &rt, job_ref)?;
    let want = match m.kind {
        JobKind::Coordinated => "coordinated",
        JobKind::Uncoordinated => "uncoordinated",
    };
    if let Some(s) = args.strategy.as_deref().filter(|s| *s != "rollout" && *s != want) {
        bail!("--strategy {s}: {flag} {job_ref} is a {want} job (its policy is --strategy {want})");
    }
    if args.tdp {
        if rollout || m.kind != JobKind::Coordinated {
            bail!(
                "--tdp writes a coordinated job's Q_0 alone; a {} bundle has no .tdp form",
                if rollout { "rollout" } else { want }
            );
        }
        let (_, p) = load_policy(&store, &rt, job_ref)?;
        let d = p.export();
        let bytes = d.to_bytes()?;
        output::write_atomic(&args.out, &bytes)?;
        outln!("digest {}", d.policy_digest);
        outln!("file_sha256 {}", tandem::rmc::policy::file_sha256(&bytes));
        return Ok(());
    }
    // The roll library rollout simulates: the job's own, checked against
    // the policy's provenance like every stored input.
    let library = |cfg: &tandem::Config, prov: &Provenance| -> Result<RollLibrary> {
        let bytes = rt.block_on(store.get_blob(&m.roll_library_blob))?;
        let origin = format!("roll library blob {} of job `{}`", m.roll_library_blob, m.job);
        let lib = RollLibrary::from_csv_bytes(bytes, &origin, cfg)?;
        if lib.content_hash() != prov.roll_library_hash {
            bail!(
                "{origin}: content hash {} does not match the policy's provenance {}",
                lib.content_hash(),
                prov.roll_library_hash
            );
        }
        Ok(lib)
    };
    let with_rollout = |cfg: &tandem::Config, prov: &Provenance| -> Result<Option<BundleRollout>> {
        if !rollout {
            return Ok(None);
        }
        Ok(Some(BundleRollout {
            params: args.rollout_params.params(args.seed.unwrap_or(cfg.seed))?,
            library: library(cfg, prov)?,
        }))
    };
    let bundle = match m.kind {
        JobKind::Coordinated => {
            let (_, p) = load_policy(&store, &rt, job_ref)?;
            Bundle::fitted(&p.config, p.export(), with_rollout(&p.config, &p.provenance)?)?
        }
        JobKind::Uncoordinated => {
            let (_, p) = load_uncoordinated_policy(&store, &rt, job_ref)?;
            Bundle::decoupled(&p, with_rollout(&p.config, &p.provenance)?)?
        }
    };
    let bytes = bundle.to_bytes()?;
    // Refuse to write what would not load (the same checks as the aircraft's).
    Bundle::from_bytes(&bytes).context("the bundle does not read back")?;
    output::write_atomic(&args.out, &bytes)?;
    outln!("bundle {} ({} bytes)", bundle.kind(), bytes.len());
    // The base policy's content digest, as `tandem train` and `policy
    // show` print it.
    outln!("digest {}", bundle.base_digest);
    outln!("config_hash {}", bundle.provenance.config_hash);
    outln!("roll_library_hash {}", bundle.provenance.roll_library_hash);
    if let Some(r) = &bundle.rollout {
        outln!(
            "rollout futures {} horizon {} threshold {} seed {}",
            r.params.futures,
            r.params.horizon,
            r.params.threshold,
            r.params.seed
        );
    }
    // The whole file's hash, as `sha256sum` prints it: check the copy on
    // the aircraft against it (loading verifies the embedded checksum too).
    outln!("file_sha256 {}", tandem::rmc::policy::file_sha256(&bytes));
    Ok(())
}

pub fn query(args: &QueryArgs) -> Result<()> {
    let controller = match (&args.policy, &args.job) {
        (Some(path), _) => {
            let shown = || format!("--policy {}", path.display());
            match tandem::deploy::read_file(path, args.accept_unchecked_policy).with_context(shown)? {
                Loaded::Bundle(b) => Deployed::from_bundle(&b).with_context(shown)?,
                Loaded::Policy(d) => Deployed::from_policy(&d).with_context(shown)?,
            }
        }
        (None, Some(job_ref)) => {
            let store = PolicyStore::open_existing(&args.store.store)?;
            let rt = super::runtime()?;
            let (_, p) = load_policy(&store, &rt, job_ref)?;
            Deployed::from_policy(&p.export())?
        }
        (None, None) => bail!("give --job or --policy"),
    };
    let rollout = controller.rollout_params().copied();
    if rollout.is_none() && args.futures.is_some() {
        bail!(
            "--futures: the {} controller scores no futures (a rollout bundle does)",
            controller.kind()
        );
    }
    if args.values && controller.kind() != "fitted" {
        bail!(
            "--values: the {} controller has no Q_0 values (a fitted policy does)",
            controller.kind()
        );
    }
    let state = state_from_cli(&args.state, controller.rolls())?;
    let clamps: Vec<String> = controller
        .out_of_domain(&state)
        .iter()
        .filter_map(|d| {
            let unit = if d.field == "v" { "m/s" } else { "m" };
            let what = format!("--state {} = {} {unit}", d.field, num(d.value));
            let e = super::sample::outside(&what, d.value, "the policy's domain", round(d.lo), round(d.hi))?;
            Some(format!("{e} (clamped to {} {unit})", round(d.clamped)))
        })
        .collect();
    if args.strict && !clamps.is_empty() {
        bail!("{} (--strict)", clamps.join("; "));
    }
    for c in &clamps {
        eprintln!("warning: {c}");
    }
    // A rollout decision replays from its sequence number and the futures
    // it scored (`tandem fly`'s log: `seq`, `futures`); all N without.
    let d = match rollout {
        Some(p) => controller.replay(&state, args.decision, args.futures.unwrap_or(p.futures)),
        None => controller.replay(&state, args.decision, 0),
    };
    let rolls = controller.rolls();
    let a = d.action;
    let mut out = format!("u1 {}\nu2 {}\n", rolls.deg(a.0[0]), rolls.deg(a.0[1]));
    if let (Some(f), Some((gain, se))) = (d.futures, d.gain) {
        let b = d.base_action;
        out.push_str(&format!(
            "base {} {}\nfutures {f}\ngain {gain} se {se}\n",
            rolls.deg(b.0[0]),
            rolls.deg(b.0[1])
        ));
    }
    if args.values {
        let mut vals = controller.action_values(&state);
        // Stable: equal values keep slot order, like the controller's ties.
        vals.sort_by(|x, y| x.1.total_cmp(&y.1));
        for (u, q) in vals {
            out.push_str(&format!("q {} {} {q:.3}\n", rolls.deg(u.0[0]), rolls.deg(u.0[1])));
        }
    }
    output::emit(None, &out)
}

/// Shortest form that reads back to `x`, in exponent form when long.
fn num(x: f64) -> String {
    if x != 0.0 && !(1e-4..1e9).contains(&x.abs()) {
        format!("{x:e}")
    } else {
        x.to_string()
    }
}

/// Domain edges to the millimetre: enough to act on, short to read.
fn round(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

/// `x1,y1,psi1,r1,x2,y2,psi2,r2,v` with angles in degrees.
pub(crate) fn state_from_cli(z: &[f64; 9], rolls: &RollSet) -> Result<State> {
    let roll = |deg: f64, name: &str| {
        rolls.index_of_deg(deg).ok_or_else(|| {
            anyhow::anyhow!(
                "--state {name} = {deg} deg is not in the roll set {:?}",
                rolls.degrees()
            )
        })
    };
    let uav = |x: f64, y: f64, psi: f64, r: f64, name: &str| -> Result<UavRel> {
        Ok(UavRel {
            x,
            y,
            psi: tandem::wrap_angle(psi.to_radians()),
            roll: roll(r, name)?,
        })
    };
    if z[8] <= 0.0 {
        bail!("--state v = {} must be a positive target speed (m/s)", z[8]);
    }
    Ok(State {
        uav: [
            uav(z[0], z[1], z[2], z[3], "r1")?,
            uav(z[4], z[5], z[6], z[7], "r2")?,
        ],
        v: z[8],
    })
}

/// `tandem policy diff A B`: what differs in the inputs, then per step the
/// largest coefficient difference (0 everywhere means the same policy).
pub fn diff(a_ref: &str, b_ref: &str, store_url: &str) -> Result<()> {
    let store = PolicyStore::open_existing(store_url)?;
    let rt = super::runtime()?;
    let (ma, a) = load_policy(&store, &rt, a_ref)?;
    let (mb, b) = load_policy(&store, &rt, b_ref)?;
    let mut s = String::new();
    let (da, db) = (a.digest(), b.digest());
    s.push_str(&format!("A {} (manifest {}) digest {da}\n", ma.job, ma.version));
    s.push_str(&format!("B {} (manifest {}) digest {db}\n", mb.job, mb.version));
    if da == db {
        s.push_str("identical: same digest\n");
        return output::emit(None, &s);
    }
    let changed = a.config.diff(&b.config);
    if changed.is_empty() {
        s.push_str("config: same\n");
    } else {
        s.push_str(&format!("config: {}\n", changed.join("; ")));
    }
    if a.provenance.roll_library_hash != b.provenance.roll_library_hash {
        s.push_str(&format!(
            "roll library: {} vs {}\n",
            a.provenance.roll_library_hash, b.provenance.roll_library_hash
        ));
    }
    if a.partition != b.partition {
        s.push_str("partition: differs (coefficients are not comparable cell by cell)\n");
        return output::emit(None, &s);
    }
    s.push_str("k  max|dcoef|     rms(dcoef)/rms(coef)\n");
    for (qa, qb) in a.steps.iter().zip(&b.steps) {
        if qa.coef.len() != qb.coef.len() {
            s.push_str(&format!("{:<2} shapes differ\n", qa.k));
            continue;
        }
        let (mut max, mut d2, mut n2) = (0.0f64, 0.0, 0.0);
        for (x, y) in qa.coef.iter().zip(&qb.coef) {
            max = max.max((x - y).abs());
            d2 += (x - y) * (x - y);
            n2 += x * x;
        }
        let rel = if n2 > 0.0 { (d2 / n2).sqrt() } else { 0.0 };
        s.push_str(&format!("{:<2} {:<14.6e} {:.3e}\n", qa.k, max, rel));
    }
    if a.steps.len() != b.steps.len() {
        s.push_str(&format!(
            "horizons differ: {} vs {} steps\n",
            a.steps.len(),
            b.steps.len()
        ));
    }
    output::emit(None, &s)
}
