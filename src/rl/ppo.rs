//! PPO on libtorch, following CleanRL's `ppo.py` line by line (discrete actions), with the
//! paper's Appendix A defaults. Every hyperparameter, its default and its meaning are in [`super::ppo_config`].
//!
//! Differences from `ppo.py`, each for a reason:
//! * 3 hidden layers of 64 (the paper) instead of 2;
//! * Adam is written out here (same update as `torch.optim.Adam`, eps 1e-5) so that its moments
//!   are saved with a run and an interrupted run resumes exactly;
//! * actions and minibatch permutations are drawn from our own seeded RNG (saved on resume too);
//! * environments are the world of this crate, stepped in parallel ([`super::vec_env`]).

use super::env::RewardConfig;
use super::gae::gae;
use super::normalize::RewardNormalizer;
use super::ppo_config::PpoConfig;
use super::vec_env::{EnvPosition, FinishedEpisode, VecEnv};
use crate::policy::features::{Features, ObsScales};
use crate::policy::learned::CheckpointMeta;
use crate::sim::scenario::Setup;
use anyhow::{ensure, Context, Result};
use rand::rngs::Xoshiro256PlusPlus;
use rand::seq::SliceRandom;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;
use tch::{nn, nn::Module, Kind, Tensor};

/// `nn.Sequential(Linear, Tanh, …, Linear)` with CleanRL's orthogonal initialisation:
/// hidden layers gain √2, output layer gain `out_gain`, zero biases.
fn mlp(
    p: nn::Path,
    inputs: i64,
    hidden: i64,
    layers: usize,
    outputs: i64,
    out_gain: f64,
) -> nn::Sequential {
    let init = |gain: f64| nn::LinearConfig {
        ws_init: nn::Init::Orthogonal { gain },
        bs_init: Some(nn::Init::Const(0.0)),
        bias: true,
    };
    let mut seq = nn::seq();
    let mut inputs = inputs;
    for k in 0..layers {
        seq = seq
            .add(nn::linear(
                &p / (2 * k).to_string(),
                inputs,
                hidden,
                init(2f64.sqrt()),
            ))
            .add_fn(|x| x.tanh());
        inputs = hidden;
    }
    seq.add(nn::linear(
        &p / (2 * layers).to_string(),
        inputs,
        outputs,
        init(out_gain),
    ))
}

/// Separate actor and critic, as CleanRL's `Agent`.
pub struct Agent {
    pub vs: nn::VarStore,
    actor: nn::Sequential,
    critic: nn::Sequential,
}

impl Agent {
    /// Actor and critic over observations of length `obs_dim`.
    pub fn new(obs_dim: usize, hidden: usize, layers: usize) -> Self {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let (d, h) = (obs_dim as i64, hidden as i64);
        let actor = mlp(vs.root() / "actor", d, h, layers, 2, 0.01);
        let critic = mlp(vs.root() / "critic", d, h, layers, 1, 1.0);
        Agent { vs, actor, critic }
    }
    pub fn logits(&self, obs: &Tensor) -> Tensor {
        self.actor.forward(obs)
    }
    pub fn value(&self, obs: &Tensor) -> Tensor {
        self.critic.forward(obs).squeeze_dim(-1)
    }
    /// Parameters in name order (deterministic for Adam state and saving).
    pub fn parameters(&self) -> Vec<(String, Tensor)> {
        let mut v: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }
}

/// Log-probabilities and entropy of a categorical over `logits` for the taken `actions`.
pub fn logprob_entropy(logits: &Tensor, actions: &Tensor) -> (Tensor, Tensor) {
    let logp = logits.log_softmax(-1, Kind::Float);
    let taken = logp
        .gather(-1, &actions.unsqueeze(-1), false)
        .squeeze_dim(-1);
    let entropy = -(logp.exp() * &logp).sum_dim_intlist([-1i64].as_slice(), false, Kind::Float);
    (taken, entropy)
}

/// The losses of one minibatch, as in `ppo.py`.
pub struct Losses {
    pub loss: Tensor,
    pub pg_loss: f64,
    pub v_loss: f64,
    pub entropy: f64,
    pub old_approx_kl: f64,
    pub approx_kl: f64,
    pub clipfrac: f64,
}

/// Clipped surrogate + (clipped) value loss − entropy bonus.
#[allow(clippy::too_many_arguments)]
pub fn ppo_losses(
    newlogprob: &Tensor,
    oldlogprob: &Tensor,
    advantages: &Tensor,
    newvalue: &Tensor,
    oldvalue: &Tensor,
    returns: &Tensor,
    entropy: &Tensor,
    a: &PpoConfig,
) -> Losses {
    let logratio = newlogprob - oldlogprob;
    let ratio = logratio.exp();
    let (old_approx_kl, approx_kl, clipfrac) = tch::no_grad(|| {
        let old_kl = (-&logratio).mean(Kind::Float).double_value(&[]);
        let kl = ((&ratio - 1.0) - &logratio)
            .mean(Kind::Float)
            .double_value(&[]);
        let cf = (&ratio - 1.0)
            .abs()
            .gt(a.clip_coef)
            .to_kind(Kind::Float)
            .mean(Kind::Float)
            .double_value(&[]);
        (old_kl, kl, cf)
    });
    let adv = if a.norm_adv {
        (advantages - advantages.mean(Kind::Float)) / (advantages.std(true) + 1e-8)
    } else {
        advantages.shallow_clone()
    };
    let pg1 = -&adv * &ratio;
    let pg2 = -&adv * ratio.clamp(1.0 - a.clip_coef, 1.0 + a.clip_coef);
    let pg_loss = pg1.maximum(&pg2).mean(Kind::Float);
    let v_loss = if a.clip_vloss {
        let unclipped = (newvalue - returns).square();
        let clipped = oldvalue + (newvalue - oldvalue).clamp(-a.clip_coef, a.clip_coef);
        let clipped = (clipped - returns).square();
        unclipped.maximum(&clipped).mean(Kind::Float) * 0.5
    } else {
        (newvalue - returns).square().mean(Kind::Float) * 0.5
    };
    let entropy_loss = entropy.mean(Kind::Float);
    let loss = &pg_loss - &entropy_loss * a.ent_coef + &v_loss * a.vf_coef;
    Losses {
        pg_loss: pg_loss.double_value(&[]),
        v_loss: v_loss.double_value(&[]),
        entropy: entropy_loss.double_value(&[]),
        loss,
        old_approx_kl,
        approx_kl,
        clipfrac,
    }
}

/// `torch.optim.Adam` (no weight decay, no amsgrad) written out so its state can be saved.
pub struct Adam {
    params: Vec<(String, Tensor)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    pub step: i64,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

impl Adam {
    pub fn new(params: Vec<(String, Tensor)>, eps: f64) -> Self {
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect();
        Adam {
            params,
            m,
            v,
            step: 0,
            beta1: 0.9,
            beta2: 0.999,
            eps,
        }
    }

    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    /// `nn.utils.clip_grad_norm_` over all parameters; returns the norm before clipping.
    pub fn clip_grad_norm(&mut self, max_norm: f64) -> f64 {
        tch::no_grad(|| {
            let grads: Vec<Tensor> = self
                .params
                .iter()
                .map(|(_, p)| p.grad())
                .filter(|g| g.defined())
                .collect();
            let total = grads
                .iter()
                .map(|g| g.square().sum(Kind::Float).double_value(&[]))
                .sum::<f64>()
                .sqrt();
            let coef = max_norm / (total + 1e-6);
            if coef < 1.0 {
                for mut g in grads {
                    let _ = g.g_mul_scalar_(coef);
                }
            }
            total
        })
    }

    pub fn step(&mut self, lr: f64) {
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        tch::no_grad(|| {
            for (k, (_, p)) in self.params.iter_mut().enumerate() {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = self.m[k]
                    .g_mul_scalar_(self.beta1)
                    .g_add_(&(&g * (1.0 - self.beta1)));
                let _ = self.v[k]
                    .g_mul_scalar_(self.beta2)
                    .g_add_(&(g.square() * (1.0 - self.beta2)));
                let denom = self.v[k].sqrt() / bc2.sqrt() + self.eps;
                let update = &self.m[k] / denom * (lr / bc1);
                let _ = p.g_sub_(&update);
            }
        });
    }

    fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (k, (name, _)) in self.params.iter().enumerate() {
            out.push((format!("adam.m.{name}"), self.m[k].shallow_clone()));
            out.push((format!("adam.v.{name}"), self.v[k].shallow_clone()));
        }
        out
    }
}

/// Options of `ridematch train` besides the PPO hyperparameters.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainOptions {
    pub out: PathBuf,
    pub reward: RewardConfig,
    /// Save checkpoints after these many finished episodes (plus the final one).
    pub checkpoint_episodes: Vec<u64>,
    /// Stop after this many updates (a time-boxed session); rerunning the same command resumes
    /// from the last point where every environment was at an episode start.
    #[serde(skip)]
    pub stop_after_updates: Option<u64>,
    /// Hide T_t from the policy (see [`crate::policy::features::ObsScales::hide_time`]).
    #[serde(default)]
    pub hide_time: bool,
    /// The observation the policy sees.
    #[serde(default)]
    pub features: Features,
}

impl TrainOptions {
    /// The observation scales the run's policy sees.
    pub fn obs_scales(&self, setup: &Setup) -> ObsScales {
        ObsScales {
            hide_time: self.hide_time,
            features: self.features,
            ..setup.obs_scales()
        }
    }
}

/// Checkpoint episodes of the paper (its Figure 9 checkpoints).
pub const PAPER_CHECKPOINTS: [u64; 5] = [50, 500, 1000, 2000, 4800];

/// Progress after an update, for the progress bar.
pub struct UpdateInfo {
    pub update: u64,
    pub updates: u64,
    pub global_step: u64,
    pub sps: f64,
    pub recent_return: Option<f64>,
}

/// Training state saved for resuming (JSON part; tensors go to `resume.safetensors`). Written
/// after every [`RESUME_EVERY_UPDATES`]-th update, when a session stops, and at the end: a
/// resumed run continues exactly as the uninterrupted one would (the environments replay their
/// running episodes, see [`EnvPosition`]).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct ResumeState {
    update: u64,
    global_step: u64,
    episodes: u64,
    adam_step: i64,
    rng: [u64; 4],
    envs: Vec<EnvPosition>,
    next_done: Vec<bool>,
    normalizer: RewardNormalizer,
    next_checkpoint: usize,
    /// Lengths of `updates.csv` and `episodes.csv` at this point: a resume cuts off the rows a
    /// killed session wrote after it, so that no row appears twice.
    csv_bytes: [u64; 2],
}

/// How often the resume state is saved, in updates.
pub const RESUME_EVERY_UPDATES: u64 = 25;

fn rng_state(rng: &Xoshiro256PlusPlus) -> [u64; 4] {
    // rand's serde form of Xoshiro256++ is `{"s": [u64; 4]}`: the whole generator state.
    let v = serde_json::to_value(rng).expect("rng serialises");
    serde_json::from_value::<[u64; 4]>(v["s"].clone()).expect("xoshiro state")
}

fn rng_from_state(s: [u64; 4]) -> Xoshiro256PlusPlus {
    serde_json::from_value(serde_json::json!({ "s": s })).expect("xoshiro state")
}

/// Trains; writes `config.json`, `updates.csv`, `episodes.csv`, checkpoints and resume state under
/// `opts.out`. Resumes when `opts.out` holds a resume state of the same configuration.
pub fn train(
    setup: Arc<Setup>,
    args: &PpoConfig,
    opts: &TrainOptions,
    mut on_update: impl FnMut(&UpdateInfo),
) -> Result<Vec<PathBuf>> {
    args.validate()?;
    tch::set_num_threads(1);
    let resuming = write_or_check_config(&setup, args, opts)?;
    let mut run = Run::start(setup, args, opts, resuming)?;
    let iterations = args.num_iterations();
    let (start, start_step, first_update) =
        (Instant::now(), run.state.global_step, run.state.update);
    let mut checkpoints = Vec::new();
    while run.state.update < iterations {
        run.state.update += 1;
        let lr = if args.anneal_lr {
            (1.0 - (run.state.update - 1) as f64 / iterations as f64) * args.learning_rate
        } else {
            args.learning_rate
        };
        let rollout = run.collect_rollout()?;
        let (adv, ret) = run.advantages(&rollout)?;
        let (losses, clipfrac) = run.learn(&rollout, &adv, &ret, lr);
        let sps = (run.state.global_step - start_step) as f64 / start.elapsed().as_secs_f64();
        run.log_update(
            sps,
            lr,
            &losses,
            clipfrac,
            explained_variance(&ret, &rollout.values),
        )?;
        ensure!(
            losses.v_loss.is_finite() && losses.pg_loss.is_finite(),
            "update {}: non-finite loss",
            run.state.update
        );
        checkpoints.extend(run.due_checkpoints()?);
        let stopping = opts
            .stop_after_updates
            .is_some_and(|k| run.state.update - first_update >= k);
        if stopping
            || run.state.update.is_multiple_of(RESUME_EVERY_UPDATES)
            || run.state.update == iterations
        {
            run.save_resume()?;
        }
        let recent_return = (!run.recent.is_empty())
            .then(|| run.recent.iter().sum::<f64>() / run.recent.len() as f64);
        on_update(&UpdateInfo {
            update: run.state.update,
            updates: iterations,
            global_step: run.state.global_step,
            sps,
            recent_return,
        });
        if stopping && run.state.update < iterations {
            return Ok(checkpoints);
        }
    }
    checkpoints.push(run.checkpoint("final")?);
    Ok(checkpoints)
}

/// Writes the run's `config.json`, or, when the directory holds a resumable run, checks that
/// it is this configuration. Whether the run resumes.
fn write_or_check_config(setup: &Setup, args: &PpoConfig, opts: &TrainOptions) -> Result<bool> {
    std::fs::create_dir_all(opts.out.join("checkpoints"))?;
    let config = serde_json::json!({
        "ppo": args, "train": opts, "scenario": setup.demand.config(), "scenario_spec": setup.spec, "world": setup.world,
    });
    let config_path = opts.out.join("config.json");
    let resuming = opts.out.join("resume.json").exists();
    if resuming {
        let old: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&config_path)?)?;
        ensure!(
            old == config,
            "{} holds a run with another configuration; choose another --out",
            opts.out.display()
        );
    } else {
        std::fs::write(&config_path, serde_json::to_string_pretty(&config)? + "\n")?;
    }
    Ok(resuming)
}

/// A training run in progress: networks, optimiser, RNG, environments, logs, and where it stands
/// ([`ResumeState`], what a resumed run continues from).
struct Run<'a> {
    args: &'a PpoConfig,
    opts: &'a TrainOptions,
    setup: Arc<Setup>,
    obs_dim: usize,
    agent: Agent,
    opt: Adam,
    rng: Xoshiro256PlusPlus,
    envs: VecEnv,
    state: ResumeState,
    next_obs: Vec<f32>,
    next_done: Vec<bool>,
    updates_csv: std::fs::File,
    episodes_csv: std::fs::File,
    /// Returns of the last 20 finished episodes (the progress bar's).
    recent: std::collections::VecDeque<f64>,
}

/// One rollout: `num_steps` vector steps of `num_envs` transitions, step-major.
struct Rollout {
    obs: Vec<f32>,
    actions: Vec<i64>,
    logprobs: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f32>,
    dones: Vec<bool>,
}

impl<'a> Run<'a> {
    /// A fresh run from `args.seed`, or the stored one exactly where it stopped.
    fn start(
        setup: Arc<Setup>,
        args: &'a PpoConfig,
        opts: &'a TrainOptions,
        resuming: bool,
    ) -> Result<Self> {
        tch::manual_seed(args.seed as i64);
        let scales = opts.obs_scales(&setup);
        let obs_dim = scales.dim();
        let agent = Agent::new(obs_dim, args.hidden, args.layers);
        let mut opt = Adam::new(agent.parameters(), 1e-5);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(args.seed);
        let mut envs = VecEnv::new(setup.clone(), opts.reward, scales, args.num_envs, args.seed)?;
        let mut state = ResumeState {
            update: 0,
            global_step: 0,
            episodes: 0,
            adam_step: 0,
            rng: rng_state(&rng),
            envs: envs.positions(),
            next_done: vec![false; args.num_envs],
            normalizer: RewardNormalizer::new(args.num_envs, args.gamma),
            next_checkpoint: 0,
            csv_bytes: [0, 0],
        };
        if resuming {
            state = serde_json::from_str(&std::fs::read_to_string(opts.out.join("resume.json"))?)?;
            let tensors = Tensor::read_safetensors(opts.out.join("resume.safetensors"))?;
            let find = |name: &str| {
                tensors
                    .iter()
                    .find(|(n, _)| n == name)
                    .map(|(_, t)| t.shallow_clone())
                    .with_context(|| format!("resume state lacks {name}"))
            };
            tch::no_grad(|| -> Result<()> {
                for (k, (name, p)) in opt.params.iter_mut().enumerate() {
                    p.copy_(&find(name)?);
                    opt.m[k] = find(&format!("adam.m.{name}"))?;
                    opt.v[k] = find(&format!("adam.v.{name}"))?;
                }
                Ok(())
            })?;
            opt.step = state.adam_step;
            rng = rng_from_state(state.rng);
            envs.resume_at(&state.envs)?;
        }
        let updates_csv = open_log(
            opts,
            "updates.csv",
            "update,global_step,sps,learning_rate,policy_loss,value_loss,entropy,old_approx_kl,approx_kl,clipfrac,explained_variance,reward_divisor",
            resuming.then_some(state.csv_bytes[0]),
        )?;
        let episodes_csv = open_log(
            opts,
            "episodes.csv",
            "episode,global_step,env,seed,return,shaped_return,avg_pickup_s,avg_matching_s,avg_detour_s,avg_total_waiting_s,served,cancelled,still_waiting,decisions,requests,avg_wait_drained_s",
            resuming.then_some(state.csv_bytes[1]),
        )?;
        let next_obs = envs.observations();
        let next_done = state.next_done.clone();
        Ok(Run {
            args,
            opts,
            setup,
            obs_dim,
            agent,
            opt,
            rng,
            envs,
            state,
            next_obs,
            next_done,
            updates_csv,
            episodes_csv,
            recent: Default::default(),
        })
    }

    /// `num_steps` steps of every environment under the current policy, actions sampled;
    /// rewards scaled and (with `norm_reward`) normalised; finished episodes logged.
    fn collect_rollout(&mut self) -> Result<Rollout> {
        let (n, steps, batch, obs_dim) = (
            self.args.num_envs,
            self.args.num_steps,
            self.args.batch_size(),
            self.obs_dim,
        );
        let mut r = Rollout {
            obs: Vec::with_capacity(batch * obs_dim),
            actions: Vec::with_capacity(batch),
            logprobs: Vec::with_capacity(batch),
            values: Vec::with_capacity(batch),
            rewards: Vec::with_capacity(batch),
            dones: Vec::with_capacity(batch),
        };
        for _ in 0..steps {
            self.state.global_step += n as u64;
            let obs_t = Tensor::from_slice(&self.next_obs).view([n as i64, obs_dim as i64]);
            r.obs.extend(&self.next_obs);
            r.dones.extend(&self.next_done);
            let (probs, value) = tch::no_grad(|| {
                (
                    self.agent.logits(&obs_t).softmax(-1, Kind::Float),
                    self.agent.value(&obs_t),
                )
            });
            let probs: Vec<f32> = Vec::<f32>::try_from(probs.flatten(0, -1))?;
            let value: Vec<f32> = Vec::<f32>::try_from(value)?;
            let mut act = Vec::with_capacity(n);
            for e in 0..n {
                let p_match = probs[2 * e + 1] as f64;
                let a = self.rng.random_bool(p_match.clamp(0.0, 1.0));
                act.push(a);
                r.actions.push(a as i64);
                r.logprobs
                    .push(probs[2 * e + a as usize].max(f32::MIN_POSITIVE).ln());
            }
            r.values.extend(value);
            let out = self.envs.step(&act)?;
            let mut rewards: Vec<f64> = out
                .rewards
                .iter()
                .map(|r| r * self.args.reward_scale)
                .collect();
            if self.args.norm_reward {
                self.state.normalizer.normalise(&mut rewards, &out.dones);
            }
            r.rewards.extend(rewards.iter().map(|&r| r as f32));
            self.next_obs = out.obs;
            self.next_done = out.dones;
            for fin in out.finished {
                self.state.episodes += 1;
                log_episode(
                    &mut self.episodes_csv,
                    self.state.episodes,
                    self.state.global_step,
                    &fin,
                )?;
                self.recent.push_back(fin.episode_return);
                if self.recent.len() > 20 {
                    self.recent.pop_front();
                }
            }
        }
        Ok(r)
    }

    /// GAE advantages and returns, bootstrapped from the value of the next observation (zero
    /// past a finished episode, which `next_done` marks).
    fn advantages(&self, r: &Rollout) -> Result<(Vec<f32>, Vec<f32>)> {
        let n = self.args.num_envs;
        let next_obs_t = Tensor::from_slice(&self.next_obs).view([n as i64, self.obs_dim as i64]);
        let next_value: Vec<f32> =
            Vec::<f32>::try_from(tch::no_grad(|| self.agent.value(&next_obs_t)))?;
        Ok(gae(
            &r.rewards,
            &r.values,
            &r.dones,
            &next_value,
            &self.next_done,
            self.args.gamma as f32,
            self.args.gae_lambda as f32,
        ))
    }

    /// `update_epochs` passes over shuffled minibatches (stopping early past `target_kl`): the
    /// last minibatch's losses and the mean clip fraction.
    fn learn(&mut self, r: &Rollout, adv: &[f32], ret: &[f32], lr: f64) -> (Losses, f64) {
        let args = self.args;
        let batch = args.batch_size();
        let b_obs = Tensor::from_slice(&r.obs).view([batch as i64, self.obs_dim as i64]);
        let b_actions = Tensor::from_slice(&r.actions);
        let b_logprobs = Tensor::from_slice(&r.logprobs);
        let b_adv = Tensor::from_slice(adv);
        let b_ret = Tensor::from_slice(ret);
        let b_values = Tensor::from_slice(&r.values);
        let mut inds: Vec<i64> = (0..batch as i64).collect();
        let mut clipfracs = Vec::new();
        let mut last: Option<Losses> = None;
        'epochs: for _ in 0..args.update_epochs {
            inds.shuffle(&mut self.rng);
            for mb in inds.chunks(args.minibatch_size()) {
                let idx = Tensor::from_slice(mb);
                let logits = self.agent.logits(&b_obs.index_select(0, &idx));
                let (newlogprob, entropy) =
                    logprob_entropy(&logits, &b_actions.index_select(0, &idx));
                let newvalue = self.agent.value(&b_obs.index_select(0, &idx));
                let l = ppo_losses(
                    &newlogprob,
                    &b_logprobs.index_select(0, &idx),
                    &b_adv.index_select(0, &idx),
                    &newvalue,
                    &b_values.index_select(0, &idx),
                    &b_ret.index_select(0, &idx),
                    &entropy,
                    args,
                );
                clipfracs.push(l.clipfrac);
                self.opt.zero_grad();
                l.loss.backward();
                self.opt.clip_grad_norm(args.max_grad_norm);
                self.opt.step(lr);
                let kl = l.approx_kl;
                last = Some(l);
                if args.target_kl.is_some_and(|t| kl > t) {
                    break 'epochs;
                }
            }
        }
        let clipfrac = clipfracs.iter().sum::<f64>() / clipfracs.len() as f64;
        (last.expect("at least one minibatch"), clipfrac)
    }

    /// One row of `updates.csv`.
    fn log_update(
        &mut self,
        sps: f64,
        lr: f64,
        l: &Losses,
        clipfrac: f64,
        explained_variance: f64,
    ) -> Result<()> {
        writeln!(
            self.updates_csv,
            "{},{},{:.1},{:e},{},{},{},{},{},{},{},{}",
            self.state.update,
            self.state.global_step,
            sps,
            lr,
            l.pg_loss,
            l.v_loss,
            l.entropy,
            l.old_approx_kl,
            l.approx_kl,
            clipfrac,
            explained_variance,
            if self.args.norm_reward {
                self.state.normalizer.scale()
            } else {
                1.0
            }
        )?;
        Ok(())
    }

    /// Checkpoints at the episode counts reached since the last ones (the paper's and
    /// `--checkpoint-every`'s).
    fn due_checkpoints(&mut self) -> Result<Vec<PathBuf>> {
        let mut saved = Vec::new();
        let at = &self.opts.checkpoint_episodes;
        while self.state.next_checkpoint < at.len()
            && self.state.episodes >= at[self.state.next_checkpoint]
        {
            let ep = at[self.state.next_checkpoint];
            saved.push(self.checkpoint(&format!("episode_{ep:05}"))?);
            self.state.next_checkpoint += 1;
        }
        Ok(saved)
    }

    fn checkpoint(&self, name: &str) -> Result<PathBuf> {
        save_checkpoint(
            &self.agent,
            self.args,
            self.opts,
            &self.setup,
            name,
            self.state.episodes,
            self.state.global_step,
        )
    }

    /// Everything a resumed run needs: parameters and Adam moments, RNG, environment positions,
    /// the logs' lengths; the JSON last, as it marks the state complete.
    fn save_resume(&mut self) -> Result<()> {
        self.state.adam_step = self.opt.step;
        self.state.rng = rng_state(&self.rng);
        self.state.envs = self.envs.positions();
        self.state.next_done = self.next_done.clone();
        let mut tensors = self.agent.parameters();
        tensors.extend(self.opt.state_tensors());
        Tensor::write_safetensors(&tensors, self.opts.out.join("resume.safetensors"))?;
        for (k, f) in [&mut self.updates_csv, &mut self.episodes_csv]
            .into_iter()
            .enumerate()
        {
            f.flush()?;
            self.state.csv_bytes[k] = f.metadata()?.len();
        }
        std::fs::write(
            self.opts.out.join("resume.json"),
            serde_json::to_string_pretty(&self.state)?,
        )?;
        Ok(())
    }
}

/// A log of the run: a fresh run starts it anew with its header; a resumed one keeps exactly the
/// `keep` bytes its state accounts for.
fn open_log(
    opts: &TrainOptions,
    name: &str,
    header: &str,
    keep: Option<u64>,
) -> Result<std::fs::File> {
    let path = opts.out.join(name);
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    match keep {
        Some(keep) => {
            ensure!(
                f.metadata()?.len() >= keep,
                "{} is shorter than the resume state says; the run directory was modified",
                path.display()
            );
            f.set_len(keep)?;
        }
        None => {
            f.set_len(0)?;
            writeln!(f, "{header}")?;
        }
    }
    Ok(f)
}

/// The share of the returns' variance the value predictions explain (NaN for constant returns).
fn explained_variance(ret: &[f32], values: &[f32]) -> f64 {
    let var_y = variance(ret);
    if var_y == 0.0 {
        f64::NAN
    } else {
        let diff: Vec<f32> = ret.iter().zip(values).map(|(r, v)| r - v).collect();
        1.0 - variance(&diff) / var_y
    }
}

fn variance(x: &[f32]) -> f64 {
    let n = x.len() as f64;
    let mean = x.iter().map(|&v| v as f64).sum::<f64>() / n;
    x.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n
}

fn log_episode(f: &mut std::fs::File, episode: u64, step: u64, e: &FinishedEpisode) -> Result<()> {
    let m = &e.metrics;
    writeln!(
        f,
        "{episode},{step},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
        e.env,
        e.seed,
        e.episode_return,
        e.shaped_return,
        m.avg_pickup_s(),
        m.avg_matching_s(),
        m.avg_detour_s(),
        m.avg_total_waiting_s(),
        m.served,
        m.cancelled,
        m.still_waiting,
        m.decisions,
        m.requests,
        m.avg_wait_drained_s()
    )?;
    Ok(())
}

/// Writes `checkpoints/NAME.safetensors` and its `NAME.json`.
fn save_checkpoint(
    agent: &Agent,
    args: &PpoConfig,
    opts: &TrainOptions,
    setup: &Setup,
    name: &str,
    episodes: u64,
    global_step: u64,
) -> Result<PathBuf> {
    let path = opts
        .out
        .join("checkpoints")
        .join(format!("{name}.safetensors"));
    write_checkpoint(
        agent,
        &path,
        &CheckpointMeta {
            mode: setup.world.params.mode,
            scales: opts.obs_scales(setup),
            hidden: args.hidden,
            layers: args.layers,
            pbrs: opts.reward.pbrs,
            seed: args.seed,
            episodes,
            global_step,
        },
    )?;
    Ok(path)
}

pub fn write_checkpoint(agent: &Agent, path: &Path, meta: &CheckpointMeta) -> Result<()> {
    Tensor::write_safetensors(&agent.parameters(), path)?;
    std::fs::write(
        crate::policy::learned::meta_path(path),
        serde_json::to_string_pretty(meta)? + "\n",
    )?;
    Ok(())
}
