//! The journal: every change to the sessions that a checkpoint would hold — a session created,
//! an accepted `ReportReturn`, a failed candidate (see `Engine::fail_candidate`), a session closed
//! or expired — appended to a log beside the checkpoint before it is applied and acknowledged, so
//! that a crash between two checkpoints (or before the first) loses nothing acknowledged.
//!
//! Files: `<checkpoint>.returns.<k>.jsonl`, one JSON record per line. A checkpoint first switches
//! appends to file `k + 1` (while no session is being created or closed), then snapshots every
//! session, and once the snapshot is renamed into place deletes the files `≤ k`: every record in
//! them was applied before the snapshot (a record is appended and applied under its session's
//! lock — or, for a creation or a close, under the lock the switch takes — and the snapshot takes
//! the session's lock after the switch). Records in newer files may or may not be in the
//! snapshot; each session stores the sequence number of the last record it applied
//! (`journal_seq`) and [`Engine::resume`] replays only the later ones, in order — exactly what the
//! lost process would have done, since the learner state (its RNG included) is in the checkpoint.
//!
//! Sequence numbers never repeat: they increase across files, checkpoints and restarts (a resumed
//! engine continues after the largest number its checkpoint and journal hold, the checkpoint
//! stores the counter itself, see `CheckpointFile::journal_seq`). Each record of a session also
//! names the session's previous record (`prev`), so the replay checks that a session's records
//! form one unbroken chain from its checkpointed state: a record it cannot place (a gap, a
//! session it has never heard of, a return that does not fit the generation) makes `--resume`
//! refuse to start, naming the record, instead of silently dropping it.
//!
//! What is durable when: a record is in the kernel (`write(2)`) before the call is acknowledged,
//! which a killed process (SIGKILL, a panic, the OOM killer) cannot lose; the checkpoint writer
//! `fsync`s the journal at least every second, so a power loss loses at most the last second. A
//! record that cannot be written (disk full) fails the call with `UNAVAILABLE` and nothing is
//! applied; a torn last line is skipped on replay.
//!
//! [`Engine::resume`]: super::Engine::resume

use serde::{Deserialize, Serialize};
use std::fs::{File, OpenOptions};
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

/// What a journal record says happened.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub(super) enum Event {
    /// A return was accepted, or (with `failed`) a candidate failed. Records without an `event`
    /// (written before creations and closes were journaled) are returns.
    #[default]
    Return,
    /// A session was created; `state` holds it as a checkpoint would.
    Created,
    /// A session was closed (`CloseSession`, or idle expiry after its save).
    Closed,
}

/// One journal record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct Record {
    /// Position in the journal, increasing across files and restarts; never repeated.
    pub(super) seq: u64,
    /// What happened.
    #[serde(default)]
    pub(super) event: Event,
    /// The session.
    pub(super) session: String,
    /// The sequence number of the session's previous record (its `journal_seq` before this
    /// one; for a creation, none). `None` in journals written before the chain was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(super) prev: Option<u64>,
    /// The episode that reported (for people reading the file).
    #[serde(default)]
    pub(super) episode: String,
    /// The candidate it rolled out (`None`: an external session).
    #[serde(default)]
    pub(super) candidate: Option<usize>,
    /// The generation it rolled out.
    #[serde(default)]
    pub(super) generation: u64,
    /// The return accepted (0 for a failed candidate).
    #[serde(rename = "return", default)]
    pub(super) episode_return: f64,
    /// A candidate that failed (its action could not be formed): why. Absent for a return.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(super) failed: Option<String>,
    /// A created session, serialized as in a checkpoint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(super) state: Option<serde_json::Value>,
}

impl Record {
    /// A record of `event` for `session` with nothing else filled in.
    pub(super) fn new(event: Event, session: &str) -> Record {
        Record {
            seq: 0,
            event,
            session: session.to_string(),
            prev: None,
            episode: String::new(),
            candidate: None,
            generation: 0,
            episode_return: 0.0,
            failed: None,
            state: None,
        }
    }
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

/// Whether `checkpoint` has journal files (something a resume would replay).
pub(super) fn exists(checkpoint: &Path) -> bool {
    !files(checkpoint).is_empty()
}

/// Whether every journal file of `checkpoint` is empty (a run that recorded nothing).
pub(super) fn all_empty(checkpoint: &Path) -> bool {
    files(checkpoint).iter().all(|(_, path)| std::fs::metadata(path).is_ok_and(|m| m.len() == 0))
}

/// Deletes `checkpoint`'s journal files (only ever called when they are all empty).
pub(super) fn remove_empty(checkpoint: &Path) {
    for (_, path) in files(checkpoint) {
        if std::fs::metadata(&path).is_ok_and(|m| m.len() == 0) {
            let _ = std::fs::remove_file(&path);
        }
    }
}

/// Moves `checkpoint`'s journal files into `dir` (a fresh start keeps an earlier run's files
/// out of its own journal); returns the paths they were moved to.
pub(super) fn move_files(checkpoint: &Path, dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut moved = Vec::new();
    for (_, path) in files(checkpoint) {
        let to = dir.join(path.file_name().unwrap_or_default());
        std::fs::rename(&path, &to)?;
        moved.push(to);
    }
    Ok(moved)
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

    /// Whether the journal's file can be written again after a failed append: writes a line
    /// break (which ends a torn line, and which the reader skips as an empty line) and syncs it.
    pub(super) fn probe(&mut self) -> std::io::Result<()> {
        self.file.write_all(b"\n")?;
        self.torn = false;
        self.file.sync_data()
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
