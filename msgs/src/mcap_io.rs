//! MCAP recordings in the ROS 2 profile, as rosbag2 writes them and Foxglove, `ros2 bag`, the Python `mcap` readers
//! and `rosbags` read them: header profile `ros2`, one schema per message type (encoding `ros2msg`, the full `.msg`
//! text with dependencies), channels with message encoding `cdr` and rosbag2's `offered_qos_profiles` metadata,
//! zstd-compressed chunks, message indexes and a summary.
//!
//! The writer records no wall-clock time and no host name: the same messages give the same bytes. Reading is
//! [`crate::recording`]'s: [`crate::Recording`] for any file, a cut one too.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::marker::PhantomData;
use std::path::{Path, PathBuf};

use crate::ros::sensor_msgs;
use crate::{Image, MsgsError, RosMessage, Stamp, cdr};

pub use crate::recording::{McapExtras, McapReader};

/// The quality of service a topic was offered with (what rosbag2 stores so that playback offers the same).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Qos {
    /// Reliable, volatile, keep-last 10: ordinary sensor and state topics.
    Reliable,
    /// Best effort, volatile, keep-last 5 (`rclcpp::SensorDataQoS`).
    SensorData,
    /// Reliable, transient-local, keep-last 1: latched topics such as `/tf_static`.
    Latched,
}

impl Qos {
    /// The `offered_qos_profiles` YAML of a single publisher, in rosbag2's (Jazzy) form.
    pub fn offered_qos_profiles(self) -> String {
        let (depth, reliability, durability) = match self {
            Qos::Reliable => (10, "reliable", "volatile"),
            Qos::SensorData => (5, "best_effort", "volatile"),
            Qos::Latched => (1, "reliable", "transient_local"),
        };
        let inf = "\n    sec: 9223372036\n    nsec: 854775807";
        format!(
            "- history: keep_last\n  depth: {depth}\n  reliability: {reliability}\n  durability: {durability}\n  \
             deadline:{inf}\n  lifespan:{inf}\n  liveliness: automatic\n  liveliness_lease_duration:{inf}\n  \
             avoid_ros_namespace_conventions: false"
        )
    }
}

/// A channel of the writer that carries messages of type `M`.
#[derive(Debug)]
pub struct Topic<M> {
    id: u16,
    _type: PhantomData<fn(M)>,
}

impl<M> Clone for Topic<M> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<M> Copy for Topic<M> {}

impl<M> Topic<M> {
    /// The MCAP channel id (for [`McapWriter::write_cdr`] when the payload was encoded elsewhere).
    pub fn channel_id(self) -> u16 {
        self.id
    }
}

/// Writes a ROS 2 MCAP file.
pub struct McapWriter<W: Write + Seek> {
    inner: mcap::Writer<W>,
    path: PathBuf,
    topics: HashMap<u16, String>,
    sequence: HashMap<u16, u32>,
    scratch: Vec<u8>,
}

impl McapWriter<BufWriter<File>> {
    /// Creates (truncates) `path`.
    pub fn create(path: &Path) -> Result<Self, MsgsError> {
        let file = File::create(path).map_err(|source| MsgsError::Io { path: path.to_path_buf(), source })?;
        let mut w = Self::new(BufWriter::with_capacity(1 << 20, file))?;
        w.path = path.to_path_buf();
        Ok(w)
    }
}

impl<W: Write + Seek> McapWriter<W> {
    /// A writer with zstd chunks of 4 MiB (a few images, or a few hundred small messages, per chunk).
    pub fn new(w: W) -> Result<Self, MsgsError> {
        let opts = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("humanoid-msgs/", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(4 << 20))
            // One compression thread: the output must not depend on the machine's core count.
            .compression_threads(0);
        Self::with_options(w, opts)
    }

    /// A writer for a log that must survive a crash: small zstd chunks of `chunk_size` bytes, each written out as it
    /// closes (pair it with an unbuffered sink, or call [`McapWriter::flush`] now and then).
    pub fn streaming(w: W, chunk_size: u64) -> Result<Self, MsgsError> {
        let opts = mcap::WriteOptions::new()
            .profile("ros2")
            .library(concat!("humanoid-msgs/", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(chunk_size.max(1024)))
            .compression_threads(0);
        Self::with_options(w, opts)
    }

    /// Names the file in error messages (for writers made with [`McapWriter::new`] on a file opened elsewhere).
    pub fn set_path(&mut self, path: &Path) {
        self.path = path.to_path_buf();
    }

    /// A writer with the caller's `mcap` options (the profile is forced to `ros2`).
    pub fn with_options(w: W, opts: mcap::WriteOptions) -> Result<Self, MsgsError> {
        let path = PathBuf::from("<stream>");
        let inner = opts.profile("ros2").create(w).map_err(|source| MsgsError::Mcap { path: path.clone(), source })?;
        Ok(McapWriter { inner, path, topics: HashMap::new(), sequence: HashMap::new(), scratch: Vec::new() })
    }

    /// Adds a channel `topic` of type `M` (its schema added once per type).
    pub fn add_topic<M: RosMessage>(&mut self, topic: &str, qos: Qos) -> Result<Topic<M>, MsgsError> {
        let id = self.add_channel(topic, M::NAME, qos)?;
        Ok(Topic { id, _type: PhantomData })
    }

    /// Adds the registry's channel `def` (see [`crate::topics`]).
    pub fn add<M: RosMessage>(&mut self, def: crate::TopicDef<M>) -> Result<Topic<M>, MsgsError> {
        self.add_topic(def.name, def.qos)
    }

    /// Adds a channel from its untyped registry entry; returns the channel id for [`McapWriter::write_cdr`].
    pub fn add_spec(&mut self, spec: &crate::TopicSpec) -> Result<u16, MsgsError> {
        self.add_channel(spec.name, spec.type_name, spec.qos)
    }

    fn add_channel(&mut self, topic: &str, type_name: &'static str, qos: Qos) -> Result<u16, MsgsError> {
        let text = crate::ros::schema_text(type_name).ok_or(MsgsError::UnknownType { type_name })?;
        let path = self.path.clone();
        let err = |source| MsgsError::Mcap { path: path.clone(), source };
        let schema = self.inner.add_schema(type_name, "ros2msg", text.as_bytes()).map_err(err)?;
        let metadata = BTreeMap::from([("offered_qos_profiles".to_string(), qos.offered_qos_profiles())]);
        let id = self.inner.add_channel(schema, topic, "cdr", &metadata).map_err(err)?;
        self.topics.insert(id, topic.to_string());
        Ok(id)
    }

    /// Writes `msg` received at `log_time` (publish time the same).
    pub fn write<M: RosMessage>(&mut self, topic: Topic<M>, log_time: Stamp, msg: &M) -> Result<(), MsgsError> {
        let mut buf = std::mem::take(&mut self.scratch);
        cdr::to_writer(msg, &mut buf).map_err(|source| MsgsError::Cdr { type_name: M::NAME, source })?;
        let r = self.write_cdr(topic.id, log_time, log_time, &buf);
        self.scratch = buf;
        r
    }

    /// Writes an already encoded CDR payload on channel `channel_id` (from [`Topic::channel_id`]).
    pub fn write_cdr(
        &mut self,
        channel_id: u16,
        log_time: Stamp,
        publish_time: Stamp,
        payload: &[u8],
    ) -> Result<(), MsgsError> {
        let topic = || self.topics.get(&channel_id).cloned().unwrap_or_default();
        for t in [log_time, publish_time] {
            if t.nanos() < 0 {
                return Err(MsgsError::NegativeTime { topic: topic(), stamp_ns: t.nanos() });
            }
        }
        let seq = self.sequence.entry(channel_id).or_insert(0);
        *seq += 1;
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: *seq,
            log_time: log_time.nanos() as u64,
            publish_time: publish_time.nanos() as u64,
        };
        let path = self.path.clone();
        self.inner.write_to_known_channel(&header, payload).map_err(|source| MsgsError::Mcap { path, source })
    }

    /// Adds a metadata record (e.g. how the recording was made).
    pub fn write_metadata(&mut self, name: &str, entries: BTreeMap<String, String>) -> Result<(), MsgsError> {
        let m = mcap::records::Metadata { name: name.to_string(), metadata: entries };
        let path = self.path.clone();
        self.inner.write_metadata(&m).map_err(|source| MsgsError::Mcap { path, source })
    }

    /// Adds an attachment (a config file, a calibration) recorded at `log_time`; finishes the current chunk first.
    pub fn write_attachment(
        &mut self,
        name: &str,
        media_type: &str,
        log_time: Stamp,
        data: &[u8],
    ) -> Result<(), MsgsError> {
        let t = log_time.nanos().max(0) as u64;
        let a = mcap::Attachment {
            log_time: t,
            create_time: t,
            name: name.to_string(),
            media_type: media_type.to_string(),
            data: std::borrow::Cow::Borrowed(data),
        };
        let path = self.path.clone();
        self.inner.attach(&a).map_err(|source| MsgsError::Mcap { path, source })
    }

    /// Ends the current chunk and flushes the sink: a reader of the file as it is now (a crash right after) gets every
    /// message written so far.
    pub fn flush(&mut self) -> Result<(), MsgsError> {
        let path = self.path.clone();
        self.inner.flush().map_err(|source| MsgsError::Mcap { path, source })
    }

    /// Writes the summary and footer and returns the sink, flushed.
    pub fn finish(mut self) -> Result<W, MsgsError> {
        let path = self.path.clone();
        self.inner.finish().map_err(|source| MsgsError::Mcap { path: path.clone(), source })?;
        let mut w = self.inner.into_inner();
        w.flush().map_err(|source| MsgsError::Io { path, source })?;
        Ok(w)
    }
}

/// One message of a recording, still encoded.
#[derive(Debug, Clone, PartialEq)]
pub struct McapMessage {
    pub topic: String,
    /// `pkg/msg/Type`.
    pub schema_name: String,
    pub message_encoding: String,
    pub log_time: Stamp,
    pub publish_time: Stamp,
    pub sequence: u32,
    pub data: Vec<u8>,
}

impl McapMessage {
    /// Decodes the payload as `M`, after checking that the channel says it is `M` in CDR.
    pub fn decode<M: RosMessage>(&self) -> Result<M, MsgsError> {
        if self.message_encoding != "cdr" {
            return Err(MsgsError::MessageEncoding {
                topic: self.topic.clone(),
                encoding: self.message_encoding.clone(),
            });
        }
        if self.schema_name != M::NAME {
            return Err(MsgsError::SchemaMismatch {
                topic: self.topic.clone(),
                sequence: self.sequence,
                found: self.schema_name.clone(),
                expected: M::NAME,
            });
        }
        M::from_cdr(&self.data).map_err(|source| self.context(MsgsError::Cdr { type_name: M::NAME, source }))
    }

    /// The image of a `sensor_msgs/Image` or a `sensor_msgs/CompressedImage` message, whichever the channel
    /// carries (a recording's colour camera in either form, see [`crate::topics::CAMERA_COLOUR`]).
    pub fn decode_image(&self) -> Result<Image, MsgsError> {
        if self.schema_name == sensor_msgs::CompressedImage::NAME {
            let m = self.decode::<sensor_msgs::CompressedImage>()?;
            Image::from_ros_compressed(&m).map_err(|e| self.context(e))
        } else {
            let m = self.decode::<sensor_msgs::Image>()?;
            Image::from_ros(&m).map_err(|e| self.context(e))
        }
    }

    /// `e`, saying which message it is about.
    pub fn context(&self, e: MsgsError) -> MsgsError {
        MsgsError::Message {
            topic: self.topic.clone(),
            sequence: self.sequence,
            log_time: self.log_time,
            source: Box::new(e),
        }
    }
}

/// One topic of a recording's summary.
#[derive(Debug, Clone, PartialEq)]
pub struct TopicSummary {
    pub topic: String,
    pub schema_name: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    pub message_count: u64,
    pub metadata: BTreeMap<String, String>,
}

/// What a recording's summary section says: its profile-independent statistics and topics (sorted by name).
#[derive(Debug, Clone, PartialEq)]
pub struct McapSummary {
    pub message_count: u64,
    pub start: Stamp,
    pub end: Stamp,
    pub topics: Vec<TopicSummary>,
}

impl McapSummary {
    pub fn topic(&self, name: &str) -> Option<&TopicSummary> {
        self.topics.iter().find(|t| t.topic == name)
    }

    /// Reads the summary section only (seeks to the footer; the messages are not read): an error for a file
    /// without one. [`crate::Recording::open`] reads any file, a cut one too.
    pub fn read(path: &Path) -> Result<McapSummary, MsgsError> {
        crate::recording::read_footer_summary(path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::{geometry_msgs, sensor_msgs, tf2_msgs};
    use std::io::Cursor;

    fn record() -> Vec<u8> {
        let mut w = McapWriter::new(Cursor::new(Vec::new())).expect("writer");
        let tf: Topic<tf2_msgs::TFMessage> = w.add_topic("/tf_static", Qos::Latched).expect("topic");
        let js: Topic<sensor_msgs::JointState> = w.add_topic("/joint_states", Qos::Reliable).expect("topic");
        let t = geometry_msgs::TransformStamped { child_frame_id: "lidar".into(), ..Default::default() };
        w.write(tf, Stamp(10), &tf2_msgs::TFMessage { transforms: vec![t] }).expect("write");
        for i in 0..5 {
            let m = sensor_msgs::JointState {
                name: vec!["head_pan".into()],
                position: vec![i as f64],
                ..Default::default()
            };
            w.write(js, Stamp(20 + i), &m).expect("write");
        }
        w.write_metadata("sim", BTreeMap::from([("seed".into(), "7".into())])).expect("metadata");
        w.finish().expect("finish").into_inner()
    }

    #[test]
    fn writes_and_reads_back_typed_messages() {
        let bytes = record();
        assert_eq!(bytes, record(), "same messages, same bytes");
        let msgs: Vec<McapMessage> =
            McapReader::from_reader(Cursor::new(&bytes), "mem").collect::<Result<_, _>>().expect("reads");
        assert_eq!(msgs.len(), 6);
        assert_eq!(msgs[0].schema_name, "tf2_msgs/msg/TFMessage");
        let tf: tf2_msgs::TFMessage = msgs[0].decode().expect("tf");
        assert_eq!(tf.transforms[0].child_frame_id, "lidar");
        let js: sensor_msgs::JointState = msgs[5].decode().expect("joint state");
        assert_eq!(js.position, [4.0]);
        assert_eq!(msgs[5].sequence, 5);
        assert!(matches!(msgs[5].decode::<tf2_msgs::TFMessage>(), Err(MsgsError::SchemaMismatch { .. })));
    }

    #[test]
    fn summary_counts_topics_and_keeps_qos() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("t.mcap");
        std::fs::write(&path, record()).expect("write file");
        let s = McapSummary::read(&path).expect("summary");
        assert_eq!(s.message_count, 6);
        assert_eq!(s.topic("/joint_states").map(|t| t.message_count), Some(5));
        let tf = s.topic("/tf_static").expect("tf_static");
        assert_eq!(tf.schema_encoding, "ros2msg");
        assert_eq!(tf.message_encoding, "cdr");
        assert!(tf.metadata["offered_qos_profiles"].contains("durability: transient_local"));
        assert_eq!((s.start, s.end), (Stamp(10), Stamp(24)));
        std::fs::write(&path, &record()[..100]).expect("write truncated");
        assert!(McapSummary::read(&path).is_err());
    }

    #[test]
    fn refuses_negative_times() {
        let mut w = McapWriter::new(Cursor::new(Vec::new())).expect("writer");
        let js: Topic<sensor_msgs::JointState> = w.add_topic("/joint_states", Qos::Reliable).expect("topic");
        let err = w.write(js, Stamp(-1), &sensor_msgs::JointState::default()).expect_err("negative");
        assert!(err.to_string().contains("/joint_states"));
    }
}
