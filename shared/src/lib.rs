//! Tandem: optimal coordination of two camera UAVs tracking a ground target.
//!
//! This crate is the library every binary stands on: the models of docs/model.md
//! (UAV roll library and kinematics, target, fused geolocation error), the
//! configuration, the random streams and the batched transition kernel. It
//! knows no RPC, no CLI and no async runtime: everything is a plain function
//! or type.

/// Evaluates `$avx2` (a call of a `#[target_feature(enable = "avx2")]`
/// build of the same code) where the CPU has AVX2, else `$portable`. Rust
/// never contracts `a*b+c` into an FMA, so both give the same bits; the
/// tests compare them. The one place the dispatch and its `unsafe` live.
macro_rules! dispatch_avx2 {
    ($avx2:expr, $portable:expr $(,)?) => {{
        #[cfg(target_arch = "x86_64")]
        let v = if std::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 is present (checked just above), the only
            // requirement of calling a `target_feature(enable = "avx2")` fn.
            unsafe { $avx2 }
        } else {
            $portable
        };
        #[cfg(not(target_arch = "x86_64"))]
        let v = $portable;
        v
    }};
}

// The library's layers, bottom to top (ARCHITECTURE.md, "Layers"): no
// module imports a layer above its own, checked by `.ci/layers.py`.
pub mod decoupled;
pub mod deploy;
pub mod eval;
pub mod job;
pub mod model;
pub mod num;
pub mod regress;
pub mod rmc;
pub mod store;
pub mod strategy;
pub mod uncoordinated;

pub use model::config::{Config, ConfigError, Symmetry};
pub use model::gec::{CostKind, Gec};
pub use model::kernel::{StateBatch, TransitionKernel};
pub use model::roll::{RollIndex, RollLibrary, RollSet};
pub use model::state::{JointAction, RollPair, State, UavRel};
pub use model::target::{TargetModel, TargetState};
pub use model::uav::{UavModel, UavPose};
pub use num::rng::{Purpose, Stream, StreamKey};

pub use num::trig::wrap_angle;

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{PI, TAU};

    #[test]
    fn wrap_angle_range_and_identity() {
        for a in [-10.0, -PI, -3.0, 0.0, 1.0, PI - 1e-16, PI, 3.5, 100.0] {
            let w = wrap_angle(a);
            assert!((-PI..PI).contains(&w), "{a} -> {w}");
            assert!(((w - a) / TAU - ((w - a) / TAU).round()).abs() < 1e-12);
        }
        assert_eq!(wrap_angle(0.5), 0.5);
        assert_eq!(wrap_angle(-PI), -PI);
        assert_eq!(wrap_angle(PI), -PI);
    }
}
