//! Files in and out: point clouds (PCD ascii / binary / binary_compressed with LZF, PLY ascii / binary
//! little-endian) with x, y, z and intensity; the ROS camera_info YAML; the extrinsic YAML
//! (`T_camera_lidar: {translation, rotation: [qx, qy, qz, qw]}`); images; LiDAR and camera frames from an MCAP
//! recording. Every reader names the file and what is wrong; writers go through a temporary file and a rename, so a
//! failed run never leaves a half-written file behind.

use std::io::Write;
use std::path::{Path, PathBuf};

use msgs::ros::sensor_msgs;
use msgs::{CameraIntrinsics, Image, LidarFrame};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

use crate::CalibError;
use crate::cloud::{Cloud, CloudPoint};

fn fmt_err(path: &Path, reason: impl Into<String>) -> CalibError {
    CalibError::Format { path: path.to_path_buf(), reason: reason.into() }
}

fn read_bytes(path: &Path) -> Result<Vec<u8>, CalibError> {
    std::fs::read(path).map_err(|source| CalibError::Io { path: path.to_path_buf(), source })
}

/// Reads a cloud by extension: `.pcd` or `.ply`.
pub fn read_cloud(path: &Path) -> Result<Cloud, CalibError> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let bytes = read_bytes(path)?;
    match ext.as_str() {
        "pcd" => parse_pcd(&bytes, path),
        "ply" => parse_ply(&bytes, path),
        other => Err(fmt_err(path, format!("unknown cloud extension {other:?} (want .pcd or .ply)"))),
    }
}

// ------------------------------------------------------------------------------------------------ LZF

/// LZF decompression (liblzf's format, used by PCL's binary_compressed): control byte < 32 = literal run of
/// ctrl + 1 bytes; otherwise a back reference of length (ctrl >> 5) + 2 (7 = extended by the next byte) at distance
/// ((ctrl & 31) << 8) + next byte + 1.
pub fn lzf_decompress(input: &[u8], expected_len: usize) -> Result<Vec<u8>, String> {
    let mut out: Vec<u8> = Vec::with_capacity(expected_len);
    let mut ip = 0usize;
    while ip < input.len() {
        let ctrl = input[ip] as usize;
        ip += 1;
        if ctrl < 32 {
            let n = ctrl + 1;
            if ip + n > input.len() {
                return Err(format!("literal run of {n} bytes at {ip} runs past the end ({} bytes)", input.len()));
            }
            out.extend_from_slice(&input[ip..ip + n]);
            ip += n;
        } else {
            let mut len = ctrl >> 5;
            if len == 7 {
                let b = *input.get(ip).ok_or("truncated back reference length")?;
                len += b as usize;
                ip += 1;
            }
            len += 2;
            let b = *input.get(ip).ok_or("truncated back reference offset")?;
            ip += 1;
            let back = ((ctrl & 0x1f) << 8) + b as usize + 1;
            if back > out.len() {
                return Err(format!("back reference {back} bytes before the start (at output {})", out.len()));
            }
            let start = out.len() - back;
            for k in 0..len {
                let v = out[start + k];
                out.push(v);
            }
        }
        if out.len() > expected_len {
            return Err(format!("output grows past the {expected_len} bytes the header promises"));
        }
    }
    if out.len() != expected_len {
        return Err(format!("decompressed {} bytes, header says {expected_len}", out.len()));
    }
    Ok(out)
}

// ------------------------------------------------------------------------------------------------ PCD

#[derive(Debug, Clone)]
struct Field {
    name: String,
    size: usize,
    kind: u8,
    count: usize,
}

fn read_scalar(b: &[u8], kind: u8, size: usize) -> f64 {
    match (kind, size) {
        (b'F', 4) => f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        (b'F', 8) => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
        (b'U', 1) => f64::from(b[0]),
        (b'U', 2) => f64::from(u16::from_le_bytes([b[0], b[1]])),
        (b'U', 4) => f64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        (b'U', 8) => u64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f64,
        (b'I', 1) => f64::from(b[0] as i8),
        (b'I', 2) => f64::from(i16::from_le_bytes([b[0], b[1]])),
        (b'I', 4) => f64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
        (b'I', 8) => i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f64,
        _ => f64::NAN,
    }
}

const INTENSITY_NAMES: [&str; 5] = ["intensity", "reflectivity", "reflectance", "scalar_intensity", "i"];

/// Parses a PCD file (v0.6/0.7): DATA ascii, binary or binary_compressed.
pub fn parse_pcd(bytes: &[u8], path: &Path) -> Result<Cloud, CalibError> {
    let mut fields: Vec<Field> = Vec::new();
    let (mut names, mut sizes, mut types, mut counts) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut points: Option<usize> = None;
    let (mut width, mut height) = (None, None);
    let mut pos = 0usize;
    let mut data_kind = None;
    while pos < bytes.len() {
        let end = bytes[pos..].iter().position(|b| *b == b'\n').map(|e| pos + e).unwrap_or(bytes.len());
        let line = std::str::from_utf8(&bytes[pos..end]).map_err(|_| fmt_err(path, "header is not text"))?.trim();
        pos = end + 1;
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut it = line.split_whitespace();
        let key = it.next().unwrap_or("").to_ascii_uppercase();
        let rest: Vec<&str> = it.collect();
        let parse_usize = |v: &str, k: &str| {
            v.parse::<usize>().map_err(|_| fmt_err(path, format!("header {k}: {v:?} is not a count")))
        };
        match key.as_str() {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" => names = rest.iter().map(|s| s.to_string()).collect(),
            "SIZE" => sizes = rest.iter().map(|s| parse_usize(s, "SIZE")).collect::<Result<_, _>>()?,
            "TYPE" => types = rest.iter().map(|s| s.as_bytes().first().copied().unwrap_or(b'?')).collect(),
            "COUNT" => counts = rest.iter().map(|s| parse_usize(s, "COUNT")).collect::<Result<_, _>>()?,
            "WIDTH" => width = Some(parse_usize(rest.first().copied().unwrap_or(""), "WIDTH")?),
            "HEIGHT" => height = Some(parse_usize(rest.first().copied().unwrap_or(""), "HEIGHT")?),
            "POINTS" => points = Some(parse_usize(rest.first().copied().unwrap_or(""), "POINTS")?),
            "DATA" => {
                data_kind = Some(rest.first().copied().unwrap_or("").to_ascii_lowercase());
                break;
            }
            other => return Err(fmt_err(path, format!("unknown PCD header line {other:?}"))),
        }
    }
    let data_kind = data_kind.ok_or_else(|| fmt_err(path, "no DATA line: not a PCD file"))?;
    if counts.is_empty() {
        counts = vec![1; names.len()];
    }
    if names.is_empty() || sizes.len() != names.len() || types.len() != names.len() || counts.len() != names.len() {
        return Err(fmt_err(
            path,
            format!(
                "FIELDS ({}), SIZE ({}), TYPE ({}) and COUNT ({}) disagree",
                names.len(),
                sizes.len(),
                types.len(),
                counts.len()
            ),
        ));
    }
    for i in 0..names.len() {
        let ok = matches!((types[i], sizes[i]), (b'F', 4 | 8) | (b'U' | b'I', 1 | 2 | 4 | 8));
        if !ok {
            return Err(fmt_err(
                path,
                format!("field {}: TYPE {} SIZE {} unsupported", names[i], types[i] as char, sizes[i]),
            ));
        }
        fields.push(Field { name: names[i].clone(), size: sizes[i], kind: types[i], count: counts[i] });
    }
    let n = points.or(match (width, height) {
        (Some(w), Some(h)) => Some(w * h),
        _ => None,
    });
    let n = n.ok_or_else(|| fmt_err(path, "no POINTS (or WIDTH × HEIGHT) in the header"))?;
    let find = |want: &[&str]| fields.iter().position(|f| want.iter().any(|w| f.name.eq_ignore_ascii_case(w)));
    let (ix, iy, iz) = match (find(&["x"]), find(&["y"]), find(&["z"])) {
        (Some(a), Some(b), Some(c)) => (a, b, c),
        _ => return Err(fmt_err(path, format!("needs fields x, y, z; has {names:?}"))),
    };
    let ii = find(&INTENSITY_NAMES);
    let body = &bytes[pos.min(bytes.len())..];
    let point_size: usize = fields.iter().map(|f| f.size * f.count).sum();
    let mut cloud = Cloud::default();
    let mut push = |x: f64, y: f64, z: f64, i: f64| {
        if x.is_finite() && y.is_finite() && z.is_finite() {
            cloud.points.push(CloudPoint {
                x: x as f32,
                y: y as f32,
                z: z as f32,
                intensity: if i.is_finite() { i as f32 } else { 0.0 },
            });
        }
    };
    match data_kind.as_str() {
        "ascii" => {
            let text = std::str::from_utf8(body).map_err(|_| fmt_err(path, "ascii data is not text"))?;
            // Column of each field's first element.
            let mut col = Vec::with_capacity(fields.len());
            let mut c = 0;
            for f in &fields {
                col.push(c);
                c += f.count;
            }
            let mut seen = 0usize;
            for (ln, line) in text.lines().enumerate() {
                let line = line.trim();
                if line.is_empty() {
                    continue;
                }
                if seen == n {
                    break;
                }
                let vals: Vec<&str> = line.split_whitespace().collect();
                if vals.len() < c {
                    return Err(fmt_err(path, format!("data line {}: {} values, fields need {c}", ln + 1, vals.len())));
                }
                let get = |k: usize| -> Result<f64, CalibError> {
                    let s = vals[col[k]];
                    s.parse::<f64>()
                        .or_else(|_| if s.eq_ignore_ascii_case("nan") { Ok(f64::NAN) } else { Err(()) })
                        .map_err(|_| fmt_err(path, format!("data line {}: {:?} is not a number", ln + 1, s)))
                };
                let i = match ii {
                    Some(k) => get(k)?,
                    None => 0.0,
                };
                push(get(ix)?, get(iy)?, get(iz)?, i);
                seen += 1;
            }
            if seen < n {
                return Err(fmt_err(path, format!("{seen} data lines, header says {n} points")));
            }
        }
        "binary" => {
            if body.len() < n * point_size {
                return Err(fmt_err(
                    path,
                    format!("binary data has {} bytes, {n} points need {}", body.len(), n * point_size),
                ));
            }
            let mut off = Vec::with_capacity(fields.len());
            let mut o = 0;
            for f in &fields {
                off.push(o);
                o += f.size * f.count;
            }
            for p in 0..n {
                let rec = &body[p * point_size..(p + 1) * point_size];
                let v = |k: usize| read_scalar(&rec[off[k]..], fields[k].kind, fields[k].size);
                push(v(ix), v(iy), v(iz), ii.map(v).unwrap_or(0.0));
            }
        }
        "binary_compressed" => {
            if body.len() < 8 {
                return Err(fmt_err(path, "binary_compressed data shorter than its 8-byte size header"));
            }
            let csize = u32::from_le_bytes([body[0], body[1], body[2], body[3]]) as usize;
            let usize_ = u32::from_le_bytes([body[4], body[5], body[6], body[7]]) as usize;
            if body.len() < 8 + csize {
                return Err(fmt_err(path, format!("compressed size {csize} but only {} bytes follow", body.len() - 8)));
            }
            if usize_ != n * point_size {
                return Err(fmt_err(path, format!("uncompressed size {usize_}, {n} points × {point_size} B expected")));
            }
            let raw = lzf_decompress(&body[8..8 + csize], usize_).map_err(|e| fmt_err(path, format!("LZF: {e}")))?;
            // Field-major layout: all points' x, then all y, ...
            let mut base = Vec::with_capacity(fields.len());
            let mut o = 0;
            for f in &fields {
                base.push(o);
                o += f.size * f.count * n;
            }
            for p in 0..n {
                let v = |k: usize| {
                    let f = &fields[k];
                    read_scalar(&raw[base[k] + p * f.size * f.count..], f.kind, f.size)
                };
                push(v(ix), v(iy), v(iz), ii.map(v).unwrap_or(0.0));
            }
        }
        other => return Err(fmt_err(path, format!("DATA {other:?} is not ascii, binary or binary_compressed"))),
    }
    Ok(cloud)
}

// ------------------------------------------------------------------------------------------------ PLY

fn ply_type(name: &str) -> Option<(u8, usize)> {
    Some(match name {
        "char" | "int8" => (b'I', 1),
        "uchar" | "uint8" => (b'U', 1),
        "short" | "int16" => (b'I', 2),
        "ushort" | "uint16" => (b'U', 2),
        "int" | "int32" => (b'I', 4),
        "uint" | "uint32" => (b'U', 4),
        "float" | "float32" => (b'F', 4),
        "double" | "float64" => (b'F', 8),
        _ => return None,
    })
}

/// Parses a PLY file whose first element is `vertex` (ascii or binary_little_endian).
pub fn parse_ply(bytes: &[u8], path: &Path) -> Result<Cloud, CalibError> {
    let mut pos = 0usize;
    let mut lines = Vec::new();
    loop {
        let end = bytes[pos..]
            .iter()
            .position(|b| *b == b'\n')
            .map(|e| pos + e)
            .ok_or_else(|| fmt_err(path, "no end_header"))?;
        let line =
            std::str::from_utf8(&bytes[pos..end]).map_err(|_| fmt_err(path, "header is not text"))?.trim().to_string();
        pos = end + 1;
        if line == "end_header" {
            break;
        }
        lines.push(line);
    }
    if lines.first().map(String::as_str) != Some("ply") {
        return Err(fmt_err(path, "does not start with `ply`"));
    }
    let mut format = None;
    let mut n = None;
    let mut props: Vec<(String, u8, usize)> = Vec::new();
    let mut in_vertex = false;
    let mut vertex_first = None;
    for l in &lines[1..] {
        let t: Vec<&str> = l.split_whitespace().collect();
        match t.first().copied() {
            Some("format") => format = t.get(1).map(|s| s.to_string()),
            Some("element") => {
                in_vertex = t.get(1) == Some(&"vertex");
                if in_vertex {
                    n = t.get(2).and_then(|s| s.parse::<usize>().ok());
                    vertex_first.get_or_insert(true);
                } else {
                    vertex_first.get_or_insert(false);
                }
            }
            Some("property") if in_vertex => {
                if t.get(1) == Some(&"list") {
                    return Err(fmt_err(path, "list properties in `vertex` are not supported"));
                }
                let (Some(ty), Some(name)) = (t.get(1), t.get(2)) else {
                    return Err(fmt_err(path, format!("bad property line {l:?}")));
                };
                let (k, s) = ply_type(ty).ok_or_else(|| fmt_err(path, format!("property type {ty:?} unknown")))?;
                props.push((name.to_string(), k, s));
            }
            _ => {}
        }
    }
    if vertex_first != Some(true) {
        return Err(fmt_err(path, "the first element must be `vertex`"));
    }
    let n = n.ok_or_else(|| fmt_err(path, "element vertex has no count"))?;
    let find = |want: &[&str]| props.iter().position(|p| want.iter().any(|w| p.0.eq_ignore_ascii_case(w)));
    let (ix, iy, iz) = match (find(&["x"]), find(&["y"]), find(&["z"])) {
        (Some(a), Some(b), Some(c)) => (a, b, c),
        _ => return Err(fmt_err(path, "vertex needs x, y, z")),
    };
    let ii = find(&INTENSITY_NAMES);
    let body = &bytes[pos.min(bytes.len())..];
    let mut cloud = Cloud::default();
    match format.as_deref() {
        Some("ascii") => {
            let text = std::str::from_utf8(body).map_err(|_| fmt_err(path, "ascii body is not text"))?;
            let mut it = text.lines().filter(|l| !l.trim().is_empty());
            for p in 0..n {
                let line = it.next().ok_or_else(|| fmt_err(path, format!("{p} vertices, header says {n}")))?;
                let v: Vec<f64> = line.split_whitespace().map(|s| s.parse::<f64>().unwrap_or(f64::NAN)).collect();
                if v.len() < props.len() {
                    return Err(fmt_err(
                        path,
                        format!("vertex {p}: {} values for {} properties", v.len(), props.len()),
                    ));
                }
                cloud.push_checked(v[ix], v[iy], v[iz], ii.map(|k| v[k]).unwrap_or(0.0));
            }
        }
        Some("binary_little_endian") => {
            let size: usize = props.iter().map(|p| p.2).sum();
            if body.len() < n * size {
                return Err(fmt_err(path, format!("binary body {} bytes, {n} vertices need {}", body.len(), n * size)));
            }
            let mut off = Vec::new();
            let mut o = 0;
            for p in &props {
                off.push(o);
                o += p.2;
            }
            for p in 0..n {
                let rec = &body[p * size..(p + 1) * size];
                let v = |k: usize| read_scalar(&rec[off[k]..], props[k].1, props[k].2);
                cloud.push_checked(v(ix), v(iy), v(iz), ii.map(v).unwrap_or(0.0));
            }
        }
        other => return Err(fmt_err(path, format!("format {other:?}: want ascii or binary_little_endian"))),
    }
    Ok(cloud)
}

/// Writes a binary PCD (x y z intensity) atomically — for tests, tools and debugging.
pub fn write_pcd_binary(path: &Path, cloud: &Cloud) -> Result<(), CalibError> {
    let n = cloud.points.len();
    let mut out = format!(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\n\
         HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    .into_bytes();
    for p in &cloud.points {
        for v in [p.x, p.y, p.z, p.intensity] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    write_atomic(path, &out)
}

// ------------------------------------------------------------------------------------------------ YAML files

#[derive(Debug, Deserialize)]
struct YamlMatrix {
    rows: usize,
    cols: usize,
    data: Vec<f64>,
}

#[derive(Debug, Deserialize)]
struct CameraInfoYaml {
    image_width: u32,
    image_height: u32,
    camera_matrix: YamlMatrix,
    #[serde(default)]
    distortion_model: Option<String>,
    distortion_coefficients: YamlMatrix,
}

/// Reads a ROS camera_info YAML (`image_width`, `image_height`, `camera_matrix`, `distortion_model: plumb_bob`,
/// `distortion_coefficients`). Other keys (`camera_name`, `rectification_matrix`, `projection_matrix`) are ignored.
pub fn read_camera_yaml(path: &Path) -> Result<CameraIntrinsics, CalibError> {
    let text = std::fs::read_to_string(path).map_err(|source| CalibError::Io { path: path.to_path_buf(), source })?;
    parse_camera_yaml(&text, path)
}

pub fn parse_camera_yaml(text: &str, path: &Path) -> Result<CameraIntrinsics, CalibError> {
    let y: CameraInfoYaml = serde_yaml::from_str(text).map_err(|e| fmt_err(path, e.to_string()))?;
    let k = &y.camera_matrix;
    if k.rows != 3 || k.cols != 3 || k.data.len() != 9 {
        return Err(fmt_err(
            path,
            format!("camera_matrix: {}×{} with {} values, want 3×3", k.rows, k.cols, k.data.len()),
        ));
    }
    let model = y.distortion_model.as_deref().unwrap_or("plumb_bob");
    if model != "plumb_bob" && model != "rational_polynomial" {
        return Err(fmt_err(path, format!("distortion_model: {model:?}, want plumb_bob")));
    }
    let d = &y.distortion_coefficients.data;
    if d.len() < 4 || d.len() > 8 || (d.len() > 5 && d[5..].iter().any(|v| *v != 0.0)) {
        return Err(fmt_err(path, format!("distortion_coefficients: {d:?}, want k1 k2 p1 p2 [k3]")));
    }
    let mut dist = [0.0; 5];
    for (s, v) in dist.iter_mut().zip(d) {
        *s = *v;
    }
    let c = CameraIntrinsics {
        width: y.image_width,
        height: y.image_height,
        fx: k.data[0],
        fy: k.data[4],
        cx: k.data[2],
        cy: k.data[5],
        distortion: dist,
    };
    if !(c.fx > 0.0 && c.fy > 0.0 && c.width > 0 && c.height > 0) || dist.iter().any(|v| !v.is_finite()) {
        return Err(fmt_err(path, format!("fx {} fy {} size {}×{}: not a camera", c.fx, c.fy, c.width, c.height)));
    }
    Ok(c)
}

/// The camera_info YAML text of `c`.
pub fn camera_yaml(c: &CameraIntrinsics, name: &str) -> String {
    let d = c.distortion;
    format!(
        "image_width: {}\nimage_height: {}\ncamera_name: {name}\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [{}, 0.0, {}, 0.0, {}, {}, 0.0, 0.0, 1.0]\n\
         distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [{}, {}, {}, {}, {}]\n\
         rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]\n\
         projection_matrix:\n  rows: 3\n  cols: 4\n  data: [{}, 0.0, {}, 0.0, 0.0, {}, {}, 0.0, 0.0, 0.0, 1.0, 0.0]\n",
        c.width, c.height, c.fx, c.cx, c.fy, c.cy, d[0], d[1], d[2], d[3], d[4], c.fx, c.cx, c.fy, c.cy
    )
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TransformYaml {
    translation: [f64; 3],
    /// qx, qy, qz, qw.
    rotation: [f64; 4],
}

#[derive(Debug, Deserialize)]
struct ExtrinsicFile {
    #[serde(rename = "T_camera_lidar")]
    t_camera_lidar: TransformYaml,
}

/// Reads `T_camera_lidar: {translation: [x, y, z], rotation: [qx, qy, qz, qw]}`.
pub fn read_extrinsic(path: &Path) -> Result<Isometry3<f64>, CalibError> {
    let text = std::fs::read_to_string(path).map_err(|source| CalibError::Io { path: path.to_path_buf(), source })?;
    parse_extrinsic(&text, path)
}

pub fn parse_extrinsic(text: &str, path: &Path) -> Result<Isometry3<f64>, CalibError> {
    let f: ExtrinsicFile = serde_yaml::from_str(text).map_err(|e| fmt_err(path, e.to_string()))?;
    let t = f.t_camera_lidar.translation;
    let [qx, qy, qz, qw] = f.t_camera_lidar.rotation;
    let q = Quaternion::new(qw, qx, qy, qz);
    if t.iter().chain(&[qx, qy, qz, qw]).any(|v| !v.is_finite()) || (q.norm() - 1.0).abs() > 1e-3 {
        return Err(fmt_err(
            path,
            format!(
                "T_camera_lidar: translation {t:?}, rotation {:?} must be finite with a unit quaternion",
                [qx, qy, qz, qw]
            ),
        ));
    }
    Ok(Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), UnitQuaternion::from_quaternion(q)))
}

/// The extrinsic YAML text; `comment` lines go first, prefixed with `#`.
pub fn extrinsic_yaml(t: &Isometry3<f64>, comment: &str) -> String {
    let q = t.rotation.quaternion();
    let v = t.translation.vector;
    let mut s = String::new();
    for l in comment.lines() {
        s.push_str("# ");
        s.push_str(l);
        s.push('\n');
    }
    s.push_str(&format!(
        "T_camera_lidar:\n  translation: [{:.9}, {:.9}, {:.9}]\n  rotation: [{:.12}, {:.12}, {:.12}, {:.12}]\n",
        v.x, v.y, v.z, q.i, q.j, q.k, q.w
    ));
    s
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CalibError> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "out".into());
    let tmp: PathBuf = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let io = |source| CalibError::Io { path: path.to_path_buf(), source };
    let res = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if res.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    res.map_err(io)
}

// ------------------------------------------------------------------------------------------------ images

/// An 8-bit grey image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Gray {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl Gray {
    /// Luma (Rec. 601) of an `rgb8` or `mono8` image.
    pub fn from_image(img: &Image) -> Result<Gray, CalibError> {
        let (w, h) = (img.width as usize, img.height as usize);
        let data = match img.encoding {
            msgs::ImageEncoding::Rgb8 => img
                .data
                .chunks_exact(3)
                .map(|c| ((299 * c[0] as u32 + 587 * c[1] as u32 + 114 * c[2] as u32 + 500) / 1000) as u8)
                .collect(),
            msgs::ImageEncoding::Mono8 => img.data.clone(),
            other => {
                return Err(CalibError::Input {
                    reason: format!("image encoding {} is not colour or grey", other.ros_name()),
                });
            }
        };
        Ok(Gray { width: w, height: h, data })
    }
}

/// Reads a PNG or JPEG as an `rgb8` [`Image`].
pub fn read_image(path: &Path) -> Result<Image, CalibError> {
    let img = image::open(path).map_err(|e| fmt_err(path, e.to_string()))?.to_rgb8();
    let (w, h) = img.dimensions();
    Image::new(msgs::Stamp::ZERO, msgs::frames::CAMERA, w, h, msgs::ImageEncoding::Rgb8, img.into_raw())
        .map_err(|e| fmt_err(path, e.to_string()))
}

// ------------------------------------------------------------------------------------------------ MCAP

/// LiDAR frames, camera images and the camera model of a recording (the simulator's and a robot's topics).
#[derive(Debug, Default)]
pub struct BagData {
    pub lidar: Vec<LidarFrame>,
    pub images: Vec<Image>,
    pub intrinsics: Option<CameraIntrinsics>,
}

/// Reads the first `max_lidar_frames` full LiDAR frames — on `/livox/lidar`, else an older recording's
/// `/lidar/points` ([`msgs::topics::LIDAR_FULL_FRAMES`]) — and `/camera/image_raw`, `/camera/camera_info`. A cut
/// recording (a killed run's `.part`) is read up to its damage.
pub fn read_bag(path: &Path, max_lidar_frames: usize, max_images: usize) -> Result<BagData, CalibError> {
    let rec = msgs::Recording::open(path).map_err(|e| fmt_err(path, e.to_string()))?;
    let mut out = BagData::default();
    let lidar = rec.full_lidar_topic().map(|t| t.name);
    let (image, info) = (msgs::topics::CAMERA_IMAGE.name, msgs::topics::CAMERA_INFO.name);
    let wanted: Vec<&str> = lidar.into_iter().chain([image, info]).collect();
    for m in rec.messages_on(&wanted).map_err(|e| fmt_err(path, e.to_string()))? {
        let t = m.topic.as_str();
        if Some(t) == lidar && out.lidar.len() < max_lidar_frames {
            let pc: sensor_msgs::PointCloud2 = m.decode().map_err(|e| fmt_err(path, e.to_string()))?;
            out.lidar.push(LidarFrame::from_pointcloud2(&pc).map_err(|e| fmt_err(path, e.to_string()))?);
        } else if t == image && out.images.len() < max_images {
            let im: sensor_msgs::Image = m.decode().map_err(|e| fmt_err(path, e.to_string()))?;
            out.images.push(Image::from_ros(&im).map_err(|e| fmt_err(path, e.to_string()))?);
        } else if t == info && out.intrinsics.is_none() {
            let ci: sensor_msgs::CameraInfo = m.decode().map_err(|e| fmt_err(path, e.to_string()))?;
            out.intrinsics = Some(CameraIntrinsics::from_camera_info(&ci).map_err(|e| fmt_err(path, e.to_string()))?);
        }
        let lidar_done = lidar.is_none() || out.lidar.len() >= max_lidar_frames;
        if lidar_done && out.images.len() >= max_images && out.intrinsics.is_some() {
            break;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tiny LZF compressor (literals and greedy back references) to round-trip the decompressor.
    fn lzf_compress(input: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut lit: Vec<u8> = Vec::new();
        let flush = |lit: &mut Vec<u8>, out: &mut Vec<u8>| {
            for chunk in lit.chunks(32) {
                out.push((chunk.len() - 1) as u8);
                out.extend_from_slice(chunk);
            }
            lit.clear();
        };
        let mut i = 0;
        while i < input.len() {
            let mut best = (0usize, 0usize);
            for back in 1..=i.min(8191) {
                let mut l = 0;
                while i + l < input.len() && l < 264 && input[i + l - back] == input[i + l] {
                    l += 1;
                }
                if l > best.1 {
                    best = (back, l);
                }
            }
            if best.1 >= 3 {
                flush(&mut lit, &mut out);
                let (back, len) = (best.0 - 1, best.1 - 2);
                if len < 7 {
                    out.push(((len << 5) | (back >> 8)) as u8);
                } else {
                    out.push(((7 << 5) | (back >> 8)) as u8);
                    out.push((len - 7) as u8);
                }
                out.push((back & 0xff) as u8);
                i += best.1;
            } else {
                lit.push(input[i]);
                i += 1;
            }
        }
        flush(&mut lit, &mut out);
        out
    }

    #[test]
    fn lzf_round_trips_and_rejects_garbage() {
        let data: Vec<u8> = (0..5000u32).map(|i| ((i / 7) % 13) as u8 ^ (i % 3) as u8).collect();
        let c = lzf_compress(&data);
        assert!(c.len() < data.len() / 2);
        assert_eq!(lzf_decompress(&c, data.len()).unwrap(), data);
        assert!(lzf_decompress(&[0xe0, 0x05, 0x00], 10).is_err(), "back reference before the start");
        assert!(lzf_decompress(&[0x05, 1, 2], 6).is_err(), "truncated literal");
    }

    #[test]
    fn pcd_binary_compressed_matches_ascii() {
        let pts = [[1.0f32, 2.0, 3.0, 10.0], [-1.5, 0.25, 4.0, 200.0], [f32::NAN, 0.0, 0.0, 1.0]];
        let header = |data: &str| {
            format!(
                "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity ring\nSIZE 4 4 4 4 2\nTYPE F F F F U\nCOUNT 1 1 1 1 1\n\
                 WIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA {data}\n"
            )
        };
        let mut ascii = header("ascii");
        for p in &pts {
            ascii.push_str(&format!("{} {} {} {} 7\n", p[0], p[1], p[2], p[3]));
        }
        let a = parse_pcd(ascii.as_bytes(), Path::new("a.pcd")).unwrap();
        let mut soa = Vec::new();
        for k in 0..4 {
            for p in &pts {
                soa.extend_from_slice(&p[k].to_le_bytes());
            }
        }
        for _ in &pts {
            soa.extend_from_slice(&7u16.to_le_bytes());
        }
        let comp = lzf_compress(&soa);
        let mut bin = header("binary_compressed").into_bytes();
        bin.extend_from_slice(&(comp.len() as u32).to_le_bytes());
        bin.extend_from_slice(&(soa.len() as u32).to_le_bytes());
        bin.extend_from_slice(&comp);
        let b = parse_pcd(&bin, Path::new("b.pcd")).unwrap();
        assert_eq!(a.points.len(), 2, "the NaN point is dropped");
        assert_eq!(a.points, b.points);
        assert_eq!(b.points[1].intensity, 200.0);
        let e = parse_pcd(header("binary").as_bytes(), Path::new("c.pcd")).unwrap_err().to_string();
        assert!(e.contains("c.pcd") && e.contains("binary data"), "{e}");
    }

    #[test]
    fn ply_ascii_and_binary() {
        let hdr = |f: &str| {
            format!(
                "ply\nformat {f} 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty uchar intensity\nend_header\n"
            )
        };
        let a = format!("{}1 2 3 40\n4 5 6 50\n", hdr("ascii"));
        let ca = parse_ply(a.as_bytes(), Path::new("a.ply")).unwrap();
        let mut b = hdr("binary_little_endian").into_bytes();
        for (p, i) in [([1f32, 2., 3.], 40u8), ([4., 5., 6.], 50)] {
            for v in p {
                b.extend_from_slice(&v.to_le_bytes());
            }
            b.push(i);
        }
        let cb = parse_ply(&b, Path::new("b.ply")).unwrap();
        assert_eq!(ca.points, cb.points);
        assert_eq!(cb.points[1].intensity, 50.0);
    }

    #[test]
    fn yaml_files_round_trip() {
        let c = CameraIntrinsics {
            width: 640,
            height: 480,
            fx: 600.0,
            fy: 601.0,
            cx: 320.0,
            cy: 240.0,
            distortion: [-0.1, 0.02, 0.001, -0.002, 0.0],
        };
        assert_eq!(parse_camera_yaml(&camera_yaml(&c, "cam"), Path::new("c.yaml")).unwrap(), c);
        let t = Isometry3::new(nalgebra::Vector3::new(0.1, -0.2, 0.3), nalgebra::Vector3::new(0.3, -0.1, 1.2));
        let back = parse_extrinsic(&extrinsic_yaml(&t, "test"), Path::new("t.yaml")).unwrap();
        assert!((back.to_homogeneous() - t.to_homogeneous()).norm() < 1e-8);
        let e =
            parse_extrinsic("T_camera_lidar: {translation: [0, 0, 0], rotation: [0, 0, 0, 2]}", Path::new("t.yaml"))
                .unwrap_err()
                .to_string();
        assert!(e.contains("unit quaternion"), "{e}");
    }

    /// A recording with full frames on `lidar` (and, like an older run log, a downsampled copy on `/lidar/points`
    /// when `with_preview`), one frame of `n` points every 0.1 s.
    fn bag(path: &Path, lidar: &str, with_preview: bool) {
        use msgs::{McapWriter, Stamp, topics};
        let mut w = McapWriter::create(path).expect("create");
        let full = w.add_topic::<sensor_msgs::PointCloud2>(lidar, topics::LIDAR.qos).expect("topic");
        let preview = w.add(topics::LIDAR_LEGACY).expect("topic");
        for k in 0..5i64 {
            let t = Stamp(1_000_000_000 + k * 100_000_000);
            let point = |i: usize| msgs::LidarPoint { x: 1.0 + i as f32, offset_ns: i as u32, ..Default::default() };
            let f = LidarFrame { stamp: t, frame_id: msgs::frames::LIDAR.into(), points: (0..10).map(point).collect() };
            w.write(full, t, &f.to_pointcloud2()).expect("write");
            if with_preview {
                let down = LidarFrame { points: f.points.iter().step_by(5).copied().collect(), ..f.clone() };
                w.write(preview, t, &down.to_pointcloud2()).expect("write");
            }
        }
        w.finish().expect("finish");
    }

    #[test]
    fn read_bag_takes_the_full_frames_and_reads_a_cut_file() {
        let dir = tempfile::tempdir().expect("tempdir");
        let run_log = dir.path().join("run.mcap");
        bag(&run_log, msgs::topics::LIDAR.name, true);
        let d = read_bag(&run_log, 3, 0).expect("reads");
        assert_eq!(d.lidar.len(), 3);
        assert!(d.lidar.iter().all(|f| f.points.len() == 10), "the full frames, not the downsampled copy");
        let old = dir.path().join("old.mcap");
        bag(&old, msgs::topics::LIDAR_LEGACY.name, false);
        assert_eq!(read_bag(&old, 10, 0).expect("reads").lidar.len(), 5, "an older recording's /lidar/points");
        let bytes = std::fs::read(&run_log).expect("read");
        let cut = dir.path().join("run.mcap.part");
        std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).expect("write");
        assert!(read_bag(&cut, 10, 0).is_ok(), "a cut file reads up to its damage");
        std::fs::write(&cut, b"no mcap here").expect("write");
        let e = read_bag(&cut, 10, 0).expect_err("not MCAP").to_string();
        assert!(e.contains("run.mcap.part") && e.contains("not an MCAP file"), "{e}");
    }
}
