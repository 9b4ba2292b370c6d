//! Observability with PMUs, two ways that must agree.
//!
//! Topological (Baldwin et al. 1993; Gou 2008):
//! 1. a bus with a PMU is observed, and so is every neighbour, since the PMU
//!    measures the currents on its incident branches;
//! 2. zero injection: at a zero-injection bus z, the branch currents into z
//!    sum to zero, so if all but one of z and its neighbours are observed,
//!    the last one is too.
//!
//! Rule 2 is applied until nothing changes. The result is the set of
//! observed buses; the network is observable when it holds every bus.
//!
//! Numerical ([`numerical`]): the rank of the measurement Jacobian H of the
//! linear PMU model. A bus is observed when its state is fixed by the
//! measurements, i.e. when its unit vector lies in H's row space (no null
//! vector of H moves it).

use faer::Mat;

use super::Network;

/// Which buses are observed with PMUs at `pmus` (bus indices).
/// `zero_injection` chooses whether rule 2 applies.
pub fn observed(net: &Network, pmus: &[usize], zero_injection: bool) -> Vec<bool> {
    let mut seen = vec![false; net.len()];
    for &p in pmus {
        seen[p] = true;
        net.adjacency[p].iter().for_each(|&j| seen[j] = true);
    }
    if zero_injection {
        propagate(net, &mut seen);
    }
    seen
}

/// Rule 2 to its fixed point.
fn propagate(net: &Network, seen: &mut [bool]) {
    loop {
        let mut changed = false;
        for z in (0..net.len()).filter(|&z| net.zero_injection[z]) {
            let group = std::iter::once(z).chain(net.adjacency[z].iter().copied());
            let mut unseen = group.filter(|&b| !seen[b]);
            if let (Some(last), None) = (unseen.next(), unseen.next()) {
                seen[last] = true;
                changed = true;
            }
        }
        if !changed {
            return;
        }
    }
}

pub fn is_observable(net: &Network, pmus: &[usize], zero_injection: bool) -> bool {
    observed(net, pmus, zero_injection).iter().all(|&s| s)
}

/// The dense rank test's limit: its SVD costs O(n³).
pub const MAX_NUMERICAL_BUSES: usize = 3000;

/// Buses observed by the numerical test. H's rows, over one real state per
/// bus (the decoupled model; the network's series admittances y as weights):
/// - a PMU at bus p measures its voltage, row e_p, and the current on each
///   incident branch, row y_pj·(e_p − e_j);
/// - with `zero_injection`, each zero-injection bus z adds Kirchhoff's
///   current law, row Σ_j y_zj·(e_z − e_j) = 0.
///
/// A bus is unobserved when some null vector of H moves it. The null space
/// comes from H's singular value decomposition, dense, so this is for
/// networks of up to [`MAX_NUMERICAL_BUSES`] buses.
pub fn numerical(net: &Network, pmus: &[usize], zero_injection: bool) -> Vec<bool> {
    numerical_with_rank(net, pmus, zero_injection).0
}

/// [`numerical`] and the rank of H.
pub fn numerical_with_rank(net: &Network, pmus: &[usize], zero_injection: bool) -> (Vec<bool>, usize) {
    let n = net.len();
    let mut rows: Vec<Vec<(usize, f64)>> = Vec::new();
    let incident = |b: usize| net.adjacency[b].iter().copied().zip(net.admittance[b].iter().copied());
    for &p in pmus {
        rows.push(vec![(p, 1.0)]);
        rows.extend(incident(p).map(|(j, y)| vec![(p, y), (j, -y)]));
    }
    if zero_injection {
        for z in (0..n).filter(|&z| net.zero_injection[z]) {
            let total: f64 = net.admittance[z].iter().sum();
            rows.push(std::iter::once((z, total)).chain(incident(z).map(|(j, y)| (j, -y))).collect());
        }
    }
    // Row scaling leaves the row space alone and evens out the singular
    // values; zero rows pad H to at least n rows so that V is n × n.
    let h = Mat::from_fn(rows.len().max(n), n, |r, c| {
        let Some(row) = rows.get(r) else { return 0.0 };
        let norm = row.iter().map(|(_, v)| v * v).sum::<f64>().sqrt();
        row.iter().filter(|(j, _)| *j == c).map(|(_, v)| v / norm).sum()
    });
    let svd = h.thin_svd().expect("SVD of a finite matrix");
    let s = svd.S().column_vector();
    let tol = 1e-9 * n as f64 * s.iter().fold(0.0f64, |m, &x| m.max(x)).max(1e-300);
    let null: Vec<usize> = (0..n).filter(|&k| s[k] <= tol).collect();
    let v = svd.V();
    let seen = (0..n).map(|i| null.iter().map(|&k| v[(i, k)] * v[(i, k)]).sum::<f64>() < 1e-12).collect();
    (seen, n - null.len())
}

/// Observable islands: connected groups of observed buses, each ascending,
/// largest first.
pub fn islands(net: &Network, seen: &[bool]) -> Vec<Vec<usize>> {
    let mut island = vec![usize::MAX; net.len()];
    let mut out: Vec<Vec<usize>> = Vec::new();
    for start in (0..net.len()).filter(|&b| seen[b]) {
        if island[start] != usize::MAX {
            continue;
        }
        let (id, mut stack, mut members) = (out.len(), vec![start], Vec::new());
        island[start] = id;
        while let Some(b) = stack.pop() {
            members.push(b);
            for &j in &net.adjacency[b] {
                if seen[j] && island[j] == usize::MAX {
                    island[j] = id;
                    stack.push(j);
                }
            }
        }
        members.sort_unstable();
        out.push(members);
    }
    out.sort_by_key(|m| std::cmp::Reverse(m.len()));
    out
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use rand::seq::index::sample;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::grid::matpower::Case;

    fn net(file: &str) -> Network {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/matpower").join(file);
        Network::from_matpower(&Case::load(&path).unwrap())
    }

    /// 50 seeded random placements per case, of 1 to n/2 PMUs. Without the
    /// zero-injection rule the two tests must agree bus by bus. With it the
    /// topological rules are sufficient, not necessary: whatever they
    /// observe, the numerical test observes too, and it may observe more
    /// where two zero-injection equations share two unknowns (IEEE 30 has
    /// such a pair, buses 6 and 28 over buses 8 and 28), which no rule that
    /// fills one bus at a time can solve.
    #[test]
    fn topological_and_numerical_observability_agree_on_random_placements() {
        for file in ["case14.m", "case_ieee30.m"] {
            let net = net(file);
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let (mut observable, mut partial, mut extra) = (0, 0, 0);
            for draw in 0..50 {
                let k = rng.random_range(net.len() / 5..=net.len() * 2 / 3);
                let pmus = sample(&mut rng, net.len(), k).into_vec();
                for zi in [false, true] {
                    let topo = observed(&net, &pmus, zi);
                    let num = numerical(&net, &pmus, zi);
                    if zi {
                        let more: Vec<usize> = (0..net.len()).filter(|&b| num[b] && !topo[b]).collect();
                        assert!(
                            (0..net.len()).all(|b| !topo[b] || num[b]),
                            "{file} draw {draw}: topological observes a bus the rank test does not"
                        );
                        // Extra buses are always next to a zero-injection bus.
                        assert!(more.iter().all(|&b| net.adjacency[b].iter().any(|&z| net.zero_injection[z])));
                        extra += usize::from(!more.is_empty());
                    } else {
                        assert_eq!(topo, num, "{file} draw {draw} pmus {pmus:?}");
                    }
                    if topo.iter().all(|&s| s) {
                        observable += 1;
                    } else if topo.iter().any(|&s| s) {
                        partial += 1;
                    }
                }
            }
            println!("{file}: {observable} observable, {partial} partial, {extra} of 50 with more seen by rank");
            // The draws must exercise both outcomes, or agreement means little.
            assert!(observable >= 10 && partial >= 10, "{file}: {observable} observable, {partial} partial");
        }
    }

    #[test]
    fn numerical_test_sees_what_measurements_fix_and_no_more() {
        // Path 0 - 1 - 2 - 3: a PMU at 0 fixes 0 and 1, not 2 or 3.
        let path = Network::from_links(vec![1, 2, 3, 4], &[(0, 1, 2.0), (1, 2, 3.0), (2, 3, 4.0)], vec![false; 4]);
        assert_eq!(numerical(&path, &[0], false), vec![true, true, false, false]);
        assert_eq!(numerical(&path, &[0, 3], false), vec![true; 4]);
        // Two zero-injection buses 1 and 2 between PMUs' reach: with a PMU at
        // 0 only, KCL at 1 fixes 2, and KCL at 2 then fixes 3.
        let zi = Network::from_links(
            vec![1, 2, 3, 4],
            &[(0, 1, 2.0), (1, 2, 3.0), (2, 3, 4.0)],
            vec![false, true, true, false],
        );
        assert_eq!(numerical(&zi, &[0], true), vec![true; 4]);
        assert_eq!(observed(&zi, &[0], true), vec![true; 4]);
    }

    #[test]
    fn rank_solves_two_zero_injection_equations_in_two_unknowns() {
        let net = net("case_ieee30.m");
        let pmus: Vec<usize> = [18, 3, 16, 10, 5, 22, 15, 26, 11].map(|b| net.index_of(b).unwrap()).to_vec();
        let (topo, num) = (observed(&net, &pmus, true), numerical(&net, &pmus, true));
        let unseen = |s: &[bool]| (0..net.len()).filter(|&b| !s[b]).map(|b| net.bus_ids[b]).collect::<Vec<_>>();
        // KCL at 6 and at 28 both involve exactly buses 8 and 28 among the unknowns.
        assert_eq!(unseen(&topo), vec![8, 13, 28, 29, 30]);
        assert_eq!(unseen(&num), vec![13, 29, 30]);
    }

    #[test]
    fn islands_are_connected_groups_of_observed_buses() {
        let path = Network::from_links(
            vec![1, 2, 3, 4, 5],
            &[(0, 1, 1.0), (1, 2, 1.0), (2, 3, 1.0), (3, 4, 1.0)],
            vec![false; 5],
        );
        let seen = observed(&path, &[0, 4], false);
        assert_eq!(islands(&path, &seen), vec![vec![0, 1], vec![3, 4]]);
    }
}
