//! Throughput benchmark of the target renderer: an N-camera, P-pose session rendered in memory
//! (ray maps once per camera, every pose, blur + noise + quantisation), optionally PNG-encoded.

use super::files::encode_png_u8;
use super::{SimSession, SimSessionOptions};
use crate::SimError;
use rayon::prelude::*;
use std::path::Path;
use std::time::Instant;

/// What [`bench_session`] measured.
#[derive(Clone, Debug)]
pub struct BenchReport {
    pub cameras: usize,
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    pub threads: usize,
    /// Dance + observations.
    pub setup_s: f64,
    /// Ray maps (one unproject per pixel corner per camera).
    pub raymap_s: f64,
    /// Rendering every frame (radiance, blur, noise, 8-bit).
    pub render_s: f64,
    /// Single-thread breakdown of one frame: radiance, blur, noise, 8-bit conversion (s).
    pub frame_breakdown_s: [f64; 4],
    /// PNG encoding of every frame (0 when not requested).
    pub encode_s: f64,
}

impl BenchReport {
    /// Frames per second of ray maps + rendering (the simulator's own cost).
    pub fn frames_per_s(&self) -> f64 {
        self.frames as f64 / (self.raymap_s + self.render_s)
    }

    /// Megapixels per second of ray maps + rendering.
    pub fn mpx_per_s(&self) -> f64 {
        self.frames_per_s() * self.width as f64 * self.height as f64 * 1e-6
    }
}

/// Renders every (camera, pose) of `options`; with `encode`, also PNG-encodes each frame.
pub fn bench_session(options: SimSessionOptions, encode: bool) -> Result<BenchReport, SimError> {
    let t0 = Instant::now();
    let s = SimSession::new(options)?;
    let setup_s = t0.elapsed().as_secs_f64();
    let (mut raymap_s, mut render_s, mut encode_s) = (0.0, 0.0, 0.0);
    for ci in 0..s.options.cameras.len() {
        let t = Instant::now();
        let rays = s.ray_map(ci);
        raymap_s += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let imgs: Vec<_> = (0..s.poses.len())
            .into_par_iter()
            .map(|k| s.render(ci, k, &rays))
            .collect();
        render_s += t.elapsed().as_secs_f64();
        if encode {
            let t = Instant::now();
            imgs.par_iter()
                .try_for_each(|img| encode_png_u8(img, Path::new("<bench>")).map(|_| ()))?;
            encode_s += t.elapsed().as_secs_f64();
        }
    }
    let frame_breakdown_s = breakdown(&s);
    let c = &s.options.cameras[0];
    Ok(BenchReport {
        cameras: s.options.cameras.len(),
        frames: s.options.cameras.len() * s.poses.len(),
        width: c.width,
        height: c.height,
        threads: rayon::current_num_threads(),
        setup_s,
        frame_breakdown_s,
        raymap_s,
        render_s,
        encode_s,
    })
}

/// Times the stages of frame 0 of camera 0 on one thread.
fn breakdown(s: &SimSession) -> [f64; 4] {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build();
    let Ok(pool) = pool else {
        return [f64::NAN; 4];
    };
    pool.install(|| {
        let rays = s.ray_map(0);
        let cam = &s.options.cameras[0];
        let cam_from_board = cam.cam_from_rig.compose(&s.poses[0].rig_from_board);
        let im = &s.options.imaging;
        let t = Instant::now();
        let mut r = s.board.render_radiance(&rays, &cam_from_board, im, false);
        let a = t.elapsed().as_secs_f64();
        let t = Instant::now();
        crate::render::imaging::gaussian_blur(&mut r, im.blur_sigma_px);
        let b = t.elapsed().as_secs_f64();
        let t = Instant::now();
        im.add_noise(&mut r, 1, 1);
        let c = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let _ = r.to_u8();
        [a, b, c, t.elapsed().as_secs_f64()]
    })
}
