//! Reading recordings: [`Recording`] is the one reader every command uses, for a complete MCAP file and for one
//! that was cut off or damaged (a killed run's `run.mcap.part`, a copy that stopped half-way).
//!
//! - [`Recording::open`] takes the topics, types and counts from the summary behind the footer when the file has
//!   one; without one, or when it does not read, a linear scan counts the messages of each channel up to the
//!   damage, so the same queries work and [`Recording::is_complete`] says `false`.
//! - [`Recording::messages`] streams the messages in file order with one chunk in memory at a time. At the damage
//!   it logs one warning (the file, how many messages were read, and that `humanoid log recover` rewrites it) and
//!   ends; [`Messages::damage`] then says where and why.
//! - [`recover`] rewrites everything readable before the damage as a complete file (summary and footer), which
//!   readers that need the summary (Python's `mcap.reader.make_reader`, Foxglove) open.
//!
//! Every reader here sits on one record stream (the `mcap` crate's sans-I/O linear reader), so the scan's counts,
//! the messages the iterator yields and the messages [`recover`] keeps are the same.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::records::{AttachmentIndex, MessageHeader, MetadataIndex, Record};
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::mcap_io::{McapMessage, McapSummary, TopicSummary};
use crate::ros::sensor_msgs;
use crate::{Image, MsgsError, Stamp, TopicDef, topics};

/// The eight bytes every MCAP file starts (and a complete one ends) with.
const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// Where and why a recording stops being readable.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Damage {
    /// Bytes of the file read when the damage showed: the end of the last record read whole, or inside a chunk how
    /// far its compressed data had been read.
    pub offset: u64,
    /// The file's size when it was read (`None` for a stream of unknown length).
    pub file_len: Option<u64>,
    /// Messages read before it (on every topic).
    pub messages: u64,
    /// What was wrong: for a cut file, that it ends inside a record.
    pub reason: String,
}

impl fmt::Display for Damage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "after {} messages, at byte {}", self.messages, self.offset)?;
        if let Some(len) = self.file_len {
            write!(f, " of {len}")?;
        }
        write!(f, ": {}", self.reason)
    }
}

/// A channel as the recording declares it.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelInfo {
    pub id: u16,
    pub topic: String,
    /// `pkg/msg/Type` (empty without a schema).
    pub schema_name: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    /// rosbag2's `offered_qos_profiles` and whatever else the writer put there.
    pub metadata: BTreeMap<String, String>,
}

/// The attachments and metadata records of a recording, in file order (a damaged file's up to the damage).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct McapExtras {
    /// `(name, media type, data)`.
    pub attachments: Vec<(String, String, Vec<u8>)>,
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
}

impl McapExtras {
    /// The attachments and metadata of the recording at `path` (see [`Recording::extras`]).
    pub fn read(path: &Path) -> Result<McapExtras, MsgsError> {
        Recording::open(path)?.extras()
    }

    pub fn attachment(&self, name: &str) -> Option<&[u8]> {
        self.attachments.iter().find(|a| a.0 == name).map(|a| a.2.as_slice())
    }

    pub fn metadata(&self, name: &str) -> Option<&BTreeMap<String, String>> {
        self.metadata.iter().find(|m| m.0 == name).map(|m| &m.1)
    }
}

// ------------------------------------------------------------------------------------------------ the record stream

/// The schemas and channels declared so far.
#[derive(Default)]
struct Known {
    /// id -> (name, encoding, data).
    schemas: HashMap<u16, (String, String, Vec<u8>)>,
    channels: HashMap<u16, Arc<ChannelInfo>>,
}

/// Every record of a file in order, chunks opened, one chunk in memory at a time. Checks what the `mcap` crate's
/// message reader checks (a channel's schema and a message's channel are declared before they are used); the first
/// error of any kind is the damage, and the stream ends there.
struct RecordStream<R> {
    source: R,
    reader: LinearReader,
    /// Bytes of the source not yet handed to the reader (`u64::MAX`: unknown), so a damaged length field cannot make
    /// the reader allocate more than the file holds.
    left: u64,
    file_len: Option<u64>,
    fed: u64,
    good_until: u64,
    known: Known,
    messages: u64,
    done: bool,
}

impl<R: Read> RecordStream<R> {
    fn new(source: R, file_len: Option<u64>) -> Self {
        // A record cannot be longer than the file; inside a chunk, records decompress, so allow some room.
        let limit = file_len.map_or(usize::MAX, |n| usize::try_from(n.max(1 << 30)).unwrap_or(usize::MAX));
        let options = LinearReaderOptions::default().with_validate_chunk_crcs(true).with_record_length_limit(limit);
        RecordStream {
            source,
            reader: LinearReader::new_with_options(options),
            left: file_len.unwrap_or(u64::MAX),
            file_len,
            fed: 0,
            good_until: 0,
            known: Known::default(),
            messages: 0,
            done: false,
        }
    }

    fn damage(&mut self, reason: String) -> Damage {
        self.done = true;
        Damage { offset: self.good_until, file_len: self.file_len, messages: self.messages, reason }
    }

    /// Hands each record, after the schema and channel bookkeeping, to `f` until it returns `Some`. `None` at the
    /// clean end of the file; `Err` at the damage, and `None` after it.
    fn next_with<T>(&mut self, mut f: impl FnMut(&Known, Record<'_>) -> Option<T>) -> Option<Result<T, Damage>> {
        if self.done {
            return None;
        }
        loop {
            let event = match self.reader.next_event() {
                None => {
                    self.done = true;
                    return None;
                }
                Some(e) => e,
            };
            match event {
                Err(e) => {
                    let reason = match e {
                        mcap::McapError::UnexpectedEof => "the file ends inside a record (cut off)".to_string(),
                        e => e.to_string(),
                    };
                    return Some(Err(self.damage(reason)));
                }
                Ok(LinearReadEvent::ReadRequest(need)) => {
                    let want = need.min(usize::try_from(self.left).unwrap_or(usize::MAX));
                    let n = loop {
                        match self.source.read(self.reader.insert(want)) {
                            Ok(n) => break n,
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                            Err(e) => return Some(Err(self.damage(format!("read error: {e}")))),
                        }
                    };
                    self.reader.notify_read(n);
                    self.fed += n as u64;
                    self.left = self.left.saturating_sub(n as u64);
                }
                Ok(LinearReadEvent::Record { opcode, data }) => {
                    let record = match mcap::parse_record(opcode, data) {
                        Ok(r) => r,
                        Err(e) => return Some(Err(self.damage(format!("record 0x{opcode:02x}: {e}")))),
                    };
                    let known = &mut self.known;
                    let problem = match &record {
                        Record::Schema { header, data } => {
                            known
                                .schemas
                                .insert(header.id, (header.name.clone(), header.encoding.clone(), data.to_vec()));
                            None
                        }
                        Record::Channel(ch) => {
                            let schema = known.schemas.get(&ch.schema_id);
                            if ch.schema_id != 0 && schema.is_none() {
                                Some(format!(
                                    "channel {} ({}) uses undeclared schema {}",
                                    ch.id, ch.topic, ch.schema_id
                                ))
                            } else {
                                let (schema_name, schema_encoding) =
                                    schema.map(|s| (s.0.clone(), s.1.clone())).unwrap_or_default();
                                let info = ChannelInfo {
                                    id: ch.id,
                                    topic: ch.topic.clone(),
                                    schema_name,
                                    schema_encoding,
                                    message_encoding: ch.message_encoding.clone(),
                                    metadata: ch.metadata.clone(),
                                };
                                known.channels.insert(ch.id, Arc::new(info));
                                None
                            }
                        }
                        Record::Message { header, .. } => {
                            if known.channels.contains_key(&header.channel_id) {
                                None
                            } else {
                                Some(format!("a message on undeclared channel {}", header.channel_id))
                            }
                        }
                        _ => None,
                    };
                    if let Some(reason) = problem {
                        return Some(Err(self.damage(reason)));
                    }
                    if matches!(record, Record::Message { .. }) {
                        self.messages += 1;
                    }
                    self.good_until = self.fed;
                    if let Some(t) = f(&self.known, record) {
                        return Some(Ok(t));
                    }
                }
            }
        }
    }
}

/// Opens `path` and checks that it starts like an MCAP file.
fn open_mcap(path: &Path) -> Result<(File, u64), MsgsError> {
    let io_err = |source| MsgsError::Io { path: path.to_path_buf(), source };
    let mut file = File::open(path).map_err(io_err)?;
    let len = file.metadata().map_err(io_err)?.len();
    let mut head = [0u8; 8];
    let mut got = 0;
    while got < head.len() {
        match file.read(&mut head[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(io_err(e)),
        }
    }
    if got < head.len() || head != *MAGIC {
        let found = if len == 0 { "an empty file".to_string() } else { format!("{len} bytes") };
        return Err(MsgsError::NotMcap { path: path.to_path_buf(), found });
    }
    file.seek(SeekFrom::Start(0)).map_err(io_err)?;
    Ok((file, len))
}

/// The summary section behind the footer, `None` when the file has none or it does not read.
fn footer_summary(file: &mut File, len: u64) -> std::io::Result<Option<mcap::Summary>> {
    use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
    let mut reader = SummaryReader::new_with_options(SummaryReaderOptions::default().with_file_size(len));
    while let Some(event) = reader.next_event() {
        match event {
            Err(_) => return Ok(None),
            Ok(SummaryReadEvent::ReadRequest(need)) => {
                let n = file.read(reader.insert(need))?;
                reader.notify_read(n);
            }
            Ok(SummaryReadEvent::SeekRequest(to)) => {
                let pos = file.seek(to)?;
                reader.notify_seeked(pos);
            }
        }
    }
    Ok(reader.finish())
}

/// The footer's summary of `path` only (for a file that must be complete; [`Recording::open`] reads any file).
pub(crate) fn read_footer_summary(path: &Path) -> Result<McapSummary, MsgsError> {
    let (mut file, len) = open_mcap(path)?;
    let s = footer_summary(&mut file, len).map_err(|source| MsgsError::Io { path: path.to_path_buf(), source })?;
    match s {
        Some(s) if s.stats.is_some() => Ok(summary_of(&s)),
        _ => Err(MsgsError::Mcap { path: path.to_path_buf(), source: mcap::McapError::BadFooter }),
    }
}

fn summary_of(s: &mcap::Summary) -> McapSummary {
    let stats = s.stats.clone().unwrap_or_default();
    let mut topics: Vec<TopicSummary> = s
        .channels
        .values()
        .map(|ch| TopicSummary {
            topic: ch.topic.clone(),
            schema_name: ch.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default(),
            schema_encoding: ch.schema.as_ref().map(|s| s.encoding.clone()).unwrap_or_default(),
            message_encoding: ch.message_encoding.clone(),
            message_count: stats.channel_message_counts.get(&ch.id).copied().unwrap_or(0),
            metadata: ch.metadata.clone(),
        })
        .collect();
    topics.sort_by(|a, b| a.topic.cmp(&b.topic));
    McapSummary {
        message_count: stats.message_count,
        start: Stamp(stats.message_start_time as i64),
        end: Stamp(stats.message_end_time as i64),
        topics,
    }
}

// ------------------------------------------------------------------------------------------------ Recording

/// A recording opened for reading: what it holds (from its summary, or counted up to the damage), its messages,
/// attachments and metadata.
#[derive(Debug, Clone)]
pub struct Recording {
    path: PathBuf,
    file_len: u64,
    profile: String,
    library: String,
    summary: McapSummary,
    complete: bool,
    damage: Option<Damage>,
    /// The summary's indexes (a complete file).
    index: Option<(Vec<AttachmentIndex>, Vec<MetadataIndex>)>,
    /// What the scan found (a file without a summary).
    extras: Option<McapExtras>,
}

impl Recording {
    /// Opens `path`: the summary behind the footer when there is one, else a scan of the file up to its damage. A
    /// file that is not MCAP at all (no magic at the start) is an error, as is one that cannot be read.
    pub fn open(path: &Path) -> Result<Recording, MsgsError> {
        let io_err = |source| MsgsError::Io { path: path.to_path_buf(), source };
        let (mut file, len) = open_mcap(path)?;
        if let Some(s) = footer_summary(&mut file, len).map_err(io_err)?
            && s.stats.is_some()
        {
            file.seek(SeekFrom::Start(0)).map_err(io_err)?;
            let mut head = RecordStream::new(BufReader::with_capacity(4096, &file), Some(len));
            let header = head
                .next_with(|_, r| Some(if let Record::Header(h) = r { Some(h) } else { None }))
                .and_then(Result::ok)
                .flatten()
                .unwrap_or(mcap::records::Header { profile: String::new(), library: String::new() });
            return Ok(Recording {
                path: path.to_path_buf(),
                file_len: len,
                profile: header.profile,
                library: header.library,
                summary: summary_of(&s),
                complete: true,
                damage: None,
                index: Some((s.attachment_indexes.clone(), s.metadata_indexes.clone())),
                extras: None,
            });
        }
        file.seek(SeekFrom::Start(0)).map_err(io_err)?;
        Ok(Self::scan(path, file, len))
    }

    /// Counts the messages of a file without a summary, up to the damage, and keeps its attachments and metadata.
    fn scan(path: &Path, file: File, len: u64) -> Recording {
        let mut stream = RecordStream::new(BufReader::with_capacity(1 << 20, file), Some(len));
        let mut header = mcap::records::Header { profile: String::new(), library: String::new() };
        let mut counts: HashMap<u16, u64> = HashMap::new();
        let (mut start, mut end) = (u64::MAX, 0u64);
        let mut extras = McapExtras::default();
        let mut damage = None;
        loop {
            let step = stream.next_with(|_, r| {
                match r {
                    Record::Header(h) => header = h,
                    Record::Message { header, .. } => {
                        *counts.entry(header.channel_id).or_default() += 1;
                        start = start.min(header.log_time);
                        end = end.max(header.log_time);
                    }
                    Record::Attachment { header, data, .. } => {
                        extras.attachments.push((header.name, header.media_type, data.into_owned()))
                    }
                    Record::Metadata(m) => extras.metadata.push((m.name, m.metadata)),
                    _ => {}
                }
                None::<()>
            });
            match step {
                None => break,
                Some(Ok(())) => {}
                Some(Err(d)) => {
                    damage = Some(d);
                    break;
                }
            }
        }
        let mut topics: Vec<TopicSummary> = stream
            .known
            .channels
            .values()
            .map(|ch| TopicSummary {
                topic: ch.topic.clone(),
                schema_name: ch.schema_name.clone(),
                schema_encoding: ch.schema_encoding.clone(),
                message_encoding: ch.message_encoding.clone(),
                message_count: counts.get(&ch.id).copied().unwrap_or(0),
                metadata: ch.metadata.clone(),
            })
            .collect();
        topics.sort_by(|a, b| a.topic.cmp(&b.topic));
        let message_count = counts.values().sum();
        if message_count == 0 {
            (start, end) = (0, 0);
        }
        Recording {
            path: path.to_path_buf(),
            file_len: len,
            profile: header.profile,
            library: header.library,
            summary: McapSummary { message_count, start: Stamp(start as i64), end: Stamp(end as i64), topics },
            complete: false,
            damage,
            index: None,
            extras: Some(extras),
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The file's size when it was opened.
    pub fn file_len(&self) -> u64 {
        self.file_len
    }

    /// The header's profile (`ros2` for ours and rosbag2's) and writing library.
    pub fn profile(&self) -> &str {
        &self.profile
    }

    pub fn library(&self) -> &str {
        &self.library
    }

    /// Topics (one entry per channel, sorted by name), counts and the time span: the footer's summary, or what the
    /// scan counted up to the damage.
    pub fn summary(&self) -> &McapSummary {
        &self.summary
    }

    pub fn topics(&self) -> &[TopicSummary] {
        &self.summary.topics
    }

    /// The (first) channel on `name`.
    pub fn topic(&self, name: &str) -> Option<&TopicSummary> {
        self.summary.topic(name)
    }

    /// Messages on `name` (over all its channels).
    pub fn count(&self, name: &str) -> u64 {
        self.summary.topics.iter().filter(|t| t.topic == name).map(|t| t.message_count).sum()
    }

    pub fn message_count(&self) -> u64 {
        self.summary.message_count
    }

    /// Log time of the first and the last message.
    pub fn start(&self) -> Stamp {
        self.summary.start
    }

    pub fn end(&self) -> Stamp {
        self.summary.end
    }

    /// Whether the file has its summary and footer (what readers that need them, Foxglove and Python's
    /// `make_reader`, require). A file without them is read up to its damage; `humanoid log recover` completes it.
    pub fn is_complete(&self) -> bool {
        self.complete
    }

    /// Where the scan of a file without a summary stopped (`None` for a complete file, or one that ended cleanly
    /// without a summary). A complete file damaged in the middle shows it on [`Messages::damage`].
    pub fn damage(&self) -> Option<&Damage> {
        self.damage.as_ref()
    }

    /// The topic of the recording's full LiDAR frames, in the order of [`topics::LIDAR_FULL_FRAMES`] (`/livox/lidar`,
    /// else an older recording's `/lidar/points`); `None` when there are none.
    pub fn full_lidar_topic(&self) -> Option<TopicDef<sensor_msgs::PointCloud2>> {
        topics::LIDAR_FULL_FRAMES.into_iter().find(|t| self.count(t.name) > 0)
    }

    /// The topic of the recording's colour images: `/camera/image_raw/compressed`, else `/camera/image_raw` (see
    /// [`topics::CAMERA_COLOUR`]); `None` when there are none.
    pub fn colour_topic(&self) -> Option<&'static str> {
        topics::CAMERA_COLOUR.into_iter().find(|t| self.count(t) > 0)
    }

    /// The colour images in file order, whichever form they were written in (compressed or raw); an error names
    /// the topic and the message. Empty without a colour topic.
    pub fn colour_images(&self) -> Result<impl Iterator<Item = Result<Image, MsgsError>> + use<>, MsgsError> {
        let topics: Vec<&str> = self.colour_topic().into_iter().collect();
        Ok(self.messages_on(&topics)?.map(|m| m.decode_image()))
    }

    /// The messages on `topic` decoded as its type, with their log times, in file order; an error names the topic
    /// and the message.
    pub fn decoded<M: crate::RosMessage>(
        &self,
        topic: TopicDef<M>,
    ) -> Result<impl Iterator<Item = Result<(Stamp, M), MsgsError>> + use<M>, MsgsError> {
        Ok(self.messages_on(&[topic.name])?.map(|m| m.decode::<M>().map(|d| (m.log_time, d))))
    }

    /// Every message, in file order.
    pub fn messages(&self) -> Result<Messages, MsgsError> {
        let io_err = |source| MsgsError::Io { path: self.path.clone(), source };
        let file = File::open(&self.path).map_err(io_err)?;
        let len = file.metadata().map_err(io_err)?.len();
        Ok(Messages::new(BufReader::with_capacity(1 << 20, file), Some(len), &self.path))
    }

    /// The messages on `topics` only, in file order (the others are skipped without being copied).
    pub fn messages_on(&self, topics: &[&str]) -> Result<Messages, MsgsError> {
        let mut m = self.messages()?;
        m.topics = Some(topics.iter().map(|t| t.to_string()).collect());
        Ok(m)
    }

    /// The attachments and metadata records: through the summary's indexes for a complete file, else those before
    /// the damage.
    pub fn extras(&self) -> Result<McapExtras, MsgsError> {
        if let Some(x) = &self.extras {
            return Ok(x.clone());
        }
        let Some((attachments, metadata)) = &self.index else { return Ok(McapExtras::default()) };
        let path = &self.path;
        let io_err = |source| MsgsError::Io { path: path.clone(), source };
        let bad = |reason: String| MsgsError::Recording { path: path.clone(), reason };
        let mut file = File::open(path).map_err(io_err)?;
        let mut record = |offset: u64, length: u64| -> Result<Vec<u8>, MsgsError> {
            if length < 9 || offset.saturating_add(length) > self.file_len {
                return Err(bad(format!("index entry at {offset} (+{length}) lies outside the file")));
            }
            file.seek(SeekFrom::Start(offset)).map_err(io_err)?;
            let mut buf = vec![0u8; length as usize];
            file.read_exact(&mut buf).map_err(io_err)?;
            Ok(buf)
        };
        let mut out = McapExtras::default();
        let mut items: Vec<(u64, u64, bool)> = attachments.iter().map(|a| (a.offset, a.length, true)).collect();
        items.extend(metadata.iter().map(|m| (m.offset, m.length, false)));
        items.sort();
        for (offset, length, _) in items {
            let buf = record(offset, length)?;
            match mcap::parse_record(buf[0], &buf[9..]) {
                Ok(Record::Attachment { header, data, .. }) => {
                    out.attachments.push((header.name, header.media_type, data.into_owned()))
                }
                Ok(Record::Metadata(m)) => out.metadata.push((m.name, m.metadata)),
                Ok(r) => return Err(bad(format!("index entry at {offset} points at record 0x{:02x}", r.opcode()))),
                Err(source) => return Err(MsgsError::Mcap { path: path.clone(), source }),
            }
        }
        Ok(out)
    }
}

// ------------------------------------------------------------------------------------------------ Messages

/// The messages of a recording in file order, streaming (one chunk in memory at a time). At the damage of a cut or
/// broken file it logs one warning and ends; [`Messages::damage`] says where.
pub struct Messages<R: Read = BufReader<File>> {
    stream: RecordStream<R>,
    path: PathBuf,
    topics: Option<Vec<String>>,
    yielded: u64,
    damage: Option<Damage>,
    warn: bool,
}

impl<R: Read> Messages<R> {
    fn new(source: R, file_len: Option<u64>, path: &Path) -> Self {
        Messages {
            stream: RecordStream::new(source, file_len),
            path: path.to_path_buf(),
            topics: None,
            yielded: 0,
            damage: None,
            warn: true,
        }
    }

    /// Reads from any byte source; `name` is what the warning calls it.
    pub fn from_reader(source: R, name: &str) -> Self {
        Self::new(source, None, Path::new(name))
    }

    /// No warning at the damage (the caller reports it).
    pub fn quiet(mut self) -> Self {
        self.warn = false;
        self
    }

    /// Where the file stopped being readable, once the iterator has ended there; `None` while reading and after a
    /// clean end.
    pub fn damage(&self) -> Option<&Damage> {
        self.damage.as_ref()
    }

    /// Whether the iterator stopped at damage rather than at the end of the file.
    pub fn ended_early(&self) -> bool {
        self.damage.is_some()
    }

    /// Messages read from the file so far, on every topic (the filter aside).
    pub fn messages_read(&self) -> u64 {
        self.stream.messages
    }

    /// Messages yielded so far.
    pub fn yielded(&self) -> u64 {
        self.yielded
    }

    fn take_damage(&mut self) -> Option<Damage> {
        self.damage.take()
    }
}

impl<R: Read> Iterator for Messages<R> {
    type Item = McapMessage;

    fn next(&mut self) -> Option<McapMessage> {
        let topics = &self.topics;
        let step = self.stream.next_with(|known, r| {
            let Record::Message { header, data } = r else { return None };
            let ch = known.channels.get(&header.channel_id)?;
            if topics.as_ref().is_some_and(|t| !t.iter().any(|t| *t == ch.topic)) {
                return None;
            }
            Some(message(ch, &header, data.into_owned()))
        });
        match step {
            None => None,
            Some(Ok(m)) => {
                self.yielded += 1;
                Some(m)
            }
            Some(Err(d)) => {
                if self.warn {
                    tracing::warn!(
                        "{}: the recording ends early ({d}); read the {} messages before it. \
                         `humanoid log recover {}` rewrites it as a complete file",
                        self.path.display(),
                        d.messages,
                        self.path.display()
                    );
                }
                self.damage = Some(d);
                None
            }
        }
    }
}

fn message(ch: &ChannelInfo, h: &MessageHeader, data: Vec<u8>) -> McapMessage {
    McapMessage {
        topic: ch.topic.clone(),
        schema_name: ch.schema_name.clone(),
        message_encoding: ch.message_encoding.clone(),
        log_time: Stamp(h.log_time as i64),
        publish_time: Stamp(h.publish_time as i64),
        sequence: h.sequence,
        data,
    }
}

/// The messages of an MCAP file in file order, strict: the damage of a cut or broken file is an error item (the
/// last one). Commands read with [`Recording::messages`], which warns and ends there instead.
pub struct McapReader<R: Read> {
    inner: Messages<R>,
}

impl McapReader<BufReader<File>> {
    pub fn open(path: &Path) -> Result<Self, MsgsError> {
        let (file, len) = open_mcap(path)?;
        Ok(McapReader { inner: Messages::new(BufReader::with_capacity(1 << 20, file), Some(len), path).quiet() })
    }
}

impl<R: Read> McapReader<R> {
    /// Reads from any byte source; `name` is what errors call it.
    pub fn from_reader(source: R, name: &str) -> Self {
        McapReader { inner: Messages::from_reader(source, name).quiet() }
    }
}

impl<R: Read> Iterator for McapReader<R> {
    type Item = Result<McapMessage, MsgsError>;

    fn next(&mut self) -> Option<Self::Item> {
        match self.inner.next() {
            Some(m) => Some(Ok(m)),
            None => {
                let damage = self.inner.take_damage()?;
                Some(Err(MsgsError::Damaged { path: self.inner.path.clone(), damage }))
            }
        }
    }
}

// ------------------------------------------------------------------------------------------------ recover

/// What [`recover`] kept.
#[derive(Debug, Clone, PartialEq)]
pub struct Recovered {
    pub input: PathBuf,
    pub output: PathBuf,
    /// The input's header profile (`ros2`), kept in the output.
    pub profile: String,
    pub messages: u64,
    /// Messages per topic.
    pub topics: BTreeMap<String, u64>,
    pub schemas: usize,
    pub channels: usize,
    pub attachments: usize,
    pub metadata: usize,
    /// Records that are not data (private or unknown opcodes): not copied.
    pub skipped_records: u64,
    /// Log time of the first and last message kept.
    pub start: Stamp,
    pub end: Stamp,
    /// Where the input stopped being readable (`None`: it read to its end).
    pub damage: Option<Damage>,
    pub bytes_in: u64,
    pub bytes_out: u64,
}

/// Why [`recover`]'s copy loop stops before the end of the file.
enum Stop {
    DataEnd,
    Write(mcap::McapError),
}

/// Removes a temporary file unless it was kept.
struct TempFile {
    path: PathBuf,
    keep: bool,
}

impl Drop for TempFile {
    fn drop(&mut self) {
        if !self.keep {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// Rewrites every schema, channel (with its metadata), message, attachment and metadata record of `input` that
/// reads before its damage into `output`, a complete MCAP file: the input's profile (`ros2`), zstd chunks, message
/// indexes, summary and footer; channel and schema ids, sequences and times as they were. Written to a temporary
/// file beside `output` and renamed, so a failure leaves nothing half-written (an existing `output` is replaced:
/// refusing is the caller's choice). `input` may be complete; then every message is kept.
pub fn recover(input: &Path, output: &Path) -> Result<Recovered, MsgsError> {
    let (file, bytes_in) = open_mcap(input)?;
    let out_err = |source| MsgsError::Io { path: output.to_path_buf(), source };
    let dir = match output.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = output
        .file_name()
        .ok_or_else(|| MsgsError::Recording { path: output.to_path_buf(), reason: "not a file name".into() })?;
    let tmp =
        TempFile { path: dir.join(format!(".{}.recover-{}", name.to_string_lossy(), std::process::id())), keep: false };
    let tmp_err = |source| MsgsError::Io { path: tmp.path.clone(), source };
    let mcap_err = |source| MsgsError::Mcap { path: tmp.path.clone(), source };

    let mut stream = RecordStream::new(BufReader::with_capacity(1 << 20, file), Some(bytes_in));
    // The header comes first; the writer needs its profile before anything is written.
    let mut profile = String::new();
    let mut library = String::new();
    let mut pending: Option<Result<(), Damage>> = None;
    match stream.next_with(|_, r| Some(if let Record::Header(h) = r { Some(h) } else { None })) {
        Some(Ok(Some(h))) => (profile, library) = (h.profile, h.library),
        Some(Ok(None)) => {}
        Some(Err(d)) => pending = Some(Err(d)),
        None => {}
    }
    if profile.is_empty() {
        profile = "ros2".into();
    }
    let recovered_by = concat!("humanoid-msgs/", env!("CARGO_PKG_VERSION"), " log recover");
    let library = if library.is_empty() { recovered_by.to_string() } else { format!("{library}; {recovered_by}") };
    let out = File::create(&tmp.path).map_err(tmp_err)?;
    let opts = mcap::WriteOptions::new()
        .profile(profile.clone())
        .library(library)
        .compression(Some(mcap::Compression::Zstd))
        .chunk_size(Some(4 << 20))
        .compression_threads(0);
    let mut w = opts.create(BufWriter::with_capacity(1 << 20, out)).map_err(mcap_err)?;

    let mut r = Recovered {
        input: input.to_path_buf(),
        output: output.to_path_buf(),
        profile,
        messages: 0,
        topics: BTreeMap::new(),
        schemas: 0,
        channels: 0,
        attachments: 0,
        metadata: 0,
        skipped_records: 0,
        start: Stamp(0),
        end: Stamp(0),
        damage: None,
        bytes_in,
        bytes_out: 0,
    };
    let (mut start, mut end) = (u64::MAX, 0u64);
    let mut written_schemas = std::collections::HashSet::new();
    let mut written_channels = std::collections::HashSet::new();
    if let Some(Err(d)) = pending {
        r.damage = Some(d);
    } else {
        // Written inside the callback: a record's data is borrowed from the reader.
        let step = stream.next_with(|known, rec| -> Option<Stop> {
            let res = match rec {
                Record::Schema { header, data } => {
                    if written_schemas.insert(header.id) {
                        r.schemas += 1;
                    }
                    w.add_schema_with_id(header.id, &header.name, &header.encoding, data.as_ref()).map(|_| ())
                }
                Record::Channel(ch) => {
                    if written_channels.insert(ch.id) {
                        r.channels += 1;
                    }
                    w.add_channel_with_id(ch.id, ch.schema_id, &ch.topic, &ch.message_encoding, &ch.metadata)
                        .map(|_| ())
                }
                Record::Message { header, data } => {
                    let topic = known.channels.get(&header.channel_id).map(|c| c.topic.as_str()).unwrap_or("");
                    *r.topics.entry(topic.to_string()).or_default() += 1;
                    r.messages += 1;
                    start = start.min(header.log_time);
                    end = end.max(header.log_time);
                    w.write_to_known_channel(&header, data.as_ref())
                }
                Record::Attachment { header, data, .. } => {
                    r.attachments += 1;
                    w.attach(&mcap::Attachment {
                        log_time: header.log_time,
                        create_time: header.create_time,
                        name: header.name,
                        media_type: header.media_type,
                        data,
                    })
                }
                Record::Metadata(m) => {
                    r.metadata += 1;
                    w.write_metadata(&m)
                }
                // The data section ends here: the summary that follows is rebuilt by the writer.
                Record::DataEnd(_) => return Some(Stop::DataEnd),
                Record::Unknown { .. } => {
                    r.skipped_records += 1;
                    Ok(())
                }
                _ => Ok(()),
            };
            res.err().map(Stop::Write)
        });
        match step {
            None | Some(Ok(Stop::DataEnd)) => {}
            Some(Ok(Stop::Write(e))) => return Err(mcap_err(e)),
            Some(Err(d)) => r.damage = Some(d),
        }
    }
    if r.messages > 0 {
        (r.start, r.end) = (Stamp(start as i64), Stamp(end as i64));
    }
    w.finish().map_err(mcap_err)?;
    let file = w.into_inner().into_inner().map_err(|e| tmp_err(e.into_error()))?;
    file.sync_all().map_err(tmp_err)?;
    r.bytes_out = file.metadata().map_err(tmp_err)?.len();
    drop(file);
    // The new file reads as complete, with every message counted.
    let check = read_footer_summary(&tmp.path)?;
    if check.message_count != r.messages {
        return Err(MsgsError::Recording {
            path: tmp.path.clone(),
            reason: format!("wrote {} messages but its summary counts {}", r.messages, check.message_count),
        });
    }
    std::fs::rename(&tmp.path, output).map_err(out_err)?;
    let mut tmp = tmp;
    tmp.keep = true;
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::McapWriter;
    use crate::ros::{sensor_msgs, std_msgs};
    use std::io::Cursor;

    /// A recording in small chunks (each flushed as it closes, like the runtime's log) on three topics, with an
    /// attachment and a metadata record between them.
    fn record(chunk: u64) -> Vec<u8> {
        let mut w = McapWriter::streaming(Cursor::new(Vec::new()), chunk).expect("writer");
        let js = w.add(topics::JOINT_STATES).expect("topic");
        let ev = w.add(topics::RUNTIME_EVENTS).expect("topic");
        let lidar = w.add(topics::LIDAR).expect("topic");
        w.write_attachment("config/robot.toml", "application/toml", Stamp(5), b"name = \"r\"\n").expect("attach");
        for i in 0..60i64 {
            let m = sensor_msgs::JointState {
                name: vec!["head_pan".into()],
                position: vec![i as f64],
                ..Default::default()
            };
            w.write(js, Stamp(100 + 10 * i), &m).expect("write");
            if i % 7 == 0 {
                w.write(ev, Stamp(101 + 10 * i), &std_msgs::String { data: format!("event {i}") }).expect("write");
            }
            if i % 10 == 0 {
                let pc = sensor_msgs::PointCloud2 { data: vec![i as u8; 200], ..Default::default() };
                w.write(lidar, Stamp(102 + 10 * i), &pc).expect("write");
            }
            if i == 30 {
                w.write_metadata("calibration", BTreeMap::from([("k".into(), "v".into())])).expect("metadata");
            }
        }
        w.finish().expect("finish").into_inner()
    }

    fn key(m: &McapMessage) -> (String, Stamp, u32, Vec<u8>) {
        (m.topic.clone(), m.log_time, m.sequence, m.data.clone())
    }

    #[test]
    fn a_complete_file_reads_from_its_summary() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("full.mcap");
        std::fs::write(&path, record(4 << 20)).expect("write");
        let rec = Recording::open(&path).expect("opens");
        assert!(rec.is_complete() && rec.damage().is_none());
        assert_eq!(rec.profile(), "ros2");
        assert_eq!(rec.count(topics::JOINT_STATES.name), 60);
        assert_eq!(rec.count(topics::RUNTIME_EVENTS.name), 9);
        assert_eq!(rec.message_count(), 75);
        assert_eq!((rec.start(), rec.end()), (Stamp(100), Stamp(690)));
        assert_eq!(rec.full_lidar_topic().map(|t| t.name), Some(topics::LIDAR.name));
        let lidar = rec.topic(topics::LIDAR.name).expect("lidar");
        assert!(lidar.metadata["offered_qos_profiles"].contains("best_effort"));
        let mut it = rec.messages().expect("messages");
        let all: Vec<McapMessage> = it.by_ref().collect();
        assert_eq!(all.len(), 75);
        assert!(it.damage().is_none() && !it.ended_early());
        let js: sensor_msgs::JointState = all[0].decode().expect("joint state");
        assert_eq!(js.position, [0.0]);
        let on = rec.messages_on(&[topics::RUNTIME_EVENTS.name]).expect("messages");
        assert_eq!(on.map(|m| m.topic).collect::<Vec<_>>(), vec![topics::RUNTIME_EVENTS.name.to_string(); 9]);
        let x = rec.extras().expect("extras");
        assert_eq!(x.attachment("config/robot.toml"), Some(&b"name = \"r\"\n"[..]));
        assert_eq!(x.metadata("calibration").map(|m| m["k"].as_str()), Some("v"));
        assert_eq!(McapExtras::read(&path).expect("extras"), x);
    }

    /// A file cut at every byte offset (a killed run, a copy that stopped): never a panic; the messages read are a
    /// prefix of the whole file's; the scan counts what the iterator yields; the strict reader ends with an error;
    /// a recovered copy is complete and holds the same messages.
    #[test]
    fn a_file_cut_anywhere_reads_up_to_the_cut() {
        let dir = tempfile::tempdir().expect("tempdir");
        let bytes = record(1024);
        let full: Vec<_> =
            McapReader::from_reader(Cursor::new(&bytes), "mem").map(|m| key(&m.expect("reads"))).collect();
        assert_eq!(full.len(), 75);
        let path = dir.path().join("cut.mcap");
        let out = dir.path().join("recovered.mcap");
        let mut seen_partial = 0;
        for cut in (0..200).chain((200..bytes.len()).step_by(5)).chain([bytes.len() - 1]) {
            std::fs::write(&path, &bytes[..cut]).expect("write");
            let rec = match Recording::open(&path) {
                Ok(r) => r,
                Err(e) => {
                    assert!(cut < 8, "cut at {cut}: {e}");
                    assert!(matches!(e, MsgsError::NotMcap { .. }), "{e}");
                    continue;
                }
            };
            assert!(!rec.is_complete(), "cut at {cut}");
            assert!(rec.damage().is_some(), "cut at {cut}");
            let mut it = rec.messages().expect("messages");
            let got: Vec<_> = it.by_ref().map(|m| key(&m)).collect();
            assert_eq!(got[..], full[..got.len()], "cut at {cut}: a prefix");
            let d = it.damage().expect("the iterator says it ended early");
            assert_eq!(d.messages, got.len() as u64);
            assert_eq!(Some(d), rec.damage(), "cut at {cut}");
            assert!(d.offset <= cut as u64);
            assert_eq!(rec.message_count(), got.len() as u64, "cut at {cut}");
            for t in rec.topics() {
                let n = got.iter().filter(|g| g.0 == t.topic).count() as u64;
                assert_eq!(t.message_count, n, "cut at {cut}: {}", t.topic);
            }
            let strict: Vec<_> = McapReader::open(&path).expect("opens").collect();
            assert!(matches!(strict.last(), Some(Err(MsgsError::Damaged { .. }))), "cut at {cut}");
            assert_eq!(strict.len(), got.len() + 1);
            if !got.is_empty() && got.len() < full.len() {
                seen_partial += 1;
            }
            if cut % 31 == 0 || cut == bytes.len() - 1 {
                let r = recover(&path, &out).expect("recovers");
                assert_eq!(r.messages, got.len() as u64);
                // Cut in the summary: the data section was whole.
                match &r.damage {
                    Some(d) => assert_eq!(Some(d), rec.damage()),
                    None => assert_eq!(got.len(), full.len(), "cut at {cut}"),
                }
                let back = Recording::open(&out).expect("opens");
                assert!(back.is_complete(), "cut at {cut}");
                assert_eq!(back.message_count(), got.len() as u64);
                let again: Vec<_> = back.messages().expect("messages").map(|m| key(&m)).collect();
                assert_eq!(again, got);
                assert_eq!(back.extras().expect("extras"), rec.extras().expect("extras"));
                for t in rec.topics() {
                    let b = back.topic(&t.topic).expect("channel kept");
                    assert_eq!((&b.schema_name, &b.metadata), (&t.schema_name, &t.metadata));
                }
            }
        }
        assert!(seen_partial > 100, "the cuts fall between messages: {seen_partial}");
    }

    /// Colour images read the same from a raw recording and a compressed one; a corrupt JPEG is an error that names
    /// the topic and the stamp.
    #[test]
    fn colour_images_read_in_either_form() {
        let dir = tempfile::tempdir().expect("tempdir");
        let data: Vec<u8> = (0..16 * 8 * 3).map(|i| (i % 200) as u8).collect();
        let img = Image::new(Stamp(1_000_000_007), "camera", 16, 8, crate::ImageEncoding::Rgb8, data).expect("size");
        let write = |name: &str, compressed: Option<crate::Codec>, corrupt: bool| {
            let path = dir.path().join(name);
            let mut w = McapWriter::create(&path).expect("writer");
            let raw = w.add(topics::CAMERA_IMAGE).expect("topic");
            let comp = w.add(topics::CAMERA_IMAGE_COMPRESSED).expect("topic");
            for k in 0..3 {
                let mut im = img.clone();
                im.stamp = img.stamp.add_nanos(k);
                match compressed {
                    None => w.write(raw, im.stamp, &im.to_ros()).expect("write"),
                    Some(c) => {
                        let mut m = im.to_ros_compressed(c).expect("encodes");
                        if corrupt && k == 1 {
                            m.data.truncate(20);
                        }
                        w.write(comp, im.stamp, &m).expect("write")
                    }
                }
            }
            w.finish().expect("finish");
            Recording::open(&path).expect("opens")
        };
        let raw = write("raw.mcap", None, false);
        assert_eq!(raw.colour_topic(), Some(topics::CAMERA_IMAGE.name));
        let from_raw: Vec<Image> = raw.colour_images().expect("images").collect::<Result<_, _>>().expect("decode");
        assert_eq!(from_raw.len(), 3);
        assert_eq!(from_raw[0], img);
        let png = write("png.mcap", Some(crate::Codec::Png), false);
        assert_eq!(png.colour_topic(), Some(topics::CAMERA_IMAGE_COMPRESSED.name));
        let from_png: Vec<Image> = png.colour_images().expect("images").collect::<Result<_, _>>().expect("decode");
        assert_eq!(from_png, from_raw, "PNG is lossless");
        let bad = write("bad.mcap", Some(crate::Codec::Jpeg { quality: 90 }), true);
        let got: Vec<Result<Image, MsgsError>> = bad.colour_images().expect("images").collect();
        assert!(got[0].is_ok() && got[2].is_ok());
        let e = got[1].as_ref().expect_err("corrupt").to_string();
        assert!(e.contains(topics::CAMERA_IMAGE_COMPRESSED.name) && e.contains("1.000000008"), "{e}");
        let ts: Vec<Stamp> = raw.decoded(topics::CAMERA_IMAGE).expect("typed").map(|r| r.expect("decodes").0).collect();
        assert_eq!(ts, [Stamp(1_000_000_007), Stamp(1_000_000_008), Stamp(1_000_000_009)]);
        let none: Vec<_> = png.decoded(topics::CAMERA_IMAGE).expect("typed").collect();
        assert!(none.is_empty());
    }

    #[test]
    fn recovering_a_complete_file_keeps_everything() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (path, out) = (dir.path().join("a.mcap"), dir.path().join("b.mcap"));
        std::fs::write(&path, record(2048)).expect("write");
        let r = recover(&path, &out).expect("recovers");
        assert!(r.damage.is_none());
        assert_eq!((r.messages, r.attachments, r.metadata), (75, 1, 1));
        assert_eq!(r.topics[topics::JOINT_STATES.name], 60);
        let (a, b) = (Recording::open(&path).expect("a"), Recording::open(&out).expect("b"));
        assert_eq!(a.summary(), b.summary());
        let ka: Vec<_> = a.messages().expect("a").map(|m| key(&m)).collect();
        let kb: Vec<_> = b.messages().expect("b").map(|m| key(&m)).collect();
        assert_eq!(ka, kb);
        // The same input, the same bytes.
        let out2 = dir.path().join("c.mcap");
        recover(&path, &out2).expect("recovers");
        assert_eq!(std::fs::read(&out).expect("b"), std::fs::read(&out2).expect("c"));
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .expect("dir")
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
            .collect();
        assert!(left.is_empty(), "no temporary file left: {left:?}");
    }

    #[test]
    fn a_file_that_is_not_mcap_is_refused_by_name() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("notes.txt");
        std::fs::write(&path, "not a recording at all\n").expect("write");
        let e = Recording::open(&path).expect_err("refused");
        assert!(matches!(e, MsgsError::NotMcap { .. }), "{e}");
        assert!(e.to_string().contains("notes.txt") && e.to_string().contains("not an MCAP file"), "{e}");
        std::fs::write(&path, "").expect("write");
        let e = Recording::open(&path).expect_err("refused");
        assert!(e.to_string().contains("empty"), "{e}");
        let out = dir.path().join("out.mcap");
        assert!(recover(&path, &out).is_err());
        assert!(McapReader::open(&path).is_err());
        assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 1, "nothing written");
        let e = Recording::open(&dir.path().join("missing.mcap")).expect_err("missing");
        assert!(e.to_string().contains("missing.mcap"), "{e}");
    }
}
