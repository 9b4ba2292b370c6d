//! One training step (forward, actor–critic loss, backward, Adam) of an MLP
//! 64→256→256→(4 logits + 1 value), single thread, at batch 32, 256, 1024.
//! `scripts/bench/nn-torch.py` does exactly the same in PyTorch and
//! `scripts/bench/nn` runs both and prints the ratio.
//!
//! Output: one line per batch, `batch=B us_per_step=X`.

use std::time::Instant;

use imsm_common::nn::{Activation, Adam, AdamConfig, Mlp, MlpCache, Params};
use imsm_common::rl::{LossConfig, actor_critic_loss};
use rand::{Rng, SeedableRng};

const OBS: usize = 64;
const ACTIONS: usize = 4;

fn main() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut params = Params::<f32>::new();
    let net = Mlp::new(&mut params, "net", &[OBS, 256, 256, ACTIONS + 1], Activation::Relu, Activation::Identity);
    net.init(&mut params, &mut rng, 1.0);
    let mut adam = Adam::new(AdamConfig { lr: 1e-7, ..AdamConfig::default() }, params.len());
    let loss_cfg = LossConfig::default();
    let mut cache = MlpCache::default();
    let filter = std::env::args().skip(1).find_map(|a| a.parse::<usize>().ok());
    for batch in [32usize, 256, 1024] {
        if filter.is_some_and(|f| f != batch) {
            continue;
        }
        let x: Vec<f32> = (0..batch * OBS).map(|_| rng.random_range(-1.0..1.0)).collect();
        let actions: Vec<u32> = (0..batch).map(|_| rng.random_range(0..ACTIONS as u32)).collect();
        let adv: Vec<f32> = (0..batch).map(|_| rng.random_range(-1.0..1.0)).collect();
        let ret: Vec<f32> = (0..batch).map(|_| rng.random_range(-1.0..1.0)).collect();
        let (mut logits, mut values) = (vec![0.0; batch * ACTIONS], vec![0.0; batch]);
        let (mut dlogits, mut dvalues) = (vec![0.0; batch * ACTIONS], vec![0.0; batch]);
        let mut dy = vec![0.0; batch * (ACTIONS + 1)];
        let mut step = || {
            let y = net.forward(&params.values, &x, batch, &mut cache);
            for (r, row) in y.chunks_exact(ACTIONS + 1).enumerate() {
                logits[r * ACTIONS..(r + 1) * ACTIONS].copy_from_slice(&row[..ACTIONS]);
                values[r] = row[ACTIONS];
            }
            actor_critic_loss(&logits, None, &values, &actions, &adv, &ret, &loss_cfg, &mut dlogits, &mut dvalues);
            for (r, row) in dy.chunks_exact_mut(ACTIONS + 1).enumerate() {
                row[..ACTIONS].copy_from_slice(&dlogits[r * ACTIONS..(r + 1) * ACTIONS]);
                row[ACTIONS] = dvalues[r];
            }
            params.zero_grad();
            net.backward(&params.values, &mut params.grads, &mut cache, &dy, None);
            adam.step(&mut params.values, &params.grads);
        };
        // Warm up, then take the median of 7 timed runs of ~0.3 s each.
        let t0 = Instant::now();
        let mut iters = 0u32;
        while t0.elapsed().as_secs_f64() < 0.3 {
            step();
            iters += 1;
        }
        let mut runs: Vec<f64> = (0..7)
            .map(|_| {
                let t = Instant::now();
                for _ in 0..iters {
                    step();
                }
                t.elapsed().as_secs_f64() / iters as f64
            })
            .collect();
        runs.sort_by(f64::total_cmp);
        println!("batch={batch} us_per_step={:.2}", runs[3] * 1e6);
    }
}
