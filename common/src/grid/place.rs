//! The minimum number of PMUs that make a network observable, found by
//! exhaustive search in order of size: every placement of k − 1 PMUs is
//! tried and fails before one of k is returned, which proves k minimal.
//!
//! The search is exponential, so it is limited to networks of at most
//! [`MAX_EXHAUSTIVE_BUSES`] buses. Larger cases need integer programming (or
//! the linear-time tree algorithm for radial feeders), which is not built yet.

use super::Network;
use super::observe::is_observable;
use crate::{Error, Result};

pub const MAX_EXHAUSTIVE_BUSES: usize = 40;

/// A minimum placement and how it was proved.
#[derive(Clone, Debug, PartialEq)]
pub struct Placement {
    /// Bus indices, ascending; the first minimal placement in lexicographic order.
    pub pmus: Vec<usize>,
    /// Placements of one PMU fewer that were tried, all unobservable.
    pub smaller_tried: u64,
}

pub fn minimum(net: &Network, zero_injection: bool) -> Result<Placement> {
    let n = net.len();
    if n > MAX_EXHAUSTIVE_BUSES {
        return Err(Error::config(
            "placement",
            format!("exhaustive placement is limited to {MAX_EXHAUSTIVE_BUSES} buses; this network has {n}"),
        ));
    }
    let mut smaller_tried = 0;
    for k in 1..=n {
        let mut tried = 0u64;
        let mut pick = (0..k).collect::<Vec<usize>>();
        loop {
            tried += 1;
            if is_observable(net, &pick, zero_injection) {
                return Ok(Placement { pmus: pick, smaller_tried });
            }
            // Next k-combination of 0..n in lexicographic order.
            let Some(i) = (0..k).rev().find(|&i| pick[i] < n - k + i) else { break };
            pick[i] += 1;
            for j in i + 1..k {
                pick[j] = pick[j - 1] + 1;
            }
        }
        smaller_tried = tried;
    }
    Err(Error::config("placement", "no placement makes the network observable (an isolated bus?)"))
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;
    use crate::grid::matpower::Case;

    fn net(file: &str) -> Network {
        Network::from_matpower(
            &Case::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/matpower").join(file)).unwrap(),
        )
    }

    /// Published minimum PMU counts (Gou 2008; Ghosh et al. 2017):
    /// IEEE 14 needs 4, or 3 with zero injection; IEEE 30 needs 10, or 7.
    #[test]
    fn minimum_pmu_counts_match_the_literature() {
        for (file, plain, with_zi) in [("case14.m", 4, 3), ("case_ieee30.m", 10, 7)] {
            let n = net(file);
            let a = minimum(&n, false).unwrap();
            let b = minimum(&n, true).unwrap();
            assert_eq!((a.pmus.len(), b.pmus.len()), (plain, with_zi), "{file}");
            assert!(is_observable(&n, &a.pmus, false) && is_observable(&n, &b.pmus, true));
            assert!(a.smaller_tried > 0 && b.smaller_tried > 0, "minimality rests on the smaller sizes tried");
        }
    }

    #[test]
    fn zero_injection_buses_are_the_ones_the_literature_uses() {
        // IEEE 14: bus 7. IEEE 30: buses 6, 9, 22, 25, 27 and 28.
        for (file, expected) in [("case14.m", vec![7]), ("case_ieee30.m", vec![6, 9, 22, 25, 27, 28])] {
            let n = net(file);
            let zi: Vec<u32> = (0..n.len()).filter(|&i| n.zero_injection[i]).map(|i| n.bus_ids[i]).collect();
            assert_eq!(zi, expected, "{file}");
        }
    }

    #[test]
    fn the_zero_injection_rule_observes_the_last_unseen_bus_of_a_group() {
        // Path 0 - 1 - 2 with bus 1 zero-injection: a PMU at 0 sees 0 and 1;
        // at bus 1 only 2 is unseen, so KCL gives it.
        let n = Network {
            bus_ids: vec![1, 2, 3],
            adjacency: vec![vec![1], vec![0, 2], vec![1]],
            zero_injection: vec![false, true, false],
        };
        assert!(!is_observable(&n, &[0], false));
        assert!(is_observable(&n, &[0], true));
        // A zero-injection hub with two unseen leaves: the rule must not fire.
        let star = Network {
            bus_ids: vec![1, 2, 3, 4],
            adjacency: vec![vec![1], vec![0, 2, 3], vec![1], vec![1]],
            zero_injection: vec![false, true, false, false],
        };
        assert_eq!(crate::grid::observe::observed(&star, &[0], true), vec![true, true, false, false]);
    }
}
