//! `calibrate` reproduces the committed data/ byte for byte, and the embedded 2022 level
//! constants match the reference copies of the TLC tables (a directory named by the environment
//! variable `RIDEMATCH_TLC_TABLES`; without it that test says so and checks nothing).

mod common;

use ridematch::data::level::LEVEL_2022;
use std::path::{Path, PathBuf};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn calibrate_reproduces_committed_data_byte_for_byte() {
    let out = tempfile::tempdir().unwrap();
    let status = std::process::Command::new(common::ridematch_bin())
        .args(["calibrate", "--cache"])
        .arg(repo().join(".cache/sources"))
        .arg("--out")
        .arg(out.path())
        .status()
        .unwrap();
    assert!(status.success());
    let committed = repo().join("data");
    for name in [
        "zones.csv",
        "road_nodes.csv",
        "road_edges.csv",
        "demand_rates.csv",
        "destinations.csv.gz",
        "supply_rates.csv",
        "provenance.json",
        "PROVENANCE.md",
    ] {
        let a = std::fs::read(committed.join(name)).unwrap();
        let b = std::fs::read(out.path().join(name)).unwrap();
        assert!(
            a == b,
            "{name} differs from the committed copy: re-run `ridematch calibrate` and commit"
        );
    }
}

/// The TLC reference tables (`tlc_data_reports_monthly.csv`, …), when provided.
fn raw_dir() -> Option<PathBuf> {
    let dir = PathBuf::from(std::env::var_os("RIDEMATCH_TLC_TABLES")?);
    assert!(
        dir.is_dir(),
        "RIDEMATCH_TLC_TABLES={} is not a directory",
        dir.display()
    );
    Some(dir)
}

fn number(s: &str) -> f64 {
    s.replace(',', "").parse().unwrap()
}

fn read_rows(path: &Path) -> Vec<csv::StringRecord> {
    csv::Reader::from_path(path)
        .unwrap()
        .records()
        .map(|r| r.unwrap())
        .collect()
}

#[test]
fn level_constants_match_the_reference_tables() {
    let Some(raw) = raw_dir() else {
        eprintln!(
            "RIDEMATCH_TLC_TABLES not set: nothing to compare the transcribed constants with"
        );
        return;
    };
    // TLC monthly indicators: trips per day and minutes per trip of "FHV - High Volume".
    let rows = read_rows(&raw.join("tlc_data_reports_monthly.csv"));
    for (k, (month, _, trips)) in LEVEL_2022.hvfhv_trips_per_day.iter().enumerate() {
        let row = rows
            .iter()
            .find(|r| &r[0] == *month && &r[1] == "FHV - High Volume")
            .expect("month present");
        assert_eq!(number(&row[2]), *trips, "{month} trips per day");
        assert_eq!(
            number(&row[11]),
            LEVEL_2022.avg_minutes_per_trip[k],
            "{month} minutes per trip"
        );
    }
    // Borough OD share: Manhattan → Manhattan.
    let rows = read_rows(&raw.join("hvfhv_2022_borough_od_share_pct.csv"));
    let manhattan = rows.iter().find(|r| &r[0] == "Manhattan").unwrap();
    assert_eq!(number(&manhattan[1]), LEVEL_2022.manhattan_to_manhattan_pct);
    // Trips by hour × weekday, summed per weekday.
    let rows = read_rows(&raw.join("hvfhv_2022_trips_by_request_hour_weekday.csv"));
    for day in 0..7 {
        let sum: f64 = rows.iter().map(|r| number(&r[day + 1])).sum();
        assert!(
            (sum - LEVEL_2022.trips_by_weekday_millions[day]).abs() < 1e-9,
            "weekday {day}: {sum}"
        );
    }
    assert!((LEVEL_2022.q1_trips_per_day() - 546_933.7).abs() < 1.0);
}

/// Every file under `dir`, relative path → bytes (hidden files skipped, as the build embeds).
fn tree(dir: &Path) -> std::collections::BTreeMap<PathBuf, Vec<u8>> {
    fn walk(root: &Path, rel: &Path, out: &mut std::collections::BTreeMap<PathBuf, Vec<u8>>) {
        for e in std::fs::read_dir(root.join(rel)).unwrap() {
            let e = e.unwrap();
            if e.file_name().to_string_lossy().starts_with('.') {
                continue;
            }
            let path = rel.join(e.file_name());
            if e.file_type().unwrap().is_dir() {
                walk(root, &path, out);
            } else {
                out.insert(path.clone(), std::fs::read(root.join(&path)).unwrap());
            }
        }
    }
    let mut out = std::collections::BTreeMap::new();
    walk(dir, Path::new(""), &mut out);
    out
}

#[test]
fn the_embedded_data_unpacks_to_exactly_the_checkouts_data_and_refuses_writes() {
    let cache = tempfile::tempdir().unwrap();
    let dir = ridematch::data::unpack_embedded(cache.path()).unwrap();
    assert!(dir.starts_with(cache.path()));
    assert_eq!(
        tree(&dir),
        tree(&repo().join("data")),
        "rebuild: data/ changed since the build"
    );
    // A second call reuses the copy; a half-written one (no completion marker) is never used.
    assert_eq!(ridematch::data::unpack_embedded(cache.path()).unwrap(), dir);
    assert!(ridematch::data::is_embedded_copy(&dir));
    assert!(!ridematch::data::is_embedded_copy(&repo().join("data")));
    let err = ridematch::data::ensure_writable(&dir, "--ship").unwrap_err();
    assert!(
        format!("{err:#}").contains("built into this binary"),
        "{err:#}"
    );
    ridematch::data::ensure_writable(&repo().join("data"), "--ship").unwrap();
    std::fs::remove_file(dir.join(".complete")).unwrap();
    std::fs::remove_file(dir.join("zones.csv")).unwrap();
    assert!(!ridematch::data::is_embedded_copy(&dir));
    let again = ridematch::data::unpack_embedded(cache.path());
    // The incomplete directory is in the way of the rename: a clear error, never a partial copy.
    match again {
        Ok(d) => assert!(d.join("zones.csv").is_file()),
        Err(e) => assert!(
            format!("{e:#}").contains("cannot move the unpacked data"),
            "{e:#}"
        ),
    }
}

#[test]
fn the_road_loader_reads_only_the_graph_and_agrees_with_the_full_load() {
    let dir = repo().join("data");
    let roads = ridematch::data::RoadData::load(&dir).unwrap();
    let city = ridematch::data::CityData::load(&dir).unwrap();
    assert_eq!(roads.zones, city.zones);
    assert_eq!(roads.nodes, city.nodes);
    assert_eq!(roads.edges, city.edges);
    let bad = tempfile::tempdir().unwrap();
    for f in ["zones.csv", "road_nodes.csv", "road_edges.csv"] {
        std::fs::copy(dir.join(f), bad.path().join(f)).unwrap();
    }
    let edges = std::fs::read_to_string(dir.join("road_edges.csv")).unwrap();
    std::fs::write(bad.path().join("road_edges.csv"), edges + "0,99999,10.0\n").unwrap();
    let err = ridematch::data::RoadData::load(bad.path()).unwrap_err();
    assert!(format!("{err:#}").contains("unknown node"), "{err:#}");
}

#[test]
fn the_cached_city_equals_the_parsed_one_and_follows_the_files() {
    let cache = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    for (rel, _) in tree(&repo().join("data")) {
        if rel.components().count() == 1 {
            std::fs::copy(repo().join("data").join(&rel), data.path().join(&rel)).unwrap();
        }
    }
    let parsed = ridematch::data::CityData::load(data.path()).unwrap();
    let first = ridematch::data::CityData::cached(data.path(), cache.path()).unwrap();
    let files = || std::fs::read_dir(cache.path()).unwrap().count();
    assert_eq!(files(), 1, "one cached copy, no temporary left");
    let second = ridematch::data::CityData::cached(data.path(), cache.path()).unwrap();
    for c in [&first, &second] {
        assert_eq!(c.zones, parsed.zones);
        assert_eq!(c.edges, parsed.edges);
        assert_eq!(c.demand, parsed.demand);
        assert_eq!(c.destinations, parsed.destinations);
        assert_eq!(c.supply, parsed.supply);
    }
    // An edited file is a new key: the edit is seen, never the stale copy.
    let zones = std::fs::read_to_string(data.path().join("zones.csv")).unwrap();
    let edited = zones.replacen(&parsed.zones[0].name, "Renamed Zone", 1);
    std::fs::write(data.path().join("zones.csv"), edited).unwrap();
    let third = ridematch::data::CityData::cached(data.path(), cache.path()).unwrap();
    assert_eq!(third.zones[0].name, "Renamed Zone");
    // A damaged cached copy is ignored.
    for e in std::fs::read_dir(cache.path()).unwrap() {
        std::fs::write(e.unwrap().path(), b"garbage").unwrap();
    }
    let fourth = ridematch::data::CityData::cached(data.path(), cache.path()).unwrap();
    assert_eq!(fourth.zones[0].name, "Renamed Zone");
}
