//! The documents against the code: the README stays a front door that names every document, the
//! tables the code owns are pasted unchanged, and every relative link leads to a file.

use std::path::{Path, PathBuf};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn read(rel: &str) -> String {
    std::fs::read_to_string(Path::new(ROOT).join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

fn documents() -> Vec<PathBuf> {
    let mut docs: Vec<PathBuf> = std::fs::read_dir(Path::new(ROOT).join("docs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    docs.sort();
    docs
}

#[test]
fn the_readme_is_a_front_door_that_names_every_document() {
    let readme = read("README.md");
    let lines = readme.lines().count();
    assert!(
        lines <= 300,
        "README.md has {lines} lines; the rest belongs in docs/"
    );
    for doc in documents() {
        let name = format!("docs/{}", doc.file_name().unwrap().to_string_lossy());
        assert!(
            readme.contains(&format!("]({name})")),
            "README.md's \"Where to go next\" does not link {name}"
        );
    }
}

#[test]
fn the_training_document_holds_the_ppo_table_of_the_code() {
    let table = ridematch::rl::ppo_config::markdown_table();
    assert!(
        read("docs/TRAINING.md").contains(&table),
        "docs/TRAINING.md's hyperparameter table is stale; it must read:\n{table}"
    );
}

#[test]
fn the_ros_document_holds_the_topic_table_of_the_code() {
    let table = ridematch::protocol::topics::markdown_table();
    assert!(
        read("docs/ROS.md").contains(&table),
        "docs/ROS.md's topic table is stale: paste `ridematch topics`"
    );
}

/// `[text](target)` links that are neither web addresses nor anchors in the same page.
fn relative_links(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut fence = false;
    for line in text.lines() {
        if line.trim_start().starts_with("```") {
            fence = !fence;
        }
        if fence {
            continue;
        }
        let mut rest = line;
        while let Some(i) = rest.find("](") {
            let after = &rest[i + 2..];
            let Some(j) = after.find(')') else { break };
            let target = &after[..j];
            if !target.starts_with("http")
                && !target.starts_with('#')
                && !target.starts_with("mailto:")
            {
                out.push(target.split('#').next().unwrap().to_string());
            }
            rest = &after[j..];
        }
    }
    out
}

#[test]
fn every_relative_link_leads_to_a_file() {
    let mut pages = vec![Path::new(ROOT).join("README.md")];
    pages.extend(documents());
    let mut broken = Vec::new();
    for page in &pages {
        let text = std::fs::read_to_string(page).unwrap();
        for link in relative_links(&text) {
            if !page.parent().unwrap().join(&link).exists() {
                broken.push(format!(
                    "{}: {link}",
                    page.strip_prefix(ROOT).unwrap().display()
                ));
            }
        }
    }
    assert!(
        broken.is_empty(),
        "links to nothing:\n{}",
        broken.join("\n")
    );
}
