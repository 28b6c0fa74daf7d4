//! Evaluation: trajectory error (ATE, RPE, TUM files) and image quality (PSNR, SSIM).

pub mod image;
pub mod traj;
