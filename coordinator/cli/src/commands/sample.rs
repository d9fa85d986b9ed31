//! `tandem sample uav|target`: Monte Carlo draws of the vehicle models.
//!
//! Sample `i` always uses stream `i` of its key, and results are collected
//! in index order, so the output is the same for any thread count.

use crate::cli::{SampleCommon, SampleTargetArgs, SampleUavArgs};
use crate::output;
use crate::plot::{self, PlotFormat, SamplePlot, SidePanel};
use anyhow::{anyhow, bail, Result};
use rayon::prelude::*;
use std::fmt::Write as _;
use tandem::{
    Config, Purpose, RollIndex, RollLibrary, RollSet, StreamKey, TargetModel, TargetState, UavModel, UavPose,
};

/// Stream-key id of the UAV sampler.
const UAV_ID: u64 = 0;
/// Stream-key id of the target sampler.
const TARGET_ID: u64 = 1;

/// Final UAV poses of `n` samples: setpoint `u` for the first step from
/// roll `r`, then `u` held for the remaining `steps - 1`.
pub fn sample_uav(
    model: &UavModel,
    r: RollIndex,
    u: RollIndex,
    steps: u64,
    n: u64,
    seed: u64,
) -> Vec<UavPose> {
    let key = StreamKey::new(seed, Purpose::Sampling, &[UAV_ID]);
    (0..n)
        .into_par_iter()
        .map(|i| {
            let mut rng = key.stream(i);
            let mut p = UavPose {
                x: 0.0,
                y: 0.0,
                psi: 0.0,
                roll: r,
            };
            // After the first step the roll state is u, and u ∈ U(u) always.
            for _ in 0..steps {
                p = model.step(p, u, &mut rng);
            }
            p
        })
        .collect()
}

/// Final target states of `n` samples of `steps` periods from speed `v`.
pub fn sample_target(model: &TargetModel, v: f64, steps: u64, n: u64, seed: u64) -> Vec<TargetState> {
    let key = StreamKey::new(seed, Purpose::Sampling, &[TARGET_ID]);
    (0..n)
        .into_par_iter()
        .map(|i| {
            let mut rng = key.stream(i);
            let mut s = TargetState {
                x: 0.0,
                y: 0.0,
                psi: 0.0,
                v,
            };
            for _ in 0..steps {
                s = model.step(s, &mut rng);
            }
            s
        })
        .collect()
}

/// The roll index of `deg`, or an error naming `flag` and the roll set.
fn roll_index(rolls: &RollSet, deg: f64, flag: &str) -> Result<RollIndex> {
    rolls.index_of_deg(deg).ok_or_else(|| {
        anyhow!(
            "{flag} {deg} deg is not in the roll set {:?} (uav.roll_set_deg)",
            rolls.degrees()
        )
    })
}

/// Validates roll and setpoint against the config's roll set.
pub fn uav_inputs(cfg: &Config, roll: f64, setpoint: f64) -> Result<(RollIndex, RollIndex)> {
    let rolls = RollSet::from_config(cfg);
    let r = roll_index(&rolls, roll, "--roll")?;
    let u = roll_index(&rolls, setpoint, "--setpoint")?;
    if !rolls.is_allowed(r, u) {
        let allowed: Vec<f64> = rolls.allowed(r).map(|k| rolls.deg(k)).collect();
        bail!("--setpoint {setpoint} deg is not allowed from --roll {roll} deg: U(r) = {allowed:?}");
    }
    Ok((r, u))
}

/// `None` if `lo <= v <= hi` (NaN is outside), else the message naming
/// the input (`what`, e.g. `--speed 100 m/s`) and the domain.
pub fn outside(what: &str, v: f64, domain: &str, lo: f64, hi: f64) -> Option<String> {
    (!(v >= lo && v <= hi)).then(|| format!("{what} is outside {domain} = [{lo}, {hi}]"))
}

/// Validates the initial target speed against the config's bounds.
pub fn target_speed(cfg: &Config, v: f64) -> Result<f64> {
    let (lo, hi) = (cfg.target.v_min, cfg.target.v_max);
    if let Some(e) = outside(
        &format!("--speed {v} m/s"),
        v,
        "[target.v_min, target.v_max]",
        lo,
        hi,
    ) {
        bail!("{e}");
    }
    Ok(v)
}

fn uav_csv(poses: &[UavPose]) -> String {
    let mut s = String::from("x,y,psi\n");
    for p in poses {
        let _ = writeln!(s, "{},{},{}", p.x, p.y, p.psi.to_degrees());
    }
    s
}

fn target_csv(states: &[TargetState]) -> String {
    let mut s = String::from("x,y,psi,v\n");
    for t in states {
        let _ = writeln!(s, "{},{},{},{}", t.x, t.y, t.psi.to_degrees(), t.v);
    }
    s
}

/// Checks the output paths and returns the plot format, before any
/// sampling, so a bad name fails fast.
fn check_outputs(c: &SampleCommon) -> Result<Option<PlotFormat>> {
    if let Some(out) = &c.out {
        output::check_output(out, "--out")?;
    }
    if let Some(plot) = &c.plot {
        output::check_output(plot, "--plot")?;
    }
    c.plot.as_deref().map(PlotFormat::from_path).transpose()
}

fn steps_label(steps: u64, ts: f64) -> String {
    format!(
        "T = {steps} step{} ({} s)",
        if steps == 1 { "" } else { "s" },
        steps as f64 * ts
    )
}

pub fn uav(args: &SampleUavArgs) -> Result<()> {
    let c = &args.common;
    let fmt = check_outputs(c)?;
    let cfg = super::resolve_config(&c.source)?;
    let (r, u) = uav_inputs(&cfg, args.roll, args.setpoint)?;
    let lib = RollLibrary::for_config(&cfg)?;
    let model = UavModel::new(&cfg, &lib);
    let poses = sample_uav(&model, r, u, c.steps, c.n, c.seed);
    output::emit(c.out.as_deref(), &uav_csv(&poses))?;
    if let (Some(path), Some(fmt)) = (c.plot.as_deref(), fmt) {
        let p = SamplePlot {
            title: format!(
                "UAV samples: roll {}° → setpoint {}°, {}, N = {}",
                args.roll,
                args.setpoint,
                steps_label(c.steps, cfg.timing.ts),
                c.n
            ),
            xy: poses.iter().map(|p| (p.x, p.y)).collect(),
            side: SidePanel::Scatter {
                title: "final heading vs final x".into(),
                points: poses
                    .iter()
                    .zip(plot::unwrap_about_mean(poses.iter().map(|p| p.psi)))
                    .map(|(p, psi)| (p.x, psi.to_degrees()))
                    .collect(),
                x_label: "x [m] (east)".into(),
                y_label: "heading ψ [deg] (ccw from east)".into(),
            },
        };
        plot::draw(path, fmt, &p)?;
    }
    Ok(())
}

pub fn target(args: &SampleTargetArgs) -> Result<()> {
    let c = &args.common;
    let fmt = check_outputs(c)?;
    let cfg = super::resolve_config(&c.source)?;
    let v = target_speed(&cfg, args.speed)?;
    let model = TargetModel::new(&cfg);
    let states = sample_target(&model, v, c.steps, c.n, c.seed);
    output::emit(c.out.as_deref(), &target_csv(&states))?;
    if let (Some(path), Some(fmt)) = (c.plot.as_deref(), fmt) {
        let p = SamplePlot {
            title: format!(
                "Target samples: v0 = {v} m/s, {}, N = {}",
                steps_label(c.steps, cfg.timing.ts),
                c.n
            ),
            xy: states.iter().map(|s| (s.x, s.y)).collect(),
            side: SidePanel::Histogram {
                title: "final speed".into(),
                values: states.iter().map(|s| s.v).collect(),
                x_label: "v [m/s]".into(),
            },
        };
        plot::draw(path, fmt, &p)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> Config {
        let mut c = Config::preset("quick").unwrap();
        c.roll_library.trajectories = 10;
        c
    }

    #[test]
    fn uav_inputs_validate_roll_set_and_allowed_setpoints() {
        let c = cfg();
        assert_eq!(uav_inputs(&c, 0.0, 15.0).unwrap(), (2, 3));
        assert_eq!(uav_inputs(&c, -30.0, -30.0).unwrap(), (0, 0));
        let e = uav_inputs(&c, 10.0, 15.0).unwrap_err().to_string();
        assert!(e.contains("--roll") && e.contains("roll set"), "{e}");
        let e = uav_inputs(&c, 0.0, 45.0).unwrap_err().to_string();
        assert!(e.contains("--setpoint"), "{e}");
        let e = uav_inputs(&c, -30.0, 0.0).unwrap_err().to_string();
        assert!(e.contains("not allowed"), "{e}");
        assert!(uav_inputs(&c, f64::NAN, 0.0).is_err());
    }

    #[test]
    fn target_speed_bounds() {
        let c = cfg();
        assert!(target_speed(&c, c.target.v_min).is_ok());
        assert!(target_speed(&c, c.target.v_max).is_ok());
        assert!(target_speed(&c, c.target.v_max + 0.1).is_err());
        assert!(target_speed(&c, f64::NAN).is_err());
    }

    #[test]
    fn samples_do_not_depend_on_thread_count() {
        let c = cfg();
        let lib = RollLibrary::synthesize(&c).unwrap();
        let m = UavModel::new(&c, &lib);
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let four = rayon::ThreadPoolBuilder::new().num_threads(4).build().unwrap();
        let a = one.install(|| sample_uav(&m, 2, 3, 3, 500, 7));
        let b = four.install(|| sample_uav(&m, 2, 3, 3, 500, 7));
        assert_eq!(a, b);
        let t = TargetModel::new(&c);
        let a = one.install(|| sample_target(&t, 8.5, 4, 500, 7));
        let b = four.install(|| sample_target(&t, 8.5, 4, 500, 7));
        assert_eq!(a, b);
    }

    #[test]
    fn straight_flight_moves_east_about_airspeed_times_ts() {
        // Roll 0 held: heading change only from roll noise within the
        // settle tolerance, so the mean x is close to mu_s * Ts = 36 m.
        let c = cfg();
        let lib = RollLibrary::synthesize(&c).unwrap();
        let m = UavModel::new(&c, &lib);
        let p = sample_uav(&m, 2, 2, 1, 2000, 1);
        let mean_x = p.iter().map(|p| p.x).sum::<f64>() / p.len() as f64;
        let want = c.uav.airspeed_mean * c.timing.ts;
        assert!((mean_x - want).abs() < 0.5, "{mean_x} vs {want}");
        assert!(p.iter().all(|p| p.roll == 2));
    }
}
