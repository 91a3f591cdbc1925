//! Abstract states: a shallow classification tree over the observation (CART, Gini impurity,
//! axis-aligned splits), whose leaves are the abstract states and whose root-to-leaf paths are
//! their predicates ("x < -30.0 and y >= 2.1").
//!
//! Grown best first: the leaf whose split lowers the weighted impurity most is split next, until
//! there are `max_states` leaves or no split leaves `min_leaf` points on both sides. Candidate
//! thresholds are midpoints between consecutive distinct values; ties go to the lower feature
//! index, then the lower threshold, so the tree is a pure function of its points.

use serde::Serialize;

/// Observation component names, as predicates print them.
const NAMES: [&str; 2] = ["x", "y"];

/// One leaf: an abstract state, the box `lo[f] <= x[f] < hi[f]` (infinite where unbounded).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Region {
    /// Lower bounds per feature (`-inf` when unbounded).
    pub lo: [f64; 2],
    /// Upper bounds per feature (`+inf` when unbounded), exclusive.
    pub hi: [f64; 2],
}

impl Region {
    /// Whether `p` lies in the box.
    pub fn contains(&self, p: [f64; 2]) -> bool {
        (0..2).all(|f| self.lo[f] <= p[f] && p[f] < self.hi[f])
    }

    /// The predicate in words, e.g. `-30.00 <= x < -12.00 and y >= 2.10` (`everywhere` for the
    /// whole space).
    pub fn predicate(&self) -> String {
        let mut parts = Vec::new();
        for (f, name) in NAMES.iter().enumerate() {
            match (self.lo[f].is_finite(), self.hi[f].is_finite()) {
                (true, true) => parts.push(format!("{} <= {name} < {}", num(self.lo[f]), num(self.hi[f]))),
                (true, false) => parts.push(format!("{name} >= {}", num(self.lo[f]))),
                (false, true) => parts.push(format!("{name} < {}", num(self.hi[f]))),
                (false, false) => {}
            }
        }
        if parts.is_empty() { "everywhere".into() } else { parts.join(" and ") }
    }
}

/// A threshold as predicates print it: enough digits for the maze's tenths of a metre.
fn num(v: f64) -> String {
    if v.abs() >= 10.0 { format!("{v:.1}") } else { format!("{v:.3}") }
}

/// The abstraction: the leaves, in the order the tree's paths visit them (left first).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Abstraction {
    /// Abstract states.
    pub regions: Vec<Region>,
}

impl Abstraction {
    /// The abstract state of `p`: the leaves partition the plane, so every finite point lies in
    /// exactly one (`None` for a NaN coordinate).
    pub fn state_of(&self, p: [f64; 2]) -> Option<usize> {
        self.regions.iter().position(|r| r.contains(p))
    }
}

/// Grow the tree on `points` with class `labels` (`classes` of them).
pub fn fit(points: &[[f64; 2]], labels: &[usize], classes: usize, max_states: usize, min_leaf: usize) -> Abstraction {
    let whole = Region { lo: [f64::NEG_INFINITY; 2], hi: [f64::INFINITY; 2] };
    let mut leaves: Vec<(Region, Vec<usize>)> = vec![(whole, (0..points.len()).collect())];
    while leaves.len() < max_states.max(1) {
        let best = leaves
            .iter()
            .enumerate()
            .filter_map(|(k, (_, members))| best_split(points, labels, classes, members, min_leaf).map(|s| (k, s)))
            .max_by(|a, b| a.1.gain.total_cmp(&b.1.gain).then(b.0.cmp(&a.0)));
        let Some((k, split)) = best else { break };
        let (region, members) = leaves.remove(k);
        let (left, right): (Vec<usize>, Vec<usize>) =
            members.iter().partition(|&&i| points[i][split.feature] < split.threshold);
        let mut left_region = region.clone();
        left_region.hi[split.feature] = split.threshold;
        let mut right_region = region;
        right_region.lo[split.feature] = split.threshold;
        leaves.insert(k, (right_region, right));
        leaves.insert(k, (left_region, left));
    }
    Abstraction { regions: leaves.into_iter().map(|(r, _)| r).collect() }
}

struct Split {
    feature: usize,
    threshold: f64,
    /// Decrease of the summed (count-weighted) Gini impurity.
    gain: f64,
}

/// `n * (1 - sum p_c^2)`: the count-weighted Gini impurity of class counts.
fn weighted_gini(counts: &[usize], n: usize) -> f64 {
    if n == 0 {
        return 0.0;
    }
    let n = n as f64;
    n - counts.iter().map(|&c| (c as f64) * (c as f64)).sum::<f64>() / n
}

fn best_split(
    points: &[[f64; 2]],
    labels: &[usize],
    classes: usize,
    members: &[usize],
    min_leaf: usize,
) -> Option<Split> {
    let n = members.len();
    if n < 2 * min_leaf.max(1) {
        return None;
    }
    let mut total = vec![0usize; classes];
    for &i in members {
        total[labels[i]] += 1;
    }
    let parent = weighted_gini(&total, n);
    let mut best: Option<Split> = None;
    for feature in [0, 1] {
        let mut order = members.to_vec();
        order.sort_by(|&a, &b| points[a][feature].total_cmp(&points[b][feature]).then(a.cmp(&b)));
        let mut left = vec![0usize; classes];
        for (k, pair) in order.windows(2).enumerate() {
            left[labels[pair[0]]] += 1;
            let (lv, rv) = (points[pair[0]][feature], points[pair[1]][feature]);
            let n_left = k + 1;
            if lv == rv || n_left < min_leaf || n - n_left < min_leaf {
                continue;
            }
            let right: Vec<usize> = total.iter().zip(&left).map(|(t, l)| t - l).collect();
            let gain = parent - weighted_gini(&left, n_left) - weighted_gini(&right, n - n_left);
            let threshold = 0.5 * (lv + rv);
            if best.as_ref().is_none_or(|b| gain > b.gain + 1e-12) {
                best = Some(Split { feature, threshold, gain });
            }
        }
    }
    best.filter(|s| s.gain > 1e-9)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> (Vec<[f64; 2]>, Vec<usize>) {
        let mut points = Vec::new();
        let mut labels = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                let p = [f64::from(i) - 20.0, f64::from(j) * 0.5];
                labels.push(usize::from(p[0] >= 3.0) + 2 * usize::from(p[1] < 4.0));
                points.push(p);
            }
        }
        (points, labels)
    }

    #[test]
    fn the_tree_recovers_axis_aligned_classes_and_every_point_satisfies_its_predicate() {
        let (points, labels) = grid();
        let a = fit(&points, &labels, 4, 8, 5);
        assert_eq!(a.regions.len(), 4, "{:?}", a.regions);
        for (p, &l) in points.iter().zip(&labels) {
            let inside: Vec<usize> = (0..a.regions.len()).filter(|&k| a.regions[k].contains(*p)).collect();
            assert_eq!(inside.len(), 1, "{p:?} lies in {inside:?}");
            // Each leaf is pure: all its points share one class.
            let same =
                points.iter().zip(&labels).filter(|(q, _)| a.state_of(**q) == Some(inside[0])).all(|(_, &m)| m == l);
            assert!(same, "leaf {} of {p:?} is mixed", inside[0]);
        }
        assert!(a.regions.iter().any(|r| r.predicate() == "x >= 2.500 and y < 3.750"), "{:?}", a.regions);
    }

    #[test]
    fn the_tree_is_a_function_of_its_points() {
        let (points, labels) = grid();
        assert_eq!(fit(&points, &labels, 4, 3, 5), fit(&points, &labels, 4, 3, 5));
        // A pure set is never split; the cap on states holds.
        assert_eq!(fit(&points, &vec![0; points.len()], 4, 8, 5).regions.len(), 1);
        assert!(fit(&points, &labels, 4, 2, 5).regions.len() <= 2);
    }
}
