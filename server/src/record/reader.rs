//! Reading a recording back, complete or cut by a crash.

use super::*;
use std::borrow::Cow;
use std::fs::File;
use std::io::{self, Read};
use std::path::Path;

use mcap::McapError;
use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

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

pub(super) fn read_from(input: impl Read, file_bytes: u64) -> Result<Recording, RecordError> {
    let mut channels = mcap::read::ChannelAccumulator::<'static>::default();
    let mut messages = Vec::new();
    let scan = scan_records(input, file_bytes, &mut |record| read_record(record, &mut channels, &mut messages))?;
    Ok(Recording {
        messages,
        complete: scan.complete,
        valid_bytes: scan.valid_bytes,
        file_bytes,
        truncation: scan.truncation,
    })
}

/// Where a sequential read of a file stopped (see [`scan_records`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub(super) struct Scan {
    /// The footer and end magic were read.
    pub(super) complete: bool,
    /// Bytes from the start of the file to the end of the last complete record (the file's
    /// length when complete).
    pub(super) valid_bytes: u64,
    /// Why the read stopped early, when the file is truncated.
    pub(super) truncation: Option<String>,
}

/// Reads `input` (`file_bytes` long) record by record and hands every complete record to
/// `visit`, in file order, stopping cleanly at a truncated tail as [`Recording`] describes.
///
/// A chunk is not handed over itself: its records are, one by one, once the whole chunk has been
/// read and its CRC checked — so `visit` sees exactly the records a reader of the cut file can
/// trust, and the recovery of an abandoned file ([`super::finish_abandoned`]) rewrites exactly
/// what [`read_recording`] reads.
pub(super) fn scan_records(
    mut input: impl Read,
    file_bytes: u64,
    visit: &mut dyn FnMut(Record<'_>) -> Result<(), RecordError>,
) -> Result<Scan, RecordError> {
    let limit = usize::try_from(file_bytes).unwrap_or(usize::MAX);
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default().with_emit_chunks(true).with_record_length_limit(limit),
    );
    let mut truncation = None;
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
                match mcap::parse_record(opcode, data)? {
                    Record::Chunk { header, data } => {
                        // Read the whole chunk (its CRC is checked at its end) before handing any
                        // of it over.
                        let records = mcap::read::ChunkReader::new(header, &data)?.collect::<Result<Vec<_>, _>>()?;
                        for record in records {
                            visit(record)?;
                        }
                    }
                    record => visit(record)?,
                }
            }
            Err(McapError::UnexpectedEof) => {
                truncation = Some(match file_bytes.saturating_sub(valid) {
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
                truncation = Some(format!(
                    "a record (opcode {opcode:#04x}) of {len} bytes at offset {valid} runs past the end of the file"
                ));
                break;
            }
            Err(e) => return Err(e.into()),
        }
    }
    let complete = truncation.is_none();
    if complete {
        // The footer and end magic were read (bytes after the end magic are ignored).
        valid = file_bytes;
    }
    Ok(Scan { complete, valid_bytes: valid, truncation })
}

/// Keeps the channels and messages of `record` (a record outside chunks or inside one).
pub(super) fn read_record(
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
        _ => {}
    }
    Ok(())
}
