//! The before/after picture's data: the LiDAR edge points projected with the initial and the final extrinsic, each
//! with its residual (pixels to the nearest image edge), over the image darkened with its own edges. Drawing it (axes,
//! colour scale, titles) is the binary's business (`host::plot`): this crate measures and stays free of a plotting
//! library.

use msgs::Image;
use nalgebra::Isometry3;

use crate::edges2d::ImageEdges;
use crate::features::EdgePoint;
use crate::solve::Projector;

/// One LiDAR edge point in the image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Projected {
    /// Pixel coordinates (u right, v down).
    pub uv: [f32; 2],
    /// Distance to the nearest image edge pixel [px] (the edges' chamfer distance map at `uv`).
    pub residual_px: f32,
}

/// How well one extrinsic lays the LiDAR edges on the image's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Score {
    /// Points inside the image.
    pub points: usize,
    pub median_px: f64,
    /// Share of the points within [`Score::NEAR_PX`] of an image edge.
    pub near: f64,
}

impl Score {
    pub const NEAR_PX: f64 = 2.0;

    pub fn of(points: &[Projected]) -> Score {
        let mut r: Vec<f64> = points.iter().map(|p| f64::from(p.residual_px)).collect();
        r.sort_by(f64::total_cmp);
        let median_px = if r.is_empty() { f64::NAN } else { r[r.len() / 2] };
        let near = r.iter().filter(|v| **v <= Self::NEAR_PX).count() as f64 / r.len().max(1) as f64;
        Score { points: r.len(), median_px, near }
    }
}

/// Both extrinsics' projections over one background.
#[derive(Debug, Clone)]
pub struct Overlay {
    /// The image at half brightness with its edge pixels in blue.
    pub background: image::RgbImage,
    pub before: Vec<Projected>,
    pub after: Vec<Projected>,
}

/// The image edges' colour on [`Overlay::background`].
pub const EDGE_RGB: [u8; 3] = [40, 90, 255];

/// Projects `points` with `before` and `after` (`T_camera_lidar`) into the image and measures each against
/// `edges`.
pub fn before_after(
    img: &Image,
    edges: &ImageEdges,
    points: &[EdgePoint],
    proj: &Projector,
    before: &Isometry3<f64>,
    after: &Isometry3<f64>,
) -> Overlay {
    let (w, h) = (img.width, img.height);
    let mut background = image::RgbImage::new(w, h);
    for v in 0..h {
        for u in 0..w {
            let c = img.rgb(u, v).unwrap_or([0; 3]);
            background.put_pixel(u, v, image::Rgb([c[0] / 2, c[1] / 2, c[2] / 2]));
        }
    }
    let ew = edges.map.width;
    for (i, m) in edges.map.mask.iter().enumerate() {
        let (u, v) = ((i % ew) as u32, (i / ew) as u32);
        if *m && u < w && v < h {
            background.put_pixel(u, v, image::Rgb(EDGE_RGB));
        }
    }
    let project = |t: &Isometry3<f64>| -> Vec<Projected> {
        points
            .iter()
            .filter_map(|e| {
                let uv = proj.project(&(t * e.p).coords).filter(|uv| proj.inside(uv, 0.0))?;
                let (u, v) = (uv.x.round() as usize, uv.y.round() as usize);
                let residual_px = *edges.distance.get(v * ew + u)?;
                Some(Projected { uv: [uv.x as f32, uv.y as f32], residual_px })
            })
            .collect()
    };
    Overlay { background, before: project(before), after: project(after) }
}
