//! Parallax reconstruction: datasets, radiance fields, object removal, inpainting, metrics.
