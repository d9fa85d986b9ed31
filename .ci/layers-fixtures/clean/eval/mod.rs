//! The top layer: imports below it through every form.
use crate::model::config::Config;
use crate::num;

pub const WIDTH: usize = 80;

macro_rules! halve {
    ($x:expr) => {
        $x * $crate::num::consts::HALF
    };
}

#[derive(serde::Serialize)]
pub struct Probe {
    #[serde(serialize_with = "crate::model::units::ser")]
    pub scale: f64,
}

impl<'a> From<&Config<'a>> for Probe {
    fn from(c: &Config<'a>) -> Self {
        Probe { scale: halve!(crate::model::units::scaled(c)) * num::HALF }
    }
}
