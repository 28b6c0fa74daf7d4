//! The map as a 3DGS PLY file, the layout the common viewers and tools read (binary little-endian, one `vertex`
//! element of floats `x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 opacity scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3`):
//! opacity as its logit, scales as ln r (the same on all three axes: isotropic), rotation the identity quaternion
//! (w first), colour as the degree-0 spherical-harmonic coefficient f_dc = (c − 0.5) / C0, C0 = 0.28209479, normals 0.
//! Written to a temporary file beside the target, then renamed: no half-written map.

use std::io::{BufWriter, Write};
use std::path::Path;

use super::GsError;
use super::model::Gaussians;

pub const SH_C0: f32 = 0.282_094_8;

const PROPERTIES: [&str; 17] = [
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2", "rot_0",
    "rot_1", "rot_2", "rot_3",
];

/// Writes `g` to `path`.
pub fn write_ply(g: &Gaussians, path: &Path) -> Result<(), GsError> {
    let io = |source| GsError::Io { path: path.into(), source };
    let tmp = path.with_extension("ply.tmp");
    {
        let file = std::fs::File::create(&tmp).map_err(io)?;
        let mut w = BufWriter::new(file);
        let mut header = format!("ply\nformat binary_little_endian 1.0\nelement vertex {}\n", g.len());
        for p in PROPERTIES {
            header.push_str(&format!("property float {p}\n"));
        }
        header.push_str("end_header\n");
        w.write_all(header.as_bytes()).map_err(io)?;
        for i in 0..g.len() {
            let m = g.means[i];
            let c = g.colors[i];
            let lr = g.log_radius[i];
            let dc = |v: f32| (v.clamp(0.0, 1.0) - 0.5) / SH_C0;
            let row = [
                m[0],
                m[1],
                m[2],
                0.0,
                0.0,
                0.0,
                dc(c[0]),
                dc(c[1]),
                dc(c[2]),
                g.opacity_logit[i],
                lr,
                lr,
                lr,
                1.0,
                0.0,
                0.0,
                0.0,
            ];
            for v in row {
                w.write_all(&v.to_le_bytes()).map_err(io)?;
            }
        }
        w.flush().map_err(io)?;
    }
    std::fs::rename(&tmp, path).map_err(io)
}

/// Reads a PLY written by [`write_ply`] (or any 3DGS PLY with these float properties, extra ones ignored).
pub fn read_ply(path: &Path) -> Result<Gaussians, GsError> {
    let bytes = std::fs::read(path).map_err(|source| GsError::Io { path: path.into(), source })?;
    let bad = |reason: &str| GsError::Frame { what: path.display().to_string(), reason: reason.into() };
    let end = b"end_header\n";
    let pos = bytes.windows(end.len()).position(|w| w == end).ok_or_else(|| bad("no end_header"))?;
    let header = std::str::from_utf8(&bytes[..pos]).map_err(|_| bad("header is not text"))?;
    let mut n = 0usize;
    let mut props: Vec<String> = Vec::new();
    for line in header.lines() {
        let f: Vec<&str> = line.split_whitespace().collect();
        match f.as_slice() {
            ["format", fmt, _] if *fmt != "binary_little_endian" => return Err(bad("not binary_little_endian")),
            ["element", "vertex", k] => n = k.parse().map_err(|_| bad("vertex count"))?,
            ["property", "float", name] => props.push(name.to_string()),
            ["property", ..] => return Err(bad("only float properties are read")),
            _ => {}
        }
    }
    let data = &bytes[pos + end.len()..];
    let stride = props.len() * 4;
    if data.len() < n * stride {
        return Err(bad("file shorter than its vertex count"));
    }
    let col = |name: &str| props.iter().position(|p| p == name).ok_or_else(|| bad(&format!("no property {name}")));
    let idx: Vec<usize> = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0"]
        .iter()
        .map(|p| col(p))
        .collect::<Result<_, _>>()?;
    let mut g = Gaussians::default();
    for i in 0..n {
        let at = |k: usize| {
            let o = i * stride + idx[k] * 4;
            f32::from_le_bytes([data[o], data[o + 1], data[o + 2], data[o + 3]])
        };
        g.means.push([at(0), at(1), at(2)]);
        g.colors.push([at(3) * SH_C0 + 0.5, at(4) * SH_C0 + 0.5, at(5) * SH_C0 + 0.5]);
        g.opacity_logit.push(at(6));
        g.log_radius.push(at(7));
    }
    Ok(g)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ply_round_trips() {
        let mut g = Gaussians::default();
        g.push([1.0, -2.0, 3.5], 0.02, 0.7, [0.2, 0.5, 0.9]);
        g.push([0.0, 0.1, 0.2], 0.5, 0.01, [1.0, 0.0, 0.3]);
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("map.ply");
        write_ply(&g, &p).expect("writes");
        let h = read_ply(&p).expect("reads");
        assert_eq!(h.len(), 2);
        for i in 0..2 {
            assert_eq!(h.means[i], g.means[i]);
            assert!((h.log_radius[i] - g.log_radius[i]).abs() < 1e-6);
            assert!((h.opacity_logit[i] - g.opacity_logit[i]).abs() < 1e-6);
            for c in 0..3 {
                assert!((h.colors[i][c] - g.colors[i][c]).abs() < 1e-5);
            }
        }
        assert!(!dir.path().join("map.ply.tmp").exists());
    }
}
