//! Calibration report maps as PNG heat maps: per camera the residual map (RMS of the inlier
//! corner residuals per grid cell), the coverage map (inlier corners per cell) and the
//! projection-uncertainty map (σ at infinity, [`crate::uncertainty`]). The images carry no
//! legend; each map's scale (value at the bottom and top of the colour ramp, unit) is returned
//! as a [`MapScale`] and written into `report.json`.

use std::path::Path;

use serde::Serialize;

use crate::calibration::Fit;
use crate::detect::imageio::{save_png_u8, ImageIoError};
use crate::uncertainty::{UncertaintyMap, UNCERTAINTY_GRID_WIDTH};

/// Each grid cell is drawn as a block this many pixels wide (a 16-cell map → 256 px).
pub const CELL_PX: u32 = 16;

/// Colour of cells without a value (no corners, unprojectable): mid grey.
const NO_VALUE_RGB: [u8; 3] = [96, 96, 96];

/// Colour ramp anchors from low to high (dark blue → cyan → green → yellow → red).
const RAMP: [[f64; 3]; 5] = [
    [0.05, 0.05, 0.45],
    [0.0, 0.65, 0.9],
    [0.1, 0.8, 0.2],
    [0.98, 0.9, 0.1],
    [0.85, 0.1, 0.05],
];

/// What the ends of a map's colour ramp mean.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct MapScale {
    /// File name relative to the report folder.
    pub file: String,
    /// Value drawn as the ramp's low end (dark blue).
    pub min: f64,
    /// Value drawn as the ramp's high end (red); larger values saturate.
    pub max: f64,
    pub unit: &'static str,
    pub colormap: &'static str,
    pub grid_width: usize,
    pub grid_height: usize,
}

/// The ramp colour of `t` in [0, 1].
pub fn ramp_rgb(t: f64) -> [u8; 3] {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = t * (RAMP.len() - 1) as f64;
    let i = (x.floor() as usize).min(RAMP.len() - 2);
    let f = x - i as f64;
    let mut out = [0u8; 3];
    for (k, o) in out.iter_mut().enumerate() {
        let v = RAMP[i][k] * (1.0 - f) + RAMP[i + 1][k] * f;
        *o = (v * 255.0).round() as u8;
    }
    out
}

/// Writes `grid[row][col]` as a heat map scaled to [`min`, `max`] (`None` cells grey).
pub fn write_heat_map(
    path: &Path,
    grid: &[Vec<Option<f64>>],
    min: f64,
    max: f64,
) -> Result<(), ImageIoError> {
    let gh = grid.len();
    let gw = grid.first().map_or(0, |r| r.len());
    let (w, h) = (gw as u32 * CELL_PX, gh as u32 * CELL_PX);
    let mut data = vec![0u8; (w * h * 3) as usize];
    let span = if max > min { max - min } else { 1.0 };
    for y in 0..h {
        for x in 0..w {
            let cell = grid[(y / CELL_PX) as usize]
                .get((x / CELL_PX) as usize)
                .copied()
                .flatten();
            let rgb = cell.map_or(NO_VALUE_RGB, |v| ramp_rgb((v - min) / span));
            let o = ((y * w + x) * 3) as usize;
            data[o..o + 3].copy_from_slice(&rgb);
        }
    }
    save_png_u8(path, w, h, 3, &data)
}

/// RMS of the inlier corner residuals of camera `c` per grid cell (px), on the uncertainty
/// map's grid (`UNCERTAINTY_GRID_WIDTH` columns, cells centred on `linspace(0, W−1)`).
pub fn residual_grid(fit: &Fit, c: usize, width: u32, height: u32) -> Vec<Vec<Option<f64>>> {
    let gw = UNCERTAINTY_GRID_WIDTH;
    let gh = ((height as f64 / width as f64 * gw as f64).round() as usize).max(2);
    let du = (width as f64 - 1.0) / (gw - 1) as f64;
    let dv = (height as f64 - 1.0) / (gh - 1) as f64;
    let mut s2 = vec![vec![0.0; gw]; gh];
    let mut n = vec![vec![0usize; gw]; gh];
    for o in fit.meas.obs.iter().filter(|o| o.camera == c) {
        for k in 0..o.points.len() {
            if !o.inlier[k] {
                continue;
            }
            let q = o.points[k].1;
            let Some(r) =
                crate::problem::corner_residual(&fit.state, &fit.cfg, &fit.meas.board, o, k)
            else {
                continue;
            };
            let i = ((q[0] / du).round().max(0.0) as usize).min(gw - 1);
            let j = ((q[1] / dv).round().max(0.0) as usize).min(gh - 1);
            s2[j][i] += r[0] * r[0] + r[1] * r[1];
            n[j][i] += 1;
        }
    }
    s2.iter()
        .zip(&n)
        .map(|(sr, nr)| {
            sr.iter()
                .zip(nr)
                .map(|(&s, &k)| (k > 0).then(|| (s / (2 * k) as f64).sqrt()))
                .collect()
        })
        .collect()
}

fn grid_max(grid: &[Vec<Option<f64>>]) -> f64 {
    grid.iter()
        .flatten()
        .flatten()
        .copied()
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max)
}

/// The three maps of one camera.
#[derive(Clone, Debug, Serialize)]
pub struct CameraMaps {
    pub residual: MapScale,
    pub coverage: MapScale,
    pub uncertainty: Option<MapScale>,
}

/// Writes `camera-<id>-{residual,coverage,uncertainty}.png` into `dir`. Residual and
/// coverage scales run from 0 to the camera's own maximum; the uncertainty scale from 0 to
/// the worst σ where corners were observed, so unobserved areas saturate red.
pub fn write_camera_maps(
    dir: &Path,
    id: i64,
    fit: &Fit,
    c: usize,
    width: u32,
    height: u32,
    unc: Option<&UncertaintyMap>,
) -> Result<CameraMaps, ImageIoError> {
    let res = residual_grid(fit, c, width, height);
    let (gh, gw) = (res.len(), res.first().map_or(0, |r| r.len()));
    let scale = |file: String, min: f64, max: f64, unit: &'static str| MapScale {
        file,
        min,
        max,
        unit,
        colormap: "blue-cyan-green-yellow-red, grey = no value",
        grid_width: gw,
        grid_height: gh,
    };
    let f = format!("camera-{id}-residual.png");
    let res_max = grid_max(&res);
    write_heat_map(&dir.join(&f), &res, 0.0, res_max)?;
    let residual = scale(f, 0.0, res_max, "px (RMS per coordinate)");
    let cov_grid: Vec<Vec<Option<f64>>> = match unc {
        Some(u) => u
            .coverage
            .iter()
            .map(|r| r.iter().map(|&n| (n > 0).then_some(n as f64)).collect())
            .collect(),
        None => res
            .iter()
            .map(|r| r.iter().map(|v| v.map(|_| 1.0)).collect())
            .collect(),
    };
    let f = format!("camera-{id}-coverage.png");
    let cov_max = grid_max(&cov_grid);
    write_heat_map(&dir.join(&f), &cov_grid, 0.0, cov_max)?;
    let coverage = scale(f, 0.0, cov_max, "inlier corners per cell");
    let uncertainty = match unc {
        Some(u) => {
            let f = format!("camera-{id}-uncertainty.png");
            let hi = if u.sigma_worst_observed_px.is_finite() {
                u.sigma_worst_observed_px
            } else {
                grid_max(&u.sigma_px)
            };
            write_heat_map(&dir.join(&f), &u.sigma_px, 0.0, hi)?;
            Some(MapScale {
                grid_width: u.grid_width,
                grid_height: u.grid_height,
                ..scale(f, 0.0, hi, "px (projection σ at infinity, worst direction)")
            })
        }
        None => None,
    };
    Ok(CameraMaps {
        residual,
        coverage,
        uncertainty,
    })
}

/// Residuals of one camera in `report/residuals.json`: every corner of the final solve at its
/// observed position, inliers and rejected outliers apart (the vector-field figure).
#[derive(Clone, Debug, Serialize)]
pub struct CameraResiduals {
    pub id: i64,
    pub image_width: u32,
    pub image_height: u32,
    /// `[u, v, du, dv]`: observed corner (px) and residual, predicted − observed (px).
    pub inliers: Vec<[f64; 4]>,
    pub outliers: Vec<[f64; 4]>,
    /// `[frame id, RMS px per coordinate over the view's inliers, inliers]` per view.
    pub views: Vec<[f64; 3]>,
}

/// Positions are written to 0.01 px, residuals to 1e-5 px: finer than any corner noise and
/// small enough for tens of thousands of corners.
fn round_to(x: f64, step: f64) -> f64 {
    (x / step).round() * step
}

/// The residuals of camera index `c` (dataset id `id`) under the final solve; `frame_ids`
/// maps the solver's frame index to the dataset's frame id.
pub fn camera_residuals(
    fit: &Fit,
    c: usize,
    id: i64,
    frame_ids: &[i64],
    width: u32,
    height: u32,
) -> CameraResiduals {
    let mut out = CameraResiduals {
        id,
        image_width: width,
        image_height: height,
        inliers: Vec::new(),
        outliers: Vec::new(),
        views: Vec::new(),
    };
    for o in fit.meas.obs.iter().filter(|o| o.camera == c && !o.excluded) {
        let (mut s2, mut n) = (0.0, 0usize);
        for k in 0..o.points.len() {
            let Some(r) =
                crate::problem::corner_residual(&fit.state, &fit.cfg, &fit.meas.board, o, k)
            else {
                continue;
            };
            let q = o.points[k].1;
            let row = [
                round_to(q[0], 0.01),
                round_to(q[1], 0.01),
                round_to(r[0], 1e-5),
                round_to(r[1], 1e-5),
            ];
            if o.inlier[k] {
                s2 += r[0] * r[0] + r[1] * r[1];
                n += 1;
                out.inliers.push(row);
            } else {
                out.outliers.push(row);
            }
        }
        let frame = frame_ids.get(o.frame).copied().unwrap_or(o.frame as i64);
        let rms = if n > 0 {
            (s2 / (2 * n) as f64).sqrt()
        } else {
            f64::NAN
        };
        out.views
            .push([frame as f64, round_to(rms, 1e-6), n as f64]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_ends_and_heat_map_round_trip() {
        assert_eq!(ramp_rgb(0.0), [13, 13, 115]);
        assert_eq!(ramp_rgb(1.0), [217, 26, 13]);
        assert_eq!(ramp_rgb(f64::NAN), ramp_rgb(0.0));
        let dir = std::env::temp_dir().join(format!("parallax-heat-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let grid = vec![vec![Some(0.0), Some(2.0)], vec![None, Some(1.0)]];
        let p = dir.join("m.png");
        write_heat_map(&p, &grid, 0.0, 2.0).unwrap();
        let img = crate::detect::imageio::load_gray(&p).unwrap();
        assert_eq!((img.width, img.height), (2 * CELL_PX, 2 * CELL_PX));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
