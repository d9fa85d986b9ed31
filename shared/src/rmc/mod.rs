//! Layer `rmc`: regression Monte Carlo proper (SPEC 6): the task function
//! and backward pass of a coordinated job, and the fitted policy it
//! produces (its Q-functions, formats and controller).

pub mod policy;
pub mod training;
