//! mrcal's `optimization_inputs`: the whole solve a model came from, stored in the
//! `.cameramodel` so that `mrcal.projection_uncertainty()`, `mrcal-show-projection-uncertainty`
//! and `mrcal-show-projection-diff` can re-linearise it.
//!
//! mrcal (`cameramodel.py`, `_serialize_optimization_inputs`) stores the dict of
//! `mrcal.optimize()` arguments as `np.savez_compressed(...)` (a zip of `.npy` files, one per
//! key; `None` saved as the empty string, scalars as 0-d arrays), base-85 encoded with
//! Python's `base64.b85encode` alphabet, and written as a bytes literal `b'…'`.
//!
//! The problem is ours in mrcal's terms: one intrinsics vector per intrinsics group (mrcal's
//! `icam_intrinsics`), `extrinsics_rt_fromref` for cameras 1.. (camera 0 is the reference, as
//! in mrcal: `icam_extrinsics = −1`), `frames_rt_toref` = our `rt_rig_from_board`,
//! `observations_board` `(Nobs, rows, cols, 3)` with weight 1 for inlier corners and −1 for
//! rejected or missing ones, and mrcal's `calobject_warp` (the same parameterisation as
//! ours: `z = 4 kx xr(1−xr) + 4 ky yr(1−yr)`, `xr` along the columns). Residuals are then
//! mrcal's `weight · (q − q_ref)`, identical to ours for inliers.
//!
//! What mrcal cannot express: our weak priors (rational terms of OPENCV8/12 pulled toward 0,
//! rig-design extrinsic priors) are not mrcal's regularisation, so `do_apply_regularization`
//! is `False` and those priors are absent from mrcal's view of the problem (a splined model's
//! regularisation is mrcal's, so there it is `True`); mrcal's
//! intrinsics flags are all-or-nothing per core/distortion, so a partly locked group is
//! written as optimised when any of its parameters was.

use std::io::Write as _;

use crate::calibration::fit::Fit;

/// One value of the dict, as `numpy.load` gives it back.
enum NpValue {
    /// `float64` array of the given shape (row-major).
    F64(Vec<usize>, Vec<f64>),
    /// `int32` array of the given shape.
    I32(Vec<usize>, Vec<i32>),
    /// 0-d `float64`.
    Scalar(f64),
    Bool(bool),
    Str(String),
    /// Stored as `''`, which mrcal reads back as `None`.
    None,
}

/// One `.npy` file (format version 1.0).
fn npy(v: &NpValue) -> Vec<u8> {
    let (descr, shape, data): (String, Vec<usize>, Vec<u8>) = match v {
        NpValue::F64(shape, d) => (
            "<f8".into(),
            shape.clone(),
            d.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ),
        NpValue::I32(shape, d) => (
            "<i4".into(),
            shape.clone(),
            d.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ),
        NpValue::Scalar(x) => ("<f8".into(), Vec::new(), x.to_le_bytes().to_vec()),
        NpValue::Bool(b) => ("|b1".into(), Vec::new(), vec![u8::from(*b)]),
        NpValue::Str(s) => {
            let chars: Vec<char> = s.chars().collect();
            (
                format!("<U{}", chars.len().max(1)),
                Vec::new(),
                if chars.is_empty() {
                    vec![0; 4]
                } else {
                    chars
                        .iter()
                        .flat_map(|&c| (c as u32).to_le_bytes())
                        .collect()
                },
            )
        }
        NpValue::None => ("<U1".into(), Vec::new(), vec![0; 4]),
    };
    let shape_txt = match shape.len() {
        0 => "()".to_string(),
        1 => format!("({},)", shape[0]),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_txt}, }}");
    // magic (6) + version (2) + header length (2) + header, padded with spaces and ending in
    // '\n' to a multiple of 64 bytes (the npy format's alignment).
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&data);
    out
}

/// `numpy.savez_compressed`: a deflated zip of `<key>.npy` members.
fn npz(entries: &[(&str, NpValue)]) -> Result<Vec<u8>, String> {
    let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        // The fastest level: the observations compress to about half either way, and the
        // default level cost 8 % of a whole `parallax calibrate`.
        .compression_level(Some(1));
    for (key, v) in entries {
        zip.start_file(format!("{key}.npy"), opts)
            .map_err(|e| format!("zip member {key}: {e}"))?;
        zip.write_all(&npy(v))
            .map_err(|e| format!("zip member {key}: {e}"))?;
    }
    let cur = zip.finish().map_err(|e| format!("zip: {e}"))?;
    Ok(cur.into_inner())
}

/// Python's `base64.b85encode` alphabet.
const B85: &[u8; 85] =
    b"0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz!#$%&()*+-;<=>?@^_`{|}~";

/// `base64.b85encode(data)` (no padding: a final group of `n < 4` bytes gives `n + 1`
/// characters). The alphabet has no quote or backslash, so the text goes verbatim into a
/// bytes literal.
pub fn b85encode(data: &[u8]) -> String {
    let mut out = String::with_capacity(data.len().div_ceil(4) * 5);
    for chunk in data.chunks(4) {
        let mut word = [0u8; 4];
        word[..chunk.len()].copy_from_slice(chunk);
        let mut v = u32::from_be_bytes(word);
        let mut digits = [0u8; 5];
        for d in digits.iter_mut().rev() {
            *d = B85[(v % 85) as usize];
            v /= 85;
        }
        for &d in &digits[..chunk.len() + 1] {
            out.push(d as char);
        }
    }
    out
}

/// Pixel weight mrcal reads as "not used" (outlier or not observed): any value ≤ 0.
const WEIGHT_UNUSED: f64 = -1.0;

/// The serialised inputs of a solve, shared by every camera's model.
#[derive(Clone, Debug)]
pub struct OptimizationInputs {
    /// The base-85 text that goes between `b'` and `'`.
    pub b85: String,
    /// Per camera: its mrcal `icam_intrinsics` (our intrinsics group).
    pub icam_intrinsics: Vec<usize>,
    /// Board observations written (excluded views and views of unused frames left out).
    pub n_observations: usize,
    /// Frames written (those with at least one inlier corner).
    pub n_frames: usize,
}

/// Builds mrcal's `optimization_inputs` for a finished fit; `imagersizes[c]` is camera c's
/// `[width, height]`.
pub fn from_fit(fit: &Fit, imagersizes: &[[u32; 2]]) -> Result<OptimizationInputs, String> {
    let st = &fit.state;
    let cfg = &fit.cfg;
    let meas = &fit.meas;
    let ncam = st.rt_cam_from_rig.len();
    if imagersizes.len() != ncam {
        return Err(format!(
            "{} imager sizes for {ncam} cameras",
            imagersizes.len()
        ));
    }
    let ngroups = st.lenses.len();
    let kind = st.lenses.first().ok_or("no lenses")?.kind;
    if st.lenses.iter().any(|l| l.kind != kind) {
        return Err("mrcal's optimization_inputs hold one lens model for all cameras".into());
    }
    let nparams = st.lenses[0].params.len();
    let mut intrinsics = Vec::with_capacity(ngroups * nparams);
    for l in &st.lenses {
        intrinsics.extend_from_slice(&l.params);
    }
    let mut sizes = vec![0i32; ngroups * 2];
    for g in 0..ngroups {
        let c = (0..ncam)
            .find(|&c| cfg.intrinsics_group[c] == g)
            .ok_or_else(|| format!("intrinsics group {g} has no camera"))?;
        sizes[2 * g] = imagersizes[c][0] as i32;
        sizes[2 * g + 1] = imagersizes[c][1] as i32;
    }
    let mut extrinsics = Vec::with_capacity(ncam.saturating_sub(1) * 6);
    for rt in st.rt_cam_from_rig.iter().skip(1) {
        extrinsics.extend_from_slice(&rt.r);
        extrinsics.extend_from_slice(&rt.t);
    }
    // Frames with an inlier corner in a used view; others would make mrcal's JᵀJ singular.
    let nf = st.rt_rig_from_board.len();
    let mut frame_used = vec![false; nf];
    for o in meas.obs.iter().filter(|o| !o.excluded) {
        if o.inlier.iter().any(|&b| b) {
            frame_used[o.frame] = true;
        }
    }
    let mut frame_new = vec![usize::MAX; nf];
    let mut frames = Vec::new();
    for f in 0..nf {
        if frame_used[f] {
            frame_new[f] = frames.len() / 6;
            frames.extend_from_slice(&st.rt_rig_from_board[f].r);
            frames.extend_from_slice(&st.rt_rig_from_board[f].t);
        }
    }
    let mut order: Vec<usize> = (0..meas.obs.len())
        .filter(|&k| !meas.obs[k].excluded && frame_used[meas.obs[k].frame])
        .collect();
    // mrcal wants the observations grouped by frame.
    order.sort_by_key(|&k| (frame_new[meas.obs[k].frame], meas.obs[k].camera));
    let (rows, cols) = (meas.board.rows, meas.board.cols);
    let npts = rows * cols;
    let mut obs = vec![0.0; order.len() * npts * 3];
    let mut indices = Vec::with_capacity(order.len() * 3);
    for (i, &k) in order.iter().enumerate() {
        let o = &meas.obs[k];
        let block = &mut obs[i * npts * 3..(i + 1) * npts * 3];
        for p in 0..npts {
            block[p * 3] = -1.0;
            block[p * 3 + 1] = -1.0;
            block[p * 3 + 2] = WEIGHT_UNUSED;
        }
        for (n, &(j, q)) in o.points.iter().enumerate() {
            if j >= npts {
                return Err(format!("corner index {j} outside the {rows}×{cols} board"));
            }
            block[j * 3] = q[0];
            block[j * 3 + 1] = q[1];
            block[j * 3 + 2] = if o.inlier[n] { 1.0 } else { WEIGHT_UNUSED };
        }
        indices.push(frame_new[o.frame] as i32);
        indices.push(cfg.intrinsics_group[o.camera] as i32);
        indices.push(o.camera as i32 - 1);
    }
    for (what, v) in [
        ("intrinsics", &intrinsics),
        ("extrinsics", &extrinsics),
        ("frames", &frames),
        ("observations", &obs),
    ] {
        if let Some(x) = v.iter().find(|x| !x.is_finite()) {
            return Err(format!("non-finite {what} value {x}"));
        }
    }
    let free = |range: std::ops::Range<usize>| {
        cfg.free_intrinsics
            .iter()
            .any(|f| f.get(range.clone()).is_some_and(|s| s.iter().any(|&b| b)))
    };
    let nobs = order.len();
    let nframes = frames.len() / 6;
    let entries = vec![
        (
            "intrinsics",
            NpValue::F64(vec![ngroups, nparams], intrinsics),
        ),
        (
            "extrinsics_rt_fromref",
            NpValue::F64(vec![ncam.saturating_sub(1), 6], extrinsics),
        ),
        ("frames_rt_toref", NpValue::F64(vec![nframes, 6], frames)),
        ("points", NpValue::None),
        (
            "observations_board",
            NpValue::F64(vec![nobs, rows, cols, 3], obs),
        ),
        (
            "indices_frame_camintrinsics_camextrinsics",
            NpValue::I32(vec![nobs, 3], indices),
        ),
        ("observations_point", NpValue::None),
        ("indices_point_camintrinsics_camextrinsics", NpValue::None),
        ("lensmodel", NpValue::Str(kind.mrcal_name().to_string())),
        ("imagersizes", NpValue::I32(vec![ngroups, 2], sizes)),
        (
            "calibration_object_spacing",
            NpValue::Scalar(meas.board.spacing_m),
        ),
        ("calobject_warp", NpValue::F64(vec![2], st.warp.to_vec())),
        ("do_optimize_intrinsics_core", NpValue::Bool(free(0..4))),
        (
            "do_optimize_intrinsics_distortions",
            NpValue::Bool(free(4..nparams)),
        ),
        (
            // One camera has no extrinsics, and mrcal's uncertainty refuses a problem whose
            // flag says they are fixed: mrcal's own mono calibrations write True.
            "do_optimize_extrinsics",
            NpValue::Bool(cfg.optimize_extrinsics || ncam == 1),
        ),
        ("do_optimize_frames", NpValue::Bool(cfg.optimize_frames)),
        (
            "do_optimize_calobject_warp",
            NpValue::Bool(cfg.optimize_warp),
        ),
        // Outliers are already marked (weight ≤ 0); a re-run should not reject more.
        ("do_apply_outlier_rejection", NpValue::Bool(false)),
        // A splined fit carries mrcal's own spline regularisation, counted as mrcal counts it
        // (calib/src/lens/splined.rs); every other model's priors are not mrcal's.
        (
            "do_apply_regularization",
            NpValue::Bool(kind.splined().is_some()),
        ),
    ];
    let bytes = npz(&entries)?;
    Ok(OptimizationInputs {
        b85: b85encode(&bytes),
        icam_intrinsics: cfg.intrinsics_group.clone(),
        n_observations: nobs,
        n_frames: nframes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn b85_matches_python() {
        // base64.b85encode(b'') == b'', (b'\x00') == b'00', (b'hello') == b'Xk~0{Zv'
        assert_eq!(b85encode(b""), "");
        assert_eq!(b85encode(b"\x00"), "00");
        assert_eq!(b85encode(b"hello"), "Xk~0{Zv");
        assert_eq!(b85encode(&[0xff; 4]), "|NsC0");
    }

    #[test]
    fn npy_header_is_aligned() {
        for v in [
            NpValue::F64(vec![2, 3], vec![0.0; 6]),
            NpValue::Str("LENSMODEL_OPENCV8".into()),
            NpValue::None,
            NpValue::Bool(true),
        ] {
            let b = npy(&v);
            let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
            assert_eq!((10 + hl) % 64, 0);
            assert_eq!(b[10 + hl - 1], b'\n');
        }
    }
}
