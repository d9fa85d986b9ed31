//! Job configuration: every number of docs/model.md as a field, the embedded
//! presets, and validation that names the field and the rule it breaks.
//!
//! Units at this edge are the ones a user writes (degrees, metres, seconds);
//! the `*_rad` helpers convert for the models, which work in radians.

mod bounds;
mod domain;
mod error;
mod load;
mod plausible;
mod presets;
mod sections;
mod toml_text;
mod validate;

pub use bounds::{
    SizeBound, MAX_CELLS, MAX_CELLS_PER_AXIS, MAX_CHUNK_STATES, MAX_GREEDY_SAMPLES, MAX_HORIZON,
    MAX_MESH_POINTS, MAX_POINTS_PER_CELL, MAX_RUNS, MAX_STEPS, MAX_TRAJECTORIES, MAX_UNCOORDINATED_SAMPLES,
    SIZES,
};
pub use domain::{DerivedDomain, DERIVED_FIELDS, REFERENCE_AIRCRAFT, REFERENCE_DOMAIN};
pub use error::{ConfigError, MAX_CONFIG_BYTES};
pub use plausible::{Plausible, PLAUSIBLE};
pub use presets::{DEFAULT_PRESET, PRESETS};
pub use sections::{
    Config, EvaluationConfig, IterationConfig, MeshConfig, PartitionConfig, RegressionConfig,
    RollLibraryConfig, SensorConfig, StandoffConfig, Symmetry, TargetConfig, Timing, UavConfig,
    UncoordinatedConfig, FIXED_ARRAYS, LIBRARY_CONTENT_PREFIX, UNCOORDINATED_MAX_SIDE,
    UNCOORDINATED_MAX_STATES,
};
pub use toml_text::as_toml;

#[cfg(test)]
mod tests;
