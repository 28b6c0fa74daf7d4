//! Edges in images — the camera's and the per-plane virtual intensity images — with one Canny of our own.
//!
//! Why not `imageproc::edges::canny`: it blurs with a fixed σ = 1.4 (the virtual images need their own σ of Eq. 2,
//! and a 1920-px camera image wants a different one than a 640-px one), it has no contour-length filter, it cannot
//! skip pixels outside a plane's footprint, and it gives whole pixels only. The point-to-line residual needs
//! sub-pixel edge positions (a whole-pixel edge is biased by up to 0.5 px), so each edge pixel here is moved along its
//! gradient to the peak of a parabola through the gradient magnitude, and carries its tangent direction.

use crate::CalibError;
use crate::config::ImageConfig;
use crate::io::Gray;

/// Edge pixels of one image.
#[derive(Debug, Clone, Default)]
pub struct EdgeMap {
    pub width: usize,
    pub height: usize,
    /// Sub-pixel positions (u, v), pixel centres at integers.
    pub points: Vec<[f32; 2]>,
    /// Unit tangent of the edge at each point.
    pub tangents: Vec<[f32; 2]>,
    /// Gradient magnitude at each point.
    pub strength: Vec<f32>,
    /// Whole-pixel edge mask after the contour-length filter.
    pub mask: Vec<bool>,
}

/// Separable Gaussian blur with clamped borders. With `weights` (1 inside, 0 outside a footprint) it is the
/// normalised convolution `G∗(I·W) / G∗W`, so a footprint's outline does not bleed into it.
pub fn gaussian_blur(img: &[f32], w: usize, h: usize, sigma: f64, weights: Option<&[f32]>) -> Vec<f32> {
    let r = (3.0 * sigma).ceil().max(1.0) as isize;
    let k: Vec<f32> = (-r..=r).map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32).collect();
    let ks: f32 = k.iter().sum();
    let k: Vec<f32> = k.iter().map(|v| v / ks).collect();
    let pass = |src: &[f32], horizontal: bool| -> Vec<f32> {
        let mut out = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut s = 0f32;
                for (j, kv) in k.iter().enumerate() {
                    let o = j as isize - r;
                    let (xx, yy) = if horizontal {
                        ((x as isize + o).clamp(0, w as isize - 1) as usize, y)
                    } else {
                        (x, (y as isize + o).clamp(0, h as isize - 1) as usize)
                    };
                    s += kv * src[yy * w + xx];
                }
                out[y * w + x] = s;
            }
        }
        out
    };
    match weights {
        None => pass(&pass(img, true), false),
        Some(wt) => {
            let iw: Vec<f32> = img.iter().zip(wt).map(|(a, b)| a * b).collect();
            let num = pass(&pass(&iw, true), false);
            let den = pass(&pass(wt, true), false);
            num.iter().zip(&den).map(|(n, d)| if *d > 1e-3 { n / d } else { 0.0 }).collect()
        }
    }
}

/// Canny on a float image: blur σ, Sobel, non-maximum suppression, hysteresis (`low`, `high` on the Sobel
/// magnitude), contours shorter than `min_contour` dropped, sub-pixel refinement. `valid` marks the pixels that may
/// hold edges (all when `None`).
// The thresholds are Canny's own knobs, kept as plain arguments like OpenCV's `Canny` rather than a one-use struct.
#[allow(clippy::too_many_arguments)]
pub fn canny(
    img: &[f32],
    w: usize,
    h: usize,
    sigma: f64,
    low: f64,
    high: f64,
    min_contour: usize,
    valid: Option<&[bool]>,
) -> EdgeMap {
    let mut out = EdgeMap { width: w, height: h, mask: vec![false; w * h], ..EdgeMap::default() };
    if w < 3 || h < 3 {
        return out;
    }
    let wts: Option<Vec<f32>> = valid.map(|v| v.iter().map(|b| if *b { 1.0 } else { 0.0 }).collect());
    let b = gaussian_blur(img, w, h, sigma, wts.as_deref());
    let mut gx = vec![0f32; w * h];
    let mut gy = vec![0f32; w * h];
    let mut mag = vec![0f32; w * h];
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let p = |dx: isize, dy: isize| b[(y as isize + dy) as usize * w + (x as isize + dx) as usize];
            let sx = p(1, -1) + 2.0 * p(1, 0) + p(1, 1) - p(-1, -1) - 2.0 * p(-1, 0) - p(-1, 1);
            let sy = p(-1, 1) + 2.0 * p(0, 1) + p(1, 1) - p(-1, -1) - 2.0 * p(0, -1) - p(1, -1);
            let i = y * w + x;
            gx[i] = sx;
            gy[i] = sy;
            mag[i] = (sx * sx + sy * sy).sqrt();
        }
    }
    // Non-maximum suppression across the edge (4 sectors).
    let (low, high) = (low as f32, high as f32);
    let mut cand = vec![0u8; w * h]; // 1 weak, 2 strong
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let i = y * w + x;
            let m = mag[i];
            if m < low || valid.is_some_and(|v| !v[i]) {
                continue;
            }
            let (ax, ay) = (gx[i].abs(), gy[i].abs());
            let (o1, o2): (isize, isize) = if ay <= 0.4142 * ax {
                (-1, 1)
            } else if ax <= 0.4142 * ay {
                (-(w as isize), w as isize)
            } else if (gx[i] > 0.0) == (gy[i] > 0.0) {
                (-(w as isize) - 1, w as isize + 1)
            } else {
                (-(w as isize) + 1, w as isize - 1)
            };
            let (m1, m2) = (mag[(i as isize + o1) as usize], mag[(i as isize + o2) as usize]);
            if m > m1 && m >= m2 {
                cand[i] = if m >= high { 2 } else { 1 };
            }
        }
    }
    // Hysteresis from strong pixels through weak ones.
    let mut edge = vec![false; w * h];
    let mut stack = Vec::new();
    for i in 0..w * h {
        if cand[i] == 2 && !edge[i] {
            edge[i] = true;
            stack.push(i);
            while let Some(j) = stack.pop() {
                let (x, y) = ((j % w) as isize, (j / w) as isize);
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let (xx, yy) = (x + dx, y + dy);
                        if xx < 0 || yy < 0 || xx >= w as isize || yy >= h as isize {
                            continue;
                        }
                        let k = yy as usize * w + xx as usize;
                        if cand[k] > 0 && !edge[k] {
                            edge[k] = true;
                            stack.push(k);
                        }
                    }
                }
            }
        }
    }
    // Contour-length filter: 8-connected components shorter than `min_contour` pixels go.
    let mut seen = vec![false; w * h];
    let mut comp = Vec::new();
    for i in 0..w * h {
        if !edge[i] || seen[i] {
            continue;
        }
        comp.clear();
        seen[i] = true;
        stack.push(i);
        while let Some(j) = stack.pop() {
            comp.push(j);
            let (x, y) = ((j % w) as isize, (j / w) as isize);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (xx, yy) = (x + dx, y + dy);
                    if xx < 0 || yy < 0 || xx >= w as isize || yy >= h as isize {
                        continue;
                    }
                    let k = yy as usize * w + xx as usize;
                    if edge[k] && !seen[k] {
                        seen[k] = true;
                        stack.push(k);
                    }
                }
            }
        }
        if comp.len() >= min_contour {
            for &j in &comp {
                out.mask[j] = true;
            }
        }
    }
    // Sub-pixel: the parabola peak of the magnitude along the gradient.
    let bil = |u: f32, v: f32| -> f32 {
        let (x0, y0) = (u.floor(), v.floor());
        let (fx, fy) = (u - x0, v - y0);
        let (x0, y0) = (x0 as isize, y0 as isize);
        let g =
            |x: isize, y: isize| mag[(y.clamp(0, h as isize - 1) as usize) * w + x.clamp(0, w as isize - 1) as usize];
        (g(x0, y0) * (1.0 - fx) + g(x0 + 1, y0) * fx) * (1.0 - fy)
            + (g(x0, y0 + 1) * (1.0 - fx) + g(x0 + 1, y0 + 1) * fx) * fy
    };
    for i in 0..w * h {
        if !out.mask[i] {
            continue;
        }
        let (x, y) = ((i % w) as f32, (i / w) as f32);
        let m = mag[i];
        let (nx, ny) = (gx[i] / m, gy[i] / m);
        let (mm, mp) = (bil(x - nx, y - ny), bil(x + nx, y + ny));
        let den = mm - 2.0 * m + mp;
        let s = if den < -1e-6 { (0.5 * (mm - mp) / den).clamp(-0.5, 0.5) } else { 0.0 };
        out.points.push([x + s * nx, y + s * ny]);
        out.tangents.push([-ny, nx]);
        out.strength.push(m);
    }
    out
}

/// The camera image's edges, ready for matching: sub-pixel points and tangents, and a distance map (pixels to the
/// nearest edge pixel, 3-4 chamfer) for the rotation search, and the grey image itself (the dense mode scores
/// against its gradients, [`crate::dense`]).
#[derive(Debug, Clone)]
pub struct ImageEdges {
    pub map: EdgeMap,
    pub distance: Vec<f32>,
    pub gray: Gray,
}

/// Edges of a grey image; an error when the image has too few to calibrate against.
pub fn detect_image_edges(gray: &Gray, cfg: &ImageConfig) -> Result<ImageEdges, CalibError> {
    let img: Vec<f32> = gray.data.iter().map(|v| f32::from(*v)).collect();
    let map =
        canny(&img, gray.width, gray.height, cfg.sigma_px, cfg.canny_low, cfg.canny_high, cfg.min_contour_px, None);
    let min_edges = 50;
    if map.points.len() < min_edges {
        return Err(CalibError::NoImageEdges {
            reason: format!(
                "{} edge pixels in the {}×{} image (need ≥ {min_edges}; Canny {}/{} on σ {} px): a blank or blurred image?",
                map.points.len(),
                gray.width,
                gray.height,
                cfg.canny_low,
                cfg.canny_high,
                cfg.sigma_px
            ),
        });
    }
    let distance = chamfer(&map.mask, gray.width, gray.height);
    Ok(ImageEdges { map, distance, gray: gray.clone() })
}

/// 3-4 chamfer distance transform (pixels) to the nearest `true`.
pub fn chamfer(mask: &[bool], w: usize, h: usize) -> Vec<f32> {
    let inf = 1e9f32;
    let mut d: Vec<f32> = mask.iter().map(|m| if *m { 0.0 } else { inf }).collect();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let mut v = d[i];
            if x > 0 {
                v = v.min(d[i - 1] + 3.0);
            }
            if y > 0 {
                v = v.min(d[i - w] + 3.0);
                if x > 0 {
                    v = v.min(d[i - w - 1] + 4.0);
                }
                if x + 1 < w {
                    v = v.min(d[i - w + 1] + 4.0);
                }
            }
            d[i] = v;
        }
    }
    for y in (0..h).rev() {
        for x in (0..w).rev() {
            let i = y * w + x;
            let mut v = d[i];
            if x + 1 < w {
                v = v.min(d[i + 1] + 3.0);
            }
            if y + 1 < h {
                v = v.min(d[i + w] + 3.0);
                if x + 1 < w {
                    v = v.min(d[i + w + 1] + 4.0);
                }
                if x > 0 {
                    v = v.min(d[i + w - 1] + 4.0);
                }
            }
            d[i] = v;
        }
    }
    d.iter().map(|v| v / 3.0).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_slanted_step_gives_subpixel_edges_on_the_line() {
        // An anti-aliased step along the line x = 40 + 0.2 y.
        let (w, h) = (100, 80);
        let mut img = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let d = x as f32 - (40.0 + 0.2 * y as f32);
                img[y * w + x] = 200.0 * (d + 0.5).clamp(0.0, 1.0) + 20.0;
            }
        }
        let e = canny(&img, w, h, 1.0, 20.0, 50.0, 10, None);
        assert!(e.points.len() > 60, "{}", e.points.len());
        let n = nalgebra::Vector2::new(1.0f32, -0.2).normalize();
        let mut worst = 0f32;
        for p in &e.points {
            if p[1] > 3.0 && p[1] < h as f32 - 4.0 {
                let d = (p[0] - 40.0 - 0.2 * p[1]) * n.x / 1.0;
                worst = worst.max(d.abs());
            }
        }
        assert!(worst < 0.15, "worst distance from the true line {worst} px");
        // A blank image has no edges; a short blob is filtered out.
        assert!(canny(&vec![100.0; w * h], w, h, 1.0, 20.0, 50.0, 10, None).points.is_empty());
        let mut dot = vec![0f32; w * h];
        dot[40 * w + 50] = 255.0;
        assert!(canny(&dot, w, h, 1.0, 20.0, 50.0, 30, None).points.is_empty());
    }
}
