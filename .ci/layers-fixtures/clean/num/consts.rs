pub const HALF: f64 = 0.5;
pub const QUOTE: char = '"';
pub const TICK: char = '\'';
pub const NL: char = '\n';
pub const SNOW: char = '\u{2744}';
