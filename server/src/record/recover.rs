//! Finishing the recordings that an earlier run left unfinished (SIGKILL, a crash, a power cut).
//!
//! A file cut by a crash has no summary and no footer, and readers that start from the footer —
//! the Python `mcap` reader in its default (log-time) order, tools that seek — find nothing in
//! it. [`finish_abandoned`] (run by [`Recorder::start`] before the new run's first file is
//! opened) rewrites each such file whole, with its summary, indexes and footer, keeping every
//! record of its complete chunks.
//!
//! How a file is known to be abandoned: the writer holds an exclusive lock (`flock`) on every
//! file while it writes it, from before its first byte until it is finished; the operating
//! system releases the lock when the process dies, however it dies. A file whose lock can be
//! taken and that has no footer is therefore unfinished and abandoned. A file whose lock is held
//! — this run's, or another live server's writing to the same directory — is never touched.

use super::*;
use std::borrow::Cow;
use std::fs::{self, File, OpenOptions, TryLockError};
use std::io::{self, BufWriter, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use mcap::records::{Header, Metadata, Record};

/// What [`finish_abandoned_file`] did with one file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FinishOutcome {
    /// The file was unfinished and abandoned: it was rewritten with its summary and footer.
    Finished(FinishedFile),
    /// The file already ends with a footer and the end magic: left as it is.
    Complete,
    /// A live process holds the file's lock (it is being written, or being finished by another
    /// server's start-up), or the file was replaced while it was opened: left as it is.
    InUse,
}

/// An abandoned file that [`finish_abandoned_file`] finished.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FinishedFile {
    /// Messages kept: every message of the file's complete chunks (and complete records).
    pub messages: u64,
    /// Bytes of the torn tail dropped: the incomplete record the crash cut (a chunk that was
    /// being written), if any.
    pub torn_bytes: u64,
    /// The cut file's length.
    pub original_bytes: u64,
    /// The finished file's length.
    pub finished_bytes: u64,
}

/// The name of the metadata record that a finished file gets after its last message.
pub const RECOVERY_METADATA: &str = "grl-server-recovery";

/// Finishes every abandoned, unfinished recording (`grl-*.mcap`) in `dir`, in name order, as
/// [`finish_abandoned_file`] does, and logs what it did with each through `tracing`. A missing
/// `dir` has nothing to finish. A file that cannot be finished (a corrupt complete record, an
/// I/O error) is logged and left exactly as it was; it does not stop the others.
pub fn finish_abandoned(dir: &Path) -> Vec<(PathBuf, Result<FinishOutcome, RecordError>)> {
    let entries = match fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) => {
            if e.kind() != io::ErrorKind::NotFound {
                tracing::warn!(dir = %dir.display(), error = %e, "cannot list the recordings to finish abandoned ones");
            }
            return Vec::new();
        }
    };
    let mut paths: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
        .map(|e| e.path())
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("grl-") && n.ends_with(".mcap"))
        })
        .collect();
    paths.sort();
    paths
        .into_iter()
        .map(|path| {
            let outcome = finish_abandoned_file(&path);
            match &outcome {
                Ok(FinishOutcome::Finished(f)) => tracing::info!(
                    path = %path.display(),
                    messages = f.messages,
                    torn_bytes = f.torn_bytes,
                    original_bytes = f.original_bytes,
                    finished_bytes = f.finished_bytes,
                    "finished an abandoned recording (summary and footer written; the torn tail dropped)"
                ),
                Ok(FinishOutcome::Complete) => {}
                Ok(FinishOutcome::InUse) => {
                    tracing::debug!(path = %path.display(), "recording in use by a live writer: left as it is")
                }
                Err(e) => tracing::warn!(
                    path = %path.display(),
                    error = %e,
                    "cannot finish an abandoned recording: left as it is"
                ),
            }
            (path, outcome)
        })
        .collect()
}

/// Finishes `path` if it is an unfinished MCAP file that no live process is writing.
///
/// Takes the file's exclusive lock without waiting ([`FinishOutcome::InUse`] when another
/// process, or another recorder of this one, holds it) and keeps it until done; a file that
/// already ends with a footer is [`FinishOutcome::Complete`]. Otherwise reads it sequentially as
/// [`read_recording`] does and writes every record it trusts — header, metadata, schemas and
/// channels with their ids, messages with their sequence numbers and times, attachments — to
/// `<path>.finishing`, followed by a [`RECOVERY_METADATA`] record (original and torn bytes, time,
/// this process's id) and the summary and footer; syncs it and renames it over `path`
/// atomically. On any error the temporary file is removed and `path` keeps its original bytes.
///
/// Idempotent: a finished file is complete, so a second call leaves it alone.
///
/// # Errors
/// [`RecordError::Io`] when the file cannot be opened, locked (a file system without locks),
/// read, or the finished copy written and renamed; [`RecordError::Mcap`] when a complete record
/// is corrupt (bad magic, a chunk whose CRC fails, a message of an unknown channel).
pub fn finish_abandoned_file(path: &Path) -> Result<FinishOutcome, RecordError> {
    let file = File::open(path)?;
    match try_lock(&file) {
        Ok(()) => {}
        Err(TryLockError::WouldBlock) => return Ok(FinishOutcome::InUse),
        Err(TryLockError::Error(e)) => return Err(e.into()),
    }
    // Another server may have finished and replaced it between our open and our lock: the lock
    // we hold is then on the old, unlinked file.
    if !is_same_file(path, &file)? {
        return Ok(FinishOutcome::InUse);
    }
    let original_bytes = file.metadata()?.len();
    if ends_with_footer(&file, original_bytes)? {
        return Ok(FinishOutcome::Complete);
    }
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let temporary = path.with_file_name(format!("{name}.finishing"));
    let result = rewrite(&file, original_bytes, &temporary).and_then(|finished| {
        fs::rename(&temporary, path)?;
        Ok(finished)
    });
    match result {
        Ok(finished) => {
            let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
            if let Err(e) = File::open(dir).and_then(|d| d.sync_all()) {
                tracing::warn!(dir = %dir.display(), error = %e, "cannot sync the recording directory after finishing a file");
            }
            Ok(FinishOutcome::Finished(finished))
        }
        Err(e) => {
            let _ = fs::remove_file(&temporary);
            Err(e)
        }
    }
    // `file` (and its lock) is dropped here, after the rename.
}

/// Takes the exclusive lock of `file` without waiting (`flock(LOCK_EX | LOCK_NB)` on Linux),
/// held until every handle on the file is closed — by the kernel too when the process dies.
#[expect(
    clippy::incompatible_msrv,
    reason = "`File::try_lock` is Rust 1.89; the workspace's declared 1.85 is older than what its \
              dependencies (rerun 0.36: 1.95) and its let chains (1.88) need already"
)]
pub(super) fn try_lock(file: &File) -> Result<(), TryLockError> {
    file.try_lock()
}

/// Whether `file` is still the file at `path` (on Unix: same device and inode).
pub(super) fn is_same_file(path: &Path, file: &File) -> io::Result<bool> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt as _;
        let named = match fs::metadata(path) {
            Ok(m) => m,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(false),
            Err(e) => return Err(e),
        };
        let open = file.metadata()?;
        Ok(named.dev() == open.dev() && named.ino() == open.ino())
    }
    #[cfg(not(unix))]
    {
        let _ = (path, file);
        Ok(true)
    }
}

/// Whether the file ends with a footer record and the end magic (what readers that start from
/// the end look for).
fn ends_with_footer(mut file: &File, len: u64) -> io::Result<bool> {
    // Footer: opcode, length, summary start, summary offset start, summary CRC.
    const FOOTER: u64 = 1 + 8 + 8 + 8 + 4;
    let magic = mcap::MAGIC.len() as u64;
    if len < magic + FOOTER + magic {
        return Ok(false);
    }
    let mut tail = [0u8; (FOOTER as usize) + 8];
    file.seek(SeekFrom::Start(len - FOOTER - magic))?;
    file.read_exact(&mut tail)?;
    Ok(tail[0] == mcap::records::op::FOOTER
        && tail[1..9] == (FOOTER - 9).to_le_bytes()
        && tail[FOOTER as usize..] == *mcap::MAGIC)
}

/// Writes the trusted records of `file` (`len` bytes) and then the summary and footer to
/// `temporary`, and syncs it.
fn rewrite(mut file: &File, len: u64, temporary: &Path) -> Result<FinishedFile, RecordError> {
    file.seek(SeekFrom::Start(0))?;
    let out = OpenOptions::new().write(true).create(true).truncate(true).open(temporary)?;
    let mut rewriter = Rewriter { out: Some(BufWriter::new(out)), writer: None, messages: 0 };
    let scan = scan_records(io::BufReader::new(file), len, &mut |record| rewriter.visit(record))?;
    let torn_bytes = len - scan.valid_bytes.min(len);
    let messages = rewriter.messages;
    let writer = rewriter.writer(None)?;
    writer.write_metadata(&Metadata {
        name: RECOVERY_METADATA.into(),
        metadata: [
            ("original_bytes".to_string(), len.to_string()),
            ("torn_bytes".to_string(), torn_bytes.to_string()),
            ("messages".to_string(), messages.to_string()),
            ("finished_unix_ns".to_string(), now_unix_ns().to_string()),
            ("finished_by_pid".to_string(), std::process::id().to_string()),
        ]
        .into(),
    })?;
    writer.finish()?;
    let Some(writer) = rewriter.writer.take() else { unreachable!("the writer was created above") };
    let out = writer.into_inner().into_inner().map_err(io::IntoInnerError::into_error)?;
    out.sync_all()?;
    let finished_bytes = out.metadata()?.len();
    Ok(FinishedFile { messages, torn_bytes, original_bytes: len, finished_bytes })
}

/// Copies records into a new MCAP writer, created at the first record (with the original
/// header's profile and library when the file has one).
struct Rewriter {
    out: Option<BufWriter<File>>,
    writer: Option<mcap::Writer<BufWriter<File>>>,
    messages: u64,
}

impl Rewriter {
    fn writer(&mut self, header: Option<&Header>) -> Result<&mut mcap::Writer<BufWriter<File>>, RecordError> {
        if self.writer.is_none() {
            let out = self.out.take().ok_or(RecordError::Closed)?;
            let mut options = write_options(RecorderConfig::default().chunk_bytes);
            if let Some(header) = header {
                options = options.profile(header.profile.clone()).library(header.library.clone());
            }
            self.writer = Some(options.create(out)?);
        }
        self.writer.as_mut().ok_or(RecordError::Closed)
    }

    fn visit(&mut self, record: Record<'_>) -> Result<(), RecordError> {
        match record {
            Record::Header(header) => {
                self.writer(Some(&header))?;
            }
            Record::Schema { header, data } => {
                self.writer(None)?.add_schema_with_id(header.id, &header.name, &header.encoding, &data)?;
            }
            Record::Channel(c) => {
                self.writer(None)?.add_channel_with_id(
                    c.id,
                    c.schema_id,
                    &c.topic,
                    &c.message_encoding,
                    &c.metadata,
                )?;
            }
            Record::Message { header, data } => {
                self.writer(None)?.write_to_known_channel(&header, &data)?;
                self.messages += 1;
            }
            Record::Metadata(metadata) => self.writer(None)?.write_metadata(&metadata)?,
            Record::Attachment { header, data, .. } => self.writer(None)?.attach(&mcap::Attachment {
                log_time: header.log_time,
                create_time: header.create_time,
                name: header.name,
                media_type: header.media_type,
                data: Cow::Borrowed(&data),
            })?,
            // Indexes, statistics, the data end and a partial summary are written anew by the
            // writer; the server writes no other records.
            _ => {}
        }
        Ok(())
    }
}
