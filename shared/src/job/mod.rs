//! Layer `job`: the one shape every distributed job kind has
//! ([`problem::BackwardProblem`]), below the kinds that implement it
//! (`uncoordinated`, `rmc`).

pub mod problem;
