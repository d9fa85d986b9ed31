//! Bundles of every kind: round trips, the controller against the policy
//! it was built from, rollout's replay, and every damage refused by name.

use super::*;
use crate::model::config::Config;
use crate::model::roll::RollLibrary;
use crate::model::state::State;
use crate::rmc::policy::{Controller, PolicyData, PolicyError};
use crate::rmc::training::TrainingContext;
use crate::strategy::closed_loop::{initial_condition, run_stream};
use crate::strategy::rollout::RolloutParams;
use crate::strategy::uncoordinated::UncoordinatedStrategy;
use crate::strategy::Strategy;
use crate::uncoordinated::{solve, UncoordinatedContext, UncoordinatedPolicy};
use std::sync::OnceLock;

/// The tiny preset at one step, its roll library, the fitted policy and a
/// small decoupled policy (a 13 x 13 grid, K = 2) on the same models.
fn trained() -> &'static (Config, RollLibrary, PolicyData, UncoordinatedPolicy) {
    static P: OnceLock<(Config, RollLibrary, PolicyData, UncoordinatedPolicy)> = OnceLock::new();
    P.get_or_init(|| {
        let mut cfg = Config::preset("tiny").unwrap();
        cfg.timing.horizon = 1;
        cfg.uncoordinated.position_max = 60.0;
        cfg.uncoordinated.position_step = 10.0;
        cfg.uncoordinated.heading_step_deg = 45.0;
        cfg.uncoordinated.samples = 8;
        cfg.uncoordinated.horizon = Some(2);
        cfg.validate().unwrap();
        let lib = RollLibrary::for_config(&cfg).unwrap();
        let p = TrainingContext::new(&cfg, &lib)
            .unwrap()
            .backward_pass(&|_| {}, &mut |_, _| {})
            .unwrap();
        let u = solve(&UncoordinatedContext::new(&cfg, &lib).unwrap(), &|_| {}).unwrap();
        (cfg, lib, p, u)
    })
}

fn rollout(futures: usize) -> Option<BundleRollout> {
    let (_, lib, _, _) = trained();
    Some(BundleRollout {
        params: RolloutParams {
            futures,
            horizon: 3,
            threshold: 0.5,
            seed: 11,
        },
        library: lib.clone(),
    })
}

fn states(n: u64) -> Vec<State> {
    let (cfg, _, p, _) = trained();
    let rolls = Controller::from_policy(p).unwrap().rolls().clone();
    (0..n)
        .map(|i| initial_condition(cfg, &rolls, &mut run_stream(5, 0, i)))
        .collect()
}

/// A decision without its timing (the one field a replay cannot repeat).
fn timeless(mut d: DeployedDecision) -> DeployedDecision {
    d.elapsed = None;
    d
}

fn reload(b: &Bundle) -> Bundle {
    Bundle::from_bytes(&b.to_bytes().unwrap()).unwrap()
}

#[test]
fn every_kind_round_trips_and_flies_its_policy() {
    let (cfg, _, p, u) = trained();
    let fitted = reload(&Bundle::fitted(cfg, p.export(), None).unwrap());
    let decoupled = reload(&Bundle::decoupled(u, None).unwrap());
    assert_eq!(
        (fitted.kind(), decoupled.kind()),
        ("fitted".into(), "decoupled".into())
    );
    assert_eq!(fitted.base_digest, p.digest());
    assert_eq!(decoupled.base_digest, u.digest());
    let (cf, cd) = (
        Deployed::from_bundle(&fitted).unwrap(),
        Deployed::from_bundle(&decoupled).unwrap(),
    );
    let controller = Controller::from_policy(p).unwrap();
    let strategy = UncoordinatedStrategy::new(u);
    let mut left_grid = 0;
    for (i, s) in states(200).iter().enumerate() {
        let d = cf.decide(s, i as u64, None);
        assert_eq!(d.action, controller.decide(s));
        assert!(d.q_margin.unwrap() >= 0.0 && d.futures.is_none());
        assert_eq!(cd.decide(s, i as u64, None).action, strategy.decide(s, 0, 0));
        // The decoupled domain: the grid's bounds, as the strategy counts them.
        let bits = cd
            .out_of_domain(s)
            .iter()
            .fold(0, |b, o| b | crate::strategy::domain_bit(o.field));
        assert_eq!(bits, strategy.outside_domain(s));
        left_grid += usize::from(bits != 0);
    }
    assert!(
        left_grid > 0,
        "the 60 m grid should leave some initial conditions outside"
    );
}

#[test]
fn rollout_bundles_replay_their_decisions_bit_for_bit() {
    let (cfg, _, p, u) = trained();
    for b in [
        Bundle::fitted(cfg, p.export(), rollout(8)).unwrap(),
        Bundle::decoupled(u, rollout(8)).unwrap(),
    ] {
        let b = reload(&b);
        assert!(b.kind().starts_with("rollout("), "{}", b.kind());
        let c = Deployed::from_bundle(&b).unwrap();
        for (seq, s) in states(20).iter().enumerate() {
            let seq = seq as u64 + 100;
            let full = c.decide(s, seq, None);
            assert_eq!(full.futures, Some(8));
            assert_eq!(timeless(c.replay(s, seq, 8)), timeless(full), "seq {seq}");
            // A budget that ends after any count replays from that count.
            let tight = c.decide(s, seq, Some(std::time::Duration::from_micros(50)));
            let again = c.replay(s, seq, tight.futures.unwrap());
            assert_eq!(timeless(again), timeless(tight), "seq {seq}");
            // With fewer than two futures the base action is flown.
            assert_eq!(c.replay(s, seq, 1).action, c.replay(s, seq, 1).base_action);
        }
    }
}

#[test]
fn damaged_bundles_are_refused_naming_what_is_wrong() {
    let (cfg, _, p, u) = trained();
    let b = Bundle::decoupled(u, rollout(4)).unwrap();
    let bytes = b.to_bytes().unwrap();
    let err = |bytes: &[u8]| Bundle::from_bytes(bytes).unwrap_err().to_string();
    let mut flipped = bytes.clone();
    flipped[bytes.len() / 2] ^= 1;
    assert!(err(&flipped).contains("checksum"), "{}", err(&flipped));
    assert!(err(&bytes[..bytes.len() - 9]).contains("checksum"));
    assert!(err(&bytes[..10]).contains("magic"), "{}", err(&bytes[..10]));
    // Consistent trailers over inconsistent contents: the hashes name it.
    let mut wrong = b.clone();
    wrong.provenance.config_hash = "00".repeat(32);
    let e = err(&wrong.to_bytes().unwrap());
    assert!(
        e.contains("model hash mismatch") && e.contains("embedded config"),
        "{e}"
    );
    let mut other_lib = b.clone();
    let mut c2 = cfg.clone();
    c2.roll_library.gust_std_deg *= 1.5;
    other_lib.rollout.as_mut().unwrap().library = RollLibrary::for_config(&c2).unwrap();
    let e = err(&other_lib.to_bytes().unwrap());
    assert!(
        e.contains("model hash mismatch") && e.contains("roll library"),
        "{e}"
    );
    let mut short = b.clone();
    if let BundleBase::Decoupled(a) = &mut short.base {
        a.actions[1].pop();
    }
    let e = err(&short.to_bytes().unwrap());
    assert!(e.contains("altitude 1") && e.contains("grid states"), "{e}");
    let mut fitted = Bundle::fitted(cfg, p.export(), None).unwrap();
    fitted.base_digest = "ab".into();
    let e = err(&fitted.to_bytes().unwrap());
    assert!(e.contains("digest"), "{e}");
    // Building one refuses the same inconsistencies.
    let mut d = p.export();
    d.provenance.seed += 1;
    assert!(matches!(
        Bundle::fitted(cfg, d, None),
        Err(PolicyError::Invalid(_))
    ));
}

#[test]
fn read_file_tells_bundles_from_tdp_files() {
    let (cfg, _, p, _) = trained();
    let dir = std::env::temp_dir().join(format!("tandem-deploy-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (tdb, tdp, junk) = (dir.join("a.tdb"), dir.join("a.tdp"), dir.join("junk"));
    std::fs::write(
        &tdb,
        Bundle::fitted(cfg, p.export(), None).unwrap().to_bytes().unwrap(),
    )
    .unwrap();
    std::fs::write(&tdp, p.export().to_bytes().unwrap()).unwrap();
    std::fs::write(&junk, b"TANDEMX\x01\x01\x00\x00\x00 and more").unwrap();
    assert!(matches!(read_file(&tdb, false).unwrap(), Loaded::Bundle(_)));
    assert!(matches!(read_file(&tdp, false).unwrap(), Loaded::Policy(_)));
    assert!(matches!(read_file(&junk, false), Err(PolicyError::Magic)));
    std::fs::remove_dir_all(&dir).unwrap();
}
