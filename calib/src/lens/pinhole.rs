//! LENSMODEL_PINHOLE: u = fx·x/z + cx, v = fy·y/z + cy.

use super::{Projection, MAX_PARAMS};

pub(super) fn project_jac(params: &[f64], p: [f64; 3]) -> Option<Projection> {
    let [x, y, z] = p;
    if !(z > 0.0) || !x.is_finite() || !y.is_finite() || !z.is_finite() {
        return None;
    }
    let (fx, fy, cx, cy) = (params[0], params[1], params[2], params[3]);
    let iz = 1.0 / z;
    let (a, b) = (x * iz, y * iz);
    let mut dq_dparams = [[0.0; MAX_PARAMS]; 2];
    dq_dparams[0][0] = a;
    dq_dparams[0][2] = 1.0;
    dq_dparams[1][1] = b;
    dq_dparams[1][3] = 1.0;
    Some(Projection {
        q: [fx * a + cx, fy * b + cy],
        dq_dp: [[fx * iz, 0.0, -fx * a * iz], [0.0, fy * iz, -fy * b * iz]],
        dq_dparams,
    })
}

pub(super) fn unproject(params: &[f64], q: [f64; 2]) -> Option<[f64; 3]> {
    let (fx, fy, cx, cy) = (params[0], params[1], params[2], params[3]);
    if fx == 0.0 || fy == 0.0 || !q[0].is_finite() || !q[1].is_finite() {
        return None;
    }
    let (a, b) = ((q[0] - cx) / fx, (q[1] - cy) / fy);
    let n = (a * a + b * b + 1.0).sqrt();
    Some([a / n, b / n, 1.0 / n])
}
