//! The Python package (`python/`, installed by launch_scripts/test.sh with `pip install ./python`
//! into the fresh venv build/py-venv, and into the torch venv beside Stable-Baselines3): the
//! README's one-liner, its pytest suite (`python/tests/test_gym.py`) against this build's binary
//! and a bag recorded over DDS in a private network namespace, and training from Python (SB3 and
//! the CleanRL-style example, `python/tests/test_training.py`).
#![cfg(feature = "ros")]

mod common;
mod ros_support;

use ros_support::*;
use std::process::Command;

fn package_python() -> std::path::PathBuf {
    let python = root().join("build/py-venv/bin/python");
    assert!(
        python.is_file(),
        "{} is missing: launch_scripts/test.sh installs the Python package there (pip install ./python)",
        python.display()
    );
    python
}

#[test]
fn the_readme_one_liner_makes_a_vector_env() {
    let out = Command::new(package_python())
        .args([
            "-c",
            "import ridematch, gymnasium; e = gymnasium.make_vec('ridematch/MatchTiming-v0', num_envs=4, mode='hailing', scenario='day'); print(e.num_envs, e.single_observation_space.shape)",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "4 (6,)");
}

/// Runs pytest with `python` on `args` (with `RIDEMATCH_BIN` set) and checks that it passed
/// `expect_passed` (e.g. "passed", "4 passed") and skipped nothing.
fn pytest(
    python: &std::path::Path,
    args: &[&std::ffi::OsStr],
    env: &[(&str, &std::ffi::OsStr)],
    expect_passed: &str,
) {
    let out = Command::new(python)
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider"])
        .args(args)
        .env("RIDEMATCH_BIN", common::ridematch_bin())
        .envs(env.iter().copied())
        .env_remove("LD_LIBRARY_PATH")
        .output()
        .unwrap_or_else(|e| panic!("{}: {e}", python.display()));
    let text = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "pytest failed:\n{text}");
    assert!(
        text.contains(expect_passed) && !text.contains("skipped"),
        "{text}"
    );
}

#[test]
fn the_python_package_matches_the_command_line() {
    let tmp = tempfile::tempdir().unwrap();
    let bag = tmp.path().join("bag");
    distributed_episode(
        &bag,
        "--mode hailing --duration 300 --warmup 0 --drain off",
        "fixed:20",
        Link::default(),
    );
    let (tests, training) = (
        root().join("python/tests"),
        root().join("python/tests/test_training.py"),
    );
    // Stable-Baselines3 (and torch) live in the torch venv: the next test.
    pytest(
        &package_python(),
        &[tests.as_os_str(), "--ignore".as_ref(), training.as_os_str()],
        &[("RIDEMATCH_TEST_BAG", bag.as_os_str())],
        "passed",
    );
}

/// Stable-Baselines3's PPO on the package's VecEnv adapter and the CleanRL-style example, saved
/// as ridematch checkpoints and run by `simulate`, in the torch venv (.venv) where test.sh installs
/// the package beside SB3.
#[test]
fn policies_trained_from_python_with_sb3_and_cleanrl_style_ppo_run_in_ridematch() {
    let training = root().join("python/tests/test_training.py");
    pytest(
        &root().join(".venv/bin/python"),
        &[training.as_os_str()],
        &[],
        "4 passed",
    );
}
