//! Sensor association (supplement S5.1): LiDAR frame times are the clock; each camera frame is associated with the
//! nearest LiDAR time within a tolerance (IMU samples are integrated between LiDAR frames by the filter itself).

use msgs::Stamp;

/// For each LiDAR stamp (sorted), the index of the nearest camera stamp (sorted) within `tolerance_ns`, if any.
pub fn associate_nearest(lidar: &[Stamp], camera: &[Stamp], tolerance_ns: i64) -> Vec<Option<usize>> {
    lidar
        .iter()
        .map(|t| {
            let i = camera.partition_point(|c| c < t);
            [i.checked_sub(1), (i < camera.len()).then_some(i)]
                .into_iter()
                .flatten()
                .map(|j| (j, (camera[j] - *t).abs()))
                .filter(|(_, d)| *d <= tolerance_ns)
                .min_by_key(|(_, d)| *d)
                .map(|(j, _)| j)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_within_tolerance() {
        let lidar = [Stamp(100), Stamp(200), Stamp(300)];
        let cam = [Stamp(90), Stamp(133), Stamp(166), Stamp(199), Stamp(360)];
        assert_eq!(associate_nearest(&lidar, &cam, 20), vec![Some(0), Some(3), None]);
        assert_eq!(associate_nearest(&lidar, &[], 20), vec![None, None, None]);
    }
}
