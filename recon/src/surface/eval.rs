//! Geometry accuracy against analytic ground truth: points sampled on the true surfaces that a
//! training camera sees, points sampled on the mesh by area, Chamfer distance both ways (mean
//! and 95th percentile, metres and voxels), normal consistency, and the same restricted to the
//! concave regions (true points near a second solid: where boxes and the sphere meet the floor
//! — creases no silhouette shows).

use glam::DVec3;
use parallax_core::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::camera::Camera;
use crate::scene::{ProceduralScene, Solid};

use super::mesh::Mesh;

/// A point on a true surface with its outward normal.
#[derive(Clone, Copy, Debug)]
pub struct TruthPoint {
    pub p: [f64; 3],
    pub n: [f64; 3],
    /// Near a second solid (a concave crease).
    pub concave: bool,
    /// On the wall of a dent ([`Solid::DentedBox`]): a concave region of one solid that no
    /// silhouette reveals.
    pub dent: bool,
}

/// Signed distance of a solid (negative inside) and its gradient.
pub fn solid_sdf(s: &Solid, p: DVec3) -> (f64, DVec3) {
    match *s {
        Solid::Sphere { centre, radius } => {
            let q = p - DVec3::from_array(centre);
            let l = q.length();
            (l - radius, if l > 0.0 { q / l } else { DVec3::Z })
        }
        Solid::Box { min, max } => {
            let (lo, hi) = (DVec3::from_array(min), DVec3::from_array(max));
            let c = 0.5 * (lo + hi);
            let h = 0.5 * (hi - lo);
            let q = p - c;
            let d = q.abs() - h;
            let out = d.max(DVec3::ZERO);
            if out.length() > 0.0 {
                let g = DVec3::new(
                    out.x * q.x.signum(),
                    out.y * q.y.signum(),
                    out.z * q.z.signum(),
                );
                (out.length(), g / out.length())
            } else {
                let k = if d.x >= d.y && d.x >= d.z {
                    0
                } else if d.y >= d.z {
                    1
                } else {
                    2
                };
                let mut g = DVec3::ZERO;
                g[k] = q[k].signum();
                (d[k], g)
            }
        }
        Solid::DentedBox {
            min,
            max,
            dent_centre,
            dent_radius,
        } => {
            // max(box, -ball): exact sign and zero set; a distance bound elsewhere.
            let (b, gb) = solid_sdf(&Solid::Box { min, max }, p);
            let (s, gs) = solid_sdf(
                &Solid::Sphere {
                    centre: dent_centre,
                    radius: dent_radius,
                },
                p,
            );
            if -s > b {
                (-s, -gs)
            } else {
                (b, gb)
            }
        }
    }
}

/// Surface samples of one solid about `spacing_m` apart (a lattice on each box face, a
/// Fibonacci spiral on a sphere), with outward normals and whether each lies on a dent's wall.
fn solid_samples(s: &Solid, spacing_m: f64) -> Vec<(DVec3, DVec3, bool)> {
    let mut out = Vec::new();
    match *s {
        Solid::DentedBox {
            min,
            max,
            dent_centre,
            dent_radius,
        } => {
            let bx = Solid::Box { min, max };
            let ball = Solid::Sphere {
                centre: dent_centre,
                radius: dent_radius,
            };
            // Box faces outside the ball, and the ball's surface inside the box (its outward
            // normal flipped: the solid lies outside the ball).
            for (p, n, _) in solid_samples(&bx, spacing_m) {
                if solid_sdf(&ball, p).0 >= 0.0 {
                    out.push((p, n, false));
                }
            }
            for (p, n, _) in solid_samples(&ball, spacing_m) {
                if solid_sdf(&bx, p).0 < 0.0 {
                    out.push((p, -n, true));
                }
            }
        }
        Solid::Sphere { centre, radius } => {
            let c = DVec3::from_array(centre);
            let n = ((4.0 * std::f64::consts::PI * radius * radius) / (spacing_m * spacing_m))
                .ceil() as usize;
            let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
            for i in 0..n {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - z * z).sqrt();
                let a = golden * i as f64;
                let nrm = DVec3::new(r * a.cos(), r * a.sin(), z);
                out.push((c + radius * nrm, nrm, false));
            }
        }
        Solid::Box { min, max } => {
            for k in 0..3 {
                let (u, v) = ((k + 1) % 3, (k + 2) % 3);
                let nu = ((max[u] - min[u]) / spacing_m).ceil().max(1.0) as usize;
                let nv = ((max[v] - min[v]) / spacing_m).ceil().max(1.0) as usize;
                for side in [0, 1] {
                    let mut nrm = DVec3::ZERO;
                    nrm[k] = if side == 0 { -1.0 } else { 1.0 };
                    for i in 0..nu {
                        for j in 0..nv {
                            let mut p = DVec3::ZERO;
                            p[k] = if side == 0 { min[k] } else { max[k] };
                            p[u] = min[u] + (i as f64 + 0.5) / nu as f64 * (max[u] - min[u]);
                            p[v] = min[v] + (j as f64 + 0.5) / nv as f64 * (max[v] - min[v]);
                            out.push((p, nrm, false));
                        }
                    }
                }
            }
        }
    }
    out
}

/// Offset along the normal for inside/visibility tests, metres.
const PROBE_M: f64 = 1e-6;

/// Points on the surfaces of the union of `solids` that at least one of `cameras` sees
/// (in its image, facing it, not occluded), about `spacing_m` apart. `concave_band_m`: a true
/// point is concave when a second solid is this close.
pub fn truth_points(
    scene: &ProceduralScene,
    with_removable: bool,
    cameras: &[Camera],
    spacing_m: f64,
    concave_band_m: f64,
) -> Vec<TruthPoint> {
    let solids = scene.solids(with_removable);
    let cam_from_world: Vec<glam::DAffine3> =
        cameras.iter().map(|c| c.world_from_cam.inverse()).collect();
    let cand: Vec<(usize, DVec3, DVec3, bool)> = solids
        .iter()
        .enumerate()
        .flat_map(|(i, s)| {
            solid_samples(s, spacing_m)
                .into_iter()
                .map(move |(p, n, dent)| (i, p, n, dent))
        })
        .collect();
    cand.par_iter()
        .filter_map(|&(i, p, n, dent)| {
            let probe = p + PROBE_M * n;
            // On the union's surface only: not inside another solid.
            if solids
                .iter()
                .enumerate()
                .any(|(j, s)| j != i && solid_sdf(s, probe).0 < 0.0)
            {
                return None;
            }
            let seen = cameras.iter().zip(&cam_from_world).any(|(cam, cfw)| {
                let c = cam.centre();
                let to = probe - c;
                let dist = to.length();
                if n.dot(-to) <= 0.0 {
                    return false;
                }
                let pc = cfw.transform_point3(probe);
                if pc.z <= 0.0 {
                    return false;
                }
                match cam.lens.project(pc.to_array()) {
                    Some(q) if cam.in_image(q) => {}
                    _ => return false,
                }
                let dir = to / dist;
                scene
                    .cast(c, dir, with_removable)
                    .is_none_or(|h| h.t >= dist - 10.0 * PROBE_M)
            });
            if !seen {
                return None;
            }
            let concave = solids
                .iter()
                .enumerate()
                .any(|(j, s)| j != i && solid_sdf(s, p).0.abs() < concave_band_m);
            Some(TruthPoint {
                p: p.to_array(),
                n: n.to_array(),
                concave,
                dent,
            })
        })
        .collect()
}

/// Area-uniform samples on the mesh (about `spacing_m` apart) with their normals.
pub fn mesh_points(mesh: &Mesh, spacing_m: f64, seed: u64) -> Vec<([f64; 3], [f64; 3])> {
    let mut rng = Rng::derive(seed, 0x3E5);
    let mut out = Vec::new();
    for t in &mesh.triangles {
        let p = t.map(|i| DVec3::from_array(mesh.positions[i as usize].map(|v| v as f64)));
        let cr = (p[1] - p[0]).cross(p[2] - p[0]);
        let area = 0.5 * cr.length();
        if area <= 0.0 {
            continue;
        }
        let n = cr.normalize();
        let expected = area / (spacing_m * spacing_m);
        let mut k = expected.floor() as usize;
        if rng.uniform() < expected.fract() {
            k += 1;
        }
        for _ in 0..k {
            let (mut a, mut b) = (rng.uniform(), rng.uniform());
            if a + b > 1.0 {
                a = 1.0 - a;
                b = 1.0 - b;
            }
            let q = p[0] + a * (p[1] - p[0]) + b * (p[2] - p[0]);
            // Vertex normals (the SDF gradient) interpolated where the mesh has them; the
            // face normal otherwise.
            let nq = if mesh.normals.len() == mesh.positions.len() {
                let vn = t.map(|i| DVec3::from_array(mesh.normals[i as usize].map(|v| v as f64)));
                let m = vn[0] * (1.0 - a - b) + vn[1] * a + vn[2] * b;
                if m.length() > 0.0 {
                    m.normalize()
                } else {
                    n
                }
            } else {
                n
            };
            out.push((q.to_array(), nq.to_array()));
        }
    }
    out
}

/// Nearest-neighbour lookup: a k-d tree stored implicitly (median splits over an index array,
/// the split axis cycling with depth).
struct KdTree {
    pts: Vec<[f64; 3]>,
    /// Point indices, arranged so each subrange's median is its node.
    idx: Vec<u32>,
}

impl KdTree {
    fn new(pts: Vec<[f64; 3]>) -> Self {
        let mut idx: Vec<u32> = (0..pts.len() as u32).collect();
        Self::build(&pts, &mut idx, 0);
        KdTree { pts, idx }
    }

    fn build(pts: &[[f64; 3]], idx: &mut [u32], depth: usize) {
        if idx.len() <= 1 {
            return;
        }
        let axis = depth % 3;
        let mid = idx.len() / 2;
        idx.select_nth_unstable_by(mid, |&a, &b| {
            pts[a as usize][axis].total_cmp(&pts[b as usize][axis])
        });
        let (lo, hi) = idx.split_at_mut(mid);
        Self::build(pts, lo, depth + 1);
        Self::build(pts, &mut hi[1..], depth + 1);
    }

    /// Nearest point to `q` and its distance (`None` when empty).
    fn nearest(&self, q: &[f64; 3]) -> (f64, Option<usize>) {
        let mut best = (f64::INFINITY, None);
        self.search(q, 0, self.idx.len(), 0, &mut best);
        (best.0.sqrt(), best.1)
    }

    fn search(
        &self,
        q: &[f64; 3],
        lo: usize,
        hi: usize,
        depth: usize,
        best: &mut (f64, Option<usize>),
    ) {
        if lo >= hi {
            return;
        }
        let mid = lo + (hi - lo) / 2;
        let i = self.idx[mid] as usize;
        let p = &self.pts[i];
        let d2 = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
        if d2 < best.0 {
            *best = (d2, Some(i));
        }
        let axis = depth % 3;
        let diff = q[axis] - p[axis];
        let (near, far) = if diff < 0.0 {
            ((lo, mid), (mid + 1, hi))
        } else {
            ((mid + 1, hi), (lo, mid))
        };
        self.search(q, near.0, near.1, depth + 1, best);
        if diff * diff < best.0 {
            self.search(q, far.0, far.1, depth + 1, best);
        }
    }
}

/// Chamfer and normal figures of a mesh against true points.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct GeometryReport {
    pub voxel_m: f64,
    /// Mesh → truth (accuracy).
    pub acc_mean_m: f64,
    pub acc_p95_m: f64,
    /// Truth → mesh (completeness).
    pub comp_mean_m: f64,
    pub comp_p95_m: f64,
    /// Mean of the two means.
    pub chamfer_mean_m: f64,
    pub chamfer_mean_vox: f64,
    pub chamfer_p95_vox: f64,
    /// Mean cosine between true and mesh normals of nearest points (both ways; 1 = perfect,
    /// negative = flipped).
    pub normal_consistency: f64,
    /// Truth → mesh over the concave points only.
    pub concave_comp_mean_m: f64,
    pub concave_comp_p95_m: f64,
    pub concave_normal_consistency: f64,
    pub truth_points: usize,
    pub concave_points: usize,
    pub mesh_points: usize,
    /// Over the dents' walls (absent without a dent): truth → mesh over the dent points,
    /// mesh → truth over the mesh points whose nearest true point is on a dent, and the mean
    /// of the two in voxels.
    #[serde(default)]
    pub dent_comp_mean_m: Option<f64>,
    #[serde(default)]
    pub dent_comp_p95_m: Option<f64>,
    #[serde(default)]
    pub dent_acc_mean_m: Option<f64>,
    #[serde(default)]
    pub dent_chamfer_mean_vox: Option<f64>,
    #[serde(default)]
    pub dent_normal_consistency: Option<f64>,
    #[serde(default)]
    pub dent_points: usize,
}

fn mean_p95(mut v: Vec<f64>) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let m = v.iter().sum::<f64>() / v.len() as f64;
    let i = ((0.95 * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
    (m, v[i])
}

/// Distances are capped at this many voxels (one stray far-off fragment, or a mesh missing
/// altogether, should not dominate the mean without bound).
const MAX_DIST_VOX: f64 = 20.0;
/// Mesh sample spacing, voxels: nearest-sample distances overestimate point-to-surface
/// distances by at most about half of it.
const MESH_SPACING_VOX: f64 = 0.1;

/// Compares a mesh with true points. `voxel_m` is the final grid's voxel (report unit).
pub fn geometry_report(
    mesh: &Mesh,
    truth: &[TruthPoint],
    voxel_m: f64,
    seed: u64,
) -> GeometryReport {
    geometry_report_at(mesh, truth, voxel_m, MESH_SPACING_VOX, seed)
}

/// As [`geometry_report`] with the mesh sampled every `spacing_vox` voxels (coarser = faster,
/// for curves; distances then overestimate by up to about half of it).
pub fn geometry_report_at(
    mesh: &Mesh,
    truth: &[TruthPoint],
    voxel_m: f64,
    spacing_vox: f64,
    seed: u64,
) -> GeometryReport {
    let spacing = spacing_vox * voxel_m;
    let mpts = mesh_points(mesh, spacing, seed);
    let cap = MAX_DIST_VOX * voxel_m;
    let tgrid = KdTree::new(truth.iter().map(|t| t.p).collect());
    let mgrid = KdTree::new(mpts.iter().map(|m| m.0).collect());
    let acc: Vec<(f64, f64, bool)> = mpts
        .par_iter()
        .map(|(p, n)| {
            let (d, i) = tgrid.nearest(p);
            let d = d.min(cap);
            let c = i.map_or(0.0, |i| {
                let tn = truth[i].n;
                n[0] * tn[0] + n[1] * tn[1] + n[2] * tn[2]
            });
            (d, c, i.is_some_and(|i| truth[i].dent))
        })
        .collect();
    let comp: Vec<(f64, f64, bool)> = truth
        .par_iter()
        .map(|t| {
            let (d, i) = mgrid.nearest(&t.p);
            let d = d.min(cap);
            let c = i.map_or(0.0, |i| {
                let mn = mpts[i].1;
                mn[0] * t.n[0] + mn[1] * t.n[1] + mn[2] * t.n[2]
            });
            (d, c, t.concave)
        })
        .collect();
    let dent_comp: Vec<(f64, f64)> = comp
        .iter()
        .zip(truth)
        .filter(|(_, t)| t.dent)
        .map(|(c, _)| (c.0, c.1))
        .collect();
    let dent_acc: Vec<f64> = acc.iter().filter(|a| a.2).map(|a| a.0).collect();
    let (dcm, dc95) = mean_p95(dent_comp.iter().map(|c| c.0).collect());
    let (dam, _) = mean_p95(dent_acc);
    let has_dent = !dent_comp.is_empty();
    let dent_nc = dent_comp.iter().map(|c| c.1).sum::<f64>() / dent_comp.len().max(1) as f64;
    // A mesh with no point near the dent is as far off as the dent's completeness says.
    let dam = if dam.is_nan() { dcm } else { dam };
    let (am, a95) = mean_p95(acc.iter().map(|a| a.0).collect());
    let (cm, c95) = mean_p95(comp.iter().map(|c| c.0).collect());
    let (ccm, cc95) = mean_p95(comp.iter().filter(|c| c.2).map(|c| c.0).collect());
    let nc_acc = acc.iter().map(|a| a.1).sum::<f64>() / acc.len().max(1) as f64;
    let nc_comp = comp.iter().map(|c| c.1).sum::<f64>() / comp.len().max(1) as f64;
    let conc: Vec<f64> = comp.iter().filter(|c| c.2).map(|c| c.1).collect();
    GeometryReport {
        voxel_m,
        acc_mean_m: am,
        acc_p95_m: a95,
        comp_mean_m: cm,
        comp_p95_m: c95,
        chamfer_mean_m: 0.5 * (am + cm),
        chamfer_mean_vox: 0.5 * (am + cm) / voxel_m,
        chamfer_p95_vox: 0.5 * (a95 + c95) / voxel_m,
        normal_consistency: 0.5 * (nc_acc + nc_comp),
        concave_comp_mean_m: ccm,
        concave_comp_p95_m: cc95,
        concave_normal_consistency: conc.iter().sum::<f64>() / conc.len().max(1) as f64,
        truth_points: truth.len(),
        concave_points: conc.len(),
        mesh_points: mpts.len(),
        dent_comp_mean_m: has_dent.then_some(dcm),
        dent_comp_p95_m: has_dent.then_some(dc95),
        dent_acc_mean_m: has_dent.then_some(dam),
        dent_chamfer_mean_vox: has_dent.then_some(0.5 * (dam + dcm) / voxel_m),
        dent_normal_consistency: has_dent.then_some(dent_nc),
        dent_points: dent_comp.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::surface::mesh::{iso_surface, Lattice};

    /// Sample spacing 0.1 voxel: nearest-point distances overestimate by ≤ ~0.07 voxel; the
    /// mesh of an exact SDF is within 0.1 voxel.
    const EXACT_CHAMFER_VOX: f64 = 0.25;

    #[test]
    fn bowl_truth_points_lie_on_the_dent_and_are_seen() {
        use crate::scene::{SceneOptions, BOWL_DENT_CENTRE_M, BOWL_DENT_RADIUS_M};
        let scene = ProceduralScene::new(0).with_bowl(0);
        let (cams, _) = scene.cameras(&SceneOptions::default()).unwrap();
        let truth = truth_points(&scene, false, &cams, 0.02, 0.05);
        let c = DVec3::from_array(BOWL_DENT_CENTRE_M);
        let dent: Vec<_> = truth.iter().filter(|t| t.dent).collect();
        // The dent is about 0.22 m² of which the ring of cameras sees most: hundreds of points
        // at 2 cm spacing.
        assert!(dent.len() > 200, "only {} dent points", dent.len());
        for t in &dent {
            let q = DVec3::from_array(t.p) - c;
            assert!((q.length() - BOWL_DENT_RADIUS_M).abs() < 1e-9, "{t:?}");
            // The solid's outward normal on the dent points into the ball, hence upward here.
            assert!(
                DVec3::from_array(t.n).dot(-q.normalize()) > 1.0 - 1e-9,
                "{t:?}"
            );
            assert!(t.n[2] > 0.0, "{t:?}");
        }
        // Without the bowl nothing is a dent.
        let plain = ProceduralScene::new(0);
        assert!(truth_points(&plain, false, &cams, 0.05, 0.05)
            .iter()
            .all(|t| !t.dent));
    }

    #[test]
    fn exact_mesh_of_a_solid_scores_near_zero_and_a_shifted_one_does_not() {
        let s = Solid::Sphere {
            centre: [0.0; 3],
            radius: 0.5,
        };
        let n = 33;
        let lat = Lattice {
            res: [n; 3],
            origin: [-1.0; 3],
            cell: [2.0 / (n - 1) as f64; 3],
        };
        let voxel = lat.cell[0];
        let grid = |shift: f64| {
            let mut v = Vec::new();
            for z in 0..n {
                for y in 0..n {
                    for x in 0..n {
                        let p = DVec3::new(x as f64, y as f64, z as f64) * voxel - DVec3::ONE;
                        v.push((solid_sdf(&s, p - DVec3::new(shift, 0.0, 0.0)).0) as f32);
                    }
                }
            }
            v
        };
        let truth: Vec<TruthPoint> = solid_samples(&s, 0.1 * voxel)
            .into_iter()
            .map(|(p, n, _)| TruthPoint {
                p: p.to_array(),
                n: n.to_array(),
                concave: false,
                dent: false,
            })
            .collect();
        let exact = iso_surface(&grid(0.0), &lat, 0.0).unwrap();
        let r = geometry_report(&exact, &truth, voxel, 1);
        assert!(r.chamfer_mean_vox < EXACT_CHAMFER_VOX, "{r:?}");
        assert!(r.normal_consistency > 0.99, "{r:?}");
        // Shifted by 2 voxels: the Chamfer mean of a shifted sphere is about 2/π · shift.
        let shifted = iso_surface(&grid(2.0 * voxel), &lat, 0.0).unwrap();
        let r = geometry_report(&shifted, &truth, voxel, 1);
        assert!(r.chamfer_mean_vox > 1.0, "{r:?}");
    }
}
