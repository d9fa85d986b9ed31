pub mod model;
pub mod num;
