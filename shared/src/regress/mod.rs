//! Layer `regress`: the regression machinery of SPEC 6 that does not know
//! what it is fitted for: the quadratic basis, the stochastic mesh, the
//! k-d partition, the square-root lasso and the symmetry reductions.

pub mod basis;
pub mod lasso;
pub mod mesh;
pub mod partition;
pub mod symmetry;
