//! MCAP recording of what the server does (docs/recording.md).
//!
//! A [`Recorder`] writes four protobuf channels ([`Topic`]) to MCAP files in
//! [`RecorderConfig::dir`]: session events, every Act, every returned episode and every learner
//! update. Each channel's schema is the real `grl.v1` descriptor set
//! ([`grl_proto::FILE_DESCRIPTOR_SET`]), so Foxglove and the Python `mcap` +
//! `mcap-protobuf-support` readers decode the messages without any other file.
//!
//! # How it writes
//!
//! * [`Recorder::record`] encodes the message on the caller's thread and sends the bytes over an
//!   unbounded channel to one writer thread; it never blocks on I/O and never fails (problems are
//!   logged with `tracing` and counted in [`RecordSummary::dropped`]).
//! * The writer thread writes zstd-compressed chunks of about [`RecorderConfig::chunk_bytes`]
//!   (uncompressed). A chunk is held in memory until it is complete and then written whole, so
//!   the file on disk only ever grows by complete chunks.
//! * Every [`RecorderConfig::flush_interval`] in which something was recorded, the writer
//!   thread ends the current chunk and flushes the file to the operating system, so a process
//!   killed with SIGKILL leaves a file that [`read_recording`] reads up to its last flushed chunk
//!   (at most one interval of messages is lost). [`Recorder::flush`] does the same on demand and
//!   also `fsync`s the file.
//! * When the data in a file grows past [`RecorderConfig::max_file_bytes`] (checked after every
//!   chunk), the file is finished (summary, footer) and the next message opens the next file,
//!   which registers the schemas and channels again. Each file is readable on its own.
//! * [`Recorder::finish`] (on SIGINT/SIGTERM, or when the last handle is dropped) writes the
//!   summary and footer of the current file and stops the writer thread.
//!
//! Files are named `grl-<UTC start time>-<pid>-<index>.mcap`, e.g.
//! `grl-20250102T030405Z-4242-000.mcap`. Sequence numbers count the messages of each topic from
//! 0 over the whole run (they continue across rotated files); log time and publish time are both
//! the `log_time_ns` given to [`Recorder::record`].
//!
//! # Reading
//!
//! [`read_recording`] (and [`read_messages`]) read one file sequentially, complete or cut by a
//! crash: see [`Recording`] for what happens at a truncated tail.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::{self, File, OpenOptions};
use std::io::{self, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender, SyncSender};
use std::sync::{Arc, Mutex, PoisonError, RwLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use mcap::records::{MessageHeader, Metadata, Record};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::{McapError, WriteOptions};

/// The schema encoding of every channel (MCAP well-known encoding for a `FileDescriptorSet`).
pub const SCHEMA_ENCODING: &str = "protobuf";
/// The message encoding of every channel (protobuf wire format).
pub const MESSAGE_ENCODING: &str = "protobuf";

/// Where and how to record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecorderConfig {
    /// The directory of the MCAP files (created if missing). Default `recordings`.
    pub dir: PathBuf,
    /// Rotate when the data written to a file grows past this many bytes (checked after every
    /// chunk, so a file exceeds it by at most one compressed chunk, plus its summary section of
    /// about 100 KiB). Default 256 MiB.
    pub max_file_bytes: u64,
    /// Finish the current chunk and flush the file to the OS at least this often when something
    /// was recorded. Default 1 s (at least 1 ms is used).
    pub flush_interval: Duration,
    /// Target uncompressed chunk size. Default 1 MiB.
    pub chunk_bytes: u64,
}

impl Default for RecorderConfig {
    fn default() -> Self {
        Self {
            dir: PathBuf::from("recordings"),
            max_file_bytes: 256 * 1024 * 1024,
            flush_interval: Duration::from_secs(1),
            chunk_bytes: 1024 * 1024,
        }
    }
}

/// The channels of a recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Topic {
    /// Session events (`grl.v1.SessionRecord`).
    Sessions,
    /// Every Act request with its response or error (`grl.v1.ActRecord`).
    Act,
    /// Every ReportReturn with its response or error (`grl.v1.ReturnRecord`).
    Returns,
    /// Every learner update after a generation (`grl.v1.LearnerUpdate`).
    Learner,
}

impl Topic {
    /// Every topic, in channel order.
    pub const ALL: [Topic; 4] = [Topic::Sessions, Topic::Act, Topic::Returns, Topic::Learner];

    /// The MCAP channel topic.
    pub fn name(self) -> &'static str {
        match self {
            Topic::Sessions => "/grl/sessions",
            Topic::Act => "/grl/act",
            Topic::Returns => "/grl/returns",
            Topic::Learner => "/grl/learner",
        }
    }

    /// The fully-qualified protobuf message name, used as the MCAP schema name.
    pub fn schema_name(self) -> &'static str {
        match self {
            Topic::Sessions => "grl.v1.SessionRecord",
            Topic::Act => "grl.v1.ActRecord",
            Topic::Returns => "grl.v1.ReturnRecord",
            Topic::Learner => "grl.v1.LearnerUpdate",
        }
    }

    /// The topic whose channel is named `name`, if any.
    pub fn from_name(name: &str) -> Option<Topic> {
        Topic::ALL.into_iter().find(|t| t.name() == name)
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// What a recorder wrote, as returned by [`Recorder::finish`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RecordSummary {
    /// Every file written, in order.
    pub files: Vec<PathBuf>,
    /// Messages written to complete chunks (what a reader finds).
    pub messages: u64,
    /// Messages recorded but not written: sent after [`Recorder::finish`], or lost to an I/O
    /// error.
    pub dropped: u64,
}

/// Errors of the recorder and of [`read_recording`].
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// Creating, writing, flushing or reading a file failed.
    #[error("recording I/O error: {0}")]
    Io(#[from] io::Error),
    /// The MCAP writer or reader failed (this includes a corrupt complete record when reading).
    #[error("MCAP error: {0}")]
    Mcap(#[from] McapError),
    /// The recorder was abandoned or its writer thread is gone.
    #[error("the recorder is closed")]
    Closed,
}

/// The current time in nanoseconds since the Unix epoch (0 before 1970).
pub fn now_unix_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

// ---------------------------------------------------------------------------------------------
// The handle

/// A cheap, cloneable, thread-safe handle on one recording; `record` never blocks the caller on
/// I/O.
///
/// When the last handle is dropped without [`Recorder::finish`], the drop finishes the
/// recording (and waits for the writer thread), so the files are complete.
#[derive(Clone)]
pub struct Recorder {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder").field("files", &self.files()).finish_non_exhaustive()
    }
}

enum Command {
    Message { topic: Topic, log_time_ns: u64, data: Vec<u8> },
    Flush(SyncSender<Result<(), RecordError>>),
    Finish(SyncSender<Result<(), RecordError>>),
    Abandon(SyncSender<()>),
}

/// State shared by the handles and the writer thread.
#[derive(Default)]
struct Shared {
    files: Mutex<Vec<PathBuf>>,
    messages: AtomicU64,
    dropped: AtomicU64,
}

impl Shared {
    fn summary(&self) -> RecordSummary {
        RecordSummary {
            files: self.files.lock().unwrap_or_else(PoisonError::into_inner).clone(),
            messages: self.messages.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
        }
    }

    fn drop_messages(&self, n: u64) {
        self.dropped.fetch_add(n, Ordering::Relaxed);
    }
}

enum Lifecycle {
    Open,
    Finished,
    Abandoned,
}

struct Inner {
    /// `None` once finished or abandoned. `record` holds the read lock while it sends, so no
    /// message can slip in after the `Finish` command.
    tx: RwLock<Option<Sender<Command>>>,
    closed: AtomicBool,
    shared: Arc<Shared>,
    lifecycle: Mutex<Lifecycle>,
    thread: Mutex<Option<JoinHandle<()>>>,
}

impl Recorder {
    /// Creates `config.dir`, opens the first file `grl-<UTC timestamp>-<pid>-000.mcap` (with the
    /// schemas and channels already flushed to disk) and spawns the writer thread.
    pub fn start(config: RecorderConfig) -> Result<Recorder, RecordError> {
        fs::create_dir_all(&config.dir)?;
        let shared = Arc::new(Shared::default());
        let mut writer = WriterThread::new(config, Arc::clone(&shared));
        writer.file = Some(writer.open_file()?);
        let (tx, rx) = mpsc::channel();
        let thread = std::thread::Builder::new().name("grl-recorder".into()).spawn(move || writer.run(rx))?;
        Ok(Recorder {
            inner: Arc::new(Inner {
                tx: RwLock::new(Some(tx)),
                closed: AtomicBool::new(false),
                shared,
                lifecycle: Mutex::new(Lifecycle::Open),
                thread: Mutex::new(Some(thread)),
            }),
        })
    }

    /// Records `msg` on `topic` with log and publish time `log_time_ns` (nanoseconds since the
    /// Unix epoch). Encodes on the caller's thread and hands the bytes to the writer thread;
    /// never blocks on I/O and never fails. After [`Recorder::finish`] the message is dropped
    /// (with a warning) and counted in [`RecordSummary::dropped`].
    pub fn record<M: prost::Message>(&self, topic: Topic, log_time_ns: u64, msg: &M) {
        if self.inner.closed.load(Ordering::Relaxed) {
            self.inner.dropped_after_close();
            return;
        }
        self.record_encoded(topic, log_time_ns, msg.encode_to_vec());
    }

    /// Like [`Recorder::record`] for a message already encoded as the topic's schema type.
    pub fn record_encoded(&self, topic: Topic, log_time_ns: u64, data: Vec<u8>) {
        let sent = {
            let tx = self.inner.tx.read().unwrap_or_else(PoisonError::into_inner);
            tx.as_ref().is_some_and(|tx| tx.send(Command::Message { topic, log_time_ns, data }).is_ok())
        };
        if !sent {
            self.inner.dropped_after_close();
        }
    }

    /// Blocks until everything recorded so far is on disk: the current chunk is finished and
    /// the file flushed and `fsync`ed. Returns the first write error since the previous flush,
    /// if any (the messages concerned are counted as dropped). After [`Recorder::finish`]
    /// everything is on disk already and this returns `Ok`; after
    /// [`Recorder::abandon_for_test`] it returns [`RecordError::Closed`].
    pub fn flush(&self) -> Result<(), RecordError> {
        let (ack, done) = mpsc::sync_channel(1);
        let sent = {
            let tx = self.inner.tx.read().unwrap_or_else(PoisonError::into_inner);
            tx.as_ref().map(|tx| tx.send(Command::Flush(ack)).is_ok())
        };
        match sent {
            Some(true) => done.recv().map_err(|_| RecordError::Closed)?,
            Some(false) => Err(RecordError::Closed),
            // Closed: wait for a finish in progress (the lock is released before `lifecycle` is
            // taken, the order `finish` takes them in).
            None => match *self.inner.lifecycle.lock().unwrap_or_else(PoisonError::into_inner) {
                Lifecycle::Finished => Ok(()),
                Lifecycle::Open | Lifecycle::Abandoned => Err(RecordError::Closed),
            },
        }
    }

    /// Flushes, writes the summary and footer of the current file, closes it and stops the
    /// writer thread. Later [`Recorder::record`] calls are dropped with a warning and counted in
    /// [`RecordSummary::dropped`]. Idempotent: later calls return the summary again (with the
    /// current `dropped` count) and write nothing. Returns the write error, if finishing the file
    /// failed; [`RecordError::Closed`] after [`Recorder::abandon_for_test`].
    pub fn finish(&self) -> Result<RecordSummary, RecordError> {
        self.inner.finish()
    }

    /// Every file written so far (including the current one), in order.
    pub fn files(&self) -> Vec<PathBuf> {
        self.inner.shared.files.lock().unwrap_or_else(PoisonError::into_inner).clone()
    }

    /// Simulates a crash: stops the writer thread without finishing the current chunk, without
    /// flushing the file buffer and without writing the summary/footer, as SIGKILL would. The
    /// current file is left as it is on disk. Later calls behave as after `finish`, except that
    /// [`Recorder::flush`] and [`Recorder::finish`] return [`RecordError::Closed`].
    #[doc(hidden)]
    pub fn abandon_for_test(&self) {
        let mut lifecycle = self.inner.lifecycle.lock().unwrap_or_else(PoisonError::into_inner);
        if !matches!(*lifecycle, Lifecycle::Open) {
            return;
        }
        let (ack, done) = mpsc::sync_channel(1);
        if let Some(tx) = self.inner.close_channel() {
            let _ = tx.send(Command::Abandon(ack));
            let _ = done.recv();
        }
        self.inner.join();
        *lifecycle = Lifecycle::Abandoned;
    }
}

impl Inner {
    fn dropped_after_close(&self) {
        let n = self.shared.dropped.fetch_add(1, Ordering::Relaxed) + 1;
        if n.is_power_of_two() {
            tracing::warn!(dropped = n, "recorder is closed: dropping a recorded message");
        }
    }

    /// Marks the recorder closed and takes the sender (so no later `record` reaches the thread).
    fn close_channel(&self) -> Option<Sender<Command>> {
        self.closed.store(true, Ordering::Relaxed);
        self.tx.write().unwrap_or_else(PoisonError::into_inner).take()
    }

    fn join(&self) {
        let handle = self.thread.lock().unwrap_or_else(PoisonError::into_inner).take();
        if let Some(handle) = handle
            && handle.join().is_err()
        {
            tracing::error!("the recorder's writer thread panicked");
        }
    }

    fn finish(&self) -> Result<RecordSummary, RecordError> {
        let mut lifecycle = self.lifecycle.lock().unwrap_or_else(PoisonError::into_inner);
        match *lifecycle {
            Lifecycle::Finished => return Ok(self.shared.summary()),
            Lifecycle::Abandoned => return Err(RecordError::Closed),
            Lifecycle::Open => {}
        }
        let (ack, done) = mpsc::sync_channel(1);
        let result = match self.close_channel() {
            Some(tx) => match tx.send(Command::Finish(ack)) {
                Ok(()) => done.recv().unwrap_or(Err(RecordError::Closed)),
                Err(_) => Err(RecordError::Closed),
            },
            None => Err(RecordError::Closed),
        };
        self.join();
        *lifecycle = Lifecycle::Finished;
        result.map(|()| self.shared.summary())
    }
}

impl Drop for Inner {
    fn drop(&mut self) {
        let open = matches!(*self.lifecycle.lock().unwrap_or_else(PoisonError::into_inner), Lifecycle::Open);
        if open {
            match self.finish() {
                Ok(summary) => tracing::info!(?summary, "recorder dropped: recording finished"),
                Err(e) => tracing::error!(error = %e, "recorder dropped: finishing the recording failed"),
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The writer thread

/// A file that counts what is written to it (the mcap writer hides its position), with just
/// enough `Seek` for the writer in buffered-chunk mode: it only asks for the current position.
struct CountingFile {
    inner: BufWriter<File>,
    position: Arc<AtomicU64>,
}

impl Write for CountingFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.position.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

impl Seek for CountingFile {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        let here = self.position.load(Ordering::Relaxed);
        match pos {
            SeekFrom::Current(0) | SeekFrom::End(0) => Ok(here),
            SeekFrom::Start(p) if p == here => Ok(here),
            _ => Err(io::Error::new(io::ErrorKind::Unsupported, "recording files are written sequentially")),
        }
    }

    fn stream_position(&mut self) -> io::Result<u64> {
        Ok(self.position.load(Ordering::Relaxed))
    }
}

struct OpenFile {
    path: PathBuf,
    writer: mcap::Writer<CountingFile>,
    channels: [u16; 4],
    position: Arc<AtomicU64>,
    /// A second handle on the file, for `fsync`.
    sync: File,
}

impl OpenFile {
    fn position(&self) -> u64 {
        self.position.load(Ordering::Relaxed)
    }

    /// Writes the summary and footer, flushes and syncs.
    fn finish(mut self) -> Result<(), RecordError> {
        self.writer.finish()?;
        let out = self.writer.into_inner();
        let file = out.inner.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        Ok(())
    }

    /// Closes the file without writing anything more (after a failure, or to simulate a crash):
    /// whatever the buffers hold is discarded.
    fn discard(self) {
        let out = self.writer.into_inner();
        let (_file, _unwritten) = out.inner.into_parts();
    }
}

struct WriterThread {
    config: RecorderConfig,
    /// `<UTC timestamp>-<pid>`, shared by the files of this run.
    stem: String,
    next_index: u32,
    file: Option<OpenFile>,
    sequences: [u32; 4],
    shared: Arc<Shared>,
    /// Messages written to the open chunk (not yet in the file).
    pending: u64,
    /// Something was recorded since the last flush.
    dirty: bool,
    /// After a write failure: no new file is opened before this instant.
    retry_at: Option<Instant>,
    /// The first write error since the last [`Recorder::flush`].
    error_since_flush: Option<RecordError>,
}

impl WriterThread {
    fn new(mut config: RecorderConfig, shared: Arc<Shared>) -> Self {
        config.flush_interval = config.flush_interval.max(Duration::from_millis(1));
        config.chunk_bytes = config.chunk_bytes.max(1);
        Self {
            config,
            stem: format!("{}-{}", utc_stamp(SystemTime::now()), std::process::id()),
            next_index: 0,
            file: None,
            sequences: [0; 4],
            shared,
            pending: 0,
            dirty: false,
            retry_at: None,
            error_since_flush: None,
        }
    }

    fn run(mut self, rx: Receiver<Command>) {
        let interval = self.config.flush_interval;
        let mut next_tick = Instant::now() + interval;
        loop {
            let now = Instant::now();
            if now >= next_tick {
                if self.dirty {
                    let _ = self.flush(false);
                }
                next_tick = now + interval;
                continue;
            }
            match rx.recv_timeout(next_tick - now) {
                Ok(Command::Message { topic, log_time_ns, data }) => self.write(topic, log_time_ns, &data),
                Ok(Command::Flush(ack)) => {
                    let mut result = self.flush(true);
                    if let Some(e) = self.error_since_flush.take() {
                        result = Err(e);
                    }
                    let _ = ack.send(result);
                }
                Ok(Command::Finish(ack)) => {
                    let _ = ack.send(self.finish());
                    return;
                }
                Ok(Command::Abandon(ack)) => {
                    if let Some(file) = self.file.take() {
                        tracing::warn!(path = %file.path.display(), "recorder abandoned: file left unfinished");
                        file.discard();
                    }
                    let _ = ack.send(());
                    return;
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => {
                    // Unreachable in practice (the last handle's drop sends Finish), but finish
                    // cleanly anyway.
                    let _ = self.finish();
                    return;
                }
            }
        }
    }

    /// Opens the next file, registers the schemas and channels and flushes them to disk.
    fn open_file(&mut self) -> Result<OpenFile, RecordError> {
        let (path, file) = loop {
            let path = self.config.dir.join(format!("grl-{}-{:03}.mcap", self.stem, self.next_index));
            self.next_index += 1;
            match OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(file) => break (path, file),
                Err(e) if e.kind() == io::ErrorKind::AlreadyExists && self.next_index < 100_000 => continue,
                Err(e) => return Err(e.into()),
            }
        };
        let sync = file.try_clone()?;
        let position = Arc::new(AtomicU64::new(0));
        let out = CountingFile { inner: BufWriter::with_capacity(64 * 1024, file), position: Arc::clone(&position) };
        let options = WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(self.config.chunk_bytes))
            // Chunks are built in memory and written whole: the file only grows by complete
            // chunks, so a crash cuts it at a chunk boundary or inside the last chunk's bytes.
            .disable_seeking(true)
            // Compress on the writer thread itself (no zstd worker threads).
            .compression_threads(0)
            .library(format!("grl-server/{} {}", env!("CARGO_PKG_VERSION"), mcap::LIBRARY_IDENTIFIER));
        let mut writer = options.create(out)?;
        let file_index = (self.next_index - 1).to_string();
        writer.write_metadata(&Metadata {
            name: "grl-server".into(),
            metadata: BTreeMap::from([
                ("version".to_string(), env!("CARGO_PKG_VERSION").to_string()),
                ("pid".to_string(), std::process::id().to_string()),
                ("file_index".to_string(), file_index),
                ("opened_unix_ns".to_string(), now_unix_ns().to_string()),
            ]),
        })?;
        let mut channels = [0u16; 4];
        for topic in Topic::ALL {
            let schema = writer.add_schema(topic.schema_name(), SCHEMA_ENCODING, grl_proto::FILE_DESCRIPTOR_SET)?;
            channels[topic.index()] = writer.add_channel(schema, topic.name(), MESSAGE_ENCODING, &BTreeMap::new())?;
        }
        writer.flush()?;
        self.shared.files.lock().unwrap_or_else(PoisonError::into_inner).push(path.clone());
        tracing::info!(path = %path.display(), "recording to a new MCAP file");
        Ok(OpenFile { path, writer, channels, position, sync })
    }

    /// The open file, opening the next one if needed (and allowed after a failure).
    fn ensure_file(&mut self) -> bool {
        if self.file.is_some() {
            return true;
        }
        if self.retry_at.is_some_and(|at| Instant::now() < at) {
            return false;
        }
        match self.open_file() {
            Ok(file) => {
                self.file = Some(file);
                self.retry_at = None;
                true
            }
            Err(e) => {
                tracing::error!(error = %e, dir = %self.config.dir.display(), "cannot open a recording file; dropping messages until the next retry");
                self.retry_at = Some(Instant::now() + self.config.flush_interval);
                self.error_since_flush.get_or_insert(e);
                false
            }
        }
    }

    fn write(&mut self, topic: Topic, log_time_ns: u64, data: &[u8]) {
        let i = topic.index();
        let sequence = self.sequences[i];
        self.sequences[i] = sequence.wrapping_add(1);
        if !self.ensure_file() {
            self.shared.drop_messages(1);
            return;
        }
        let Some(file) = self.file.as_mut() else { return };
        let before = file.position();
        let header =
            MessageHeader { channel_id: file.channels[i], sequence, log_time: log_time_ns, publish_time: log_time_ns };
        match file.writer.write_to_known_channel(&header, data) {
            Ok(()) => {
                self.dirty = true;
                if file.position() != before {
                    // The previous chunk went to the file before this message started a new one.
                    self.shared.messages.fetch_add(self.pending, Ordering::Relaxed);
                    self.pending = 1;
                    if file.position() >= self.config.max_file_bytes {
                        self.rotate();
                    }
                } else {
                    self.pending += 1;
                }
            }
            Err(e) => self.fail(e.into(), 1),
        }
    }

    /// Ends the chunk and flushes the file (and `fsync`s it when `sync`).
    fn flush(&mut self, sync: bool) -> Result<(), RecordError> {
        let Some(file) = self.file.as_mut() else { return Ok(()) };
        let result = file.writer.flush().map_err(RecordError::from).and_then(|()| {
            if sync {
                file.sync.sync_data()?;
            }
            Ok(())
        });
        match result {
            Ok(()) => {
                self.shared.messages.fetch_add(self.pending, Ordering::Relaxed);
                self.pending = 0;
                self.dirty = false;
                if file.position() >= self.config.max_file_bytes {
                    self.rotate();
                }
                Ok(())
            }
            Err(e) => {
                let shown = e.to_string();
                self.fail(e, 0);
                Err(RecordError::Io(io::Error::other(shown)))
            }
        }
    }

    /// Finishes the current file; the next message opens the next one.
    fn rotate(&mut self) {
        let Some(file) = self.file.take() else { return };
        let path = file.path.clone();
        match file.finish() {
            Ok(()) => {
                self.shared.messages.fetch_add(self.pending, Ordering::Relaxed);
                tracing::info!(path = %path.display(), "recording file complete (rotation)");
            }
            Err(e) => {
                tracing::error!(path = %path.display(), error = %e, "finishing a recording file failed");
                self.shared.drop_messages(self.pending);
                self.error_since_flush.get_or_insert(e);
            }
        }
        self.pending = 0;
        self.dirty = false;
    }

    /// A write failed: log, count the open chunk's messages (and `extra` more) as dropped,
    /// abandon the file and start a new one on a later message.
    fn fail(&mut self, error: RecordError, extra: u64) {
        let path = self.file.as_ref().map(|f| f.path.display().to_string()).unwrap_or_default();
        tracing::error!(path, error = %error, "writing the recording failed; abandoning the file, a new one will be started");
        self.shared.drop_messages(self.pending + extra);
        self.pending = 0;
        self.dirty = false;
        if let Some(file) = self.file.take() {
            file.discard();
        }
        self.retry_at = Some(Instant::now() + self.config.flush_interval);
        self.error_since_flush.get_or_insert(error);
    }

    fn finish(&mut self) -> Result<(), RecordError> {
        let result = match self.file.take() {
            Some(file) => {
                let path = file.path.clone();
                match file.finish() {
                    Ok(()) => {
                        self.shared.messages.fetch_add(self.pending, Ordering::Relaxed);
                        tracing::info!(path = %path.display(), "recording finished");
                        Ok(())
                    }
                    Err(e) => {
                        tracing::error!(path = %path.display(), error = %e, "finishing the recording failed");
                        self.shared.drop_messages(self.pending);
                        Err(e)
                    }
                }
            }
            None => Ok(()),
        };
        self.pending = 0;
        match self.error_since_flush.take() {
            Some(e) if result.is_ok() => Err(e),
            _ => result,
        }
    }
}

/// `YYYYMMDDTHHMMSSZ` in UTC.
fn utc_stamp(time: SystemTime) -> String {
    let secs = time.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}{month:02}{day:02}T{:02}{:02}{:02}Z", rem / 3600, rem % 3600 / 60, rem % 60)
}

// ---------------------------------------------------------------------------------------------
// Reading

/// One message read back from a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordedMessage {
    /// The channel topic, e.g. `/grl/act`.
    pub topic: String,
    /// The schema name, e.g. `grl.v1.ActRecord` (empty for a channel without a schema).
    pub schema_name: String,
    /// The schema encoding (`protobuf`).
    pub schema_encoding: String,
    /// The channel's message encoding (`protobuf`).
    pub message_encoding: String,
    /// The per-channel sequence number.
    pub sequence: u32,
    /// Log time, nanoseconds since the Unix epoch.
    pub log_time: u64,
    /// Publish time, nanoseconds since the Unix epoch.
    pub publish_time: u64,
    /// The encoded message.
    pub data: Vec<u8>,
}

impl RecordedMessage {
    /// The [`Topic`] of the message's channel, if it is one of the server's.
    pub fn topic(&self) -> Option<Topic> {
        Topic::from_name(&self.topic)
    }

    /// Decodes the message as `M`.
    pub fn decode<M: prost::Message + Default>(&self) -> Result<M, prost::DecodeError> {
        M::decode(self.data.as_slice())
    }
}

/// What a sequential read of one MCAP file found.
///
/// At a truncated tail (a file cut by a crash, or still being written): the file is read record
/// by record, and a chunk is only used once it is read whole and its CRC checks, so the messages
/// are exactly those of the complete chunks (and complete messages outside chunks) before the
/// cut. A record that runs past the end of the file — a half-written chunk, message index,
/// summary record, or a missing footer/end magic — ends the read without an error: `complete` is
/// false, [`Recording::truncation`] says where and what, and a `tracing::warn!` is logged. Any
/// other problem in a complete record (bad magic, bad chunk CRC, an unknown channel, a corrupt
/// chunk) is an error.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Recording {
    /// Every message read, in file order.
    pub messages: Vec<RecordedMessage>,
    /// The file ended properly (footer and end magic).
    pub complete: bool,
    /// Bytes from the start of the file to the end of the last complete record (the file's
    /// length when complete).
    pub valid_bytes: u64,
    /// The file's length.
    pub file_bytes: u64,
    /// Why the read stopped early, when the file is truncated.
    pub truncation: Option<String>,
}

/// Reads a possibly-truncated MCAP file sequentially: see [`Recording`].
pub fn read_recording(path: &Path) -> Result<Recording, RecordError> {
    let file = File::open(path)?;
    let len = file.metadata()?.len();
    let recording = read_from(file, len)?;
    if let Some(why) = &recording.truncation {
        tracing::warn!(
            path = %path.display(),
            valid_bytes = recording.valid_bytes,
            file_bytes = recording.file_bytes,
            messages = recording.messages.len(),
            "truncated MCAP file: {why}"
        );
    }
    Ok(recording)
}

/// Like [`read_recording`] for the bytes of a file (e.g. copied while it is being written).
pub fn read_recording_bytes(bytes: &[u8]) -> Result<Recording, RecordError> {
    read_from(bytes, bytes.len() as u64)
}

/// Every complete message of a possibly-truncated MCAP file, in file order, stopping cleanly at
/// a truncated tail (see [`Recording`]).
pub fn read_messages(path: &Path) -> Result<Vec<RecordedMessage>, RecordError> {
    read_recording(path).map(|r| r.messages)
}

fn read_from(mut input: impl Read, file_bytes: u64) -> Result<Recording, RecordError> {
    let limit = usize::try_from(file_bytes).unwrap_or(usize::MAX);
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default().with_emit_chunks(true).with_record_length_limit(limit),
    );
    let mut channels = mcap::read::ChannelAccumulator::<'static>::default();
    let mut recording = Recording { file_bytes, ..Recording::default() };
    // The end of the last complete record (the start magic is 8 bytes).
    let mut valid = 0u64;
    while let Some(event) = reader.next_event() {
        match event {
            Ok(LinearReadEvent::ReadRequest(need)) => {
                let buf = reader.insert(need);
                let n = loop {
                    match input.read(buf) {
                        Ok(n) => break n,
                        Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                        Err(e) => return Err(e.into()),
                    }
                };
                reader.notify_read(n);
            }
            Ok(LinearReadEvent::Record { opcode, data }) => {
                if valid == 0 {
                    valid = mcap::MAGIC.len() as u64;
                }
                valid += 9 + data.len() as u64;
                let record = mcap::parse_record(opcode, data)?;
                read_record(record, &mut channels, &mut recording.messages)?;
            }
            Err(McapError::UnexpectedEof) => {
                recording.truncation = Some(match file_bytes.saturating_sub(valid) {
                    0 => format!("the file ends after {valid} bytes of complete records, without a footer"),
                    cut => format!(
                        "the file ends {cut} bytes into an incomplete record, after {valid} bytes of complete records"
                    ),
                });
                break;
            }
            Err(McapError::RecordTooLarge { opcode, len })
                if valid.saturating_add(9).saturating_add(len) > file_bytes =>
            {
                recording.truncation = Some(format!(
                    "a record (opcode {opcode:#04x}) of {len} bytes at offset {valid} runs past the end of the file"
                ));
                break;
            }
            Err(e) => return Err(e.into()),
        }
    }
    if recording.truncation.is_none() {
        // The footer and end magic were read (bytes after the end magic are ignored).
        recording.complete = true;
        valid = file_bytes;
    }
    recording.valid_bytes = valid;
    Ok(recording)
}

fn read_record(
    record: Record<'_>,
    channels: &mut mcap::read::ChannelAccumulator<'static>,
    out: &mut Vec<RecordedMessage>,
) -> Result<(), RecordError> {
    match record {
        Record::Schema { header, data } => channels.add_schema(header, Cow::Owned(data.into_owned()))?,
        Record::Channel(channel) => channels.add_channel(channel)?,
        Record::Message { header, data } => {
            let channel =
                channels.get(header.channel_id).ok_or(McapError::UnknownChannel(header.sequence, header.channel_id))?;
            let (schema_name, schema_encoding) =
                channel.schema.as_ref().map(|s| (s.name.clone(), s.encoding.clone())).unwrap_or_default();
            out.push(RecordedMessage {
                topic: channel.topic.clone(),
                schema_name,
                schema_encoding,
                message_encoding: channel.message_encoding.clone(),
                sequence: header.sequence,
                log_time: header.log_time,
                publish_time: header.publish_time,
                data: data.into_owned(),
            });
        }
        Record::Chunk { header, data } => {
            // Read the whole chunk (its CRC is checked at its end) before keeping any of it.
            let mut chunk = Vec::new();
            for inner in mcap::read::ChunkReader::new(header, &data)? {
                read_record(inner?, channels, &mut chunk)?;
            }
            out.append(&mut chunk);
        }
        _ => {}
    }
    Ok(())
}
