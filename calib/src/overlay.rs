//! The before/after picture: LiDAR edge points projected with the initial (red) and the final (green) extrinsic over
//! the image (darkened, with its own edges in blue).

use msgs::Image;
use nalgebra::Isometry3;

use crate::edges2d::ImageEdges;
use crate::features::EdgePoint;
use crate::solve::Projector;

/// An RGB picture twice the image's width: left = before, right = after.
pub fn before_after(
    img: &Image,
    edges: Option<&ImageEdges>,
    points: &[EdgePoint],
    proj: &Projector,
    before: &Isometry3<f64>,
    after: &Isometry3<f64>,
) -> image::RgbImage {
    let (w, h) = (img.width, img.height);
    let mut out = image::RgbImage::new(2 * w, h);
    for v in 0..h {
        for u in 0..w {
            let c = img.rgb(u, v).unwrap_or([0; 3]);
            let px = image::Rgb([c[0] / 2, c[1] / 2, c[2] / 2]);
            out.put_pixel(u, v, px);
            out.put_pixel(u + w, v, px);
        }
    }
    if let Some(e) = edges {
        for (i, m) in e.map.mask.iter().enumerate() {
            if *m {
                let (u, v) = ((i % w as usize) as u32, (i / w as usize) as u32);
                out.put_pixel(u, v, image::Rgb([40, 90, 255]));
                out.put_pixel(u + w, v, image::Rgb([40, 90, 255]));
            }
        }
    }
    for (t, off, col) in [(before, 0u32, [255u8, 40, 40]), (after, w, [40, 255, 40])] {
        for e in points {
            if let Some(uv) = proj.project(&(t * e.p).coords)
                && proj.inside(&uv, 0.0)
            {
                out.put_pixel(uv.x.round() as u32 + off, uv.y.round() as u32, image::Rgb(col));
            }
        }
    }
    out
}
