//! A small z-buffer rasteriser for pictures of meshes: per-vertex colours shaded by a headlight
//! on the interpolated vertex normals (the SDF gradient), background elsewhere.

use glam::DVec3;
use parallax_core::ImageF32;

use crate::camera::Camera;

use super::mesh::Mesh;

/// Share of the shading that does not depend on the normal.
const AMBIENT: f32 = 0.35;

/// Renders `mesh` as seen by `cam` (pinhole projection of the vertices; triangles with a
/// vertex behind the camera are skipped).
pub fn render_mesh(mesh: &Mesh, cam: &Camera, bg: [f32; 3]) -> ImageF32 {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut img = ImageF32::new(cam.width, cam.height, 3);
    for px in img.data.chunks_exact_mut(3) {
        px.copy_from_slice(&bg);
    }
    let mut zbuf = vec![f64::INFINITY; w * h];
    let proj: Vec<Option<([f64; 2], f64)>> = mesh
        .positions
        .iter()
        .map(|p| {
            cam.project(DVec3::from_array(p.map(|v| v as f64)))
                .filter(|(_, z)| *z > 0.0)
        })
        .collect();
    let view = cam.forward();
    let has_n = mesh.normals.len() == mesh.positions.len();
    let has_c = mesh.colours.len() == mesh.positions.len();
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| i as usize);
        let (Some(pa), Some(pb), Some(pc)) = (proj[a], proj[b], proj[c]) else {
            continue;
        };
        let (qa, qb, qc) = (pa.0, pb.0, pc.0);
        let area = (qb[0] - qa[0]) * (qc[1] - qa[1]) - (qb[1] - qa[1]) * (qc[0] - qa[0]);
        if area.abs() < 1e-12 {
            continue;
        }
        let x0 = qa[0].min(qb[0]).min(qc[0]).ceil().max(0.0) as usize;
        let x1 = qa[0].max(qb[0]).max(qc[0]).floor().min(w as f64 - 1.0);
        let y0 = qa[1].min(qb[1]).min(qc[1]).ceil().max(0.0) as usize;
        let y1 = qa[1].max(qb[1]).max(qc[1]).floor().min(h as f64 - 1.0);
        if x1 < 0.0 || y1 < 0.0 {
            continue;
        }
        for y in y0..=y1 as usize {
            for x in x0..=x1 as usize {
                let (fx, fy) = (x as f64, y as f64);
                let l1 = ((qc[0] - qb[0]) * (fy - qb[1]) - (qc[1] - qb[1]) * (fx - qb[0])) / area;
                let l2 = ((qa[0] - qc[0]) * (fy - qc[1]) - (qa[1] - qc[1]) * (fx - qc[0])) / area;
                let l3 = 1.0 - l1 - l2;
                if l1 < 0.0 || l2 < 0.0 || l3 < 0.0 {
                    continue;
                }
                let z = l1 * pa.1 + l2 * pb.1 + l3 * pc.1;
                let i = y * w + x;
                if z >= zbuf[i] {
                    continue;
                }
                zbuf[i] = z;
                let (l1, l2, l3) = (l1 as f32, l2 as f32, l3 as f32);
                let shade = if has_n {
                    let n = [0, 1, 2].map(|k| {
                        l1 * mesh.normals[a][k] + l2 * mesh.normals[b][k] + l3 * mesh.normals[c][k]
                    });
                    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt().max(1e-12);
                    let cosv =
                        -(n[0] * view.x as f32 + n[1] * view.y as f32 + n[2] * view.z as f32) / len;
                    AMBIENT + (1.0 - AMBIENT) * cosv.max(0.0)
                } else {
                    1.0
                };
                for k in 0..3 {
                    let col = if has_c {
                        (l1 * mesh.colours[a][k] as f32
                            + l2 * mesh.colours[b][k] as f32
                            + l3 * mesh.colours[c][k] as f32)
                            / 255.0
                    } else {
                        0.8
                    };
                    img.data[3 * i + k] = (col * shade).clamp(0.0, 1.0);
                }
            }
        }
    }
    img
}
