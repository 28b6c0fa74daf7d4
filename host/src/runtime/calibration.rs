//! The robot's calibration in use: the camera bracket `T_head_camera` (what a knock bends), shared by the threads
//! that need it now — the loop's `/tf`, the Gaussian map's placement, the online recalibrator that updates it — and
//! its file: read at start over robot.toml's camera mount, written at a clean exit after online updates, through a
//! temporary file and a rename, the old file kept beside it (`calibration.toml.<unix time>.bak`).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, RwLock};

use anyhow::{Context, Result, bail};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

/// `T_head_camera` shared between threads (cheap to clone; readers never wait long: a write is one copy), and
/// whether online recalibration has it in question right now (the edge residual is up, an impact awaits its update,
/// a change is being corrected): the Gaussian map fuses no image placed by a bracket in question.
#[derive(Debug, Clone)]
pub struct Bracket {
    t: Arc<RwLock<Isometry3<f64>>>,
    in_question: Arc<AtomicBool>,
}

impl Bracket {
    pub fn new(t_head_camera: Isometry3<f64>) -> Bracket {
        Bracket { t: Arc::new(RwLock::new(t_head_camera)), in_question: Arc::new(AtomicBool::new(false)) }
    }

    pub fn get(&self) -> Isometry3<f64> {
        *self.t.read().unwrap_or_else(|e| e.into_inner())
    }

    pub fn set(&self, t: Isometry3<f64>) {
        *self.t.write().unwrap_or_else(|e| e.into_inner()) = t;
    }

    pub fn in_question(&self) -> bool {
        self.in_question.load(Ordering::Acquire)
    }

    pub fn set_in_question(&self, q: bool) {
        self.in_question.store(q, Ordering::Release);
    }
}

/// The file's `[head_camera]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Transform {
    /// [m]
    translation: [f64; 3],
    /// `[qx, qy, qz, qw]`
    rotation: [f64; 4],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CalibrationFile {
    /// `T_head_camera`: the camera optical frame in the head frame (after pan and tilt).
    head_camera: Transform,
    /// How it was made (free text, one line).
    #[serde(default)]
    source: String,
    /// Unix time it was written [s].
    #[serde(default)]
    written_unix_s: u64,
}

/// Reads `T_head_camera` from a calibration file; `Ok(None)` when the file does not exist.
pub fn read(path: &Path) -> Result<Option<Isometry3<f64>>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let f: CalibrationFile =
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.message()))?;
    let [x, y, z] = f.head_camera.translation;
    let [qx, qy, qz, qw] = f.head_camera.rotation;
    let q = Quaternion::new(qw, qx, qy, qz);
    let n = q.norm();
    if ![x, y, z, qx, qy, qz, qw].iter().all(|v| v.is_finite()) || !(0.99..=1.01).contains(&n) {
        bail!("{}: `head_camera` is not a finite transform with a unit quaternion (|q| = {n})", path.display());
    }
    if (x * x + y * y + z * z).sqrt() > 0.5 {
        bail!(
            "{}: `head_camera.translation` is {:.3} m from the head: not a camera bracket",
            path.display(),
            (x * x + y * y + z * z).sqrt()
        );
    }
    Ok(Some(Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::from_quaternion(q))))
}

/// Writes `T_head_camera` to `path` atomically; an existing file is kept beside it. Returns the backup's path.
pub fn write(path: &Path, t: &Isometry3<f64>, source: &str) -> Result<Option<PathBuf>> {
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let q = t.rotation.quaternion();
    let v = t.translation.vector;
    let f = CalibrationFile {
        head_camera: Transform { translation: [v.x, v.y, v.z], rotation: [q.i, q.j, q.k, q.w] },
        source: source.lines().next().unwrap_or("").to_string(),
        written_unix_s: now,
    };
    let body = toml::to_string(&f).context("encoding the calibration")?;
    let text = format!(
        "# The robot's calibration, written by `humanoid run` ({source}).\n# T_head_camera maps camera-frame points \
         into the head frame; it replaces robot.toml's [frame.camera].\n{body}",
        source = f.source
    );
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let name = path.file_name().map_or_else(|| "calibration.toml".into(), |n| n.to_string_lossy().into_owned());
    let tmp = path.with_file_name(format!(".{name}.tmp{}", std::process::id()));
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    let backup = if path.exists() {
        let b = path.with_file_name(format!("{name}.{now}.bak"));
        std::fs::copy(path, &b).with_context(|| format!("keeping the old calibration as {}", b.display()))?;
        Some(b)
    } else {
        None
    };
    if let Err(e) = std::fs::rename(&tmp, path) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e).with_context(|| format!("writing {}", path.display()));
    }
    Ok(backup)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_keeps_the_old_file_and_refuses_nonsense() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("calibration.toml");
        assert_eq!(read(&p).unwrap(), None);
        let t = Isometry3::new(nalgebra::Vector3::new(0.035, 0.0175, 0.02), nalgebra::Vector3::new(0.1, -0.2, 0.3));
        assert!(write(&p, &t, "test").unwrap().is_none());
        let back = read(&p).unwrap().unwrap();
        assert!((back.translation.vector - t.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&t.rotation) < 1e-12);
        let t2 = Isometry3::new(nalgebra::Vector3::new(0.03, 0.0, 0.02), nalgebra::Vector3::zeros());
        std::thread::sleep(std::time::Duration::from_millis(5));
        let b = write(&p, &t2, "second").unwrap().expect("a backup");
        assert!(read(&b).unwrap().unwrap().rotation.angle_to(&t.rotation) < 1e-12, "the old one is kept");
        std::fs::write(&p, "[head_camera]\ntranslation = [0, 0, 0]\nrotation = [0, 0, 0, 3]\n").unwrap();
        assert!(format!("{:#}", read(&p).unwrap_err()).contains("unit quaternion"));
        std::fs::write(&p, "[head_camera]\ntranslation = [0, 0]\n").unwrap();
        assert!(format!("{:#}", read(&p).unwrap_err()).contains("calibration.toml"));
    }
}
