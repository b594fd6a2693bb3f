//! `ridematch security-documents`: DDS Security governance and permissions from the topic table.

use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};

pub fn security_documents(
    out: &Path,
    deny: &[String],
    not_before: &str,
    not_after: &str,
) -> Result<()> {
    use ridematch::protocol::keystore;
    let mut denied: std::collections::HashMap<&str, Vec<String>> = Default::default();
    for d in deny {
        let Some((node, topic)) = d.split_once(':') else {
            bail!("--deny {d}: expected NODE:TOPIC, e.g. match_maker:rt/match/assignments");
        };
        ensure!(
            keystore::NODES.contains(&node),
            "--deny {d}: {node} is not a node ({})",
            keystore::NODES.join(", ")
        );
        denied.entry(node).or_default().push(topic.to_string());
    }
    for stamp in [not_before, not_after] {
        ensure!(
            stamp.len() == 19 && stamp.as_bytes()[10] == b'T',
            "`{stamp}` is not a UTC time YYYY-MM-DDThh:mm:ss"
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let write = |name: String, text: String| {
        let p = out.join(name);
        std::fs::write(&p, text).with_context(|| format!("cannot write {}", p.display()))
    };
    write("governance.xml".into(), keystore::governance_xml())?;
    for node in keystore::NODES {
        let deny = denied.get(node).cloned().unwrap_or_default();
        write(
            format!("{node}.permissions.xml"),
            keystore::permissions_xml(node, &deny, not_before, not_after),
        )?;
        write(format!("{node}.subject"), keystore::subject(node) + "\n")?;
    }
    Ok(())
}

#[derive(Args)]
pub struct SecurityDocumentsArgs {
    /// Directory for governance.xml, <node>.permissions.xml and <node>.subject.
    #[arg(long)]
    pub out: PathBuf,
    /// Leave a DDS topic out of a node's permissions, as NODE:TOPIC (e.g.
    /// match_maker:rt/match/assignments); repeatable.
    #[arg(long, value_name = "NODE:TOPIC")]
    pub deny: Vec<String>,
    /// Permissions valid from (UTC, YYYY-MM-DDThh:mm:ss).
    #[arg(long, default_value = "2026-01-01T00:00:00")]
    pub not_before: String,
    /// Permissions valid until (UTC, YYYY-MM-DDThh:mm:ss).
    #[arg(long, default_value = "2036-01-01T00:00:00")]
    pub not_after: String,
}
