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

use crate::Network;

/// Which buses are observed with PMUs at `pmus` (bus indices).
/// `zero_injection` chooses whether rule 2 applies.
pub fn observed(net: &Network, pmus: &[usize], zero_injection: bool) -> Vec<bool> {
    observed_from(net, direct(net, pmus), zero_injection)
}

/// [`observed`] from the directly measured buses `seen` (see [`numerical_from`]).
pub fn observed_from(net: &Network, mut seen: Vec<bool>, zero_injection: bool) -> Vec<bool> {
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
/// A bus is observed when e_b lies in H's row space. Scaling a row leaves
/// the space alone, so a PMU's rows span exactly the unit vectors of its bus
/// and neighbours, D; what is left is whether the KCL rows, restricted to the
/// buses outside D, fix a bus there. That part is computed exactly, by
/// sparse elimination modulo the prime 2⁶¹ − 1 with generic link weights y
/// (a fixed hash), not in floating point: along a chain of k zero-injection
/// buses H's smallest singular value shrinks like d^−k (d the degree), so on
/// IEEE 123 a floating-point SVD cannot tell rank from round-off.
///
/// A bus outside D is unobserved when some null vector of the KCL rows moves
/// it; one null vector with generic free values moves every such bus at
/// once. Both generic choices fail only on a set of measure zero, which a
/// draw modulo a 61-bit prime hits with probability below n/2⁶⁰
/// (Schwartz–Zippel). `tests::dense_oracle` checks the whole against a
/// dense elimination of the full weighted H.
pub fn numerical(net: &Network, pmus: &[usize], zero_injection: bool) -> Vec<bool> {
    numerical_with_rank(net, pmus, zero_injection).0
}

/// [`numerical`] and the rank of H.
pub fn numerical_with_rank(net: &Network, pmus: &[usize], zero_injection: bool) -> (Vec<bool>, usize) {
    numerical_from(net, direct(net, pmus), zero_injection)
}

/// The buses PMUs at `pmus` measure directly: their own and their neighbours'.
pub fn direct(net: &Network, pmus: &[usize]) -> Vec<bool> {
    let mut seen = vec![false; net.len()];
    for &p in pmus {
        seen[p] = true;
        net.adjacency[p].iter().for_each(|&j| seen[j] = true);
    }
    seen
}

/// [`numerical_with_rank`] from the directly measured buses `seen` (the
/// unit rows of H), which lets a sensor measure less than a full PMU: one
/// that reports only its bus voltage adds e_p and no neighbours.
pub fn numerical_from(net: &Network, mut seen: Vec<bool>, zero_injection: bool) -> (Vec<bool>, usize) {
    let n = net.len();
    let unseen: Vec<usize> = (0..n).filter(|&b| !seen[b]).collect();
    let direct = n - unseen.len();
    if !zero_injection || unseen.is_empty() {
        return (seen, direct);
    }
    // Columns: the buses outside D, leaves first among themselves, so that
    // eliminating a radial feeder's KCL rows fills in little. Everything
    // below scales with them, not with the network: a sensor's gain on IEEE
    // 8500 checks 60 or so of 4 876 buses.
    let mut col = vec![u32::MAX; n];
    let bus_of = leaves_first(net, &unseen, &seen);
    bus_of.iter().enumerate().for_each(|(k, &b)| col[b] = k as u32);
    // Rows: the zero-injection buses with an unseen bus in their group, in
    // index order (the others' rows hold no column).
    let mut rows: Vec<usize> = unseen
        .iter()
        .flat_map(|&b| std::iter::once(b).chain(net.adjacency[b].iter().copied()))
        .filter(|&z| net.zero_injection[z])
        .collect();
    rows.sort_unstable();
    rows.dedup();
    let mut basis = Echelon::new(bus_of.len());
    let mut row = Vec::new();
    for z in rows {
        row.clear();
        let mut total = 0;
        for &j in &net.adjacency[z] {
            let y = weight(z, j);
            total = add(total, y);
            if !seen[j] {
                row.push((col[j], P - y));
            }
        }
        if !seen[z] && total != 0 {
            row.push((col[z], total));
        }
        if !row.is_empty() {
            row.sort_unstable_by_key(|e| e.0);
            basis.insert(&mut row);
        }
    }
    let x = basis.null_vector();
    for (k, &b) in bus_of.iter().enumerate() {
        seen[b] = x[k] == 0;
    }
    (seen, direct + basis.rank())
}

/// A generic weight per link, the same from both ends: SplitMix64's
/// finaliser of the pair, in 1..P.
fn weight(a: usize, b: usize) -> u64 {
    let (lo, hi) = (a.min(b) as u64, a.max(b) as u64);
    1 + splitmix(lo.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ hi.wrapping_add(0xD1B5_4A32_D192_ED03)) % (P - 1)
}

fn splitmix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The buses `unseen` (ascending; `seen` false there) in the order the
/// forest they induce is pruned, leaves first (which eliminates a tree
/// without fill), then whatever loops remain, in index order.
fn leaves_first(net: &Network, unseen: &[usize], seen: &[bool]) -> Vec<usize> {
    let at = |b: usize| unseen.binary_search(&b).ok();
    let mut degree: Vec<usize> =
        unseen.iter().map(|&b| net.adjacency[b].iter().filter(|&&j| !seen[j]).count()).collect();
    let mut done = vec![false; unseen.len()];
    let mut order: Vec<usize> = (0..unseen.len()).filter(|&i| degree[i] <= 1).collect();
    order.iter().for_each(|&i| done[i] = true);
    let mut next = 0;
    while next < order.len() {
        let b = unseen[order[next]];
        next += 1;
        for i in net.adjacency[b].iter().filter_map(|&j| at(j)) {
            degree[i] = degree[i].saturating_sub(1);
            if degree[i] <= 1 && !done[i] {
                done[i] = true;
                order.push(i);
            }
        }
    }
    order.extend((0..unseen.len()).filter(|&i| !done[i]));
    order.into_iter().map(|i| unseen[i]).collect()
}

/// The Mersenne prime 2⁶¹ − 1.
const P: u64 = (1 << 61) - 1;

fn add(a: u64, b: u64) -> u64 {
    let s = a + b;
    if s >= P { s - P } else { s }
}

fn sub(a: u64, b: u64) -> u64 {
    if a >= b { a - b } else { a + P - b }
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

/// Sparse rows in row-echelon form modulo P over columns 0..m: each row is
/// sorted by column, and its first (lead) column is no other row's. Rows
/// are not scaled to lead with 1, which would cost an inverse each;
/// elimination is fraction-free instead.
struct Echelon {
    /// The row leading at each column, if any.
    pivot: Vec<u32>,
    /// Rows back to back, `start[k]..start[k + 1]` the k-th.
    data: Vec<(u32, u64)>,
    start: Vec<usize>,
    scratch: Vec<(u32, u64)>,
}

impl Echelon {
    fn new(m: usize) -> Self {
        Echelon { pivot: vec![u32::MAX; m], data: Vec::new(), start: vec![0], scratch: Vec::new() }
    }

    fn rank(&self) -> usize {
        self.start.len() - 1
    }

    fn row(&self, k: u32) -> &[(u32, u64)] {
        &self.data[self.start[k as usize]..self.start[k as usize + 1]]
    }

    /// Adds `row` (sorted, no zeros) to the basis unless it is in the span;
    /// `row` is used up.
    fn insert(&mut self, row: &mut Vec<(u32, u64)>) {
        while let Some(&(c, v)) = row.first() {
            let k = self.pivot[c as usize];
            if k == u32::MAX {
                self.pivot[c as usize] = self.rank() as u32;
                self.data.extend_from_slice(row);
                self.start.push(self.data.len());
                return;
            }
            // row ← a·row − v·pivot, which cancels the lead.
            let (s, e) = (self.start[k as usize], self.start[k as usize + 1]);
            let a = self.data[s].1;
            let (mut i, mut j) = (1, s + 1);
            self.scratch.clear();
            while i < row.len() || j < e {
                let (ci, cj) = (row.get(i).map_or(u32::MAX, |x| x.0), if j < e { self.data[j].0 } else { u32::MAX });
                let (c, val) = if ci < cj {
                    i += 1;
                    (ci, mul(a, row[i - 1].1))
                } else if cj < ci {
                    j += 1;
                    (cj, sub(0, mul(v, self.data[j - 1].1)))
                } else {
                    i += 1;
                    j += 1;
                    (ci, sub(mul(a, row[i - 1].1), mul(v, self.data[j - 1].1)))
                };
                if val != 0 {
                    self.scratch.push((c, val));
                }
            }
            std::mem::swap(row, &mut self.scratch);
        }
    }

    /// A null vector of the rows with generic (hashed, nonzero) values on
    /// the free columns, by back substitution from the last column.
    fn null_vector(&self) -> Vec<u64> {
        let m = self.pivot.len();
        // One Fermat inverse for all leads (Montgomery's batch trick).
        let leads: Vec<u64> = (0..self.rank()).map(|k| self.data[self.start[k]].1).collect();
        let mut prefix = Vec::with_capacity(leads.len());
        let mut acc = 1;
        for &l in &leads {
            prefix.push(acc);
            acc = mul(acc, l);
        }
        let mut inv_acc = inverse(acc);
        let mut inv = vec![0; leads.len()];
        for k in (0..leads.len()).rev() {
            inv[k] = mul(inv_acc, prefix[k]);
            inv_acc = mul(inv_acc, leads[k]);
        }
        let mut x = vec![0u64; m];
        for c in (0..m).rev() {
            let k = self.pivot[c];
            x[c] = if k == u32::MAX {
                1 + splitmix(c as u64 ^ 0x5DEE_CE66_D1CE_4E5B) % (P - 1)
            } else {
                let sum = self.row(k)[1..].iter().fold(0, |s, &(j, a)| add(s, mul(a, x[j as usize])));
                mul(sub(0, sum), inv[k as usize])
            };
        }
        x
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
    use crate::matpower::Case;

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

    /// The definition, densely and without the shortcuts: every row of H
    /// weighted (a PMU's too), brought to reduced row-echelon form modulo P.
    /// e_b is in the row space exactly when the row leading at b is e_b.
    fn dense_oracle(net: &Network, pmus: &[usize], zero_injection: bool) -> (Vec<bool>, usize) {
        let n = net.len();
        let mut rows = Vec::new();
        let unit = |b: usize| (0..n).map(|k| u64::from(k == b)).collect::<Vec<u64>>();
        for &p in pmus {
            rows.push(unit(p));
            for &j in &net.adjacency[p] {
                let mut r = vec![0; n];
                (r[p], r[j]) = (weight(p, j), P - weight(p, j));
                rows.push(r);
            }
        }
        for z in (0..n).filter(|&z| zero_injection && net.zero_injection[z]) {
            let mut r = vec![0; n];
            for &j in &net.adjacency[z] {
                r[z] = add(r[z], weight(z, j));
                r[j] = P - weight(z, j);
            }
            rows.push(r);
        }
        let mut lead: Vec<Option<Vec<u64>>> = vec![None; n];
        for mut r in rows {
            for c in 0..n {
                if let (f @ 1.., Some(pivot)) = (r[c], &lead[c]) {
                    (0..n).for_each(|k| r[k] = sub(r[k], mul(f, pivot[k])));
                }
            }
            let Some(c) = (0..n).find(|&c| r[c] != 0) else { continue };
            let scale = inverse(r[c]);
            r.iter_mut().for_each(|v| *v = mul(*v, scale));
            for other in lead.iter_mut().flatten() {
                let f = other[c];
                (0..n).for_each(|k| other[k] = sub(other[k], mul(f, r[k])));
            }
            lead[c] = Some(r);
        }
        let seen = (0..n).map(|b| lead[b].as_ref() == Some(&unit(b))).collect();
        (seen, lead.iter().flatten().count())
    }

    /// The sparse test (PMU neighbourhoods as unit rows, then the KCL rows
    /// eliminated leaves first, read through one generic null vector)
    /// against the dense definition, bus by bus and in rank, on placements
    /// from a single PMU to every bus, meshed and radial.
    #[test]
    fn sparse_rank_test_equals_the_dense_definition() {
        let ieee123 = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/opendss/123Bus/IEEE123Master.dss");
        let feeder = Network::from_feeder(&crate::feeder::Feeder::load(&ieee123).unwrap());
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for (file, net, draws) in [
            ("case14.m", net("case14.m"), 60),
            ("case_ieee30.m", net("case_ieee30.m"), 60),
            ("IEEE 123", feeder, 40),
            ("case300.m", net("case300.m"), 20),
        ] {
            let (mut partial, mut kcl_fixes) = (0, 0);
            for draw in 0..draws {
                let k =
                    if draw % 2 == 0 { rng.random_range(1..=net.len() / 3) } else { rng.random_range(1..=net.len()) };
                let pmus = sample(&mut rng, net.len(), k).into_vec();
                for zi in [false, true] {
                    let fast = numerical_with_rank(&net, &pmus, zi);
                    assert_eq!(fast, dense_oracle(&net, &pmus, zi), "{file} draw {draw} zi {zi} pmus {pmus:?}");
                    partial += usize::from(fast.0.iter().any(|&s| !s));
                    kcl_fixes += usize::from(zi && fast.0 != observed(&net, &pmus, false));
                }
            }
            // Both outcomes, and cases where KCL observes more than the PMUs reach.
            println!("{file}: {partial} partial, {kcl_fixes} fixed by KCL");
            assert!(
                partial > draws / 4 && kcl_fixes > draws / 10,
                "{file}: {partial} partial, {kcl_fixes} fixed by KCL"
            );
        }
    }

    fn names(n: usize) -> Vec<String> {
        (1..=n).map(|i| i.to_string()).collect()
    }

    fn net(file: &str) -> Network {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/matpower").join(file);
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
        let ieee123 = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/opendss/123Bus/IEEE123Master.dss");
        let feeder = Network::from_feeder(&crate::feeder::Feeder::load(&ieee123).unwrap());
        for (file, net) in
            [("case14.m", net("case14.m")), ("case_ieee30.m", net("case_ieee30.m")), ("IEEE 123", feeder)]
        {
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let (mut observable, mut partial, mut extra) = (0, 0, 0);
            // From a third below the minimum (zero injection helps) to every bus.
            let least = crate::place::minimum(&net, false).unwrap().pmus.len() * 2 / 3;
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
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/opendss/8500-Node/Master.dss");
        let net = Network::from_feeder(&crate::feeder::Feeder::load(&path).unwrap());
        let least = crate::place::tree_minimum(&net).unwrap().len();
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
