//! The run's MCAP log, written by its own thread so the loop never waits on the disk.
//!
//! One file per run, ROS 2 profile (Foxglove, `ros2 bag`, the Python readers open it). It is written to
//! `<name>.part` in small zstd chunks, each written out when it closes and at least every `log.flush_interval_s`,
//! so a process killed at any moment leaves a file readable up to its last closed chunk; a run that ends normally
//! writes the summary and renames the file to its name. The config and calibration in use go in as attachments and
//! metadata at the start.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use crossbeam_channel::{Receiver, Sender, bounded};
use msgs::ros::{geometry_msgs, nav_msgs, rosgraph_msgs, sensor_msgs, std_msgs, tf2_msgs};
use msgs::{McapWriter, Qos, RosMessage, Stamp};

/// Every topic of a run's log: (name, type, qos).
pub fn topics() -> Vec<(&'static str, &'static str, String, Qos)> {
    fn t<M: RosMessage>(name: &'static str, qos: Qos) -> (&'static str, &'static str, String, Qos) {
        (name, M::NAME, M::schema_text(), qos)
    }
    vec![
        t::<sensor_msgs::JointState>("/joint_states", Qos::Reliable),
        t::<sensor_msgs::JointState>("/joint_targets", Qos::Reliable),
        t::<sensor_msgs::Imu>("/imu/data", Qos::SensorData),
        t::<sensor_msgs::PointCloud2>("/livox/lidar", Qos::SensorData),
        t::<sensor_msgs::PointCloud2>("/lidar/points", Qos::SensorData),
        t::<nav_msgs::Odometry>("/odom", Qos::Reliable),
        t::<tf2_msgs::TFMessage>("/tf", Qos::Reliable),
        t::<tf2_msgs::TFMessage>("/tf_static", Qos::Latched),
        t::<geometry_msgs::PointStamped>("/gait/zmp", Qos::Reliable),
        t::<geometry_msgs::PointStamped>("/gait/com", Qos::Reliable),
        t::<geometry_msgs::Twist>("/cmd_walk", Qos::Reliable),
        t::<std_msgs::String>("/servo/status", Qos::Reliable),
        t::<std_msgs::String>("/runtime/timing", Qos::Reliable),
        t::<std_msgs::String>("/runtime/events", Qos::Reliable),
        t::<rosgraph_msgs::Clock>("/clock", Qos::Reliable),
        t::<sensor_msgs::Image>("/camera/image_raw", Qos::SensorData),
        t::<sensor_msgs::CameraInfo>("/camera/camera_info", Qos::SensorData),
        t::<geometry_msgs::PoseStamped>("/gs/camera_pose", Qos::Reliable),
    ]
}

enum Item {
    Msg { topic: &'static str, stamp: Stamp, payload: Vec<u8> },
    Finish { metadata: BTreeMap<String, String> },
}

/// Sends messages to the log thread (cheap to clone; never blocks the sender: a full queue drops and counts).
#[derive(Clone)]
pub struct LogSender {
    tx: Option<Sender<Item>>,
    /// Wait for room instead of dropping (simulation: a complete log matters more than the loop's pace).
    pub blocking: bool,
    dropped: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl LogSender {
    /// A sender that logs nothing (no `--log`).
    pub fn none() -> LogSender {
        LogSender { tx: None, blocking: false, dropped: Default::default() }
    }

    pub fn write<M: RosMessage>(&self, topic: &'static str, stamp: Stamp, msg: &M) {
        let Some(tx) = &self.tx else { return };
        match msg.to_cdr() {
            Ok(payload) => {
                let item = Item::Msg { topic, stamp, payload };
                let sent = if self.blocking { tx.send(item).is_ok() } else { tx.try_send(item).is_ok() };
                if !sent {
                    self.dropped.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
            }
            Err(e) => tracing::warn!("log: {topic}: cannot encode: {e}"),
        }
    }

    /// Messages lost because the log thread fell behind.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(std::sync::atomic::Ordering::Relaxed)
    }
}

/// The log thread.
pub struct Logger {
    tx: Sender<Item>,
    thread: Option<JoinHandle<Result<u64>>>,
    sender: LogSender,
}

/// A file to attach: (name, media type, bytes).
pub type Attachment = (String, String, Vec<u8>);

impl Logger {
    /// Starts writing `path` (as `path.part` until [`Logger::finish`]).
    pub fn start(
        path: &Path,
        chunk_bytes: u64,
        flush_every: Duration,
        attachments: Vec<Attachment>,
        metadata: BTreeMap<String, BTreeMap<String, String>>,
    ) -> Result<Logger> {
        let part = part_path(path);
        // Unbuffered: each chunk goes to the OS as it closes.
        let file = File::create(&part).with_context(|| format!("creating {}", part.display()))?;
        let mut w = McapWriter::streaming(file, chunk_bytes)?;
        w.set_path(&part);
        let mut ids = HashMap::new();
        for (name, _, _, qos) in topics() {
            let id = add_topic(&mut w, name, qos)?;
            ids.insert(name, id);
        }
        for (name, media, data) in &attachments {
            w.write_attachment(name, media, Stamp::ZERO, data)?;
        }
        for (name, entries) in metadata {
            w.write_metadata(&name, entries)?;
        }
        w.flush()?;
        let (tx, rx) = bounded::<Item>(1 << 16);
        let final_path = path.to_path_buf();
        let thread = std::thread::Builder::new()
            .name("log".into())
            .spawn(move || run(w, ids, rx, flush_every, &part, &final_path))
            .context("starting the log thread")?;
        let sender = LogSender { tx: Some(tx.clone()), blocking: false, dropped: Default::default() };
        Ok(Logger { tx, thread: Some(thread), sender })
    }

    pub fn sender(&self) -> LogSender {
        self.sender.clone()
    }

    /// Writes the summary (with `metadata` as the run's last metadata record), closes and renames the file; returns
    /// the number of messages written.
    pub fn finish(mut self, metadata: BTreeMap<String, String>) -> Result<u64> {
        let _ = self.tx.send(Item::Finish { metadata });
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => anyhow::bail!("the log thread panicked"),
            None => Ok(0),
        }
    }
}

/// Where a log is while it is being written.
pub fn part_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".part");
    PathBuf::from(s)
}

fn add_topic(w: &mut McapWriter<File>, name: &'static str, qos: Qos) -> Result<u16> {
    use msgs::ros::*;
    let id = match name {
        "/joint_states" | "/joint_targets" => w.add_topic::<sensor_msgs::JointState>(name, qos)?.channel_id(),
        "/imu/data" => w.add_topic::<sensor_msgs::Imu>(name, qos)?.channel_id(),
        "/livox/lidar" | "/lidar/points" => w.add_topic::<sensor_msgs::PointCloud2>(name, qos)?.channel_id(),
        "/odom" => w.add_topic::<nav_msgs::Odometry>(name, qos)?.channel_id(),
        "/tf" | "/tf_static" => w.add_topic::<tf2_msgs::TFMessage>(name, qos)?.channel_id(),
        "/gait/zmp" | "/gait/com" => w.add_topic::<geometry_msgs::PointStamped>(name, qos)?.channel_id(),
        "/cmd_walk" => w.add_topic::<geometry_msgs::Twist>(name, qos)?.channel_id(),
        "/clock" => w.add_topic::<rosgraph_msgs::Clock>(name, qos)?.channel_id(),
        "/camera/image_raw" => w.add_topic::<sensor_msgs::Image>(name, qos)?.channel_id(),
        "/camera/camera_info" => w.add_topic::<sensor_msgs::CameraInfo>(name, qos)?.channel_id(),
        "/gs/camera_pose" => w.add_topic::<geometry_msgs::PoseStamped>(name, qos)?.channel_id(),
        _ => w.add_topic::<std_msgs::String>(name, qos)?.channel_id(),
    };
    Ok(id)
}

fn run(
    mut w: McapWriter<File>,
    ids: HashMap<&'static str, u16>,
    rx: Receiver<Item>,
    flush_every: Duration,
    part: &Path,
    final_path: &Path,
) -> Result<u64> {
    let mut written = 0u64;
    let mut last_flush = Instant::now();
    let mut pending = false;
    loop {
        let item = match rx.recv_timeout(flush_every) {
            Ok(item) => Some(item),
            Err(crossbeam_channel::RecvTimeoutError::Timeout) => None,
            // Every sender is gone without a Finish (the run failed): leave the .part file as it is, readable.
            Err(crossbeam_channel::RecvTimeoutError::Disconnected) => {
                w.flush()?;
                return Ok(written);
            }
        };
        match item {
            Some(Item::Msg { topic, stamp, payload }) => {
                if let Some(&id) = ids.get(topic) {
                    // Stamps before the epoch cannot be stored; they do not occur on either clock.
                    w.write_cdr(id, stamp, stamp, &payload)?;
                    written += 1;
                    pending = true;
                }
            }
            Some(Item::Finish { metadata }) => {
                w.write_metadata("run_summary", metadata)?;
                w.finish()?;
                std::fs::rename(part, final_path)
                    .with_context(|| format!("renaming {} to {}", part.display(), final_path.display()))?;
                return Ok(written);
            }
            None => {}
        }
        if pending && last_flush.elapsed() >= flush_every {
            w.flush()?;
            pending = false;
            last_flush = Instant::now();
        }
    }
}
