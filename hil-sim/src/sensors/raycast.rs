//! Ray casting against a [`World`]: exact ray–shape intersection (planes, rectangles, oriented boxes, capped
//! cylinders) behind a bounding-volume hierarchy. Shared by the LiDAR and the camera, so both see the same world.

use nalgebra::{Matrix3, Point3, Vector3};

use super::world::{Shape, World};

/// Where a ray met the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance along the (unit) ray.
    pub t: f64,
    pub point: Point3<f64>,
    /// Unit surface normal, turned to face the ray's origin.
    pub normal: Vector3<f64>,
    /// Surface coordinates (metres) for the material pattern.
    pub uv: [f64; 2],
    pub material: usize,
    /// Index into [`World::primitives`].
    pub primitive: usize,
}

#[derive(Debug, Clone, Copy)]
enum Prim {
    Plane {
        point: Point3<f64>,
        normal: Vector3<f64>,
        u: Vector3<f64>,
        v: Vector3<f64>,
    },
    /// `rt` = rotation world→local (transpose of the pose rotation), `r` local→world.
    Quad {
        c: Vector3<f64>,
        r: Matrix3<f64>,
        rt: Matrix3<f64>,
        half: [f64; 2],
    },
    /// `aligned`: the box is not rotated (walls, tables): the ray needs no transform.
    Box {
        c: Vector3<f64>,
        r: Matrix3<f64>,
        rt: Matrix3<f64>,
        half: [f64; 3],
        aligned: bool,
    },
    Cylinder {
        c: Vector3<f64>,
        r: Matrix3<f64>,
        rt: Matrix3<f64>,
        radius: f64,
        half_h: f64,
    },
}

#[derive(Debug, Clone, Copy)]
struct Aabb {
    min: [f64; 3],
    max: [f64; 3],
}

impl Aabb {
    fn empty() -> Aabb {
        Aabb { min: [f64::INFINITY; 3], max: [f64::NEG_INFINITY; 3] }
    }
    fn grow(&mut self, o: &Aabb) {
        for i in 0..3 {
            self.min[i] = self.min[i].min(o.min[i]);
            self.max[i] = self.max[i].max(o.max[i]);
        }
    }
    fn area(&self) -> f64 {
        let d = [self.max[0] - self.min[0], self.max[1] - self.min[1], self.max[2] - self.min[2]];
        2.0 * (d[0] * d[1] + d[1] * d[2] + d[2] * d[0])
    }
    fn centre(&self, i: usize) -> f64 {
        0.5 * (self.min[i] + self.max[i])
    }
    /// Entry distance of the ray into the box if below `t_max`.
    #[inline]
    fn enter(&self, o: &[f64; 3], inv: &[f64; 3], t_max: f64) -> Option<f64> {
        let mut t0 = 0.0f64;
        let mut t1 = t_max;
        for i in 0..3 {
            let a = (self.min[i] - o[i]) * inv[i];
            let b = (self.max[i] - o[i]) * inv[i];
            let (lo, hi) = if a < b { (a, b) } else { (b, a) };
            // NaN (0 * inf on a slab face) compares false and leaves the bounds unchanged.
            if lo > t0 {
                t0 = lo;
            }
            if hi < t1 {
                t1 = hi;
            }
            if t0 > t1 {
                return None;
            }
        }
        Some(t0)
    }
}

#[derive(Debug, Clone, Copy)]
struct Node {
    bounds: Aabb,
    /// Leaf: first index into `order`; inner: index of the left child (right = left + 1).
    start: u32,
    /// Leaf: number of primitives; 0 for an inner node.
    count: u32,
}

/// A world prepared for ray casting.
#[derive(Debug, Clone)]
pub struct Scene {
    prims: Vec<(Prim, usize)>,
    /// Unbounded primitives (planes), tested for every ray.
    unbounded: Vec<u32>,
    order: Vec<u32>,
    nodes: Vec<Node>,
}

const MAX_DEPTH: usize = 48;

/// Rays start this far out from their origin, so a surface point does not hit itself.
const T_MIN: f64 = 1e-6;

impl Scene {
    pub fn new(world: &World) -> Scene {
        let mut prims = Vec::with_capacity(world.primitives.len());
        let mut unbounded = Vec::new();
        let mut boxes = Vec::new();
        for (i, p) in world.primitives.iter().enumerate() {
            let prim = match p.shape {
                Shape::Plane { point, normal, u, v } => Prim::Plane { point, normal, u, v },
                Shape::Quad { pose, half } => {
                    let r = *pose.rotation.to_rotation_matrix().matrix();
                    Prim::Quad { c: pose.translation.vector, r, rt: r.transpose(), half: [half.x, half.y] }
                }
                Shape::Box { pose, half } => {
                    let r = *pose.rotation.to_rotation_matrix().matrix();
                    Prim::Box {
                        c: pose.translation.vector,
                        r,
                        rt: r.transpose(),
                        half: [half.x, half.y, half.z],
                        aligned: (r - Matrix3::identity()).abs().max() < 1e-15,
                    }
                }
                Shape::Cylinder { pose, radius, half_height } => {
                    let r = *pose.rotation.to_rotation_matrix().matrix();
                    Prim::Cylinder { c: pose.translation.vector, r, rt: r.transpose(), radius, half_h: half_height }
                }
            };
            match bounds(&prim) {
                Some(b) => boxes.push((i as u32, b)),
                None => unbounded.push(i as u32),
            }
            prims.push((prim, p.material));
        }
        let mut scene = Scene { prims, unbounded, order: Vec::new(), nodes: Vec::new() };
        if !boxes.is_empty() {
            scene.nodes.push(Node { bounds: Aabb::empty(), start: 0, count: 0 });
            scene.build(0, &mut boxes, 0);
        }
        scene
    }

    /// Splits by the surface-area heuristic (full sweep over each axis; worlds have at most a few thousand shapes),
    /// so large shapes such as walls end up near the root instead of widening every node.
    fn build(&mut self, node: usize, items: &mut [(u32, Aabb)], depth: usize) {
        let mut b = Aabb::empty();
        for (_, a) in items.iter() {
            b.grow(a);
        }
        self.nodes[node].bounds = b;
        let n = items.len();
        // Relative costs of one node visit and one primitive test.
        const TRAVERSAL: f64 = 1.0;
        const INTERSECT: f64 = 1.5;
        let mut best: Option<(f64, usize, usize)> = None; // (cost, axis, split)
        // The traversal stack holds 64 entries: depth stays well below.
        if n > 2 && depth < MAX_DEPTH {
            let parent_area = b.area().max(1e-12);
            for axis in 0..3 {
                items.sort_by(|p, q| p.1.centre(axis).total_cmp(&q.1.centre(axis)));
                let mut right_area = vec![0.0; n];
                let mut acc = Aabb::empty();
                for i in (1..n).rev() {
                    acc.grow(&items[i].1);
                    right_area[i] = acc.area();
                }
                let mut left = Aabb::empty();
                for i in 1..n {
                    left.grow(&items[i - 1].1);
                    let cost =
                        TRAVERSAL + INTERSECT * (left.area() * i as f64 + right_area[i] * (n - i) as f64) / parent_area;
                    if best.is_none_or(|(c, _, _)| cost < c) {
                        best = Some((cost, axis, i));
                    }
                }
            }
        }
        let Some((_, axis, split)) = best.filter(|(c, _, _)| *c < INTERSECT * n as f64) else {
            self.nodes[node].start = self.order.len() as u32;
            self.nodes[node].count = n as u32;
            self.order.extend(items.iter().map(|(i, _)| *i));
            return;
        };
        items.sort_by(|p, q| p.1.centre(axis).total_cmp(&q.1.centre(axis)));
        let left = self.nodes.len();
        self.nodes.push(Node { bounds: Aabb::empty(), start: 0, count: 0 });
        self.nodes.push(Node { bounds: Aabb::empty(), start: 0, count: 0 });
        self.nodes[node].start = left as u32;
        let (l, r) = items.split_at_mut(split);
        self.build(left, l, depth + 1);
        self.build(left + 1, r, depth + 1);
    }

    /// The nearest hit of the ray `origin + t·dir` (`dir` a unit vector) with `T_MIN < t < t_max`.
    pub fn cast(&self, origin: &Point3<f64>, dir: &Vector3<f64>, t_max: f64) -> Option<Hit> {
        let mut best: Option<(f64, u32)> = None;
        let mut t_best = t_max;
        for &i in &self.unbounded {
            if let Some(t) = intersect_t(&self.prims[i as usize].0, origin, dir, t_best) {
                t_best = t;
                best = Some((t, i));
            }
        }
        if !self.nodes.is_empty() {
            let o = [origin.x, origin.y, origin.z];
            let inv = [1.0 / dir.x, 1.0 / dir.y, 1.0 / dir.z];
            let mut stack = [0u32; 64];
            let mut sp = 0usize;
            if self.nodes[0].bounds.enter(&o, &inv, t_best).is_some() {
                stack[0] = 0;
                sp = 1;
            }
            while sp > 0 {
                sp -= 1;
                let node = self.nodes[stack[sp] as usize];
                if node.count > 0 {
                    for k in node.start..node.start + node.count {
                        let i = self.order[k as usize];
                        if let Some(t) = intersect_t(&self.prims[i as usize].0, origin, dir, t_best) {
                            t_best = t;
                            best = Some((t, i));
                        }
                    }
                    continue;
                }
                let (l, r) = (node.start as usize, node.start as usize + 1);
                let tl = self.nodes[l].bounds.enter(&o, &inv, t_best);
                let tr = self.nodes[r].bounds.enter(&o, &inv, t_best);
                // Push the farther child first so the nearer is visited first.
                match (tl, tr) {
                    (Some(a), Some(b)) => {
                        let (near, far) = if a <= b { (l, r) } else { (r, l) };
                        if sp + 2 <= stack.len() {
                            stack[sp] = far as u32;
                            stack[sp + 1] = near as u32;
                            sp += 2;
                        }
                    }
                    (Some(_), None) => {
                        stack[sp] = l as u32;
                        sp += 1;
                    }
                    (None, Some(_)) => {
                        stack[sp] = r as u32;
                        sp += 1;
                    }
                    (None, None) => {}
                }
            }
        }
        let (t, i) = best?;
        let (prim, material) = &self.prims[i as usize];
        let point = origin + dir * t;
        let (normal, uv) = surface(prim, &point);
        let normal = if normal.dot(dir) > 0.0 { -normal } else { normal };
        Some(Hit { t, point, normal, uv, material: *material, primitive: i as usize })
    }
}

fn bounds(p: &Prim) -> Option<Aabb> {
    let obb = |c: &Vector3<f64>, r: &Matrix3<f64>, h: [f64; 3]| {
        let mut min = [0.0; 3];
        let mut max = [0.0; 3];
        for i in 0..3 {
            let e = r[(i, 0)].abs() * h[0] + r[(i, 1)].abs() * h[1] + r[(i, 2)].abs() * h[2];
            min[i] = c[i] - e - 1e-9;
            max[i] = c[i] + e + 1e-9;
        }
        Aabb { min, max }
    };
    match p {
        Prim::Plane { .. } => None,
        Prim::Quad { c, r, half, .. } => Some(obb(c, r, [half[0], half[1], 0.0])),
        Prim::Box { c, r, half, .. } => Some(obb(c, r, *half)),
        Prim::Cylinder { c, r, radius, half_h, .. } => Some(obb(c, r, [*radius, *radius, *half_h])),
    }
}

/// Distance to the primitive along the ray if in `(T_MIN, t_max)`.
#[inline]
fn intersect_t(p: &Prim, o: &Point3<f64>, d: &Vector3<f64>, t_max: f64) -> Option<f64> {
    match p {
        Prim::Plane { point, normal, .. } => {
            let den = normal.dot(d);
            if den.abs() < 1e-12 {
                return None;
            }
            let t = (point - o).dot(normal) / den;
            (t > T_MIN && t < t_max).then_some(t)
        }
        Prim::Quad { c, rt, half, .. } => {
            let lo = rt * (o.coords - c);
            let ld = rt * d;
            if ld.z.abs() < 1e-12 {
                return None;
            }
            let t = -lo.z / ld.z;
            if !(t > T_MIN && t < t_max) {
                return None;
            }
            let x = lo.x + t * ld.x;
            let y = lo.y + t * ld.y;
            (x.abs() <= half[0] && y.abs() <= half[1]).then_some(t)
        }
        Prim::Box { c, rt, half, aligned, .. } => {
            let (lo, ld) = if *aligned { (o.coords - c, *d) } else { (rt * (o.coords - c), rt * d) };
            let mut t0 = f64::NEG_INFINITY;
            let mut t1 = f64::INFINITY;
            for i in 0..3 {
                if ld[i].abs() < 1e-15 {
                    if lo[i].abs() > half[i] {
                        return None;
                    }
                    continue;
                }
                let inv = 1.0 / ld[i];
                let a = (-half[i] - lo[i]) * inv;
                let b = (half[i] - lo[i]) * inv;
                let (lo_t, hi_t) = if a < b { (a, b) } else { (b, a) };
                t0 = t0.max(lo_t);
                t1 = t1.min(hi_t);
                if t0 > t1 {
                    return None;
                }
            }
            let t = if t0 > T_MIN { t0 } else { t1 };
            (t > T_MIN && t < t_max).then_some(t)
        }
        Prim::Cylinder { c, rt, radius, half_h, .. } => {
            let lo = rt * (o.coords - c);
            let ld = rt * d;
            let mut best = f64::INFINITY;
            let a = ld.x * ld.x + ld.y * ld.y;
            if a > 1e-15 {
                let b = 2.0 * (lo.x * ld.x + lo.y * ld.y);
                let cc = lo.x * lo.x + lo.y * lo.y - radius * radius;
                let disc = b * b - 4.0 * a * cc;
                if disc >= 0.0 {
                    let s = disc.sqrt();
                    for t in [(-b - s) / (2.0 * a), (-b + s) / (2.0 * a)] {
                        if t > T_MIN && t < best && (lo.z + t * ld.z).abs() <= *half_h {
                            best = t;
                        }
                    }
                }
            }
            if ld.z.abs() > 1e-15 {
                for zc in [-half_h, *half_h] {
                    let t = (zc - lo.z) / ld.z;
                    if t > T_MIN && t < best {
                        let x = lo.x + t * ld.x;
                        let y = lo.y + t * ld.y;
                        if x * x + y * y <= radius * radius {
                            best = t;
                        }
                    }
                }
            }
            (best < t_max).then_some(best)
        }
    }
}

/// Normal (not yet turned to the ray) and surface coordinates at a point on the primitive.
fn surface(p: &Prim, x: &Point3<f64>) -> (Vector3<f64>, [f64; 2]) {
    match p {
        Prim::Plane { point, normal, u, v } => {
            let d = x - point;
            (*normal, [d.dot(u), d.dot(v)])
        }
        Prim::Quad { c, r, rt, half } => {
            let l = rt * (x.coords - c);
            (r.column(2).into_owned(), [l.x + half[0], l.y + half[1]])
        }
        Prim::Box { c, r, rt, half, .. } => {
            let l = rt * (x.coords - c);
            // The face is the axis where the point is closest to the box's surface, relative to its size.
            let axis = (0..3).min_by(|&a, &b| (half[a] - l[a].abs()).total_cmp(&(half[b] - l[b].abs()))).unwrap_or(0);
            let s = if l[axis] >= 0.0 { 1.0 } else { -1.0 };
            let n = r.column(axis).into_owned() * s;
            let (ua, va) = match axis {
                0 => (1, 2),
                1 => (0, 2),
                _ => (0, 1),
            };
            (n, [l[ua] + half[ua], l[va] + half[va]])
        }
        Prim::Cylinder { c, r, rt, radius, half_h } => {
            let l = rt * (x.coords - c);
            if (l.z.abs() - half_h).abs() < 1e-7 && l.x * l.x + l.y * l.y < radius * radius * (1.0 - 1e-9) {
                let s = if l.z > 0.0 { 1.0 } else { -1.0 };
                (r.column(2).into_owned() * s, [l.x + radius, l.y + radius])
            } else {
                let n = r * Vector3::new(l.x, l.y, 0.0).normalize();
                (n, [l.y.atan2(l.x) * radius, l.z + half_h])
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn world() -> World {
        World::from_toml_str(
            r#"
            [world]
            name = "t"
            [material.m]
            color = [0.5, 0.5, 0.5]
            reflectance = 0.5
            [[plane]]
            point = [0.0, 0.0, 0.0]
            normal = [0.0, 0.0, 1.0]
            material = "m"
            [[box]]
            center = [5.0, 0.0, 1.0]
            size = [1.0, 2.0, 2.0]
            rpy = [0.0, 0.0, 0.7853981633974483]
            material = "m"
            [[cylinder]]
            center = [0.0, 5.0, 1.0]
            radius = 0.5
            height = 2.0
            material = "m"
            [[quad]]
            center = [-3.0, 0.0, 1.0]
            size = [1.0, 1.0]
            rpy = [0.0, 1.5707963267948966, 0.0]
            material = "m"
            [motion]
            path = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]
            "#,
            Path::new("t"),
        )
        .expect("valid")
    }

    #[test]
    fn hits_each_shape_where_geometry_says() {
        let s = Scene::new(&world());
        let o = Point3::new(0.0, 0.0, 1.0);
        // Box turned 45°: its near face along x at distance 5 - (0.5·cos45 + 1·sin45)·… — check via the corner.
        let h = s.cast(&o, &Vector3::x(), 100.0).expect("box");
        let half_diag = (0.5f64.powi(2) + 1.0f64.powi(2)).sqrt();
        assert!(h.t > 5.0 - half_diag - 1e-9 && h.t < 5.0, "{}", h.t);
        assert!(h.normal.x < 0.0);
        let h = s.cast(&o, &Vector3::y(), 100.0).expect("cylinder");
        assert!((h.t - 4.5).abs() < 1e-9, "{}", h.t);
        assert!((h.normal - -Vector3::y()).norm() < 1e-9);
        let h = s.cast(&o, &-Vector3::x(), 100.0).expect("quad");
        assert!((h.t - 3.0).abs() < 1e-9);
        let h = s.cast(&o, &-Vector3::z(), 100.0).expect("floor");
        assert!((h.t - 1.0).abs() < 1e-12 && (h.normal - Vector3::z()).norm() < 1e-12);
        assert!(s.cast(&o, &Vector3::z(), 100.0).is_none(), "sky");
        assert!(s.cast(&o, &Vector3::x(), 3.0).is_none(), "beyond t_max");
        // Cylinder cap from above.
        let h = s.cast(&Point3::new(0.0, 5.0, 3.0), &-Vector3::z(), 100.0).expect("cap");
        assert!((h.t - 1.0).abs() < 1e-9 && (h.normal - Vector3::z()).norm() < 1e-9);
    }

    #[test]
    fn bvh_agrees_with_brute_force() {
        // Many boxes: compare the BVH's nearest hit with testing every primitive.
        let mut text =
            String::from("[world]\nname = \"grid\"\n[material.m]\ncolor = [0.5, 0.5, 0.5]\nreflectance = 0.5\n");
        for i in 0..12 {
            for j in 0..12 {
                text.push_str(&format!(
                    "[[box]]\ncenter = [{}, {}, {}]\nsize = [0.3, 0.4, {}]\nrpy = [0.0, 0.0, {}]\nmaterial = \"m\"\n",
                    i as f64 - 6.0,
                    j as f64 - 6.0,
                    0.5 + 0.1 * ((i * j) % 5) as f64,
                    0.5 + 0.2 * (i % 3) as f64,
                    0.1 * j as f64
                ));
            }
        }
        text.push_str("[motion]\npath = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]\n");
        let w = World::from_toml_str(&text, Path::new("grid")).expect("valid");
        let s = Scene::new(&w);
        let o = Point3::new(0.13, 0.07, 0.6);
        for k in 0..2000 {
            let a = k as f64 * 0.0031;
            let e = (k % 37) as f64 * 0.02 - 0.3;
            let d = Vector3::new(a.cos() * e.cos(), a.sin() * e.cos(), e.sin());
            let fast = s.cast(&o, &d, 100.0).map(|h| h.t);
            let brute = s.prims.iter().filter_map(|(p, _)| intersect_t(p, &o, &d, 100.0)).min_by(|a, b| a.total_cmp(b));
            assert_eq!(fast, brute, "ray {k}");
        }
    }
}
