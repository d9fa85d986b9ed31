//! `tandem cost`: the stage cost of SPEC 4 at given UAV positions.

use crate::cli::CostArgs;
use crate::output;
use anyhow::Result;
use tandem::Gec;

/// `(fused, uav1, uav2)` traces in m^2; target at the origin, `[x, y, h]` per UAV.
pub fn traces(gec: &Gec, a: [f64; 3], b: [f64; 3]) -> (f64, f64, f64) {
    let g = gec.with_altitudes([a[2], b[2]]);
    // The traces depend on the offset only through its outer product, so
    // UAV-minus-target and target-minus-UAV give the same value.
    (
        g.fused_trace(a[0], a[1], b[0], b[1]),
        g.individual_trace(0, a[0], a[1]),
        g.individual_trace(1, b[0], b[1]),
    )
}

pub fn run(args: &CostArgs) -> Result<()> {
    let cfg = super::resolve_config(&args.source)?;
    let (f, c1, c2) = traces(&Gec::new(&cfg), args.uav1, args.uav2);
    output::emit(None, &format!("fused {f}\nuav1 {c1}\nuav2 {c2}\n"))
}
