//! The run's MCAP log, written by its own thread so the loop never waits on the disk.
//!
//! One file per run, ROS 2 profile (Foxglove, `ros2 bag`, the Python readers open it). It is written to
//! `<name>.part` in small zstd chunks, each written out when it closes and at least every `log.flush_interval_s`,
//! so a process killed at any moment leaves a file readable up to its last closed chunk; a run that ends normally
//! writes the summary and renames the file to its name. The config and calibration in use go in as attachments and
//! metadata at the start. Every topic of [`msgs::topics`] is declared, with its registry type and QoS. Camera
//! images are compressed on the log thread (`log.image_format`: JPEG by default, on `/camera/image_raw/compressed`).

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use crossbeam_channel::{Receiver, Sender, bounded};
use msgs::{Codec, Image, McapWriter, RosMessage, Stamp, TopicDef, topics};

enum Item {
    Msg {
        topic: &'static str,
        stamp: Stamp,
        payload: Vec<u8>,
    },
    /// With the sender's count of queued images, decremented once written.
    Image(Box<Image>, std::sync::Arc<std::sync::atomic::AtomicUsize>),
    Finish {
        metadata: BTreeMap<String, String>,
    },
}

/// Sends messages to the log thread (cheap to clone; never blocks the sender: a full queue drops and counts).
#[derive(Clone)]
pub struct LogSender {
    tx: Option<Sender<Item>>,
    /// Wait for room instead of dropping (simulation: a complete log matters more than the loop's pace).
    pub blocking: bool,
    dropped: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// Images queued and not yet written: compressing them is the slow part, so their backlog is bounded.
    images_queued: std::sync::Arc<std::sync::atomic::AtomicUsize>,
}

/// At most this many images wait for the log thread (≈1 MB each raw); more are dropped and counted.
const MAX_QUEUED_IMAGES: usize = 8;

impl LogSender {
    /// A sender that logs nothing (no `--log`).
    pub fn none() -> LogSender {
        LogSender { tx: None, blocking: false, dropped: Default::default(), images_queued: Default::default() }
    }

    /// Queues `msg` on the registry's `topic` (the type is checked at compile time).
    pub fn write<M: RosMessage>(&self, topic: TopicDef<M>, stamp: Stamp, msg: &M) {
        let topic = topic.name;
        if self.tx.is_none() {
            return;
        }
        match msg.to_cdr() {
            Ok(payload) => {
                self.send(Item::Msg { topic, stamp, payload });
            }
            Err(e) => tracing::warn!("log: {topic}: cannot encode: {e}"),
        }
    }

    /// Queues a camera image, written in the log's image format.
    pub fn write_image(&self, image: &Image) {
        use std::sync::atomic::Ordering::Relaxed;
        if self.tx.is_none() {
            return;
        }
        if !self.blocking && self.images_queued.load(Relaxed) >= MAX_QUEUED_IMAGES {
            self.dropped.fetch_add(1, Relaxed);
            return;
        }
        self.images_queued.fetch_add(1, Relaxed);
        if !self.send(Item::Image(Box::new(image.clone()), self.images_queued.clone())) {
            self.images_queued.fetch_sub(1, Relaxed);
        }
    }

    /// Whether `item` was queued (a full queue drops and counts it).
    fn send(&self, item: Item) -> bool {
        let Some(tx) = &self.tx else { return false };
        let sent = if self.blocking { tx.send(item).is_ok() } else { tx.try_send(item).is_ok() };
        if !sent {
            self.dropped.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        sent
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
    /// Starts writing `path` (as `path.part` until [`Logger::finish`]); camera images compressed with `images`
    /// (`None`: raw).
    pub fn start(
        path: &Path,
        chunk_bytes: u64,
        flush_every: Duration,
        images: Option<Codec>,
        attachments: Vec<Attachment>,
        metadata: BTreeMap<String, BTreeMap<String, String>>,
    ) -> Result<Logger> {
        let part = part_path(path);
        // Unbuffered: each chunk goes to the OS as it closes.
        let file = File::create(&part).with_context(|| format!("creating {}", part.display()))?;
        let mut w = McapWriter::streaming(file, chunk_bytes)?;
        w.set_path(&part);
        // Every topic of the registry, declared up front (a reader sees the channels from the first chunk on).
        let mut ids = HashMap::new();
        for spec in topics::ALL {
            ids.insert(spec.name, w.add_spec(spec)?);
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
            .spawn(move || run(w, ids, images, rx, flush_every, &part, &final_path))
            .context("starting the log thread")?;
        let sender = LogSender {
            tx: Some(tx.clone()),
            blocking: false,
            dropped: Default::default(),
            images_queued: Default::default(),
        };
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

fn run(
    mut w: McapWriter<File>,
    ids: HashMap<&'static str, u16>,
    images: Option<Codec>,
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
            Some(Item::Image(image, queued)) => {
                let encoded = image.to_colour_cdr(images);
                queued.fetch_sub(1, std::sync::atomic::Ordering::Relaxed);
                match encoded {
                    Ok((topic, payload)) => {
                        if let Some(&id) = ids.get(topic) {
                            w.write_cdr(id, image.stamp, image.stamp, &payload)?;
                            written += 1;
                            pending = true;
                        }
                    }
                    Err(e) => tracing::warn!("log: camera image at {}: cannot encode: {e}", image.stamp),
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_images_go_to_the_topic_of_the_format() {
        let dir = tempfile::tempdir().unwrap();
        let img = Image::new(Stamp(1_000), "camera", 16, 8, msgs::ImageEncoding::Rgb8, vec![90; 384]).unwrap();
        let jpeg = Some(Codec::Jpeg { quality: 90 });
        for (codec, topic) in [(jpeg, topics::CAMERA_IMAGE_COMPRESSED.name), (None, topics::CAMERA_IMAGE.name)] {
            let path = dir.path().join("run.mcap");
            let log =
                Logger::start(&path, 1 << 16, Duration::from_millis(100), codec, Vec::new(), BTreeMap::new()).unwrap();
            let mut s = log.sender();
            s.blocking = true;
            for _ in 0..3 {
                s.write_image(&img);
            }
            assert_eq!(log.finish(BTreeMap::new()).unwrap(), 3);
            let rec = msgs::Recording::open(&path).unwrap();
            assert_eq!(rec.colour_topic(), Some(topic));
            let back: Vec<Image> = rec.colour_images().unwrap().collect::<Result<_, _>>().unwrap();
            assert_eq!(back.len(), 3);
            assert!(back[0].data.iter().all(|&v| v.abs_diff(90) <= 2), "{:?}", &back[0].data[..6]);
        }
    }
}
