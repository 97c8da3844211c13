//! The return journal: every accepted `ReportReturn` (and every failed candidate, see
//! `Engine::fail_candidate`) appended to a log beside the checkpoint before it is applied, so
//! that a crash between two checkpoints loses no acknowledged return.
//!
//! Files: `<checkpoint>.returns.<k>.jsonl`, one JSON record per line. A checkpoint first switches
//! appends to file `k + 1`, then snapshots every session, and once the snapshot is renamed into
//! place deletes the files `≤ k`: every record in them was applied before the snapshot (a record
//! is appended and applied under its session's lock, and the snapshot takes that lock after the
//! switch). Records in newer files may or may not be in the snapshot; each session stores the
//! sequence number of the last record it applied (`journal_seq`) and [`Engine::resume`] replays
//! only the later ones, in order — exactly what the lost process would have done, since the
//! learner state (its RNG included) is in the checkpoint.
//!
//! What is durable when: a record is in the kernel (`write(2)`) before the return is
//! acknowledged, which a killed process (SIGKILL, a panic, the OOM killer) cannot lose; the
//! checkpoint writer `fsync`s the journal at least every second, so a power loss loses at most
//! the last second of returns. A record that cannot be written (disk full) fails the report
//! with `UNAVAILABLE` and the return is not applied; a torn last line is skipped on replay.
//!
//! [`Engine::resume`]: super::Engine::resume

use serde::{Deserialize, Serialize};
use std::fs::{File, OpenOptions};
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

/// One accepted return.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct Record {
    /// Position in the journal, increasing across files and restarts.
    pub(super) seq: u64,
    /// The session.
    pub(super) session: String,
    /// The episode that reported (for people reading the file).
    pub(super) episode: String,
    /// The candidate it rolled out (`None`: an external session).
    pub(super) candidate: Option<usize>,
    /// The generation it rolled out.
    pub(super) generation: u64,
    /// The return accepted (0 for a failed candidate).
    #[serde(rename = "return")]
    pub(super) episode_return: f64,
    /// A candidate that failed (its action could not be formed): why. Absent for a return.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(super) failed: Option<String>,
}

/// The open journal: appends go to file `index`.
pub(super) struct Journal {
    checkpoint: PathBuf,
    index: u64,
    file: File,
    /// The last append failed, possibly half-way: the next one starts a new line.
    torn: bool,
}

/// `<checkpoint>.returns.<index>.jsonl`.
fn file_name(checkpoint: &Path, index: u64) -> PathBuf {
    let name = checkpoint.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    checkpoint.with_file_name(format!("{name}.returns.{index}.jsonl"))
}

/// The journal files of `checkpoint` and their indices, in order.
fn files(checkpoint: &Path) -> Vec<(u64, PathBuf)> {
    let name = checkpoint.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let prefix = format!("{name}.returns.");
    let dir = checkpoint.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let mut found: Vec<(u64, PathBuf)> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|entry| {
            let file = entry.file_name().to_string_lossy().into_owned();
            let index = file.strip_prefix(&prefix)?.strip_suffix(".jsonl")?.parse().ok()?;
            Some((index, entry.path()))
        })
        .collect();
    found.sort();
    found
}

fn open_append(path: &Path) -> std::io::Result<File> {
    OpenOptions::new().create(true).append(true).open(path)
}

impl Journal {
    /// Opens a new journal file after every existing one of `checkpoint`.
    pub(super) fn open(checkpoint: &Path) -> std::io::Result<Journal> {
        let index = files(checkpoint).last().map_or(0, |(i, _)| i + 1);
        let file = open_append(&file_name(checkpoint, index))?;
        Ok(Journal { checkpoint: checkpoint.to_path_buf(), index, file, torn: false })
    }

    /// Appends `record` (one `write(2)` of one line; no fsync).
    pub(super) fn append(&mut self, record: &Record) -> std::io::Result<()> {
        let mut line = if self.torn { b"\n".to_vec() } else { Vec::new() };
        serde_json::to_writer(&mut line, record).map_err(std::io::Error::other)?;
        line.push(b'\n');
        let written = self.file.write_all(&line);
        self.torn = written.is_err();
        written
    }

    /// Sends appends to a new file from now on; returns the index of the previous one (which,
    /// with every older file, [`Journal::remove_through`] deletes once a checkpoint holds them).
    pub(super) fn rotate(&mut self) -> std::io::Result<u64> {
        let next = open_append(&file_name(&self.checkpoint, self.index + 1))?;
        let old = std::mem::replace(&mut self.file, next);
        let _ = old.sync_data();
        self.index += 1;
        self.torn = false;
        Ok(self.index - 1)
    }

    /// Deletes the journal files `≤ index`.
    pub(super) fn remove_through(&self, index: u64) {
        for (i, path) in files(&self.checkpoint) {
            if i <= index
                && let Err(e) = std::fs::remove_file(&path)
            {
                tracing::warn!(path = %path.display(), "cannot remove a journal file a checkpoint holds: {e}");
            }
        }
    }

    /// Makes the appends so far durable.
    pub(super) fn sync(&self) -> std::io::Result<()> {
        self.file.sync_data()
    }
}

/// Every record of `checkpoint`'s journal files in sequence order, and how many lines could not
/// be read (a line torn by a crash or a full disk).
pub(super) fn read(checkpoint: &Path) -> (Vec<Record>, usize) {
    let mut records = Vec::new();
    let mut bad = 0;
    for (_, path) in files(checkpoint) {
        let Ok(file) = File::open(&path) else {
            bad += 1;
            continue;
        };
        for line in std::io::BufReader::new(file).split(b'\n') {
            let Ok(line) = line else {
                bad += 1;
                break;
            };
            if line.iter().all(u8::is_ascii_whitespace) {
                continue;
            }
            match serde_json::from_slice::<Record>(&line) {
                Ok(r) => records.push(r),
                Err(_) => bad += 1,
            }
        }
    }
    records.sort_by_key(|r| r.seq);
    (records, bad)
}
