//! The map as a 3DGS PLY file, the layout the common viewers and tools read (binary little-endian, one `vertex`
//! element of floats `x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 opacity scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3`):
//! opacity as its logit, scales as ln r (the same on all three axes: isotropic), rotation the identity quaternion
//! (w first), colour as the degree-0 spherical-harmonic coefficient f_dc = (c − 0.5) / C0, C0 = 0.28209479, normals 0.
//! Written to a temporary file beside the target, then renamed: no half-written map.
//!
//! The PLY itself is `ply-rs-bw`'s: it reads every variant (ascii, binary little and big endian, any scalar type),
//! so a map from another 3DGS tool loads whatever it was saved as.

use std::io::{BufReader, BufWriter, Write};
use std::path::Path;

use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{
    Addable, ElementDef, Encoding, Ply, Property, PropertyAccess, PropertyAccessResult, PropertyDef, PropertyType,
    ScalarType,
};
use ply_rs_bw::writer::Writer;

use super::GsError;
use super::model::Gaussians;

pub const SH_C0: f32 = 0.282_094_8;

const PROPERTIES: [&str; 17] = [
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2", "rot_0",
    "rot_1", "rot_2", "rot_3",
];
/// What [`read_ply`] needs of a vertex (indices into [`PROPERTIES`]).
const NEEDED: [usize; 8] = [0, 1, 2, 6, 7, 8, 9, 10];

/// One splat, its properties in [`PROPERTIES`] order; `seen` marks those the file had.
#[derive(Debug, Clone, Copy)]
struct Splat {
    v: [f32; 17],
    seen: u32,
}

impl PropertyAccess for Splat {
    fn new() -> Self {
        Splat { v: [0.0; 17], seen: 0 }
    }

    fn set_property(&mut self, name: &str, property: Property) -> PropertyAccessResult {
        match (PROPERTIES.iter().position(|p| *p == name), property.to_f32_lossy()) {
            (Some(i), Some(x)) => {
                self.v[i] = x;
                self.seen |= 1 << i;
                PropertyAccessResult::Set
            }
            _ => PropertyAccessResult::Ignored,
        }
    }

    fn get_float(&self, name: &str) -> Option<f32> {
        PROPERTIES.iter().position(|p| *p == name).map(|i| self.v[i])
    }
}

/// Writes `g` to `path`.
pub fn write_ply(g: &Gaussians, path: &Path) -> Result<(), GsError> {
    let io = |source| GsError::Io { path: path.into(), source };
    let mut ply = Ply::<Splat>::new();
    ply.header.encoding = Encoding::BinaryLittleEndian;
    let mut vertex = ElementDef::new("vertex".to_string());
    for p in PROPERTIES {
        vertex.properties.add(PropertyDef::new(p.to_string(), PropertyType::Scalar(ScalarType::Float)));
    }
    vertex.count = g.len();
    ply.header.elements.add(vertex);
    let dc = |v: f32| (v.clamp(0.0, 1.0) - 0.5) / SH_C0;
    let rows = (0..g.len())
        .map(|i| {
            let (m, c, lr) = (g.means[i], g.colors[i], g.log_radius[i]);
            let v = [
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
            Splat { v, seen: u32::MAX }
        })
        .collect();
    ply.payload.insert("vertex".to_string(), rows);
    let tmp = path.with_extension("ply.tmp");
    let written = (|| {
        let mut w = BufWriter::new(std::fs::File::create(&tmp)?);
        Writer::new().write_ply(&mut w, &mut ply)?;
        w.flush()?;
        w.into_inner().map_err(|e| e.into_error())?.sync_all()
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(io(e));
    }
    std::fs::rename(&tmp, path).map_err(io)
}

/// Reads a 3DGS PLY: any PLY format, its `vertex` element with at least `x y z f_dc_0..2 opacity scale_0` (any
/// scalar type; other properties and elements ignored). The scale is taken as isotropic (`scale_0`).
pub fn read_ply(path: &Path) -> Result<Gaussians, GsError> {
    let file = std::fs::File::open(path).map_err(|source| GsError::Io { path: path.into(), source })?;
    let bad = |reason: String| GsError::Frame { what: path.display().to_string(), reason };
    let ply = Parser::<Splat>::new().read_ply(&mut BufReader::new(file)).map_err(|e| bad(format!("not a PLY: {e}")))?;
    let rows = ply.payload.get("vertex").ok_or_else(|| bad("no `vertex` element".into()))?;
    let mut g = Gaussians::default();
    for (n, s) in rows.iter().enumerate() {
        if let Some(&k) = NEEDED.iter().find(|&&k| s.seen & (1 << k) == 0) {
            return Err(bad(format!("vertex {n}: no property {} (a 3DGS PLY has it)", PROPERTIES[k])));
        }
        let v = &s.v;
        if v.iter().any(|x| !x.is_finite()) {
            return Err(bad(format!("vertex {n}: a value is not finite")));
        }
        g.means.push([v[0], v[1], v[2]]);
        g.colors.push([v[6] * SH_C0 + 0.5, v[7] * SH_C0 + 0.5, v[8] * SH_C0 + 0.5]);
        g.opacity_logit.push(v[9]);
        g.log_radius.push(v[10]);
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

    #[test]
    fn reads_ascii_and_big_endian_and_doubles() {
        let dir = tempfile::tempdir().expect("tempdir");
        let head = |fmt: &str, ty: &str| {
            let mut h = format!("ply\nformat {fmt} 1.0\nelement vertex 1\n");
            for p in ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "extra"] {
                h.push_str(&format!("property {ty} {p}\n"));
            }
            h + "end_header\n"
        };
        let vals = [1.0f64, -2.0, 3.0, 0.0, 0.0, 0.0, 0.5, -4.0, 9.0];
        let ascii = dir.path().join("a.ply");
        let row: Vec<String> = vals.iter().map(|v| v.to_string()).collect();
        std::fs::write(&ascii, head("ascii", "float") + &row.join(" ") + "\n").unwrap();
        let be = dir.path().join("b.ply");
        let mut bytes = head("binary_big_endian", "double").into_bytes();
        vals.iter().for_each(|v| bytes.extend(v.to_be_bytes()));
        std::fs::write(&be, bytes).unwrap();
        for p in [&ascii, &be] {
            let g = read_ply(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            assert_eq!(g.means, vec![[1.0, -2.0, 3.0]], "{}", p.display());
            assert_eq!((g.opacity_logit[0], g.log_radius[0]), (0.5, -4.0));
            assert!((g.colors[0][0] - 0.5).abs() < 1e-6);
        }
    }

    #[test]
    fn a_ply_without_the_splat_properties_is_refused_by_name() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("mesh.ply");
        std::fs::write(&p, "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n").unwrap();
        let e = read_ply(&p).unwrap_err().to_string();
        assert!(e.contains("mesh.ply") && e.contains("f_dc_0"), "{e}");
        std::fs::write(&p, "not a ply").unwrap();
        let e = read_ply(&p).unwrap_err().to_string();
        assert!(e.contains("mesh.ply") && e.contains("not a PLY"), "{e}");
    }
}
