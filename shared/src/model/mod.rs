//! Layer `model`: what SPEC 2-4 describe, the job's configuration and the
//! one-period transition of the whole system. Above `num` and `store`;
//! knows nothing of regression, policies or strategies.

pub mod config;
pub mod gec;
pub mod kernel;
pub mod provenance;
pub mod roll;
pub mod state;
pub mod target;
pub mod uav;
