//! Tests of the uncoordinated baseline.
use super::*;
use super::{blob::*, grid::*, sampler::*, solve::*};
use crate::model::config::UncoordinatedConfig;
use crate::model::config::{Config, ConfigError};
use crate::model::kernel::TransitionKernel;
use crate::model::roll::{RollLibrary, RollSet};
use crate::model::state::{State, UavRel};
use crate::model::target::TargetState;
use crate::num::rng::{Purpose, Stream, StreamKey};
use crate::strategy::closed_loop::{initial_condition, simulate_runs, RandomStrategy};
use crate::strategy::uncoordinated::UncoordinatedStrategy;
use crate::strategy::Strategy;
use std::f64::consts::TAU;

/// A small grid on the quick models: 13 x 13 positions every 10 m, 8
/// headings, 3 speeds, 5 rolls (20,280 states), K = 3.
pub(crate) fn small_cfg() -> Config {
    let mut c = Config::preset("quick").unwrap();
    c.roll_library.trajectories = 6;
    c.uncoordinated = UncoordinatedConfig {
        position_max: 60.0,
        position_step: 10.0,
        heading_step_deg: 45.0,
        speed_step: 4.0,
        samples: 16,
        horizon: Some(3),
        chunk_states: 1000,
    };
    c
}

/// `small_cfg` with (numerically) deterministic dynamics: identical
/// noise-free roll responses, fixed airspeed, target acceleration and
/// turn bounded by 1e-9 m/s^2 and 1e-12 rad/s (the config needs them
/// positive; the speed and position they move are far below a grid step).
fn deterministic_cfg() -> Config {
    let mut c = small_cfg();
    c.roll_library.trajectories = 2;
    c.roll_library.wn = [4.5, 4.5];
    c.roll_library.zeta = [0.8, 0.8];
    c.roll_library.gust_std_deg = 0.0;
    c.uav.airspeed_std = 0.0;
    c.target.accel_max = 1e-9;
    c.target.turn_rate_max = 1e-12;
    c.uncoordinated.samples = 4;
    c
}

fn context(cfg: &Config, mode: MirrorMode) -> UncoordinatedContext {
    let lib = RollLibrary::synthesize(cfg).unwrap();
    UncoordinatedContext::with_mode(cfg, &lib, mode).unwrap()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Plane offset of the grid successor of plane position `p` under `s`.
fn offset(ctx: &UncoordinatedContext, s: &GridSample, p: usize) -> usize {
    let g = &ctx.grid;
    grid_offset(s, ctx.gx[p], ctx.gy[p], g.half() as i32, g.side as i32)
}

#[test]
fn presets_define_the_spec_grid() {
    let c = Config::preset("paper").unwrap();
    let g = GridSpec::from_config(&c);
    assert_eq!((g.side, g.headings, g.rolls(), g.speeds), (91, 24, 5, 17));
    assert_eq!(g.n_states(), 16_893_240);
    assert_eq!(c.uncoordinated.samples, 1000);
    assert_eq!(c.uncoordinated_horizon(), 15);
    assert_eq!(c.uncoordinated, UncoordinatedConfig::default());
    let q = Config::preset("quick").unwrap();
    assert_eq!(q.uncoordinated_horizon(), q.timing.horizon);
    // A config written before the section existed loads with the paper grid.
    let text = c.to_toml();
    let cut = &text[..text.find("[uncoordinated]").unwrap()];
    assert_eq!(Config::from_toml_str(cut, "old").unwrap(), c);
}

#[test]
fn bad_config_values_are_rejected_naming_the_field() {
    fn expect(f: impl Fn(&mut UncoordinatedConfig), field: &str) {
        let mut c = Config::preset("paper").unwrap();
        f(&mut c.uncoordinated);
        match c.validate() {
            Err(ConfigError::Invalid { field: got, .. }) => assert_eq!(got, field),
            other => panic!("expected an error on {field}, got {other:?}"),
        }
    }
    expect(|u| u.position_max = 0.0, "uncoordinated.position_max");
    expect(|u| u.position_max = f64::NAN, "uncoordinated.position_max");
    expect(|u| u.position_step = -5.0, "uncoordinated.position_step");
    expect(|u| u.position_step = 7.0, "uncoordinated.position_step"); // 225 / 7
    expect(|u| u.position_step = 0.05, "uncoordinated.position_step"); // 9001 per axis
    expect(|u| u.heading_step_deg = 0.0, "uncoordinated.heading_step_deg");
    expect(|u| u.heading_step_deg = 25.0, "uncoordinated.heading_step_deg");
    expect(|u| u.heading_step_deg = 720.0, "uncoordinated.heading_step_deg");
    expect(|u| u.speed_step = 0.3, "uncoordinated.speed_step"); // 8 / 0.3
    expect(|u| u.speed_step = f64::INFINITY, "uncoordinated.speed_step");
    expect(|u| u.samples = 0, "uncoordinated.samples");
    expect(|u| u.horizon = Some(0), "uncoordinated.horizon");
    expect(|u| u.chunk_states = 0, "uncoordinated.chunk_states");
    // Fine everywhere: too many states in all.
    expect(
        |u| {
            u.position_step = 0.25;
            u.heading_step_deg = 1.0;
            u.speed_step = 0.1;
        },
        "uncoordinated.position_step",
    );
    let mut c = Config::preset("paper").unwrap();
    c.uncoordinated.horizon = Some(4);
    assert!(c.validate().is_ok());
    assert_eq!(c.uncoordinated_horizon(), 4);
    // And from TOML, the dotted name reaches the user.
    let text = Config::preset("paper")
        .unwrap()
        .to_toml()
        .replace("heading_step_deg = 15.0", "heading_step_deg = 7.0");
    let e = Config::from_toml_str(&text, "x.toml").unwrap_err().to_string();
    assert!(e.contains("uncoordinated.heading_step_deg"), "{e}");
}

#[test]
fn grid_indexing_and_mirror_maps() {
    let ctx = context(&small_cfg(), MirrorMode::Reduce);
    let g = &ctx.grid;
    for i in (0..g.n_states()).step_by(7) {
        let p = g.point(i);
        assert_eq!(g.index(p), i);
        let m = g.mirror(i);
        assert_eq!(g.mirror(m), i);
        let (pm, u) = (
            g.point(m),
            UavRel {
                x: g.position(p.ix),
                y: g.position(p.iy),
                psi: g.heading(p.ih),
                roll: p.ir as u8,
            },
        );
        assert_eq!(g.nearest(&u, g.speed(p.iv)), Some(i));
        assert_eq!((pm.ix, pm.iv), (p.ix, p.iv));
        assert_eq!(g.position(pm.iy), -g.position(p.iy));
        // `==`: heading 0 reflects to -0.0.
        assert!(g.heading(pm.ih) == crate::model::state::reflect_angle(g.heading(p.ih)));
        assert_eq!(pm.ir, g.mirror_roll(p.ir));
    }
    // Off-grid points snap to the nearest node, clamped and wrapped.
    let u = UavRel {
        x: 1e4,
        y: -14.0,
        psi: 3.0,
        roll: 2,
    };
    let p = g.point(g.nearest(&u, 100.0).unwrap());
    assert_eq!((p.ix, p.iy, p.ih, p.iv), (12, 5, 4, 2));
    let p = g.point(g.nearest(&UavRel { psi: -0.3, ..u }, 6.4).unwrap());
    assert_eq!((p.ih, p.iv), (0, 0));
    assert_eq!(g.nearest(&UavRel { roll: 5, ..u }, 8.0), None);
    // Reduce computes about half of the states.
    let frac = ctx.computed_states() as f64 / g.n_states() as f64;
    assert!((0.5..0.6).contains(&frac), "{frac}");
}

#[test]
fn affine_successor_matches_world_frame_step() {
    // The precomputed sample applied to a position must give the state a
    // world-frame step of both vehicles gives (same draws, same order),
    // re-expressed in the new target frame: continuously to f32
    // precision, and on the grid except within 1e-3 grid units of a
    // rounding boundary (where f32 and f64 may round differently).
    let mut cfg = small_cfg();
    cfg.uncoordinated.position_max = 120.0; // successors mostly inside
    let ctx = context(&cfg, MirrorMode::Reduce);
    let g = &ctx.grid;
    let mut pick = Stream::new(1, Purpose::Test, &[]);
    let (mut compared, mut skipped) = (0, 0);
    for trial in 0..20_000u64 {
        let (ih, ir, iv) = (pick.below(g.headings), pick.below(5), pick.below(g.speeds));
        let iu = ctx.rolls.allowed(ir as u8).nth(pick.below(3)).unwrap_or(ir as u8) as usize;
        let p = pick.below(g.plane());
        let key = StreamKey::new(2, Purpose::Test, &[trial]);
        let d = ctx.draw(ir as u8, iu as u8, g.speed(iv), &mut key.stream(0));
        let s = ctx.sample_from_draw(ih, ir, iu, iv, &d).unwrap();

        let mut rng = key.stream(0);
        let t0 = TargetState {
            x: 0.0,
            y: 0.0,
            psi: 0.0,
            v: g.speed(iv),
        };
        let rel0 = UavRel {
            x: g.position(p % g.side),
            y: g.position(p / g.side),
            psi: g.heading(ih),
            roll: ir as u8,
        };
        let pose = ctx.uav.step(rel0.to_world(&t0), iu as u8, &mut rng);
        let t1 = ctx.target.step(t0, &mut rng);
        let rel = UavRel::from_world(&pose, &t1);

        let (x, y) = (ctx.gx[p] as f64, ctx.gy[p] as f64);
        let fx = s.ct as f64 * x + s.st as f64 * y + s.ox as f64;
        let fy = -(s.st as f64) * x + s.ct as f64 * y + s.oy as f64;
        let (wx, wy) = (rel.x / g.position_step, rel.y / g.position_step);
        assert!(
            (fx - wx).abs() < 1e-4 && (fy - wy).abs() < 1e-4,
            "{fx} {wx} {fy} {wy}"
        );

        let frac = |t: f64| (t - t.floor() - 0.5).abs();
        let hpos = rel.psi * g.headings as f64 / TAU;
        let vpos = (t1.v - g.v_min) / g.speed_step;
        if frac(wx) < 1e-3 || frac(wy) < 1e-3 || frac(hpos) < 1e-9 || frac(vpos) < 1e-9 {
            skipped += 1;
            continue;
        }
        let want = g.nearest(&rel, t1.v).unwrap();
        let got = g.block(s.speed as usize, s.heading as usize, iu) * g.plane() + offset(&ctx, &s, p);
        assert_eq!(g.point(got), g.point(want), "trial {trial}");
        compared += 1;
    }
    assert!(skipped < compared / 100, "{skipped} skipped of {compared}");
}

/// Enumeration of every action sequence on the grid for deterministic
/// dynamics (test helper).
struct BruteForce<'a> {
    ctx: &'a UncoordinatedContext,
    alt: usize,
    samples: std::cell::RefCell<Vec<GridSample>>,
}

impl BruteForce<'_> {
    /// The grid successor of state `i` under action `u` at step `t`: the
    /// combination's first sample (all of them agree).
    fn successor(&self, t: usize, i: usize, u: usize) -> usize {
        let (ctx, g) = (self.ctx, &self.ctx.grid);
        let pt = g.point(i);
        let mut samples = self.samples.borrow_mut();
        ctx.combo_samples(self.alt, t, (pt.ih, pt.ir, u, pt.iv), &mut samples)
            .unwrap();
        let p = i % g.plane();
        let o = offset(ctx, &samples[0], p);
        assert!(samples.iter().all(|s| offset(ctx, s, p) == o));
        g.block(samples[0].speed as usize, samples[0].heading as usize, u) * g.plane() + o
    }

    /// Minimum over all action sequences from state `i` at step `t` of
    /// the summed stage costs through step K.
    fn best(&self, t: usize, i: usize) -> f64 {
        let (ctx, g) = (self.ctx, &self.ctx.grid);
        let c = ctx.cost[self.alt][i % g.plane()];
        if t == ctx.horizon {
            return c;
        }
        let r = g.point(i).ir as u8;
        let m = ctx
            .rolls
            .allowed(r)
            .map(|u| self.best(t + 1, self.successor(t, i, u as usize)))
            .fold(f64::INFINITY, f64::min);
        c + m
    }
}

#[test]
fn value_iteration_equals_brute_force_on_deterministic_dynamics() {
    // With deterministic dynamics, V_0(z) is the minimum over all action
    // sequences of the summed stage costs along the grid trajectory. The
    // enumeration uses each step's own first sample of the combination
    // (all N_s samples coincide); the successor map itself is checked
    // against the world frame in `affine_successor_matches_world_frame_step`.
    // Tolerance: V is stored as f32 at each of the K steps (6e-8 each).
    let cfg = deterministic_cfg();
    for mode in [MirrorMode::Reduce, MirrorMode::Independent] {
        let ctx = context(&cfg, mode);
        let g = &ctx.grid;
        let alt = 1;
        let pol = solve_altitude(&ctx, alt, &|_| {}).unwrap();
        let bf = BruteForce {
            ctx: &ctx,
            alt,
            samples: std::cell::RefCell::new(Vec::new()),
        };
        for i in (0..g.n_states()).step_by(3) {
            let want = bf.best(0, i);
            let got = pol.values[i] as f64;
            assert!(
                (got - want).abs() <= 1e-5 * want,
                "{mode:?} state {i}: {got} vs {want}"
            );
            // The chosen first action attains the optimum.
            let u = pol.actions[i] as usize;
            let via = ctx.cost[alt][i % g.plane()] + bf.best(1, bf.successor(0, i, u));
            assert!(
                via <= want * (1.0 + 1e-6),
                "{mode:?} state {i}: action {u} gives {via} > {want}"
            );
        }
    }
}

#[test]
fn chunking_and_thread_count_do_not_change_bits() {
    let run = |mode: MirrorMode, chunk: usize, threads: usize| {
        let mut cfg = small_cfg();
        cfg.uncoordinated.chunk_states = chunk;
        let ctx = context(&cfg, mode);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| solve_altitude(&ctx, 0, &|_| {})).unwrap()
    };
    for mode in [MirrorMode::Reduce, MirrorMode::Independent] {
        let a = run(mode, 1000, 1);
        for (chunk, threads) in [(4099, 2), (1 << 20, 2), (777, 3)] {
            let b = run(mode, chunk, threads);
            assert_eq!(bits(&a.values), bits(&b.values), "{mode:?} {chunk} {threads}");
            assert_eq!(a.actions, b.actions);
        }
    }
}

#[test]
fn reduction_is_the_explicit_mirror_computation_bit_for_bit() {
    let cfg = small_cfg();
    let a = solve_altitude(&context(&cfg, MirrorMode::Reduce), 0, &|_| {}).unwrap();
    let b = solve_altitude(&context(&cfg, MirrorMode::Explicit), 0, &|_| {}).unwrap();
    assert_eq!(bits(&a.values), bits(&b.values));
    assert_eq!(a.actions, b.actions);
    // Independent draws give a different (equally valid) table.
    let c = solve_altitude(&context(&cfg, MirrorMode::Independent), 0, &|_| {}).unwrap();
    assert_ne!(bits(&a.values), bits(&c.values));
}

#[test]
fn policy_is_mirror_equivariant() {
    let ctx = context(&small_cfg(), MirrorMode::Reduce);
    let g = &ctx.grid;
    let p = solve_altitude(&ctx, 1, &|_| {}).unwrap();
    let mut fixed = 0;
    for i in 0..g.n_states() {
        let m = g.mirror(i);
        assert_eq!(p.values[m].to_bits(), p.values[i].to_bits(), "state {i}");
        assert!(ctx.rolls.is_allowed(g.point(i).ir as u8, p.actions[i]));
        if m == i {
            fixed += 1; // its own mirror: any tie-break breaks equivariance
        } else {
            assert_eq!(
                p.actions[m] as usize,
                g.mirror_roll(p.actions[i] as usize),
                "state {i}"
            );
        }
    }
    assert_eq!(fixed, 2 * g.speeds * g.side);
}

#[test]
fn mirrored_samples_are_samples_of_the_mirrored_combination() {
    // The reduction's premise: the mirror of a sampled successor is the
    // successor of the mirrored combination under the mirrored draw
    // (mirror trajectory of the library, same airspeed and acceleration,
    // opposite turn). Equal up to the last bits of the library tables.
    let ctx = context(&small_cfg(), MirrorMode::Reduce);
    let g = &ctx.grid;
    let mut pick = Stream::new(3, Purpose::Test, &[]);
    for _ in 0..5000 {
        let (ih, ir, iv) = (pick.below(g.headings), pick.below(5), pick.below(g.speeds));
        let iu = ctx.rolls.allowed(ir as u8).nth(pick.below(3)).unwrap_or(ir as u8) as usize;
        let d = ctx.draw(ir as u8, iu as u8, g.speed(iv), &mut pick);
        let a = ctx.sample_from_draw(ih, ir, iu, iv, &d).unwrap().mirrored(g);
        let md = ctx.mirror_draw(ir, iu, &d).unwrap();
        let b = ctx
            .sample_from_draw(
                g.mirror_heading(ih),
                g.mirror_roll(ir),
                g.mirror_roll(iu),
                iv,
                &md,
            )
            .unwrap();
        for (x, y) in [(a.ct, b.ct), (a.st, b.st), (a.ox, b.ox), (a.oy, b.oy)] {
            assert!((x - y).abs() <= 1e-6 * x.abs().max(1.0), "{a:?} {b:?}");
        }
        assert_eq!((a.heading, a.speed), (b.heading, b.speed), "{a:?} {b:?}");
    }
}

#[test]
fn asymmetric_library_is_solved_without_the_reduction() {
    let cfg = small_cfg();
    let lib = RollLibrary::synthesize(&cfg).unwrap();
    // Nudge one sample of one trajectory: (15 -> 30 deg) loses its mirror.
    let csv = lib.to_csv();
    let line = csv.lines().position(|l| l.starts_with("15,30,0,1,")).unwrap();
    let csv: String = csv
        .lines()
        .enumerate()
        .map(|(i, l)| {
            if i == line {
                let (head, phi) = l.rsplit_once(',').unwrap();
                format!("{head},{}\n", phi.parse::<f64>().unwrap() + 0.01)
            } else {
                format!("{l}\n")
            }
        })
        .collect();
    let bent = RollLibrary::from_csv(&csv, "bent", &cfg).unwrap();
    assert_eq!(
        UncoordinatedContext::new(&cfg, &bent).unwrap().mode,
        MirrorMode::Independent
    );
    assert!(matches!(
        UncoordinatedContext::with_mode(&cfg, &bent, MirrorMode::Reduce),
        Err(UncoordinatedError::Asymmetric(MirrorMode::Reduce))
    ));
    assert_eq!(
        UncoordinatedContext::new(&cfg, &lib).unwrap().mode,
        MirrorMode::Reduce
    );
    // A CSV round trip keeps the synthetic library's symmetry.
    let back = RollLibrary::from_csv(&lib.to_csv(), "back", &cfg).unwrap();
    assert_eq!(
        UncoordinatedContext::new(&cfg, &back).unwrap().mode,
        MirrorMode::Reduce
    );
}

#[test]
fn dispatched_and_portable_accumulate_agree() {
    let ctx = context(&small_cfg(), MirrorMode::Reduce);
    let g = &ctx.grid;
    let mut rng = Stream::new(4, Purpose::Test, &[]);
    let v: Vec<f32> = (0..g.n_states())
        .map(|_| rng.uniform_in(0.0, 1e4) as f32)
        .collect();
    let mut samples = Vec::new();
    ctx.combo_samples(0, 0, (3, 1, 2, 1), &mut samples).unwrap();
    let planes: Vec<usize> = samples
        .iter()
        .map(|s| g.block(s.speed as usize, s.heading as usize, 2) * g.plane())
        .collect();
    let mut a = vec![0.0; g.plane()];
    let mut b = vec![0.0; g.plane()];
    accumulate_dispatch(&v, &planes, &samples, &ctx.gx, &ctx.gy, &mut a, g.half());
    accumulate_all(&v, &planes, &samples, &ctx.gx, &ctx.gy, &mut b, g.half());
    assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
    // And one position by hand.
    let p = 40;
    let want: f64 = samples
        .iter()
        .zip(&planes)
        .map(|(s, &o)| v[o + offset(&ctx, s, p)] as f64)
        .sum();
    assert_eq!(a[p], want);
}

#[test]
fn run_chunk_and_assemble_reject_bad_inputs() {
    let ctx = context(&small_cfg(), MirrorMode::Reduce);
    let v3 = ctx.terminal(0).unwrap();
    let t = UncoordinatedTask {
        altitude: 0,
        k: 2,
        chunk: 0,
    };
    assert!(run_chunk(&ctx, t, &v3).is_ok());
    let bad = [
        UncoordinatedTask { altitude: 2, ..t },
        UncoordinatedTask { k: 3, ..t },
        UncoordinatedTask {
            chunk: ctx.n_chunks(),
            ..t
        },
        UncoordinatedTask { k: 1, ..t }, // needs V_2, gets V_3
        UncoordinatedTask { altitude: 1, ..t },
    ];
    for b in bad {
        assert!(
            matches!(run_chunk(&ctx, b, &v3), Err(UncoordinatedError::Task { .. })),
            "{b:?}"
        );
    }
    let mut short = v3.clone();
    short.values.pop();
    assert!(run_chunk(&ctx, t, &short).is_err());
    assert!(ctx.terminal(2).is_err());

    let chunks: Vec<ChunkResult> = ctx
        .tasks(0, 2)
        .iter()
        .map(|&t| run_chunk(&ctx, t, &v3).unwrap())
        .collect();
    assert!(assemble(&ctx, 0, 2, chunks.clone()).is_ok());
    assert!(assemble(&ctx, 0, 2, chunks[1..].to_vec()).is_err()); // missing
    let mut twice = chunks.clone();
    twice.push(chunks[0].clone());
    assert!(assemble(&ctx, 0, 2, twice).is_err());
    let mut cut = chunks.clone();
    cut[0].values.pop();
    assert!(assemble(&ctx, 0, 2, cut).is_err());
    assert!(assemble(&ctx, 0, 1, chunks.clone()).is_err());
    // Any order assembles to the same table.
    let mut rev = chunks.clone();
    rev.reverse();
    assert_eq!(
        assemble(&ctx, 0, 2, rev).unwrap(),
        assemble(&ctx, 0, 2, chunks).unwrap()
    );
}

fn small_policy() -> (UncoordinatedContext, UncoordinatedPolicy) {
    let mut cfg = small_cfg();
    cfg.uncoordinated.horizon = Some(2);
    let ctx = context(&cfg, MirrorMode::Reduce);
    let p = solve(&ctx, &|_| {}).unwrap();
    (ctx, p)
}

#[test]
fn policy_roundtrip_and_corrupt_bytes() {
    let (_, p) = small_policy();
    let bytes = p.to_bytes().unwrap();
    let back = UncoordinatedPolicy::from_bytes(&bytes).unwrap();
    assert_eq!(back, p);
    assert_eq!(back.digest(), p.digest());
    let mut other = p.clone();
    other.provenance.crate_version = "9.9.9".into();
    assert_eq!(other.digest(), p.digest());

    assert!(matches!(
        UncoordinatedPolicy::from_bytes(b"nonsense"),
        Err(UncoordinatedError::Magic)
    ));
    let mut wrong = bytes.clone();
    wrong[8..12].copy_from_slice(&7u32.to_le_bytes());
    assert!(matches!(
        UncoordinatedPolicy::from_bytes(&wrong),
        Err(UncoordinatedError::Schema { found: 7 })
    ));
    for cut in [12, 13, 100, bytes.len() / 2, bytes.len() - 1] {
        assert!(
            matches!(
                UncoordinatedPolicy::from_bytes(&bytes[..cut]),
                Err(UncoordinatedError::Decode(_))
            ),
            "cut at {cut}"
        );
    }
    let mut long = bytes.clone();
    long.push(0);
    assert!(matches!(
        UncoordinatedPolicy::from_bytes(&long),
        Err(UncoordinatedError::Decode(_))
    ));
    // Flipping bytes anywhere never panics, and changed content shows in the digest.
    let mut rng = Stream::new(5, Purpose::Test, &[]);
    for _ in 0..200 {
        let mut b = bytes.clone();
        let i = 12 + rng.below(b.len() - 12);
        b[i] ^= 1 << rng.below(8);
        if let Ok(q) = UncoordinatedPolicy::from_bytes(&b) {
            assert!(q != p);
        }
    }
    // Content that decodes but is wrong is named.
    let invalid = |f: &dyn Fn(&mut UncoordinatedPolicy)| {
        let mut q = p.clone();
        f(&mut q);
        match UncoordinatedPolicy::from_bytes(&q.to_bytes().unwrap()) {
            Err(UncoordinatedError::Invalid(m)) => m,
            other => panic!("expected Invalid, got {other:?}"),
        }
    };
    assert!(invalid(&|q| q.altitudes[0].actions[0] = 4).contains("not allowed"));
    assert!(invalid(&|q| q.altitudes[1].values[5] = f32::NAN).contains("not finite"));
    assert!(invalid(&|q| {
        q.altitudes[1].values.pop();
    })
    .contains("grid states"));
    assert!(invalid(&|q| q.horizon = 5).contains("horizon"));
    assert!(invalid(&|q| q.grid.side = 11).contains("grid"));
    assert!(invalid(&|q| q.altitudes.swap(0, 1)).contains("altitude"));
}

#[test]
fn strategy_applies_each_uavs_own_table() {
    let (ctx, mut p) = small_policy();
    let g = ctx.grid.clone();
    // Altitude 0 always holds; altitude 1 always steps toward -30 deg.
    for (i, a) in p.altitudes[0].actions.iter_mut().enumerate() {
        *a = g.point(i).ir as u8;
    }
    for (i, a) in p.altitudes[1].actions.iter_mut().enumerate() {
        *a = g.point(i).ir.saturating_sub(1) as u8;
    }
    let st = UncoordinatedStrategy::new(&p);
    let mut rng = Stream::new(6, Purpose::Test, &[]);
    for _ in 0..500 {
        let mut s = initial_condition(&ctx.config, &ctx.rolls, &mut rng);
        s.uav[0].roll = rng.below(5) as u8;
        s.uav[1].roll = rng.below(5) as u8;
        let a = st.decide(&s, 0, 0);
        assert_eq!(a.0, [s.uav[0].roll, s.uav[1].roll.saturating_sub(1)]);
    }
    // The solved tables are looked up at the nearest grid point.
    let (_, p) = small_policy();
    let st = UncoordinatedStrategy::new(&p);
    let s = State {
        uav: [
            UavRel {
                x: 21.0,
                y: -38.0,
                psi: 0.1,
                roll: 3,
            },
            UavRel {
                x: -4.0,
                y: 1e3,
                psi: -3.0,
                roll: 0,
            },
        ],
        v: 9.0,
    };
    let i0 = g.index(GridPoint {
        ix: 8,
        iy: 2,
        ih: 0,
        ir: 3,
        iv: 1,
    });
    let i1 = g.index(GridPoint {
        ix: 6,
        iy: 12,
        ih: 4,
        ir: 0,
        iv: 1,
    });
    assert_eq!(
        st.decide(&s, 0, 0).0,
        [p.altitudes[0].actions[i0], p.altitudes[1].actions[i1]]
    );
    assert_eq!(st.name(), "uncoordinated");
}

#[test]
fn closed_loop_keeps_the_uavs_near_the_target() {
    // A coarse but full-size grid, evaluated in closed loop on the true
    // continuous dynamics against the random strategy on the same target
    // trajectories and initial conditions (common random numbers).
    // Random's costs are heavy-tailed (UAVs drift off, cost ~ rho^4), so
    // the comparison is a sign test: under "no difference" the number of
    // runs where uncoordinated is cheaper is Binomial(100, 1/2), and
    // P(>= 90) < 1e-15. Its own mean must also stay below the ~95 m^2 of
    // the naive turn-toward-the-target rule (SPEC 6) by 5 standard errors.
    let mut cfg = Config::preset("quick").unwrap();
    cfg.roll_library.trajectories = 20;
    cfg.uncoordinated = UncoordinatedConfig {
        position_max: 225.0,
        position_step: 15.0,
        heading_step_deg: 30.0,
        speed_step: 4.0,
        samples: 30,
        horizon: Some(6),
        chunk_states: 8192,
    };
    let lib = RollLibrary::synthesize(&cfg).unwrap();
    let ctx = UncoordinatedContext::new(&cfg, &lib).unwrap();
    let p = solve(&ctx, &|_| {}).unwrap();
    let kernel = TransitionKernel::new(&cfg, &lib);
    let rolls = RollSet::from_config(&cfg);
    let init = |_: u64, rng: &mut Stream| initial_condition(&cfg, &rolls, rng);
    let (runs, steps, warmup) = (100, 150, 30);
    let unc = simulate_runs(
        &kernel,
        &UncoordinatedStrategy::new(&p),
        9,
        runs,
        steps,
        warmup,
        &init,
    );
    let random = RandomStrategy {
        rolls: rolls.clone(),
        seed: 9,
    };
    let rnd = simulate_runs(&kernel, &random, 9, runs, steps, warmup, &init);
    let better = unc
        .iter()
        .zip(&rnd)
        .filter(|(a, b)| a.mean_cost < b.mean_cost)
        .count();
    let (um, se) = crate::strategy::closed_loop::mean_and_se(&unc);
    let (rm, _) = crate::strategy::closed_loop::mean_and_se(&rnd);
    eprintln!("uncoordinated {um:.1} m^2 (se {se:.1}), random {rm:.3e}, uncoordinated cheaper in {better}/{runs} runs");
    assert!(better >= 90, "{better}");
    assert!(um + 5.0 * se < 95.0, "{um} (se {se})");
}

/// The quick preset end to end, timed (`cargo test -p tandem --lib
/// --release quick_preset_solve -- --ignored --nocapture`): solve time,
/// throughput, and the closed-loop cost of the policy on the preset's
/// steady-state protocol.
#[test]
#[ignore = "minutes; run by hand to size the quick preset"]
fn quick_preset_solve() {
    let cfg = Config::preset("quick").unwrap();
    let lib = RollLibrary::synthesize(&cfg).unwrap();
    let ctx = UncoordinatedContext::new(&cfg, &lib).unwrap();
    let t = std::time::Instant::now();
    let p = solve(&ctx, &|_| {}).unwrap();
    let secs = t.elapsed().as_secs_f64();
    let lookups = 2 * ctx.horizon as u64 * ctx.lookups_per_step();
    eprintln!(
        "quick: {} states ({} computed), K = {}, N_s = {}: solved in {secs:.1} s on {} threads, {:.3e} lookups/s",
        ctx.grid.n_states(),
        ctx.computed_states(),
        ctx.horizon,
        ctx.samples,
        rayon::current_num_threads(),
        lookups as f64 / secs
    );
    let kernel = TransitionKernel::new(&cfg, &lib);
    let rolls = RollSet::from_config(&cfg);
    let init = |_: u64, rng: &mut Stream| initial_condition(&cfg, &rolls, rng);
    let e = &cfg.evaluation;
    let r = simulate_runs(
        &kernel,
        &UncoordinatedStrategy::new(&p),
        cfg.seed,
        e.runs,
        e.steps,
        e.warmup,
        &init,
    );
    let (m, se) = crate::strategy::closed_loop::mean_and_se(&r);
    eprintln!(
        "quick uncoordinated closed loop: {m:.2} m^2 (se {se:.2}) over {} runs",
        e.runs
    );
}

#[test]
fn job_blobs_roundtrip_and_results_are_validated() {
    let cfg = small_cfg();
    let ctx = context(&cfg, MirrorMode::Reduce);
    let k = ctx.horizon - 1;
    let v = ctx.terminal(1).unwrap();
    let tasks = ctx.tasks(1, k);
    assert!(tasks.len() > 2, "several chunks per step");
    let results: Vec<ChunkResult> = tasks.iter().map(|&t| run_chunk(&ctx, t, &v).unwrap()).collect();
    for r in &results {
        ctx.check_result(r, k).unwrap();
        assert_eq!(r.values.len(), ctx.chunk_len(r.task.chunk));
        assert!(r.values.len() * 5 <= ctx.max_chunk_bytes());
    }
    // Checkpoint batch round trip.
    let batch = ChunkBatch {
        k,
        results: results.clone(),
    };
    assert_eq!(ChunkBatch::from_bytes(&batch.to_bytes().unwrap()).unwrap(), batch);
    assert!(matches!(
        ChunkBatch::from_bytes(b"TANDEMF\x01\x01\0\0\0"),
        Err(UncoordinatedError::Magic)
    ));
    let mut cut = batch.to_bytes().unwrap();
    cut.truncate(cut.len() - 3);
    assert!(matches!(
        ChunkBatch::from_bytes(&cut),
        Err(UncoordinatedError::Decode(_))
    ));
    // Each kind of malformed result is refused, naming the task.
    let expect = |f: &dyn Fn(&mut ChunkResult), step: usize, what: &str| {
        let mut r = results[1].clone();
        f(&mut r);
        let e = ctx.check_result(&r, step).unwrap_err().to_string();
        assert!(e.contains(what) && e.contains("chunk: 1"), "{what}: {e}");
    };
    expect(&|r| r.values.truncate(r.values.len() - 1), k, "values and");
    expect(&|r| r.actions.push(0), k, "values and");
    expect(&|r| r.values[3] = f32::NAN, k, "not finite");
    expect(&|r| r.actions[0] = 200, k, "not allowed");
    expect(&|_| {}, k - 1, "not a task of step");
    expect(&|r| r.task.altitude = 2, k, "altitude index");
    let mut r = results[0].clone();
    r.task.chunk = ctx.n_chunks();
    assert!(ctx.check_result(&r, k).is_err());
    // The assembled table and the step index round trip; a table is
    // checked against the altitude and step it is read for.
    let table = assemble(&ctx, 1, k, results).unwrap();
    let bytes = table.to_bytes().unwrap();
    assert_eq!(ctx.decode_table(&bytes, 1, k).unwrap(), table);
    assert!(ctx.decode_table(&bytes, 0, k).is_err());
    assert!(ctx.decode_table(&bytes, 1, k - 1).is_err());
    let mut bad = table.clone();
    bad.values[7] = f32::INFINITY;
    let e = ctx
        .decode_table(&bad.to_bytes().unwrap(), 1, k)
        .unwrap_err()
        .to_string();
    assert!(e.contains("state 7"), "{e}");
    let idx = StepTables {
        k,
        tables: [crate::store::sha256_hex(b"a"), crate::store::sha256_hex(b"b")],
    };
    assert_eq!(StepTables::from_bytes(&idx.to_bytes().unwrap(), k).unwrap(), idx);
    assert!(StepTables::from_bytes(&idx.to_bytes().unwrap(), k + 1).is_err());
    let junk = StepTables {
        k,
        tables: ["../x".into(), idx.tables[1].clone()],
    };
    assert!(StepTables::from_bytes(&junk.to_bytes().unwrap(), k).is_err());
}
