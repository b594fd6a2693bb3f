//! Learned timing policies at inference time, in plain Rust (no libtorch needed).
//!
//! A checkpoint is `NAME.safetensors` (the actor and critic weights, named as PyTorch's
//! `nn.Sequential` names them: `actor.0.weight`, `actor.0.bias`, `actor.2.weight`, …, with a
//! `Tanh` between linear layers) plus `NAME.json` ([`CheckpointMeta`]: mode, observation scales,
//! architecture, training progress). Simulation, the ROS nodes and the evaluator all decide with
//! this forward pass, so every execution path makes identical decisions.

use crate::matching::Mode;
use crate::policy::features::{normalise, ObsScales};
use crate::policy::Observation;
use crate::policy::TimingPolicy;
use anyhow::{bail, ensure, Context, Result};
use rand::rngs::Xoshiro256PlusPlus;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The sidecar of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub mode: Mode,
    pub scales: ObsScales,
    pub hidden: usize,
    pub layers: usize,
    pub pbrs: bool,
    pub seed: u64,
    pub episodes: u64,
    pub global_step: u64,
}

/// One dense layer, row-major `out × in`.
#[derive(Debug, Clone)]
struct Dense {
    weight: Vec<f32>,
    bias: Vec<f32>,
    inputs: usize,
}

impl Dense {
    fn forward(&self, x: &[f32], out: &mut Vec<f32>) {
        out.clear();
        for (row, b) in self.weight.chunks_exact(self.inputs).zip(&self.bias) {
            out.push(row.iter().zip(x).map(|(w, v)| w * v).sum::<f32>() + b);
        }
    }
}

/// The actor network of a checkpoint.
#[derive(Debug, Clone)]
pub struct ActorNet {
    layers: Vec<Dense>,
    pub meta: CheckpointMeta,
}

/// `a.safetensors` → `a.json`.
pub fn meta_path(weights: &Path) -> PathBuf {
    weights.with_extension("json")
}

impl ActorNet {
    /// Loads `path` (`.safetensors`; the `.json` beside it is required).
    pub fn load(path: &Path) -> Result<Self> {
        let meta_file = meta_path(path);
        let meta: CheckpointMeta = serde_json::from_str(
            &std::fs::read_to_string(&meta_file)
                .with_context(|| format!("cannot read {}", meta_file.display()))?,
        )
        .with_context(|| format!("{} is not a checkpoint description", meta_file.display()))?;
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        let st = safetensors::SafeTensors::deserialize(&bytes)
            .with_context(|| format!("{} is not a safetensors file", path.display()))?;
        let mut layers = Vec::new();
        let mut inputs = meta.scales.dim();
        for k in 0..=meta.layers {
            let idx = 2 * k;
            let get = |what: &str| -> Result<(Vec<usize>, Vec<f32>)> {
                let name = format!("actor.{idx}.{what}");
                let t = st
                    .tensor(&name)
                    .with_context(|| format!("{}: no tensor {name}", path.display()))?;
                ensure!(t.dtype() == safetensors::Dtype::F32, "{name}: expected f32");
                let data = t
                    .data()
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect();
                Ok((t.shape().to_vec(), data))
            };
            let (wshape, weight) = get("weight")?;
            let (bshape, bias) = get("bias")?;
            let outputs = if k == meta.layers { 2 } else { meta.hidden };
            ensure!(
                wshape == [outputs, inputs] && bshape == [outputs],
                "actor.{idx}: shape {wshape:?} does not fit the architecture"
            );
            ensure!(
                weight.iter().chain(&bias).all(|v| v.is_finite()),
                "actor.{idx}: non-finite weights"
            );
            layers.push(Dense {
                weight,
                bias,
                inputs,
            });
            inputs = outputs;
        }
        Ok(ActorNet { layers, meta })
    }

    /// Action logits [skip, match] of a normalised observation (length `meta.scales.dim()`).
    pub fn logits(&self, x: &[f32]) -> [f32; 2] {
        let (mut a, mut b) = (x.to_vec(), Vec::with_capacity(self.meta.hidden));
        let last = self.layers.len() - 1;
        for (k, layer) in self.layers.iter().enumerate() {
            layer.forward(&a, &mut b);
            if k < last {
                b.iter_mut().for_each(|v| *v = v.tanh());
            }
            std::mem::swap(&mut a, &mut b);
        }
        [a[0], a[1]]
    }

    /// P(match) under the policy.
    pub fn match_probability(&self, obs: &Observation) -> f64 {
        let [l0, l1] = self.logits(&normalise(obs, &self.meta.scales));
        1.0 / (1.0 + ((l0 - l1) as f64).exp())
    }
}

/// One dense layer of an actor to write: row-major `out × in` weights and `out` biases.
pub struct DenseLayer {
    pub outputs: usize,
    pub inputs: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

/// Writes an actor trained elsewhere (e.g. by Stable-Baselines3 from Python) as a checkpoint that
/// `ppo:<path>` loads: `path` (`.safetensors`, tensors `actor.0`, `actor.2`, … as
/// [`ActorNet::load`] reads them) and its `.json` `meta`. `layers` are the hidden layers (tanh
/// after each) and the output layer of two logits [skip, match]. The written checkpoint is loaded
/// back and checked before this returns.
pub fn write_actor(path: &Path, layers: &[DenseLayer], meta: &CheckpointMeta) -> Result<ActorNet> {
    ensure!(
        layers.len() == meta.layers + 1,
        "{} layers for an actor of {} hidden layers and an output layer",
        layers.len(),
        meta.layers
    );
    for (k, l) in layers.iter().enumerate() {
        ensure!(
            l.weight.len() == l.outputs * l.inputs && l.bias.len() == l.outputs,
            "layer {k}: {} weights and {} biases for {} × {}",
            l.weight.len(),
            l.bias.len(),
            l.outputs,
            l.inputs
        );
    }
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = layers
        .iter()
        .enumerate()
        .flat_map(|(k, l)| {
            let le = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
            [
                (
                    format!("actor.{}.weight", 2 * k),
                    vec![l.outputs, l.inputs],
                    le(&l.weight),
                ),
                (
                    format!("actor.{}.bias", 2 * k),
                    vec![l.outputs],
                    le(&l.bias),
                ),
            ]
        })
        .collect();
    let views = bytes
        .iter()
        .map(|(name, shape, data)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), data)
                .map(|v| (name.clone(), v))
        })
        .collect::<Result<Vec<_>, _>>()?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    safetensors::serialize_to_file(views, None, path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    std::fs::write(meta_path(path), serde_json::to_string_pretty(meta)? + "\n")
        .with_context(|| format!("cannot write {}", meta_path(path).display()))?;
    ActorNet::load(path).context("the written checkpoint does not load back")
}

/// `ppo:<checkpoint>` as a timing policy: greedy (argmax) unless sampling.
pub struct LearnedPolicy {
    pub net: Arc<ActorNet>,
    pub name: String,
    pub sample: bool,
    rng: Xoshiro256PlusPlus,
}

impl LearnedPolicy {
    pub fn new(net: Arc<ActorNet>, name: String, sample: bool) -> Self {
        LearnedPolicy {
            net,
            name,
            sample,
            rng: Xoshiro256PlusPlus::seed_from_u64(0),
        }
    }
}

impl TimingPolicy for LearnedPolicy {
    fn name(&self) -> String {
        self.name.clone()
    }
    fn reset(&mut self, seed: u64) {
        self.rng = Xoshiro256PlusPlus::seed_from_u64(seed ^ 0x5050_4f5f_5341_4d50);
    }
    fn wants_preview(&self) -> bool {
        self.net.meta.scales.features.needs_preview()
    }
    fn decide(&mut self, obs: &Observation) -> bool {
        debug_assert!(
            obs.preview.is_some() || !self.wants_preview(),
            "an extended-observation policy decided without the preview"
        );
        let p = self.net.match_probability(obs);
        if self.sample {
            self.rng.random_bool(p.clamp(0.0, 1.0))
        } else {
            p > 0.5
        }
    }
}

/// Checks a checkpoint was trained for `mode`.
pub fn ensure_mode(net: &ActorNet, mode: Mode, path: &Path) -> Result<()> {
    if net.meta.mode != mode {
        bail!(
            "{} was trained for {} but the run is {}",
            path.display(),
            net.meta.mode.as_str(),
            mode.as_str()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::features::Features;

    fn meta(layers: usize) -> CheckpointMeta {
        CheckpointMeta {
            mode: Mode::Hailing,
            scales: ObsScales {
                hide_time: false,
                features: Features::Paper,
                duration_s: 600.0,
                interval_s: 60.0,
                count: 10.0,
                wait_s: 300.0,
            },
            hidden: 2,
            layers,
            pbrs: true,
            seed: 0,
            episodes: 0,
            global_step: 0,
        }
    }

    #[test]
    fn an_actor_written_from_elsewhere_loads_and_computes_what_it_was_given() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/actor.safetensors");
        // 6 inputs → 2 hidden (tanh) → 2 logits; the match logit is the sum of both hidden units.
        let hidden = DenseLayer {
            outputs: 2,
            inputs: 6,
            weight: vec![1., 0., 0., 0., 0., 0., 0., 1., 0., 0., 0., 0.],
            bias: vec![0., 0.],
        };
        let out = DenseLayer {
            outputs: 2,
            inputs: 2,
            weight: vec![0., 0., 1., 1.],
            bias: vec![0.1, 0.],
        };
        let net = write_actor(&path, &[hidden, out], &meta(1)).unwrap();
        let x = [0.5f32, 0.25, 0., 0., 0., 0.];
        let [skip, go] = net.logits(&x);
        assert_eq!(skip, 0.1);
        assert!((go - (0.5f32.tanh() + 0.25f32.tanh())).abs() < 1e-6);
        assert_eq!(ActorNet::load(&path).unwrap().meta, meta(1));
        // A layer that does not fit is refused before anything is written.
        let bad = DenseLayer {
            outputs: 2,
            inputs: 6,
            weight: vec![0.; 5],
            bias: vec![0.; 2],
        };
        let err = write_actor(&dir.path().join("bad.safetensors"), &[bad], &meta(0)).unwrap_err();
        assert!(format!("{err:#}").contains("5 weights"), "{err:#}");
    }
}
