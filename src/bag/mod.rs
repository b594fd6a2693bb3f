//! rosbag2-compatible bags (docs/ARCHITECTURE.md, "Bags"): a directory with `metadata.yaml` and
//! `.mcap` files (`<name>_0.mcap`, and `<name>_1.mcap`… when a restarted recorder continued it), laid out as rosbag2 of ROS 2 Jazzy writes them: profile `ros2`, schemas in
//! `ros2msg` with their dependencies, messages in `cdr`, each channel's offered QoS (YAML) and
//! `topic_type_hash` (RIHS01) in its metadata, a `rosbag2` metadata record (`ROS_DISTRO`, and the
//! bag metadata as `serialized_metadata`), zstd-compressed chunks with message indexes and a
//! summary, and `metadata.yaml` version 8 (`type_description_hash` per topic, `custom_data`,
//! `ros_distro`) — what `ros2 bag info/play`, Foxglove, the PyPI `mcap`/`mcap-ros2-support` readers
//! and `rosbags` expect.
//!
//! Times: the recorder logs each message at its simulated time (as `ros2 bag record` does with
//! `use_sim_time`), so a 600-s episode spans 600 s on a bag timeline, and keeps the wall-clock
//! receive time as the publish time.
//!
//! Crash safety: the writer closes a chunk at least every [`BagWriter::flush_interval`] and at
//! every [`BagWriter::flush`]; `metadata.yaml` is written when the bag is opened and rewritten when
//! it is finished. A recorder killed with SIGKILL therefore leaves a file whose complete chunks
//! [`read_bag`] (and any linear MCAP reader) still reads; the summary is simply missing. A recorder
//! restarted on the same directory ([`BagWriter::resume`]) first repairs such a file (rewrites what
//! it holds as a finished MCAP file), then continues in the next file; `metadata.yaml` lists them
//! all, as rosbag2 does for a split bag, so every rosbag2 reader opens them as one bag.

use crate::protocol::topics::Topic;
use anyhow::{bail, ensure, Context, Result};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Per-channel bookkeeping of the writer.
struct Channel {
    id: u16,
    topic: String,
    ros_type: String,
    type_hash: &'static str,
    qos_yaml: String,
    count: u64,
    sequence: u32,
}

/// One storage file of a bag, as `metadata.yaml` lists it under `files`.
#[derive(Debug, Clone)]
struct FileInfo {
    name: String,
    first_ns: Option<u64>,
    last_ns: u64,
    count: u64,
}

impl FileInfo {
    fn of(name: String, messages: &[BagMessage]) -> Self {
        FileInfo {
            name,
            first_ns: messages.iter().map(|m| m.log_time_ns).min(),
            last_ns: messages.iter().map(|m| m.log_time_ns).max().unwrap_or(0),
            count: messages.len() as u64,
        }
    }
}

/// Writes one bag directory.
pub struct BagWriter {
    dir: PathBuf,
    /// The current file: `<name>_<index>.mcap`.
    index: u64,
    file_name: String,
    mcap: Option<mcap::Writer<BufWriter<File>>>,
    channels: Vec<Channel>,
    first_ns: Option<u64>,
    last_ns: u64,
    last_flush: Instant,
    /// A chunk is closed (made durable) at least this often.
    pub flush_interval: Duration,
    /// The files before the current one (written by an earlier recorder of this bag), and their
    /// messages per topic.
    earlier: Vec<FileInfo>,
    earlier_counts: BTreeMap<String, u64>,
    /// Ticks the bag does not hold (first, last), as the recorder reported them.
    gaps: Vec<(u32, u32)>,
    /// The topics added, in order (each new file gets them again).
    topics: Vec<&'static Topic>,
    /// Split into a new file every this many nanoseconds of log time (`ros2 bag record
    /// --max-bag-duration`), at multiples of it; and where the current file ends.
    max_file_duration_ns: Option<u64>,
    split_at_ns: Option<u64>,
}

/// An MCAP writer with the layout of our bags (profile `ros2`, zstd chunks of 1 MiB).
fn start_mcap(path: &Path) -> Result<mcap::Writer<BufWriter<File>>> {
    let file = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    mcap::WriteOptions::new()
        .profile("ros2")
        .library(format!("ridematch {}", env!("CARGO_PKG_VERSION")))
        .compression(Some(mcap::Compression::Zstd))
        .chunk_size(Some(1 << 20))
        .create(BufWriter::new(file))
        .context("cannot start the MCAP file")
}

/// Adds `topic`'s schema and channel to `mcap`.
fn add_channel(mcap: &mut mcap::Writer<BufWriter<File>>, topic: &Topic) -> Result<Channel> {
    let ros_type = (topic.ros_type)();
    let schema = mcap.add_schema(&ros_type, "ros2msg", topic.definition.as_bytes())?;
    let qos_yaml = topic.qos.rosbag2_yaml();
    let metadata = BTreeMap::from([
        ("offered_qos_profiles".to_string(), qos_yaml.clone()),
        ("topic_type_hash".to_string(), topic.type_hash.to_string()),
    ]);
    let id = mcap.add_channel(schema, topic.name, "cdr", &metadata)?;
    Ok(Channel {
        id,
        topic: topic.name.into(),
        ros_type,
        type_hash: topic.type_hash,
        qos_yaml,
        count: 0,
        sequence: 0,
    })
}

/// The name of storage file `index` of the bag in `dir`: `<dir's name>_<index>.mcap`.
fn storage_file_name(dir: &Path, index: u64) -> String {
    let name = dir
        .file_name()
        .map_or("bag".into(), |n| n.to_string_lossy().to_string());
    format!("{name}_{index}.mcap")
}

/// The index of a bag's storage file `<name>_<index>.mcap` (`None` for other names).
fn file_index(path: &Path) -> Option<u64> {
    let stem = path.file_stem()?.to_str()?;
    stem.rsplit_once('_')?.1.parse().ok()
}

/// Rewrites the messages of a cut-off MCAP file (`messages`, as read) as a finished one, in
/// place: written next to it, then renamed over it.
fn repair(path: &Path, messages: &[BagMessage]) -> Result<()> {
    let tmp = path.with_extension("mcap.repair");
    let mut mcap = start_mcap(&tmp)?;
    let mut channels: Vec<Channel> = Vec::new();
    for m in messages {
        let c = match channels.iter().position(|c| c.topic == m.topic) {
            Some(c) => c,
            None => {
                let topic = crate::protocol::topics::ALL
                    .iter()
                    .find(|t| t.name == m.topic)
                    .with_context(|| {
                        format!(
                            "{} holds topic {}, not ridematch's",
                            path.display(),
                            m.topic
                        )
                    })?;
                channels.push(add_channel(&mut mcap, topic)?);
                channels.len() - 1
            }
        };
        let c = &mut channels[c];
        c.sequence = c.sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id: c.id,
            sequence: c.sequence,
            log_time: m.log_time_ns,
            publish_time: m.publish_time_ns,
        };
        mcap.write_to_known_channel(&header, &m.data)?;
    }
    mcap.finish()
        .with_context(|| format!("cannot finish {}", tmp.display()))?;
    drop(mcap);
    std::fs::rename(&tmp, path).with_context(|| format!("cannot replace {}", path.display()))?;
    Ok(())
}

impl BagWriter {
    /// The bag of a recorder: a new one in `dir`, or (`resume`) the next file of the one there,
    /// with a channel for every topic of [`crate::protocol::topics::bag_topics`], in its order.
    pub fn for_recording(dir: &Path, resume: bool) -> Result<Self> {
        let mut writer = if resume {
            BagWriter::resume(dir)?
        } else {
            BagWriter::create(dir)?
        };
        for t in crate::protocol::topics::bag_topics() {
            writer.add_topic(t)?;
        }
        Ok(writer)
    }

    /// Creates `dir` (which must not exist yet, or be empty) with `<name>_0.mcap` in it.
    pub fn create(dir: &Path) -> Result<Self> {
        if dir.exists() {
            let empty = std::fs::read_dir(dir)
                .map(|mut d| d.next().is_none())
                .unwrap_or(false);
            ensure!(
                empty,
                "{} already exists and is not empty: choose another run id",
                dir.display()
            );
        }
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        Self::open(dir, 0, Vec::new(), BTreeMap::new(), Vec::new())
    }

    /// Continues the bag in `dir` (a recorder restarted mid-episode): repairs a file the
    /// previous recorder left cut off, and opens the next file, `<name>_<n>.mcap`. The channels
    /// are added again with [`Self::add_topic`]; [`Self::earlier_messages`] says what the earlier
    /// files hold.
    pub fn resume(dir: &Path) -> Result<Self> {
        let files = storage_files(dir)?;
        let mut earlier = Vec::new();
        let mut counts: BTreeMap<String, u64> = BTreeMap::new();
        let mut next = 0;
        for path in &files {
            let index = file_index(path)
                .filter(|_| path.extension().is_some_and(|e| e == "mcap"))
                .with_context(|| {
                    format!(
                        "{} is not a file of a ridematch bag (<name>_<index>.mcap)",
                        path.display()
                    )
                })?;
            let contents = read_mcap(path)?;
            if contents.truncated.is_some() {
                repair(path, &contents.messages)?;
            }
            for m in &contents.messages {
                *counts.entry(m.topic.clone()).or_default() += 1;
            }
            let name = path.file_name().expect("a file").to_string_lossy().into();
            earlier.push(FileInfo::of(name, &contents.messages));
            next = next.max(index + 1);
        }
        // An earlier restart's gaps stay in `metadata.yaml` next to this one's.
        let gaps = recorded_gaps(dir)?;
        Self::open(dir, next, earlier, counts, gaps)
    }

    fn open(
        dir: &Path,
        index: u64,
        earlier: Vec<FileInfo>,
        earlier_counts: BTreeMap<String, u64>,
        gaps: Vec<(u32, u32)>,
    ) -> Result<Self> {
        let file_name = storage_file_name(dir, index);
        let mcap = start_mcap(&dir.join(&file_name))?;
        let w = BagWriter {
            dir: dir.to_path_buf(),
            index,
            file_name,
            mcap: Some(mcap),
            channels: Vec::new(),
            first_ns: None,
            last_ns: 0,
            last_flush: Instant::now(),
            flush_interval: Duration::from_millis(200),
            earlier,
            earlier_counts,
            gaps,
            topics: Vec::new(),
            max_file_duration_ns: None,
            split_at_ns: None,
        };
        w.write_metadata()?;
        Ok(w)
    }

    /// Messages the files before the current one hold (0 for a new bag).
    pub fn earlier_messages(&self) -> u64 {
        self.earlier.iter().map(|f| f.count).sum()
    }

    /// The current file's name (`<name>_<index>.mcap`).
    pub fn file_name(&self) -> &str {
        &self.file_name
    }

    /// Notes that the bag lacks ticks `first..=last` (kept in `metadata.yaml`'s `custom_data` as
    /// `ridematch_gaps`, written at once).
    pub fn record_gap(&mut self, first: u32, last: u32) -> Result<()> {
        self.gaps.push((first, last));
        self.write_metadata()
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Adds a channel for `topic` with its schema; returns the channel index for [`Self::write`].
    pub fn add_topic(&mut self, topic: &'static Topic) -> Result<usize> {
        let mcap = self.mcap.as_mut().context("bag already finished")?;
        self.channels.push(add_channel(mcap, topic)?);
        self.topics.push(topic);
        Ok(self.channels.len() - 1)
    }

    /// Splits the bag into files of at most `seconds` of log time each, cut at multiples of it
    /// (`<name>_0.mcap` holds [0, s), the next [s, 2s), …; a sample that comes late goes into the
    /// file being written), as `ros2 bag record --max-bag-duration` does.
    pub fn split_every(&mut self, seconds: u32) {
        self.max_file_duration_ns = (seconds > 0).then(|| seconds as u64 * 1_000_000_000);
    }

    /// Finishes the current file and continues in the next, with the same channels.
    fn split(&mut self) -> Result<()> {
        let mut mcap = self.mcap.take().context("bag already finished")?;
        mcap.finish().context("cannot finish the MCAP file")?;
        drop(mcap);
        self.index += 1;
        let next = storage_file_name(&self.dir, self.index);
        self.earlier.push(FileInfo {
            name: std::mem::replace(&mut self.file_name, next),
            first_ns: self.first_ns.take(),
            last_ns: std::mem::take(&mut self.last_ns),
            count: self.channels.iter().map(|c| c.count).sum(),
        });
        let mut mcap = start_mcap(&self.dir.join(&self.file_name))?;
        let mut channels = Vec::with_capacity(self.topics.len());
        for (t, old) in self.topics.iter().zip(&self.channels) {
            *self.earlier_counts.entry(old.topic.clone()).or_default() += old.count;
            channels.push(add_channel(&mut mcap, t)?);
        }
        self.channels = channels;
        self.mcap = Some(mcap);
        self.write_metadata()
    }

    /// Writes one serialised message (CDR with encapsulation header): `log_time_ns` is when it
    /// belongs on the bag's timeline (simulated time), `publish_time_ns` when it arrived (wall).
    pub fn write(
        &mut self,
        channel: usize,
        log_time_ns: u64,
        publish_time_ns: u64,
        cdr: &[u8],
    ) -> Result<()> {
        if let Some(d) = self.max_file_duration_ns {
            let boundary = (log_time_ns / d + 1) * d;
            match self.split_at_ns {
                Some(at) if log_time_ns >= at => {
                    self.split()?;
                    self.split_at_ns = Some(boundary);
                }
                None => self.split_at_ns = Some(boundary),
                _ => {}
            }
        }
        let c = self
            .channels
            .get_mut(channel)
            .context("unknown channel index")?;
        c.sequence = c.sequence.wrapping_add(1);
        c.count += 1;
        let header = mcap::records::MessageHeader {
            channel_id: c.id,
            sequence: c.sequence,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        self.mcap
            .as_mut()
            .context("bag already finished")?
            .write_to_known_channel(&header, cdr)?;
        self.first_ns = Some(self.first_ns.map_or(log_time_ns, |f| f.min(log_time_ns)));
        self.last_ns = self.last_ns.max(log_time_ns);
        if self.last_flush.elapsed() >= self.flush_interval {
            self.flush()?;
        }
        Ok(())
    }

    /// Closes the current chunk and pushes it to the file: everything written so far survives a kill.
    pub fn flush(&mut self) -> Result<()> {
        self.mcap
            .as_mut()
            .context("bag already finished")?
            .flush()?;
        self.last_flush = Instant::now();
        Ok(())
    }

    /// Writes the `rosbag2` metadata record, the summary and the final `metadata.yaml`.
    pub fn finish(mut self) -> Result<PathBuf> {
        let info = self.bagfile_information();
        let mut mcap = self.mcap.take().context("bag already finished")?;
        mcap.write_metadata(&mcap::records::Metadata {
            name: "rosbag2".into(),
            metadata: BTreeMap::from([
                ("ROS_DISTRO".to_string(), ROS_DISTRO.to_string()),
                ("serialized_metadata".to_string(), info),
            ]),
        })
        .context("cannot write the rosbag2 metadata record")?;
        mcap.finish().context("cannot finish the MCAP file")?;
        drop(mcap);
        self.write_metadata()?;
        Ok(self.dir.clone())
    }

    /// Messages per topic the bag holds (all its files).
    pub fn counts(&self) -> Vec<(String, u64)> {
        self.channels
            .iter()
            .map(|c| {
                let earlier = self.earlier_counts.get(&c.topic).copied().unwrap_or(0);
                (c.topic.clone(), c.count + earlier)
            })
            .collect()
    }

    /// The body of rosbag2's `metadata.yaml` (version 8; QoS as an embedded YAML string), i.e.
    /// what goes under `rosbag2_bagfile_information:` (and, unindented, into the MCAP record).
    fn bagfile_information(&self) -> String {
        let current = FileInfo {
            name: self.file_name.clone(),
            first_ns: self.first_ns,
            last_ns: self.last_ns,
            count: self.channels.iter().map(|c| c.count).sum(),
        };
        let files: Vec<&FileInfo> = self.earlier.iter().chain([&current]).collect();
        let start = files.iter().filter_map(|f| f.first_ns).min().unwrap_or(0);
        let end = files.iter().map(|f| f.last_ns).max().unwrap_or(0);
        let total: u64 = files.iter().map(|f| f.count).sum();
        let mut y = format!("version: {METADATA_VERSION}\nstorage_identifier: mcap\n");
        y += &format!(
            "duration:\n  nanoseconds: {}\nstarting_time:\n  nanoseconds_since_epoch: {start}\n",
            end.saturating_sub(start)
        );
        y += &format!("message_count: {total}\ntopics_with_message_count:\n");
        for c in &self.channels {
            y += &format!(
                "  - topic_metadata:\n      name: {}\n      type: {}\n      serialization_format: cdr\n      offered_qos_profiles: {}\n      type_description_hash: {}\n    message_count: {}\n",
                c.topic,
                c.ros_type,
                yaml_quoted(&c.qos_yaml),
                c.type_hash,
                c.count + self.earlier_counts.get(&c.topic).copied().unwrap_or(0)
            );
        }
        y += "compression_format: \"\"\ncompression_mode: \"\"\n";
        y += "relative_file_paths:\n";
        for f in &files {
            y += &format!("  - {}\n", f.name);
        }
        y += "files:\n";
        for f in &files {
            let first = f.first_ns.unwrap_or(start);
            y += &format!(
                "  - path: {}\n    starting_time:\n      nanoseconds_since_epoch: {first}\n    duration:\n      nanoseconds: {}\n    message_count: {}\n",
                f.name,
                f.last_ns.saturating_sub(first),
                f.count
            );
        }
        y += &format!(
            "custom_data:\n  ridematch_version: {}\n",
            yaml_quoted(env!("CARGO_PKG_VERSION"))
        );
        if !self.gaps.is_empty() {
            let gaps: Vec<String> = self.gaps.iter().map(|(a, b)| format!("{a}-{b}")).collect();
            y += &format!("  ridematch_gaps: {}\n", yaml_quoted(&gaps.join(",")));
        }
        y += &format!("ros_distro: {ROS_DISTRO}\n");
        y
    }

    /// Writes `metadata.yaml` atomically (a reader never sees half of it).
    fn write_metadata(&self) -> Result<()> {
        let mut y = String::from("rosbag2_bagfile_information:\n");
        for line in self.bagfile_information().lines() {
            y += "  ";
            y += line;
            y += "\n";
        }
        let tmp = self.dir.join("metadata.yaml.tmp");
        std::fs::write(&tmp, y)?;
        std::fs::rename(&tmp, self.dir.join("metadata.yaml"))?;
        Ok(())
    }
}

/// The rosbag2 metadata version written: Jazzy's (type hashes, custom data, distro).
pub const METADATA_VERSION: u32 = 8;
/// The ROS 2 distribution whose bag layout and type hashes the bags follow.
pub const ROS_DISTRO: &str = "jazzy";

/// A YAML double-quoted scalar.
fn yaml_quoted(s: &str) -> String {
    let mut out = String::from("\"");
    for ch in s.chars() {
        match ch {
            '"' => out += "\\\"",
            '\\' => out += "\\\\",
            '\n' => out += "\\n",
            c => out.push(c),
        }
    }
    out + "\""
}

/// The 8 bytes that open and close every MCAP file.
const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// One message read back from a bag.
#[derive(Debug, Clone)]
pub struct BagMessage {
    pub topic: String,
    pub ros_type: String,
    pub log_time_ns: u64,
    /// When it arrived (wall clock; for sqlite3 bags, the log time).
    pub publish_time_ns: u64,
    /// CDR with encapsulation header.
    pub data: Vec<u8>,
}

/// What [`read_bag`] found.
#[derive(Debug)]
pub struct BagContents {
    /// The storage files read, in order (`.mcap` files, or one `.db3` of a rosbag2 sqlite3 bag).
    pub files: Vec<PathBuf>,
    /// In file order (the order the recorder received them).
    pub messages: Vec<BagMessage>,
    /// A file ended early (recorder killed): everything up to its last complete chunk was read.
    pub truncated: Option<String>,
}

/// The storage files of a bag, in order: a directory's `.mcap` files (ours: `<name>_0.mcap`,
/// `<name>_1.mcap`… by index) or its one `.db3` (rosbag2's sqlite3 storage, e.g. what
/// `rosbags-convert --dst-storage sqlite3` makes of ours), or such a file itself.
pub fn storage_files(bag: &Path) -> Result<Vec<PathBuf>> {
    let is_storage = |p: &Path| p.extension().is_some_and(|e| e == "mcap" || e == "db3");
    if bag.exists() && !bag.is_dir() && !bag.is_file() {
        bail!("{} is not a regular file or a directory", bag.display());
    }
    if bag.is_file() {
        ensure!(
            is_storage(bag),
            "{} is not a bag: expected a bag directory, an .mcap or a .db3 file",
            bag.display()
        );
        return Ok(vec![bag.to_path_buf()]);
    }
    ensure!(
        bag.is_dir(),
        "{} is neither a bag directory nor an .mcap or .db3 file",
        bag.display()
    );
    // Regular files only: a FIFO or device named like a bag file would block the reader.
    let mut files: Vec<PathBuf> = std::fs::read_dir(bag)?
        .filter_map(|e| e.ok())
        .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
        .map(|e| e.path())
        .filter(|p| is_storage(p))
        .collect();
    // By index, so `_10` follows `_9`; names without one by name.
    files.sort_by_key(|p| (file_index(p), p.clone()));
    let db3 = files
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "db3"))
        .count();
    match (files.len(), db3) {
        (0, _) => bail!("{} holds no .mcap or .db3 file", bag.display()),
        (1, _) | (_, 0) => Ok(files),
        (n, _) => bail!(
            "{} holds {n} storage files, {db3} of them sqlite3: pass one of them",
            bag.display()
        ),
    }
}

/// Finds the first `.mcap` of a bag directory (or takes an `.mcap` path).
pub fn mcap_file(bag: &Path) -> Result<PathBuf> {
    let path = storage_files(bag)?.remove(0);
    ensure!(
        path.extension().is_some_and(|e| e == "mcap"),
        "{} is not an MCAP file",
        path.display()
    );
    Ok(path)
}

/// Reads a rosbag2 sqlite3 storage file: every message in insertion order (rosbag2 inserts in
/// the order it receives), with its topic and type from the `topics` table.
fn read_db3(path: &Path) -> Result<BagContents> {
    use rusqlite::{Connection, OpenFlags};
    let db = Connection::open_with_flags(path, OpenFlags::SQLITE_OPEN_READ_ONLY)
        .with_context(|| format!("cannot open {} as sqlite3", path.display()))?;
    let mut stmt = db
        .prepare(
            "SELECT topics.name, topics.type, messages.timestamp, messages.data \
             FROM messages JOIN topics ON messages.topic_id = topics.id ORDER BY messages.id",
        )
        .with_context(|| format!("{} is not a rosbag2 sqlite3 bag", path.display()))?;
    let rows = stmt.query_map([], |row| {
        Ok(BagMessage {
            topic: row.get(0)?,
            ros_type: row.get(1)?,
            log_time_ns: row.get::<_, i64>(2)?.max(0) as u64,
            publish_time_ns: row.get::<_, i64>(2)?.max(0) as u64,
            data: row.get(3)?,
        })
    })?;
    let mut messages = Vec::new();
    for row in rows {
        messages.push(row.with_context(|| format!("a damaged row in {}", path.display()))?);
    }
    Ok(BagContents {
        files: vec![path.to_path_buf()],
        messages,
        truncated: None,
    })
}

/// The tick ranges `metadata.yaml` says the bag lacks (`custom_data.ridematch_gaps`, written by
/// [`BagWriter::record_gap`]); none when the bag has no metadata yet.
fn recorded_gaps(dir: &Path) -> Result<Vec<(u32, u32)>> {
    let path = dir.join("metadata.yaml");
    if !path.exists() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let docs = yaml_rust2::YamlLoader::load_from_str(&text)
        .with_context(|| format!("{} is not YAML", path.display()))?;
    let listed = docs.first().and_then(|d| {
        d["rosbag2_bagfile_information"]["custom_data"]["ridematch_gaps"]
            .as_str()
            .map(str::to_owned)
    });
    let Some(listed) = listed else {
        return Ok(Vec::new());
    };
    listed
        .split(',')
        .map(|range| {
            range
                .split_once('-')
                .and_then(|(a, b)| Some((a.parse().ok()?, b.parse().ok()?)))
                .with_context(|| {
                    format!(
                        "{}: ridematch_gaps holds {range:?}, not FIRST-LAST ticks",
                        path.display()
                    )
                })
        })
        .collect()
}

/// What is wrong with a bag's `metadata.yaml` given what its storage file held: missing, not a
/// regular file, not rosbag2 metadata, or counting other messages than were read. Empty = fine.
/// (A bare `.mcap` or `.db3` file has no metadata to check.)
pub fn metadata_problems(bag: &Path, contents: &BagContents) -> Vec<String> {
    if !bag.is_dir() {
        return Vec::new();
    }
    let path = bag.join("metadata.yaml");
    if !path.exists() {
        return vec![format!("{} is missing", path.display())];
    }
    if !path.is_file() {
        return vec![format!("{} is not a regular file", path.display())];
    }
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) => return vec![format!("cannot read {}: {e}", path.display())],
    };
    let docs = match yaml_rust2::YamlLoader::load_from_str(&text) {
        Ok(d) => d,
        Err(e) => return vec![format!("{} is not YAML: {e}", path.display())],
    };
    let info = &docs
        .first()
        .map(|d| d["rosbag2_bagfile_information"].clone());
    let Some(info) = info.as_ref().filter(|i| !i.is_badvalue()) else {
        return vec![format!(
            "{} has no rosbag2_bagfile_information",
            path.display()
        )];
    };
    let mut problems = Vec::new();
    if info["version"].as_i64().is_none() {
        problems.push(format!("{} has no version", path.display()));
    }
    match info["message_count"].as_i64() {
        Some(n) if n as usize == contents.messages.len() => {}
        Some(n) => problems.push(format!(
            "{} counts {n} messages, the storage file holds {}",
            path.display(),
            contents.messages.len()
        )),
        None => problems.push(format!("{} has no message_count", path.display())),
    }
    for file in &contents.files {
        let file = file
            .file_name()
            .map(|f| f.to_string_lossy().to_string())
            .unwrap_or_default();
        let listed = info["relative_file_paths"]
            .as_vec()
            .is_some_and(|v| v.iter().any(|p| p.as_str() == Some(file.as_str())));
        if !listed {
            problems.push(format!("{} does not list {file}", path.display()));
        }
    }
    problems
}

/// Reads every message of a bag (MCAP, or rosbag2 sqlite3) in file order, file after file. A
/// damaged or cut-off tail is reported in [`BagContents::truncated`], not an error, as long as the
/// file starts as an MCAP file.
pub fn read_bag(bag: &Path) -> Result<BagContents> {
    let files = storage_files(bag)?;
    if files[0].extension().is_some_and(|e| e == "db3") {
        return read_db3(&files[0]);
    }
    let mut all = BagContents {
        files: Vec::new(),
        messages: Vec::new(),
        truncated: None,
    };
    let several = files.len() > 1;
    for path in files {
        let c = read_mcap(&path)?;
        all.messages.extend(c.messages);
        if all.truncated.is_none() {
            all.truncated = c.truncated.map(|t| {
                if several {
                    format!("{}: {t}", path.display())
                } else {
                    t
                }
            });
        }
        all.files.push(path);
    }
    Ok(all)
}

/// Reads one MCAP file (see [`read_bag`]).
fn read_mcap(path: &Path) -> Result<BagContents> {
    let buf = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    ensure!(
        buf.starts_with(MCAP_MAGIC),
        "{} is not an MCAP file (it does not start with the MCAP magic)",
        path.display()
    );
    let stream = mcap::MessageStream::new_with_options(
        &buf,
        enumset::enum_set!(mcap::read::Options::IgnoreEndMagic),
    )
    .with_context(|| format!("{} is not an MCAP file", path.display()))?;
    let mut messages = Vec::new();
    let mut truncated = None;
    for m in stream {
        match m {
            Ok(m) => messages.push(BagMessage {
                topic: m.channel.topic.clone(),
                ros_type: m
                    .channel
                    .schema
                    .as_ref()
                    .map(|s| s.name.clone())
                    .unwrap_or_default(),
                log_time_ns: m.log_time,
                publish_time_ns: m.publish_time,
                data: m.data.into_owned(),
            }),
            Err(e) => {
                truncated = Some(e.to_string());
                break;
            }
        }
    }
    if truncated.is_none() && !buf.ends_with(MCAP_MAGIC) {
        truncated = Some("the file has no footer (the recorder did not finish)".into());
    }
    Ok(BagContents {
        files: vec![path.to_path_buf()],
        messages,
        truncated,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::msgs::{cdr_encode, rosgraph_msgs, stamp};
    use crate::protocol::topics;

    fn clock(t: u32) -> Vec<u8> {
        cdr_encode(&rosgraph_msgs::Clock { clock: stamp(t) }).unwrap()
    }

    /// A recorder killed after tick 2 (file 0 cut off), restarted: file 0 is repaired, the next
    /// one continues, and the bag reads as one with every message in order.
    #[test]
    fn a_resumed_bag_repairs_the_cut_off_file_and_reads_as_one() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("run");
        let mut w = BagWriter::create(&dir).unwrap();
        let c = w.add_topic(&topics::CLOCK).unwrap();
        for t in 0..3 {
            w.write(c, t as u64 * 1_000_000_000, 7, &clock(t)).unwrap();
        }
        w.flush().unwrap();
        // kill -9: nothing more reaches the file (no summary, no footer).
        std::mem::forget(w);
        let cut = read_bag(&dir).unwrap();
        assert!(cut.truncated.is_some() && cut.messages.len() == 3);

        let mut w = BagWriter::resume(&dir).unwrap();
        assert_eq!(w.file_name(), "run_1.mcap");
        assert_eq!(w.earlier_messages(), 3);
        let c = w.add_topic(&topics::CLOCK).unwrap();
        w.record_gap(3, 5).unwrap();
        for t in 6..8 {
            w.write(c, t as u64 * 1_000_000_000, 9, &clock(t)).unwrap();
        }
        w.finish().unwrap();

        assert!(std::fs::read(dir.join("run_0.mcap"))
            .unwrap()
            .ends_with(MCAP_MAGIC));
        let bag = read_bag(&dir).unwrap();
        assert!(bag.truncated.is_none(), "{:?}", bag.truncated);
        assert_eq!(bag.files.len(), 2);
        let times: Vec<u64> = bag
            .messages
            .iter()
            .map(|m| m.log_time_ns / 1_000_000_000)
            .collect();
        assert_eq!(times, [0, 1, 2, 6, 7]);
        assert_eq!(
            bag.messages[0].publish_time_ns, 7,
            "the repair keeps receive times"
        );
        assert!(
            metadata_problems(&dir, &bag).is_empty(),
            "{:?}",
            metadata_problems(&dir, &bag)
        );
        let meta = std::fs::read_to_string(dir.join("metadata.yaml")).unwrap();
        assert!(
            meta.contains("    - run_0.mcap\n    - run_1.mcap\n"),
            "{meta}"
        );
        assert!(meta.contains("message_count: 5\n"), "{meta}");
        assert!(meta.contains("ridematch_gaps: \"3-5\""), "{meta}");

        // Another restart continues after the last file and keeps the earlier gap next to its
        // own; `_10` sorts after `_9`.
        let mut w = BagWriter::resume(&dir).unwrap();
        assert_eq!(w.file_name(), "run_2.mcap");
        w.record_gap(8, 9).unwrap();
        let meta = std::fs::read_to_string(dir.join("metadata.yaml")).unwrap();
        assert!(meta.contains("ridematch_gaps: \"3-5,8-9\""), "{meta}");
        drop(w);
        std::fs::write(
            dir.join("metadata.yaml"),
            meta.replace("3-5,8-9", "3-5,eight"),
        )
        .unwrap();
        let bad = BagWriter::resume(&dir).err().expect("malformed gaps");
        assert!(format!("{bad:#}").contains("\"eight\""), "{bad:#}");
        let mut names: Vec<PathBuf> = (0..11)
            .map(|i| PathBuf::from(format!("b_{i}.mcap")))
            .collect();
        names.sort_by_key(|p| (file_index(p), p.clone()));
        assert_eq!(names[10], PathBuf::from("b_10.mcap"));
    }
}

#[cfg(test)]
mod split_tests {
    use super::*;
    use crate::protocol::msgs::{cdr_encode, rosgraph_msgs, stamp};
    use crate::protocol::topics;

    #[test]
    fn a_bag_split_every_2_s_holds_each_span_in_its_own_file_and_reads_as_one() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("day");
        let mut w = BagWriter::create(&dir).unwrap();
        let c = w.add_topic(&topics::CLOCK).unwrap();
        w.split_every(2);
        for t in 0..7u32 {
            let cdr = cdr_encode(&rosgraph_msgs::Clock { clock: stamp(t) }).unwrap();
            w.write(c, t as u64 * 1_000_000_000, 0, &cdr).unwrap();
        }
        w.finish().unwrap();
        let bag = read_bag(&dir).unwrap();
        let names: Vec<String> = bag
            .files
            .iter()
            .map(|f| f.file_name().unwrap().to_string_lossy().into())
            .collect();
        assert_eq!(
            names,
            ["day_0.mcap", "day_1.mcap", "day_2.mcap", "day_3.mcap"]
        );
        assert!(bag.truncated.is_none());
        assert_eq!(bag.messages.len(), 7);
        for f in &bag.files {
            let one = read_bag(f).unwrap();
            assert!(one.truncated.is_none(), "{} is finished", f.display());
            let spans: Vec<u64> = one
                .messages
                .iter()
                .map(|m| m.log_time_ns / 2_000_000_000)
                .collect();
            assert!(
                spans.windows(2).all(|w| w[0] == w[1]),
                "{} holds one span",
                f.display()
            );
        }
        assert!(metadata_problems(&dir, &bag).is_empty());
        let meta = std::fs::read_to_string(dir.join("metadata.yaml")).unwrap();
        assert!(meta.contains("message_count: 7\n"), "{meta}");
    }
}
