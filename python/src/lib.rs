//! `ridematch._native`: the Rust side of the Python package. N match-timing environments
//! ([`ridematch::rl::env::MatchTimingEnv`], the MDP `ridematch train` learns on) stepped in
//! parallel with the GIL released, numpy in and out; and a bag's evaluation. The Gymnasium API
//! lives in Python (`ridematch/gym.py`) on top of [`VecEnv`].
//!
//! Episodes: after `reset(seed=S)`, environment `i`'s `k`-th episode is episode `k·N + i` of
//! `ridematch simulate --seed S --split <split>` (N environments): the same scenario, mode and
//! conditions, so metrics from Python and from the CLI compare one to one.

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use rayon::prelude::*;
use ridematch::data::{self, CityData};
use ridematch::matching::Mode;
use ridematch::policy::features::{normalise_into, Features, ObsScales};
use ridematch::policy::Observation;
use ridematch::rl::env::{MatchTimingEnv, RewardConfig, RewardTarget};
use ridematch::sim::scenario::{episode_seed, ScenarioSpec, SeedPurpose, Setup};
use std::path::PathBuf;
use std::sync::Arc;

/// A Rust error as a Python exception, with the whole chain of causes.
fn err(e: anyhow::Error) -> PyErr {
    PyRuntimeError::new_err(format!("{e:#}"))
}

/// One of a library enum's values by its name, or a `ValueError` listing them.
fn choose<T: Copy>(what: &str, name: &str, choices: &[(T, &str, &str)]) -> PyResult<T> {
    choices
        .iter()
        .find(|c| c.1 == name)
        .map(|c| c.0)
        .ok_or_else(|| {
            let names: Vec<_> = choices.iter().map(|c| c.1).collect();
            PyValueError::new_err(format!("{what} `{name}` is none of {}", names.join(", ")))
        })
}

/// The setup of `scenario` (a name of the data directory or a `.toml` path) in `mode` (the
/// scenario's own when None), on the data directory `data` (default: `$RIDEMATCH_DATA`, else the
/// copy built into this module).
fn load_setup(
    data: Option<&std::path::Path>,
    scenario: &str,
    mode: Option<Mode>,
) -> anyhow::Result<Setup> {
    let dir = data::resolve_data_dir(data)?;
    let city = CityData::cached(&dir, &data::cache_dir())?;
    let mut spec = ScenarioSpec::load(scenario, &dir)?;
    spec.mode = mode.or(spec.mode);
    spec.check()?;
    let world = spec.world(None);
    Setup::from_spec(&city, spec, world)
}

/// The raw observation fields `info` carries (the paper's s_t, unnormalised), in this order.
const RAW_FIELDS: [&str; 6] = [
    "t",
    "since_last_match_s",
    "unmatched",
    "mean_wait_s",
    "max_wait_s",
    "idle_drivers",
];

fn raw(o: &Observation) -> [f64; 6] {
    [
        o.t as f64,
        o.since_last_match_s as f64,
        o.unmatched as f64,
        o.mean_wait_s,
        o.max_wait_s,
        o.idle_drivers as f64,
    ]
}

struct Slot {
    env: MatchTimingEnv,
    /// Episodes this environment started since the last `reset(seed)` (the running one included).
    started: u64,
    /// The running episode has ended (its last step was taken).
    done: bool,
}

/// What one environment's step gives back.
#[derive(Default)]
struct SlotOut {
    obs: Vec<f32>,
    raw: [f64; 6],
    reward: f64,
    natural_reward: f64,
    terminated: bool,
    /// The episode's metrics (JSON, the fields of `simulate --json --per-episode`) when it ended.
    metrics: Option<String>,
    /// With same-step autoreset: the last observation of the episode that ended.
    final_obs: Option<Vec<f32>>,
}

/// How a vector of environments starts the next episode of one that ended (Gymnasium's
/// autoreset modes).
#[derive(Clone, Copy, PartialEq, Eq)]
enum Autoreset {
    /// The step after the last one resets it (returns s_0, reward 0, not terminated).
    NextStep,
    /// The last step resets it at once: the returned observation is the new s_0.
    SameStep,
    /// Only `reset(mask=…)` does; stepping an ended environment is an error.
    Disabled,
}

/// N match-timing environments of one scenario and mode, stepped together.
#[pyclass(module = "ridematch._native")]
struct VecEnv {
    slots: Vec<Slot>,
    setup: Arc<Setup>,
    scales: ObsScales,
    split: SeedPurpose,
    base_seed: u64,
    autoreset: Autoreset,
    pbrs: bool,
}

impl VecEnv {
    /// Seed of environment `i`'s `k`-th episode.
    fn seed(&self, i: usize, k: u64) -> u64 {
        let n = self.slots.len() as u64;
        episode_seed(self.split, self.base_seed, k * n + i as u64)
    }

    fn out(slot: &Slot, scales: &ObsScales) -> SlotOut {
        let mut obs = Vec::with_capacity(scales.dim());
        normalise_into(slot.env.observation(), scales, &mut obs);
        SlotOut {
            obs,
            raw: raw(slot.env.observation()),
            ..SlotOut::default()
        }
    }

    /// Starts environment slot `slot`'s next episode (seed `seed`).
    fn start(slot: &mut Slot, seed: u64) -> anyhow::Result<()> {
        slot.env.reset(seed)?;
        slot.started += 1;
        slot.done = false;
        Ok(())
    }

    fn arrays<'py>(&self, py: Python<'py>, outs: &[SlotOut]) -> PyResult<Observations<'py>> {
        let (n, d) = (outs.len(), self.scales.dim());
        let mut obs = Vec::with_capacity(n * d);
        let mut raw = Vec::with_capacity(n * RAW_FIELDS.len());
        for o in outs {
            obs.extend_from_slice(&o.obs);
            raw.extend_from_slice(&o.raw);
        }
        let obs = Array2::from_shape_vec((n, d), obs)
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        let raw = Array2::from_shape_vec((n, RAW_FIELDS.len()), raw)
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        Ok((obs.into_pyarray(py), raw.into_pyarray(py)))
    }
}

/// Observations (normalised, `num_envs × obs_dim`) and their raw fields (`num_envs × 6`).
type Observations<'py> = (Bound<'py, PyArray2<f32>>, Bound<'py, PyArray2<f64>>);

/// What `step` returns: observations, raw observation fields, shaped rewards, natural rewards,
/// terminated flags, per environment the finished episode's metrics (JSON) or None, and (None when
/// there is none at all) per environment the final observation of an episode that a same-step
/// autoreset replaced, or None.
type StepResult<'py> = (
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<bool>>,
    Vec<Option<String>>,
    Option<Vec<Option<Bound<'py, PyArray1<f32>>>>>,
);

#[pymethods]
impl VecEnv {
    /// See `ridematch.gym.MatchTimingVectorEnv` for the arguments.
    #[new]
    #[pyo3(signature = (num_envs, *, mode=None, scenario="paper", observation="paper", observe_time=true, pbrs=true, reward_target=None, split="training", autoreset="next_step", data=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        num_envs: usize,
        mode: Option<&str>,
        scenario: &str,
        observation: &str,
        observe_time: bool,
        pbrs: bool,
        reward_target: Option<&str>,
        split: &str,
        autoreset: &str,
        data: Option<PathBuf>,
    ) -> PyResult<Self> {
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs must be at least 1"));
        }
        let mode = mode.map(|m| choose("mode", m, Mode::CHOICES)).transpose()?;
        let features = choose("observation", observation, Features::CHOICES)?;
        let split = choose("split", split, SeedPurpose::CHOICES)?;
        let target = reward_target
            .map(|t| choose("reward_target", t, RewardTarget::CHOICES))
            .transpose()?;
        let autoreset = match autoreset {
            "next_step" => Autoreset::NextStep,
            "same_step" => Autoreset::SameStep,
            "disabled" => Autoreset::Disabled,
            other => {
                return Err(PyValueError::new_err(format!(
                    "autoreset `{other}` is none of next_step, same_step, disabled"
                )))
            }
        };
        let scenario = scenario.to_string();
        // Loading the city and building its distance table (cached on disk) takes a while.
        let setup = py
            .detach(move || load_setup(data.as_deref(), &scenario, mode))
            .map_err(err)?;
        let setup = Arc::new(setup);
        let reward = RewardConfig {
            target: target.unwrap_or(RewardTarget::for_drain(setup.spec.drain)),
            pbrs,
            ..RewardConfig::default()
        };
        let scales = ObsScales {
            hide_time: !observe_time,
            features,
            ..setup.obs_scales()
        };
        let slots = (0..num_envs)
            .map(|_| Slot {
                env: MatchTimingEnv::new(setup.clone(), reward)
                    .with_preview(features.needs_preview()),
                started: 0,
                done: true,
            })
            .collect();
        Ok(VecEnv {
            slots,
            setup,
            scales,
            split,
            base_seed: 0,
            autoreset,
            pbrs,
        })
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.slots.len()
    }

    /// Length of one observation.
    #[getter]
    fn obs_dim(&self) -> usize {
        self.scales.dim()
    }

    /// The service mode: "hailing" or "pooling".
    #[getter]
    fn mode(&self) -> &'static str {
        self.setup.world.params.mode.as_str()
    }

    /// The scenario's name.
    #[getter]
    fn scenario(&self) -> String {
        self.setup.spec.name.clone()
    }

    /// Seconds of the scored window (one step per tick; a drained episode runs longer).
    #[getter]
    fn duration_s(&self) -> u32 {
        self.setup.spec.duration_s
    }

    /// The observation scales of these environments (JSON): what a policy trained on them needs
    /// beside its weights to be loaded as `ppo:<file>`.
    #[getter]
    fn obs_scales_json(&self) -> PyResult<String> {
        serde_json::to_string(&self.scales).map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// Whether the reward is potential-shaped.
    #[getter]
    fn pbrs(&self) -> bool {
        self.pbrs
    }

    /// Names of the raw observation fields in `reset`'s and `step`'s raw arrays.
    #[getter]
    fn raw_fields(&self) -> Vec<&'static str> {
        RAW_FIELDS.to_vec()
    }

    /// The seed of environment `env`'s `episode`-th episode since the last `reset(seed)`.
    fn episode_seed(&self, env: usize, episode: u64) -> u64 {
        self.seed(env, episode)
    }

    /// Starts new episodes: with `seed`, every environment starts over from episode 0 of that
    /// seed; without, the environments in `mask` (all when None) start their next episode.
    /// Returns (observations, raw observation fields).
    #[pyo3(signature = (seed=None, mask=None))]
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seed: Option<u64>,
        mask: Option<Vec<bool>>,
    ) -> PyResult<Observations<'py>> {
        let n = self.slots.len();
        let mask = mask.unwrap_or_else(|| vec![true; n]);
        if mask.len() != n {
            return Err(PyValueError::new_err(format!(
                "mask has {} entries for {n} environments",
                mask.len()
            )));
        }
        if let Some(s) = seed {
            self.base_seed = s;
            for slot in &mut self.slots {
                slot.started = 0;
            }
        }
        let seeds: Vec<Option<u64>> = (0..n)
            .map(|i| (mask[i] || seed.is_some()).then(|| self.seed(i, self.slots[i].started)))
            .collect();
        let scales = self.scales;
        let slots = &mut self.slots;
        let outs = py
            .detach(|| {
                slots
                    .par_iter_mut()
                    .zip(seeds.par_iter())
                    .map(|(slot, seed)| {
                        if let Some(s) = seed {
                            Self::start(slot, *s)?;
                        }
                        Ok(Self::out(slot, &scales))
                    })
                    .collect::<anyhow::Result<Vec<_>>>()
            })
            .map_err(err)?;
        self.arrays(py, &outs)
    }

    /// Takes one action per environment (1 = match now, 0 = wait) and advances each by one tick,
    /// in parallel. Returns (observations, raw observation fields, rewards (shaped when PBRS is
    /// on), natural rewards, terminated, episode metrics as JSON or None, final observations of
    /// episodes a same-step autoreset replaced, or None).
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyReadonlyArray1<'py, i64>,
    ) -> PyResult<StepResult<'py>> {
        let actions = actions.as_slice()?.to_vec();
        let n = self.slots.len();
        if actions.len() != n {
            return Err(PyValueError::new_err(format!(
                "{} actions for {n} environments",
                actions.len()
            )));
        }
        if let Some(a) = actions.iter().find(|a| !matches!(a, 0 | 1)) {
            return Err(PyValueError::new_err(format!(
                "action {a} is neither 0 (wait) nor 1 (match now)"
            )));
        }
        if self.slots.iter().all(|s| s.started == 0) {
            return Err(PyRuntimeError::new_err("step() before reset()"));
        }
        let next_seeds: Vec<u64> = (0..n)
            .map(|i| self.seed(i, self.slots[i].started))
            .collect();
        let (scales, autoreset) = (self.scales, self.autoreset);
        let slots = &mut self.slots;
        let outs = py
            .detach(|| {
                slots
                    .par_iter_mut()
                    .zip(actions.par_iter().zip(next_seeds.par_iter()))
                    .enumerate()
                    .map(|(i, (slot, (&a, &next)))| -> anyhow::Result<SlotOut> {
                        if slot.done {
                            match autoreset {
                                Autoreset::NextStep => {
                                    Self::start(slot, next)?;
                                    return Ok(Self::out(slot, &scales));
                                }
                                _ => anyhow::bail!(
                                    "environment {i}'s episode has ended: reset it first"
                                ),
                            }
                        }
                        let tr = slot.env.step(a == 1)?;
                        let mut out = Self::out(slot, &scales);
                        out.reward = tr.shaped_reward;
                        out.natural_reward = tr.reward;
                        out.terminated = tr.done;
                        if tr.done {
                            slot.done = true;
                            let m = slot.env.world().expect("a running episode").metrics();
                            out.metrics = Some(serde_json::to_string(&m)?);
                            if autoreset == Autoreset::SameStep {
                                out.final_obs = Some(std::mem::take(&mut out.obs));
                                Self::start(slot, next)?;
                                let fresh = Self::out(slot, &scales);
                                out.obs = fresh.obs;
                                out.raw = fresh.raw;
                            }
                        }
                        Ok(out)
                    })
                    .collect::<anyhow::Result<Vec<_>>>()
            })
            .map_err(err)?;
        let (obs, raw) = self.arrays(py, &outs)?;
        let rewards = outs.iter().map(|o| o.reward).collect::<Vec<_>>();
        let natural = outs.iter().map(|o| o.natural_reward).collect::<Vec<_>>();
        let terminated = outs.iter().map(|o| o.terminated).collect::<Vec<_>>();
        let final_obs = outs.iter().any(|o| o.final_obs.is_some()).then(|| {
            outs.iter()
                .map(|o| o.final_obs.clone().map(|f| f.into_pyarray(py)))
                .collect()
        });
        let metrics = outs.into_iter().map(|o| o.metrics).collect();
        Ok((
            obs,
            raw,
            rewards.into_pyarray(py),
            natural.into_pyarray(py),
            terminated.into_pyarray(py),
            metrics,
            final_obs,
        ))
    }
}

/// What `ridematch evaluate --json --bag BAG [--replay-policy P]…` prints, as a JSON string.
#[pyfunction]
#[pyo3(signature = (bag, replay_policies=Vec::new(), allow_partial=false, data=None))]
fn evaluate_bag(
    py: Python<'_>,
    bag: PathBuf,
    replay_policies: Vec<String>,
    allow_partial: bool,
    data: Option<PathBuf>,
) -> PyResult<String> {
    py.detach(move || -> anyhow::Result<String> {
        let dir = data::resolve_data_dir(data.as_deref())?;
        let e = ridematch::eval::replay::evaluate_bag(&bag, &replay_policies, &dir, allow_partial)?;
        Ok(serde_json::to_string(&e.to_json()?)?)
    })
    .map_err(err)
}

/// Environment steps per second of ridematch's own Rust vector environment (the one `ridematch
/// train` steps) with `num_envs` environments and random actions over `vec_steps` vector steps,
/// on `scenario` in `mode`: the yardstick of this package's Python vector environment.
#[pyfunction]
#[pyo3(signature = (num_envs, vec_steps, *, mode=None, scenario="paper", seed=1, data=None))]
fn rust_vec_env_steps_per_s(
    py: Python<'_>,
    num_envs: usize,
    vec_steps: u64,
    mode: Option<&str>,
    scenario: &str,
    seed: u64,
    data: Option<PathBuf>,
) -> PyResult<f64> {
    let mode = mode.map(|m| choose("mode", m, Mode::CHOICES)).transpose()?;
    let scenario = scenario.to_string();
    py.detach(move || -> anyhow::Result<f64> {
        let setup = Arc::new(load_setup(data.as_deref(), &scenario, mode)?);
        ridematch::eval::bench::vec_env_steps_per_s(setup, num_envs, vec_steps, seed)
    })
    .map_err(err)
}

/// Writes an actor (hidden layers with tanh after each, then two logits [wait, match now]) as a
/// checkpoint that `ridematch simulate --policy ppo:<path>` and the nodes load: `path`
/// (`.safetensors`) and its `.json`. `layers` are (weight `out × in`, bias `out`) float32 arrays;
/// `meta` is the checkpoint description (JSON: mode, scales, hidden, layers, pbrs, seed, episodes,
/// global_step). The file is loaded back and checked before this returns.
#[pyfunction]
fn save_actor(
    path: PathBuf,
    layers: Vec<(PyReadonlyArray2<'_, f32>, PyReadonlyArray1<'_, f32>)>,
    meta: &str,
) -> PyResult<()> {
    use ridematch::policy::learned::{write_actor, CheckpointMeta, DenseLayer};
    let meta: CheckpointMeta = serde_json::from_str(meta)
        .map_err(|e| PyValueError::new_err(format!("not a checkpoint description: {e}")))?;
    let layers = layers
        .iter()
        .map(|(w, b)| {
            let w = w.as_array();
            let (outputs, inputs) = w.dim();
            DenseLayer {
                outputs,
                inputs,
                weight: w.iter().copied().collect(),
                bias: b.as_array().iter().copied().collect(),
            }
        })
        .collect::<Vec<_>>();
    write_actor(&path, &layers, &meta).map_err(err)?;
    Ok(())
}

/// The logits [wait, match now] a ridematch checkpoint (`ppo:<path>`) gives for each row of
/// `obs` (normalised observations, as the environments return them): ridematch's own forward
/// pass, the one `simulate` and the nodes decide with.
#[pyfunction]
fn actor_logits<'py>(
    py: Python<'py>,
    path: PathBuf,
    obs: PyReadonlyArray2<'py, f32>,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let net = ridematch::policy::learned::ActorNet::load(&path).map_err(err)?;
    let obs = obs.as_array();
    let dim = net.meta.scales.dim();
    if obs.ncols() != dim {
        return Err(PyValueError::new_err(format!(
            "observations of {} features for a policy of {dim}",
            obs.ncols()
        )));
    }
    let mut out = Vec::with_capacity(obs.nrows() * 2);
    for row in obs.rows() {
        out.extend(net.logits(&row.to_vec()));
    }
    Array2::from_shape_vec((obs.nrows(), 2), out)
        .map(|a| a.into_pyarray(py))
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))
}

/// The version of this package (and of the ridematch core it was built with).
#[pyfunction]
fn core_version() -> &'static str {
    env!("CARGO_PKG_VERSION")
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<VecEnv>()?;
    m.add_function(wrap_pyfunction!(evaluate_bag, m)?)?;
    m.add_function(wrap_pyfunction!(core_version, m)?)?;
    m.add_function(wrap_pyfunction!(rust_vec_env_steps_per_s, m)?)?;
    m.add_function(wrap_pyfunction!(save_actor, m)?)?;
    m.add_function(wrap_pyfunction!(actor_logits, m)?)?;
    m.add("RAW_FIELDS", RAW_FIELDS.to_vec())?;
    Ok(())
}
