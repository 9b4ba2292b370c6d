//! Graph algorithms on a [`Network`]'s topology.

use std::collections::{HashSet, VecDeque};

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::Network;

impl Network {
    /// The region a fraction `coverage` of the buses forms around `source`: the first ⌈c·n⌉
    /// reached breadth-first, each bus's neighbours visited in a seeded order, then any bus
    /// the search cannot reach. (The power environment's system basis.)
    pub fn region_from(&self, source: usize, coverage: f64, seed: u64) -> Vec<bool> {
        let n = self.len();
        let want = ((coverage * n as f64).ceil() as usize).clamp(1, n);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut seen = vec![false; n];
        let mut order = Vec::with_capacity(n);
        let mut queue = VecDeque::from([source]);
        seen[source] = true;
        while let Some(b) = queue.pop_front() {
            order.push(b);
            let mut next: Vec<usize> = self.adjacency[b].iter().copied().filter(|&j| !seen[j]).collect();
            next.shuffle(&mut rng);
            for j in next {
                seen[j] = true;
                queue.push_back(j);
            }
        }
        order.extend((0..n).filter(|&b| !seen[b]));
        let mut covered = vec![false; n];
        order.iter().take(want).for_each(|&b| covered[b] = true);
        covered
    }

    /// Links on a cycle (Tarjan's bridges, iteratively), smaller index first.
    pub fn cycle_links(&self) -> Vec<(usize, usize)> {
        let n = self.len();
        let (mut disc, mut low) = (vec![usize::MAX; n], vec![0; n]);
        let mut bridges = HashSet::new();
        let mut time = 0;
        for root in 0..n {
            if disc[root] != usize::MAX {
                continue;
            }
            // (bus, parent, next neighbour index)
            let mut stack = vec![(root, usize::MAX, 0usize)];
            disc[root] = time;
            low[root] = time;
            time += 1;
            while let Some(&mut (b, parent, ref mut i)) = stack.last_mut() {
                if let Some(&j) = self.adjacency[b].get(*i) {
                    *i += 1;
                    if j == parent {
                        continue;
                    }
                    if disc[j] == usize::MAX {
                        disc[j] = time;
                        low[j] = time;
                        time += 1;
                        stack.push((j, b, 0));
                    } else {
                        low[b] = low[b].min(disc[j]);
                    }
                } else {
                    stack.pop();
                    if parent != usize::MAX {
                        low[parent] = low[parent].min(low[b]);
                        if low[b] > disc[parent] {
                            bridges.insert((parent.min(b), parent.max(b)));
                        }
                    }
                }
            }
        }
        let mut out: Vec<(usize, usize)> = (0..n)
            .flat_map(|a| self.adjacency[a].iter().filter(move |&&b| a < b).map(move |&b| (a, b)))
            .filter(|l| !bridges.contains(l))
            .collect();
        out.sort_unstable();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A triangle 0-1-2 with a tail 2-3-4.
    fn kite() -> Network {
        Network::from_links(
            (0..5).map(|i| i.to_string()).collect(),
            &[(0, 1), (1, 2), (2, 0), (2, 3), (3, 4)],
            vec![false; 5],
        )
    }

    #[test]
    fn the_links_on_cycles_are_the_triangle_s_and_no_bridge() {
        assert_eq!(kite().cycle_links(), vec![(0, 1), (0, 2), (1, 2)]);
        let path = Network::from_links((0..3).map(|i| i.to_string()).collect(), &[(0, 1), (1, 2)], vec![false; 3]);
        assert!(path.cycle_links().is_empty());
    }

    #[test]
    fn a_region_grows_breadth_first_from_its_source() {
        let n = kite();
        // From bus 4 the search meets 3, then 2, then 0 and 1 in a seeded order.
        assert_eq!(n.region_from(4, 0.6, 7), vec![false, false, true, true, true]);
        assert_eq!(n.region_from(4, 0.01, 7), vec![false, false, false, false, true]);
        assert!(n.region_from(4, 1.0, 7).iter().all(|&c| c));
        // Unreachable buses come last.
        let split = Network::from_links((0..3).map(|i| i.to_string()).collect(), &[(0, 1)], vec![false; 3]);
        assert_eq!(split.region_from(0, 0.6, 1), vec![true, true, false]);
        assert_eq!(split.region_from(2, 0.6, 1), vec![true, false, true]);
    }
}
