//! Single-image inpainting behind the [`Inpainter`] trait, with a built-in CPU exemplar
//! inpainter: multi-scale patch-based completion (Wexler et al. style) whose nearest-neighbour
//! fields come from PatchMatch (Barnes et al.): random initialisation, propagation from scan
//! neighbours, random search at shrinking radii; hole pixels are then re-estimated by voting
//! over all overlapping patches. Depth guides the patch search (a 4th channel), but the
//! filled depth itself is the harmonic interpolation of *inverse* depth from the hole's
//! border: inverse depth of a plane is affine in pixel coordinates, and affine functions are
//! harmonic, so planar backgrounds (floors, walls) are completed exactly, where copying depth
//! values from elsewhere in a perspective image would not be.

use parallax_core::{ImageF32, Rng};

use crate::error::Result;

/// Fills the masked region of a colour image (and optionally its depth).
pub trait Inpainter: Send + Sync {
    /// Short name for reports.
    fn name(&self) -> &str;
    /// `rgb`: 3 channels in [0,1]; `depth`: 1 channel, metres (0 = invalid); `mask`: 1 channel,
    /// > 0.5 = fill. Returns colour and depth with the masked pixels replaced.
    fn inpaint(
        &self,
        rgb: &ImageF32,
        depth: Option<&ImageF32>,
        mask: &ImageF32,
    ) -> Result<(ImageF32, Option<ImageF32>)>;
}

/// A pyramid level is only used while its hole covers at most this share of it (otherwise
/// too few source patches remain to match against).
const MAX_COARSE_HOLE_SHARE: f64 = 0.3;

/// Options of the PatchMatch inpainter.
#[derive(Clone, Copy, Debug)]
pub struct PatchMatchInpainter {
    /// Patch half-size (patches are (2r+1)²).
    pub patch_radius: usize,
    /// Expectation–maximisation iterations per pyramid level.
    pub em_iters: usize,
    /// PatchMatch sweeps per EM iteration.
    pub pm_iters: usize,
    /// Weight of depth (normalised by the image's depth range) against colour in patch distances.
    pub depth_weight: f32,
    /// Coarsest pyramid level's smaller side, pixels.
    pub min_level_px: u32,
    pub seed: u64,
}

impl Default for PatchMatchInpainter {
    fn default() -> Self {
        PatchMatchInpainter {
            patch_radius: 3,
            em_iters: 4,
            pm_iters: 4,
            depth_weight: 0.5,
            min_level_px: 16,
            seed: 0,
        }
    }
}

/// A multi-channel float image for the solver.
#[derive(Clone)]
struct Feat {
    w: usize,
    h: usize,
    c: usize,
    data: Vec<f32>,
}

impl Feat {
    fn px(&self, x: usize, y: usize) -> &[f32] {
        let i = (y * self.w + x) * self.c;
        &self.data[i..i + self.c]
    }
}

fn downsample(f: &Feat, hole: &[bool]) -> (Feat, Vec<bool>) {
    let (w, h) = (f.w.div_ceil(2), f.h.div_ceil(2));
    let mut out = Feat {
        w,
        h,
        c: f.c,
        data: vec![0.0; w * h * f.c],
    };
    let mut oh = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut n = 0.0;
            let mut any_hole = false;
            let mut acc = vec![0.0; f.c];
            for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                let (xx, yy) = ((2 * x + dx).min(f.w - 1), (2 * y + dy).min(f.h - 1));
                if hole[yy * f.w + xx] {
                    any_hole = true;
                    continue;
                }
                for (a, v) in acc.iter_mut().zip(f.px(xx, yy)) {
                    *a += v;
                }
                n += 1.0;
            }
            oh[y * w + x] = any_hole;
            if n > 0.0 {
                for k in 0..f.c {
                    out.data[(y * w + x) * f.c + k] = acc[k] / n;
                }
            }
        }
    }
    (out, oh)
}

/// Fills holes by repeated averaging of known 4-neighbours (onion peeling).
fn diffuse_fill(f: &mut Feat, hole: &[bool]) {
    let mut known: Vec<bool> = hole.iter().map(|h| !h).collect();
    let mut remaining = known.iter().filter(|k| !**k).count();
    while remaining > 0 {
        let mut changed = Vec::new();
        for y in 0..f.h {
            for x in 0..f.w {
                if known[y * f.w + x] {
                    continue;
                }
                let mut acc = vec![0.0; f.c];
                let mut n = 0.0;
                for (dx, dy) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                    let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                    if xx < 0 || yy < 0 || xx >= f.w as i64 || yy >= f.h as i64 {
                        continue;
                    }
                    let j = yy as usize * f.w + xx as usize;
                    if known[j] {
                        for (a, v) in acc.iter_mut().zip(f.px(xx as usize, yy as usize)) {
                            *a += v;
                        }
                        n += 1.0;
                    }
                }
                if n > 0.0 {
                    changed.push((
                        y * f.w + x,
                        acc.into_iter().map(|a| a / n).collect::<Vec<_>>(),
                    ));
                }
            }
        }
        if changed.is_empty() {
            break;
        }
        for (i, v) in changed {
            f.data[i * f.c..(i + 1) * f.c].copy_from_slice(&v);
            known[i] = true;
            remaining -= 1;
        }
    }
}

struct Level<'a> {
    f: &'a Feat,
    r: usize,
    weights: &'a [f32],
}

impl Level<'_> {
    /// Sum of squared differences between the patches centred at `p` and `q` (target patch
    /// uses the current estimate; out-of-image taps skipped).
    fn dist(&self, p: (usize, usize), q: (usize, usize), best: f32) -> f32 {
        let r = self.r as i64;
        let f = self.f;
        let mut d = 0.0;
        for dy in -r..=r {
            let (py, qy) = (p.1 as i64 + dy, q.1 as i64 + dy);
            if py < 0 || py >= f.h as i64 {
                continue;
            }
            for dx in -r..=r {
                let px = p.0 as i64 + dx;
                if px < 0 || px >= f.w as i64 {
                    continue;
                }
                let a = f.px(px as usize, py as usize);
                let b = f.px((q.0 as i64 + dx) as usize, qy as usize);
                for k in 0..f.c {
                    let e = a[k] - b[k];
                    d += self.weights[k] * e * e;
                }
            }
            if d > best {
                return d;
            }
        }
        d
    }
}

impl PatchMatchInpainter {
    fn solve_level(
        &self,
        f: &mut Feat,
        hole: &[bool],
        weights: &[f32],
        rng: &mut Rng,
    ) -> Result<()> {
        let r = self
            .patch_radius
            .min(f.w.min(f.h).saturating_sub(1) / 2)
            .max(1);
        let (w, h) = (f.w, f.h);
        // Source centres: whole patch inside the image and outside the hole.
        let mut is_src = vec![false; w * h];
        let mut srcs = Vec::new();
        for y in r..h.saturating_sub(r) {
            for x in r..w.saturating_sub(r) {
                let mut ok = true;
                'p: for yy in y - r..=y + r {
                    for xx in x - r..=x + r {
                        if hole[yy * w + xx] {
                            ok = false;
                            break 'p;
                        }
                    }
                }
                if ok {
                    is_src[y * w + x] = true;
                    srcs.push((x, y));
                }
            }
        }
        if srcs.is_empty() {
            // Nothing to copy from at this scale: keep the coarser (diffused) estimate.
            return Ok(());
        }
        // Target centres: pixels whose patch touches the hole.
        let near_hole = {
            let mut m = vec![false; w * h];
            for y in 0..h {
                for x in 0..w {
                    if hole[y * w + x] {
                        for yy in y.saturating_sub(r)..=(y + r).min(h - 1) {
                            for xx in x.saturating_sub(r)..=(x + r).min(w - 1) {
                                m[yy * w + xx] = true;
                            }
                        }
                    }
                }
            }
            m
        };
        let targets: Vec<(usize, usize)> = (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .filter(|&(x, y)| near_hole[y * w + x])
            .collect();
        let mut nnf: Vec<(usize, usize)> = vec![(0, 0); w * h];
        let mut cost = vec![f32::INFINITY; w * h];
        for &(x, y) in &targets {
            nnf[y * w + x] = srcs[rng.below(srcs.len() as u64) as usize];
        }
        for _ in 0..self.em_iters {
            {
                let lvl = Level { f, r, weights };
                for &(x, y) in &targets {
                    cost[y * w + x] = lvl.dist((x, y), nnf[y * w + x], f32::INFINITY);
                }
                for it in 0..self.pm_iters {
                    let fwd = it % 2 == 0;
                    let order: Box<dyn Iterator<Item = &(usize, usize)>> = if fwd {
                        Box::new(targets.iter())
                    } else {
                        Box::new(targets.iter().rev())
                    };
                    for &(x, y) in order {
                        let i = y * w + x;
                        let s: i64 = if fwd { -1 } else { 1 };
                        // Propagation from the previous scan neighbours, shifted back by one.
                        for (nx, ny) in [(x as i64 + s, y as i64), (x as i64, y as i64 + s)] {
                            if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                                continue;
                            }
                            let j = ny as usize * w + nx as usize;
                            if !near_hole[j] {
                                continue;
                            }
                            let (qx, qy) = nnf[j];
                            let cand = (qx as i64 - (nx - x as i64), qy as i64 - (ny - y as i64));
                            if cand.0 < 0 || cand.1 < 0 || cand.0 >= w as i64 || cand.1 >= h as i64
                            {
                                continue;
                            }
                            let cand = (cand.0 as usize, cand.1 as usize);
                            if !is_src[cand.1 * w + cand.0] {
                                continue;
                            }
                            let d = lvl.dist((x, y), cand, cost[i]);
                            if d < cost[i] {
                                cost[i] = d;
                                nnf[i] = cand;
                            }
                        }
                        // Random search around the current match at halving radii.
                        let mut rad = w.max(h) as i64;
                        while rad >= 1 {
                            let (bx, by) = nnf[i];
                            let cx = bx as i64 + rng.range(-(rad as f64), rad as f64 + 1.0) as i64;
                            let cy = by as i64 + rng.range(-(rad as f64), rad as f64 + 1.0) as i64;
                            if cx >= 0 && cy >= 0 && cx < w as i64 && cy < h as i64 {
                                let c = (cx as usize, cy as usize);
                                if is_src[c.1 * w + c.0] {
                                    let d = lvl.dist((x, y), c, cost[i]);
                                    if d < cost[i] {
                                        cost[i] = d;
                                        nnf[i] = c;
                                    }
                                }
                            }
                            rad /= 2;
                        }
                    }
                }
            }
            // Voting: every hole pixel averages what the overlapping patches' matches say.
            let ri = r as i64;
            let mut acc = vec![0.0f32; w * h * f.c];
            let mut wsum = vec![0.0f32; w * h];
            for &(x, y) in &targets {
                let (qx, qy) = nnf[y * w + x];
                for dy in -ri..=ri {
                    for dx in -ri..=ri {
                        let (px, py) = (x as i64 + dx, y as i64 + dy);
                        if px < 0 || py < 0 || px >= w as i64 || py >= h as i64 {
                            continue;
                        }
                        let j = py as usize * w + px as usize;
                        if !hole[j] {
                            continue;
                        }
                        let src = f.px((qx as i64 + dx) as usize, (qy as i64 + dy) as usize);
                        for k in 0..f.c {
                            acc[j * f.c + k] += src[k];
                        }
                        wsum[j] += 1.0;
                    }
                }
            }
            for j in 0..w * h {
                if hole[j] && wsum[j] > 0.0 {
                    for k in 0..f.c {
                        f.data[j * f.c + k] = acc[j * f.c + k] / wsum[j];
                    }
                }
            }
        }
        Ok(())
    }
}

/// Gauss–Seidel sweeps of the inverse-depth Laplace fill; holes here are at most a few
/// thousand pixels, and the onion-peel start is already close.
const HARMONIC_SWEEPS: usize = 400;
/// Over-relaxation factor of the sweeps (1 = plain Gauss–Seidel, < 2 for convergence).
const SOR_OMEGA: f32 = 1.8;

/// Fills `hole` pixels of a depth map (metres, 0 = invalid) with the harmonic interpolation
/// of inverse depth; invalid neighbours are treated as absent (natural boundary).
pub fn harmonic_inverse_depth_fill(depth: &ImageF32, hole: &[bool]) -> ImageF32 {
    let (w, h) = (depth.width as usize, depth.height as usize);
    let mut inv = Feat {
        w,
        h,
        c: 1,
        data: depth
            .data
            .iter()
            .map(|&z| if z > 0.0 { 1.0 / z } else { 0.0 })
            .collect(),
    };
    // Unknown: the hole, plus invalid pixels (they do not constrain the fill).
    let unknown: Vec<bool> = (0..w * h)
        .map(|i| hole[i] || depth.data[i] <= 0.0)
        .collect();
    diffuse_fill(&mut inv, &unknown);
    for _ in 0..HARMONIC_SWEEPS {
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                if !hole[i] {
                    continue;
                }
                let (mut s, mut n) = (0.0f32, 0.0f32);
                for (dx, dy) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                    let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                    if xx < 0 || yy < 0 || xx >= w as i64 || yy >= h as i64 {
                        continue;
                    }
                    let j = yy as usize * w + xx as usize;
                    if !hole[j] && depth.data[j] <= 0.0 {
                        continue;
                    }
                    s += inv.data[j];
                    n += 1.0;
                }
                if n > 0.0 {
                    inv.data[i] += SOR_OMEGA * (s / n - inv.data[i]);
                }
            }
        }
    }
    let mut out = depth.clone();
    for i in 0..w * h {
        if hole[i] {
            out.data[i] = if inv.data[i] > 0.0 {
                1.0 / inv.data[i]
            } else {
                0.0
            };
        }
    }
    out
}

impl Inpainter for PatchMatchInpainter {
    fn name(&self) -> &str {
        "patchmatch"
    }

    fn inpaint(
        &self,
        rgb: &ImageF32,
        depth: Option<&ImageF32>,
        mask: &ImageF32,
    ) -> Result<(ImageF32, Option<ImageF32>)> {
        let (w, h) = (rgb.width as usize, rgb.height as usize);
        let hole: Vec<bool> = mask.data.iter().map(|&m| m > 0.5).collect();
        if !hole.iter().any(|&x| x) {
            return Ok((rgb.clone(), depth.cloned()));
        }
        let dmax = depth.map_or(1.0, |d| d.data.iter().cloned().fold(1e-6f32, f32::max));
        let c = if depth.is_some() { 4 } else { 3 };
        let mut data = Vec::with_capacity(w * h * c);
        for i in 0..w * h {
            data.extend_from_slice(&rgb.data[3 * i..3 * i + 3]);
            if let Some(d) = depth {
                data.push(d.data[i] / dmax);
            }
        }
        let weights = [1.0, 1.0, 1.0, self.depth_weight];
        // Pyramid.
        let mut levels = vec![(Feat { w, h, c, data }, hole)];
        loop {
            let (f, hh) = &levels[levels.len() - 1];
            if (f.w.min(f.h) as u32) / 2 < self.min_level_px {
                break;
            }
            let next = downsample(f, hh);
            // Holes grow when downsampled; stop before they swallow the source region.
            let share = next.1.iter().filter(|&&x| x).count() as f64 / next.1.len() as f64;
            if share > MAX_COARSE_HOLE_SHARE {
                break;
            }
            levels.push(next);
        }
        let mut rng = Rng::derive(self.seed, 0x1A9A);
        let n = levels.len();
        {
            let (f, hh) = &mut levels[n - 1];
            diffuse_fill(f, hh);
        }
        for li in (0..n).rev() {
            if li + 1 < n {
                // Initialise this level's hole from the coarser solution.
                let (coarse_part, fine_part) = levels.split_at_mut(li + 1);
                let (fine, fh) = &mut coarse_part[li];
                let (coarse, _) = &fine_part[0];
                for y in 0..fine.h {
                    for x in 0..fine.w {
                        if fh[y * fine.w + x] {
                            let src = coarse
                                .px((x / 2).min(coarse.w - 1), (y / 2).min(coarse.h - 1))
                                .to_vec();
                            fine.data[(y * fine.w + x) * c..(y * fine.w + x + 1) * c]
                                .copy_from_slice(&src);
                        }
                    }
                }
            }
            let (f, hh) = &mut levels[li];
            let hh = hh.clone();
            self.solve_level(f, &hh, &weights[..c], &mut rng)?;
        }
        let f = &levels[0].0;
        let mut out = rgb.clone();
        for i in 0..w * h {
            if levels[0].1[i] {
                out.data[3 * i..3 * i + 3].copy_from_slice(&f.data[i * c..i * c + 3]);
            }
        }
        let dout = depth.map(|d| harmonic_inverse_depth_fill(d, &levels[0].1));
        Ok((out, dout))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::psnr;

    fn stripes(w: u32, h: u32) -> (ImageF32, ImageF32) {
        let mut img = ImageF32::new(w, h, 3);
        let mut d = ImageF32::new(w, h, 1);
        for y in 0..h {
            for x in 0..w {
                let s = if (x / 4) % 2 == 0 { 0.2 } else { 0.8 };
                img.set(x, y, 0, s);
                img.set(x, y, 1, 1.0 - s);
                img.set(x, y, 2, 0.5);
                d.set(x, y, 0, 2.0 + 0.01 * y as f32);
            }
        }
        (img, d)
    }

    /// A regular texture is completed far better than a flat (diffusion) fill, which sits
    /// near 10 dB on these stripes.
    const MIN_STRIPE_PSNR_DB: f64 = 20.0;
    /// Depth is a smooth ramp: filled depth within a few centimetres.
    const MAX_DEPTH_ERR_M: f32 = 0.05;

    #[test]
    fn patchmatch_completes_stripes_and_depth() {
        let (img, d) = stripes(48, 40);
        let mut mask = ImageF32::new(48, 40, 1);
        for y in 14..26 {
            for x in 18..30 {
                mask.set(x, y, 0, 1.0);
            }
        }
        let mut holed = img.clone();
        for i in 0..mask.data.len() {
            if mask.data[i] > 0.5 {
                holed.data[3 * i..3 * i + 3].copy_from_slice(&[0.0, 0.0, 0.0]);
            }
        }
        let (out, dout) = PatchMatchInpainter::default()
            .inpaint(&holed, Some(&d), &mask)
            .unwrap();
        let p = psnr(&out, &img, Some(&mask)).unwrap();
        assert!(
            p >= MIN_STRIPE_PSNR_DB,
            "inpainted stripes PSNR {p} < {MIN_STRIPE_PSNR_DB}"
        );
        let dout = dout.unwrap();
        let worst = dout
            .data
            .iter()
            .zip(&d.data)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst < MAX_DEPTH_ERR_M,
            "depth error {worst} >= {MAX_DEPTH_ERR_M}"
        );
        // Outside the mask nothing changes.
        for i in 0..mask.data.len() {
            if mask.data[i] < 0.5 {
                assert_eq!(out.data[3 * i], holed.data[3 * i]);
            }
        }
    }
}
