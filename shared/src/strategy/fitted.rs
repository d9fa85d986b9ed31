//! The fitted coordinated policy flown as a strategy: `mu_0` at every step
//! (receding horizon), as on the aircraft.

use crate::model::state::{JointAction, State};
use crate::rmc::policy::Controller;
use crate::strategy::Strategy;

impl Strategy for Controller {
    fn name(&self) -> &str {
        "coordinated"
    }
    fn decide(&self, s: &State, _run: u64, _step: usize) -> JointAction {
        Controller::decide(self, s)
    }
    fn outside_domain(&self, s: &State) -> u8 {
        self.out_of_domain(s)
            .iter()
            .fold(0, |bits, o| bits | crate::strategy::domain_bit(o.field))
    }
}
