//! Layer `deploy`: what flies on the aircraft. A deployment bundle
//! ([`Bundle`], `bundle.rs`) is one verified file holding a controller of
//! any kind (the fitted `Q_0`, the decoupled policy's action tables, or
//! rollout on either with the models it simulates) and the runtime's
//! parameters (the config); [`Deployed`] (`controller.rs`) is the one
//! run-time controller every kind is flown through: `tandem fly`,
//! `tandem policy query` and the Python package's `Controller`.
//!
//! Above `strategy` because a bundle flies strategies (rollout, the
//! decoupled adapter); nothing below knows bundles exist.

mod bundle;
mod controller;

pub use bundle::{read_file, Bundle, BundleBase, BundleRollout, DecoupledActions, Loaded, MAGIC_BUNDLE};
pub use controller::{Deployed, DeployedDecision, DEPLOY_RUN};

#[cfg(test)]
mod tests;
