//! Observability with PMUs, two ways: the topological rules are sufficient
//! for the numerical test, and equal to it without zero injection.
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

use std::collections::BTreeMap;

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

/// Buses observed by the numerical test: the rank of the measurement
/// Jacobian H of the linear PMU model, one state per bus:
/// - a PMU at bus p measures its voltage, row e_p, and the current on each
///   incident branch, row y_pj·(e_p − e_j);
/// - with `zero_injection`, each zero-injection bus z adds Kirchhoff's
///   current law, row Σ_j y_zj·(e_z − e_j) = 0.
///
/// A bus is observed when e_b lies in H's row space. The rank is computed
/// exactly, by Gaussian elimination modulo the prime 2⁶¹ − 1 with seeded
/// random link weights y, not in floating point: along a chain of k
/// zero-injection buses H's smallest singular value shrinks like d^−k (d
/// the degree), so on IEEE 123 a floating-point SVD cannot tell rank from
/// round-off. H's rank is the same for all weights but a set of measure zero,
/// and a random draw modulo a 61-bit prime misses it with probability below
/// rows/2⁶¹ (Schwartz–Zippel).
pub fn numerical(net: &Network, pmus: &[usize], zero_injection: bool) -> Vec<bool> {
    numerical_with_rank(net, pmus, zero_injection).0
}

/// [`numerical`] and the rank of H.
pub fn numerical_with_rank(net: &Network, pmus: &[usize], zero_injection: bool) -> (Vec<bool>, usize) {
    let n = net.len();
    // One weight per link, the same from both ends: a fixed hash of the pair
    // (SplitMix64's finaliser), uniform enough for Schwartz–Zippel, and far
    // cheaper than seeding a generator per link.
    let weight = |a: usize, b: usize| -> u64 {
        let (lo, hi) = (a.min(b) as u64, a.max(b) as u64);
        let mut z = lo.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ hi.wrapping_add(0xD1B5_4A32_D192_ED03);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        1 + z % (P - 1)
    };
    let mut basis = Echelon::default();
    for &p in pmus {
        basis.insert(BTreeMap::from([(p, 1)]));
        for &j in &net.adjacency[p] {
            let y = weight(p, j);
            basis.insert(BTreeMap::from([(p, y), (j, P - y)]));
        }
    }
    if zero_injection {
        for z in (0..n).filter(|&z| net.zero_injection[z]) {
            let mut row = BTreeMap::new();
            let mut total = 0;
            for &j in &net.adjacency[z] {
                let y = weight(z, j);
                total = add(total, y);
                row.insert(j, P - y);
            }
            row.insert(z, total);
            basis.insert(row);
        }
    }
    let seen = (0..n).map(|b| basis.reduce(BTreeMap::from([(b, 1)])).is_empty()).collect();
    (seen, basis.rows.len())
}

/// The Mersenne prime 2⁶¹ − 1.
const P: u64 = (1 << 61) - 1;

fn add(a: u64, b: u64) -> u64 {
    let s = a + b;
    if s >= P { s - P } else { s }
}

/// a·b mod 2⁶¹ − 1 without a 128-bit division: 2⁶¹ ≡ 1, so the high bits
/// fold onto the low ones.
fn mul(a: u64, b: u64) -> u64 {
    let p = u128::from(a) * u128::from(b);
    let folded = (p as u64 & P) + (p >> 61) as u64;
    if folded >= P { folded - P } else { folded }
}

fn inverse(a: u64) -> u64 {
    // Fermat: a^(P−2).
    let (mut base, mut exp, mut out) = (a, P - 2, 1u64);
    while exp > 0 {
        if exp & 1 == 1 {
            out = mul(out, base);
        }
        base = mul(base, base);
        exp >>= 1;
    }
    out
}

/// Rows in echelon form modulo P, keyed by their leading column, each
/// scaled to lead with 1. Rows are sparse: H of a network is.
#[derive(Debug, Default)]
struct Echelon {
    rows: BTreeMap<usize, BTreeMap<usize, u64>>,
}

impl Echelon {
    /// `row` minus its components along the basis; empty when it is in the span.
    fn reduce(&self, mut row: BTreeMap<usize, u64>) -> BTreeMap<usize, u64> {
        let mut from = 0;
        while let Some((&c, &v)) = row.range(from..).next() {
            match self.rows.get(&c) {
                Some(pivot) => {
                    for (&k, &pv) in pivot {
                        let e = row.entry(k).or_insert(0);
                        *e = add(*e, P - mul(v, pv));
                        if *e == 0 {
                            row.remove(&k);
                        }
                    }
                }
                None => from = c + 1,
            }
        }
        row
    }

    fn insert(&mut self, row: BTreeMap<usize, u64>) {
        let row = self.reduce(row);
        let Some((&lead, &v)) = row.iter().find(|&(&c, _)| !self.rows.contains_key(&c)) else { return };
        let scale = inverse(v);
        let scaled: BTreeMap<usize, u64> = row.into_iter().map(|(k, x)| (k, mul(x, scale))).collect();
        self.rows.insert(lead, scaled);
    }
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

    /// The folded Mersenne arithmetic against plain 128-bit remainders.
    #[test]
    fn modular_arithmetic_matches_the_definition() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let edge = [0, 1, P - 1, P / 2, (1 << 60) + 3];
        for k in 0..10_000 {
            let (a, b) =
                if k < 25 { (edge[k / 5], edge[k % 5]) } else { (rng.random_range(0..P), rng.random_range(0..P)) };
            assert_eq!(u128::from(mul(a, b)), u128::from(a) * u128::from(b) % u128::from(P), "{a} · {b}");
            assert_eq!(u128::from(add(a, b)), (u128::from(a) + u128::from(b)) % u128::from(P), "{a} + {b}");
        }
        assert_eq!(mul(inverse(12345), 12345), 1);
    }

    fn names(n: usize) -> Vec<String> {
        (1..=n).map(|i| i.to_string()).collect()
    }

    fn net(file: &str) -> Network {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/matpower").join(file);
        Network::from_matpower(&Case::load(&path).unwrap())
    }

    /// 50 seeded random placements per case (IEEE 14, IEEE 30, IEEE 123). Without the
    /// zero-injection rule the two tests must agree bus by bus. With it the
    /// topological rules are sufficient, not necessary: whatever they
    /// observe, the numerical test observes too, and it may observe more
    /// where two zero-injection equations share two unknowns (IEEE 30 has
    /// such a pair, buses 6 and 28 over buses 8 and 28), which no rule that
    /// fills one bus at a time can solve.
    #[test]
    fn topological_and_numerical_observability_agree_on_random_placements() {
        let ieee123 = Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/opendss/123Bus/IEEE123Master.dss");
        let feeder = Network::from_feeder(&crate::grid::feeder::Feeder::load(&ieee123).unwrap());
        for (file, net) in
            [("case14.m", net("case14.m")), ("case_ieee30.m", net("case_ieee30.m")), ("IEEE 123", feeder)]
        {
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let (mut observable, mut partial, mut extra) = (0, 0, 0);
            // From a third below the minimum (zero injection helps) to every bus.
            let least = crate::grid::place::minimum(&net, false).unwrap().pmus.len() * 2 / 3;
            for draw in 0..50 {
                let k = rng.random_range(least..=net.len());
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
            assert!(observable >= 8 && partial >= 8, "{file}: {observable} observable, {partial} partial");
        }
    }

    /// At 8500-node size, on placements from 90% of the minimum to twice it:
    /// the exact rank test equals the topological rules without zero
    /// injection and contains them with it.
    #[test]
    fn rules_and_rank_agree_on_the_ieee_8500_feeder() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/opendss/8500-Node/Master.dss");
        let net = Network::from_feeder(&crate::grid::feeder::Feeder::load(&path).unwrap());
        let least = crate::grid::place::tree_minimum(&net).unwrap().len();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut partial = 0;
        for draw in 0..6 {
            let k = rng.random_range(least * 9 / 10..=least * 2);
            let pmus = sample(&mut rng, net.len(), k).into_vec();
            let (topo, num) = (observed(&net, &pmus, false), numerical(&net, &pmus, false));
            assert_eq!(topo, num, "draw {draw}");
            partial += usize::from(topo.iter().any(|&s| !s));
            let (topo, num) = (observed(&net, &pmus, true), numerical(&net, &pmus, true));
            assert!((0..net.len()).all(|b| !topo[b] || num[b]), "draw {draw}");
        }
        assert!(partial > 0, "random draws should leave buses unobserved");
    }

    #[test]
    fn numerical_test_sees_what_measurements_fix_and_no_more() {
        // Path 0 - 1 - 2 - 3: a PMU at 0 fixes 0 and 1, not 2 or 3.
        let path = Network::from_links(names(4), &[(0, 1), (1, 2), (2, 3)], vec![false; 4]);
        assert_eq!(numerical(&path, &[0], false), vec![true, true, false, false]);
        assert_eq!(numerical(&path, &[0, 3], false), vec![true; 4]);
        // Two zero-injection buses 1 and 2 between PMUs' reach: with a PMU at
        // 0 only, KCL at 1 fixes 2, and KCL at 2 then fixes 3.
        let zi = Network::from_links(names(4), &[(0, 1), (1, 2), (2, 3)], vec![false, true, true, false]);
        assert_eq!(numerical(&zi, &[0], true), vec![true; 4]);
        assert_eq!(observed(&zi, &[0], true), vec![true; 4]);
    }

    #[test]
    fn rank_solves_two_zero_injection_equations_in_two_unknowns() {
        let net = net("case_ieee30.m");
        let pmus: Vec<usize> =
            ["18", "3", "16", "10", "5", "22", "15", "26", "11"].map(|b| net.index_of(b).unwrap()).to_vec();
        let (topo, num) = (observed(&net, &pmus, true), numerical(&net, &pmus, true));
        let unseen = |s: &[bool]| {
            (0..net.len()).filter(|&b| !s[b]).map(|b| net.names[b].parse::<u32>().unwrap()).collect::<Vec<_>>()
        };
        // KCL at 6 and at 28 both involve exactly buses 8 and 28 among the unknowns.
        assert_eq!(unseen(&topo), vec![8, 13, 28, 29, 30]);
        assert_eq!(unseen(&num), vec![13, 29, 30]);
    }

    #[test]
    fn islands_are_connected_groups_of_observed_buses() {
        let path = Network::from_links(names(5), &[(0, 1), (1, 2), (2, 3), (3, 4)], vec![false; 5]);
        let seen = observed(&path, &[0, 4], false);
        assert_eq!(islands(&path, &seen), vec![vec![0, 1], vec![3, 4]]);
    }
}
