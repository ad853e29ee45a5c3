//! The surface rows of `parallax bench recon` as text. `parallax recon --surface` itself is
//! the job runner's surface mode (parallax_recon::job, parallax_recon::surface::stage).

/// The surface rows of `parallax bench recon` as text.
pub fn print_surface_rows(sf: &parallax_recon::surface::bench::SurfaceBench) {
    for r in &sf.rows {
        let geo = r.geometry.as_ref().map_or(String::new(), |g| {
            format!(
                "  Chamfer {:.3} vox ({:.1} mm; p95 {:.2} vox)  normals {:.3}  concave {:.1} mm",
                g.chamfer_mean_vox,
                1e3 * g.chamfer_mean_m,
                g.chamfer_p95_vox,
                g.normal_consistency,
                1e3 * g.concave_comp_mean_m
            )
        });
        println!(
            "{:<20} {:<7} {}px grid {:>3}: {:6.2} dB  {:6.1} s  {} steps{geo}",
            r.name, r.method, r.width, r.grid_res, r.heldout_psnr_db, r.train_secs, r.steps
        );
    }
}
