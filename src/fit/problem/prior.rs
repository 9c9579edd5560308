//! The range map as a measurement: `weight * (lambda - anchor)^2` per node is added to E
//! (`weight = (sigma_image / sigma_range)^2`, so it is in the images' units). It ties the
//! shape's weakest directions (the lights' distance against a compensating smooth shape, see
//! [`crate::fit::gauge`]) to the range finder.

/// A Gaussian prior on every node's distance.
#[derive(Debug, Clone, PartialEq)]
pub struct RangePrior {
    /// The range map's distance at every node.
    pub anchor: Vec<f64>,
    /// Weight per node.
    pub weight: f64,
}

impl RangePrior {
    /// The prior for image noise `sigma_image` (8-bit units per channel) and range noise
    /// `sigma_range` (mm) around `anchor`.
    pub fn new(anchor: Vec<f64>, sigma_image: f64, sigma_range: f64) -> RangePrior {
        RangePrior {
            anchor,
            weight: (sigma_image / sigma_range).powi(2),
        }
    }

    /// The prior's term of E.
    pub fn cost(&self, lambda: &[f64]) -> f64 {
        self.weight
            * lambda
                .iter()
                .zip(&self.anchor)
                .map(|(l, a)| (l - a) * (l - a))
                .sum::<f64>()
    }
}
