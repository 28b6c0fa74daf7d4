//! Image metrics: PSNR and SSIM as papers report them, i.e. as scikit-image computes
//! `structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1,
//! channel_axis=-1)`: an 11-tap Gaussian window (σ 1.5, truncated at 3.5σ), `reflect` padding (scipy's: the edge
//! pixel repeated, d c b a | a b c d), K1 = 0.01, K2 = 0.03, population covariances, the mean of the SSIM map over
//! the image less a 5-pixel border, averaged over channels. (The training-style SSIM of the mapping loss — zero
//! padding, every pixel — lives in `gs::loss` and gives different numbers.)
//!
//! LPIPS is not provided: it needs trained network weights (AlexNet/VGG) that cannot be fetched here.

/// The normalised 1-D Gaussian window of scipy's `gaussian_filter1d` (radius `int(truncate·σ + 0.5)`).
pub fn gaussian_window(sigma: f64, truncate: f64) -> Vec<f64> {
    let r = (truncate * sigma + 0.5) as i64;
    let w: Vec<f64> = (-r..=r).map(|x| (-0.5 * (x * x) as f64 / (sigma * sigma)).exp()).collect();
    let s: f64 = w.iter().sum();
    w.into_iter().map(|v| v / s).collect()
}

/// Border handling of a filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Padding {
    /// scipy `reflect` (half-sample symmetric).
    Reflect,
    /// Zeros outside (a "same" convolution with zero padding).
    Zero,
}

fn index(i: i64, n: i64, pad: Padding) -> Option<usize> {
    if (0..n).contains(&i) {
        return Some(i as usize);
    }
    match pad {
        Padding::Zero => None,
        Padding::Reflect => {
            // Half-sample symmetric, repeated for windows wider than the image.
            let period = 2 * n;
            let mut k = i.rem_euclid(period);
            if k >= n {
                k = period - 1 - k;
            }
            Some(k as usize)
        }
    }
}

/// Separable filtering of a `w`×`h` single-channel image with the symmetric window `k`.
pub fn filter2(img: &[f64], w: usize, h: usize, k: &[f64], pad: Padding) -> Vec<f64> {
    let r = (k.len() / 2) as i64;
    let mut tmp = vec![0f64; w * h];
    for v in 0..h {
        for u in 0..w {
            let mut s = 0.0;
            for (j, kv) in k.iter().enumerate() {
                if let Some(x) = index(u as i64 + j as i64 - r, w as i64, pad) {
                    s += kv * img[v * w + x];
                }
            }
            tmp[v * w + u] = s;
        }
    }
    let mut out = vec![0f64; w * h];
    for v in 0..h {
        for u in 0..w {
            let mut s = 0.0;
            for (j, kv) in k.iter().enumerate() {
                if let Some(y) = index(v as i64 + j as i64 - r, h as i64, pad) {
                    s += kv * tmp[y * w + u];
                }
            }
            out[v * w + u] = s;
        }
    }
    out
}

/// Peak signal-to-noise ratio in dB of two images with values in [0, 1] (any layout, same length); infinite for
/// identical images.
pub fn psnr(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "PSNR of images of different sizes");
    let mse: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>() / a.len().max(1) as f64;
    if mse == 0.0 { f64::INFINITY } else { -10.0 * mse.log10() }
}

/// SSIM of two `w`×`h` images with `channels` interleaved channels and values in [0, 1], as scikit-image computes it
/// (see the module text). Images smaller than the 11-pixel window give `None`.
pub fn ssim(a: &[f32], b: &[f32], w: usize, h: usize, channels: usize) -> Option<f64> {
    assert_eq!(a.len(), w * h * channels);
    assert_eq!(b.len(), w * h * channels);
    let k = gaussian_window(1.5, 3.5);
    let pad = k.len() / 2;
    if w < k.len() || h < k.len() {
        return None;
    }
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let mut total = 0.0;
    for c in 0..channels {
        let x: Vec<f64> = (0..w * h).map(|i| a[i * channels + c] as f64).collect();
        let y: Vec<f64> = (0..w * h).map(|i| b[i * channels + c] as f64).collect();
        let f = |v: &[f64]| filter2(v, w, h, &k, Padding::Reflect);
        let ux = f(&x);
        let uy = f(&y);
        let uxx = f(&x.iter().map(|v| v * v).collect::<Vec<_>>());
        let uyy = f(&y.iter().map(|v| v * v).collect::<Vec<_>>());
        let uxy = f(&x.iter().zip(&y).map(|(p, q)| p * q).collect::<Vec<_>>());
        let (mut s, mut n) = (0.0, 0usize);
        for v in pad..h - pad {
            for u in pad..w - pad {
                let i = v * w + u;
                let vx = uxx[i] - ux[i] * ux[i];
                let vy = uyy[i] - uy[i] * uy[i];
                let vxy = uxy[i] - ux[i] * uy[i];
                let num = (2.0 * ux[i] * uy[i] + c1) * (2.0 * vxy + c2);
                let den = (ux[i] * ux[i] + uy[i] * uy[i] + c1) * (vx + vy + c2);
                s += num / den;
                n += 1;
            }
        }
        total += s / n as f64;
    }
    Some(total / channels as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_matches_scipy() {
        let k = gaussian_window(1.5, 3.5);
        assert_eq!(k.len(), 11);
        assert!((k.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        // scipy.ndimage._filters._gaussian_kernel1d(1.5, 0, 5)[5]
        assert!((k[5] - 0.266_011_7).abs() < 1e-6, "{}", k[5]);
    }

    #[test]
    fn identical_images_score_one_and_noise_lowers_it() {
        let (w, h) = (24, 20);
        let a: Vec<f32> = (0..w * h * 3).map(|i| ((i * 37) % 101) as f32 / 100.0).collect();
        assert!((ssim(&a, &a, w, h, 3).expect("big enough") - 1.0).abs() < 1e-12);
        assert_eq!(psnr(&a, &a), f64::INFINITY);
        let b: Vec<f32> = a.iter().enumerate().map(|(i, v)| v + if i % 2 == 0 { 0.1 } else { -0.1 }).collect();
        assert!(ssim(&a, &b, w, h, 3).expect("big enough") < 0.99);
        assert!((psnr(&a, &b) - 20.0).abs() < 1e-4);
        assert!(ssim(&a[..30], &b[..30], 5, 2, 3).is_none());
    }

    #[test]
    fn reflect_padding_is_half_sample_symmetric() {
        assert_eq!(index(-1, 5, Padding::Reflect), Some(0));
        assert_eq!(index(-2, 5, Padding::Reflect), Some(1));
        assert_eq!(index(5, 5, Padding::Reflect), Some(4));
        assert_eq!(index(6, 5, Padding::Reflect), Some(3));
        assert_eq!(index(-1, 5, Padding::Zero), None);
    }
}
