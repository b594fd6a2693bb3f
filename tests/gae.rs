//! GAE and returns on a hand-computed trajectory.

use ridematch::rl::gae::gae;

#[test]
fn gae_on_a_hand_computed_two_env_trajectory() {
    // 3 steps × 2 envs, step-major. Env 0 runs through; env 1's episode ends after step 0
    // (dones[1·2 + 1] = true: obs at step 1 is a new episode's s_0).
    let rewards = [1.0, 2.0, 0.0, 1.0, -1.0, 3.0];
    let values = [0.5, 1.0, 0.2, 0.4, 0.1, 0.3];
    let dones = [false, false, false, true, false, false];
    let next_value = [2.0, 5.0];
    let next_done = [false, true];
    let (g, l) = (0.9f32, 0.8f32);
    let (adv, ret) = gae(&rewards, &values, &dones, &next_value, &next_done, g, l);
    // Env 0: δ2 = −1 + 0.9·2 − 0.1 = 0.7; δ1 = 0 + 0.9·0.1 − 0.2 = −0.11; δ0 = 1 + 0.9·0.2 − 0.5 = 0.68.
    // A2 = 0.7; A1 = −0.11 + 0.72·0.7 = 0.394; A0 = 0.68 + 0.72·0.394 = 0.96368.
    // Env 1: step 2 is last before a done: δ2 = 3 − 0.3 = 2.7 = A2; δ1 = 1 + 0.9·0.3 − 0.4 = 0.87,
    // A1 = 0.87 + 0.72·2.7 = 2.814; step 0 ends its episode: δ0 = 2 − 1 = 1 = A0.
    let expected = [0.96368, 1.0, 0.394, 2.814, 0.7, 2.7];
    for (i, (a, e)) in adv.iter().zip(expected).enumerate() {
        assert!((a - e).abs() < 1e-5, "A[{i}] = {a}, expected {e}");
        assert!((ret[i] - (e + values[i])).abs() < 1e-5);
    }
}

#[test]
fn with_gamma_one_and_lambda_one_returns_are_undiscounted_sums_to_the_episode_end() {
    let rewards = [1.0, 2.0, 3.0, 4.0];
    let values = [9.0, 9.0, 9.0, 9.0];
    let dones = [false, false, true, false];
    let (_, ret) = gae(&rewards, &values, &dones, &[0.0], &[true], 1.0, 1.0);
    assert_eq!(ret, vec![3.0, 2.0, 7.0, 4.0]);
}
