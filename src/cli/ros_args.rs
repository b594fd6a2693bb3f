//! `--ros-args …` as rcl takes it: remaps and parameters (params files, `-p`) of a node become
//! its subcommand's options; without the `ros` feature they are refused.

#[cfg(feature = "ros")]
use anyhow::Context;
use anyhow::{ensure, Result};
#[cfg(feature = "ros")]
use clap::CommandFactory;

/// Splits off `--ros-args`, makes the node's parameters (params files, `-p`) command-line options
/// of its subcommand, and hands the remaps to the ROS layer.
#[cfg(feature = "ros")]
pub fn take_ros_args(argv: Vec<std::ffi::OsString>) -> Result<Vec<std::ffi::OsString>> {
    use ridematch::ros::names;
    let (mut app, ros) = names::split_ros_args(argv);
    if ros.is_empty() {
        return Ok(app);
    }
    {
        let parsed = names::parse(&ros)?;
        // Which node: `ridematch node <sub>`; parameters only make sense for a node.
        let words: Vec<String> = app
            .iter()
            .map(|a| a.to_string_lossy().into_owned())
            .collect();
        let sub = words
            .iter()
            .position(|w| w == "node")
            .and_then(|i| words.get(i + 1))
            .filter(|w| !w.starts_with('-'))
            .cloned();
        if let Some(sub) = sub {
            let default_name = sub.replace('-', "_");
            let node = parsed.node_name(&default_name);
            let given_ns = words
                .iter()
                .position(|w| w == "--namespace")
                .and_then(|i| words.get(i + 1).cloned())
                .or_else(|| {
                    words
                        .iter()
                        .find_map(|w| w.strip_prefix("--namespace=").map(str::to_string))
                })
                .unwrap_or_else(|| "/".into());
            let ns = parsed.namespace(&node, &given_ns)?;
            let cmd = super::Cli::command();
            let node_cmd = cmd.find_subcommand("node").context("no node subcommand")?;
            let sub_cmd = node_cmd
                .find_subcommand(&sub)
                .with_context(|| format!("unknown node `{sub}`"))?;
            for (name, values) in parsed.parameters(&ns, &node)? {
                let long = name.replace('_', "-");
                let arg = sub_cmd
                    .get_arguments()
                    .find(|a| a.get_long() == Some(long.as_str()))
                    .with_context(|| {
                        let known: Vec<String> = sub_cmd
                            .get_arguments()
                            .filter_map(|a| a.get_long())
                            .filter(|l| *l != "help")
                            .map(|l| l.replace('-', "_"))
                            .collect();
                        format!(
                            "node {node} has no parameter `{name}` (its parameters: {})",
                            known.join(", ")
                        )
                    })?;
                if arg.get_action().takes_values() {
                    for v in values {
                        app.push(format!("--{long}").into());
                        app.push(v.into());
                    }
                } else {
                    match values.as_slice() {
                        [v] if v == "true" => app.push(format!("--{long}").into()),
                        [v] if v == "false" => {}
                        _ => anyhow::bail!(
                            "parameter `{name}` of node {node} is a switch: true or false"
                        ),
                    }
                }
            }
        } else {
            ensure!(
                parsed.params.is_empty() && parsed.params_files.is_empty(),
                "ROS parameters (-p, --params-file) are for `ridematch node …`"
            );
        }
        ridematch::ros::set_process_ros_args(parsed);
        Ok(app)
    }
}

#[cfg(not(feature = "ros"))]
pub fn take_ros_args(argv: Vec<std::ffi::OsString>) -> Result<Vec<std::ffi::OsString>> {
    ensure!(
        !argv.iter().any(|a| a == "--ros-args"),
        "--ros-args needs the `ros` feature"
    );
    Ok(argv)
}
