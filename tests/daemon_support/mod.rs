//! The small simulated array the daemon tests record with.

use parallax_core::Rig;

/// Cameras of [`small_array`].
pub const CAMERAS: usize = 4;

/// `CAMERAS` GREY8 cameras of 320x240 on a 2-column grid at 120 mm pitch (the planar rig's
/// lens scaled to 320 px), software trigger at 10 Hz, the planar rig's sensor (noise, blur,
/// vignetting), no drops. `id` names the rig and prefixes the serials; `sim_extra` is added
/// to its `[sim]` section (lens or pose jitter).
#[allow(dead_code)]
pub fn small_array(id: &str, serial_prefix: &str, sim_extra: &str) -> Rig {
    let t = small_array_toml(id, serial_prefix, sim_extra);
    Rig::parse(&t, format!("{id}.toml")).unwrap_or_else(|e| panic!("{e}"))
}

/// The rig file of [`small_array`] (for commands that take a rig path).
#[allow(dead_code)]
pub fn small_array_toml(id: &str, serial_prefix: &str, sim_extra: &str) -> String {
    let (w, h) = (320u32, 240u32);
    let s = w as f64 / 2048.0;
    let (f, cx, cy) = (1500.0 * s, (w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let mut t = format!(
        "[rig]\nid = \"{id}\"\nsync_tolerance_us = 200.0\n\n[trigger]\nsource = \"software\"\nrate_hz = 10.0\n\n"
    );
    for i in 0..CAMERAS {
        let (col, row) = (i % 2, i / 2);
        t += &format!(
            "[[camera]]\nid = \"cam{i}\"\nbackend = \"sim\"\nserial = \"{serial_prefix}{i}\"\n\
             resolution = [{w}, {h}]\npixel_format = \"GREY8\"\nfps = 10.0\n\
             exposure_us = 2000.0\ngain_db = 0.0\n\
             lens = {{ model = \"LENSMODEL_OPENCV8\", intrinsics = [{f}, {f}, {cx}, {cy}, -0.12, \
             0.05, 0.0002, -0.0001, -0.005, 0.02, 0.004, 0.0005] }}\n\
             cam_from_rig = {{ rotation_deg = [0.0, 0.0, 0.0], translation_mm = [{}, {}, 0.0] }}\n\
             tolerance = {{ rot_deg = 1.0, trans_mm = 2.0 }}\n\n",
            -120.0 * col as f64,
            -120.0 * row as f64
        );
    }
    t += "[sim]\nseed = 11\npixel_noise_dn = 1.0\nblur_px = 0.6\nvignetting = 0.25\n";
    t += sim_extra;
    t
}
