//! The simulated sensors on their own thread: the IMU (400 Hz) and the Mid-70 (10 Hz) of `hil_sim::sensors`, moved
//! by the robot's pose as the loop reports it — the gait's pelvis on the scripted (kinematic) twin, or the physics.
//!
//! The sensors need the motion around each sample (the IMU differentiates it; a LiDAR frame spans 100 ms), so each
//! output waits until the pose is known two control ticks past it, and outputs leave in stamp order (an IMU sample
//! before a LiDAR frame ending at the same time) — whatever the thread timing, the sequence is the same, so the
//! odometry fed from it, and its replay from the log, are deterministic.
//!
//! Or the recorded sensors of an MCAP file ([`BagSensors`]: a `humanoid sim record` dataset, a previous run's log
//! (a killed run's `.part` too, up to its damage), a recording of the real robot) played against the run's clock:
//! the stamps are shifted onto the run's time line and each message leaves when the loop's clock passes it. Both
//! feeds sit behind [`SensorFeed`].

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use hil_sim::sensors::{HeadCamera, Imu, Mid70, MotionSource, Scene, SensorsConfig, World};
use kinematics::{Joint, JointVector, RobotModel};
use msgs::ros::sensor_msgs;
use msgs::{
    CameraIntrinsics, Image, ImageEncoding, ImuSample, JointStateSample, LidarFrame, Messages, Recording, Stamp,
    frames, topics,
};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// Where the robot is at one control tick.
#[derive(Debug, Clone)]
pub struct PoseSample {
    pub stamp: Stamp,
    pub t_world_base: Isometry3<f64>,
    pub joints: JointVector,
    /// IMU samples measured elsewhere since the last tick (the physics' IMU); the simulated one is then off.
    pub imu: Vec<ImuSample>,
}

/// What the sensors produce.
#[derive(Debug, Clone)]
pub enum SensorEvent {
    Imu(ImuSample),
    Lidar(Arc<LidarFrame>),
    Camera(Arc<CameraShot>),
}

/// One head-camera image with what is needed to place it: the intrinsics and the head joints at its stamp (the
/// head-compensated extrinsic is `T_base_head(pan, tilt) · T_head_camera`).
#[derive(Debug, Clone)]
pub struct CameraShot {
    pub image: Image,
    pub intrinsics: CameraIntrinsics,
    pub head_pan: f64,
    pub head_tilt: f64,
    /// The camera's own depth, aligned to the image (a RealSense's `aligned_depth_to_color`), when it has one.
    pub depth: Option<Arc<Image>>,
}

/// A source of sensor data driven by the loop's ticks.
pub trait SensorFeed: Send {
    /// Adds the robot's state at one tick and emits every output that is now due, in stamp order.
    fn push(&mut self, s: PoseSample, out: &mut dyn FnMut(SensorEvent));
    /// What the feed has to report at the end (e.g. messages it could not use); `None`: nothing.
    fn report(&self) -> Option<String> {
        None
    }
}

/// Several feeds as one (the robot's device drivers and its ROS 2 inputs): each sees every pose, the first also the
/// IMU samples that come with it.
pub struct Feeds(pub Vec<Box<dyn SensorFeed>>);

impl SensorFeed for Feeds {
    fn push(&mut self, s: PoseSample, out: &mut dyn FnMut(SensorEvent)) {
        let bare = PoseSample { imu: Vec::new(), ..s.clone() };
        for (i, f) in self.0.iter_mut().enumerate() {
            f.push(if i == 0 { s.clone() } else { bare.clone() }, out);
        }
    }

    fn report(&self) -> Option<String> {
        let v: Vec<String> = self.0.iter().filter_map(|f| f.report()).collect();
        (!v.is_empty()).then(|| v.join("; "))
    }
}

/// The pose history as a smooth function of time: Catmull-Rom through the samples' positions, slerp of attitude.
struct SampledMotion {
    start: Stamp,
    samples: VecDeque<(f64, Isometry3<f64>, JointVector)>,
}

impl SampledMotion {
    fn segment(&self, t: f64) -> (usize, f64) {
        let n = self.samples.len();
        if n < 2 {
            return (0, 0.0);
        }
        let i = self.samples.partition_point(|s| s.0 <= t).clamp(1, n - 1) - 1;
        let (t0, t1) = (self.samples[i].0, self.samples[i + 1].0);
        (i, ((t - t0) / (t1 - t0)).clamp(0.0, 1.0))
    }
}

impl MotionSource for SampledMotion {
    fn t_world_base(&self, t: f64) -> Isometry3<f64> {
        let n = self.samples.len();
        if n == 0 {
            return Isometry3::identity();
        }
        if n == 1 {
            return self.samples[0].1;
        }
        let (i, u) = self.segment(t);
        let p = |k: isize| {
            let k = k.clamp(0, n as isize - 1) as usize;
            self.samples[k].1.translation.vector
        };
        let (p0, p1, p2, p3) = (p(i as isize - 1), p(i as isize), p(i as isize + 1), p(i as isize + 2));
        let (u2, u3) = (u * u, u * u * u);
        let pos = (p1 * 2.0
            + (p2 - p0) * u
            + (p0 * 2.0 - p1 * 5.0 + p2 * 4.0 - p3) * u2
            + (p1 * 3.0 - p0 - p2 * 3.0 + p3) * u3)
            * 0.5;
        let r = self.samples[i].1.rotation.slerp(&self.samples[i + 1].1.rotation, u);
        Isometry3::from_parts(Translation3::from(pos), r)
    }

    fn joints(&self, t: f64) -> JointVector {
        if self.samples.is_empty() {
            return JointVector::ZERO;
        }
        let (i, u) = self.segment(t);
        let j = (i + 1).min(self.samples.len() - 1);
        self.samples[i].2.lerp(&self.samples[j].2, u)
    }
}

/// The simulated IMU and LiDAR.
pub struct SensorSim {
    motion: SampledMotion,
    cfg: SensorsConfig,
    imu: Imu,
    lidar: Option<Mid70>,
    camera: Option<HeadCamera>,
    model: RobotModel,
    next_camera: u64,
    world: World,
    scene: Scene,
    seed: u64,
    t_base_imu: Isometry3<f64>,
    t_base_lidar: Isometry3<f64>,
    imu_sigma: (f64, f64),
    next_imu: u64,
    next_lidar: u64,
    /// How far past a sample the pose must be known.
    lag: f64,
    /// The IMU comes with the poses (physics) instead of from the pose history.
    external_imu: bool,
    ext: VecDeque<ImuSample>,
    /// Injected faults: camera bracket bends, IMU impacts (`--fault`).
    faults: Vec<super::faults::FaultAt>,
}

impl SensorSim {
    /// The sensors of `cfg` in `world`, mounted on `model` (the simulated robot as built: its camera bracket is the
    /// true one, whatever calibration the runtime believes).
    pub fn new(
        cfg: SensorsConfig,
        world: World,
        model: &RobotModel,
        seed: u64,
        lidar: bool,
        camera: bool,
        dt: f64,
    ) -> Result<SensorSim> {
        let scene = Scene::new(&world);
        let imu = Imu::new(&cfg.imu, seed);
        let imu_sigma = imu.sample_sigma();
        let lidar = if lidar { Some(Mid70::new(&cfg.lidar)?) } else { None };
        let camera = if camera { Some(HeadCamera::new(&cfg.camera, &cfg.depth)?) } else { None };
        Ok(SensorSim {
            motion: SampledMotion { start: Stamp::ZERO, samples: VecDeque::new() },
            cfg,
            imu,
            lidar,
            camera,
            model: model.clone(),
            next_camera: 0,
            world,
            scene,
            seed,
            t_base_imu: model.t_base_imu(),
            t_base_lidar: model.t_base_lidar(),
            imu_sigma,
            next_imu: 0,
            next_lidar: 0,
            lag: 2.0 * dt,
            external_imu: false,
            ext: VecDeque::new(),
            faults: Vec::new(),
        })
    }

    /// Faults to play: a bend of the camera bracket turns the true camera from its time on; an IMU impact adds a
    /// spike to the simulated IMU (an external IMU gets it from its own plant).
    pub fn set_faults(&mut self, faults: Vec<super::faults::FaultAt>) {
        self.faults = faults;
    }

    /// Takes the IMU samples from the poses ([`PoseSample::imu`]) instead of simulating them.
    pub fn use_external_imu(&mut self) {
        self.external_imu = true;
    }

    /// Where a walk starting at the odom origin stands in the world: the first point of the world's loop, facing
    /// along it, so the LiDAR sees the room from where the scripted walks start.
    pub fn t_world_odom(&self) -> Isometry3<f64> {
        let p = &self.world.path;
        match (p.first(), p.get(1)) {
            (Some(a), Some(b)) => {
                let d = b - a;
                Isometry3::from_parts(
                    Translation3::new(a.x, a.y, 0.0),
                    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), d.y.atan2(d.x)),
                )
            }
            (Some(a), None) => Isometry3::translation(a.x, a.y, 0.0),
            _ => Isometry3::identity(),
        }
    }

    fn imu_ns(&self, i: u64) -> i64 {
        (i as f64 * 1e9 / self.cfg.imu.rate_hz).round() as i64
    }

    fn lidar_ns(&self, k: u64) -> i64 {
        (k as f64 * 1e9 / self.cfg.lidar.frame_rate_hz).round() as i64
    }

    fn camera_ns(&self, k: u64) -> i64 {
        (k as f64 * 1e9 / self.cfg.camera.rate_hz).round() as i64
    }

    /// Renders camera image `k` from the head's pose at its stamp.
    fn shoot(&self, camera: &HeadCamera, k: u64) -> CameraShot {
        let ns = self.camera_ns(k);
        let t = ns as f64 * 1e-9;
        let q = self.motion.joints(t);
        let (pan, tilt) = (q[Joint::HeadPan], q[Joint::HeadTilt]);
        let bracket = super::faults::bent_bracket(&self.model.t_head_camera(), &self.faults, t);
        let t_wc = self.motion.t_world_base(t) * self.model.t_base_head(pan, tilt) * bracket;
        let f = camera.render(&self.scene, &self.world, &t_wc, k, self.seed, false);
        let (w, h) = (self.cfg.camera.width, self.cfg.camera.height);
        let stamp = self.motion.start.add_nanos(ns);
        CameraShot {
            image: Image {
                stamp,
                frame_id: frames::CAMERA.into(),
                width: w,
                height: h,
                encoding: ImageEncoding::Rgb8,
                data: f.rgb,
            },
            intrinsics: *camera.intrinsics(),
            head_pan: pan,
            head_tilt: tilt,
            depth: None,
        }
    }
}

impl SensorFeed for SensorSim {
    /// Adds the pose at one tick and emits every output that is now fully known, in stamp order.
    fn push(&mut self, s: PoseSample, out: &mut dyn FnMut(SensorEvent)) {
        if self.motion.samples.is_empty() {
            self.motion.start = s.stamp;
        }
        let t = s.stamp.secs_since(self.motion.start);
        self.motion.samples.push_back((t, s.t_world_base, s.joints));
        // Two seconds of history is plenty for a 100 ms frame.
        while self.motion.samples.front().is_some_and(|f| f.0 < t - 2.0) {
            self.motion.samples.pop_front();
        }
        let known = t - self.lag;
        self.ext.extend(s.imu);
        let start = self.motion.start;
        let secs = |st: Stamp| st.secs_since(start);
        loop {
            // The next output of each stream [ns since the start]; the earliest leaves first (IMU, camera, LiDAR on
            // a tie: an IMU sample at a frame's end belongs to it).
            let lidar_end = self.lidar.as_ref().map(|_| self.lidar_ns(self.next_lidar + 1));
            let camera_t = self.camera.as_ref().map(|_| self.camera_ns(self.next_camera));
            let others = [camera_t, lidar_end].into_iter().flatten().min();
            if self.external_imu {
                match self.ext.front() {
                    Some(i) if others.is_none_or(|e| secs(i.stamp) <= e as f64 * 1e-9) => {
                        if let Some(i) = self.ext.pop_front() {
                            out(SensorEvent::Imu(i));
                        }
                        continue;
                    }
                    _ if others.is_none() => return,
                    _ => {}
                }
            }
            let imu_t = (!self.external_imu).then(|| self.imu_ns(self.next_imu));
            let Some((next, kind)) =
                [(imu_t, 0u8), (camera_t, 1), (lidar_end, 2)].into_iter().filter_map(|(t, k)| t.map(|t| (t, k))).min()
            else {
                return;
            };
            if next as f64 * 1e-9 > known {
                return;
            }
            match kind {
                0 => {
                    let (gyro, mut accel) = self.imu.sample(&self.motion, &self.t_base_imu, next as f64 * 1e-9);
                    accel += super::faults::impact_accel(&self.faults, next as f64 * 1e-9);
                    let sample = ImuSample {
                        stamp: start.add_nanos(next).add_secs(self.cfg.imu.time_offset_s),
                        frame_id: frames::IMU.into(),
                        angular_velocity: gyro,
                        linear_acceleration: accel,
                        orientation: None,
                        gyro_variance: self.imu_sigma.0 * self.imu_sigma.0,
                        accel_variance: self.imu_sigma.1 * self.imu_sigma.1,
                    };
                    self.next_imu += 1;
                    out(SensorEvent::Imu(sample));
                }
                1 => {
                    let Some(camera) = &self.camera else { return };
                    let shot = self.shoot(camera, self.next_camera);
                    self.next_camera += 1;
                    out(SensorEvent::Camera(Arc::new(shot)));
                }
                _ => {
                    let Some(lidar) = &self.lidar else { return };
                    let frame = lidar.scan(
                        self.next_lidar,
                        start,
                        &self.scene,
                        &self.world,
                        &self.motion,
                        &self.t_base_lidar,
                        self.seed,
                    );
                    self.next_lidar += 1;
                    out(SensorEvent::Lidar(Arc::new(frame)));
                }
            }
        }
    }
}

/// Recorded IMU samples and LiDAR frames played against the run's clock.
pub struct BagSensors {
    path: PathBuf,
    reader: Option<Messages>,
    lidar_topic: &'static str,
    /// The colour images' topic, compressed or raw.
    image_topic: &'static str,
    /// Run time = recording time + offset; fixed at the first tick.
    offset_ns: Option<i64>,
    /// Recording time of the first message used (`start_s` into the recording).
    from: Stamp,
    /// How far ahead of the clock the file is read, so messages slightly out of file order still leave in order.
    read_ahead_ns: i64,
    /// Decoded messages not yet due, by (run time, IMU before camera before LiDAR, file order).
    pending: BTreeMap<(i64, u8, u64), SensorEvent>,
    /// The run time of the last message read from the file.
    read_to_ns: i64,
    seq: u64,
    /// Play the camera too (its images need the intrinsics of `/camera/camera_info` and the head of `/joint_states`).
    camera: bool,
    intrinsics: Option<CameraIntrinsics>,
    /// An image read before the first camera_info (a recorder may write the info after its image).
    orphan: Option<Image>,
    head: (f64, f64),
    pub imu: u64,
    pub lidar: u64,
    pub images: u64,
    pub bad: u64,
    first_bad: Option<String>,
    ended_early: Option<String>,
}

impl BagSensors {
    /// Opens `path` and checks, before anything moves, that it holds IMU samples and full LiDAR frames; the replay
    /// starts `start_s` seconds into the recording.
    pub fn open(path: &Path, start_s: f64, camera: bool) -> Result<BagSensors> {
        if !(start_s.is_finite() && start_s >= 0.0) {
            bail!("--sensors-start {start_s}: must be ≥ 0 seconds");
        }
        let rec = Recording::open(path)
            .with_context(|| format!("--sensors-from {}: not a readable MCAP recording", path.display()))?;
        let count = |t: &str| rec.count(t);
        let topics = || rec.topics().iter().map(|t| t.topic.as_str()).collect::<Vec<_>>().join(", ");
        let Some(lidar) = rec.full_lidar_topic() else {
            let names: Vec<&str> = topics::LIDAR_FULL_FRAMES.iter().map(|t| t.name).collect();
            bail!(
                "--sensors-from {}: no LiDAR frames on {} (topics: {})",
                path.display(),
                names.join(" or "),
                topics()
            );
        };
        let lidar_topic = lidar.name;
        if count(topics::IMU.name) == 0 {
            bail!("--sensors-from {}: no IMU samples on {} (topics: {})", path.display(), topics::IMU.name, topics());
        }
        for (t, want) in [(lidar.spec(), lidar.spec().type_name), (topics::IMU.spec(), topics::IMU.spec().type_name)] {
            let found = rec.topic(t.name).map(|x| x.schema_name.as_str()).unwrap_or_default();
            if found != want {
                bail!("--sensors-from {}: {} is {found:?}, expected {want}", path.display(), t.name);
            }
        }
        // The colour images compressed or raw, whichever the recording has.
        let image = rec.colour_topic().unwrap_or(topics::CAMERA_IMAGE.name);
        let info = topics::CAMERA_INFO.name;
        if camera && (count(image) == 0 || count(info) == 0) {
            bail!(
                "--sensors-from {}: the camera is asked for (gs.enabled) but there is no {} with {info} \
                 (topics: {})",
                path.display(),
                topics::CAMERA_COLOUR.join(" or "),
                topics()
            );
        }
        let span = rec.end().secs_since(rec.start());
        if start_s >= span {
            bail!("--sensors-start {start_s}: the recording {} is only {span:.1} s long", path.display());
        }
        let wanted = [topics::IMU.name, lidar_topic, image, info, topics::JOINT_STATES.name];
        let reader = rec.messages_on(&wanted).with_context(|| format!("--sensors-from {}", path.display()))?;
        Ok(BagSensors {
            path: path.to_path_buf(),
            reader: Some(reader),
            lidar_topic,
            image_topic: image,
            offset_ns: None,
            from: rec.start().add_secs(start_s),
            read_ahead_ns: 500_000_000,
            pending: BTreeMap::new(),
            read_to_ns: i64::MIN,
            seq: 0,
            camera,
            intrinsics: None,
            orphan: None,
            head: (0.0, 0.0),
            imu: 0,
            lidar: 0,
            images: 0,
            bad: 0,
            first_bad: None,
            ended_early: None,
        })
    }

    /// The topic the LiDAR frames are read from.
    pub fn lidar_topic(&self) -> &'static str {
        self.lidar_topic
    }

    fn bad_message(&mut self, what: String) {
        self.bad += 1;
        if self.bad <= 3 {
            tracing::warn!("{}: skipped: {what}", self.path.display());
        }
        self.first_bad.get_or_insert(what);
    }

    /// Reads the file until its messages are `until` (run time) or later.
    fn read_until(&mut self, until: i64, offset: i64) {
        while self.read_to_ns <= until {
            let Some(reader) = self.reader.as_mut() else { return };
            let Some(m) = reader.next() else {
                // A cut-off recording (a killed run's .part) ends at its damage, with a warning: everything before
                // it has been read.
                self.ended_early = reader.damage().map(|d| d.to_string());
                if self.ended_early.is_none() {
                    tracing::info!("{}: the recording's sensors end here", self.path.display());
                }
                self.reader = None;
                return;
            };
            if m.log_time >= self.from {
                self.read_to_ns = self.read_to_ns.max(m.log_time.nanos() + offset);
            }
            let event = if m.topic == topics::IMU.name {
                match m.decode::<sensor_msgs::Imu>() {
                    Ok(r) => {
                        let mut s = ImuSample::from_ros(&r);
                        s.stamp = s.stamp.add_nanos(offset);
                        if !(s.angular_velocity.iter().chain(s.linear_acceleration.iter())).all(|v| v.is_finite()) {
                            self.bad_message(format!("{} #{}: non-finite reading", m.topic, m.sequence));
                            continue;
                        }
                        Some((s.stamp.nanos(), 0u8, SensorEvent::Imu(s)))
                    }
                    Err(e) => {
                        self.bad_message(format!("{} #{}: {e}", m.topic, m.sequence));
                        None
                    }
                }
            } else if m.topic == self.lidar_topic {
                match m
                    .decode::<sensor_msgs::PointCloud2>()
                    .map_err(|e| e.to_string())
                    .and_then(|c| LidarFrame::from_pointcloud2(&c).map_err(|e| e.to_string()))
                {
                    Ok(mut f) => {
                        f.stamp = f.stamp.add_nanos(offset);
                        let end = f.time_span().map_or(f.stamp, |s| s.1);
                        Some((end.nanos(), 2u8, SensorEvent::Lidar(Arc::new(f))))
                    }
                    Err(e) => {
                        self.bad_message(format!("{} #{}: {e}", self.lidar_topic, m.sequence));
                        None
                    }
                }
            } else if self.camera && m.topic == topics::CAMERA_INFO.name {
                match m
                    .decode::<sensor_msgs::CameraInfo>()
                    .map_err(|e| e.to_string())
                    .and_then(|c| CameraIntrinsics::from_camera_info(&c).map_err(|e| e.to_string()))
                {
                    Ok(k) => self.intrinsics = Some(k),
                    Err(e) => self.bad_message(format!("{} #{}: {e}", m.topic, m.sequence)),
                }
                self.orphan.take().and_then(|image| self.place(image, m.sequence))
            } else if self.camera && m.topic == topics::JOINT_STATES.name {
                // The recorded head: where the camera looked (the run's own head is not the recording's).
                if let Ok(js) = m
                    .decode::<sensor_msgs::JointState>()
                    .map_err(|e| e.to_string())
                    .and_then(|j| JointStateSample::from_ros(&j).map_err(|e| e.to_string()))
                    && let (Some(p), Some(t)) =
                        (js.position_of(Joint::HeadPan.name()), js.position_of(Joint::HeadTilt.name()))
                {
                    self.head = (p, t);
                }
                None
            } else if self.camera && topics::is_camera_colour(&m.topic) {
                match m.decode_image() {
                    Ok(mut image) => {
                        image.stamp = image.stamp.add_nanos(offset);
                        if self.intrinsics.is_none() {
                            // Placed when the first camera_info comes.
                            self.orphan = Some(image);
                            None
                        } else {
                            self.place(image, m.sequence)
                        }
                    }
                    // The error names the topic and the message.
                    Err(e) => {
                        self.bad_message(e.to_string());
                        None
                    }
                }
            } else {
                None
            };
            if let Some((t, kind, e)) = event {
                // Before the start point: not played (the odometry initialises on what follows).
                if t - offset < self.from.nanos() {
                    continue;
                }
                self.seq += 1;
                self.pending.insert((t, kind, self.seq), e);
            }
        }
    }
}

impl BagSensors {
    /// An image (already on the run's time line) with the intrinsics and the head joints known now.
    fn place(&mut self, image: Image, sequence: u32) -> Option<(i64, u8, SensorEvent)> {
        let k = self.intrinsics?;
        if image.width != k.width || image.height != k.height {
            let why = format!(
                "{} #{sequence}: {}×{} but the camera_info says {}×{}",
                self.image_topic, image.width, image.height, k.width, k.height
            );
            self.bad_message(why);
            return None;
        }
        let t = image.stamp.nanos();
        let shot = CameraShot { image, intrinsics: k, head_pan: self.head.0, head_tilt: self.head.1, depth: None };
        Some((t, 1u8, SensorEvent::Camera(Arc::new(shot))))
    }
}

impl SensorFeed for BagSensors {
    fn push(&mut self, s: PoseSample, out: &mut dyn FnMut(SensorEvent)) {
        let offset = *self.offset_ns.get_or_insert(s.stamp.nanos() - self.from.nanos());
        let now = s.stamp.nanos();
        self.read_until(now + self.read_ahead_ns, offset);
        while let Some(entry) = self.pending.first_entry() {
            if entry.key().0 > now {
                break;
            }
            match entry.remove() {
                e @ SensorEvent::Imu(_) => {
                    self.imu += 1;
                    out(e);
                }
                e @ SensorEvent::Lidar(_) => {
                    self.lidar += 1;
                    out(e);
                }
                e @ SensorEvent::Camera(_) => {
                    self.images += 1;
                    out(e);
                }
            }
        }
    }

    fn report(&self) -> Option<String> {
        let mut r = format!(
            "replayed {} IMU samples, {} LiDAR frames ({}) and {} images from {}",
            self.imu,
            self.lidar,
            self.lidar_topic,
            self.images,
            self.path.display()
        );
        if self.bad > 0 {
            r.push_str(&format!(
                "; skipped {} unusable messages (first: {})",
                self.bad,
                self.first_bad.as_deref().unwrap_or("")
            ));
        }
        if let Some(e) = &self.ended_early {
            r.push_str(&format!("; the recording ends early: {e}"));
        }
        if self.reader.is_none() && self.pending.is_empty() {
            r.push_str("; played to its end");
        }
        Some(r)
    }
}
