//! Where the robot is and what the world looks like, from its sensors alone.
//!
//! Owns the LiDAR-inertial odometry ([`lio`]: an iterated error-state Kalman filter with reliability-aware updates),
//! the 3D Gaussian splatting map ([`gs`]: rendering, gradient tracking, mapping) and their evaluation ([`eval`]:
//! ATE/RPE for trajectories, PSNR/SSIM for images).
//!
//! Must not know about the simulator, the servos or the gait: it sees only `msgs` data (LiDAR frames, IMU samples,
//! images, extrinsics), so it runs the same on the robot, in simulation and in replay, and cannot peek at ground truth.

pub mod eval;
pub mod gs;
pub mod lio;

/// Deserializes TOML text; a failure reads "key `a.b`: <what serde says> (line L, column C)", an unknown field named
/// with the table it is in as the key.
pub(crate) fn from_toml<'de, T: serde::Deserialize<'de>>(text: &'de str) -> Result<T, String> {
    let at = |e: &toml::de::Error| match e.span().and_then(|s| text.get(..s.start)) {
        Some(before) => {
            let column = before.chars().rev().take_while(|&c| c != '\n').count() + 1;
            format!(" (line {}, column {column})", before.matches('\n').count() + 1)
        }
        None => String::new(),
    };
    let de = toml::Deserializer::parse(text).map_err(|e| format!("{}{}", e.message(), at(&e)))?;
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let e = e.into_inner();
        let unknown = e.message().strip_prefix("unknown field `").and_then(|m| m.split('`').next());
        let key = match unknown.and_then(|field| path.strip_suffix(field)) {
            Some(table) if table.is_empty() || table.ends_with('.') => table.trim_end_matches('.'),
            _ => path.as_str(),
        };
        let key = if key.is_empty() || key == "." { String::new() } else { format!("key `{key}`: ") };
        format!("{key}{}{}", e.message(), at(&e))
    })
}
