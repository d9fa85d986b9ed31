pub const ONE: f64 = 1.0;
