//! Image metrics: PSNR and SSIM (scikit-image conventions).
