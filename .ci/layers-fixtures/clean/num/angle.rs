pub fn wrap(a: f64) -> f64 {
    a.rem_euclid(std::f64::consts::TAU)
}
