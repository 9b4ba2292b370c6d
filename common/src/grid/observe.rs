//! Topological observability with PMUs (Baldwin et al. 1993; Gou 2008):
//! 1. a bus with a PMU is observed, and so is every neighbour, since the PMU
//!    measures the currents on its incident branches;
//! 2. zero injection: at a zero-injection bus z, the branch currents into z
//!    sum to zero, so if all but one of z and its neighbours are observed,
//!    the last one is too.
//!
//! Rule 2 is applied until nothing changes. The result is the set of
//! observed buses; the network is observable when it holds every bus.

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
