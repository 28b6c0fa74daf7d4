//! Evaluation: trajectory error (ATE, RPE, TUM files), image quality (PSNR, SSIM) and the public RGB-D data sets'
//! readers (7-Scenes, TUM RGB-D).

pub mod image;
pub mod rgbd;
pub mod traj;
