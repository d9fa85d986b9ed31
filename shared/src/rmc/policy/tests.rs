//! Unit tests of the policy: pinned config hashes, bit-identity of the
//! batched, four-lane and one-state evaluations, and the file formats.

use super::evaluator::Located;
use super::format::{MAGIC_DEPLOY, MAGIC_FULL};
use super::schema::LEGACY_SCHEMA;
use super::slots::{allowed_slots, allowed_span, argmin_allowed, argmin_allowed4};
use super::*;
use crate::model::config::Config;
use crate::model::kernel::StateBatch;
use crate::model::roll::{RollIndex, RollSet};
use crate::model::state::{JointAction, RollPair};
use crate::num::rng::{Purpose, Stream};
use crate::regress::basis::N_BASIS;
use crate::regress::mesh::test_support::cfg;
use crate::regress::partition::Partition;
use crate::strategy::closed_loop::initial_condition;

#[test]
fn preset_config_hashes_are_pinned() {
    // Every digest covers the config's TOML: a preset's bytes must not
    // change (a config without roll_library.file is stored as written).
    for (name, want) in [
        (
            "paper",
            "ff1cdead4fadff726cac601d9416b016fb2d83cb654fe72acd1b2537eb01eb67",
        ),
        (
            "quick",
            "adc3af38a8c9eb5ba4ce1645a89425a59fda6f5963d53df139fb96b30bdcc662",
        ),
    ] {
        let c = Config::preset(name).unwrap();
        assert_eq!(config_hash(&c.with_library_content("ab")), config_hash(&c));
        assert_eq!(config_hash(&c), want, "{name}");
    }
}

fn setup(mode: crate::model::config::Symmetry) -> (Config, QEvaluator, StepQ) {
    setup_with([2, 2, 2, 2, 2, 2, 1], mode, 3)
}

/// An evaluator over `cells` and a `Q` of uniform [-1, 1] coefficients.
fn setup_with(
    cells: [usize; 7],
    mode: crate::model::config::Symmetry,
    seed: u64,
) -> (Config, QEvaluator, StepQ) {
    let c = cfg(cells, 100, mode);
    let (_, part) = Partition::build(&c).unwrap();
    let ev = QEvaluator::with_partition(&c, part);
    let mut q = StepQ::zeros(0, ev.sym.roll_pairs().len(), ev.partition.n_cells());
    let mut rng = Stream::new(seed, Purpose::Test, &[]);
    for x in q.coef.iter_mut() {
        *x = rng.uniform_in(-1.0, 1.0);
    }
    (c, ev, q)
}

#[test]
fn dispatched_and_portable_decisions_agree() {
    let (c, ev, q) = setup(crate::model::config::Symmetry::Paper);
    let mut rng = Stream::new(4, Purpose::Test, &[]);
    let mut batch = StateBatch::with_capacity(3000);
    for _ in 0..3000 {
        let mut s = initial_condition(&c, &ev.rolls, &mut rng);
        s.uav[0].roll = rng.below(5) as u8;
        s.uav[1].roll = rng.below(5) as u8;
        batch.push(&s);
    }
    let mut a = vec![JointAction([0, 0]); 3000];
    let mut b = a.clone();
    ev.decide_all(&q, &batch, &mut a);
    ev.decide_all_portable(&q, &batch, &mut b);
    assert_eq!(a, b);
    // Grouping by block changes nothing: one state at a time agrees.
    let one: Vec<JointAction> = (0..3000).map(|i| ev.decide(&q, &batch.get(i)).0).collect();
    assert_eq!(a, one);
    // And every decision is an allowed action from the state's rolls.
    for (i, act) in a.iter().enumerate() {
        let s = batch.get(i);
        assert!(ev.rolls.is_allowed(s.uav[0].roll, act.0[0]) && ev.rolls.is_allowed(s.uav[1].roll, act.0[1]));
    }
}

/// The per-thread scratch (block counters kept at zero between calls,
/// sized by the largest table seen) carries nothing from one batch to
/// the next: batches of several sizes, with states outside the tables
/// (a roll off the set, NaN and far positions), alternate between two
/// evaluators of different table sizes, and every decision is the
/// one-state decision.
#[test]
fn batches_in_sequence_decide_as_single_states() {
    let big = setup(crate::model::config::Symmetry::Paper);
    let small = setup_with([1, 1, 2, 1, 1, 2, 1], crate::model::config::Symmetry::None, 5);
    let mut rng = Stream::new(6, Purpose::Test, &[]);
    for (round, n) in [3000usize, 1, 0, 17, 500, 2, 3000, 5].into_iter().enumerate() {
        let (c, ev, q) = if round % 2 == 0 { &big } else { &small };
        let mut batch = StateBatch::with_capacity(n);
        for i in 0..n {
            let mut s = initial_condition(c, &ev.rolls, &mut rng);
            s.uav[0].roll = rng.below(5) as u8;
            s.uav[1].roll = rng.below(5) as u8;
            match i % 23 {
                3 => s.uav[1].roll = 9,
                7 => s.uav[0].x = f64::NAN,
                11 => s.uav[1].y = 1e6,
                _ => {}
            }
            batch.push(&s);
        }
        let mut a = vec![JointAction([0, 0]); n];
        ev.decide_all(q, &batch, &mut a);
        for (i, act) in a.iter().enumerate() {
            assert_eq!(*act, ev.decide(q, &batch.get(i)).0, "round {round}, state {i}");
        }
    }
}

#[test]
fn allowed_slot_mask_matches_slot_action() {
    for n in 1..=7usize {
        let rolls = RollSet::new(&(0..n).map(|i| i as f64 * 10.0).collect::<Vec<_>>());
        for r1 in 0..n as u8 {
            for r2 in 0..n as u8 {
                let rp = RollPair([r1, r2]);
                let m = allowed_slots(&rolls, rp);
                for slot in 0..ACTION_SLOTS {
                    assert_eq!(
                        m >> slot & 1 == 1,
                        slot_action(&rolls, rp, slot).is_some(),
                        "{n} {rp:?} {slot}"
                    );
                }
                assert_eq!(m >> ACTION_SLOTS, 0);
            }
        }
    }
}

/// A value drawn from a mix of ordinary numbers and the edge cases the
/// selects must order like the scalar comparisons: +-0, +-inf, NaN,
/// and ties (a few repeated values).
fn edgy(rng: &mut Stream) -> f64 {
    match rng.below(10) {
        0 => [0.0, -0.0, f64::INFINITY, f64::NEG_INFINITY, f64::NAN][rng.below(5)],
        1..=3 => [1.5, -2.25, 7.0][rng.below(3)],
        _ => rng.uniform_in(-10.0, 10.0),
    }
}

#[test]
fn four_lane_argmin_is_the_scalar_argmin_bit_for_bit() {
    let mut rng = Stream::new(6, Purpose::Test, &[]);
    for _ in 0..20_000 {
        let sums: [[f64; 4]; ACTION_SLOTS] = std::array::from_fn(|_| std::array::from_fn(|_| edgy(&mut rng)));
        // Any mask, including none allowed and all allowed.
        let allowed: [u16; 4] = std::array::from_fn(|_| rng.below(1 << ACTION_SLOTS) as u16);
        let four = argmin_allowed4(&sums, allowed);
        for t in 0..4 {
            let lane: [f64; ACTION_SLOTS] = std::array::from_fn(|slot| sums[slot][t]);
            let (slot, v) = argmin_allowed(&lane, allowed[t]);
            assert_eq!(four[t].0, slot, "lane {t} of {sums:?} mask {:b}", allowed[t]);
            assert_eq!(four[t].1.to_bits(), v.to_bits(), "lane {t} of {sums:?}");
        }
    }
}

/// The four-state evaluation (grouped states of one block) and the
/// two-state one of leftovers (any blocks) give each state the slot and
/// value bits of evaluating it alone, with and without the two
/// decoupled-feature terms, and with states repeated within a group.
#[test]
fn four_state_evaluation_is_one_state_evaluation_bit_for_bit() {
    let (_, ev, q36) = setup(crate::model::config::Symmetry::Paper);
    let mut rng = Stream::new(7, Purpose::Test, &[]);
    let (nrp, nc) = (q36.n_roll_pairs, q36.n_cells);
    let mut q38 = StepQ::zeros_with(0, nrp, nc, N_BASIS + 2);
    for x in q38.coef.iter_mut() {
        *x = rng.uniform_in(-1.0, 1.0);
    }
    for (q, nt) in [(&q36, N_BASIS), (&q38, N_BASIS + 2)] {
        assert_eq!(q.n_terms(), nt);
        for _ in 0..2_000 {
            let block = rng.below(nrp * nc) as u32;
            let rpi = block as usize / nc;
            let mut located = || Located {
                map: crate::regress::symmetry::SymmetryMap::Identity,
                rp: ev.sym.roll_pairs()[rpi],
                block,
                x: std::array::from_fn(|_| edgy(&mut rng)),
                feat: std::array::from_fn(|_| std::array::from_fn(|_| rng.uniform_in(-5.0, 5.0))),
            };
            let mut ls: Vec<Located> = (0..4).map(|_| located()).collect();
            if rng.below(4) == 0 {
                ls[3] = ls[1];
            }
            let xt = std::array::from_fn(|j| std::array::from_fn(|t| ls[t].x[j]));
            let feat = std::array::from_fn(|t| &ls[t].feat);
            let four = ev.evaluate4(q, nt, block as usize, ls[0].rp, &xt, feat);
            // Leftover pairs: the first state with one of another block.
            let other = rng.below(nrp * nc);
            let other_rp = ev.sym.roll_pairs()[other / nc];
            let two = ev.evaluate(
                q,
                nt,
                [block as usize, other],
                [ls[0].rp, other_rp],
                [&ls[0].x, &ls[1].x],
                [&ls[0].feat, &ls[1].feat],
            );
            let one = |block: usize, rp: RollPair, l: &Located| {
                ev.evaluate(q, nt, [block], [rp], [&l.x], [&l.feat])[0]
            };
            let alone = one(other, other_rp, &ls[1]);
            assert_eq!(
                (two[1].0, two[1].1.to_bits()),
                (alone.0, alone.1.to_bits()),
                "{nt} terms"
            );
            for t in 0..4 {
                let (slot, v) = one(block as usize, ls[t].rp, &ls[t]);
                assert_eq!(four[t].0, slot, "state {t}, {nt} terms");
                assert_eq!(four[t].1.to_bits(), v.to_bits(), "state {t}, {nt} terms");
                if t == 0 {
                    assert_eq!((two[0].0, two[0].1.to_bits()), (slot, v.to_bits()), "{nt} terms");
                }
            }
        }
    }
}

/// The spans `evaluate4` sums over are the argmin's allowed slots, for
/// every roll pair of sets of one to seven rolls.
#[test]
fn allowed_spans_are_the_allowed_slots() {
    for n in 1..=7usize {
        let deg: Vec<f64> = (0..n).map(|i| 15.0 * i as f64 - 45.0).collect();
        let rolls = RollSet::new(&deg);
        for r1 in 0..n as RollIndex {
            for r2 in 0..n as RollIndex {
                let ((a1, n1), (a2, n2)) = (allowed_span(&rolls, r1), allowed_span(&rolls, r2));
                let mut m = 0u16;
                for d1 in a1..a1 + n1 {
                    for d2 in a2..a2 + n2 {
                        m |= 1 << (d1 * 3 + d2);
                    }
                }
                assert_eq!(
                    m,
                    allowed_slots(&rolls, RollPair([r1, r2])),
                    "n {n}, rolls ({r1}, {r2})"
                );
            }
        }
    }
}

#[test]
fn argmin_matches_brute_force_and_slots_roundtrip() {
    let (c, ev, q) = setup(crate::model::config::Symmetry::None);
    let mut rng = Stream::new(5, Purpose::Test, &[]);
    for _ in 0..500 {
        let mut s = initial_condition(&c, &ev.rolls, &mut rng);
        s.uav[0].roll = rng.below(5) as u8;
        s.uav[1].roll = rng.below(5) as u8;
        let (a, v) = ev.decide(&q, &s);
        let rp = s.roll_pair();
        let rpi = ev.sym.roll_pair_index(rp).unwrap();
        let cell = ev.partition.cell_of(&s.chi()).unwrap();
        let x = ev.partition.clamp(cell, &s.chi());
        let best = JointAction::allowed(&ev.rolls, rp)
            .into_iter()
            .map(|u| {
                let slot = action_slot(rp, u);
                assert_eq!(slot_action(&ev.rolls, rp, slot), Some(u));
                (
                    u,
                    crate::regress::basis::eval_quadratic(&q.get(rpi, cell as usize, slot), &x),
                )
            })
            .fold(
                (a, f64::INFINITY),
                |b, (u, val)| if val < b.1 { (u, val) } else { b },
            );
        assert_eq!(a, best.0);
        assert!((v - best.1).abs() <= 1e-9 * v.abs().max(1.0));
    }
}

#[test]
fn out_of_domain_names_the_callers_fields_in_every_symmetry_mode() {
    use crate::model::config::Symmetry;
    for mode in [Symmetry::None, Symmetry::Exact, Symmetry::Paper] {
        let (c, ev, q) = setup(mode);
        let ctl = Controller { ev, q0: q };
        let mut rng = Stream::new(6, Purpose::Test, &[]);
        for _ in 0..200 {
            let mut s = initial_condition(&c, &ctl.ev.rolls, &mut rng);
            s.uav[0].x = 1e300;
            s.uav[1].y = -1e6 * s.uav[1].y.signum();
            s.v = 100.0;
            let o = ctl.out_of_domain(&s);
            let fields: Vec<_> = o.iter().map(|o| o.field).collect();
            assert_eq!(fields, ["x1", "y2", "v"], "{mode:?} {s:?} {o:?}");
            // As a strategy: the same fields as bits (x1 = 1, y2 = 8, v = 16).
            assert_eq!(crate::strategy::Strategy::outside_domain(&ctl, &s), 1 | 8 | 16);
            assert_eq!((o[0].value, o[1].value, o[2].value), (1e300, s.uav[1].y, 100.0));
            for d in &o {
                assert!(d.lo <= d.hi && d.clamped >= d.lo && d.clamped <= d.hi, "{d:?}");
                assert!(d.value < d.lo || d.value > d.hi, "{d:?}");
            }
        }
    }
}

#[test]
fn corrupted_policy_bytes_are_rejected() {
    assert!(matches!(
        PolicyData::from_bytes(b"nonsense"),
        Err(PolicyError::Magic)
    ));
    let mut bytes = MAGIC_FULL.to_vec();
    bytes.extend_from_slice(&99u32.to_le_bytes());
    assert!(matches!(
        PolicyData::from_bytes(&bytes),
        Err(PolicyError::Schema { found: 99 })
    ));
    bytes.truncate(8);
    bytes.extend_from_slice(&LEGACY_SCHEMA.to_le_bytes());
    bytes.extend_from_slice(&[1, 2, 3]);
    assert!(matches!(
        PolicyData::from_bytes(&bytes),
        Err(PolicyError::Decode(_))
    ));
    bytes.truncate(8);
    bytes.extend_from_slice(&POLICY_SCHEMA.to_le_bytes());
    bytes.extend_from_slice(&[1, 2, 3]);
    assert!(matches!(
        PolicyData::from_bytes(&bytes),
        Err(PolicyError::Decode(_))
    ));
}

fn deployed() -> DeployedPolicy {
    let (cfg, ev, q) = setup(crate::model::config::Symmetry::Paper);
    DeployedPolicy {
        provenance: Provenance {
            config_hash: config_hash(&cfg),
            roll_library_hash: "r".into(),
            seed: cfg.seed,
            crate_version: "t".into(),
        },
        policy_digest: "d".into(),
        roll_set_deg: cfg.uav.roll_set_deg.clone(),
        symmetry: cfg.regression.symmetry,
        partition: ev.partition.spec(),
        q0: q,
        decoupled: None,
    }
}

#[test]
fn bit_flips_anywhere_in_a_deployed_policy_are_refused() {
    // Schema 2 files had no checksum: 30 of 30 flips in the Q region
    // loaded and changed decisions. Every bit of the file is covered
    // now (header flips fail the magic or schema check, the rest the
    // checksum). The file is 1.5 MB, so: every bit of the first and
    // last 64 bytes (header, trailer) and 1,500 bits spread over the
    // rest, each a full load.
    let bytes = deployed().to_bytes().unwrap();
    assert!(DeployedPolicy::from_bytes(&bytes).is_ok());
    let n = bytes.len() * 8;
    let bits = (0..512)
        .chain(n - 512..n)
        .chain((512..n - 512).step_by((n - 1024) / 1500 + 1));
    for bit in bits {
        let mut b = bytes.clone();
        b[bit / 8] ^= 1 << (bit % 8);
        assert!(
            DeployedPolicy::from_bytes(&b).is_err(),
            "bit {bit} flipped and accepted"
        );
    }
    // Truncation and appended bytes too.
    assert!(DeployedPolicy::from_bytes(&bytes[..bytes.len() - 1]).is_err());
    let mut longer = bytes.clone();
    longer.push(0);
    assert!(matches!(
        DeployedPolicy::from_bytes(&longer),
        Err(PolicyError::Checksum)
    ));
}

#[test]
fn legacy_schema_2_files_still_load() {
    // What schema 2 wrote: header and body, no trailer.
    let d = deployed();
    let mut old = MAGIC_DEPLOY.to_vec();
    old.extend_from_slice(&LEGACY_SCHEMA.to_le_bytes());
    old.extend_from_slice(&postcard::to_allocvec(&d).unwrap());
    let back = DeployedPolicy::from_bytes(&old).unwrap();
    assert_eq!(back.q0, d.q0);
}

/// A policy file is read with a limit, header first: `/dev/zero` fails
/// on its magic after 12 bytes, a 3 GB sparse file on its length before
/// a byte is read (both used to be read whole, or forever); a schema-2
/// file (no checksum) needs `accept_unchecked`, since nothing would
/// notice a flipped bit in it.
#[test]
fn policy_files_are_read_bounded_header_first_and_schema_2_only_when_accepted() {
    let dir = tempfile::tempdir().unwrap();
    let d = deployed();
    let good = dir.path().join("good.tdp");
    std::fs::write(&good, d.to_bytes().unwrap()).unwrap();
    assert_eq!(DeployedPolicy::read_file(&good, false).unwrap().q0, d.q0);
    assert!(matches!(
        DeployedPolicy::read_file(std::path::Path::new("/dev/zero"), false),
        Err(PolicyError::Magic)
    ));
    let huge = dir.path().join("huge.tdp");
    std::fs::write(&huge, &d.to_bytes().unwrap()[..12]).unwrap();
    let f = std::fs::OpenOptions::new().write(true).open(&huge).unwrap();
    f.set_len(3 << 30).unwrap();
    let e = DeployedPolicy::read_file(&huge, false).unwrap_err().to_string();
    assert!(
        e.contains("huge.tdp") && e.contains(&(3u64 << 30).to_string()),
        "{e}"
    );
    let mut old = MAGIC_DEPLOY.to_vec();
    old.extend_from_slice(&LEGACY_SCHEMA.to_le_bytes());
    old.extend_from_slice(&postcard::to_allocvec(&d).unwrap());
    let legacy = dir.path().join("legacy.tdp");
    std::fs::write(&legacy, &old).unwrap();
    let e = DeployedPolicy::read_file(&legacy, false).unwrap_err();
    assert!(matches!(e, PolicyError::Unchecked { .. }), "{e}");
    assert!(e.to_string().contains("--accept-unchecked-policy"), "{e}");
    assert_eq!(DeployedPolicy::read_file(&legacy, true).unwrap().q0, d.q0);
    let missing = DeployedPolicy::read_file(&dir.path().join("none.tdp"), false).unwrap_err();
    assert!(missing.to_string().contains("none.tdp"), "{missing}");
}
