//! Box spaces: per-component lower and upper bounds.

use serde::Serialize;

/// A box in R^n: component `i` lies in `[low[i], high[i]]`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BoxSpace {
    low: Vec<f32>,
    high: Vec<f32>,
}

impl BoxSpace {
    /// Builds a box from its bounds.
    ///
    /// # Panics
    /// If the bound vectors differ in length or a lower bound exceeds its upper bound: spaces are
    /// declared by environment code, never by user input, so this is a programming error.
    pub fn new(low: Vec<f32>, high: Vec<f32>) -> Self {
        assert_eq!(low.len(), high.len(), "bounds of different lengths");
        assert!(
            low.iter().zip(&high).all(|(l, h)| l <= h),
            "a lower bound exceeds its upper bound"
        );
        Self { low, high }
    }

    /// The box `[low, high]^dim`.
    pub fn uniform(dim: usize, low: f32, high: f32) -> Self {
        Self::new(vec![low; dim], vec![high; dim])
    }

    /// Number of components.
    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// Lower bounds.
    pub fn low(&self) -> &[f32] {
        &self.low
    }

    /// Upper bounds.
    pub fn high(&self) -> &[f32] {
        &self.high
    }

    /// True if and only if `x` has this box's dimension and every component lies inside its bounds.
    pub fn contains(&self, x: &[f32]) -> bool {
        x.len() == self.dim()
            && x.iter()
                .zip(self.low.iter().zip(&self.high))
                .all(|(v, (l, h))| (l..=h).contains(&v))
    }

    /// Clips each component of `x` into its bounds.
    pub fn clip(&self, x: &mut [f32]) {
        for (v, (l, h)) in x.iter_mut().zip(self.low.iter().zip(&self.high)) {
            *v = v.clamp(*l, *h);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn contains_checks_dimension_and_bounds() {
        let space = BoxSpace::new(vec![-1.0, 0.0], vec![1.0, 2.0]);
        assert!(space.contains(&[0.5, 2.0]));
        assert!(!space.contains(&[0.5, 2.1]));
        assert!(!space.contains(&[0.5]));
        assert!(!space.contains(&[f32::NAN, 1.0]));
    }

    #[test]
    fn clip_moves_components_onto_the_nearest_bound() {
        let space = BoxSpace::uniform(3, -1.0, 1.0);
        let mut x = [-3.0, 0.25, 7.0];
        space.clip(&mut x);
        assert_eq!(x, [-1.0, 0.25, 1.0]);
    }

    proptest::proptest! {
        #[test]
        fn a_clipped_point_is_inside_and_an_inside_point_is_unchanged(
            x in proptest::collection::vec(-10.0f32..10.0, 4),
        ) {
            let space = BoxSpace::new(vec![-1.0, 0.0, -3.0, 2.0], vec![1.0, 0.5, 3.0, 2.0]);
            let mut clipped = x.clone();
            space.clip(&mut clipped);
            proptest::prop_assert!(space.contains(&clipped));
            if space.contains(&x) {
                proptest::prop_assert_eq!(clipped, x);
            }
        }
    }
}
