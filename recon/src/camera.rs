//! Cameras for reconstruction: a calibrated lens (`parallax_calib::Lens`, any model — distortion
//! is undone by generating each pixel's ray through `Lens::unproject`) plus a pose
//! `world_from_cam` (camera frame x right, y down, z forward; metres).

use glam::{DAffine3, DMat3, DQuat, DVec3};
use parallax_calib::{Lens, LensModelKind};

use crate::error::Result;

/// A posed, calibrated camera.
#[derive(Clone, Debug)]
pub struct Camera {
    pub lens: Lens,
    pub width: u32,
    pub height: u32,
    /// Maps camera-frame points to world points.
    pub world_from_cam: DAffine3,
}

/// One ray in world coordinates.
#[derive(Clone, Copy, Debug)]
pub struct Ray {
    pub origin: DVec3,
    /// Unit direction.
    pub dir: DVec3,
    /// Camera-frame z of the unit direction: z-depth = distance along the ray × `z_per_t`.
    pub z_per_t: f64,
}

/// The rays of every pixel of one camera, row-major, in f32 for the kernels. A pixel the lens
/// cannot unproject has `z_per_t == 0` and a zero direction; kernels skip it.
#[derive(Clone, Debug, Default)]
pub struct Rays {
    pub origins: Vec<[f32; 3]>,
    pub dirs: Vec<[f32; 3]>,
    pub z_per_t: Vec<f32>,
}

impl Rays {
    pub fn len(&self) -> usize {
        self.dirs.len()
    }
    pub fn is_empty(&self) -> bool {
        self.dirs.is_empty()
    }
}

/// OpenGL/Blender camera axes (x right, y up, z backward) to Parallax's (x right, y down, z forward).
const GL_FROM_CV: DMat3 = DMat3::from_cols(
    DVec3::new(1.0, 0.0, 0.0),
    DVec3::new(0.0, -1.0, 0.0),
    DVec3::new(0.0, 0.0, -1.0),
);

/// Camera-to-world from an OpenGL-convention 4x4 row-major matrix (nerfstudio / Blender
/// `transform_matrix`).
pub fn world_from_cam_from_opengl(m: &[[f64; 4]; 4]) -> DAffine3 {
    let rot_gl = DMat3::from_cols(
        DVec3::new(m[0][0], m[1][0], m[2][0]),
        DVec3::new(m[0][1], m[1][1], m[2][1]),
        DVec3::new(m[0][2], m[1][2], m[2][2]),
    );
    DAffine3::from_mat3_translation(rot_gl * GL_FROM_CV, DVec3::new(m[0][3], m[1][3], m[2][3]))
}

/// Inverse of [`world_from_cam_from_opengl`].
pub fn opengl_from_world_from_cam(world_from_cam: &DAffine3) -> [[f64; 4]; 4] {
    let r = world_from_cam.matrix3 * GL_FROM_CV;
    let t = world_from_cam.translation;
    let mut out = [[0.0; 4]; 4];
    for (i, row) in out.iter_mut().take(3).enumerate() {
        for (j, v) in row.iter_mut().take(3).enumerate() {
            *v = r.col(j)[i];
        }
        row[3] = t[i];
    }
    out[3][3] = 1.0;
    out
}

/// `world_from_cam` of a camera at `eye` looking at `target`, with image "up" towards `up`.
pub fn look_at(eye: DVec3, target: DVec3, up: DVec3) -> DAffine3 {
    let z = (target - eye).normalize();
    let x = z.cross(up).normalize();
    let y = z.cross(x);
    DAffine3::from_mat3_translation(DMat3::from_cols(x, y, z), eye)
}

/// Cameras along a path through `keys`: `n` poses spaced evenly by distance travelled (by
/// rotation angle where the keys share a centre), centres interpolated linearly and
/// orientations by spherical linear interpolation between consecutive keys; each pose takes the
/// lens and size of the key nearest to it along the path. The first and last poses are the
/// first and last keys exactly. `n` = 1 gives the first key; no keys give no cameras.
pub fn interpolate_path(keys: &[Camera], n: usize) -> Vec<Camera> {
    if keys.is_empty() || n == 0 {
        return Vec::new();
    }
    if keys.len() == 1 {
        return vec![keys[0].clone(); n];
    }
    if n == 1 {
        return vec![keys[0].clone()];
    }
    let rot = |c: &Camera| DQuat::from_mat3(&c.world_from_cam.matrix3).normalize();
    // Segment lengths: metres of travel, or radians of turn where a segment does not move.
    let seg: Vec<f64> = keys
        .windows(2)
        .map(|w| {
            let d = w[0].centre().distance(w[1].centre());
            if d > PATH_MIN_TRAVEL_M {
                d
            } else {
                rot(&w[0]).angle_between(rot(&w[1])).max(PATH_MIN_TRAVEL_M)
            }
        })
        .collect();
    let total: f64 = seg.iter().sum();
    (0..n)
        .map(|i| {
            let mut s = total * i as f64 / (n - 1) as f64;
            let mut k = 0;
            while k + 1 < seg.len() && s > seg[k] {
                s -= seg[k];
                k += 1;
            }
            let t = (s / seg[k]).clamp(0.0, 1.0);
            let (a, b) = (&keys[k], &keys[k + 1]);
            let (qa, mut qb) = (rot(a), rot(b));
            if qa.dot(qb) < 0.0 {
                qb = -qb;
            }
            let q = qa.slerp(qb, t);
            let centre = a.centre().lerp(b.centre(), t);
            let base = if t < 0.5 { a } else { b };
            let world_from_cam = if i + 1 == n {
                b.world_from_cam
            } else if i == 0 {
                a.world_from_cam
            } else {
                DAffine3::from_mat3_translation(DMat3::from_quat(q), centre)
            };
            Camera {
                world_from_cam,
                ..base.clone()
            }
        })
        .collect()
}

/// Below this, consecutive path keys count as the same place (a rotation-only segment).
const PATH_MIN_TRAVEL_M: f64 = 1e-9;

impl Camera {
    /// A pinhole camera (`fx fy cx cy` in pixels, pixel centres at integers).
    pub fn pinhole(
        intrinsics: [f64; 4],
        width: u32,
        height: u32,
        world_from_cam: DAffine3,
    ) -> Result<Self> {
        Ok(Camera {
            lens: Lens::new(LensModelKind::Pinhole, intrinsics.to_vec())?,
            width,
            height,
            world_from_cam,
        })
    }

    /// Camera centre in world coordinates.
    pub fn centre(&self) -> DVec3 {
        self.world_from_cam.translation
    }

    /// Optical axis (camera +z) in world coordinates.
    pub fn forward(&self) -> DVec3 {
        self.world_from_cam.matrix3.z_axis.normalize()
    }

    /// The ray through pixel `(x, y)`; `None` where the lens cannot be inverted.
    pub fn ray(&self, x: f64, y: f64) -> Option<Ray> {
        let d_cam = DVec3::from(self.lens.unproject([x, y])?);
        let n = d_cam.length();
        if n.is_nan() || n <= 0.0 {
            return None;
        }
        let d_cam = d_cam / n;
        Some(Ray {
            origin: self.centre(),
            dir: self.world_from_cam.transform_vector3(d_cam).normalize(),
            z_per_t: d_cam.z,
        })
    }

    /// Rays through every pixel centre, row-major.
    pub fn rays(&self) -> Rays {
        let n = self.width as usize * self.height as usize;
        let mut rays = Rays {
            origins: Vec::with_capacity(n),
            dirs: Vec::with_capacity(n),
            z_per_t: Vec::with_capacity(n),
        };
        let o = self.centre().as_vec3().to_array();
        for y in 0..self.height {
            for x in 0..self.width {
                rays.origins.push(o);
                match self.ray(x as f64, y as f64) {
                    Some(r) => {
                        rays.dirs.push(r.dir.as_vec3().to_array());
                        rays.z_per_t.push(r.z_per_t as f32);
                    }
                    None => {
                        rays.dirs.push([0.0; 3]);
                        rays.z_per_t.push(0.0);
                    }
                }
            }
        }
        rays
    }

    /// Pixel and camera-frame z of a world point; `None` behind the camera or outside the
    /// lens's valid region (the pixel may still lie outside the image).
    pub fn project(&self, p_in_world: DVec3) -> Option<([f64; 2], f64)> {
        let p_in_cam = self.world_from_cam.inverse().transform_point3(p_in_world);
        let q = self.lens.project(p_in_cam.to_array())?;
        Some((q, p_in_cam.z))
    }

    /// Whether a pixel coordinate lies inside the image (pixel centres at integers).
    pub fn in_image(&self, q: [f64; 2]) -> bool {
        q[0] >= -0.5
            && q[1] >= -0.5
            && q[0] < self.width as f64 - 0.5
            && q[1] < self.height as f64 - 0.5
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn path_ends_on_the_keys_and_halves_rotation_and_travel() {
        let lens = [50.0, 50.0, 15.5, 11.5];
        let a = Camera::pinhole(lens, 32, 24, DAffine3::from_translation(DVec3::ZERO)).unwrap();
        let rb = DMat3::from_rotation_y(0.8);
        let b = Camera::pinhole(
            lens,
            32,
            24,
            DAffine3::from_mat3_translation(rb, DVec3::new(2.0, 0.0, 0.0)),
        )
        .unwrap();
        let c = Camera::pinhole(
            lens,
            32,
            24,
            DAffine3::from_mat3_translation(rb, DVec3::new(2.0, 0.0, 2.0)),
        )
        .unwrap();
        let path = interpolate_path(&[a.clone(), b.clone(), c.clone()], 9);
        assert_eq!(path.len(), 9);
        assert_eq!(path[0].world_from_cam, a.world_from_cam);
        assert_eq!(path[8].world_from_cam, c.world_from_cam);
        // 4 m of travel in 8 steps: step 2 is halfway along the first segment, step 4 is b.
        let mid = &path[2];
        assert!(
            (mid.centre() - DVec3::new(1.0, 0.0, 0.0)).length() < 1e-12,
            "{:?}",
            mid.centre()
        );
        let (axis, angle) = DQuat::from_mat3(&mid.world_from_cam.matrix3).to_axis_angle();
        assert!(
            (angle - 0.4).abs() < 1e-9 && (axis - DVec3::Y).length() < 1e-9,
            "{axis:?} {angle}"
        );
        assert!((path[4].centre() - b.centre()).length() < 1e-12);
        assert!((path[4].world_from_cam.matrix3 - rb).abs_diff_eq(DMat3::ZERO, 1e-12));
        // Orientations stay rotations.
        for p in &path {
            let m = p.world_from_cam.matrix3;
            assert!((m.transpose() * m).abs_diff_eq(DMat3::IDENTITY, 1e-12));
        }
        assert!(interpolate_path(&[], 4).is_empty());
        assert_eq!(interpolate_path(std::slice::from_ref(&a), 3).len(), 3);
        assert_eq!(interpolate_path(&[a, b], 1).len(), 1);
    }

    use super::*;

    /// Round trips through f64 trigonometry and a 3x3 inverse.
    const TOL: f64 = 1e-9;

    #[test]
    fn ray_reprojects_to_its_pixel() {
        let pose = look_at(DVec3::new(1.0, -2.0, 0.5), DVec3::ZERO, DVec3::Z);
        let cam = Camera::pinhole([50.0, 52.0, 31.5, 23.5], 64, 48, pose).unwrap();
        for &(x, y) in &[(0.0, 0.0), (63.0, 47.0), (10.3, 30.7)] {
            let r = cam.ray(x, y).unwrap();
            let p = r.origin + 2.7 * r.dir;
            let (q, z) = cam.project(p).unwrap();
            assert!(
                (q[0] - x).abs() < TOL && (q[1] - y).abs() < TOL,
                "q={q:?} vs ({x},{y})"
            );
            assert!(
                (z - 2.7 * r.z_per_t).abs() < TOL,
                "z={z} vs {}",
                2.7 * r.z_per_t
            );
        }
        // look_at: the principal ray hits the target.
        let r = cam.ray(31.5, 23.5).unwrap();
        let miss = (r.origin + r.dir * r.origin.length()).length();
        assert!(miss < TOL, "principal ray misses target by {miss}");
    }

    /// Directions are normalised in f64, then stored as f32 for the kernels.
    const RAY_F32_TOL: f64 = 1e-6;
    /// `Lens::unproject` of OPENCV* iterates to a pixel residual far below this.
    const REPROJ_TOL_PX: f64 = 1e-6;

    #[test]
    fn distorted_rays_follow_lens_unproject() {
        // A strongly distorted OPENCV8 lens (rational radial + tangential), pixel centres at
        // integers: every pixel's world ray, rotated back into the camera, is the lens's own
        // unprojection, and reprojects onto the pixel.
        let lens = Lens::new(
            LensModelKind::OpenCv8,
            vec![
                40.0, 41.0, 31.7, 23.2, -0.28, 0.09, 0.0012, -0.0008, -0.01, 0.05, -0.02, 0.004,
            ],
        )
        .unwrap();
        let pose = look_at(DVec3::new(0.4, -2.0, 1.2), DVec3::ZERO, DVec3::Z);
        let cam = Camera {
            lens: lens.clone(),
            width: 64,
            height: 48,
            world_from_cam: pose,
        };
        let rays = cam.rays();
        let cam_from_world = pose.inverse();
        let mut checked = 0;
        for y in 0..cam.height {
            for x in 0..cam.width {
                let i = (y * cam.width + x) as usize;
                let want = DVec3::from(lens.unproject([x as f64, y as f64]).unwrap()).normalize();
                let d = DVec3::from(rays.dirs[i].map(|v| v as f64));
                let got = cam_from_world.transform_vector3(d);
                assert!(
                    (got - want).length() < RAY_F32_TOL,
                    "pixel ({x},{y}): ray {got} vs unproject {want}"
                );
                assert!(
                    (rays.z_per_t[i] as f64 - want.z).abs() < RAY_F32_TOL,
                    "pixel ({x},{y}): z_per_t {} vs {}",
                    rays.z_per_t[i],
                    want.z
                );
                let r = cam.ray(x as f64, y as f64).unwrap();
                let (q, _) = cam.project(r.origin + 1.7 * r.dir).unwrap();
                assert!(
                    (q[0] - x as f64).abs() < REPROJ_TOL_PX
                        && (q[1] - y as f64).abs() < REPROJ_TOL_PX,
                    "pixel ({x},{y}) reprojects to {q:?}"
                );
                checked += 1;
            }
        }
        assert_eq!(checked, 64 * 48);
        // The distortion is real: corner rays differ from a pinhole's by more than a pixel's angle.
        let pin = Camera::pinhole([40.0, 41.0, 31.7, 23.2], 64, 48, pose).unwrap();
        let (a, b) = (
            cam.ray(0.0, 0.0).unwrap().dir,
            pin.ray(0.0, 0.0).unwrap().dir,
        );
        assert!(
            a.angle_between(b) > 1.0 / 40.0,
            "corner rays agree: no distortion"
        );
    }

    #[test]
    fn opengl_round_trip() {
        let pose = look_at(
            DVec3::new(3.0, 1.0, 2.0),
            DVec3::new(0.1, 0.0, 0.0),
            DVec3::Z,
        );
        let back = world_from_cam_from_opengl(&opengl_from_world_from_cam(&pose));
        let d = (back.matrix3 - pose.matrix3).abs_diff_eq(DMat3::ZERO, TOL);
        assert!(d, "{back:?} vs {pose:?}");
        // OpenGL cameras look down -z: our +z column equals minus the GL z column.
        let gl = opengl_from_world_from_cam(&pose);
        let fwd = DVec3::new(-gl[0][2], -gl[1][2], -gl[2][2]);
        assert!((fwd - pose.matrix3.z_axis).length() < TOL);
    }
}
