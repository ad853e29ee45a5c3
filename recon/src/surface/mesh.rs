//! Iso-surfaces of a vertex grid and mesh files.
//!
//! Extraction is marching cubes in its tetrahedral form: every cube is split into the six
//! tetrahedra of the Kuhn (Freudenthal) triangulation around its main diagonal. Neighbouring
//! cubes split their shared face along the same diagonal, so the tetrahedra tile space, and a
//! tetrahedron's sign pattern has exactly one surface (a triangle or a quad) — none of the
//! ambiguous faces of the 15-case cube table, hence no holes. Surface vertices live on grid
//! edges and are shared through an edge map, so a surface that does not reach the grid border
//! is closed: every edge belongs to exactly two triangles. Values `>= level` count as outside;
//! triangles wind counter-clockwise seen from outside.

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use crate::error::{ReconError, Result};

/// A triangle mesh with per-vertex normals and colours.
#[derive(Clone, Debug, Default)]
pub struct Mesh {
    pub positions: Vec<[f32; 3]>,
    /// Unit normals (empty = none).
    pub normals: Vec<[f32; 3]>,
    /// sRGB-ish 8-bit colours (empty = none).
    pub colours: Vec<[u8; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

/// A regular lattice of samples: `res` per axis, x fastest, vertex `(i, j, k)` at
/// `origin + (i, j, k) * cell`.
#[derive(Clone, Copy, Debug)]
pub struct Lattice {
    pub res: [usize; 3],
    pub origin: [f64; 3],
    pub cell: [f64; 3],
}

/// The six tetrahedra of a cube: corner bit masks (bit 0 = +x, 1 = +y, 2 = +z), each a path
/// 0 → one axis → two axes → 7.
const KUHN_TETS: [[usize; 4]; 6] = [
    [0, 1, 3, 7],
    [0, 1, 5, 7],
    [0, 2, 3, 7],
    [0, 2, 6, 7],
    [0, 4, 5, 7],
    [0, 4, 6, 7],
];

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Bisection steps of [`iso_surface_refined`]: each halves the bracket, 2⁻¹² of an edge.
const BISECTION_STEPS: usize = 12;

/// The iso-surface `value = level` of `values` (one per lattice vertex), vertices linearly
/// interpolated along lattice edges. Positions only.
pub fn iso_surface(values: &[f32], lat: &Lattice, level: f32) -> Result<Mesh> {
    iso_surface_refined(values, lat, level, None)
}

/// As [`iso_surface`]; with `field` (the continuous function the lattice samples), each vertex
/// is placed on its edge by bisection on `field` inside the edge's sign bracket (starting from
/// the linear estimate), so vertices sit on the surface even where the function is not linear
/// along the edge (sharp features, a coarse lattice over an analytic surface).
pub fn iso_surface_refined(
    values: &[f32],
    lat: &Lattice,
    level: f32,
    field: Option<&dyn Fn([f64; 3]) -> f64>,
) -> Result<Mesh> {
    let [rx, ry, rz] = lat.res;
    if rx < 2 || ry < 2 || rz < 2 || values.len() != rx * ry * rz {
        return Err(ReconError::Config(format!(
            "iso-surface: {} values for a {rx}x{ry}x{rz} lattice (each side >= 2)",
            values.len()
        )));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(ReconError::Config(format!(
            "iso-surface: value {i} is not finite"
        )));
    }
    let idx = |x: usize, y: usize, z: usize| (z * ry + y) * rx + x;
    let pos = |i: usize| {
        let (x, y, z) = (i % rx, (i / rx) % ry, i / (rx * ry));
        [
            lat.origin[0] + x as f64 * lat.cell[0],
            lat.origin[1] + y as f64 * lat.cell[1],
            lat.origin[2] + z as f64 * lat.cell[2],
        ]
    };
    let mut mesh = Mesh::default();
    let mut edge_vertex: HashMap<(usize, usize), u32> = HashMap::new();
    let mut vertex_on = |a: usize, b: usize, mesh: &mut Mesh| -> u32 {
        let key = (a.min(b), a.max(b));
        *edge_vertex.entry(key).or_insert_with(|| {
            let (va, vb) = (values[a] - level, values[b] - level);
            let mut t = (va / (va - vb)).clamp(0.0, 1.0) as f64;
            let (pa, pb) = (pos(a), pos(b));
            if let Some(f) = field {
                let at = |t: f64| f([0, 1, 2].map(|k| pa[k] + t * (pb[k] - pa[k]))) - level as f64;
                let (mut lo, mut hi) = (0.0, 1.0);
                let inside_a = va < 0.0;
                for _ in 0..BISECTION_STEPS {
                    let m = 0.5 * (lo + hi);
                    if (at(m) < 0.0) == inside_a {
                        lo = m;
                    } else {
                        hi = m;
                    }
                }
                t = 0.5 * (lo + hi);
            }
            mesh.positions
                .push([0, 1, 2].map(|k| (pa[k] + t * (pb[k] - pa[k])) as f32));
            (mesh.positions.len() - 1) as u32
        })
    };
    for z in 0..rz - 1 {
        for y in 0..ry - 1 {
            for x in 0..rx - 1 {
                let corner = |c: usize| idx(x + (c & 1), y + ((c >> 1) & 1), z + ((c >> 2) & 1));
                let inside_any = (0..8).any(|c| values[corner(c)] < level);
                let outside_any = (0..8).any(|c| values[corner(c)] >= level);
                if !(inside_any && outside_any) {
                    continue;
                }
                for tet in &KUHN_TETS {
                    let v = tet.map(corner);
                    let (ins, outs): (Vec<usize>, Vec<usize>) =
                        v.iter().partition(|&&i| values[i] < level);
                    if ins.is_empty() || outs.is_empty() {
                        continue;
                    }
                    // Direction from inside to outside, to orient the faces.
                    let centroid = |s: &[usize]| {
                        let mut c = [0.0; 3];
                        for &i in s {
                            let p = pos(i);
                            for k in 0..3 {
                                c[k] += p[k] / s.len() as f64;
                            }
                        }
                        c
                    };
                    let outward = sub(centroid(&outs), centroid(&ins));
                    let polygon: Vec<u32> = match (ins.len(), outs.len()) {
                        (1, 3) => outs
                            .iter()
                            .map(|&o| vertex_on(ins[0], o, &mut mesh))
                            .collect(),
                        (3, 1) => ins
                            .iter()
                            .map(|&i| vertex_on(i, outs[0], &mut mesh))
                            .collect(),
                        _ => {
                            let (a, b, c, d) = (ins[0], ins[1], outs[0], outs[1]);
                            vec![
                                vertex_on(a, c, &mut mesh),
                                vertex_on(a, d, &mut mesh),
                                vertex_on(b, d, &mut mesh),
                                vertex_on(b, c, &mut mesh),
                            ]
                        }
                    };
                    let tris: Vec<[u32; 3]> = if polygon.len() == 3 {
                        vec![[polygon[0], polygon[1], polygon[2]]]
                    } else {
                        vec![
                            [polygon[0], polygon[1], polygon[2]],
                            [polygon[0], polygon[2], polygon[3]],
                        ]
                    };
                    for mut t in tris {
                        let p = t.map(|i| mesh.positions[i as usize].map(|v| v as f64));
                        let n = cross(sub(p[1], p[0]), sub(p[2], p[0]));
                        if dot(n, outward) < 0.0 {
                            t.swap(1, 2);
                        }
                        mesh.triangles.push(t);
                    }
                }
            }
        }
    }
    Ok(mesh)
}

/// Edges used by other than two triangles: (boundary edges with one, non-manifold with 3+).
pub fn open_edges(mesh: &Mesh) -> (usize, usize) {
    let mut count: HashMap<(u32, u32), u32> = HashMap::new();
    for t in &mesh.triangles {
        for e in 0..3 {
            let (a, b) = (t[e], t[(e + 1) % 3]);
            *count.entry((a.min(b), a.max(b))).or_insert(0) += 1;
        }
    }
    let boundary = count.values().filter(|&&c| c == 1).count();
    let nonmanifold = count.values().filter(|&&c| c > 2).count();
    (boundary, nonmanifold)
}

/// Total area.
pub fn area(mesh: &Mesh) -> f64 {
    mesh.triangles
        .iter()
        .map(|t| {
            let p = t.map(|i| mesh.positions[i as usize].map(|v| v as f64));
            let n = cross(sub(p[1], p[0]), sub(p[2], p[0]));
            0.5 * dot(n, n).sqrt()
        })
        .sum()
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> ReconError + '_ {
    move |e| ReconError::io(path, e)
}

/// Binary little-endian PLY: float x y z (nx ny nz), uchar red green blue, int faces.
pub fn write_ply(path: &Path, mesh: &Mesh) -> Result<()> {
    let nv = mesh.positions.len();
    let normals = mesh.normals.len() == nv && nv > 0;
    let colours = mesh.colours.len() == nv && nv > 0;
    let mut header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment parallax surface mesh\nelement vertex {nv}\nproperty float x\nproperty float y\nproperty float z\n"
    );
    if normals {
        header += "property float nx\nproperty float ny\nproperty float nz\n";
    }
    if colours {
        header += "property uchar red\nproperty uchar green\nproperty uchar blue\n";
    }
    header += &format!(
        "element face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.triangles.len()
    );
    let mut buf = header.into_bytes();
    for i in 0..nv {
        for v in mesh.positions[i] {
            buf.extend_from_slice(&v.to_le_bytes());
        }
        if normals {
            for v in mesh.normals[i] {
                buf.extend_from_slice(&v.to_le_bytes());
            }
        }
        if colours {
            buf.extend_from_slice(&mesh.colours[i]);
        }
    }
    for t in &mesh.triangles {
        buf.push(3);
        for &i in t {
            buf.extend_from_slice(&(i as i32).to_le_bytes());
        }
    }
    std::fs::write(path, buf).map_err(io_err(path))
}

/// Wavefront OBJ (vertex colours as the common `v x y z r g b` extension, normals as `vn`).
pub fn write_obj(path: &Path, mesh: &Mesh) -> Result<()> {
    let file = std::fs::File::create(path).map_err(io_err(path))?;
    let mut w = std::io::BufWriter::new(file);
    let nv = mesh.positions.len();
    let normals = mesh.normals.len() == nv && nv > 0;
    let colours = mesh.colours.len() == nv && nv > 0;
    let e = io_err(path);
    writeln!(w, "# parallax surface mesh").map_err(&e)?;
    for i in 0..nv {
        let p = mesh.positions[i];
        if colours {
            let c = mesh.colours[i].map(|v| v as f32 / 255.0);
            writeln!(w, "v {} {} {} {} {} {}", p[0], p[1], p[2], c[0], c[1], c[2]).map_err(&e)?;
        } else {
            writeln!(w, "v {} {} {}", p[0], p[1], p[2]).map_err(&e)?;
        }
    }
    if normals {
        for n in &mesh.normals {
            writeln!(w, "vn {} {} {}", n[0], n[1], n[2]).map_err(&e)?;
        }
    }
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| i + 1);
        if normals {
            writeln!(w, "f {a}//{a} {b}//{b} {c}//{c}").map_err(&e)?;
        } else {
            writeln!(w, "f {a} {b} {c}").map_err(&e)?;
        }
    }
    w.flush().map_err(&e)
}

/// Reads back a binary PLY written by [`write_ply`] (positions and faces; tests, tools).
pub fn read_ply_positions(path: &Path) -> Result<Mesh> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    let bad = |m: &str| ReconError::dataset(path, m.to_string());
    let end = b"end_header\n";
    let hpos = bytes
        .windows(end.len())
        .position(|w| w == end)
        .ok_or_else(|| bad("no end_header"))?;
    let header = std::str::from_utf8(&bytes[..hpos]).map_err(|_| bad("header not UTF-8"))?;
    let mut nv = 0usize;
    let mut nf = 0usize;
    let mut floats = 0usize;
    let mut uchars = 0usize;
    for line in header.lines() {
        let parts: Vec<&str> = line.split_whitespace().collect();
        match parts.as_slice() {
            ["element", "vertex", n] => nv = n.parse().map_err(|_| bad("vertex count"))?,
            ["element", "face", n] => nf = n.parse().map_err(|_| bad("face count"))?,
            ["property", "float", _] => floats += 1,
            ["property", "uchar", _] => uchars += 1,
            _ => {}
        }
    }
    let mut at = hpos + end.len();
    let vsize = 4 * floats + uchars;
    if bytes.len() < at + nv * vsize + nf * 13 {
        return Err(bad("truncated"));
    }
    let f32_at =
        |o: usize| f32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]);
    let mut mesh = Mesh::default();
    for _ in 0..nv {
        mesh.positions
            .push([f32_at(at), f32_at(at + 4), f32_at(at + 8)]);
        at += vsize;
    }
    for _ in 0..nf {
        if bytes[at] != 3 {
            return Err(bad("non-triangle face"));
        }
        let i = |k: usize| {
            let o = at + 1 + 4 * k;
            i32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]) as u32
        };
        mesh.triangles.push([i(0), i(1), i(2)]);
        at += 13;
    }
    Ok(mesh)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Linear interpolation of an exact SDF along lattice edges (longest √3 voxels) misplaces
    /// a vertex by about edge² · curvature / 8: ≤ 0.04 voxel for the radii below. The issue's
    /// bound.
    const MC_TOL_VOX: f64 = 0.1;

    fn lattice(n: usize) -> Lattice {
        Lattice {
            res: [n; 3],
            origin: [-1.0; 3],
            cell: [2.0 / (n - 1) as f64; 3],
        }
    }

    fn sample(lat: &Lattice, f: &dyn Fn([f64; 3]) -> f64) -> Vec<f32> {
        let mut v = Vec::new();
        for z in 0..lat.res[2] {
            for y in 0..lat.res[1] {
                for x in 0..lat.res[0] {
                    let p = [x, y, z].map(|i| i as f64);
                    v.push(f([0, 1, 2].map(|k| lat.origin[k] + p[k] * lat.cell[k])) as f32);
                }
            }
        }
        v
    }

    fn len(p: [f64; 3]) -> f64 {
        dot(p, p).sqrt()
    }

    /// `refine`: place vertices by bisection on `f` (needed at a box's edges, where the SDF
    /// bends inside a lattice edge).
    fn check(name: &str, f: &dyn Fn([f64; 3]) -> f64, n: usize, want_area: f64, refine: bool) {
        let lat = lattice(n);
        let mesh = iso_surface_refined(&sample(&lat, f), &lat, 0.0, refine.then_some(f)).unwrap();
        assert!(
            mesh.triangles.len() > 100,
            "{name}: {} triangles",
            mesh.triangles.len()
        );
        let (boundary, nonmanifold) = open_edges(&mesh);
        assert_eq!((boundary, nonmanifold), (0, 0), "{name}: not watertight");
        let voxel = lat.cell[0];
        let worst = mesh
            .positions
            .iter()
            .map(|p| f(p.map(|v| v as f64)).abs() / voxel)
            .fold(0.0, f64::max);
        assert!(
            worst < MC_TOL_VOX,
            "{name}: vertex {worst} voxel off the surface"
        );
        // Orientation: outward normals give a positive enclosed volume (divergence theorem).
        let vol: f64 = mesh
            .triangles
            .iter()
            .map(|t| {
                let p = t.map(|i| mesh.positions[i as usize].map(|v| v as f64));
                dot(p[0], cross(p[1], p[2])) / 6.0
            })
            .sum();
        assert!(vol > 0.0, "{name}: faces point inwards (volume {vol})");
        let a = area(&mesh);
        assert!(
            (a - want_area).abs() / want_area < 0.03,
            "{name}: area {a} vs {want_area}"
        );
    }

    #[test]
    fn analytic_surfaces_are_watertight_and_on_the_surface() {
        use std::f64::consts::PI;
        let r = 0.61;
        check("sphere", &|p| len(p) - r, 41, 4.0 * PI * r * r, false);
        let (big, small) = (0.55, 0.22);
        let torus = move |p: [f64; 3]| {
            let q = (p[0] * p[0] + p[1] * p[1]).sqrt() - big;
            (q * q + p[2] * p[2]).sqrt() - small
        };
        check("torus", &torus, 49, 4.0 * PI * PI * big * small, false);
        // A box whose faces fall between lattice planes, slightly rotated so no face is
        // aligned with the lattice.
        let h = [0.47, 0.33, 0.52];
        let (c, s) = (0.2f64.cos(), 0.2f64.sin());
        let cube = move |p: [f64; 3]| {
            let q = [c * p[0] + s * p[1], -s * p[0] + c * p[1], p[2] - 0.03];
            let d = [0, 1, 2].map(|k| q[k].abs() - h[k]);
            let outside = len(d.map(|v| v.max(0.0)));
            outside + d[0].max(d[1]).max(d[2]).min(0.0)
        };
        check(
            "box",
            &cube,
            45,
            8.0 * (h[0] * h[1] + h[1] * h[2] + h[0] * h[2]),
            true,
        );
    }

    #[test]
    fn ply_round_trip_and_errors() {
        let lat = lattice(12);
        let mut mesh = iso_surface(&sample(&lat, &|p| len(p) - 0.5), &lat, 0.0).unwrap();
        mesh.normals = mesh
            .positions
            .iter()
            .map(|p| {
                let l = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                p.map(|v| v / l)
            })
            .collect();
        mesh.colours = vec![[10, 200, 30]; mesh.positions.len()];
        let dir = crate::test_util::temp_dir("ply_rt");
        let path = dir.join("m.ply");
        write_ply(&path, &mesh).unwrap();
        let back = read_ply_positions(&path).unwrap();
        assert_eq!(back.positions, mesh.positions);
        assert_eq!(back.triangles, mesh.triangles);
        write_obj(&dir.join("m.obj"), &mesh).unwrap();
        let obj = std::fs::read_to_string(dir.join("m.obj")).unwrap();
        assert_eq!(
            obj.lines().filter(|l| l.starts_with("f ")).count(),
            mesh.triangles.len()
        );
        let err = iso_surface(&[0.0; 7], &lat, 0.0).unwrap_err();
        assert!(err.to_string().contains("12x12x12"), "{err}");
    }
}
