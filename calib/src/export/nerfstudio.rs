//! nerfstudio's camera pose convention: `transform_matrix` is camera-to-world in OpenGL axes
//! (x right, y up, z backwards). A calibration writes no `transforms.json` (nerfstudio's file
//! names its images, and a calibration has no scene images): `parallax export --recording REC
//! --calibration CAL --format nerfstudio` writes one with its images, intrinsics per frame
//! where the cameras differ (`parallax_recon::export`).

use parallax_core::Rt;

/// OpenGL camera-to-world 4×4 (row-major) of `cam_from_rig`, world = rig.
pub fn c2w_opengl(cam_from_rig: &Rt) -> [[f64; 4]; 4] {
    let rig_from_cam = cam_from_rig.inverse();
    let mut m = rig_from_cam.to_matrix4();
    // OpenCV camera axes (y down, z forward) → OpenGL (y up, z backwards): negate columns 1, 2.
    for row in m.iter_mut().take(3) {
        row[1] = -row[1];
        row[2] = -row[2];
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::export::test_rig::rig;
    use crate::LensModelKind;

    #[test]
    fn opengl_axes() {
        // Camera 1 sits at +12 cm along the rig's x (t = −R c): its OpenGL c2w translation
        // is its centre, and its third column (backwards) is −(optical axis).
        let cams = rig(LensModelKind::OpenCv4);
        let m = c2w_opengl(&cams[1].cam_from_rig);
        assert!((m[0][3] - 0.12).abs() < 1e-3, "centre x = {}", m[0][3]);
        assert!(m[2][2] < -0.99, "OpenGL z must point backwards: {m:?}");
        // The rotation block is the camera's axes in the rig frame, y and z flipped.
        let r = cams[1].cam_from_rig.rotation().transpose();
        for (i, row) in m.iter().take(3).enumerate() {
            for (j, s) in [(0, 1.0), (1, -1.0), (2, -1.0)] {
                let want = s * r.col(j)[i];
                assert!(
                    (row[j] - want).abs() < 1e-12,
                    "m[{i}][{j}] = {} vs {want}",
                    row[j]
                );
            }
        }
    }
}
