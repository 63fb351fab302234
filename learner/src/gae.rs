//! Generalised advantage estimation (Schulman et al. 2016).

/// Advantages and value targets of one episode.
///
/// `values[t]` is V(s_t) for every step; `bootstrap` is V of the state after the last step
/// (0 when the episode truly terminated, V(s_T) when it was cut by the time limit).
/// δ_t = r_t + γ V_{t+1} − V_t, A_t = δ_t + γλ A_{t+1}; returns are A_t + V_t.
pub fn gae(
    rewards: &[f64],
    values: &[f64],
    bootstrap: f64,
    gamma: f64,
    lambda: f64,
) -> (Vec<f64>, Vec<f64>) {
    let n = rewards.len();
    assert_eq!(values.len(), n, "one value per reward");
    let mut adv = vec![0.0; n];
    let mut next_value = bootstrap;
    let mut running = 0.0;
    for t in (0..n).rev() {
        let delta = rewards[t] + gamma * next_value - values[t];
        running = delta + gamma * lambda * running;
        adv[t] = running;
        next_value = values[t];
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

/// Standardises in place to zero mean and unit variance (no-op on constant input).
pub fn standardise(x: &mut [f64]) {
    let n = x.len();
    if n < 2 {
        return;
    }
    let mean = x.iter().sum::<f64>() / n as f64;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n as f64;
    let std = var.sqrt();
    for v in x.iter_mut() {
        *v = if std > 1e-12 {
            (*v - mean) / std
        } else {
            *v - mean
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_three_steps() {
        // γ = 0.5, λ = 0.5, r = [1, 0, 2], V = [0.5, 1, 0], terminal.
        // δ2 = 2 − 0 = 2; δ1 = 0 + 0.5·0 − 1 = −1; δ0 = 1 + 0.5·1 − 0.5 = 1.
        // A2 = 2; A1 = −1 + 0.25·2 = −0.5; A0 = 1 + 0.25·(−0.5) = 0.875.
        let (a, r) = gae(&[1.0, 0.0, 2.0], &[0.5, 1.0, 0.0], 0.0, 0.5, 0.5);
        let want = [0.875, -0.5, 2.0];
        for i in 0..3 {
            assert!((a[i] - want[i]).abs() < 1e-12, "{a:?}");
        }
        assert!(
            (r[0] - 1.375).abs() < 1e-12
                && (r[1] - 0.5).abs() < 1e-12
                && (r[2] - 2.0).abs() < 1e-12
        );
    }

    #[test]
    fn lambda_one_gives_discounted_returns_and_bootstrap_counts() {
        let rewards = [1.0, 1.0, 1.0];
        let (_, ret) = gae(&rewards, &[0.0; 3], 10.0, 0.9, 1.0);
        let expected0 = 1.0 + 0.9 + 0.81 + 0.729 * 10.0;
        assert!((ret[0] - expected0).abs() < 1e-12, "{ret:?}");
    }

    #[test]
    fn lambda_zero_is_one_step_td() {
        let (a, _) = gae(&[1.0, 2.0], &[3.0, 4.0], 5.0, 0.9, 0.0);
        assert!((a[0] - (1.0 + 0.9 * 4.0 - 3.0)).abs() < 1e-12);
        assert!((a[1] - (2.0 + 0.9 * 5.0 - 4.0)).abs() < 1e-12);
    }

    #[test]
    fn standardise_moments() {
        let mut x = vec![1.0, 2.0, 3.0, 4.0];
        standardise(&mut x);
        let mean: f64 = x.iter().sum::<f64>() / 4.0;
        let var: f64 = x.iter().map(|v| v * v).sum::<f64>() / 4.0;
        assert!(mean.abs() < 1e-12 && (var - 1.0).abs() < 1e-12);
        let mut c = vec![2.0; 3];
        standardise(&mut c);
        assert!(c.iter().all(|v| *v == 0.0));
    }
}
