//! Bayer colour-filter mosaics: sampling an RGB image through a mosaic (what a colour sensor
//! without demosaicing delivers, and what the simulator produces for a Bayer camera) and the
//! bilinear demosaic the readers use.
//!
//! **Demosaic.** Bilinear: at every site the colour it measured is kept, each missing colour
//! is the mean of that colour's nearest sites (the 2 or 4 neighbours at distance 1, or the 4
//! diagonal ones), and at the image border only the neighbours inside the image count. It
//! keeps corner positions unbiased (the interpolation is symmetric), costs a few operations per
//! pixel, and is what OpenCV's `COLOR_Bayer*2RGB` does; edge-aware methods look better but
//! move edges by sub-pixel amounts that depend on colour, which calibration does not want.

use crate::frame::{BayerPattern, CfaColour};
use crate::image::ImageU8;

fn channel(c: CfaColour) -> usize {
    match c {
        CfaColour::Red => 0,
        CfaColour::Green => 1,
        CfaColour::Blue => 2,
    }
}

/// Samples `rgb` (3 channels) through `pattern`: one channel, each pixel the value of its site's
/// colour. A 1-channel image is taken as grey (every colour equal) and returned as is.
pub fn mosaic(rgb: &ImageU8, pattern: BayerPattern) -> ImageU8 {
    if rgb.channels == 1 {
        return rgb.clone();
    }
    let (w, h) = (rgb.width, rgb.height);
    let ch = rgb.channels as usize;
    let mut out = ImageU8::new(w, h, 1);
    for y in 0..h {
        for x in 0..w {
            let i = y as usize * w as usize + x as usize;
            out.data[i] = rgb.data[i * ch + channel(pattern.colour_at(x, y)).min(ch - 1)];
        }
    }
    out
}

/// Bilinear demosaic (see the module docs) of a 1-channel mosaic to 3-channel RGB.
pub fn demosaic_bilinear(raw: &ImageU8, pattern: BayerPattern) -> ImageU8 {
    let (w, h) = (raw.width as i64, raw.height as i64);
    let mut out = ImageU8::new(raw.width, raw.height, 3);
    if w == 0 || h == 0 {
        return out;
    }
    let at = |x: i64, y: i64| raw.data[(y * w + x) as usize];
    for y in 0..h {
        for x in 0..w {
            let own = pattern.colour_at(x as u32, y as u32);
            let mut sum = [0u32; 3];
            let mut n = [0u32; 3];
            let o = channel(own);
            sum[o] = u32::from(at(x, y));
            n[o] = 1;
            // The 8 neighbours hold every other colour (a Bayer tile's property): at a red or
            // blue site the greens are the 4-neighbours and the other colour the diagonals, at
            // a green site each other colour is a pair on one axis.
            for dy in -1..=1i64 {
                for dx in -1..=1i64 {
                    let (xx, yy) = (x + dx, y + dy);
                    if (dx == 0 && dy == 0) || xx < 0 || yy < 0 || xx >= w || yy >= h {
                        continue;
                    }
                    let c = channel(pattern.colour_at(xx as u32, yy as u32));
                    if c == o {
                        continue;
                    }
                    sum[c] += u32::from(at(xx, yy));
                    n[c] += 1;
                }
            }
            let i = (y * w + x) as usize * 3;
            for c in 0..3 {
                // A 1-pixel-wide image has no neighbour of that colour: the site's own value.
                out.data[i + c] = (sum[c] + n[c] / 2)
                    .checked_div(n[c])
                    .map_or(at(x, y), |v| v as u8);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rgb_ramp(w: u32, h: u32) -> ImageU8 {
        let mut img = ImageU8::new(w, h, 3);
        for y in 0..h {
            for x in 0..w {
                img.set(x, y, 0, (x * 7 % 256) as u8);
                img.set(x, y, 1, (y * 5 % 256) as u8);
                img.set(x, y, 2, ((x + y) * 3 % 256) as u8);
            }
        }
        img
    }

    #[test]
    fn every_tile_has_one_red_two_greens_one_blue() {
        for p in BayerPattern::ALL {
            let mut counts = [0; 3];
            for (x, y) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                counts[channel(p.colour_at(x, y))] += 1;
                assert_eq!(p.colour_at(x, y), p.colour_at(x + 2, y + 4), "{p:?}");
            }
            assert_eq!(counts, [1, 2, 1], "{p:?}");
        }
    }

    #[test]
    fn demosaic_keeps_measured_sites_and_restores_flat_colour() {
        for p in BayerPattern::ALL {
            // A flat colour demosaics back to itself everywhere, border included.
            let flat = ImageU8 {
                width: 9,
                height: 7,
                channels: 3,
                data: [200u8, 120, 40].repeat(63),
            };
            let back = demosaic_bilinear(&mosaic(&flat, p), p);
            assert_eq!(back.data, flat.data, "{p:?}");
            // Each site keeps the sample it measured.
            let src = rgb_ramp(10, 8);
            let m = mosaic(&src, p);
            let d = demosaic_bilinear(&m, p);
            for y in 0..8 {
                for x in 0..10 {
                    let c = channel(p.colour_at(x, y)) as u32;
                    assert_eq!(d.get(x, y, c), src.get(x, y, c), "{p:?} ({x},{y})");
                }
            }
        }
    }

    #[test]
    fn demosaic_of_a_linear_ramp_is_exact_inside() {
        // Bilinear interpolation reproduces a linear function at interior sites.
        let p = BayerPattern::Rggb;
        let mut src = ImageU8::new(12, 10, 3);
        for y in 0..10 {
            for x in 0..12 {
                for c in 0..3 {
                    src.set(x, y, c, (10 * x + 4 * y + 20 * c) as u8);
                }
            }
        }
        let d = demosaic_bilinear(&mosaic(&src, p), p);
        for y in 1..9 {
            for x in 1..11 {
                for c in 0..3 {
                    let (a, b) = (d.get(x, y, c), src.get(x, y, c));
                    assert!(a.abs_diff(b) <= 1, "({x},{y},{c}): {a} vs {b}");
                }
            }
        }
    }

    #[test]
    fn grey_and_tiny_images() {
        let grey = ImageU8 {
            width: 3,
            height: 1,
            channels: 1,
            data: vec![1, 2, 3],
        };
        assert_eq!(mosaic(&grey, BayerPattern::Gbrg), grey);
        let one = ImageU8 {
            width: 1,
            height: 1,
            channels: 1,
            data: vec![77],
        };
        assert_eq!(
            demosaic_bilinear(&one, BayerPattern::Bggr).data,
            vec![77, 77, 77]
        );
    }
}
