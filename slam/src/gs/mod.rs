//! The 3D Gaussian splatting map: isotropic Gaussians, tile renderer with analytic gradients, tracking, mapping.
