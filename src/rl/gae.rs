//! Generalised advantage estimation, exactly as CleanRL's `ppo.py` computes it.
//!
//! Arrays are step-major: entry `t * num_envs + e` is step `t` of environment `e`. `dones[t]` says
//! that `obs[t]` is the first observation of a new episode (the previous step ended one), so the
//! value of `obs[t + 1]` is not bootstrapped across an episode end: our episodes end at T for real
//! (a finite horizon, not a time-limit truncation), and V(s_T) = 0.

/// Returns `(advantages, returns)` with `returns = advantages + values`.
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    dones: &[bool],
    next_value: &[f32],
    next_done: &[bool],
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let n = next_value.len();
    assert!(
        n > 0
            && rewards.len().is_multiple_of(n)
            && values.len() == rewards.len()
            && dones.len() == rewards.len()
    );
    let steps = rewards.len() / n;
    let mut adv = vec![0.0f32; rewards.len()];
    for e in 0..n {
        let mut last = 0.0f32;
        for t in (0..steps).rev() {
            let (next_nonterminal, next_v) = if t == steps - 1 {
                (if next_done[e] { 0.0 } else { 1.0 }, next_value[e])
            } else {
                (
                    if dones[(t + 1) * n + e] { 0.0 } else { 1.0 },
                    values[(t + 1) * n + e],
                )
            };
            let i = t * n + e;
            let delta = rewards[i] + gamma * next_v * next_nonterminal - values[i];
            last = delta + gamma * lambda * next_nonterminal * last;
            adv[i] = last;
        }
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}
