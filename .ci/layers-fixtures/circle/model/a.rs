use super::b::Beta;

pub struct Alpha(pub Beta);
