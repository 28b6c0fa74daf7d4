//! What every picture test checks: the file is a PNG of the size the command draws, and it is a picture (many
//! colours, none covering nearly all of it), not a blank canvas. `HUMANOID_KEEP_PLOTS=DIR` copies each checked
//! picture there, to look at.

use std::collections::HashMap;
use std::path::Path;

/// Decodes `path`, checks `size` (any dimension given as 0 is not checked) and that it is not blank; returns the
/// image.
pub fn check_png(path: &Path, size: (u32, u32)) -> image::RgbImage {
    let img = image::open(path).unwrap_or_else(|e| panic!("{}: not a PNG: {e}", path.display())).to_rgb8();
    let (w, h) = img.dimensions();
    assert!(size.0 == 0 || w == size.0, "{}: {w}×{h}, want width {}", path.display(), size.0);
    assert!(size.1 == 0 || h == size.1, "{}: {w}×{h}, want height {}", path.display(), size.1);
    let mut counts: HashMap<[u8; 3], usize> = HashMap::new();
    for p in img.pixels() {
        *counts.entry(p.0).or_default() += 1;
    }
    let most = counts.values().copied().max().unwrap_or(0);
    let n = (w * h) as usize;
    assert!(counts.len() >= 50, "{}: only {} colours", path.display(), counts.len());
    assert!(most * 100 < n * 97, "{}: one colour covers {most} of {n} pixels", path.display());
    if let Some(dir) = std::env::var_os("HUMANOID_KEEP_PLOTS") {
        let dir = Path::new(&dir);
        let _ = std::fs::create_dir_all(dir);
        let name = path.file_name().expect("a file name");
        let _ = std::fs::copy(path, dir.join(name));
    }
    img
}
