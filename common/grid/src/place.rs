//! The minimum number of PMUs that make a network observable, with a proof
//! of minimality:
//!
//! - [`minimum`] solves an integer program, exactly (microlp's branch and
//!   bound, zero gap). Without zero injection it is the set cover "every bus
//!   has a PMU in its closed neighbourhood". With zero injection the
//!   observability rules are not linear, so constraints are added lazily:
//!   if a placement P leaves the buses U unobserved, every observable
//!   placement has a PMU in N[U] (U and its neighbours). Otherwise all its
//!   PMUs see only buses outside U, which P already observes, and the
//!   zero-injection closure of a set P observes is P's own observed set, so
//!   U stays dark. Each cut is valid, so the program's optimum bounds the
//!   true minimum from below; the loop stops when that optimum is
//!   observable, which makes the gap zero.
//! - [`tree_minimum`]: for radial networks without zero injection, the
//!   classic linear-time greedy for a minimum dominating set of a tree.
//! - [`exhaustive`]: every placement of k − 1 PMUs fails before one of k is
//!   returned. Exponential; a second method for small cases.

use good_lp::{Expression, ProblemVariables, Solution, SolverModel, Variable, microlp, variable};

use crate::Network;
use crate::observe::{is_observable, observed};
use crate::{Error, Result};

pub const MAX_EXHAUSTIVE_BUSES: usize = 40;

/// How a placement was proved minimal.
#[derive(Clone, Debug, PartialEq)]
pub enum Proof {
    /// An integer program solved to zero gap: its optimum, a lower bound,
    /// equals the placement's size. `cuts` constraints, `solves` programs.
    IntegerProgram { cuts: usize, solves: usize, lower_bound: usize },
    /// The tree algorithm, exact on radial networks.
    Tree,
    /// Every placement of one PMU fewer was tried and failed.
    Exhaustive { smaller_tried: u64 },
}

impl std::fmt::Display for Proof {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Proof::IntegerProgram { cuts, solves, lower_bound } => write!(
                f,
                "integer program, gap 0: lower bound {lower_bound} equals the count ({cuts} constraints, {solves} solves)"
            ),
            Proof::Tree => write!(f, "tree algorithm (exact on a radial network)"),
            Proof::Exhaustive { smaller_tried } => {
                write!(f, "exhaustive: all {smaller_tried} placements of one PMU fewer are unobservable")
            }
        }
    }
}

/// A minimum placement and its proof.
#[derive(Clone, Debug, PartialEq)]
pub struct Placement {
    /// Bus indices, ascending.
    pub pmus: Vec<usize>,
    pub proof: Proof,
}

/// The minimum placement: the tree algorithm when it applies, otherwise the
/// integer program.
pub fn minimum(net: &Network, zero_injection: bool) -> Result<Placement> {
    if !zero_injection && let Some(pmus) = tree_minimum(net) {
        return Ok(Placement { pmus, proof: Proof::Tree });
    }
    integer_program(net, zero_injection)
}

/// The integer program with lazily added cuts (see the module's notes).
pub fn integer_program(net: &Network, zero_injection: bool) -> Result<Placement> {
    let n = net.len();
    let everywhere = vec![true; n];
    let pmu_cut = |w: Vec<usize>| closed_neighbourhood(net, &w);
    let mut cuts: Vec<Vec<usize>> =
        (0..n).filter_map(|v| dark_set(net, v, &everywhere, zero_injection)).map(pmu_cut).collect();
    for solves in 1.. {
        let pmus = solve_cover(n, &cuts)?;
        let seen = observed(net, &pmus, zero_injection);
        if seen.iter().all(|&s| s) {
            let lower_bound = pmus.len();
            return Ok(Placement { pmus, proof: Proof::IntegerProgram { cuts: cuts.len(), solves, lower_bound } });
        }
        let dark: Vec<bool> = seen.iter().map(|s| !s).collect();
        let before = cuts.len();
        cuts.extend((0..n).filter(|&v| dark[v]).filter_map(|v| dark_set(net, v, &dark, zero_injection)).map(pmu_cut));
        cuts.sort_unstable();
        cuts.dedup();
        if cuts.len() == before {
            return Err(Error::invalid("placement", "no new constraint cuts off an unobservable placement"));
        }
    }
    unreachable!("the loop returns or fails")
}

/// A set W ∋ `seed`, within `allowed`, that no zero-injection group (a
/// zero-injection bus and its neighbours) meets in exactly one bus. Nothing
/// outside W can then reveal W, so every observable placement measures a
/// bus of W directly: for PMUs, has one in N[W]. Returns W, grown greedily
/// from the seed; `None` if a group cannot be completed inside `allowed` (a
/// bus that is its own zero-injection group, say). Inside a placement's
/// unobserved set the growth always succeeds, because that set's complement
/// is closed.
fn dark_set(net: &Network, seed: usize, allowed: &[bool], zero_injection: bool) -> Option<Vec<usize>> {
    let group = |z: usize| std::iter::once(z).chain(net.adjacency[z].iter().copied());
    let mut inside = vec![false; net.len()];
    let mut members = vec![seed];
    inside[seed] = true;
    if zero_injection {
        'grow: loop {
            for z in (0..net.len()).filter(|&z| net.zero_injection[z]) {
                if group(z).filter(|&b| inside[b]).count() == 1 {
                    let add = group(z).find(|&b| allowed[b] && !inside[b])?;
                    inside[add] = true;
                    members.push(add);
                    continue 'grow;
                }
            }
            break;
        }
    }
    Some(members)
}

/// N[W]: the buses of `w` and their neighbours, sorted.
fn closed_neighbourhood(net: &Network, w: &[usize]) -> Vec<usize> {
    let mut cut: Vec<usize> =
        w.iter().flat_map(|&b| std::iter::once(b).chain(net.adjacency[b].iter().copied())).collect();
    cut.sort_unstable();
    cut.dedup();
    cut
}

/// One way to add measurements: the buses it measures directly (a PMU's
/// closed neighbourhood, or one bus for a voltage-only sensor) and its cost.
#[derive(Clone, Debug, PartialEq)]
pub struct Repair {
    pub covers: Vec<usize>,
    pub cost: f64,
}

/// The cheapest set of `options` (indices, ascending) that, added to the
/// directly measured buses `fixed`, makes the network observable under the
/// rules, by the same lazily cut integer program as [`integer_program`],
/// weighted. A cut says "some chosen option measures a bus of W directly",
/// W a dark set that nothing outside it can reveal. Cuts that no option can meet are
/// dropped, so where the options cannot make the network observable the
/// result is the cheapest set that observes whatever they can.
pub fn cheapest_repair(net: &Network, zero_injection: bool, fixed: &[bool], options: &[Repair]) -> Result<Vec<usize>> {
    let n = net.len();
    let mut meets: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (r, o) in options.iter().enumerate() {
        o.covers.iter().for_each(|&b| meets[b].push(r));
    }
    // W becomes a cut over the options that measure one of its buses.
    let option_cut = |buses: Vec<usize>| -> Option<Vec<usize>> {
        let mut c: Vec<usize> = buses.iter().flat_map(|&b| meets[b].iter().copied()).collect();
        c.sort_unstable();
        c.dedup();
        (!c.is_empty()).then_some(c)
    };
    let mut cuts: Vec<Vec<usize>> = Vec::new();
    let mut chosen: Vec<usize> = Vec::new();
    loop {
        let mut seen = fixed.to_vec();
        chosen.iter().flat_map(|&r| &options[r].covers).for_each(|&b| seen[b] = true);
        let dark: Vec<bool> = crate::observe::observed_from(net, seen, zero_injection).iter().map(|s| !s).collect();
        let before = cuts.len();
        cuts.extend(
            (0..n).filter(|&v| dark[v]).filter_map(|v| dark_set(net, v, &dark, zero_injection)).filter_map(option_cut),
        );
        cuts.sort_unstable();
        cuts.dedup();
        if cuts.len() == before {
            return Ok(chosen);
        }
        let costs: Vec<f64> = options.iter().map(|o| o.cost).collect();
        chosen = solve_weighted_cover(&costs, &cuts)?;
    }
}

/// min Σ c_i x_i subject to Σ_{i∈C} x_i ≥ 1 for every C in `cuts`, x binary.
fn solve_weighted_cover(costs: &[f64], cuts: &[Vec<usize>]) -> Result<Vec<usize>> {
    let mut vars = ProblemVariables::new();
    let x: Vec<Variable> = costs.iter().map(|_| vars.add(variable().binary())).collect();
    let objective: Expression = x.iter().zip(costs).map(|(&v, &c)| c * v).sum();
    let mut model = vars.minimise(objective).using(microlp);
    for cut in cuts {
        let covered: Expression = cut.iter().map(|&i| x[i]).sum();
        model = model.with(covered.geq(1.0));
    }
    let solution = model.solve().map_err(|e| Error::invalid("placement", format!("integer program: {e}")))?;
    Ok((0..costs.len()).filter(|&i| solution.value(x[i]) > 0.5).collect())
}

/// min Σx subject to Σ_{i∈C} x_i ≥ 1 for every C in `cuts`, x binary.
fn solve_cover(n: usize, cuts: &[Vec<usize>]) -> Result<Vec<usize>> {
    solve_weighted_cover(&vec![1.0; n], cuts)
}

/// A minimum dominating set of a tree, or `None` when the network is not a
/// tree (connected, n − 1 links). Buses are taken leaves first (reverse
/// breadth-first order); a bus that no PMU sees yet gets one at its parent,
/// which covers the most still-unseen buses of any choice (the root takes
/// its own).
pub fn tree_minimum(net: &Network) -> Option<Vec<usize>> {
    let n = net.len();
    let links: usize = net.adjacency.iter().map(Vec::len).sum::<usize>() / 2;
    if n == 0 || links + 1 != n {
        return None;
    }
    let mut parent = vec![usize::MAX; n];
    let mut order = vec![0];
    let mut visited = vec![false; n];
    visited[0] = true;
    let mut head = 0;
    while head < order.len() {
        let b = order[head];
        head += 1;
        for &j in &net.adjacency[b] {
            if !visited[j] {
                visited[j] = true;
                parent[j] = b;
                order.push(j);
            }
        }
    }
    if order.len() != n {
        return None;
    }
    let (mut seen, mut pmu) = (vec![false; n], vec![false; n]);
    for &b in order.iter().rev() {
        if seen[b] {
            continue;
        }
        let at = if parent[b] == usize::MAX { b } else { parent[b] };
        pmu[at] = true;
        seen[at] = true;
        net.adjacency[at].iter().for_each(|&j| seen[j] = true);
    }
    Some((0..n).filter(|&b| pmu[b]).collect())
}

/// Exhaustive search in order of size; limited to [`MAX_EXHAUSTIVE_BUSES`].
pub fn exhaustive(net: &Network, zero_injection: bool) -> Result<Placement> {
    let n = net.len();
    if n > MAX_EXHAUSTIVE_BUSES {
        return Err(Error::invalid(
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
                return Ok(Placement { pmus: pick, proof: Proof::Exhaustive { smaller_tried } });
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
    Err(Error::invalid("placement", "no placement makes the network observable (an isolated bus?)"))
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;
    use crate::matpower::Case;

    /// The cheapest repair equals exhaustive search over every subset of
    /// options, on IEEE 14 and 30 with zero injection, random working
    /// sensors and random options (PMUs and voltage-only sensors, random costs).
    #[test]
    fn cheapest_repair_equals_exhaustive_search() {
        use rand::{Rng, SeedableRng};
        use rand_chacha::ChaCha8Rng;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut checked = 0;
        for (file, zi) in [("case14.m", true), ("case14.m", false), ("case_ieee30.m", true)] {
            let net = net(file);
            let n = net.len();
            let nbhd = |b: usize| closed_neighbourhood(&net, &[b]);
            for _ in 0..40 {
                let mut fixed = vec![false; n];
                for _ in 0..rng.random_range(1..5) {
                    nbhd(rng.random_range(0..n)).into_iter().for_each(|b| fixed[b] = true);
                }
                let options: Vec<Repair> = (0..rng.random_range(6..14))
                    .map(|_| {
                        let b = rng.random_range(0..n);
                        let covers = if rng.random_bool(0.7) { nbhd(b) } else { vec![b] };
                        Repair { covers, cost: f64::from(rng.random_range(1..8u8)) * 0.25 }
                    })
                    .collect();
                let observes = |pick: &[usize]| {
                    let mut seen = fixed.clone();
                    pick.iter().flat_map(|&r| &options[r].covers).for_each(|&b| seen[b] = true);
                    crate::observe::observed_from(&net, seen, zi).iter().all(|&s| s)
                };
                let all: Vec<usize> = (0..options.len()).collect();
                if !observes(&all) {
                    continue;
                }
                let best = (0u32..1 << options.len())
                    .map(|mask| (0..options.len()).filter(|&r| mask >> r & 1 == 1).collect::<Vec<_>>())
                    .filter(|p| observes(p))
                    .map(|p| p.iter().map(|&r| options[r].cost).sum::<f64>())
                    .fold(f64::INFINITY, f64::min);
                let got = cheapest_repair(&net, zi, &fixed, &options).unwrap();
                assert!(observes(&got), "{file}: the repair leaves buses dark");
                let cost: f64 = got.iter().map(|&r| options[r].cost).sum();
                assert!((cost - best).abs() < 1e-9, "{file}: cost {cost}, exhaustive {best}");
                checked += 1;
            }
        }
        assert!(checked > 30, "only {checked} feasible instances");
    }

    fn names(n: usize) -> Vec<String> {
        (1..=n).map(|i| i.to_string()).collect()
    }

    fn net(file: &str) -> Network {
        Network::from_matpower(
            &Case::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/matpower").join(file)).unwrap(),
        )
    }

    /// Published minimum PMU counts (Gou 2008; Ghosh et al. 2017):
    /// IEEE 14 needs 4, or 3 with zero injection; IEEE 30 needs 10, or 7.
    #[test]
    fn minimum_pmu_counts_match_the_literature() {
        for (file, plain, with_zi) in [("case14.m", 4, 3), ("case_ieee30.m", 10, 7)] {
            let n = net(file);
            for method in [minimum, exhaustive] {
                let a = method(&n, false).unwrap();
                let b = method(&n, true).unwrap();
                assert_eq!((a.pmus.len(), b.pmus.len()), (plain, with_zi), "{file} {:?}", a.proof);
                assert!(is_observable(&n, &a.pmus, false) && is_observable(&n, &b.pmus, true));
            }
        }
    }

    /// IEEE 300 needs 87 PMUs without zero injection (Gou 2008, Table 1).
    /// With the file's 69 zero-injection buses the program needs lazy cuts;
    /// the result must be observable and no larger than without.
    #[test]
    fn ieee_300_placement_matches_the_literature() {
        let n = net("case300.m");
        let plain = minimum(&n, false).unwrap();
        assert_eq!(plain.pmus.len(), 87, "{}", plain.proof);
        let zi = minimum(&n, true).unwrap();
        assert!(is_observable(&n, &zi.pmus, true));
        assert!(zi.pmus.len() < 87, "{}", zi.proof);
        let Proof::IntegerProgram { lower_bound, solves, .. } = zi.proof else { panic!("{:?}", zi.proof) };
        assert_eq!(lower_bound, zi.pmus.len());
        assert!(solves > 1, "zero injection should need lazy cuts");
    }

    /// On radial feeders the tree algorithm and the integer program agree on
    /// the count (placements may differ, minima are not unique).
    #[test]
    fn tree_algorithm_agrees_with_the_integer_program_on_radial_feeders() {
        for file in ["case33bw.m", "case69.m"] {
            let n = net(file);
            let tree = tree_minimum(&n).unwrap_or_else(|| panic!("{file} should be radial"));
            assert!(is_observable(&n, &tree, false), "{file}");
            let ip = integer_program(&n, false).unwrap();
            assert_eq!(tree.len(), ip.pmus.len(), "{file}");
        }
        assert!(tree_minimum(&net("case14.m")).is_none(), "case14 is meshed");
    }

    /// The IEEE 8500 feeder at full size: a PMU at every bus observes it; the
    /// tree algorithm's placement equals the integer program's count, the
    /// exact rank test finds it observable, and it is locally minimal (drop any sampled PMU and some
    /// bus goes dark).
    #[test]
    fn ieee8500_placement_is_minimal_and_observable_by_rank() {
        use rand::{Rng, SeedableRng};
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/opendss/8500-Node/Master.dss");
        let n = Network::from_feeder(&crate::feeder::Feeder::load(&path).unwrap());
        let tree = tree_minimum(&n).expect("IEEE 8500 is radial");
        let ip = integer_program(&n, false).unwrap();
        assert_eq!(tree.len(), ip.pmus.len());
        let (seen, rank) = crate::observe::numerical_with_rank(&n, &tree, false);
        assert_eq!(rank, n.len());
        assert!(seen.iter().all(|&s| s));
        let every: Vec<usize> = (0..n.len()).collect();
        assert_eq!(crate::observe::numerical_with_rank(&n, &every, false).1, n.len(), "a full PMU set");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for _ in 0..10 {
            let drop = rng.random_range(0..tree.len());
            let fewer: Vec<usize> = tree.iter().enumerate().filter(|&(k, _)| k != drop).map(|(_, &b)| b).collect();
            assert!(!is_observable(&n, &fewer, false), "dropping {} keeps it observable", n.names[tree[drop]]);
            assert!(crate::observe::numerical_with_rank(&n, &fewer, false).1 < n.len());
        }
    }

    /// Random trees of 2 to 12 buses: the tree algorithm equals exhaustive search.
    #[test]
    fn tree_algorithm_is_minimal_on_random_trees() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..200 {
            let size = rng.random_range(2..=12);
            let links: Vec<(usize, usize)> = (1..size).map(|b| (rng.random_range(0..b), b)).collect();
            let n = Network::from_links(names(size), &links, vec![false; size]);
            let tree = tree_minimum(&n).unwrap();
            assert!(is_observable(&n, &tree, false));
            assert_eq!(tree.len(), exhaustive(&n, false).unwrap().pmus.len(), "{links:?}");
        }
    }

    #[test]
    fn zero_injection_buses_are_the_ones_the_literature_uses() {
        // IEEE 14: bus 7. IEEE 30: buses 6, 9, 22, 25, 27 and 28.
        for (file, expected) in [("case14.m", vec![7]), ("case_ieee30.m", vec![6, 9, 22, 25, 27, 28])] {
            let n = net(file);
            let zi: Vec<u32> =
                (0..n.len()).filter(|&i| n.zero_injection[i]).map(|i| n.names[i].parse().unwrap()).collect();
            assert_eq!(zi, expected, "{file}");
        }
    }

    #[test]
    fn the_zero_injection_rule_observes_the_last_unseen_bus_of_a_group() {
        // Path 0 - 1 - 2 with bus 1 zero-injection: a PMU at 0 sees 0 and 1;
        // at bus 1 only 2 is unseen, so KCL gives it.
        let n = Network::from_links(names(3), &[(0, 1), (1, 2)], vec![false, true, false]);
        assert!(!is_observable(&n, &[0], false));
        assert!(is_observable(&n, &[0], true));
        // A zero-injection hub with two unseen leaves: the rule must not fire.
        let star = Network::from_links(names(4), &[(0, 1), (1, 2), (1, 3)], vec![false, true, false, false]);
        assert_eq!(crate::observe::observed(&star, &[0], true), vec![true, true, false, false]);
    }
}
