//! CartPole-v1 against Gymnasium itself. The reference trajectory was
//! produced by `scripts/reference/cartpole.py` with Gymnasium 1.4.0 (the
//! same start state and actions); rerun it to regenerate these numbers.

use imsm_common::env::Env;
use imsm_common::envs::CartPole;

const START: [f64; 4] = [0.01, -0.02, 0.03, 0.04];
const ACTIONS_PREFIX: [usize; 14] = [1, 1, 0, 1, 0, 0, 0, 1, 1, 1, 0, 1, 0, 0];

#[rustfmt::skip]
const GYMNASIUM: &[([f64; 4], bool)] = &[
    ([0.009600000000000001, 0.17467919574755525, 0.030799999999999998, -0.2430687179600081], false),
    ([0.013093583914951107, 0.3693479760579556, 0.025938625640799837, -0.5258796280501483], false),
    ([0.02048054343611022, 0.17387081260481596, 0.01542103307979687, -0.22513741609237464], false),
    ([0.02395795968820654, 0.3687690101747617, 0.010918284757949377, -0.5129163478026587], false),
    ([0.03133333989170178, 0.17349499275068458, 0.0006599578018962032, -0.21681286835696195], false),
    ([0.03480323974671547, -0.021636386741578473, -0.0036762995652430356, 0.07607816471983775], false),
    ([0.034370512011883896, -0.21670544277345885, -0.0021547362708462803, 0.36759894183747555], false),
    ([0.030036403156414718, -0.021552939941453797, 0.005197242565903231, 0.07423737516925016], false),
    ([0.02960534435758564, 0.17349411900528805, 0.0066819900692882345, -0.21680127946381111], false),
    ([0.0330752267376914, 0.36851991283108854, 0.0023459644800120118, -0.5073689489865426], false),
    ([0.04044562499431317, 0.1733649849356065, -0.0078014144997188405, -0.21394764975205305], false),
    ([0.0439129246930253, 0.36859759751455123, -0.012080367494759901, -0.5090812495675203], false),
    ([0.051284876643316324, 0.17364790683938075, -0.022261992486110306, -0.2202295924828227], false),
    ([0.05475783478010394, -0.0211488708365693, -0.026666584335766762, 0.0653486864090847], false),
    ([0.054334857363372555, 0.17434505629394015, -0.025359610607585067, -0.23562699433220707], false),
    ([0.057821758489251356, 0.3698199755953634, -0.03007215049422921, -0.5362000208551667], false),
    ([0.06521815800115863, 0.5653515770052537, -0.04079615091133254, -0.8382046932601945], false),
    ([0.07652518954126371, 0.7610061861827873, -0.05756024477653643, -1.1434331577559569], false),
    ([0.09174531326491946, 0.9568310119327027, -0.08042890793165557, -1.4535972971248672], false),
    ([0.1108819335035735, 1.1528432670875959, -0.10950085387415291, -1.7702858314643413], false),
    ([0.13393879884532542, 1.3490175436780132, -0.14490657050343975, -2.0949138013298776], false),
    ([0.16091914971888568, 1.5452710056276198, -0.18680484653003732, -2.4286623077511584], false),
    ([0.19182456983143809, 1.7414462769305508, -0.2353780926850605, -2.7724075841978313], true),
];

#[test]
fn cartpole_matches_gymnasium() {
    let mut env = CartPole::new();
    env.reset_to(START);
    let mut obs = [0.0f32; 4];
    for (k, (want, want_term)) in GYMNASIUM.iter().enumerate() {
        let a = ACTIONS_PREFIX.get(k).copied().unwrap_or(1);
        let s = env.step(a, &mut obs);
        for i in 0..4 {
            let err = (env.state[i] - want[i]).abs();
            assert!(
                err < 1e-12 * (1.0 + want[i].abs()),
                "step {k}, state[{i}]: {} vs gymnasium {}",
                env.state[i],
                want[i]
            );
            assert_eq!(obs[i], want[i] as f32, "observation is the f32 state");
        }
        assert_eq!(s.terminated, *want_term, "termination at step {k}");
        assert!(!s.truncated);
        assert_eq!(s.reward, 1.0, "Gymnasium pays 1 on every step, the last included");
    }
}

#[test]
fn cartpole_truncates_at_500_steps() {
    // Pushing toward θ + θ̇ balances the pole from rest for the full 500
    // steps in Gymnasium too (checked there), so only the time limit ends it.
    let mut env = CartPole::new();
    env.reset_to([0.0; 4]);
    let mut obs = [0.0f32; 4];
    for k in 0..500 {
        let s = env.step(usize::from(obs[2] + obs[3] > 0.0), &mut obs);
        assert!(!s.terminated, "fell at step {k}");
        assert_eq!(s.truncated, k == 499, "truncation at step {k}");
    }
    assert!(env.success());
}

#[test]
fn cartpole_reset_is_seeded_and_within_bounds() {
    let (mut a, mut b) = (CartPole::new(), CartPole::new());
    let (mut oa, mut ob) = ([0.0f32; 4], [0.0f32; 4]);
    a.reset(Some(5), &mut oa);
    b.reset(Some(5), &mut ob);
    assert_eq!(oa, ob);
    assert!(oa.iter().all(|v| v.abs() <= 0.05));
    b.reset(Some(6), &mut ob);
    assert_ne!(oa, ob);
}
