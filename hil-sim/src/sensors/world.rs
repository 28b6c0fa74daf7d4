//! Worlds as data: a TOML file of materials (a colour texture and a LiDAR reflectance pattern that share one
//! pattern, so edges can exist in geometry, in colour and in intensity), shapes (infinite planes, rectangles,
//! oriented boxes, walls, capped cylinders), lights, and the loop the scripted robot walks.
//!
//! ```toml
//! [world]
//! name = "room"
//! sky = [0.6, 0.7, 0.9]            # colour of rays that hit nothing
//! ambient = 0.4                    # share of light that reaches every surface
//!
//! [[light]]
//! direction = [0.3, -0.2, -1.0]    # where a directional light shines to (or `position` for a point light)
//! intensity = 0.6
//!
//! [material.checker]
//! pattern = "checker"              # solid | checker | stripes | grid | noise | bricks
//! size = 0.1                       # pattern cell, metres (bricks: size = [width, height], mortar = width)
//! colors = [[0.05, 0.05, 0.05], [0.95, 0.95, 0.95]]   # RGB of the pattern's two phases, 0..1
//! reflectance = [0.05, 0.85]       # LiDAR reflectance of the two phases (diffuse 0..1, above 1 retro-reflective)
//!
//! [[plane]]                        # infinite
//! point = [0.0, 0.0, 0.0]
//! normal = [0.0, 0.0, 1.0]
//! material = "floor"
//!
//! [[quad]]                         # a rectangle: local x/y span it, local z is its normal
//! center = [2.99, 0.0, 1.2]
//! size = [0.8, 0.6]
//! rpy = [1.5708, 0.0, 1.5708]      # URDF order: R = Rz(yaw) Ry(pitch) Rx(roll)
//! material = "checker"
//!
//! [[box]]
//! center = [1.0, 1.0, 0.4]
//! size = [0.6, 0.4, 0.8]
//! rpy = [0.0, 0.0, 0.3]            # optional
//! material = "wood"
//!
//! [[wall]]                         # a box from two floor points
//! from = [-3.0, -2.5]
//! to = [3.0, -2.5]
//! height = 2.6
//! thickness = 0.1                  # optional, 0.1
//! base = 0.0                       # optional bottom height
//! material = "paint"
//!
//! [[cylinder]]                     # vertical unless rpy says otherwise; `center` is its middle
//! center = [0.0, 2.0, 0.5]
//! radius = 0.15
//! height = 1.0
//! material = "metal"
//!
//! [motion]
//! path = [[0.0, 0.0], [2.0, 0.0], [2.0, 1.5], [0.0, 1.5]]   # closed loop of the scripted walk (smoothed)
//! ```
//!
//! Every key is checked on load; an error names the file, the key and the value.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3};
use serde::Deserialize;

use super::SensorError;

/// A material: one pattern choosing between (or blending) two phases of colour and reflectance.
#[derive(Debug, Clone, PartialEq)]
pub struct Material {
    pub name: String,
    pub pattern: Pattern,
    /// Linear RGB 0..1 of the two phases.
    pub colors: [[f32; 3]; 2],
    /// LiDAR reflectance of the two phases (diffuse 0..1; above 1 a retro-reflector).
    pub reflectance: [f32; 2],
}

/// How a material varies over a surface, in metres of surface coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pattern {
    Solid,
    Checker {
        size: f64,
    },
    /// Stripes across surface coordinate u, turned by `angle` (rad).
    Stripes {
        size: f64,
        angle: f64,
    },
    /// Lines of `width` every `size`.
    Grid {
        size: f64,
        width: f64,
    },
    /// Smooth fractal value noise of feature size `size`, blending the two phases.
    Noise {
        size: f64,
        seed: u32,
    },
    /// Bricks of `width` × `height` with `mortar` joints (phase 1 = mortar).
    Bricks {
        width: f64,
        height: f64,
        mortar: f64,
    },
}

impl Material {
    /// The phase blend 0..1 at surface coordinates `uv`.
    pub fn phase(&self, uv: [f64; 2]) -> f32 {
        let [u, v] = uv;
        match self.pattern {
            Pattern::Solid => 0.0,
            Pattern::Checker { size } => {
                let k = (u / size).floor() as i64 + (v / size).floor() as i64;
                (k.rem_euclid(2)) as f32
            }
            Pattern::Stripes { size, angle } => {
                let s = u * angle.cos() + v * angle.sin();
                ((s / size).floor() as i64).rem_euclid(2) as f32
            }
            Pattern::Grid { size, width } => {
                let (a, b) = (u / size, v / size);
                let (fu, fv) = ((a - a.floor()) * size, (b - b.floor()) * size);
                if fu < width || fv < width { 1.0 } else { 0.0 }
            }
            Pattern::Noise { size, seed } => fractal_noise(u / size, v / size, seed),
            Pattern::Bricks { width, height, mortar } => {
                let row = (v / height).floor();
                let shift = if (row as i64).rem_euclid(2) == 1 { 0.5 * width } else { 0.0 };
                let a = (u + shift) / width;
                let fu = (a - a.floor()) * width;
                let fv = v - row * height;
                if fu < mortar || fv < mortar { 1.0 } else { 0.0 }
            }
        }
    }

    /// Colour and reflectance at `uv`.
    pub fn sample(&self, uv: [f64; 2]) -> ([f32; 3], f32) {
        let a = self.phase(uv);
        let [c0, c1] = self.colors;
        let c = [c0[0] + (c1[0] - c0[0]) * a, c0[1] + (c1[1] - c0[1]) * a, c0[2] + (c1[2] - c0[2]) * a];
        let r = self.reflectance[0] + (self.reflectance[1] - self.reflectance[0]) * a;
        (c, r)
    }
}

fn hash2(x: i64, y: i64, seed: u32) -> f32 {
    // A small integer hash (xxhash-like avalanche) to 0..1.
    let mut h = (x as u64).wrapping_mul(0x9E37_79B1_85EB_CA87) ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    h ^= u64::from(seed).wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    (h >> 40) as f32 / (1u64 << 24) as f32
}

fn value_noise(x: f64, y: f64, seed: u32) -> f32 {
    let (xi, yi) = (x.floor(), y.floor());
    let (fx, fy) = ((x - xi) as f32, (y - yi) as f32);
    let (xi, yi) = (xi as i64, yi as i64);
    let s = |t: f32| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (s(fx), s(fy));
    let a = hash2(xi, yi, seed) + (hash2(xi + 1, yi, seed) - hash2(xi, yi, seed)) * sx;
    let b = hash2(xi, yi + 1, seed) + (hash2(xi + 1, yi + 1, seed) - hash2(xi, yi + 1, seed)) * sx;
    a + (b - a) * sy
}

fn fractal_noise(x: f64, y: f64, seed: u32) -> f32 {
    let mut sum = 0.0;
    let mut amp = 0.5;
    let mut f = 1.0;
    for octave in 0..3u32 {
        sum += amp * value_noise(x * f, y * f, seed.wrapping_add(octave * 7919));
        amp *= 0.5;
        f *= 2.03;
    }
    (sum / 0.875).clamp(0.0, 1.0)
}

/// A light of the camera's simple shading model (Lambertian, no shadows).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Light {
    /// `towards`: unit vector from surfaces to the light.
    Directional { towards: Vector3<f64>, intensity: f64 },
    /// Falls off with 1/r², `intensity` at 1 m.
    Point { position: Point3<f64>, intensity: f64 },
}

/// The geometry of one shape.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Infinite plane through `point` with unit `normal`; `u`, `v` span it.
    Plane { point: Point3<f64>, normal: Vector3<f64>, u: Vector3<f64>, v: Vector3<f64> },
    /// Rectangle centred at the pose's origin in its local x-y plane, `half` its half sizes.
    Quad { pose: Isometry3<f64>, half: Vector2<f64> },
    /// Oriented box, `half` its half extents in the local frame.
    Box { pose: Isometry3<f64>, half: Vector3<f64> },
    /// Capped cylinder around the local z axis, centred at the pose's origin.
    Cylinder { pose: Isometry3<f64>, radius: f64, half_height: f64 },
}

/// A shape and its material (an index into [`World::materials`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Primitive {
    pub shape: Shape,
    pub material: usize,
}

/// A loaded, validated world.
#[derive(Debug, Clone, PartialEq)]
pub struct World {
    pub name: String,
    pub description: String,
    pub sky: [f32; 3],
    pub ambient: f32,
    pub lights: Vec<Light>,
    pub materials: Vec<Material>,
    pub primitives: Vec<Primitive>,
    /// Closed loop (x, y) of the scripted walk, in the world frame.
    pub path: Vec<Vector2<f64>>,
    /// Where it was loaded from (`<inline>` for a string).
    pub source: PathBuf,
}

// ------------------------------------------------------------------------------------------------ TOML schema

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct WorldToml {
    world: HeaderToml,
    #[serde(default)]
    light: Vec<LightToml>,
    #[serde(default)]
    material: BTreeMap<String, MaterialToml>,
    #[serde(default)]
    plane: Vec<PlaneToml>,
    #[serde(default)]
    quad: Vec<QuadToml>,
    #[serde(default, rename = "box")]
    boxes: Vec<BoxToml>,
    #[serde(default)]
    wall: Vec<WallToml>,
    #[serde(default)]
    cylinder: Vec<CylinderToml>,
    motion: MotionToml,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct HeaderToml {
    name: String,
    #[serde(default)]
    description: String,
    #[serde(default = "default_sky")]
    sky: [f64; 3],
    #[serde(default = "default_ambient")]
    ambient: f64,
}

fn default_sky() -> [f64; 3] {
    [0.62, 0.72, 0.86]
}
fn default_ambient() -> f64 {
    0.4
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LightToml {
    direction: Option<[f64; 3]>,
    position: Option<[f64; 3]>,
    intensity: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MaterialToml {
    #[serde(default = "default_pattern")]
    pattern: String,
    size: Option<toml::Value>,
    width: Option<f64>,
    mortar: Option<f64>,
    angle: Option<f64>,
    seed: Option<u32>,
    colors: Option<[[f64; 3]; 2]>,
    color: Option<[f64; 3]>,
    reflectance: toml::Value,
}

fn default_pattern() -> String {
    "solid".to_string()
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PlaneToml {
    point: [f64; 3],
    normal: [f64; 3],
    material: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct QuadToml {
    center: [f64; 3],
    size: [f64; 2],
    #[serde(default)]
    rpy: [f64; 3],
    material: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct BoxToml {
    center: [f64; 3],
    size: [f64; 3],
    #[serde(default)]
    rpy: [f64; 3],
    material: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct WallToml {
    from: [f64; 2],
    to: [f64; 2],
    height: f64,
    #[serde(default = "default_thickness")]
    thickness: f64,
    #[serde(default)]
    base: f64,
    material: String,
}

fn default_thickness() -> f64 {
    0.1
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CylinderToml {
    center: [f64; 3],
    radius: f64,
    height: f64,
    #[serde(default)]
    rpy: [f64; 3],
    material: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MotionToml {
    path: Vec<[f64; 2]>,
}

// ------------------------------------------------------------------------------------------------ loading

struct Checker<'a> {
    source: &'a Path,
}

impl Checker<'_> {
    fn err(&self, key: impl Into<String>, reason: impl Into<String>) -> SensorError {
        SensorError::World { path: self.source.to_path_buf(), key: key.into(), reason: reason.into() }
    }

    fn finite(&self, key: &str, v: &[f64]) -> Result<(), SensorError> {
        if v.iter().all(|x| x.is_finite()) { Ok(()) } else { Err(self.err(key, format!("{v:?} is not finite"))) }
    }

    fn positive(&self, key: &str, v: &[f64]) -> Result<(), SensorError> {
        self.finite(key, v)?;
        if v.iter().all(|x| *x > 0.0) { Ok(()) } else { Err(self.err(key, format!("{v:?} must be > 0"))) }
    }

    fn unit01(&self, key: &str, v: &[f64]) -> Result<(), SensorError> {
        self.finite(key, v)?;
        if v.iter().all(|x| (0.0..=1.0).contains(x)) {
            Ok(())
        } else {
            Err(self.err(key, format!("{v:?} must lie in 0..1")))
        }
    }

    fn material(&self, key: &str, name: &str, names: &BTreeMap<String, usize>) -> Result<usize, SensorError> {
        names.get(name).copied().ok_or_else(|| {
            let known: Vec<&str> = names.keys().map(String::as_str).collect();
            self.err(key, format!("unknown material {name:?} (defined: {known:?})"))
        })
    }
}

fn rpy_pose(center: [f64; 3], rpy: [f64; 3]) -> Isometry3<f64> {
    let r = Rotation3::from_euler_angles(rpy[0], rpy[1], rpy[2]);
    Isometry3::from_parts(Translation3::new(center[0], center[1], center[2]), UnitQuaternion::from_rotation_matrix(&r))
}

fn f32x3(c: [f64; 3]) -> [f32; 3] {
    [c[0] as f32, c[1] as f32, c[2] as f32]
}

impl World {
    /// Loads and validates a world file.
    pub fn load(path: &Path) -> Result<World, SensorError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| SensorError::Io { path: path.to_path_buf(), source })?;
        World::from_toml_str(&text, path)
    }

    /// Parses a world from TOML text; `source` is what errors call it.
    pub fn from_toml_str(text: &str, source: &Path) -> Result<World, SensorError> {
        let raw: WorldToml =
            crate::from_toml(text).map_err(|message| SensorError::Toml { path: source.to_path_buf(), message })?;
        let ck = Checker { source };

        ck.unit01("world.sky", &raw.world.sky)?;
        ck.unit01("world.ambient", &[raw.world.ambient])?;

        let mut lights = Vec::new();
        for (i, l) in raw.light.iter().enumerate() {
            let key = format!("light[{i}]");
            ck.finite(&format!("{key}.intensity"), &[l.intensity])?;
            if l.intensity < 0.0 {
                return Err(ck.err(format!("{key}.intensity"), format!("{} must be >= 0", l.intensity)));
            }
            match (l.direction, l.position) {
                (Some(d), None) => {
                    ck.finite(&format!("{key}.direction"), &d)?;
                    let v = Vector3::from(d);
                    if v.norm() < 1e-9 {
                        return Err(ck.err(format!("{key}.direction"), "must not be zero"));
                    }
                    lights.push(Light::Directional { towards: -v.normalize(), intensity: l.intensity });
                }
                (None, Some(p)) => {
                    ck.finite(&format!("{key}.position"), &p)?;
                    lights.push(Light::Point { position: Point3::from(p), intensity: l.intensity });
                }
                _ => return Err(ck.err(key, "needs exactly one of `direction` or `position`")),
            }
        }

        let mut names = BTreeMap::new();
        let mut materials = Vec::new();
        for (name, m) in &raw.material {
            let key = format!("material.{name}");
            let size_scalar = |k: &str| -> Result<f64, SensorError> {
                let v = m
                    .size
                    .as_ref()
                    .and_then(|v| v.as_float().or_else(|| v.as_integer().map(|i| i as f64)))
                    .ok_or_else(|| ck.err(format!("{key}.size"), format!("pattern {k:?} needs a number `size`")))?;
                ck.positive(&format!("{key}.size"), &[v])?;
                Ok(v)
            };
            let pattern = match m.pattern.as_str() {
                "solid" => Pattern::Solid,
                "checker" => Pattern::Checker { size: size_scalar("checker")? },
                "stripes" => Pattern::Stripes { size: size_scalar("stripes")?, angle: m.angle.unwrap_or(0.0) },
                "grid" => {
                    let size = size_scalar("grid")?;
                    let width = m.width.unwrap_or(0.02);
                    ck.positive(&format!("{key}.width"), &[width])?;
                    if width >= size {
                        return Err(ck.err(format!("{key}.width"), format!("{width} must be < size {size}")));
                    }
                    Pattern::Grid { size, width }
                }
                "noise" => {
                    // Different materials get different noise unless a seed is given.
                    let seed =
                        m.seed.unwrap_or_else(|| name.bytes().fold(17u32, |h, b| h.wrapping_mul(31) ^ u32::from(b)));
                    Pattern::Noise { size: size_scalar("noise")?, seed }
                }
                "bricks" => {
                    let arr = m.size.as_ref().and_then(|v| v.as_array()).and_then(|a| {
                        let f: Vec<f64> = a
                            .iter()
                            .filter_map(|x| x.as_float().or_else(|| x.as_integer().map(|i| i as f64)))
                            .collect();
                        (f.len() == 2).then(|| [f[0], f[1]])
                    });
                    let [w, h] =
                        arr.ok_or_else(|| ck.err(format!("{key}.size"), "bricks need size = [width, height]"))?;
                    ck.positive(&format!("{key}.size"), &[w, h])?;
                    let mortar = m.mortar.unwrap_or(0.01);
                    ck.positive(&format!("{key}.mortar"), &[mortar])?;
                    Pattern::Bricks { width: w, height: h, mortar }
                }
                other => {
                    return Err(ck.err(
                        format!("{key}.pattern"),
                        format!("{other:?} is not one of solid, checker, stripes, grid, noise, bricks"),
                    ));
                }
            };
            let colors = match (m.colors, m.color) {
                (Some(c), None) => c,
                (None, Some(c)) => [c, c],
                _ => return Err(ck.err(key.clone(), "needs exactly one of `color` or `colors`")),
            };
            ck.unit01(&format!("{key}.colors"), &[colors[0], colors[1]].concat())?;
            let refl: [f64; 2] = match &m.reflectance {
                toml::Value::Float(f) => [*f, *f],
                toml::Value::Integer(i) => [*i as f64, *i as f64],
                toml::Value::Array(a) if a.len() == 2 => {
                    let f: Vec<f64> =
                        a.iter().filter_map(|x| x.as_float().or_else(|| x.as_integer().map(|i| i as f64))).collect();
                    if f.len() != 2 {
                        return Err(ck.err(format!("{key}.reflectance"), "must be a number or two numbers"));
                    }
                    [f[0], f[1]]
                }
                other => {
                    return Err(
                        ck.err(format!("{key}.reflectance"), format!("{other} must be a number or two numbers"))
                    );
                }
            };
            ck.finite(&format!("{key}.reflectance"), &refl)?;
            if refl.iter().any(|r| !(0.0..=2.0).contains(r)) {
                return Err(ck.err(
                    format!("{key}.reflectance"),
                    format!("{refl:?} must lie in 0..2 (above 1: retro-reflective)"),
                ));
            }
            names.insert(name.clone(), materials.len());
            materials.push(Material {
                name: name.clone(),
                pattern,
                colors: [f32x3(colors[0]), f32x3(colors[1])],
                reflectance: [refl[0] as f32, refl[1] as f32],
            });
        }

        let mut primitives = Vec::new();
        for (i, p) in raw.plane.iter().enumerate() {
            let key = format!("plane[{i}]");
            ck.finite(&format!("{key}.point"), &p.point)?;
            ck.finite(&format!("{key}.normal"), &p.normal)?;
            let n = Vector3::from(p.normal);
            if n.norm() < 1e-9 {
                return Err(ck.err(format!("{key}.normal"), "must not be zero"));
            }
            let n = n.normalize();
            let helper = if n.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
            let u = helper.cross(&n).normalize();
            let v = n.cross(&u);
            let material = ck.material(&format!("{key}.material"), &p.material, &names)?;
            primitives
                .push(Primitive { shape: Shape::Plane { point: Point3::from(p.point), normal: n, u, v }, material });
        }
        for (i, q) in raw.quad.iter().enumerate() {
            let key = format!("quad[{i}]");
            ck.finite(&format!("{key}.center"), &q.center)?;
            ck.positive(&format!("{key}.size"), &q.size)?;
            ck.finite(&format!("{key}.rpy"), &q.rpy)?;
            let material = ck.material(&format!("{key}.material"), &q.material, &names)?;
            let half = Vector2::new(q.size[0], q.size[1]) * 0.5;
            primitives.push(Primitive { shape: Shape::Quad { pose: rpy_pose(q.center, q.rpy), half }, material });
        }
        for (i, b) in raw.boxes.iter().enumerate() {
            let key = format!("box[{i}]");
            ck.finite(&format!("{key}.center"), &b.center)?;
            ck.positive(&format!("{key}.size"), &b.size)?;
            ck.finite(&format!("{key}.rpy"), &b.rpy)?;
            let material = ck.material(&format!("{key}.material"), &b.material, &names)?;
            let half = Vector3::from(b.size) * 0.5;
            primitives.push(Primitive { shape: Shape::Box { pose: rpy_pose(b.center, b.rpy), half }, material });
        }
        for (i, w) in raw.wall.iter().enumerate() {
            let key = format!("wall[{i}]");
            ck.finite(&format!("{key}.from"), &w.from)?;
            ck.finite(&format!("{key}.to"), &w.to)?;
            ck.positive(&format!("{key}.height"), &[w.height])?;
            ck.positive(&format!("{key}.thickness"), &[w.thickness])?;
            ck.finite(&format!("{key}.base"), &[w.base])?;
            let d = Vector2::from(w.to) - Vector2::from(w.from);
            if d.norm() < 1e-6 {
                return Err(ck.err(format!("{key}.to"), "must differ from `from`"));
            }
            let material = ck.material(&format!("{key}.material"), &w.material, &names)?;
            let mid = (Vector2::from(w.to) + Vector2::from(w.from)) * 0.5;
            let pose = rpy_pose([mid.x, mid.y, w.base + 0.5 * w.height], [0.0, 0.0, d.y.atan2(d.x)]);
            let half = Vector3::new(0.5 * d.norm(), 0.5 * w.thickness, 0.5 * w.height);
            primitives.push(Primitive { shape: Shape::Box { pose, half }, material });
        }
        for (i, c) in raw.cylinder.iter().enumerate() {
            let key = format!("cylinder[{i}]");
            ck.finite(&format!("{key}.center"), &c.center)?;
            ck.positive(&format!("{key}.radius"), &[c.radius])?;
            ck.positive(&format!("{key}.height"), &[c.height])?;
            ck.finite(&format!("{key}.rpy"), &c.rpy)?;
            let material = ck.material(&format!("{key}.material"), &c.material, &names)?;
            primitives.push(Primitive {
                shape: Shape::Cylinder {
                    pose: rpy_pose(c.center, c.rpy),
                    radius: c.radius,
                    half_height: 0.5 * c.height,
                },
                material,
            });
        }
        if primitives.is_empty() {
            return Err(ck.err("plane/quad/box/wall/cylinder", "the world has no shapes"));
        }

        let path: Vec<Vector2<f64>> = raw.motion.path.iter().map(|p| Vector2::from(*p)).collect();
        if path.len() < 3 {
            return Err(ck.err("motion.path", format!("{} points: a closed loop needs at least 3", path.len())));
        }
        for (i, p) in path.iter().enumerate() {
            ck.finite(&format!("motion.path[{i}]"), p.as_slice())?;
            let next = path[(i + 1) % path.len()];
            if (next - p).norm() < 0.05 {
                return Err(ck.err(format!("motion.path[{i}]"), "consecutive points closer than 5 cm"));
            }
        }

        Ok(World {
            name: raw.world.name,
            description: raw.world.description,
            sky: f32x3(raw.world.sky),
            ambient: raw.world.ambient as f32,
            lights,
            materials,
            primitives,
            path,
            source: source.to_path_buf(),
        })
    }

    /// The index of material `name`.
    pub fn material_index(&self, name: &str) -> Option<usize> {
        self.materials.iter().position(|m| m.name == name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINI: &str = r#"
        [world]
        name = "mini"
        [material.floor]
        pattern = "checker"
        size = 0.5
        colors = [[0.2, 0.2, 0.2], [0.8, 0.8, 0.8]]
        reflectance = [0.1, 0.6]
        [[plane]]
        point = [0.0, 0.0, 0.0]
        normal = [0.0, 0.0, 1.0]
        material = "floor"
        [[wall]]
        from = [0.0, 0.0]
        to = [4.0, 0.0]
        height = 2.0
        material = "floor"
        [motion]
        path = [[1.0, 1.0], [2.0, 1.0], [2.0, 2.0]]
    "#;

    #[test]
    fn loads_a_minimal_world() {
        let w = World::from_toml_str(MINI, Path::new("mini.toml")).expect("valid");
        assert_eq!(w.primitives.len(), 2);
        let Shape::Box { pose, half } = w.primitives[1].shape else { panic!("wall is a box") };
        assert!((pose.translation.vector - Vector3::new(2.0, 0.0, 1.0)).norm() < 1e-12);
        assert!((half - Vector3::new(2.0, 0.05, 1.0)).norm() < 1e-12);
        let m = &w.materials[0];
        assert_eq!(m.sample([0.1, 0.1]).1, 0.1);
        assert_eq!(m.sample([0.6, 0.1]).1, 0.6);
    }

    #[test]
    fn errors_name_the_key_and_value() {
        let bad = MINI.replace("material = \"floor\"\n        [[wall]]", "material = \"flor\"\n        [[wall]]");
        let e = World::from_toml_str(&bad, Path::new("mini.toml")).expect_err("unknown material").to_string();
        assert!(e.contains("plane[0].material") && e.contains("flor") && e.contains("mini.toml"), "{e}");
        let bad = MINI.replace("size = 0.5", "size = -0.5");
        let e = World::from_toml_str(&bad, Path::new("w")).expect_err("negative").to_string();
        assert!(e.contains("material.floor.size") && e.contains("-0.5"), "{e}");
        let bad = MINI.replace("height = 2.0", "height = 2.0\n        colour = 1");
        let e = World::from_toml_str(&bad, Path::new("w")).expect_err("unknown key").to_string();
        assert!(e.contains("colour"), "{e}");
        let bad = MINI.replace("[2.0, 2.0]]", "]").replace(", [2.0, 1.0]", "");
        let e = World::from_toml_str(&bad, Path::new("w")).expect_err("short path").to_string();
        assert!(e.contains("motion.path"), "{e}");
    }

    #[test]
    fn parse_errors_name_the_source_key_and_line() {
        let line_of = |text: &str, what: &str| text.lines().position(|l| l.contains(what)).expect("present") + 1;
        let bad = MINI.replace("height = 2.0", "height = \"tall\"");
        let e = World::from_toml_str(&bad, Path::new("mini.toml")).expect_err("wrong type").to_string();
        let line = line_of(&bad, "\"tall\"");
        let want = format!(
            "mini.toml: key `wall[0].height`: invalid type: string \"tall\", expected f64 (line {line}, column 18)"
        );
        assert!(e.starts_with(&want), "{e}");
        let bad = MINI.replace("size = 0.5", "size = 0.5\n        sise = 0.5");
        let e = World::from_toml_str(&bad, Path::new("mini.toml")).expect_err("unknown key").to_string();
        assert!(e.starts_with("mini.toml: key `material.floor`: unknown field `sise`, expected one of"), "{e}");
        assert!(e.ends_with(&format!("(line {}, column 9)", line_of(&bad, "sise"))), "{e}");
    }

    #[test]
    fn patterns_alternate_where_they_should() {
        let m = |pattern| Material { name: "m".into(), pattern, colors: [[0.0; 3], [1.0; 3]], reflectance: [0.0, 1.0] };
        let bricks = m(Pattern::Bricks { width: 0.2, height: 0.1, mortar: 0.01 });
        assert_eq!(bricks.phase([0.005, 0.05]), 1.0);
        assert_eq!(bricks.phase([0.05, 0.05]), 0.0);
        assert_eq!(bricks.phase([0.105, 0.15]), 1.0, "odd rows shift by half a brick");
        let noise = m(Pattern::Noise { size: 0.3, seed: 3 });
        let vals: Vec<f32> = (0..200).map(|i| noise.phase([i as f64 * 0.037, 0.5])).collect();
        assert!(vals.iter().all(|v| (0.0..=1.0).contains(v)));
        let spread = vals.iter().cloned().fold(f32::MIN, f32::max) - vals.iter().cloned().fold(f32::MAX, f32::min);
        assert!(spread > 0.3, "noise varies: {spread}");
    }
}
