//! Chessboard detection: saddle candidates → grid growth → sub-pixel refinement → ids.
//!
//! **Numbering.** Grid axes keep the image's handedness (board x along columns, y along rows,
//! x × y pointing into the scene: the camera looks at the printed face, as OpenCV numbers a
//! board seen from the front). The remaining ambiguity is a rotation of the grid:
//! * a fully visible `rows ≠ cols` board has two numberings (180° apart), a square one four;
//!   [`ChessboardOrientation::TopLeft`] (the default, what OpenCV users expect) takes the one
//!   whose corner 0 is nearest the image's top-left pixel. [`ChessboardOrientation::Colour`]
//!   uses the printed colours where they decide (rows + cols odd: the board has no 180°
//!   symmetry): the square between corners 0, 1, cols, cols+1 is black, as
//!   [`Target::reflectance`] prints it; this numbering is physical, so it agrees across
//!   cameras and frames. Symmetric boards fall back to TopLeft.
//! * a partial board is numbered with the same TopLeft rule for its visible grid, then placed
//!   on the board: along an axis where all corners are visible, or where a board edge is seen
//!   (one more row of squares, then white margin), the ids are absolute; otherwise the visible
//!   grid starts at the board's first row/column and the observation has `anchored = false`.
//!   Both ends of an axis looking like board edges (a contradiction) also leaves it
//!   unanchored, and so does a placement whose square colours contradict the print (the
//!   square with top-left corner (c, r) is black iff c + r is even): a placement one square
//!   off, or on an odd board 180° off, fails that. With [`ChessboardOrientation::Colour`]
//!   on an odd board, the colours also pick a partial view's 180° turn. Every rotation the
//!   visible grid fits is tried (both turns and, when it fits the board either way round,
//!   both axis assignments); if placements that pass these tests give different ids (beyond
//!   the board's own symmetries), the view is declined (`anchored = false`), not guessed.
//! * Grids are `BTreeMap`s, so every pass over cells (colour sums, pruning order, fallbacks)
//!   runs in cell order and a detection is the same on every run; with `HashMap`'s
//!   per-process order the choice between two passing placements changed from run to run.

use super::filter::GAUSS_RADIUS_SIGMAS;
use super::saddle::{
    gradients, local_maxima, refine_gradient, ring_test, saddle_response_into, Candidate,
    SaddleFit, SymmetryFit, REFINE_MAX_DRIFT_FRAC,
};
use super::{
    check_size, target_name, DetectError, Detector, GrayImage, Observation, PointObservation,
};
use crate::target::Target;
use std::collections::{BTreeMap, BTreeSet};

/// How to resolve the rotation ambiguity of a fully visible board (see the module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ChessboardOrientation {
    /// Corner 0 is the board corner nearest the image's top-left.
    #[default]
    TopLeft,
    /// Printed colours where they decide (rows + cols odd), else TopLeft.
    Colour,
}

/// The sub-pixel corner refinement.
///
/// Gradient is the default because it reproduces the published calibration of the real
/// Bouguet set within its quoted uncertainty (../shared/bench/real/REFERENCE.md: the same
/// OPENCV4 fit to our corners gives cx, cy = 302.985, 242.971 vs 303.137 ± 0.65,
/// 242.569 ± 0.59), which Symmetry does not (cy 243.541, 0.97 px off). Symmetry is the more
/// accurate extractor wherever exact truth exists (simulator renders: 0.016 vs 0.029 px at
/// 1 px blur; session calibrations 3–8× closer to truth) and leaves a smaller calibration
/// residual on the Bouguet set (0.096 vs 0.122 px per coordinate; polarity-alternating part
/// 0.017 vs 0.040 px; OpenCV's cornerSubPix 0.127 / 0.058), so the published calibration,
/// made from gradient-principle corners, may share their bias; which is right on real
/// images is not settled (`tests/detect_real.rs`, `real_bouguet_refinements_by_calibration_
/// residual`). `parallax calibrate --session … --corner-refinement symmetry` selects it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CornerRefinement {
    /// Gradient orthogonality (cornerSubPix's principle) over a window sized to the squares:
    /// insensitive to shading, closest to OpenCV's corners (0.05 px RMS on the real sets);
    /// the default (see above).
    #[default]
    Gradient,
    /// Point symmetry with a shading term: best on renders with exact truth (0.016 px at
    /// 1 px blur, 0.02 px at 55° tilt with distortion, where Gradient gives 0.029 / 0.08) and
    /// by calibration residual on real images (above); as cheap as Gradient (separable
    /// half-pixel resampling).
    Symmetry,
}

/// The chessboard detector.
#[derive(Clone, Debug, Default)]
pub struct ChessboardDetector {
    pub orientation: ChessboardOrientation,
    pub refinement: CornerRefinement,
}

/// Smoothing before the saddle response (px): suppresses pixel noise and JPEG blocking while
/// keeping squares of 6 px separable.
const RESPONSE_SIGMA_PX: f64 = 1.5;
/// Smoothing of the image the refinement samples (px): denoises, and makes bilinear
/// resampling nearly exact; point symmetry keeps it unbiased.
const REFINE_SIGMA_PX: f64 = 1.0;
/// Saddle responses below this fraction of the image's strongest are ignored: −det H scales
/// with contrast², so this keeps squares down to ~7 % of the best contrast.
const RESPONSE_FRAC: f32 = 0.005;
/// Non-maximum suppression radius (px); corners closer than this cannot be separated anyway.
const NMS_RADIUS_PX: usize = 3;
/// Ring radii tried in order (px): 4 suits squares ≥ 8 px, 2.5 foreshortened ones, 7 blurry
/// large squares.
const RING_RADII_PX: [f64; 3] = [4.0, 2.5, 7.0];
/// A ring contrast below this fraction of the image's range is texture, not a board.
const MIN_RING_CONTRAST_FRAC: f32 = 0.08;
/// Neighbours must lie within this angle of an edge direction (rad): perspective and
/// distortion bend the edges, ~5° ring quantisation on top.
const EDGE_ANGLE_TOL_RAD: f64 = 0.35;
/// Adjacent corners are at least this far apart (px).
const MIN_SPACING_PX: f64 = 3.0;
/// Opposite seed neighbours may differ in distance by this factor (strong perspective).
const SEED_RATIO_MAX: f64 = 1.8;
/// A grown corner must lie within this fraction of the local square size of its prediction;
/// quadratic extrapolation errs far less, a wrong corner is a whole square off.
const GROW_RADIUS_FRAC: f64 = 0.3;
/// Seeds tried per image before giving up (strongest responses first).
const MAX_SEEDS: usize = 60;
/// Refinement window radius as a fraction of the local square size: stays inside the four
/// squares around the corner.
const REFINE_WINDOW_FRAC: f64 = 0.35;
/// Refinement window radius bounds (px).
const REFINE_WINDOW_MIN_PX: f64 = 2.0;
const REFINE_WINDOW_MAX_PX: f64 = 7.0;
/// Crop margin for interpolation taps (2), the derivatives (1) and a pixel of rounding.
const CROP_TAPS_PX: isize = 4;
/// A crop smaller than this (a corner at the image's very edge) cannot hold a window.
const MIN_CROP_SIDE: u32 = 8;
/// A grown corner farther than this fraction of the local square size from its neighbours'
/// prediction is a wrong corner: growth accepted it within `GROW_RADIUS_FRAC` of a poorer
/// prediction; a wrong one is a whole square off.
const PRUNE_ERR_FRAC: f64 = 0.35;
/// Fewer complete cells than this cannot show a sheared grid reliably.
const MIN_CELLS_CHECKED: usize = 4;
/// A square's centre lies this fraction of the dark–light difference beyond the midpoint
/// (a sheared cell's centre sits on an edge, at the midpoint ± blur and noise).
const CELL_COLOUR_MARGIN_FRAC: f32 = 0.25;
/// Fraction of cells that must look like squares of the right colour: a few may be spoilt by
/// glare, vignetting or a grazing angle; a sheared grid gets about half.
const MIN_SQUARE_CELLS_FRAC: f64 = 0.9;
/// Fewest corners of a (partial) detection: below this a view constrains little and a false
/// grid in clutter becomes likely.
const MIN_CORNERS: usize = 8;
/// A board edge shows a margin row whose colour alternates by less than this fraction of the
/// square contrast (the board's interior alternates fully).
const EDGE_ALTERNATION_FRAC: f32 = 0.35;

type Cell = (i32, i32);
/// Selects the cells of one outer grid line.
type LinePredicate = Box<dyn Fn(&Cell) -> bool>;

impl Detector for ChessboardDetector {
    fn detect(
        &self,
        image: &GrayImage,
        target: &Target,
    ) -> Result<Option<Observation>, DetectError> {
        let Target::Chessboard { rows, cols, .. } = *target else {
            return Err(DetectError::WrongTarget {
                detector: "chessboard",
                target: target_name(target),
            });
        };
        check_size(image)?;
        let (rows, cols) = (rows as i32, cols as i32);
        let s = image.gaussian(RESPONSE_SIGMA_PX);
        let cands = candidates(&s);
        if cands.len() < MIN_CORNERS {
            return Ok(None);
        }
        let index = Buckets::new(&cands, image.width, image.height);
        let mut used = vec![false; cands.len()];
        let mut order: Vec<usize> = (0..cands.len()).collect();
        order.sort_by(|&a, &b| cands[b].response.total_cmp(&cands[a].response));
        let mut best: Option<BTreeMap<Cell, usize>> = None;
        for &seed in order.iter().take(MAX_SEEDS.min(order.len())) {
            if used[seed] {
                continue;
            }
            let Some(grid) = grow(seed, &cands, &index, &used, rows, cols, &s) else {
                continue;
            };
            for &c in grid.values() {
                used[c] = true;
            }
            if best.as_ref().is_none_or(|b| grid.len() > b.len()) {
                let full = grid.len() == (rows * cols) as usize;
                best = Some(grid);
                if full {
                    break;
                }
            }
        }
        let Some(grid) = best else {
            return Ok(None);
        };
        let refined = refine(image, &grid, &cands, self.refinement);
        if refined.len() < MIN_CORNERS {
            return Ok(None);
        }
        Ok(Some(self.number(&refined, &s, rows, cols, image)))
    }
}

thread_local! {
    /// The saddle response, kept per thread between images (see `saddle_response_into`).
    static RESPONSE: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

fn candidates(s: &GrayImage) -> Vec<Candidate> {
    RESPONSE.with_borrow_mut(|resp| {
        saddle_response_into(s, resp);
        candidates_from(s, resp)
    })
}

fn candidates_from(s: &GrayImage, resp: &[f32]) -> Vec<Candidate> {
    let (w, h) = (s.width as usize, s.height as usize);
    let max = resp.iter().cloned().fold(0.0f32, f32::max);
    if !(max > 0.0) {
        return Vec::new();
    }
    let (lo, hi) = s.min_max();
    let min_contrast = MIN_RING_CONTRAST_FRAC * (hi - lo);
    let fit = SaddleFit::new(2.0);
    let mut out = Vec::new();
    for i in local_maxima(resp, w, h, NMS_RADIUS_PX, RESPONSE_FRAC * max) {
        let (x, y) = (i % w, i / w);
        // Sub-pixel only to steer the ring test and growth: the final refinement starts here.
        let q = fit.step_at_pixel(s, x, y).unwrap_or([x as f64, y as f64]);
        for r in RING_RADII_PX {
            if !s.inside(q[0], q[1], r + 1.0) {
                continue;
            }
            if let Some((edges, contrast)) = ring_test(s, q, r) {
                if contrast >= min_contrast {
                    out.push(Candidate {
                        q,
                        response: resp[i],
                        edges,
                    });
                    break;
                }
            }
        }
    }
    out
}

/// A bucket grid over the candidates for radius queries.
struct Buckets {
    size: f64,
    nx: usize,
    ny: usize,
    cells: Vec<Vec<usize>>,
}

/// Bucket side (px): about one small square.
const BUCKET_PX: f64 = 16.0;

impl Buckets {
    fn new(c: &[Candidate], w: u32, h: u32) -> Self {
        let nx = (w as f64 / BUCKET_PX).ceil() as usize + 1;
        let ny = (h as f64 / BUCKET_PX).ceil() as usize + 1;
        let mut cells = vec![Vec::new(); nx * ny];
        for (k, cand) in c.iter().enumerate() {
            let (bx, by) = (
                (cand.q[0] / BUCKET_PX) as usize,
                (cand.q[1] / BUCKET_PX) as usize,
            );
            cells[by.min(ny - 1) * nx + bx.min(nx - 1)].push(k);
        }
        Buckets {
            size: BUCKET_PX,
            nx,
            ny,
            cells,
        }
    }

    /// Candidates within `r` of `q`.
    fn near(&self, q: [f64; 2], r: f64, mut f: impl FnMut(usize)) {
        let x0 = ((q[0] - r) / self.size).floor().max(0.0) as usize;
        let y0 = ((q[1] - r) / self.size).floor().max(0.0) as usize;
        let x1 = (((q[0] + r) / self.size).floor().max(0.0) as usize).min(self.nx - 1);
        let y1 = (((q[1] + r) / self.size).floor().max(0.0) as usize).min(self.ny - 1);
        for by in y0..=y1 {
            for bx in x0..=x1 {
                for &k in &self.cells[by * self.nx + bx] {
                    f(k);
                }
            }
        }
    }
}

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}
fn norm(a: [f64; 2]) -> f64 {
    a[0].hypot(a[1])
}
fn cross(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

/// Angle between the line direction `d` and the nearest of the candidate's edge lines.
fn edge_misalignment(c: &Candidate, d: [f64; 2]) -> f64 {
    let a = d[1].atan2(d[0]).rem_euclid(std::f64::consts::PI);
    c.edges
        .iter()
        .map(|&e| {
            let x = (a - e).abs();
            x.min(std::f64::consts::PI - x)
        })
        .fold(f64::INFINITY, f64::min)
}

/// Nearest candidate from `c` along direction `u` (unit), sharing that edge line.
fn neighbour_along(
    c: usize,
    u: [f64; 2],
    cands: &[Candidate],
    index: &Buckets,
    used: &[bool],
    max_dist: f64,
) -> Option<(usize, f64)> {
    let q = cands[c].q;
    let mut best: Option<(usize, f64)> = None;
    index.near(q, max_dist, |k| {
        if k == c || used[k] {
            return;
        }
        let d = sub(cands[k].q, q);
        let dist = norm(d);
        if dist < MIN_SPACING_PX || dist > max_dist {
            return;
        }
        let cosang = (d[0] * u[0] + d[1] * u[1]) / dist;
        if cosang < EDGE_ANGLE_TOL_RAD.cos() {
            return;
        }
        if edge_misalignment(&cands[k], d) > EDGE_ANGLE_TOL_RAD {
            return;
        }
        if best.is_none_or(|(_, bd)| dist < bd) {
            best = Some((k, dist));
        }
    });
    best
}

/// Seeds a cross of five corners at `seed` and grows the grid from it.
#[allow(clippy::too_many_arguments)]
fn grow(
    seed: usize,
    cands: &[Candidate],
    index: &Buckets,
    used: &[bool],
    rows: i32,
    cols: i32,
    s: &GrayImage,
) -> Option<BTreeMap<Cell, usize>> {
    let c = &cands[seed];
    // Seed neighbours are at most a few squares' worth away; bound the search cost.
    let max_dist = 120.0f64;
    let mut arms = [(0usize, 0.0f64); 4];
    for (k, arm) in arms.iter_mut().enumerate() {
        let e = c.edges[k / 2];
        let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
        let u = [sign * e.cos(), sign * e.sin()];
        *arm = neighbour_along(seed, u, cands, index, used, max_dist)?;
    }
    for pair in [(0, 1), (2, 3)] {
        let ratio = arms[pair.0].1 / arms[pair.1].1;
        if !(ratio < SEED_RATIO_MAX && ratio > 1.0 / SEED_RATIO_MAX) {
            return None;
        }
    }
    let mut grid: BTreeMap<Cell, usize> = BTreeMap::new();
    grid.insert((0, 0), seed);
    let (a, b) = (sub(cands[arms[0].0].q, c.q), sub(cands[arms[2].0].q, c.q));
    let flip = if cross(a, b) > 0.0 { 1 } else { -1 };
    grid.insert((1, 0), arms[0].0);
    grid.insert((-1, 0), arms[1].0);
    grid.insert((0, flip), arms[2].0);
    grid.insert((0, -flip), arms[3].0);
    let mut taken: Vec<bool> = used.to_vec();
    for &k in grid.values() {
        taken[k] = true;
    }
    loop {
        let mut added = false;
        let frontier: BTreeSet<Cell> = grid
            .keys()
            .flat_map(|&(i, j)| [(i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)])
            .filter(|cell| !grid.contains_key(cell))
            .collect();
        for cell in frontier {
            if !fits(&grid, cell, rows + 1, cols + 1) {
                continue;
            }
            let Some((pred, step)) = predict(&grid, cands, cell) else {
                continue;
            };
            let radius = GROW_RADIUS_FRAC * step;
            let mut best: Option<(usize, f64)> = None;
            index.near(pred, radius, |k| {
                if taken[k] {
                    return;
                }
                let d = norm(sub(cands[k].q, pred));
                if d <= radius && best.is_none_or(|(_, bd)| d < bd) {
                    best = Some((k, d));
                }
            });
            let Some((k, _)) = best else { continue };
            // The new corner must sit on the edge lines to its grid neighbours.
            let aligned = [(1, 0), (-1, 0), (0, 1), (0, -1)].iter().all(|&(di, dj)| {
                grid.get(&(cell.0 + di, cell.1 + dj)).is_none_or(|&n| {
                    edge_misalignment(&cands[k], sub(cands[n].q, cands[k].q)) <= EDGE_ANGLE_TOL_RAD
                })
            });
            if !aligned {
                continue;
            }
            grid.insert(cell, k);
            taken[k] = true;
            added = true;
        }
        if !added {
            break;
        }
    }
    trim_to_board(&mut grid, rows, cols);
    prune_inconsistent(&mut grid, cands);
    trim_to_board(&mut grid, rows, cols);
    (grid.len() >= MIN_CORNERS && cells_are_squares(&grid, cands, s)).then_some(grid)
}

/// Removes corners that disagree with what their grid neighbours predict, worst first.
/// Growth accepts a corner on the prediction of the neighbours present at that moment; at a
/// strongly foreshortened far end, where the real corner is too blurred to be a candidate,
/// the next corner along the line can fall inside that radius, and later cells predicted
/// from it inherit the error. Once grown, every corner has its full neighbourhood to be
/// checked against.
///
/// A corner's disagreement is the median of its single predictions' errors, not the error
/// of their mean: two wrong corners side by side (a line that skipped the same missing
/// corner in two adjacent rows) predict each other, and their mean pulls a wrong corner's
/// prediction towards it by half a square, enough to pass; the predictions from the right
/// corners still miss it by a square, and they are the majority. Cells are visited in
/// order and ties go to the first.
fn prune_inconsistent(grid: &mut BTreeMap<Cell, usize>, cands: &[Candidate]) {
    loop {
        let mut worst: Option<(Cell, f64)> = None;
        let cells: Vec<(Cell, usize)> = grid.iter().map(|(&c, &k)| (c, k)).collect();
        for (cell, k) in cells {
            grid.remove(&cell);
            if let Some((preds, step)) = predictions(grid, cands, cell) {
                let mut errs: Vec<f64> = preds.iter().map(|&p| norm(sub(cands[k].q, p))).collect();
                errs.sort_unstable_by(f64::total_cmp);
                let m = errs.len() / 2;
                let median = if errs.len() % 2 == 1 {
                    errs[m]
                } else {
                    0.5 * (errs[m - 1] + errs[m])
                };
                let err = median / step.max(MIN_SPACING_PX);
                if err > PRUNE_ERR_FRAC && worst.is_none_or(|(_, e)| err > e) {
                    worst = Some((cell, err));
                }
            }
            grid.insert(cell, k);
        }
        let Some((cell, _)) = worst else { break };
        grid.remove(&cell);
    }
}

/// Whether the grid's cells are the board's squares. Under strong foreshortening a square's
/// short diagonal can be shorter than its long side and within the edge-angle tolerance of
/// it, so growth can follow a sheared lattice basis (board steps (1, 0) and (−1, 1)): every
/// corner is a real corner, the lattice is complete, but the ids are wrong. The centre of a
/// true cell is a square's centre (clearly dark or light, alternating as on a chessboard);
/// the centre of a sheared cell lies on a square edge (mid grey).
fn cells_are_squares(grid: &BTreeMap<Cell, usize>, cands: &[Candidate], s: &GrayImage) -> bool {
    let mut vals: Vec<(f32, bool)> = Vec::new();
    for &(i, j) in grid.keys() {
        let quad = [(i, j), (i + 1, j), (i, j + 1), (i + 1, j + 1)].map(|c| grid.get(&c));
        if let [Some(&a), Some(&b), Some(&c), Some(&d)] = quad {
            let q = [a, b, c, d].map(|k| cands[k].q);
            let x = 0.25 * (q[0][0] + q[1][0] + q[2][0] + q[3][0]);
            let y = 0.25 * (q[0][1] + q[1][1] + q[2][1] + q[3][1]);
            vals.push((s.sample(x, y), (i + j).rem_euclid(2) == 0));
        }
    }
    if vals.len() < MIN_CELLS_CHECKED {
        // Too few complete cells to judge (a thin strip): the seed's arms were checked.
        return true;
    }
    let mean = |even: bool| {
        let v: Vec<f32> = vals.iter().filter(|c| c.1 == even).map(|c| c.0).collect();
        v.iter().sum::<f32>() / v.len().max(1) as f32
    };
    let (m_even, m_odd) = (mean(true), mean(false));
    let (dark_even, contrast) = (m_even < m_odd, (m_even - m_odd).abs());
    let mid = 0.5 * (m_even + m_odd);
    let margin = CELL_COLOUR_MARGIN_FRAC * contrast;
    let good = vals
        .iter()
        .filter(|&&(v, even)| {
            let dark = even == dark_even;
            if dark {
                v < mid - margin
            } else {
                v > mid + margin
            }
        })
        .count();
    contrast > 0.0 && good as f64 >= MIN_SQUARE_CELLS_FRAC * vals.len() as f64
}

/// Growth may pick up a stray X-like junction just outside the board (a thin white margin
/// against a dark frame looks like one), which would block the board's real outer line by
/// the size limit. So growth allows one extra line, then dangling cells (fewer than two grid
/// neighbours) are pruned and, while the grid exceeds the board, its sparsest outer line goes.
fn trim_to_board(grid: &mut BTreeMap<Cell, usize>, rows: i32, cols: i32) {
    loop {
        let dangling: Vec<Cell> = grid
            .keys()
            .filter(|&&(i, j)| {
                [(1, 0), (-1, 0), (0, 1), (0, -1)]
                    .iter()
                    .filter(|&&(di, dj)| grid.contains_key(&(i + di, j + dj)))
                    .count()
                    < 2
            })
            .copied()
            .collect();
        if dangling.is_empty() {
            break;
        }
        for c in dangling {
            grid.remove(&c);
        }
    }
    while !grid.is_empty() {
        let (i0, i1, j0, j1) = extents(grid.keys());
        let (ni, nj) = (i1 - i0 + 1, j1 - j0 + 1);
        if (ni <= cols && nj <= rows) || (ni <= rows && nj <= cols) {
            break;
        }
        let count = |f: &dyn Fn(&Cell) -> bool| grid.keys().filter(|c| f(c)).count();
        let lines: [(usize, LinePredicate); 4] = [
            (count(&|c| c.0 == i0), Box::new(move |c: &Cell| c.0 == i0)),
            (count(&|c| c.0 == i1), Box::new(move |c: &Cell| c.0 == i1)),
            (count(&|c| c.1 == j0), Box::new(move |c: &Cell| c.1 == j0)),
            (count(&|c| c.1 == j1), Box::new(move |c: &Cell| c.1 == j1)),
        ];
        // Only lines along an axis that is too long for either board orientation qualify.
        let too_long_i = (ni > cols.max(rows)) || (nj > cols.min(rows) && ni > cols.min(rows));
        let too_long_j = (nj > cols.max(rows)) || (ni > cols.min(rows) && nj > cols.min(rows));
        let Some((_, f)) = lines
            .iter()
            .enumerate()
            .filter(|(k, _)| if *k < 2 { too_long_i } else { too_long_j })
            .map(|(_, l)| l)
            .min_by_key(|l| l.0)
        else {
            break;
        };
        grid.retain(|c, _| !f(c));
    }
}

/// Bounding extents of the grid's cells.
fn extents<'a>(cells: impl Iterator<Item = &'a Cell>) -> (i32, i32, i32, i32) {
    cells.fold(
        (i32::MAX, i32::MIN, i32::MAX, i32::MIN),
        |(a, b, c, d), &(i, j)| (a.min(i), b.max(i), c.min(j), d.max(j)),
    )
}

/// Whether adding `cell` keeps the grid small enough to be (part of) the board.
fn fits(grid: &BTreeMap<Cell, usize>, cell: Cell, rows: i32, cols: i32) -> bool {
    let (i0, i1, j0, j1) = extents(grid.keys().chain(std::iter::once(&cell)));
    let (ni, nj) = (i1 - i0 + 1, j1 - j0 + 1);
    (ni <= cols && nj <= rows) || (ni <= rows && nj <= cols)
}

/// Predicted position of `cell` from assigned neighbours: extrapolation along rows/columns
/// (quadratic with three points, so lens distortion's curvature is followed) and
/// parallelograms. Returns the mean prediction and the local square size.
fn predict(
    grid: &BTreeMap<Cell, usize>,
    cands: &[Candidate],
    cell: Cell,
) -> Option<([f64; 2], f64)> {
    let (preds, step) = predictions(grid, cands, cell)?;
    let n = preds.len() as f64;
    let mean = [
        preds.iter().map(|q| q[0]).sum::<f64>() / n,
        preds.iter().map(|q| q[1]).sum::<f64>() / n,
    ];
    Some((mean, step))
}

/// Every single prediction of `cell` [`predict`] averages, and the local square size (the
/// smallest step a prediction makes); `None` without any.
fn predictions(
    grid: &BTreeMap<Cell, usize>,
    cands: &[Candidate],
    cell: Cell,
) -> Option<(Vec<[f64; 2]>, f64)> {
    let p = |c: Cell| grid.get(&c).map(|&k| cands[k].q);
    let mut preds: Vec<[f64; 2]> = Vec::new();
    let mut steps: Vec<f64> = Vec::new();
    let dirs = [(1, 0), (-1, 0), (0, 1), (0, -1)];
    for &(di, dj) in &dirs {
        let at = |n: i32| p((cell.0 - n * di, cell.1 - n * dj));
        if let (Some(p1), Some(p2)) = (at(1), at(2)) {
            let pr = if let Some(p3) = at(3) {
                [
                    3.0 * p1[0] - 3.0 * p2[0] + p3[0],
                    3.0 * p1[1] - 3.0 * p2[1] + p3[1],
                ]
            } else {
                [2.0 * p1[0] - p2[0], 2.0 * p1[1] - p2[1]]
            };
            steps.push(norm(sub(pr, p1)));
            preds.push(pr);
        }
    }
    for &(di, dj) in &dirs[..2] {
        for &(ei, ej) in &dirs[2..] {
            let a = p((cell.0 - di, cell.1 - dj));
            let b = p((cell.0 - ei, cell.1 - ej));
            let d = p((cell.0 - di - ei, cell.1 - dj - ej));
            if let (Some(a), Some(b), Some(d)) = (a, b, d) {
                let pr = [a[0] + b[0] - d[0], a[1] + b[1] - d[1]];
                steps.push(norm(sub(pr, a)).min(norm(sub(pr, b))));
                preds.push(pr);
            }
        }
    }
    if preds.is_empty() {
        return None;
    }
    let step = steps.iter().cloned().fold(f64::INFINITY, f64::min);
    Some((preds, step))
}

/// Sub-pixel refinement of every grid corner with a window sized to its squares. Corners
/// whose refinement fails are dropped.
///
/// Each corner is refined on its own crop of the image, smoothed there: the crops of a board
/// cover a small fraction of the image, so this is much cheaper than smoothing (and
/// differentiating) the whole image, and exact: the crop's margin keeps every sample the
/// refinement reads further than the blur's reach from a cut edge (at the image's own edges
/// the crop's clamping is the whole image's).
fn refine(
    image: &GrayImage,
    grid: &BTreeMap<Cell, usize>,
    cands: &[Candidate],
    method: CornerRefinement,
) -> BTreeMap<Cell, [f64; 2]> {
    let blur_reach = (GAUSS_RADIUS_SIGMAS * REFINE_SIGMA_PX).ceil() as isize;
    let mut fits: BTreeMap<u32, SymmetryFit> = BTreeMap::new();
    let mut out = BTreeMap::new();
    for (&cell, &k) in grid {
        let q = cands[k].q;
        let step = [(1, 0), (-1, 0), (0, 1), (0, -1)]
            .iter()
            .filter_map(|&(di, dj)| grid.get(&(cell.0 + di, cell.1 + dj)))
            .map(|&n| norm(sub(cands[n].q, q)))
            .fold(f64::INFINITY, f64::min);
        let r = (REFINE_WINDOW_FRAC * step).clamp(REFINE_WINDOW_MIN_PX, REFINE_WINDOW_MAX_PX);
        // Window, the largest drift a refinement may make, interpolation taps and
        // derivatives, then the blur's reach.
        let reach = r.ceil() as isize
            + (REFINE_MAX_DRIFT_FRAC * r.max(2.0)).ceil() as isize
            + CROP_TAPS_PX
            + blur_reach;
        let (cx, cy) = (q[0].round() as isize, q[1].round() as isize);
        let side = (2 * reach + 1) as usize;
        let (crop, origin) = image.crop(cx - reach, cy - reach, side, side);
        if crop.width < MIN_CROP_SIDE || crop.height < MIN_CROP_SIDE {
            continue;
        }
        let s = crop.gaussian(REFINE_SIGMA_PX);
        let (ox, oy) = (origin[0] as f64, origin[1] as f64);
        let q_in_crop = [q[0] - ox, q[1] - oy];
        let refined = match method {
            CornerRefinement::Gradient => {
                let grad = gradients(&s);
                refine_gradient(&grad, s.width as usize, s.height as usize, q_in_crop, r)
            }
            CornerRefinement::Symmetry => {
                // Quantise the radius to quarter pixels so fits are shared.
                let key = (r * 4.0).round() as u32;
                fits.entry(key)
                    .or_insert_with(|| SymmetryFit::new(key as f64 / 4.0))
                    .refine(&s, q_in_crop)
            }
        };
        if let Some(qr) = refined {
            out.insert(cell, [qr[0] + ox, qr[1] + oy]);
        }
    }
    out
}

/// The four grid rotations that keep handedness: (a, b) in extents (na, nb) → (col, row).
fn rotate(rot: u8, a: i32, b: i32, na: i32, nb: i32) -> (i32, i32) {
    match rot {
        0 => (a, b),
        1 => (nb - 1 - b, a),
        2 => (na - 1 - a, nb - 1 - b),
        _ => (b, na - 1 - a),
    }
}

impl ChessboardDetector {
    fn number(
        &self,
        grid: &BTreeMap<Cell, [f64; 2]>,
        s: &GrayImage,
        rows: i32,
        cols: i32,
        image: &GrayImage,
    ) -> Observation {
        let (i0, i1, j0, j1) = extents(grid.keys());
        let (na, nb) = (i1 - i0 + 1, j1 - j0 + 1);
        let local: BTreeMap<Cell, [f64; 2]> = grid
            .iter()
            .map(|(&(i, j), &q)| ((i - i0, j - j0), q))
            .collect();
        let dims = |rot: u8| {
            if rot.is_multiple_of(2) {
                (na, nb)
            } else {
                (nb, na)
            }
        };
        let valid: Vec<u8> = (0..4u8)
            .filter(|&r| {
                let (nc, nr) = dims(r);
                nc <= cols && nr <= rows
            })
            .collect();
        // Position of grid-corner (col 0, row 0) under a rotation: the extreme cell, or the
        // parallelogram estimate when that corner itself is missing.
        let corner0 = |rot: u8| -> [f64; 2] {
            let (nc, nr) = dims(rot);
            let inv = |c: i32, r: i32| {
                (0..na)
                    .flat_map(|a| (0..nb).map(move |b| (a, b)))
                    .find(|&(a, b)| rotate(rot, a, b, na, nb) == (c, r))
            };
            for (c, r) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                if c < nc && r < nr {
                    if let Some(q) = inv(c, r).and_then(|cell| local.get(&cell)) {
                        return *q;
                    }
                }
            }
            local.values().next().copied().unwrap_or([0.0, 0.0])
        };
        let top_left = |rots: &[u8]| -> u8 {
            rots.iter()
                .copied()
                .min_by(|&x, &y| {
                    let (a, b) = (corner0(x), corner0(y));
                    (a[0] + a[1]).total_cmp(&(b[0] + b[1]))
                })
                .unwrap_or(0)
        };
        let full = local.len() == (rows * cols) as usize;
        let mut rot = top_left(&valid);
        if full && self.orientation == ChessboardOrientation::Colour && (rows + cols) % 2 == 1 {
            // The square between corners 0, 1, cols, cols+1 is black in the target's print.
            let square_centre = |rot: u8, c: i32, r: i32| -> Option<[f64; 2]> {
                let mut acc = [0.0, 0.0];
                for (dc, dr) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let cell = (0..na)
                        .flat_map(|a| (0..nb).map(move |b| (a, b)))
                        .find(|&(a, b)| rotate(rot, a, b, na, nb) == (c + dc, r + dr))?;
                    let q = local.get(&cell)?;
                    acc = [acc[0] + 0.25 * q[0], acc[1] + 0.25 * q[1]];
                }
                Some(acc)
            };
            let darkness = |rot: u8| -> f32 {
                match (square_centre(rot, 0, 0), square_centre(rot, 1, 0)) {
                    (Some(b), Some(w)) => s.sample(w[0], w[1]) - s.sample(b[0], b[1]),
                    _ => 0.0,
                }
            };
            if let Some(&r) = valid
                .iter()
                .max_by(|&&x, &&y| darkness(x).total_cmp(&darkness(y)))
            {
                rot = r;
            }
        }
        // A placement: the rotation, then each axis's offset from a seen board edge. It
        // must also match the print: the square whose top-left corner is board corner
        // (c, r) is black iff c + r is even, so a placement one square off (or, on a board
        // with rows + cols odd, 180° off) contradicts the colours.
        // TopLeft numbers an odd board regardless of its colours (it may be the 180° turn of
        // the print, whose parity is the opposite): only ask for clear colours.
        let free_turn =
            self.orientation == ChessboardOrientation::TopLeft && (rows + cols) % 2 == 1;
        let place = |rot: u8| -> Placement {
            let (nc, nr) = dims(rot);
            let board: BTreeMap<Cell, [f64; 2]> = local
                .iter()
                .map(|(&(a, b), &q)| (rotate(rot, a, b, na, nb), q))
                .collect();
            let (off_c, anchored_c) = anchor(&board, nc, cols, true, s, image);
            let (off_r, anchored_r) = anchor(&board, nr, rows, false, s, image);
            let parity = colour_parity(&board, s);
            let colours_agree = parity
                .is_some_and(|even_dark| free_turn || even_dark == ((off_c + off_r) % 2 == 0));
            (
                board,
                off_c,
                off_r,
                anchored_c && anchored_r && colours_agree,
            )
        };
        let mut placed = place(rot);
        if !full {
            // Every rotation that fits is a candidate placement, both turns and (where the
            // visible grid fits the board either way round) both axis assignments: a partial
            // view whose far edges are cut by the image can pass the edge and colour tests
            // under two of them. It is anchored only when every placement that passes gives
            // each corner the same id, up to the board's symmetries; otherwise the evidence
            // does not decide and the view is declined rather than guessed.
            //
            // Ids of the visible grid's cells, in the grid's own cell order.
            let ids = |r: u8, p: &Placement| -> Vec<i32> {
                local
                    .keys()
                    .map(|&(a, b)| {
                        let (c, row) = rotate(r, a, b, na, nb);
                        (row + p.2) * cols + c + p.1
                    })
                    .collect()
            };
            let mut passing: Vec<(u8, Placement)> = valid
                .iter()
                .map(|&r| (r, place(r)))
                .filter(|(_, p)| p.3)
                .collect();
            let canon: Vec<Vec<i32>> = passing
                .iter()
                .map(|(r, p)| canonical_ids(ids(*r, p), rows, cols, free_turn))
                .collect();
            if canon.windows(2).all(|w| w[0] == w[1]) {
                // TopLeft's rotation where it passes, so symmetric boards keep its numbering.
                let k = passing.iter().position(|(r, _)| *r == rot).unwrap_or(0);
                if k < passing.len() {
                    placed = passing.swap_remove(k).1;
                }
            } else {
                placed.3 = false;
            }
        }
        let (board, off_c, off_r, anchored) = placed;
        let mut points: Vec<PointObservation> = board
            .iter()
            .map(|(&(c, r), &q)| PointObservation {
                id: ((r + off_r) * cols + c + off_c) as usize,
                q,
            })
            .collect();
        points.sort_by_key(|p| p.id);
        Observation { points, anchored }
    }
}

/// A placement of the visible grid on the board: corners by board cell, column and row
/// offsets, whether anchored.
type Placement = (BTreeMap<Cell, [f64; 2]>, i32, i32, bool);

/// The least (lexicographically) of an id list's images under the board's symmetries that
/// keep handedness: 180° where the print does not tell it apart (rows + cols even, or
/// `free_turn`), ±90° on square boards. Two numberings are the same up to symmetry iff their
/// canonical lists are equal.
fn canonical_ids(ids: Vec<i32>, rows: i32, cols: i32, free_turn: bool) -> Vec<i32> {
    let n = rows * cols;
    let turn = |id: i32| n - 1 - id;
    let quarter = |id: i32| (id % cols) * cols + (cols - 1 - id / cols);
    let mut images: Vec<Vec<i32>> = Vec::new();
    if (rows + cols) % 2 == 0 || free_turn {
        images.push(ids.iter().map(|&i| turn(i)).collect());
    }
    if rows == cols {
        let q: Vec<i32> = ids.iter().map(|&i| quarter(i)).collect();
        images.push(q.iter().map(|&i| turn(i)).collect());
        images.push(q);
    }
    images.into_iter().fold(ids, |best, v| best.min(v))
}

/// Whether the squares whose top-left corner (c, r) of the visible grid has c + r even are the
/// dark ones: `None` when the cells' colours do not clearly say (too few cells, or the
/// two classes too close for the print's contrast).
fn colour_parity(board: &BTreeMap<Cell, [f64; 2]>, s: &GrayImage) -> Option<bool> {
    let (mut sum, mut n) = ([0.0f32; 2], [0usize; 2]);
    let mut vals = Vec::new();
    for &(c, r) in board.keys() {
        let quad = [(c, r), (c + 1, r), (c, r + 1), (c + 1, r + 1)].map(|k| board.get(&k));
        if let [Some(a), Some(b), Some(d), Some(e)] = quad {
            let x = 0.25 * (a[0] + b[0] + d[0] + e[0]);
            let y = 0.25 * (a[1] + b[1] + d[1] + e[1]);
            let v = s.sample(x, y);
            let k = (c + r).rem_euclid(2) as usize;
            sum[k] += v;
            n[k] += 1;
            vals.push((v, k));
        }
    }
    if n[0] == 0 || n[1] == 0 {
        return None;
    }
    let (m0, m1) = (sum[0] / n[0] as f32, sum[1] / n[1] as f32);
    let mid = 0.5 * (m0 + m1);
    let margin = CELL_COLOUR_MARGIN_FRAC * (m0 - m1).abs();
    // Every cell must be on its class's side: a sheared or shifted grid mixes them.
    let consistent = vals.iter().filter(|&&(v, k)| {
        let dark = (k == 0) == (m0 < m1);
        if dark {
            v < mid - margin
        } else {
            v > mid + margin
        }
    });
    (consistent.count() as f64 >= MIN_SQUARE_CELLS_FRAC * vals.len() as f64).then_some(m0 < m1)
}

/// Offset of the visible grid along one board axis (`along_cols`: the column index) and
/// whether it is certain.
fn anchor(
    board: &BTreeMap<Cell, [f64; 2]>,
    n_visible: i32,
    n_board: i32,
    along_cols: bool,
    s: &GrayImage,
    image: &GrayImage,
) -> (i32, bool) {
    if n_visible >= n_board {
        return (0, true);
    }
    // Both ends looking like board edges while fewer lines than the board's are visible is
    // a contradiction: neither is trusted.
    match (
        is_board_edge(board, along_cols, true, s, image),
        is_board_edge(board, along_cols, false, s, image),
    ) {
        (true, false) => (0, true),
        (false, true) => (n_board - n_visible, true),
        _ => (0, false),
    }
}

/// Whether the grid's first (`low`) or last line along an axis is the board's outer corner
/// line: beyond it, one row of squares (alternating colours), then white margin (uniform).
fn is_board_edge(
    board: &BTreeMap<Cell, [f64; 2]>,
    along_cols: bool,
    low: bool,
    s: &GrayImage,
    image: &GrayImage,
) -> bool {
    let key = |c: &Cell| if along_cols { c.0 } else { c.1 };
    let other = |c: &Cell| if along_cols { c.1 } else { c.0 };
    let lines: Vec<i32> = board.keys().map(key).collect();
    let edge = if low {
        lines.iter().copied().min()
    } else {
        lines.iter().copied().max()
    };
    let Some(edge) = edge else { return false };
    let inner = if low { edge + 1 } else { edge - 1 };
    let mk = |line: i32, t: i32| if along_cols { (line, t) } else { (t, line) };
    // Pairs of consecutive edge corners with their inward neighbours.
    let mut ts: Vec<i32> = board.keys().filter(|c| key(c) == edge).map(other).collect();
    ts.sort_unstable();
    let mut near = Vec::new();
    let mut far = Vec::new();
    for t in ts.windows(2).filter(|w| w[1] == w[0] + 1).map(|w| w[0]) {
        let (Some(a), Some(b), Some(ai), Some(bi)) = (
            board.get(&mk(edge, t)),
            board.get(&mk(edge, t + 1)),
            board.get(&mk(inner, t)),
            board.get(&mk(inner, t + 1)),
        ) else {
            continue;
        };
        let mid = [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1])];
        let mid_in = [0.5 * (ai[0] + bi[0]), 0.5 * (ai[1] + bi[1])];
        let out = sub(mid, mid_in);
        let p_near = [mid[0] + 0.5 * out[0], mid[1] + 0.5 * out[1]];
        let p_far = [mid[0] + 1.5 * out[0], mid[1] + 1.5 * out[1]];
        if !image.inside(p_far[0], p_far[1], 1.0) {
            return false;
        }
        near.push(s.sample(p_near[0], p_near[1]));
        far.push(s.sample(p_far[0], p_far[1]));
    }
    if near.len() < 2 {
        return false;
    }
    let alternation =
        |v: &[f32]| v.windows(2).map(|w| (w[1] - w[0]).abs()).sum::<f32>() / (v.len() - 1) as f32;
    let contrast = alternation(&near);
    let hi = near.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    let lo = near.iter().cloned().fold(f32::INFINITY, f32::min);
    let far_mean = far.iter().sum::<f32>() / far.len() as f32;
    contrast > 0.0
        && alternation(&far) < EDGE_ALTERNATION_FRAC * contrast
        && far_mean > lo + 0.5 * (hi - lo)
}
