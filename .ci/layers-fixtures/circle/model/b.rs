pub struct Beta(pub f64);

impl Beta {
    pub fn alpha(self) -> super::a::Alpha {
        super::a::Alpha(Beta(self.0 * crate::num::ONE))
    }
}
