//! PPO on tch: the clipped objective's value and gradient on a fixed example, Adam and gradient
//! clipping against their formulas, and a smoke training run (finite losses, loadable checkpoint
//! whose pure-Rust forward equals libtorch's, exact resume).
#![cfg(feature = "rl")]

mod common;

use ridematch::policy::learned::ActorNet;
use ridematch::rl::ppo::{logprob_entropy, ppo_losses, Adam};
use ridematch::rl::ppo_config::PpoConfig;
use tch::{Kind, Tensor};

fn defaults() -> PpoConfig {
    PpoConfig::default()
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-6
}

#[test]
fn defaults_are_the_papers() {
    let a = defaults();
    assert_eq!(
        (a.seed, a.total_timesteps, a.num_envs, a.num_steps),
        (10, 2_880_000, 4, 120)
    );
    assert_eq!(
        (a.learning_rate, a.gamma, a.gae_lambda, a.clip_coef),
        (2.5e-4, 1.0, 0.95, 0.2)
    );
    assert_eq!(
        (
            a.num_minibatches,
            a.update_epochs,
            a.ent_coef,
            a.vf_coef,
            a.max_grad_norm
        ),
        (8, 4, 0.01, 0.5, 1.0)
    );
    assert!(a.anneal_lr && a.norm_adv && a.clip_vloss && a.target_kl.is_none());
    assert_eq!(
        (
            a.hidden,
            a.layers,
            a.batch_size(),
            a.minibatch_size(),
            a.num_iterations()
        ),
        (64, 3, 480, 60, 6000)
    );
}

#[test]
fn clipped_objective_value_and_gradient_on_a_fixed_example() {
    let mut a = defaults();
    a.norm_adv = false;
    let newlogprob = Tensor::from_slice(&[1.1f32.ln() + 0.5f32.ln(), 0.6f32.ln() + 0.5f32.ln()])
        .set_requires_grad(true);
    let oldlogprob = Tensor::from_slice(&[0.5f32.ln(), 0.5f32.ln()]);
    let adv = Tensor::from_slice(&[1.0f32, -1.0]);
    let newvalue = Tensor::from_slice(&[2.0f32, 0.0]).set_requires_grad(true);
    let oldvalue = Tensor::from_slice(&[1.0f32, 0.0]);
    let returns = Tensor::from_slice(&[3.0f32, 1.0]);
    let entropy = Tensor::from_slice(&[0.5f32, 0.7]);
    let l = ppo_losses(
        &newlogprob,
        &oldlogprob,
        &adv,
        &newvalue,
        &oldvalue,
        &returns,
        &entropy,
        &a,
    );
    // ratio = [1.1, 0.6]. Sample 0 inside the clip range: −A·r = −1.1. Sample 1: r < 0.8 with
    // A < 0, clipped: max(0.6, 0.8) = 0.8. pg = (−1.1 + 0.8)/2 = −0.15.
    assert!(close(l.pg_loss, -0.15), "{}", l.pg_loss);
    // Values: sample 0 clipped to 1.2: max((2−3)², (1.2−3)²) = 3.24; sample 1: 1. v = ½·mean = 1.06.
    assert!(close(l.v_loss, 1.06), "{}", l.v_loss);
    assert!(close(l.entropy, 0.6));
    assert!(close(
        l.loss.double_value(&[]),
        -0.15 - 0.01 * 0.6 + 0.5 * 1.06
    ));
    let kl = ((0.1 - 1.1f64.ln()) + (-0.4 - 0.6f64.ln())) / 2.0;
    assert!((l.approx_kl - kl).abs() < 1e-5 && close(l.clipfrac, 0.5));
    l.loss.backward();
    // d pg/d logp: sample 0 −A·r/2 = −0.55; sample 1 clipped → 0.
    let g: Vec<f32> = Vec::try_from(newlogprob.grad()).unwrap();
    assert!(
        close(g[0] as f64, -0.55) && close(g[1] as f64, 0.0),
        "{g:?}"
    );
    // d (vf · v)/d value: sample 0 the clipped branch wins (no gradient); sample 1: both branches
    // equal with gradient 2(0 − 1) = −2, so vf 0.5 · ½ · mean(…)/2 gives 0.5 · 0.5 · (−2)/2 = −0.25.
    let g: Vec<f32> = Vec::try_from(newvalue.grad()).unwrap();
    assert!(
        close(g[0] as f64, 0.0) && close(g[1] as f64, -0.25),
        "{g:?}"
    );
}

#[test]
fn categorical_log_probability_and_entropy() {
    let logits = Tensor::from_slice(&[0.0f32, 0.0, 2.0, 0.0]).view([2, 2]);
    let (lp, ent) = logprob_entropy(&logits, &Tensor::from_slice(&[1i64, 0]));
    let lp: Vec<f32> = Vec::try_from(lp).unwrap();
    let ent: Vec<f32> = Vec::try_from(ent).unwrap();
    let p = 1.0 / (1.0 + (-2.0f64).exp());
    assert!(close(lp[0] as f64, 0.5f64.ln()) && close(lp[1] as f64, p.ln()));
    assert!(
        close(ent[0] as f64, 2f64.ln())
            && close(ent[1] as f64, -(p * p.ln() + (1.0 - p) * (1.0 - p).ln()))
    );
}

#[test]
fn adam_and_gradient_clipping_follow_their_formulas() {
    let p = Tensor::from_slice(&[1.0f32]).set_requires_grad(true);
    let q = Tensor::from_slice(&[0.0f32, 0.0]).set_requires_grad(true);
    let mut adam = Adam::new(
        vec![
            ("p".into(), p.shallow_clone()),
            ("q".into(), q.shallow_clone()),
        ],
        1e-5,
    );
    adam.zero_grad();
    // loss = 2p + 3q0 + 4q1 ⇒ grads (2; 3, 4), global norm √29.
    let loss = &p * 2.0 + (&q * Tensor::from_slice(&[3.0f32, 4.0])).sum(Kind::Float);
    loss.backward();
    let norm = adam.clip_grad_norm(1.0);
    assert!(close(norm, 29f64.sqrt()));
    let gq: Vec<f32> = Vec::try_from(q.grad()).unwrap();
    assert!(
        close(gq[0] as f64, 3.0 / 29f64.sqrt()) && (gq[1] as f64 - 4.0 / 29f64.sqrt()).abs() < 1e-6
    );
    adam.step(0.1);
    // First Adam step moves every parameter by lr · g/(|g| + eps) ≈ lr against its gradient.
    let pv = p.double_value(&[0]);
    assert!(
        (pv - (1.0 - 0.1 / (1.0 + 1e-5 * 29f64.sqrt() / 2.0))).abs() < 1e-6,
        "{pv}"
    );
    assert!((q.double_value(&[1]) + 0.1).abs() < 1e-5);
}

fn train(out: &std::path::Path, extra: &[&str]) -> String {
    let mut args = vec!["train", "--mode", "hailing", "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    for (flag, default) in [("--total-timesteps", "9600")] {
        if !extra.contains(&flag) {
            args.extend_from_slice(&[flag, default]);
        }
    }
    let o = std::process::Command::new(common::ridematch_bin())
        .args(&args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "{stderr}");
    stderr
}

#[test]
fn training_warns_when_returns_are_too_large_for_the_critic() {
    let dir = tempfile::tempdir().unwrap();
    // Raw rewards (the paper's scale, no normalisation): episode returns ≈ −2·10⁵ saturate the
    // tanh critic.
    let raw = train(
        &dir.path().join("raw"),
        &["--total-timesteps", "2880", "--norm-reward", "false"],
    );
    assert!(
        raw.contains("warning: scaled episode returns are ≈ -"),
        "{raw}"
    );
    assert!(raw.contains("Try --reward-scale"), "{raw}");
    let scaled = train(
        &dir.path().join("scaled"),
        &[
            "--total-timesteps",
            "2880",
            "--norm-reward",
            "false",
            "--reward-scale",
            "1e-5",
        ],
    );
    assert!(!scaled.contains("warning"), "{scaled}");
    // Normalised rewards (the default) need no scale.
    let normalised = train(
        &dir.path().join("normalised"),
        &["--total-timesteps", "2880"],
    );
    assert!(!normalised.contains("warning"), "{normalised}");
    let updates = std::fs::read_to_string(dir.path().join("normalised/updates.csv")).unwrap();
    let divisor: f64 = updates
        .lines()
        .last()
        .unwrap()
        .rsplit(',')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert!(divisor > 100.0, "the return's spread is ≫ 1: {divisor}");
}

#[test]
fn smoke_training_produces_finite_losses_and_loadable_checkpoints_and_resumes_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let straight = dir.path().join("straight");
    train(&straight, &[]);
    let updates = std::fs::read_to_string(straight.join("updates.csv")).unwrap();
    let rows: Vec<&str> = updates.lines().skip(1).collect();
    assert_eq!(rows.len(), 20, "9,600 steps = 20 updates of 480");
    for row in &rows {
        for field in row.split(',').take(10) {
            assert!(
                field.parse::<f64>().unwrap().is_finite(),
                "non-finite value in {row}"
            );
        }
    }
    let episodes = std::fs::read_to_string(straight.join("episodes.csv")).unwrap();
    assert_eq!(episodes.lines().count() - 1, 16, "16 episodes of 600 steps");
    let final_ckpt = straight.join("checkpoints/final.safetensors");
    let net = ActorNet::load(&final_ckpt).unwrap();
    assert_eq!((net.meta.episodes, net.meta.global_step), (16, 9600));

    // The pure-Rust forward pass equals libtorch's on the same weights.
    let vs = tch::nn::VarStore::new(tch::Device::Cpu);
    let tensors = Tensor::read_safetensors(&final_ckpt).unwrap();
    let weight = |name: &str| {
        tensors
            .iter()
            .find(|(n, _)| n == name)
            .unwrap()
            .1
            .shallow_clone()
    };
    let x = [0.3f32, 0.5, 1.2, 0.1, 0.4, 0.8];
    let mut h = Tensor::from_slice(&x).view([1, x.len() as i64]);
    for k in 0..=3 {
        h = h.matmul(&weight(&format!("actor.{}.weight", 2 * k)).tr())
            + weight(&format!("actor.{}.bias", 2 * k));
        if k < 3 {
            h = h.tanh();
        }
    }
    drop(vs);
    let torch: Vec<f32> = Vec::try_from(h.flatten(0, -1)).unwrap();
    let ours = net.logits(&x);
    assert!(
        (torch[0] - ours[0]).abs() < 1e-5 && (torch[1] - ours[1]).abs() < 1e-5,
        "{torch:?} vs {ours:?}"
    );

    // … and equals PyTorch's, loading the checkpoint as docs/TRAINING.md shows (when the venv exists).
    let python = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    if python.exists() {
        let script = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/python/load_checkpoint.py"
        );
        let mut cmd = std::process::Command::new(&python);
        cmd.arg(script)
            .arg(&final_ckpt)
            .args(x.iter().map(|v| v.to_string()));
        let o = cmd.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let py: Vec<f32> = serde_json::from_slice(&o.stdout).unwrap();
        assert!(
            (py[0] - ours[0]).abs() < 1e-5 && (py[1] - ours[1]).abs() < 1e-5,
            "PyTorch {py:?} vs {ours:?}"
        );
    }

    // Interrupted after 7 updates (840 steps per env: in the middle of each env's second
    // episode), then resumed: the environments replay their running episodes, and the run ends
    // with the same weights and logs as the straight one.
    let resumed = dir.path().join("resumed");
    train(&resumed, &["--stop-after-updates", "7"]);
    // A session killed after its last resume state leaves rows the resume must drop.
    for log in ["updates.csv", "episodes.csv"] {
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(resumed.join(log))
            .unwrap();
        writeln!(f, "a row written after the resume state").unwrap();
    }
    assert!(!resumed.join("checkpoints/final.safetensors").exists());
    train(&resumed, &[]);
    assert_eq!(
        std::fs::read(resumed.join("checkpoints/final.safetensors")).unwrap(),
        std::fs::read(&final_ckpt).unwrap(),
        "resumed run differs from the straight run"
    );
    assert_eq!(
        std::fs::read_to_string(resumed.join("episodes.csv")).unwrap(),
        episodes
    );

    // The checkpoint is a timing policy for simulate.
    let spec = format!("ppo:{}", final_ckpt.display());
    let o = std::process::Command::new(common::ridematch_bin())
        .args([
            "simulate",
            "--policy",
            &spec,
            "--policy",
            "fixed:15",
            "--episodes",
            "2",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("ppo:straight/final"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    let o = std::process::Command::new(common::ridematch_bin())
        .args(["simulate", "--mode", "pooling", "--policy", &spec])
        .output()
        .unwrap();
    assert!(
        !o.status.success() && String::from_utf8_lossy(&o.stderr).contains("trained for hailing")
    );
}

#[test]
fn extended_observation_trains_and_its_checkpoint_decides_in_simulate() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("extended");
    train(
        &run,
        &[
            "--features",
            "extended",
            "--total-timesteps",
            "1920",
            "--pbrs",
            "off",
        ],
    );
    let ckpt = run.join("checkpoints/final.safetensors");
    let net = ActorNet::load(&ckpt).unwrap();
    assert_eq!(net.meta.scales.dim(), 13);
    let x: Vec<f32> = (0..13).map(|i| 0.1 * i as f32 - 0.4).collect();
    let ours = net.logits(&x);
    assert!(ours.iter().all(|v| v.is_finite()));
    // PyTorch reads the 13-input actor too (docs/TRAINING.md's snippet).
    let python = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    if python.exists() {
        let o = std::process::Command::new(&python)
            .arg(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/tests/python/load_checkpoint.py"
            ))
            .arg(&ckpt)
            .args(x.iter().map(|v| v.to_string()))
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let py: Vec<f32> = serde_json::from_slice(&o.stdout).unwrap();
        assert!(
            (py[0] - ours[0]).abs() < 1e-5 && (py[1] - ours[1]).abs() < 1e-5,
            "PyTorch {py:?} vs {ours:?}"
        );
    }
    let o = std::process::Command::new(common::ridematch_bin())
        .args([
            "simulate",
            "--policy",
            &format!("ppo:{}", ckpt.display()),
            "--episodes",
            "1",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `results` end to end on two tiny day runs (two seeds of one configuration): validation,
/// held-out table, paired Δ, per-run and across-seed tables, learning speed, the paired plot.
#[test]
fn results_chooses_on_validation_and_reports_on_evaluation_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let runs = dir.path().join("runs");
    for seed in ["1", "2"] {
        train(
            &runs.join(format!("hailing-ext-pbrs-s{seed}")),
            &[
                "--scenario",
                "day",
                "--duration",
                "60",
                "--warmup",
                "60",
                "--features",
                "extended",
                "--seed",
                seed,
                "--total-timesteps",
                "1920",
            ],
        );
    }
    let out = dir.path().join("docs");
    // A data directory of our own (the city links to the real one), so that --ship writes there.
    let data = dir.path().join("data");
    std::fs::create_dir_all(data.join("policies")).unwrap();
    let real = common::data_dir();
    for e in std::fs::read_dir(&real).unwrap().flatten() {
        if e.file_name() != "policies" {
            std::os::unix::fs::symlink(e.path(), data.join(e.file_name())).unwrap();
        }
    }
    for e in std::fs::read_dir(real.join("policies")).unwrap().flatten() {
        if e.file_name().to_string_lossy().starts_with("rule-") {
            std::fs::copy(e.path(), data.join("policies").join(e.file_name())).unwrap();
        }
    }
    let o = std::process::Command::new(common::ridematch_bin())
        .args([
            "results",
            "--runs",
            runs.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .args(["--data", data.to_str().unwrap(), "--ship"])
        .args([
            "--episodes",
            "4",
            "--validation-episodes",
            "3",
            "--spread-episodes",
            "2",
        ])
        // Barely trained policies: screen out only the absurd.
        .args(["--screen-factor", "20"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let md = std::fs::read_to_string(out.join("RESULTS.md")).unwrap();
    for needle in [
        "## Ride-hailing on `day`",
        "Best fixed interval on validation:",
        "### Every run (chosen checkpoint; first 2 evaluation episodes)",
        "`hailing-ext-pbrs-s1`",
        "`hailing-ext-pbrs-s2`",
        "| `hailing-ext-pbrs` | 2 |",
        "### Learning speed",
        "No headroom report at",
    ] {
        assert!(md.contains(needle), "missing {needle:?} in\n{md}");
    }
    assert!(
        md.contains("Chosen on validation: configuration `hailing-ext-pbrs`"),
        "{md}"
    );
    assert!(
        md.contains("| chosen PPO − baseline | Δ (s) | verdict |"),
        "{md}"
    );
    // The chosen checkpoint is now the shipped hailing policy of that data directory.
    assert!(
        md.contains("Shipped as `data/policies/ppo-hailing.safetensors`"),
        "{md}"
    );
    let shipped = ActorNet::load(&data.join("policies/ppo-hailing.safetensors")).unwrap();
    assert_eq!(shipped.meta.scales.dim(), 13);
    let svg = std::fs::read_to_string(out.join("training-hailing.svg")).unwrap();
    assert!(svg.contains("hailing-ext-pbrs-s2 (PBRS on, extended observation)"));
}
